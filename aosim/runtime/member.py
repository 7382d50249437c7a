"""Membership of one participant in a run: liveliness, readiness barrier, events and stop."""

from __future__ import annotations

import threading
import time

from aosim.errors import BusError
from aosim.runtime.bus import Bus, unpack_msg
from aosim.runtime.session_plan import connects, endpoint_of


LOST_GRACE_S = 3.0   # generous: on a loaded 2-core machine the done event can trail the token


class Member:
    """Joins the run's bus as participant ``me`` and tracks the others.

    ``on_event(msg)`` receives every event; ``on_stop(reason)`` a stop request; ``on_lost(name)``
    a participant whose liveliness vanished before it said it was done (a crash or a cut link).
    """

    def __init__(self, run_id: str, me: str, participants, bus_settings, on_event=None, on_stop=None,
                 on_lost=None):
        self.me = me
        self.names = [p.name for p in participants]
        b = bus_settings
        self.bus = Bus(run_id, [endpoint_of(participants, me)], connects(participants, me), shm=b.shm,
                       shm_pool_bytes=b.shm_pool_mib << 20, lease_ms=b.lease_ms)
        self.ready: set[str] = set()               # participants whose ready token was ever seen
        self.ready_zid: dict[str, str] = {}        # participant -> its Zenoh session id
        self.done: set[str] = set()
        self.lock = threading.Condition()
        self.on_event, self.on_stop, self.on_lost = on_event, on_stop, on_lost
        self._closed = False
        self._event_pub = self.bus.publisher("event", me)
        self._stop_pub = self.bus.publisher("stop")
        self.bus.subscribe(self._event, "event", "*")
        self.bus.subscribe(self._stop, "stop")
        self.bus.watch_liveliness(self._ready, "ready", "*", "*")
        self.bus.watch_liveliness(self._alive, "alive", "*")
        self.bus.token("alive", me)

    def _event(self, data: bytes) -> None:
        msg = unpack_msg(data)
        if not msg:
            return
        if msg.get("type") == "done":
            with self.lock:
                self.done.add(msg.get("process"))
                self.lock.notify_all()
        if self.on_event:
            self.on_event(msg)

    def _stop(self, data: bytes) -> None:
        msg = unpack_msg(data) or {}
        if self.on_stop:
            self.on_stop(str(msg.get("reason", "stop requested")))

    def _ready(self, key: str, alive: bool) -> None:
        # ready/<name>/<zid>. A token that goes away again is not un-ready: a quick participant may
        # pass the barrier, run and exit before a slower one has looked (its leaving is on_lost's job)
        name, zid = key.rsplit("/", 2)[-2:]
        if not alive:
            return
        with self.lock:
            self.ready.add(name)
            self.ready_zid[name] = zid
            self.lock.notify_all()

    def _alive(self, key: str, alive: bool) -> None:
        name = key.rsplit("/", 1)[-1]
        if alive:
            return
        # the "done" event and the token's end travel on different subscriptions: give the event
        # a moment to arrive before calling a vanished participant lost
        threading.Timer(LOST_GRACE_S, self._check_lost, args=(name,)).start()

    def _check_lost(self, name: str) -> None:
        with self.lock:
            gone_early = name in self.names and name not in self.done and name != self.me
        if gone_early and self.on_lost and not self._closed:
            self.on_lost(name)

    def announce_ready(self) -> None:
        self.bus.token("ready", self.me, str(self.bus.session.info.zid()))

    def _missing(self) -> list[str]:
        """Participants not yet ready, or ready but not yet linked to this session directly; one
        that already said it is done counts (a stage that needs nothing from us may finish first)."""
        linked = {str(z) for z in self.bus.session.info.peers_zid()}
        with self.lock:
            return sorted(n for n in self.names if n not in self.done and (
                n not in self.ready or (n != self.me and self.ready_zid.get(n) not in linked)))

    def wait_all_ready(self, timeout_s: float, abort=lambda: False) -> None:
        """Start barrier: every participant has declared its subscribers and is ready, and this
        session has its own link to each of them. Zenoh may relay a token through a third peer
        before the direct link exists; a participant that started on relayed tokens alone could run
        to completion while others, which never saw it, waited for ever. Participants that are
        already done count as ready (their frames went out after they saw our subscriptions)."""
        deadline = time.monotonic() + timeout_s
        while True:
            missing = self._missing()
            if not missing:
                return
            if abort():
                raise BusError(f"{self.me}: start aborted while waiting for {missing}")
            left = deadline - time.monotonic()
            if left <= 0:
                raise BusError(f"{self.me}: participants {missing} did not join the bus (or could not be "
                               f"reached directly) within {timeout_s:.0f} s")
            with self.lock:
                self.lock.wait(min(left, 0.1))

    def event(self, type_: str, **fields) -> None:
        self.bus.publish_msg(self._event_pub, {"type": type_, "process": self.me, **fields})

    def request_stop(self, reason: str) -> None:
        self.bus.publish_msg(self._stop_pub, {"reason": reason, "by": self.me})

    def close(self) -> None:
        self._closed = True
        self.bus.close()
