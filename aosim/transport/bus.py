"""The Zenoh bus: peer sessions, reliable blocking publishers, SHM puts, liveliness, queryables.

Keys are relative to the run (``aosim/<run_id>/``) and built by :mod:`aosim.transport.keys`, which
lists them all; a method's ``*parts`` are joined with "/" under the run.
"""

from __future__ import annotations

import json
import socket
import threading
from typing import Callable

import msgpack
import zenoh

from aosim.errors import BusError
from aosim.transport import keys
from aosim.transport.trust import Trust, apply as apply_trust


def key(run_id: str, *parts: str) -> str:
    """Return the absolute key of ``parts`` in run ``run_id``.

    Parameters
    ----------
    run_id : str
        The run's bus name.
    *parts : str
        Parts of a relative key (from :mod:`aosim.transport.keys`), joined with "/".

    Returns
    -------
    str
        ``aosim/<run_id>/<part>/<part>...``.
    """
    return keys.under(run_id, "/".join(parts))


def zenoh_config(
    listen: list[str], connect: list[str], shm: bool, lease_ms: int = 10000, trust: Trust | None = None
) -> zenoh.Config:
    """Return a peer-mode Zenoh config with explicit endpoints and no scouting.

    Scouting is off: nothing is found on loopback, and scouting would send packets out of real
    interfaces.

    Parameters
    ----------
    listen : list of str
        Endpoints to listen on ("tcp/127.0.0.1:23456"); empty: listen nowhere.
    connect : list of str
        Endpoints to connect to.
    shm : bool
        Enable Zenoh's shared-memory transport.
    lease_ms : int, optional
        Link lease in milliseconds (a peer silent this long loses its link); default 10000.
    trust : Trust or None, optional
        The session's authentication and access control (trust.py); None (default): an open bus.

    Returns
    -------
    zenoh.Config
        The config, for ``zenoh.open``.
    """
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("transport/shared_memory/enabled", "true" if shm else "false")
    c.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    c.insert_json5("transport/link/tx/keep_alive", "4")
    apply_trust(c, trust)
    return c


def free_ports(n: int, address: str = "127.0.0.1") -> list[int]:
    """Return ``n`` distinct TCP ports free on ``address`` now (for single-host runs).

    Drawn below Linux's ephemeral range (32768+): a port the kernel hands out for outgoing
    connections could otherwise be taken by another peer's connection before our listener binds it.

    Parameters
    ----------
    n : int
        Number of ports.
    address : str, optional
        The address to bind; default "127.0.0.1".

    Returns
    -------
    list of int
        ``n`` distinct ports in 20000 … 31999 that could be bound just now.
    """
    import random

    rng = random.Random()
    ports: list[int] = []
    while len(ports) < n:
        port = rng.randrange(20000, 32000)
        if port in ports:
            continue
        s = socket.socket()
        try:
            s.bind((address, port))
        except OSError:
            continue
        finally:
            s.close()
        ports.append(port)
    return ports


class Bus:
    """One Zenoh peer session of a process, with the helpers the runtime needs.

    Parameters
    ----------
    run_id : str
        The run's bus name; every key is under ``aosim/<run_id>/``.
    listen : list of str
        Endpoints to listen on ("tcp/127.0.0.1:23456").
    connect : list of str
        Endpoints to connect to.
    shm : bool, optional
        Use Zenoh's shared-memory transport for local consumers; default True.
    shm_pool_bytes : int, optional
        Size of this process's Zenoh SHM pool, in bytes; default 64 MiB.
    lease_ms : int, optional
        Link lease in milliseconds; default 10000.
    trust : Trust or None, optional
        The session's authentication and access control; None (default): an open bus.

    Raises
    ------
    BusError
        If the session cannot be opened.
    """

    def __init__(
        self,
        run_id: str,
        listen: list[str],
        connect: list[str],
        shm: bool = True,
        shm_pool_bytes: int = 64 << 20,
        lease_ms: int = 10000,
        trust: Trust | None = None,
    ):
        self.run_id = run_id
        self.shm = shm
        self.trust = trust
        try:
            self.session = zenoh.open(zenoh_config(listen, connect, shm, lease_ms, trust))
        except Exception as exc:
            raise BusError(f"could not open a Zenoh peer listening on {listen}: {exc}") from None
        self._provider: zenoh.shm.ShmProvider | None = None
        self._pool = int(shm_pool_bytes)
        self._closers: list = []
        self._lock = threading.Lock()

    def key(self, *parts: str) -> str:
        """Return the absolute key of ``parts`` in this bus's run.

        Parameters
        ----------
        *parts : str
            Parts of a relative key, joined with "/".

        Returns
        -------
        str
            The absolute key.
        """
        return key(self.run_id, *parts)

    def publisher(self, *parts: str):
        """Declare a reliable publisher whose congestion control blocks rather than drops.

        For simulation data.

        Parameters
        ----------
        *parts : str
            Parts of the relative key, joined with "/".

        Returns
        -------
        zenoh.Publisher
            The publisher (undeclared by :meth:`close`).
        """
        pub = self.session.declare_publisher(
            self.key(*parts), congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
        )
        self._closers.append(pub)
        return pub

    def best_effort_publisher(self, *parts: str):
        """Declare a publisher for observers (viewers) that drops rather than blocks.

        It publishes at low priority, so a slow or frozen viewer can never stall the simulation.

        Parameters
        ----------
        *parts : str
            Parts of the relative key, joined with "/".

        Returns
        -------
        zenoh.Publisher
            The publisher (undeclared by :meth:`close`).
        """
        pub = self.session.declare_publisher(
            self.key(*parts), congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.BACKGROUND
        )
        self._closers.append(pub)
        return pub

    def put(self, pub, data: bytes, use_shm: bool) -> None:
        """Publish ``data``; through a Zenoh SHM buffer when ``use_shm`` (local consumers).

        Parameters
        ----------
        pub : zenoh.Publisher
            A publisher of this bus.
        data : bytes
            The payload (an encoded frame).
        use_shm : bool
            Put it in an SHM buffer (when the bus has SHM and the payload is at most a quarter of
            the pool; otherwise it goes as bytes).
        """
        # a buffer larger than a quarter of the pool would block forever (or starve the others):
        # such frames belong on the zero-copy lane; if they come here anyway they go as bytes
        if use_shm and self.shm and len(data) <= self._pool // 4:
            if self._provider is None:
                self._provider = zenoh.shm.ShmProvider.default_backend(self._pool)
            buf = self._provider.alloc(len(data), policy=zenoh.shm.BlockOn(zenoh.shm.GarbageCollect()))
            buf[:] = data
            pub.put(buf)
        else:
            pub.put(data)

    def subscribe(self, callback: Callable[[bytes], None], *parts: str):
        """Call ``callback(payload_bytes)`` for every sample on the key (in Zenoh's thread).

        Parameters
        ----------
        callback : callable
            ``callback(payload: bytes)``.
        *parts : str
            Parts of the relative key (or key expression), joined with "/".

        Returns
        -------
        zenoh.Subscriber
            The subscriber (undeclared by :meth:`close`).
        """

        def on_sample(sample):
            callback(sample.payload.to_bytes())

        sub = self.session.declare_subscriber(self.key(*parts), on_sample)
        self._closers.append(sub)
        return sub

    def subscribe_keyed(self, callback: Callable[[str, bytes], None], *parts: str):
        """Subscribe with a callback that is told each sample's key.

        For wildcard subscriptions whose handler checks that a message names the participant that
        owns the key it came on (``Member.owned``).

        Parameters
        ----------
        callback : callable
            ``callback(key, payload)``: the sample's key relative to the run (str) and its payload
            (bytes), called in Zenoh's thread.
        *parts : str
            The key expression, relative to the run (:mod:`aosim.transport.keys`).

        Returns
        -------
        zenoh.Subscriber
            Undeclared by :meth:`close`.
        """

        def on_sample(sample):
            callback(keys.relative_to(self.run_id, str(sample.key_expr)), sample.payload.to_bytes())

        sub = self.session.declare_subscriber(self.key(*parts), on_sample)
        self._closers.append(sub)
        return sub

    def subscribe_polled_keyed(self, capacity: int, *parts: str) -> Callable[[], list[tuple[str, bytes]]]:
        """:meth:`subscribe_polled` that keeps each sample's key.

        Parameters
        ----------
        capacity : int
            Samples kept until drained (the oldest dropped when full).
        *parts : str
            The key expression, relative to the run.

        Returns
        -------
        callable
            ``drain()``: the samples that arrived, as (key relative to the run, payload bytes), in
            arrival order.
        """
        sub = self.session.declare_subscriber(self.key(*parts), zenoh.handlers.RingChannel(capacity))
        self._closers.append(sub)

        def drain() -> list[tuple[str, bytes]]:
            out = []
            while (sample := sub.try_recv()) is not None:
                out.append((keys.relative_to(self.run_id, str(sample.key_expr)), sample.payload.to_bytes()))
            return out

        return drain

    def subscribe_polled(self, capacity: int, *parts: str) -> Callable[[], list[bytes]]:
        """Keep the key's samples in a ring until the returned ``drain()`` takes them.

        The oldest sample is dropped when the ring is full, so a slow reader never holds the
        publishers. No Python callback runs and no Python thread wakes per sample: for frequent small
        messages that only need reading now and then (the launcher's per-iteration progress).

        Parameters
        ----------
        capacity : int
            Samples the ring holds.
        *parts : str
            Parts of the relative key (or key expression), joined with "/".

        Returns
        -------
        callable
            ``drain()``: the payloads (list of bytes) received since the previous call, in arrival
            order.
        """
        sub = self.session.declare_subscriber(self.key(*parts), zenoh.handlers.RingChannel(capacity))
        self._closers.append(sub)

        def drain() -> list[bytes]:
            out = []
            while (sample := sub.try_recv()) is not None:
                out.append(sample.payload.to_bytes())
            return out

        return drain

    def queryable(self, handler: Callable[[bytes], bytes], *parts: str) -> str:
        """Answer queries on the key, replying on the key itself.

        Replies carry the key itself so that the replies to a wildcard query are told apart by key.

        Parameters
        ----------
        handler : callable
            ``handler(request payload: bytes) -> reply payload: bytes``, in Zenoh's thread; it must
            not raise (a request it raises on gets no reply).
        *parts : str
            Parts of the relative key, joined with "/".

        Returns
        -------
        str
            The absolute key.
        """
        full = self.key(*parts)

        def on_query(query):
            try:
                query.reply(full, handler(query.payload.to_bytes() if query.payload is not None else b""))
            except Exception:
                pass  # the querier times out; a queryable never dies of one request
            finally:
                # Zenoh tells the querier that no more replies follow only when the query object goes
                # away; a traceback cycle holding it would delay that until the cycle collector runs
                # (an error reply then took the client's whole 10 s timeout)
                try:
                    query.drop()
                except Exception:
                    pass

        self._closers.append(self.session.declare_queryable(full, on_query))
        return full

    def zid(self) -> str:
        """Return the Zenoh id of this session.

        Returns
        -------
        str
            The session's Zenoh id.
        """
        return str(self.session.info.zid())

    def peer_zids(self) -> set[str]:
        """Return the Zenoh ids of the peers this session is linked to directly now.

        Returns
        -------
        set of str
            The peers' Zenoh ids.
        """
        return {str(z) for z in self.session.info.peers_zid()}

    @staticmethod
    def matched(pub) -> bool:
        """Return whether a publisher of this bus has a subscriber now.

        Parameters
        ----------
        pub : zenoh.Publisher
            A publisher of this bus.

        Returns
        -------
        bool
            Whether it is matched; True when Zenoh cannot tell.
        """
        try:
            return bool(pub.matching_status.matching)
        except Exception:
            return True

    def publish_msg(self, pub, message: dict) -> None:
        """Publish ``message`` as msgpack (:func:`unpack_msg` reads it).

        Parameters
        ----------
        pub : zenoh.Publisher
            A publisher of this bus.
        message : dict
            A small msgpack-able message.
        """
        pub.put(msgpack.packb(message, use_bin_type=True))

    def token(self, *parts: str):
        """Declare a liveliness token on the key.

        Parameters
        ----------
        *parts : str
            Parts of the relative key, joined with "/".

        Returns
        -------
        zenoh.LivelinessToken
            The token (undeclared by :meth:`close`).
        """
        tok = self.session.liveliness().declare_token(self.key(*parts))
        self._closers.append(tok)
        return tok

    def watch_liveliness(self, callback: Callable[[str, bool], None], *parts: str):
        """Call ``callback(key, alive)`` for each token under the key expression (history included).

        Parameters
        ----------
        callback : callable
            ``callback(absolute key: str, alive: bool)``, in Zenoh's thread: True when the token
            appears, False when it goes.
        *parts : str
            Parts of the relative key expression, joined with "/".

        Returns
        -------
        zenoh.Subscriber
            The liveliness subscriber (undeclared by :meth:`close`).
        """

        def on_sample(sample):
            callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(self.key(*parts), on_sample, history=True)
        self._closers.append(sub)
        return sub

    def close(self) -> None:
        """Undeclare everything and close the session (a live callback subscriber otherwise hangs exit)."""
        with self._lock:
            for c in reversed(self._closers):
                try:
                    c.undeclare()
                except Exception:
                    pass
            self._closers.clear()
            try:
                self.session.close()
            except Exception:
                pass


def unpack_msg(data: bytes) -> dict | None:
    """Decode a small control message.

    Parameters
    ----------
    data : bytes
        The payload (strings and binaries up to 1 MiB, arrays up to 65536 items, maps up to 4096).

    Returns
    -------
    dict or None
        The message; None if it is not a msgpack map within those bounds (counted by the caller).
    """
    try:
        msg = msgpack.unpackb(
            data, raw=False, max_bin_len=1 << 20, max_str_len=1 << 20, max_array_len=1 << 16, max_map_len=1 << 12
        )
    except Exception:
        return None
    return msg if isinstance(msg, dict) else None
