"""Membership of one participant in a run.

Liveliness, readiness barrier, set-up heartbeats, events and stop.

Start-up (docs/startup.md). While a worker sets up it publishes a heartbeat on ``setup/<process>``
every :func:`heartbeat_period` (0.5 s by default): ``{process, seq, phase, period_s}``, ``phase`` being
what it is doing ("setting up recon (1/1): measuring interaction matrix 120/400"). The barrier waits
for every participant with no fixed limit; one that is not ready yet is an error only when it is

* **gone**: its ``alive`` liveliness token vanished (its process died, or the link was cut and the
  Zenoh lease ran out) before it was done; decided LOST_GRACE_S after the token went, or
* **silent**: no heartbeat for ``run.setup_silence_s`` (60 s by default: 120 heartbeats missed in a
  row). Silence is counted only over time this participant itself was awake to hear (each check adds
  at most QUIET_TICK_CAP_S), so a watcher that was starved for a minute does not then call everyone
  silent. One never heard from at all gets max(silence, JOIN_GRACE_S): starting Python and opening
  the bus on a loaded host, or a second host's launcher started by hand, takes a while.

``run.start_timeout_s``, when set, bounds the whole wait.
"""

from __future__ import annotations

import sys
import threading
import time

from aosim.errors import BusError
from aosim.transport import keys
from aosim.transport.bus import Bus, unpack_msg
from aosim.transport.session_plan import connects, endpoint_of


LOST_GRACE_S = 3.0  # generous: on a loaded 2-core machine the done event can trail the token
JOIN_GRACE_S = 120.0  # silence allowed to a participant never heard from (see the module doc)
QUIET_TICK_CAP_S = 1.0  # the most one check adds to a participant's silence


def heartbeat_period(silence_s: float) -> float:
    """Return the seconds between set-up heartbeats: a tenth of the silence interval, 0.05 ... 0.5 s.

    Parameters
    ----------
    silence_s : float
        The silence that makes a participant an error (``run.setup_silence_s``), in seconds.

    Returns
    -------
    float
        The heartbeat period in seconds.

    Notes
    -----
    Measured here with 4 CPU hogs on 2 cores and the GIL busy in the main thread: gaps of at most
    0.53 s at a 0.5 s period, so 60 s of silence is ~100 times what load alone produced.
    """
    return min(0.5, max(0.05, silence_s / 10))


class Member:
    """Joins the run's bus as participant ``me`` and tracks the others.

    Parameters
    ----------
    run_id : str
        The run's bus name.
    me : str
        This participant's name (a process group, or the launcher).
    participants : list of Participant
        Every participant of the run, with its endpoint (:func:`aosim.transport.session_plan.plan`).
    bus_settings : BusSettings
        The manifest's ``[bus]`` (SHM, pool size in MiB, lease in ms).
    on_event : callable, optional
        ``on_event(msg: dict)`` receives every event, in Zenoh's thread.
    on_stop : callable, optional
        ``on_stop(reason: str)`` receives a stop request.
    on_lost : callable, optional
        ``on_lost(name: str)``: a participant whose liveliness vanished before it said it was done
        (a crash or a cut link).
    trust : Trust or None, optional
        The session's authentication and access control; None (default): an open bus.
    """

    def __init__(
        self, run_id: str, me: str, participants, bus_settings, on_event=None, on_stop=None, on_lost=None, trust=None
    ):
        self.me = me
        self.names = [p.name for p in participants]
        b = bus_settings
        self.bus = Bus(
            run_id,
            [endpoint_of(participants, me)],
            connects(participants, me),
            shm=b.shm,
            shm_pool_bytes=b.shm_pool_mib << 20,
            lease_ms=b.lease_ms,
            trust=trust,
        )
        self.ready: set[str] = set()  # participants whose ready token was ever seen
        self.ready_zid: dict[str, str] = {}  # participant -> its Zenoh session id
        self.done: set[str] = set()
        self.lock = threading.Condition()
        self.on_event, self.on_stop, self.on_lost = on_event, on_stop, on_lost
        self._closed = False
        self.phase: dict[str, tuple[str, float]] = {}  # participant -> (latest set-up phase, when heard)
        self.gone: set[str] = set()  # left the bus before it was done
        self._quiet: dict[str, float] = {n: 0.0 for n in self.names if n != me}  # s without a heartbeat
        self._last_tick = time.monotonic()
        self._beat_stop: threading.Event | None = None
        self._beat_thread: threading.Thread | None = None
        self._event_pub = self.bus.publisher(keys.event(me))
        self._stop_pub = self.bus.publisher(keys.stop())
        self.rejected = 0  # messages naming another participant than the one owning their key
        self.bus.subscribe_keyed(self._event, keys.event(keys.ANY))
        self.bus.subscribe(self._stop, keys.stop())
        self.bus.subscribe_keyed(self._heartbeat, keys.setup(keys.ANY))
        self.bus.watch_liveliness(self._ready, keys.ready(keys.ANY, keys.ANY))
        self.bus.watch_liveliness(self._alive, keys.alive(keys.ANY))
        self.bus.token(keys.alive(me))

    def owned(self, key: str, msg: dict) -> bool:
        """Check that a message names the process that owns the key it came on.

        With ``bus.isolate_participants`` only ``<process>`` can put on ``<kind>/<process>``, so a
        message there that names another process is a forgery: the caller drops it; it is logged
        here (the first 10, then every 1000th, on stderr) and counted in ``rejected``.

        Parameters
        ----------
        key : str
            The key it came on, relative to the run (``event/<process>``, ``stamps/<process>``, ...).
        msg : dict
            The decoded message; its ``process`` is checked.

        Returns
        -------
        bool
            True if ``msg["process"]`` is the key's last part.
        """
        owner = keys.last_part(key)
        if msg.get("process") == owner:
            return True
        self.rejected += 1
        if self.rejected <= 10 or self.rejected % 1000 == 0:
            print(
                f"[{self.me}] rejected message #{self.rejected} on {key}: it names "
                f"{str(msg.get('process'))[:64]!r}, not {owner!r}",
                file=sys.stderr,
                flush=True,
            )
        return False

    def _event(self, key: str, data: bytes) -> None:
        msg = unpack_msg(data)
        if not msg or not self.owned(key, msg):
            return
        if msg.get("type") == "done":
            with self.lock:
                process = msg.get("process")
                if isinstance(process, str):  # names are strings: a malformed event matches no one
                    self.done.add(process)
                self.lock.notify_all()
        if self.on_event:
            self.on_event(msg)

    def _heartbeat(self, key: str, data: bytes) -> None:
        msg = unpack_msg(data) or {}
        if not self.owned(key, msg):
            return
        name, phase = msg.get("process"), msg.get("phase")
        if name in self._quiet and isinstance(phase, str):
            with self.lock:
                self.phase[name] = (phase[:200], time.monotonic())
                self._quiet[name] = 0.0

    def _stop(self, data: bytes) -> None:
        msg = unpack_msg(data) or {}
        if self.on_stop:
            self.on_stop(str(msg.get("reason", "stop requested")))

    def _ready(self, key: str, alive: bool) -> None:
        # ready/<name>/<zid>. A token that goes away again is not un-ready: a quick participant may
        # pass the barrier, run and exit before a slower one has looked (its leaving is on_lost's job)
        name, zid = keys.ready_parts(key)
        if not alive:
            return
        with self.lock:
            self.ready.add(name)
            self.ready_zid[name] = zid
            self.lock.notify_all()

    def _alive(self, key: str, alive: bool) -> None:
        name = keys.last_part(key)
        if alive:
            return
        # the "done" event and the token's end travel on different subscriptions: give the event
        # a moment to arrive before calling a vanished participant lost
        # a daemon: a process that is done does not wait out the grace before it exits (after
        # close() the check does nothing anyway)
        timer = threading.Timer(LOST_GRACE_S, self._check_lost, args=(name,))
        timer.daemon = True
        timer.start()

    def _check_lost(self, name: str) -> None:
        with self.lock:
            gone_early = name in self.names and name not in self.done and name != self.me
            if gone_early:
                self.gone.add(name)
                self.lock.notify_all()
        if gone_early and self.on_lost and not self._closed:
            self.on_lost(name)

    def announce_ready(self) -> None:
        """Declare this participant's ready token (its subscribers are declared)."""
        self.bus.token(keys.ready(self.me, self.bus.zid()))

    def _missing(self) -> list[str]:
        """Return the participants not yet ready, or ready but not yet linked to this session directly.

        One that already said it is done counts (a stage that needs nothing from us may finish first).
        """
        linked = self.bus.peer_zids()
        with self.lock:
            return sorted(
                n
                for n in self.names
                if n not in self.done
                and (n not in self.ready or (n != self.me and self.ready_zid.get(n) not in linked))
            )

    def setting_up(self) -> list[str]:
        """Return the participants (not this one) that are neither ready nor done.

        Returns
        -------
        list of str
            Their names, in participant order.
        """
        with self.lock:
            return [n for n in self.names if n != self.me and n not in self.ready and n not in self.done]

    def last_phase(self, name: str) -> str:
        """Return what ``name`` last said it was doing, and how long ago.

        Parameters
        ----------
        name : str
            A participant.

        Returns
        -------
        str
            ``"<phase> (<n> s ago)"``, or "no word yet" before its first heartbeat.
        """
        with self.lock:
            heard = self.phase.get(name)
        if heard is None:
            return "no word yet"
        return f"{heard[0]} ({time.monotonic() - heard[1]:.0f} s ago)"

    def setup_problems(self, silence_s: float) -> list[tuple[str, str]]:
        """Return those still setting up that are gone or silent (see the module doc).

        Each call also advances their silence by the time since the last call (capped at
        QUIET_TICK_CAP_S).

        Parameters
        ----------
        silence_s : float
            Seconds without a heartbeat that make a participant silent (``run.setup_silence_s``);
            one never heard from gets max(silence_s, JOIN_GRACE_S).

        Returns
        -------
        list of tuple of (str, str)
            ``(participant, what is wrong)``.
        """
        now = time.monotonic()
        with self.lock:
            tick, self._last_tick = min(now - self._last_tick, QUIET_TICK_CAP_S), now
            for n in self._quiet:
                self._quiet[n] += tick
            quiet, heard, gone = dict(self._quiet), set(self.phase), set(self.gone)
        problems = []
        for n in self.setting_up():
            if n in gone:
                problems.append(
                    (
                        n,
                        f"gone during set-up: it left the bus (its process died or its link was "
                        f"cut); last phase: {self.last_phase(n)}",
                    )
                )
            elif n in heard and quiet[n] >= silence_s:
                problems.append(
                    (
                        n,
                        f"silent during set-up: no heartbeat for {quiet[n]:.1f} s (run.setup_silence_s"
                        f" = {silence_s:g}; alive but stopped, hung or starved); "
                        f"last phase: {self.last_phase(n)}",
                    )
                )
            elif n not in heard and quiet[n] >= max(silence_s, JOIN_GRACE_S):
                problems.append(
                    (
                        n,
                        f"never joined: no word from it for {quiet[n]:.0f} s (not started, or "
                        f"started where it cannot reach this participant)",
                    )
                )
        return problems

    def waiting_summary(self) -> str:
        """Return who is still setting up and their last phase.

        Returns
        -------
        str
            ``"name (phase), ..."``, or "none".
        """
        return ", ".join(f"{n} ({self.last_phase(n)})" for n in self.setting_up()) or "none"

    def wait_all_ready(
        self, timeout_s: float | None = None, abort=lambda: False, silence_s: float = 60.0, since: float | None = None
    ) -> None:
        """Wait at the start barrier until every participant is ready and directly linked.

        Every participant has declared its subscribers and is ready, and this session has its own
        link to each of them. Zenoh may relay a token through a third peer before the direct link
        exists; a participant that started on relayed tokens alone could run to completion while
        others, which never saw it, waited for ever. Participants that are already done count as
        ready (their frames went out after they saw our subscriptions).

        No limit by default: it waits as long as the others are alive and heartbeating.

        Parameters
        ----------
        timeout_s : float or None, optional
            Bound on the wait in seconds (``run.start_timeout_s``); None (default): no bound.
        abort : callable, optional
            ``abort() -> bool``, polled; True gives up.
        silence_s : float, optional
            Seconds of silence that make a participant an error (``setup_problems``); default 60.
        since : float or None, optional
            The time.monotonic() the timeout counts from (e.g. when this process started); None
            (default): now.

        Raises
        ------
        BusError
            Naming a participant that is gone or silent, when ``abort()`` is true, or when
            ``timeout_s`` passes.
        """
        deadline = None if timeout_s is None else (time.monotonic() if since is None else since) + timeout_s
        while True:
            missing = self._missing()
            if not missing:
                return
            if abort():
                raise BusError(f"{self.me}: start aborted while waiting for {missing}")
            problems = self.setup_problems(silence_s)
            if problems:
                raise BusError(f"{self.me}: " + "; ".join(f"participant {n} {what}" for n, what in problems))
            if deadline is not None and time.monotonic() >= deadline:
                raise BusError(
                    f"{self.me}: start-up not finished within run.start_timeout_s = {timeout_s:g} s; "
                    f"waiting for {missing}; still setting up: {self.waiting_summary()}"
                )
            with self.lock:
                self.lock.wait(0.1)

    def start_heartbeat(self, phase, period_s: float) -> None:
        """Publish ``phase()`` on setup/<me> every ``period_s`` from a background thread.

        It runs until :meth:`stop_heartbeat` (the barrier passed) or :meth:`close`. Best effort
        (dropped rather than blocking when the link is congested): the next one follows within a
        period.

        Parameters
        ----------
        phase : callable
            ``phase() -> str``: what this participant is doing now.
        period_s : float
            Seconds between heartbeats (:func:`heartbeat_period`).
        """
        pub = self.bus.best_effort_publisher(keys.setup(self.me))
        stop = self._beat_stop = threading.Event()

        def beat():
            seq = 0
            while not self._closed:
                try:
                    text = phase()
                    self.bus.publish_msg(pub, {"process": self.me, "seq": seq, "phase": text, "period_s": period_s})
                except Exception as exc:  # never let a heartbeat take the process down
                    if seq == 0:
                        print(
                            f"[{self.me}] set-up heartbeat failed: {type(exc).__name__}: {exc}",
                            file=sys.stderr,
                            flush=True,
                        )
                seq += 1
                if stop.wait(period_s):
                    return

        self._beat_thread = threading.Thread(target=beat, name=f"{self.me}-setup-heartbeat", daemon=True)
        self._beat_thread.start()

    def stop_heartbeat(self) -> None:
        """Stop the set-up heartbeat and join its thread (at most 5 s)."""
        if self._beat_stop is not None:
            self._beat_stop.set()
        if self._beat_thread is not None:
            self._beat_thread.join(5.0)
            self._beat_thread = None

    def event(self, type_: str, **fields) -> None:
        """Publish an event of this participant on ``event/<me>``.

        Parameters
        ----------
        type_ : str
            The event's type ("error", "final", "done", ...).
        **fields
            Further msgpack-able fields of the event.
        """
        self.bus.publish_msg(self._event_pub, {"type": type_, "process": self.me, **fields})

    def request_stop(self, reason: str) -> None:
        """Ask every participant to stop the run.

        Parameters
        ----------
        reason : str
            Why, passed to each participant's ``on_stop``.
        """
        self.bus.publish_msg(self._stop_pub, {"reason": reason, "by": self.me})

    def close(self) -> None:
        """Stop the heartbeat and close the bus session."""
        self.stop_heartbeat()
        self._closed = True
        self.bus.close()
