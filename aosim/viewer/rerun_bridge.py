"""Bridge from a running simulation's bus to Rerun: ``aosim view RUN``.

A viewer is a separate process and its own Zenoh peer: it connects to every endpoint of the run (from
the registry, or given), subscribes to the run's ``view/**`` keys and logs what arrives to a Rerun
recording on two timelines, ``iteration`` (sequence, counts calibration iterations too) and
``sim_time`` (duration, the simulated loop time; 0 during calibration). Several viewers may attach at
once and at any time (the runtime only publishes large outputs while someone listens).

The parts, one job each:

==========================  ==========================================================================
``server.py``               the Rerun end: the ``rerun`` binary, free loopback ports, the sink
``intake.py``               in Zenoh's thread: copy bytes out, classify keys, queue series, keep the
                            latest image (the bus is never held by a slow viewer)
``decimation.py``           image rate per entity (``image_hz``), which keys are followed (narrowing,
                            pause)
``drawing.py``              frames to Rerun entities (the entity table is there)
``signals.py``              SIGINT/SIGTERM stop, SIGUSR1 pauses, SIGUSR2 resumes; CPU priority
this module                 :func:`run_viewer`: ties them together and runs the main loop
==========================  ==========================================================================

Cost control: an image entity is logged at most ``image_hz`` times per second of wall time; frames
that come faster are skipped before they are even copied out of Zenoh ("decimated"), and an image
still waiting when a newer one arrives is replaced ("dropped": the viewer is behind). Series frames
(Strehl, slopes) are never dropped: they are queued (bounded; overflow is counted) and their scalars
are sent in columns every 0.5 s. A malformed frame is counted and skipped.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
import uuid

from aosim.control.registry import client_session_trust, find
from aosim.errors import AosimError
from aosim.transport import frames, keys
from aosim.transport.attach import Attachment
from aosim.viewer.decimation import Following
from aosim.viewer.drawing import SCALAR_FLUSH_S, Drawing
from aosim.viewer.intake import DISCOVERY_S, Intake, Stats
from aosim.viewer.server import MODES, import_rerun, open_sink, stop_server
from aosim.viewer.signals import Guard, lower_priority

__all__ = ["run_viewer", "lower_priority", "DISCOVERY_S", "Intake", "Stats"]

LOOP_S = 0.1  # the main loop's period: logs what arrived, 10 times a second, ...
LOOP_PHASE_S = 0.02  # ... this long after each multiple of LOOP_S of the monotonic clock,
# shortly after the runtime's view bursts (sent on the same grid)
PEER_CHECK_S = 0.5  # how often the viewer looks whether the run is still there
ENDED_AFTER_S = 2.0  # every peer gone this long: the run has ended


def _check_args(mode: str, target, duration_s, image_hz) -> None:
    if mode not in MODES:
        raise AosimError(f"view mode {mode!r}: expected one of {', '.join(MODES)}")
    if mode == "save" and not target:
        raise AosimError("view --save needs a file name (FILE.rrd)")
    if duration_s is not None and not duration_s > 0:
        raise AosimError(f"duration {duration_s}: expected > 0 s")
    if not image_hz >= 0:
        raise AosimError(f"image rate {image_hz}: expected ≥ 0 Hz (0: no images)")


def _resolve(run: str, endpoints) -> tuple[str, str, list[str], dict | None]:
    """Return (run id, run name, endpoints, registry entry or None).

    From the registry, or as given (another host's run).
    """
    if endpoints:
        try:
            info = find(run)
            return info["run_id"], info["name"], list(endpoints), info
        except AosimError:
            return run, run, list(endpoints), None
    info = find(run)
    return info["run_id"], info["name"], list(info["endpoints"]), info


class _RunEnd:
    """Tell whether the run is still there.

    It has ended when every peer has been gone ENDED_AFTER_S seconds; no peer at all within
    ``connect_timeout_s`` is an error.
    """

    def __init__(self, bus: Attachment, run_id: str, connect_timeout_s: float, t0: float, log):
        self.bus, self.run_id, self.timeout_s, self.t0, self.log = bus, run_id, connect_timeout_s, t0, log
        self.gone_since: float | None  # when the last peer left (None: peers are there, or never were)
        self.last_check, self.had_peers, self.gone_since, self.ended = 0.0, False, None, False

    def check(self, now: float) -> bool:
        """Return True once (the check that finds the run ended); raise AosimError if it never came."""
        if self.ended or now - self.last_check < PEER_CHECK_S:
            return False
        self.last_check = now
        if self.bus.peer_count():
            self.had_peers, self.gone_since = True, None
        elif self.had_peers:
            self.gone_since = self.gone_since or now
            if now - self.gone_since > ENDED_AFTER_S:
                self.ended = True
                self.log(f"aosim view: run {self.run_id} has ended")
                return True
        elif now - self.t0 > self.timeout_s:
            raise AosimError(
                f"no participant of run {self.run_id} reachable at {', '.join(self.bus.endpoints)} "
                f"after {self.timeout_s:.0f} s"
            )
        return False


def _follow(
    intake: Intake,
    drawing: Drawing,
    following: Following,
    run_end: _RunEnd,
    stop: threading.Event,
    pause: threading.Event,
    stats: Stats,
    t0: float,
    duration_s,
    keep_serving: bool,
    log,
) -> None:
    """Run the main loop: log what arrived every LOOP_S seconds until stopped.

    It also ends when ``duration_s`` passed or the run ended (unless ``keep_serving``).
    """
    last_flush = time.monotonic()
    while not stop.is_set():
        now = time.monotonic()
        if duration_s is not None and now - t0 >= duration_s:
            break
        stop.wait(LOOP_S - (time.monotonic() - LOOP_PHASE_S) % LOOP_S)
        _log_arrivals(intake, drawing, stats)
        _guarded(stats, drawing.log_pending_series)
        _guarded(stats, drawing.maybe_blueprint)
        following.narrow_when_known(now, DISCOVERY_S)
        following.pause(pause.is_set())
        now = time.monotonic()
        if now - last_flush >= SCALAR_FLUSH_S:
            _guarded(stats, drawing.flush_scalars)
            last_flush = now
        if run_end.check(now):
            if not keep_serving:
                break
            log("aosim view: still serving what was logged; Ctrl-C to stop")


def run_viewer(
    run: str,
    mode: str,
    target: str | None = None,
    duration_s: float | None = None,
    image_hz: float = 10.0,
    endpoints: list[str] | None = None,
    *,
    bind: str = "127.0.0.1",
    grpc_port: int | None = None,
    web_port: int | None = None,
    memory_limit: str = "1GiB",
    keep_serving: bool | None = None,
    all_outputs: bool = False,
    connect_timeout_s: float = 20.0,
    log=None,
) -> int:
    """Subscribe to a running simulation's view keys and log them to Rerun until stopped.

    Prints to stderr what it connected to and, at the end, the counts (frames logged per entity,
    dropped, malformed). SIGUSR1 pauses the viewer: it leaves the bus (undeclares its subscriptions,
    so the run stops sending to it) but keeps its recording, server and connection; SIGUSR2 resumes
    it. What the run published meanwhile is not seen (a gap in the time series).

    Parameters
    ----------
    run : str
        Run id or name (registry), or the run id on another host when ``endpoints`` are given.
    mode : str
        "spawn" (start the native viewer on ``bind``:``grpc_port``, default a free port; it stays
        open after this process ends), "connect" (``target`` = gRPC URL of a running viewer or
        server, default rerun+http://127.0.0.1:9876/proxy), "serve-web" (a gRPC server and the web
        viewer, both on ``bind``, ports ``grpc_port``/``web_port`` or free ones; prints the URL to
        open), "save" (``target`` = the .rrd file).
    target : str, optional
        The .rrd file ("save") or the gRPC URL ("connect").
    duration_s : float, optional
        Stop after this many seconds of wall time; otherwise on SIGINT/SIGTERM, or when the run
        has ended (every peer gone for 2 s; serve-web keeps serving until stopped unless
        keep_serving is False).
    image_hz : float, default 10.0
        At most this many images per entity per second (0: none; scalars are never decimated).
    endpoints : list of str, optional
        The run's bus endpoints (a run on another host); default from the registry.
    bind : str, default "127.0.0.1"
        The address the Rerun servers bind to.
    grpc_port : int, optional
        The gRPC port ("spawn", "serve-web"); default a free one.
    web_port : int, optional
        The web viewer's port ("serve-web"); default a free one.
    memory_limit : str, default "1GiB"
        The Rerun server's buffer (serve-web) / the native viewer's memory limit (spawn).
    keep_serving : bool, optional
        Keep serving after the run ended; default True for "serve-web" only.
    all_outputs : bool, default False
        Keep following every output; by default, once the outputs are known (1 s after the last
        new one), small vectors published every iteration that are not time series (DM state,
        reconstructor commands) are dropped from the subscription, so the run stops sending them.
    connect_timeout_s : float, default 20.0
        Seconds to wait for a first participant of the run.
    log : callable, optional
        Takes one message (str); default prints to stderr.

    Returns
    -------
    int
        0 (also after Ctrl-C: a clean stop).

    Raises
    ------
    AosimError
        On bad input, a run not found or not reachable, or a Rerun server that cannot start.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    _check_args(mode, target, duration_s, image_hz)
    run_id, name, endpoints, info = _resolve(run, endpoints)
    trust = client_session_trust(run_id, info)  # the run's client credential (docs/security.md)
    if keep_serving is None:
        keep_serving = mode == "serve-web"
    rr = import_rerun()
    stats = Stats()
    stop, pause = threading.Event(), threading.Event()
    server = bus = None
    rec = rr.RecordingStream("aosim", recording_id=str(uuid.uuid4()))
    t0, cpu0 = time.monotonic(), time.process_time()
    with Guard(stop, pause) as guard:
        try:
            where, server = open_sink(rec, mode, target, bind, grpc_port, web_port, memory_limit, log)
            rec.send_recording_name(f"{name} ({run_id})")
            rec.log("run", rr.TextDocument(f"run {run_id} ({name}), bus {', '.join(endpoints)}"), static=True)
            intake = Intake(keys.view_prefix(), image_hz, stats)
            drawing = Drawing(rr, rec, stats, image_hz)
            # shared memory with the run's processes on this host (Zenoh falls back to the network for
            # other hosts): a 256 KiB view frame then costs its publisher ~0.1 ms instead of ~0.25 ms
            # over loopback TCP, and the viewer no socket reads
            bus = Attachment(run_id, endpoints, shm=True, trust=trust)
            following = Following(bus, intake, all_outputs, log)
            log(f"aosim view: run {run_id} ({name}) on {', '.join(endpoints)}; {where}")
            _follow(
                intake,
                drawing,
                following,
                _RunEnd(bus, run_id, connect_timeout_s, t0, log),
                stop,
                pause,
                stats,
                t0,
                duration_s,
                keep_serving,
                log,
            )
            # drain what already arrived, then flush everything to the sink
            _log_arrivals(intake, drawing, stats)
            _guarded(stats, drawing.flush_scalars)
        finally:
            if bus is not None:
                bus.close()
            _close_recording(rec)
            stop_server(server)
        why = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}.get(guard.signalled, "")
        cpu = time.process_time() - cpu0
        log(
            f"aosim view: stopped{' on ' + why if why else ''} after {time.monotonic() - t0:.1f} s "
            f"(viewer CPU {cpu:.1f} s)\n" + stats.report()
        )
    return 0


def _close_recording(rec) -> None:
    try:
        rec.flush(timeout_sec=10.0)
    except Exception:
        pass
    try:
        rec.disconnect()
    except Exception:
        pass


def _log_arrivals(intake: Intake, drawing: Drawing, stats: Stats) -> None:
    """Log what the Zenoh thread queued: every scalar frame, the latest of each image."""
    series, slots = intake.take()
    for rel, data in series:
        _guarded(stats, drawing.series, rel, data)
    for rel, data in slots.items():
        _guarded(stats, drawing.image, rel, data)


def _guarded(stats: Stats, fn, *args) -> None:
    try:
        fn(*args)
    except frames.FrameError:
        stats.malformed += 1
    except Exception as exc:  # a bad frame must never stop the viewer
        stats.errors[type(exc).__name__] += 1
        if stats.first_error is None:
            stats.first_error = f"{type(exc).__name__}: {exc}"
