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
        """Return the absolute key of ``relative`` in this session's run.

        Parameters
        ----------
        relative : str
            A key (or key expression) of :mod:`aosim.transport.keys`, relative to the run.

        Returns
        -------
        str
            ``aosim/<run_id>/<relative>``.
        """
        return keys.under(self.run_id, relative)

    def peer_count(self) -> int:
        """Return how many peers this session is linked to now.

        Returns
        -------
        int
            The number of linked Zenoh peers.
        """
        return len(list(self.session.info.peers_zid()))

    def wait_for_peers(self, n: int, timeout_s: float) -> bool:
        """Wait until ``n`` peers are linked, at most ``timeout_s``.

        Parameters
        ----------
        n : int
            Peers wanted.
        timeout_s : float
            The longest wait, in seconds.

        Returns
        -------
        bool
            Whether ``n`` peers are linked.
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.peer_count() >= n:
                return True
            time.sleep(0.05)
        return False

    def query(self, relative: str, payload: bytes, timeout_s: float) -> list[tuple[str, bytes]]:
        """Return every reply to one query on ``relative``, none consolidated.

        Parameters
        ----------
        relative : str
            A key expression relative to the run (``*`` matches a name).
        payload : bytes
            The query's payload.
        timeout_s : float
            The longest wait for replies, in seconds.

        Returns
        -------
        list of tuple of (str, bytes)
            ``(replying key relative to the run, reply payload)`` per successful reply.
        """
        out = []
        for reply in self.session.get(
            self.key(relative), payload=payload, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE
        ):
            if reply.ok is not None:
                out.append((keys.relative_to(self.run_id, str(reply.ok.key_expr)), reply.ok.payload.to_bytes()))
        return out

    def latest(self, relative: str) -> Callable[[], bytes | None]:
        """Follow ``relative`` keeping only its latest sample; no callback runs per sample.

        Parameters
        ----------
        relative : str
            A key expression relative to the run.

        Returns
        -------
        callable
            ``take()``: the latest sample's payload (bytes) if one arrived since the previous call,
            else None.
        """
        sub = self.session.declare_subscriber(self.key(relative), zenoh.handlers.RingChannel(1))

        def take() -> bytes | None:
            sample = sub.try_recv()
            return None if sample is None else sample.payload.to_bytes()

        return take

    def subscribe(self, relative: str, callback: Callable[[str, object], None]):
        """Call ``callback`` for every sample on ``relative``, in Zenoh's thread.

        Parameters
        ----------
        relative : str
            A key expression relative to the run.
        callback : callable
            ``callback(key relative to the run, payload)``; ``payload.to_bytes()`` copies the sample
            out (a callback may skip it).

        Returns
        -------
        zenoh.Subscriber
            The subscriber (``undeclare()`` ends it).
        """
        run_id = self.run_id

        def on_sample(sample):
            callback(keys.relative_to(run_id, sample.key_expr), sample.payload)

        return self.session.declare_subscriber(self.key(relative), on_sample)

    def close(self) -> None:
        """Close the session (errors while closing are ignored)."""
        try:
            self.session.close()
        except Exception:
            pass
