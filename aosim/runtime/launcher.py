"""`aosim up`: start every process of this host, watch them, collect the summary.

Ctrl-C (SIGINT) asks every process to stop at the next iteration boundary; each writes its outputs
and reports; stragglers are terminated after a grace period. A service that fails stops the run
within seconds with a message naming it. No process outlives the launcher.

The manifest is compiled once, here, into the run's plan (``aosim.compose.plan``), which every
worker process receives. A distributed run is watched by parts with one job each: a
:class:`RunWatcher` (what the processes said: events, errors, who is done or lost), a
:class:`RunProgress` (their iteration stamps: progress line, iteration times, run status), a
:class:`StatusServer` (the primary launcher answers the run's status and pushes it to clients that
follow it) and :class:`Workers` (the processes of this host: started, polled, stopped).
"""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from aosim.atomic_files import write_json_atomic
from aosim.compose.handoff import write_parts
from aosim.compose.manifest import load_manifest
from aosim.compose.plan import Plan, compile_plan
from aosim.control.queryables import answer, attach_control, pack
from aosim.compose.plausibility import check_run
from aosim.control.registry import (
    certificates_beside,
    create_isolation,
    given_certificates,
    create_trust,
    participant_session_trust,
    register,
    remove_trust,
    unregister,
)
from aosim.control.run_status import RunStatus
from aosim.errors import AosimError
from aosim.runtime import checkpoint, orphan, zygote
from aosim.runtime.interrupt import Interrupt, Interrupted, with_unfinished_setups
from aosim.runtime.progress import Progress
from aosim.runtime.scheduler import ProcessRunner
from aosim.runtime.stamps import Completion
from aosim.runtime.summary import build_summary
from aosim.runtime.timing import Durations
from aosim.runtime.watchdog import StallWatchdog, lost_message
from aosim.transport import keys
from aosim.transport.bus import Bus, free_ports, unpack_msg
from aosim.transport.lane import remove_segments, segment_name
from aosim.transport.member import Member
from aosim.transport.session_plan import (
    host_tls,
    listen_address,
    ownership,
    plan as session_plan,
    this_host,
    used_hosts,
)

GRACE_S = 10.0
STAMPS_RING = 1 << 12  # stamp batches held between two reads (~80 s of scao-8m's five processes)
STATUS_PUSH_S = 0.1  # how often the run's status goes out to the clients that follow it (run_status.py)
WATCH_S = 0.05  # the launcher's watch loop period


@dataclasses.dataclass
class RunResult:
    """Outcome of one run, as `launch` returns it.

    Parameters
    ----------
    status : str
        ``"completed"``, ``"stopped"`` or ``"failed"``.
    summary : dict
        The run's summary (what ``summary.json`` holds, ``aosim.runtime.summary.build_summary``).
    out_dir : pathlib.Path
        Folder of the run's outputs.
    error : str or None, default None
        The error message of a failed run.
    """

    status: str  # completed | stopped | failed
    summary: dict
    out_dir: Path
    error: str | None = None


def launch(
    manifest_path,
    out_dir,
    overrides=(),
    iterations=None,
    single_process=False,
    host=None,
    run_id=None,
    progress=True,
    log=None,
    credential=None,
    allow_implausible=False,
    *,
    attach: bool = True,
    resume: bool = False,
) -> RunResult:
    """Run a manifest; return when the run has completed, stopped or failed.

    Parameters
    ----------
    manifest_path : str or pathlib.Path or None
        The compose manifest (TOML). None only with ``resume=True``: the run's own manifest.
    out_dir : str or pathlib.Path
        Folder of the run's outputs (created if missing).
    overrides : sequence of str, optional
        ``key=value`` overrides of manifest entries.
    iterations : int, optional
        Shorthand for the override ``run.iterations=N``.
    single_process : bool, default False
        Run every stage in this process instead of one worker process per manifest process.
    host : str, optional
        This host's name in the manifest (``aosim.transport.session_plan.this_host``); needed
        (``--host``) when the services span hosts.
    run_id : str, optional
        The run's bus id; default `default_run_id`.
    progress : bool, default True
        Show the progress line.
    log : callable, optional
        Takes one message (str); default prints to stderr.
    credential : str or pathlib.Path, optional
        A credential file for the run's bus (docs/security.md; a new one is made when None).
    allow_implausible : bool, default False
        Run physics that plausibility.py would refuse as implausible.
    attach : bool, default True
        False (single process only): no bus at all, so nothing can attach (no control client, no
        viewer, not in the registry); the stages run as they would otherwise.
    resume : bool, default False
        Continue the run whose outputs are in ``out_dir`` from its newest complete checkpoint
        (``aosim.runtime.checkpoint``); ``manifest_path`` None takes the run's manifest and
        overrides from its record, else they must give the same manifest content.

    Returns
    -------
    RunResult
        Final status, summary, output folder and error message.

    Raises
    ------
    AosimError
        For a bad manifest or override, an implausible run, ``bus.auth`` across hosts without a
        credential, or ``attach=False`` without ``single_process=True``.
    KeyboardInterrupt
        When SIGINT/SIGTERM arrives before anything started (`aosim up` exits 130).
    """
    overrides = list(overrides)
    if iterations is not None:
        overrides.append(f"run.iterations={int(iterations)}")
    # SIGINT/SIGTERM from here on stop the run cleanly (interrupt.py), whatever phase it is in
    with Interrupt() as intr:
        try:
            with intr.raising():
                record = point = None
                if resume:
                    record = checkpoint.read_record(out_dir)
                    if manifest_path is None:  # the run's own; anything given on top makes another manifest (refused)
                        manifest_path, overrides = record["manifest"], [*record["overrides"], *overrides]
                manifest = load_manifest(manifest_path, overrides)
                check_run(manifest, allow_implausible, out_dir)  # refused before anything starts (plausibility.py)
                if record is not None:
                    point = checkpoint.find_resume(out_dir, manifest, record)
                    checkpoint.discard_after(out_dir, point.iteration)
                    # the calibration length of the run as it started (a cache written since would shorten it)
                    plan = compile_plan(manifest, calibration=point.calibration)
                else:
                    plan = compile_plan(manifest)
                    checkpoint.clear(out_dir)  # an earlier run's checkpoints in this folder are not this run's
                    if manifest.run.checkpoint_every:
                        checkpoint.start_record(
                            out_dir,
                            manifest,
                            manifest_path,
                            overrides,
                            plan,
                            "single-process" if single_process else "distributed",
                        )
        except Interrupted:
            raise KeyboardInterrupt from None  # nothing started, nothing to write: `aosim up` exits 130
        return _launch(
            manifest,
            plan,
            manifest_path,
            out_dir,
            overrides,
            single_process,
            host,
            run_id,
            progress,
            log,
            credential,
            attach,
            point,
        )


def _launch(
    manifest,
    plan,
    manifest_path,
    out_dir,
    overrides,
    single_process,
    host,
    run_id,
    progress,
    log,
    credential,
    attach,
    point,
) -> RunResult:
    run_id = run_id or default_run_id(manifest)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    orphan.clear(out_dir)  # results of workers whose launcher died here before (orphan.py)
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    if manifest.bus.auth and credential is None and len(used_hosts(manifest)) > 1 and not single_process:
        raise AosimError(
            f"{manifest.path}: bus.auth: services span hosts, so every host's launcher needs the "
            f"same credential: pass --credential FILE (make one with `aosim credential FILE`)"
        )
    if (
        manifest.bus.isolate_participants
        and credential is not None
        and len(used_hosts(manifest)) > 1
        and not single_process
        and given_certificates(credential) is None
    ):
        raise AosimError(
            f"{manifest.path}: bus.isolate_participants: services span hosts, so the run's certificates "
            f"are made once for all hosts, beside the credential ({certificates_beside(credential)} is "
            f"missing): make them with `aosim credential FILE --isolation MANIFEST` (the same --set as "
            f"the run) and copy FILE and its .pki folder to every host"
        )
    if single_process:
        return _run_single(manifest, plan, run_id, out_dir, progress, log, attach, credential, point)
    if not attach:
        raise AosimError("attach=False needs single_process=True: processes meet on the bus")
    return _run_distributed(
        manifest, plan, manifest_path, overrides, run_id, out_dir, host, progress, log, credential, point
    )


def _trust_files(manifest, run_id, host, credential) -> dict | None:
    """Return this host's credential files of the run (registry.create_trust), None with ``bus.auth = false``."""
    return create_trust(run_id, host, credential) if manifest.bus.auth else None


def _isolation(manifest, run_id, host, participants, credential) -> dict | None:
    """``bus.isolate_participants``: the run's certificates and access control (registry.create_isolation).

    Across hosts the certificates made beside the credential (``aosim credential FILE --isolation``;
    _launch checks they are there); on one host this launcher makes fresh ones.
    """
    if not manifest.bus.isolate_participants:
        return None
    local = {p.name: listen_address(manifest, host) for p in participants if p.host == host}
    given = given_certificates(credential) if len(used_hosts(manifest)) > 1 else None
    return create_isolation(run_id, host, ownership(manifest, participants), local, given)


def _trust_registration(files: dict | None) -> dict:
    return {"auth": files is not None, "client_credential": files["client"] if files else None}


def default_run_id(manifest) -> str:
    """Return the default run id of a manifest.

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The run's manifest.

    Returns
    -------
    str
        ``name-xxxxxx`` on one host, so two runs of one manifest never share bus keys or
        segments; the bare name when services span hosts (every host's launcher must derive the
        same id).
    """
    if len(used_hosts(manifest)) > 1:
        return manifest.run.name
    return f"{manifest.run.name}-{secrets.token_hex(3)}"


# ------------------------------------------------------------------ one process
class _StopBeforeLoop(Exception):
    """Set-up was interrupted: the run stops before its first iteration."""


class _LoopTimes:
    """Time every loop iteration (not calibration) of a single-process run and drive the progress line.

    ``on_iteration`` is the runner's callback; wall times in milliseconds.
    """

    def __init__(self, runner, plan: Plan, bar: Progress, interrupt: threading.Event):
        self.runner, self.calibration, self.bar, self.interrupt = runner, plan.calibration, bar, interrupt
        self.iteration_ms = Durations()
        self.previous = time.perf_counter()  # when the last iteration ended (or the loop started)

    def start(self) -> None:
        self.previous = time.perf_counter()

    def on_iteration(self, k: int) -> None:
        t = time.perf_counter()
        if k >= self.calibration:
            self.iteration_ms.add((t - self.previous) * 1e3)
        self.previous = t
        self.bar.update(k + 1)
        if self.interrupt.is_set():
            self.runner.request_stop()


def _run_single(
    manifest,
    plan: Plan,
    run_id,
    out_dir,
    progress,
    log,
    attach: bool = True,
    credential=None,
    point: checkpoint.ResumePoint | None = None,
) -> RunResult:
    runner = ProcessRunner(manifest, [s.name for s in manifest.services], run_id, out_dir, log=log, plan=plan)
    bus = None
    if attach:
        host = used_hosts(manifest)[0]
        endpoint = (
            f"{'tls' if manifest.bus.tls else 'tcp'}/{manifest.bus.listen_address}:"
            f"{free_ports(1, manifest.bus.listen_address)[0]}"
        )
        files = _trust_files(manifest, run_id, host, credential)
        try:
            bus = Bus(
                run_id,
                [endpoint],
                [],
                shm=manifest.bus.shm,
                shm_pool_bytes=manifest.bus.shm_pool_mib << 20,
                lease_ms=manifest.bus.lease_ms,
                trust=participant_session_trust(files, host_tls(manifest, host)),
            )
        except BaseException:
            unregister(run_id)
            raise
        register(
            run_id,
            manifest.run.name,
            [endpoint],
            out_dir,
            {"placement": "single-process", **_trust_registration(files)},
        )
    bar = Progress(manifest.run.name, plan.total_iterations, enabled=progress, calibration=plan.calibration)
    t_start = time.perf_counter()
    status, error, results = "completed", None, {}
    # a signal asks the runner to stop at once, not only after the next iteration: a held (paused) run
    # finishes no iteration, and must still stop on Ctrl-C
    with Interrupt(on_signal=runner.request_stop) as intr:
        times = _LoopTimes(runner, plan, bar, intr.event)
        try:
            try:
                with intr.raising():  # a stage's long set-up is cut short by Ctrl-C/SIGTERM
                    runner.setup()
            except Interrupted:
                raise _StopBeforeLoop() from None
            if point is not None:
                checkpoint.restore_runner(runner, point.path, point.iteration)
            if bus is not None:
                runner.attach(bus, progress=False)
                attach_control(runner, bus, manifest, out_dir, log, serve_run_status=True)
            times.start()
            results = runner.run(on_iteration=times.on_iteration)
            status = next(iter(results.values()))["status"] if results else "completed"
        except _StopBeforeLoop:
            status, results = "stopped", with_unfinished_setups(runner.local, runner.finish("stopped"))
        except AosimError as exc:
            status, error = "failed", str(exc)
            log(f"run failed: {error}")
            try:
                results = runner.finish("failed")
            except Exception as fexc:
                log(f"could not write partial outputs: {fexc}")
        finally:
            runner.close()
            bar.close()
            if bus is not None:
                bus.close()
                unregister(run_id)
    summary = build_summary(
        manifest,
        plan,
        run_id,
        results,
        times.iteration_ms,
        status,
        "single-process",
        time.perf_counter() - t_start,
        error,
    )
    if point is not None:
        summary["run"]["resumed_from_iteration"] = point.iteration
    write_json_atomic(out_dir / "summary.json", summary)
    return RunResult(status, summary, out_dir, error)


# ------------------------------------------------------------ several processes
class RunWatcher:
    """Collect what the run's processes said: results, errors, who is done or lost, a stop request.

    Sources are events on the bus, vanished tokens and exits seen here; the errors keep the first
    one per participant. Fed from Zenoh's threads and the watch loop; every method takes the lock.

    Parameters
    ----------
    processes : dict of str to list of str, or iterable of str
        The run's processes (``manifest.processes``: process -> its services); a final or error
        event then carries results only for the services of the process that sent it. Given names
        only, results are not checked.
    """

    def __init__(self, processes):
        self.processes = list(processes)
        # process -> its services: a process reports results for its own services only
        self.services = {p: set(s) for p, s in processes.items()} if isinstance(processes, dict) else None
        self.rejected = 0  # results a process sent for services of another
        self.results: dict = {}
        self.errors: list[str] = []
        self.done: set[str] = set()
        self.lost: set[str] = set()
        self.stop_reason: str | None = None
        self.lock = threading.Lock()
        # why a participant left the bus before it was done (the launcher sets one that looks at its
        # own children: "not responding" or "gone", watchdog.lost_message)
        self.describe_lost = lambda name: "vanished from the bus before finishing (crashed or cut off)"

    def on_event(self, msg: dict) -> None:
        """Take one event of a process (``final``, ``error`` or ``done``).

        Parameters
        ----------
        msg : dict
            The unpacked event: ``type``, ``process`` and, for ``final``/``error``, ``results``
            (and ``message``).
        """
        with self.lock:
            if msg.get("type") in ("final", "error"):
                self.results.update(self._own_results(msg))
            if msg.get("type") == "error":
                self.errors.append(f"{msg.get('process')}: {msg.get('message')}")
            if msg.get("type") == "done" and isinstance(msg.get("process"), str):  # (names are strings)
                self.done.add(msg["process"])

    def _own_results(self, msg: dict) -> dict:
        results = msg.get("results") or {}
        if not isinstance(results, dict):
            return {}
        if self.services is None:
            return results
        mine = self.services.get(str(msg.get("process")), set())
        own = {k: v for k, v in results.items() if k in mine}
        if len(own) < len(results):
            self.rejected += 1
            print(
                f"[launcher] rejected results of {sorted(set(results) - mine)[:5]} sent by "
                f"{str(msg.get('process'))[:64]!r} (not its services)",
                file=sys.stderr,
                flush=True,
            )
        return own

    def on_lost(self, name: str) -> None:
        """Record a participant that left the bus; an error unless it was done or had one already.

        Parameters
        ----------
        name : str
            The participant's name.
        """
        what = self.describe_lost(name)
        with self.lock:
            self.lost.add(name)
            if name not in self.done and not self._has_error(name):
                self.errors.append(f"{name}: {what}")

    def on_stop(self, reason: str) -> None:
        """Record a stop request.

        Parameters
        ----------
        reason : str
            Why the run is asked to stop.
        """
        self.stop_reason = reason

    def _has_error(self, name: str) -> bool:
        return any(e.startswith(f"{name}:") for e in self.errors)

    def add_errors(self, found: list[tuple[str, str]]) -> list[str]:
        """Record errors but for participants with an error already.

        Parameters
        ----------
        found : list of tuple of (str, str)
            ``(participant, what)`` pairs.

        Returns
        -------
        list of str
            The errors recorded now, as ``"participant: what"``.
        """
        with self.lock:
            new = [f"{name}: {what}" for name, what in found if not self._has_error(name)]
            self.errors.extend(new)
        return new

    def is_done(self, name: str) -> bool:
        """Tell whether a process said it is done.

        Parameters
        ----------
        name : str
            The process's name.

        Returns
        -------
        bool
            True once its ``done`` event arrived.
        """
        with self.lock:
            return name in self.done

    def finished(self) -> bool:
        """Tell whether every process said it is done.

        Returns
        -------
        bool
            True when every process sent ``done``.
        """
        with self.lock:
            return set(self.processes) <= self.done

    def failed(self) -> bool:
        """Tell whether any error was recorded.

        Returns
        -------
        bool
            True when there is at least one error.
        """
        with self.lock:
            return bool(self.errors)

    def alive(self, ready: set[str]) -> list[str]:
        """Return the processes ready and neither done nor lost.

        Parameters
        ----------
        ready : set of str
            Participants that announced they are ready.

        Returns
        -------
        list of str
            Those processes, in manifest order.
        """
        with self.lock:
            return [p for p in self.processes if p in ready and p not in self.done and p not in self.lost]

    def outcome(self, status: str) -> tuple[str, str | None]:
        """Return the final status and error message given what the watch loop decided.

        Parameters
        ----------
        status : str
            The watch loop's status: ``"completed"``, ``"stopped"`` or ``"failed"``.

        Returns
        -------
        status : str
            ``"failed"`` when any error was recorded, ``"stopped"`` for a completed run whose
            results say it was stopped (through the control plane), else ``status``.
        error : str or None
            The errors joined by ``"; "``, None without errors.
        """
        with self.lock:
            errors = list(self.errors)
            stopped = any(r.get("status") == "stopped" for r in self.results.values())
        if errors:
            return "failed", "; ".join(errors)
        if status == "completed" and stopped:
            return "stopped", None  # stopped through the control plane
        return status, None


class RunProgress:
    """Follow the processes' iteration stamps and hold states.

    Stamps (``stamps/<process>``, read from a polled ring) tell which iterations are complete (the
    progress line, the summary's iteration times); with the hold states they make the run's status
    (``run_status.py``). Read by the watch loop and by status queries, under one lock.

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The run's manifest.
    plan : aosim.compose.plan.Plan
        The run's plan (calibration length, total iterations).
    member : aosim.transport.member.Member
        This launcher's bus membership.
    watcher : RunWatcher
        What the processes said (who is alive).
    """

    def __init__(self, manifest, plan: Plan, member: Member, watcher: RunWatcher):
        self.member, self.watcher = member, watcher
        self.completion = Completion(
            list(manifest.processes), first_timed=plan.calibration, total=plan.total_iterations
        )
        self.run_status = RunStatus(manifest.processes, plan.calibration, plan.total_iterations)
        self.lock = threading.Lock()
        # each process sends its iterations' finish times every 0.1 s (stamps.py): read them every 50 ms
        self._drain = member.bus.subscribe_polled_keyed(STAMPS_RING, keys.stamps(keys.ANY))

    def take(self) -> None:
        """Fold in the stamps that arrived."""
        with self.lock:
            for key, data in self._drain():
                msg = unpack_msg(data) or {}
                if not self.member.owned(key, msg):
                    continue
                p = self.completion.add(msg)
                if p is not None and msg["t"] and isinstance(msg["t"][0], float):
                    self.run_status.started(p, msg["k0"], msg["t"][0])

    def done_through(self) -> int:
        """Return the last iteration every process has finished.

        Returns
        -------
        int
            That iteration index; -1 when none.
        """
        with self.lock:
            return self.completion.done_through()

    def on_state(self, key: str, data: bytes) -> None:
        """Take a process's hold state (``ctlstate/<process>``).

        Parameters
        ----------
        key : str
            The key it came on, relative to the run: the message must name its process.
        data : bytes
            The packed message.
        """
        msg = unpack_msg(data) or {}
        if self.member.owned(key, msg):
            with self.lock:
                self.run_status.on_state(msg)

    def status(self) -> list[dict]:
        """Return one status for the whole run, from what this launcher follows anyway.

        Returns
        -------
        list of dict
            The run's status snapshot (``run_status.RunStatus.snapshot``).
        """
        self.take()
        with self.member.lock:
            ready = set(self.member.ready)
        alive = self.watcher.alive(ready)
        with self.lock:
            return self.run_status.snapshot(alive, self.completion.last_k)


class StatusServer:
    """Serve the run's status on the primary host.

    Answers ``ctl/_status`` and, while a client follows the run's status (``Simulation.status``
    polling), pushes it every STATUS_PUSH_S seconds: one put serves every such client, and no
    query wakes a process of the run.

    Parameters
    ----------
    bus : aosim.transport.bus.Bus
        The launcher's bus session.
    progress : RunProgress
        Where the status comes from.
    log : callable
        Takes one message (str).
    """

    def __init__(self, bus: Bus, progress: RunProgress, log):
        self.progress, self.log = progress, log
        bus.subscribe_keyed(progress.on_state, keys.ctlstate(keys.ANY))
        bus.queryable(lambda data: answer(data, self._reply), keys.ctl_status())
        self._pub = bus.best_effort_publisher(keys.status())
        self._bus = bus
        self._next = 0.0
        self.failures = 0

    def _reply(self, req: dict) -> list[dict]:
        if req["verb"] != "status":
            raise AosimError(f"unknown verb {req['verb']!r} on {keys.STATUS_TARGET}: expected status")
        return self.progress.status()

    def push_if_due(self) -> None:
        """Push the status if STATUS_PUSH_S seconds have passed and a client follows it."""
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + STATUS_PUSH_S
        try:
            if self._bus.matched(self._pub):
                self._pub.put(pack({"ok": True, "result": self.progress.status()}))
        except Exception as exc:  # a client that finds no fresh push asks ctl/_status instead
            self.failures += 1
            if self.failures == 1:
                self.log(f"status push failed (clients will query instead): {type(exc).__name__}: {exc}")


class Workers:
    """Manage the worker processes of this host: started with the plan, polled for exits, stopped.

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The run's manifest.
    watcher : RunWatcher
        Where exits with an error are recorded.
    member : aosim.transport.member.Member
        This launcher's bus membership (who is still setting up).
    """

    def __init__(self, manifest, watcher: RunWatcher, member: Member):
        self.manifest, self.watcher, self.member = manifest, watcher, member
        self.children: dict[str, subprocess.Popen | zygote.ZygoteChild] = {}
        self.zygote: zygote.Zygote | None = None
        self.stopping = False  # we asked them to stop (SIGTERM): an exit by that signal is no error

    def start(self, processes: list[str], cfg: dict) -> None:
        """Start one worker per process, forked from a zygote where enabled.

        Parameters
        ----------
        processes : list of str
            This host's processes.
        cfg : dict
            What every worker gets (``worker.main``) but its own ``process``, which goes right
            after ``overrides`` (tools find a run's workers by ``"process": ...`` then
            ``"run_id": ...``).
        """
        env = dict(os.environ)
        env.setdefault("MALLOC_ARENA_MAX", "2")
        argvs = {
            p: [
                sys.executable,
                "-m",
                "aosim.runtime.worker",
                json.dumps({"manifest": cfg["manifest"], "overrides": cfg["overrides"], "process": p, **cfg}),
            ]
            for p in processes
        }
        if processes and zygote.enabled(self.manifest):  # imports paid once, then forked (zygote.py)
            self.zygote = zygote.Zygote(zygote.modules_for(self.manifest, processes), list(argvs.values()), env)
        for p, argv in argvs.items():
            # own session: a terminal Ctrl-C reaches the launcher only, which stops everyone in order
            self.children[p] = (
                self.zygote.spawn(p, argv)
                if self.zygote is not None
                else subprocess.Popen(argv, start_new_session=True, env=env)
            )

    def check_exits(self) -> None:
        """Record an error for each worker that exited with an error before saying it was done."""
        for p, child in self.children.items():
            rc = child.poll()
            if rc is None or rc == 0 or self.watcher.is_done(p):
                continue
            if self.stopping and rc in (-signal.SIGTERM, -signal.SIGKILL):
                continue  # e.g. still starting Python when the stop came: it had nothing to write
            in_setup = p in self.member.setting_up()
            self.watcher.add_errors(
                [
                    (
                        p,
                        f"{'gone during set-up: ' if in_setup else ''}process exited with "
                        f"{'signal ' + str(-rc) if rc < 0 else 'code ' + str(rc)}"
                        f" (services {', '.join(self.manifest.processes[p])})"
                        + (f"; last phase: {self.member.last_phase(p)}" if in_setup else ""),
                    )
                ]
            )

    def all_exited(self) -> bool:
        """Tell whether every worker has exited.

        Returns
        -------
        bool
            True when no worker is running.
        """
        return all(c.poll() is not None for c in self.children.values())

    def terminate(self) -> None:
        """Send SIGTERM to every worker still running (an exit by that signal is then no error)."""
        self.stopping = True
        for child in self.children.values():
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        """Kill every worker still running."""
        self.stopping = True
        for child in self.children.values():
            if child.poll() is None:
                child.kill()

    def reap(self) -> None:
        """Kill and wait for every worker, then close the zygote."""
        self.kill()
        for child in self.children.values():
            child.wait()
        if self.zygote is not None:
            self.zygote.close()


class _StartUp:
    """Watch the start-up phase of the watch loop.

    The progress line says who is setting up, and a participant still setting up is an error only
    when gone or silent (member.py), or when the manifest bounds the wait (run.start_timeout_s).
    """

    def __init__(
        self, manifest, member: Member, watcher: RunWatcher, bar: Progress, n_participants: int, t_start: float, log
    ):
        self.manifest, self.member, self.watcher, self.bar, self.log = manifest, member, watcher, bar, log
        self.n = n_participants
        self.t_start = t_start  # time.perf_counter() when the launcher started the run
        self.starting = True  # until every participant is ready (or done)

    def check(self) -> None:
        waiting = self.member.setting_up()
        if not waiting:
            self.starting = False
            self.bar.setup_done(self.n)
            return
        found = self.member.setup_problems(self.manifest.run.setup_silence_s)
        limit = self.manifest.run.start_timeout_s
        if limit is not None and time.perf_counter() - self.t_start >= limit:
            found.append(
                (
                    "start-up",
                    f"not finished within run.start_timeout_s = {limit:g} s "
                    f"({self.manifest.path}); still setting up: {self.member.waiting_summary()}",
                )
            )
        for e in self.watcher.add_errors(found):  # now, not only in the final line: the run takes a while to stop
            self.log(f"start-up failed: {e}")
        self.bar.setup([(w, self.member.last_phase(w)) for w in waiting], self.n - len(waiting), self.n)


def _watch(
    workers: Workers,
    watcher: RunWatcher,
    progress: RunProgress,
    status_server: StatusServer | None,
    startup: _StartUp,
    member: Member,
    bar: Progress,
) -> str:
    """Watch the run until it ends; return "completed", "stopped" or "failed".

    It ends when every process has finished, or the run was stopped or failed and its processes
    have exited (terminated after GRACE_S seconds).
    """
    status, stopping_since = "completed", None
    watchdog = StallWatchdog(startup.manifest, member, watcher, progress, workers.children)
    with Interrupt() as intr:
        while True:
            time.sleep(WATCH_S)
            progress.take()
            if status_server is not None:
                status_server.push_if_due()
            k_min = progress.done_through()
            finished, failed = watcher.finished(), watcher.failed()
            if startup.starting and stopping_since is None:
                startup.check()
            if not startup.starting:
                bar.update(k_min + 1)
                if stopping_since is None:
                    for e in watcher.add_errors(watchdog.check()):
                        startup.log(f"stalled: {e}")
            workers.check_exits()
            if finished and workers.all_exited():
                return status
            if (failed or intr.event.is_set() or watcher.stop_reason) and stopping_since is None:
                stopping_since = time.monotonic()
                status = "failed" if failed else "stopped"
                member.request_stop("failure" if failed else "interrupted")
                workers.terminate()
            if stopping_since is not None:
                if workers.all_exited() and (finished or time.monotonic() - stopping_since > 2.0):
                    return status
                if time.monotonic() - stopping_since > GRACE_S:
                    workers.kill()
                    return status


def _run_distributed(
    manifest,
    plan: Plan,
    manifest_path,
    overrides,
    run_id,
    out_dir,
    host,
    progress,
    log,
    credential=None,
    point: checkpoint.ResumePoint | None = None,
) -> RunResult:
    host = this_host(manifest, host)
    participants = session_plan(manifest)
    primary = used_hosts(manifest)[0] == host
    watcher = RunWatcher(manifest.processes)
    trust_files = _trust_files(manifest, run_id, host, credential)
    tls = host_tls(manifest, host)
    try:
        isolation = _isolation(manifest, run_id, host, participants, credential)
        member = Member(
            run_id,
            f"launcher-{host}",
            participants,
            manifest.bus,
            on_event=watcher.on_event,
            on_lost=watcher.on_lost,
            on_stop=watcher.on_stop,
            trust=participant_session_trust(trust_files, tls, isolation, f"launcher-{host}"),
        )
    except BaseException:
        unregister(run_id) if primary else remove_trust(run_id, host)
        raise
    run_progress = RunProgress(manifest, plan, member, watcher)
    status_server = None
    if primary:
        status_server = StatusServer(member.bus, run_progress, log)
        register(
            run_id,
            manifest.run.name,
            [p.endpoint for p in participants],
            out_dir,
            {"placement": "distributed", **_trust_registration(trust_files), "isolation": isolation},
        )
    t_start = time.perf_counter()
    bar = Progress(manifest.run.name, plan.total_iterations, enabled=progress, calibration=plan.calibration)
    workers = Workers(manifest, watcher, member)
    watcher.describe_lost = lambda name: lost_message(name, workers.children.get(name), manifest.bus.lease_ms)
    plan_dir = Path(tempfile.mkdtemp(prefix=f"aosim-plan-{run_id}-"))  # mode 0700
    status = "failed"
    try:
        plan_file = plan_dir / "plan.bin"
        plan_file.write_bytes(plan.to_bytes())
        mine = [p for p in manifest.processes if manifest.process_host(p) == host]
        write_parts(manifest, mine, plan_dir)  # a worker imports its own stages' code only (handoff.py)
        workers.start(
            mine,
            {
                "manifest": str(manifest_path),
                "overrides": overrides,
                "run_id": run_id,
                "out_dir": str(out_dir),
                "plan": str(plan_file),
                "parts": str(plan_dir),
                "participants": [dataclasses.asdict(x) for x in participants],
                # so the worker joins the bus (and heartbeats) before it loads the manifest
                "bus": dataclasses.asdict(manifest.bus),
                "setup_silence_s": manifest.run.setup_silence_s,
                # paths of owner-only files, never the passwords themselves (argv is public)
                "trust": trust_files,
                "tls": dataclasses.asdict(tls) if tls else None,
                "isolation": isolation,  # paths: each worker takes its own certificate there
                "resume": {"dir": str(point.path), "iteration": point.iteration} if point else None,
            },
        )
        member.announce_ready()
        status = _watch(
            workers,
            watcher,
            run_progress,
            status_server,
            _StartUp(manifest, member, watcher, bar, len(participants), t_start, log),
            member,
            bar,
        )
    finally:
        bar.close()
        workers.reap()
        shutil.rmtree(plan_dir, ignore_errors=True)
        try:
            run_progress.take()  # the last iterations' reports
        except Exception:
            pass
        try:
            member.event("done")  # so other hosts' launchers do not take our leaving for a crash
        finally:
            member.close()
            if primary:
                unregister(run_id)
            else:
                remove_trust(run_id, host)
        remove_segments(lane_segments(manifest, run_id))
    status, error = watcher.outcome(status)
    if error:
        log(f"run failed: {error}")
    placement = "; ".join(f"{p}@{manifest.process_host(p)}: {'+'.join(s)}" for p, s in manifest.processes.items())
    summary = build_summary(
        manifest,
        plan,
        run_id,
        watcher.results,
        run_progress.completion.iteration_ms,
        status,
        placement,
        time.perf_counter() - t_start,
        error,
    )
    if point is not None:
        summary["run"]["resumed_from_iteration"] = point.iteration
    if primary:
        write_json_atomic(out_dir / "summary.json", summary)
    return RunResult(status, summary, out_dir, error)


def lane_segments(manifest, run_id: str) -> list[str]:
    """Return the names of every zero-copy segment this run may create (to clean up after a crash).

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The run's manifest.
    run_id : str
        The run's bus id.

    Returns
    -------
    list of str
        One segment name per output port of every service.
    """
    return [segment_name(run_id, s.name, port) for s in manifest.services for port in s.cls.outputs]
