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
        self.ready: set[str] = set()
        self.done: set[str] = set()
        self.lock = threading.Condition()
        self.on_event, self.on_stop, self.on_lost = on_event, on_stop, on_lost
        self._closed = False
        self._event_pub = self.bus.publisher("event", me)
        self._stop_pub = self.bus.publisher("stop")
        self.bus.subscribe(self._event, "event", "*")
        self.bus.subscribe(self._stop, "stop")
        self.bus.watch_liveliness(self._ready, "ready", "*")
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
        name = key.rsplit("/", 1)[-1]
        with self.lock:
            (self.ready.add if alive else self.ready.discard)(name)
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
        self.bus.token("ready", self.me)

    def wait_all_ready(self, timeout_s: float, abort=lambda: False) -> None:
        """Start barrier: every participant has declared its subscribers and is ready."""
        deadline = time.monotonic() + timeout_s
        with self.lock:
            while not set(self.names) <= self.ready:
                if abort():
                    raise BusError(f"{self.me}: start aborted while waiting for {sorted(set(self.names) - self.ready)}")
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = sorted(set(self.names) - self.ready)
                    raise BusError(f"{self.me}: participants {missing} did not join the bus within {timeout_s:.0f} s")
                self.lock.wait(min(left, 0.2))

    def event(self, type_: str, **fields) -> None:
        self.bus.publish_msg(self._event_pub, {"type": type_, "process": self.me, **fields})

    def request_stop(self, reason: str) -> None:
        self.bus.publish_msg(self._stop_pub, {"reason": reason, "by": self.me})

    def close(self) -> None:
        self._closed = True
        self.bus.close()
