"""A session that attaches to a running simulation from outside: control clients and viewers.

It listens nowhere and connects to the run's endpoints (from the registry, or given), so attaching
or leaving never disturbs the run. Keys are those of :mod:`aosim.transport.keys`, relative to the run.
"""

from __future__ import annotations

import time
from typing import Callable

import zenoh

from aosim.errors import BusError
from aosim.transport import keys
from aosim.transport.bus import zenoh_config


class Attachment:
    """A Zenoh peer session attached to run ``run_id`` at ``endpoints``.

    Parameters
    ----------
    run_id : str
        The run's bus name.
    endpoints : list of str
        Zenoh endpoints of the run's participants ("tcp/127.0.0.1:23456").
    shm : bool
        Accept Zenoh shared-memory buffers from publishers on this host (viewers: a large view frame
        then costs its publisher no copy through a socket).
    trust : aosim.transport.trust.Trust or None
        The client's authentication (the run's client password, TLS); None: an open bus.
    """

    def __init__(self, run_id: str, endpoints: list[str], shm: bool = False, trust=None):
        self.run_id = run_id
        self.endpoints = list(endpoints)
        try:
            self.session = zenoh.open(zenoh_config([], self.endpoints, shm=shm, trust=trust))
        except Exception as exc:
            raise BusError(f"could not attach to {', '.join(self.endpoints)}: {exc}") from None

    def key(self, relative: str) -> str:
        return keys.under(self.run_id, relative)

    def peer_count(self) -> int:
        """How many peers this session is linked to now."""
        return len(list(self.session.info.peers_zid()))

    def wait_for_peers(self, n: int, timeout_s: float) -> bool:
        """Wait until ``n`` peers are linked, at most ``timeout_s``; whether they are."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.peer_count() >= n:
                return True
            time.sleep(0.05)
        return False

    def query(self, relative: str, payload: bytes, timeout_s: float) -> list[tuple[str, bytes]]:
        """Every reply to one query on ``relative`` (a key expression: ``*`` matches a name), as
        (replying key relative to the run, reply payload), none consolidated; waits at most ``timeout_s``."""
        out = []
        for reply in self.session.get(
            self.key(relative), payload=payload, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE
        ):
            if reply.ok is not None:
                out.append((keys.relative_to(self.run_id, str(reply.ok.key_expr)), reply.ok.payload.to_bytes()))
        return out

    def latest(self, relative: str) -> Callable[[], bytes | None]:
        """Follow ``relative`` keeping only its latest sample; returns ``take()``: that sample's payload
        if one arrived since the previous call, else None. No callback runs per sample."""
        sub = self.session.declare_subscriber(self.key(relative), zenoh.handlers.RingChannel(1))

        def take() -> bytes | None:
            sample = sub.try_recv()
            return None if sample is None else sample.payload.to_bytes()

        return take

    def subscribe(self, relative: str, callback: Callable[[str, object], None]):
        """``callback(key relative to the run, payload)`` for every sample on ``relative`` (a key
        expression), in Zenoh's thread; ``payload.to_bytes()`` copies the sample out (a callback may
        skip it). Returns the subscriber (``undeclare()`` ends it)."""
        run_id = self.run_id

        def on_sample(sample):
            callback(keys.relative_to(run_id, sample.key_expr), sample.payload)

        return self.session.declare_subscriber(self.key(relative), on_sample)

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:
            pass
