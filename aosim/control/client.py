"""Python client for a running simulation (IPython, Jupyter, scripts).

    import aosim
    sim = aosim.connect("scao-8m")        # a run name or id on this host, or endpoints=[...] elsewhere
    sim.services                          # what is alive
    sim.pause(); sim.step(10); sim.resume()
    sim["recon"].params.gain = 0.3        # validated, applied between iterations, audited
    sim["science.h"].psf                  # the latest PSF of target h (numpy array)
    sim["wfs"].get("reference")           # an array of a stage
    sim.close()

Every request is a Zenoh query, except ``status`` while a client polls it: with one process per
service the run's launcher pushes the run's status every 0.1 s to the clients that follow it, and
``status()`` then reads the latest push (see ``Simulation.status``). Disconnecting never disturbs the
run. Several clients may attach at once, from other hosts too (pass ``endpoints``).
"""

from __future__ import annotations

import os
import re
import secrets
import socket
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from aosim.control.queryables import exec_fields, mac, pack, unpack
from aosim.control.registry import client_session_trust, find
from aosim.errors import AosimError
from aosim.transport import keys
from aosim.transport.attach import Attachment

STATUS_FRESH_S = 0.3  # a pushed status that surely arrived less than this long ago (s) answers status()


class Simulation:
    """Connect to one running simulation.

    Parameters
    ----------
    run_id : str
        The run's bus id.
    endpoints : list of str
        Bus endpoints of the run's participants (e.g. ``tcp/host:port``).
    timeout_s : float, default 10.0
        Seconds to wait for the session, and for each request's reply.
    trust : aosim.transport.trust.Trust, optional
        The client's credential (:func:`aosim.control.registry.client_session_trust`); None for
        an open bus.

    Raises
    ------
    AosimError
        When no session opens within ``timeout_s`` (not running, unreachable, or the credential
        is wrong or missing).
    """

    def __init__(self, run_id: str, endpoints: list[str], timeout_s: float = 10.0, trust=None):
        self.run_id = run_id
        self.timeout_s = timeout_s
        self.client = f"{socket.gethostname()}:{os.getpid()}"
        self.hold_target: int | None = None  # the hold point this client set last (wait_held waits for it)
        self.bus = Attachment(run_id, endpoints, shm=False, trust=trust)
        self.authenticated = trust is not None
        self._status_take: Callable[[], bytes | None] | None = (
            None  # the launcher's status pushes: the latest one only, no callback
        )
        self._status_bytes: bytes | None = None
        self._status_after = -1e18  # monotonic s: the latest push arrived after this
        self._status_looked = -1e18  # when this client last looked for a push
        self._requested = -1e18  # when this client's last request other than status ended
        self.malformed_pushes = 0  # status pushes that did not decode (rejected, then asked)
        self.status_queries = 0  # status() calls the run answered to a query (not from a push)
        if not self.bus.wait_for_peers(len(endpoints), self.timeout_s) and not self.bus.peer_count():
            self.bus.close()
            raise AosimError(
                f"could not open a session with {self.run_id} at {', '.join(endpoints)} within "
                f"{self.timeout_s:g} s: not running, unreachable, or the credential is "
                f"{'wrong' if self.authenticated else 'missing (the run authenticates its clients)'}"
            )

    # ------------------------------------------------------------ plumbing
    def _replies(self, key: str, request: dict) -> dict[str, dict]:
        """Return {replying key (after ``ctl/``): decoded reply} of one query."""
        # the service waits for an iteration boundary a little less long than this client waits for
        # its reply, so that a loop busy for longer (a long set-up, a loaded machine) answers with an
        # error before the query times out (the service's own default is 10 s)
        request = {**request, "client": self.client, "timeout_s": 0.9 * self.timeout_s}
        out = {}
        for replied, payload in self.bus.query(keys.ctl(key), pack(request), self.timeout_s):
            out[replied.removeprefix(keys.ctl_prefix())] = unpack(payload)
        if key != keys.STATUS_TARGET:
            self._requested = time.monotonic()  # a push from before this may not show its effect
        return out

    @staticmethod
    def _result(reply: dict):
        if not reply.get("ok"):
            raise AosimError(reply.get("error", "request failed"))
        return reply["result"]

    def _query(self, key: str, request: dict):
        """Return the one reply to a request on ``ctl/<key>`` (a service, or ``_status``).

        No reply at all means no queryable matched: the request reached nobody, so it is sent again
        while the key's owner is alive but not yet known to this session (a client that has just
        connected learns the queryables a moment after the links), until ``timeout_s``.
        """
        deadline = time.monotonic() + self.timeout_s
        while not (replies := self._replies(key, request)):
            if time.monotonic() > deadline or (key != keys.STATUS_TARGET and key not in self.services):
                raise AosimError(f"no reply from {self.run_id}/{key}: not running, or no such service")
            time.sleep(0.05)
        return self._result(next(iter(replies.values())))

    def request(self, service: str, verb: str, **args):
        """Send one request to a service's control queryable and return its result.

        Parameters
        ----------
        service : str
            The service (or member of a sharded service, ``"wfs.0"``).
        verb : str
            ``status``, ``params``, ``get``, ``set``, ``snapshot`` or ``exec``.
        **args
            The verb's fields (``path``, ``value``, ``units``, ``port``, ``code``...).

        Returns
        -------
        object
            The reply's result (arrays as ndarray).

        Raises
        ------
        AosimError
            When the service refuses (the reply's error) or does not reply within ``timeout_s``.
        """
        return self._query(service, {"verb": verb, **args})

    def _processes(self, verb: str, **args) -> list:
        """Return the replies of every live process (the run's status lists them) to a run-level verb.

        A client that has just connected may see a process's queryable a moment after its link (Zenoh
        declarations follow the connection): processes that did not answer are asked again, each on its
        own key, until ``timeout_s``. Every verb here may be repeated (pause, hold, resume, stop, status).
        """
        request = {"verb": verb, **args}
        expected = {st["process"] for st in self.status()}
        runs = keys.run_target("")
        got = {k.removeprefix(runs): r for k, r in self._replies(keys.run_target(keys.ANY), request).items()}
        if not expected and not got:
            raise AosimError(f"no reply from {self.run_id}/{keys.run_target(keys.ANY)}: not running")
        deadline = time.monotonic() + self.timeout_s
        while missing := sorted(expected - set(got)):
            if time.monotonic() > deadline:
                raise AosimError(f"processes {missing} of {self.run_id} did not answer {verb!r}")
            time.sleep(0.05)
            for p in missing:
                got.update({k.removeprefix(runs): r for k, r in self._replies(keys.run_target(p), request).items()})
        return [self._result(r) for r in got.values()]

    # ------------------------------------------------------------ run level
    @property
    def services(self) -> dict:
        """Status of every live service: ``{service: its process's status without "services"}``."""
        out = {}
        for st in self.status():
            for name in st["services"]:
                out[name] = {k: v for k, v in st.items() if k != "services"}
        return out

    def shard_members(self, service: str) -> list[str]:
        """Return the live members ``service.0 … service.N-1`` of a sharded service.

        Parameters
        ----------
        service : str
            The service's name.

        Returns
        -------
        list of str
            The members in order; empty if it is not sharded.
        """
        pattern = re.compile(re.escape(service) + r"\.(\d+)")
        found = [(int(m.group(1)), name) for name in self.services if (m := pattern.fullmatch(name))]
        return [name for _, name in sorted(found)]

    def status(self) -> list[dict]:
        """Return the status of every live process, from the run's launcher.

        The first call asks the run (one query) and starts following the status the launcher pushes
        every 0.1 s (with one process per service); later calls return the latest push when it surely
        arrived less than STATUS_FRESH_S ago and after this client's last other request (so a pause or
        a step is never answered by a status from before it), and ask the run otherwise. A client
        polling at 10 Hz thus costs the run one put per 0.1 s shared by all such clients, and wakes
        no process of the run.

        Returns
        -------
        list of dict
            One dict per live process, however many processes the run has: process, services,
            iteration (the next one it starts, or the one it holds at), loop_iteration,
            iterations, held, hold_at, rate_hz (iterations per second). A running process's
            iteration may trail by up to one 0.1 s batch of its iteration stamps (a held one's is
            exact).
        """
        pushed = self._pushed_status()
        if pushed is not None:
            return pushed
        self.status_queries += 1
        return self._query(keys.STATUS_TARGET, {"verb": "status"})

    def _pushed_status(self) -> list[dict] | None:
        now = time.monotonic()
        if self._status_take is None:
            self._status_take = self.bus.latest(keys.status())
            self._status_looked = now
            return None
        pushed = self._status_take()
        if pushed is not None:
            # it arrived after the previous look: that bounds its age without comparing clocks
            self._status_bytes, self._status_after = pushed, self._status_looked
        self._status_looked = now
        if (
            self._status_bytes is None
            or now - self._status_after > STATUS_FRESH_S
            or self._status_after < self._requested
        ):
            return None
        try:
            status = self._result(unpack(self._status_bytes))
            if isinstance(status, list) and all(isinstance(st, dict) and "process" in st for st in status):
                return status
        except Exception:
            pass
        self.malformed_pushes += 1  # not from a launcher of ours: ask the run instead
        self._status_bytes = None
        return None

    def pause(self) -> int:
        """Hold every process at one iteration boundary.

        Returns
        -------
        int
            The iteration they hold at (the largest of the processes' next boundaries).
        """
        held = [r["held_at"] for r in self._processes("pause")]
        at = max(held)
        self._processes("hold", at=at)
        self.hold_target = at
        return at

    def step(self, n: int = 1) -> int:
        """Advance ``n`` iterations from the pause point and hold again (pauses first if running).

        Parameters
        ----------
        n : int, default 1
            Iterations to run.

        Returns
        -------
        int
            The new hold point (iteration).
        """
        at = self.pause() + int(n)
        self._processes("hold", at=at)
        self.hold_target = at
        return at

    def resume(self) -> None:
        """Clear the hold point: every process runs on."""
        self._processes("resume")
        self.hold_target = None

    def stop(self) -> None:
        """Ask every process to stop at its next iteration boundary (outputs are written)."""
        self._processes("stop")

    def wait_held(self, timeout_s: float = 30.0, at: int | None = None) -> int:
        """Block until every process holds.

        Parameters
        ----------
        timeout_s : float, default 30.0
            Seconds to wait at most.
        at : int, optional
            The iteration to hold at; default the hold point this client set last with ``pause``
            or ``step`` (None: any).

        Returns
        -------
        int
            The iteration they hold at.

        Raises
        ------
        AosimError
            When they did not reach the hold point within ``timeout_s``.
        """
        at = self.hold_target if at is None else at
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self.status()
            if st and all(s["held"] and (at is None or s["iteration"] == at) for s in st):
                return st[0]["iteration"]
            time.sleep(0.05)
        raise AosimError("the simulation did not reach the hold point in time")

    def __getitem__(self, name: str) -> "ServiceProxy":
        if "." in name and name in self.services:  # a member of a sharded service, "wfs.0"
            return ServiceProxy(self, name, None)
        service, _, sub = name.partition(".")
        return ServiceProxy(self, service, sub or None)

    def close(self) -> None:
        """Close the session; the run is not disturbed."""
        self.bus.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class ParamsProxy:
    """Read and set a service's parameters as attributes: ``sim["recon"].params.gain = 0.3``.

    Reading an attribute gives the current value; its ``repr`` lists every parameter with its
    units and whether it is live.

    Parameters
    ----------
    svc : ServiceProxy
        The service.
    """

    def __init__(self, svc: "ServiceProxy"):
        object.__setattr__(self, "_svc", svc)

    def __getattr__(self, name):
        return self._svc.get(name)

    def __setattr__(self, name, value):
        self._svc.set(name, value)

    def __repr__(self):
        rows = self._svc.sim.request(self._svc.name, "params")
        return "\n".join(f"{r['name']} = {r['value']!r} [{r['units']}]{' (live)' if r['live'] else ''}" for r in rows)


class ServiceProxy:
    """Control one service of a running simulation (``sim["recon"]``, ``sim["science.h"]``).

    An attribute reads the latest frame of that output port (``sim["wfs"].slopes``); with ``sub``,
    the slice along its first axis that the port's ``targets`` meta names ``sub``.

    Parameters
    ----------
    sim : Simulation
        The connection.
    name : str
        The service (or member of a sharded service, ``"wfs.0"``).
    sub : str or None
        An entry of a port with several targets (``"h"`` of ``science.h``), or None.
    """

    def __init__(self, sim: Simulation, name: str, sub: str | None):
        self.sim, self.name, self.sub = sim, name, sub

    @property
    def params(self) -> ParamsProxy:
        """The service's parameters as attributes (reading and setting them live)."""
        return ParamsProxy(self)

    def status(self) -> dict:
        """Return the service's status.

        Returns
        -------
        dict
            Its process's status plus ``service``, ``impl``, ``step_ms_last`` (milliseconds) and
            ``outputs``.
        """
        return self.sim.request(self.name, "status")

    def get(self, path: str):
        """Return a parameter's value or a control array of the stage.

        Parameters
        ----------
        path : str
            A dotted parameter path (list indices allowed) or a control array's name.

        Returns
        -------
        object
            The parameter as plain values, or the array (ndarray, the stage's shape and dtype).
        """
        return self.sim.request(self.name, "get", path=path)

    def set(self, path: str, value, units: str | None = None) -> dict:
        """Change parameter ``path`` of the service (or replace one of its control arrays) live.

        A sharded service (``shards = N``) is N members and a gather: a parameter is set on every
        member first (they compute the service's work) and then on the gather, each applying it at its
        next iteration boundary; the first refusal stops the fan-out before anything changed, since
        every member validates alike. Pause first for one common boundary. An array is one member's
        part, so it is set per member (``sim["NAME.i"]``), never on the whole service.

        Parameters
        ----------
        path : str
            A dotted parameter path, or a control array's name.
        value : object
            The new value (in the parameter's units); for an array, one of the same shape, finite.
        units : str, optional
            If given, must equal the parameter's units.

        Returns
        -------
        dict
            ``applied_at`` (the iteration it takes effect at) and, for a parameter, ``old`` and
            ``new``; ``members`` for a sharded service.

        Raises
        ------
        AosimError
            When the change is refused (unknown or not live parameter, wrong units, shape or value),
            or an array is set on a whole sharded service.
        """
        members = self.sim.shard_members(self.name)
        if members and isinstance(self.sim.request(members[0], "get", path=path), np.ndarray):
            raise AosimError(
                f"{self.name} is sharded into {members}: its control array {path!r} is one part per member; "
                f"set it on each member (e.g. {members[0]}.{path})"
            )
        for member in members:
            self.sim.request(member, "set", path=path, value=value, units=units)
        reply = self.sim.request(self.name, "set", path=path, value=value, units=units)
        return {**reply, "members": members} if members else reply

    def snapshot(self, port: str) -> dict:
        """Return the latest frame of an output port.

        Parameters
        ----------
        port : str
            The output port.

        Returns
        -------
        dict
            ``iteration``, ``units``, ``array`` (ndarray, the port's shape and dtype) and ``meta``
            (its plain entries).
        """
        return self.sim.request(self.name, "snapshot", port=port)

    def exec(self, code: str, secret: str | None = None):
        """Run Python inside the stage's process (only if the run enabled exec; needs its secret).

        Parameters
        ----------
        code : str
            The Python source; it sees ``np``, ``stage``, ``stages``, ``k`` and sets ``result``.
        secret : str, optional
            The run's exec secret; default ``$AOSIM_EXEC_SECRET``.

        Returns
        -------
        dict
            ``stdout`` (what the code printed) and ``result`` (its ``result``, or its repr).
        """
        secret = secret or os.environ.get("AOSIM_EXEC_SECRET")
        req: dict[str, Any] = {"code": code}
        if secret:
            nonce, ts = secrets.token_hex(16), time.time()
            req.update(
                nonce=nonce, ts=ts, mac=mac(secret.encode(), exec_fields(self.sim.run_id, self.name, code, nonce, ts))
            )
        return self.sim.request(self.name, "exec", **req)

    def __getattr__(self, port: str):
        if port.startswith("_"):
            raise AttributeError(port)
        snap = self.snapshot(port)
        arr = snap["array"]
        if self.sub is not None:
            names = snap["meta"].get("targets") or []
            if self.sub not in names:
                raise AosimError(f"{self.name}.{port} has no entry {self.sub!r} (has {names})")
            arr = arr[names.index(self.sub)]
        return arr


def connect(
    run: str, endpoints: list[str] | None = None, timeout_s: float = 10.0, credential: str | None = None
) -> Simulation:
    """Attach to a running simulation by name or run id (this host), or at ``endpoints``.

    Parameters
    ----------
    run : str
        The run's name or id.
    endpoints : list of str, optional
        Its bus endpoints (a run on another host); default from its registration on this host.
    timeout_s : float, default 10.0
        Seconds to wait for the session, and for each request's reply.
    credential : str, optional
        The run's credential file (a client needs its client password; default: the one the run
        registered on this host, readable by its owner only, else ``$AOSIM_CREDENTIAL``).

    Returns
    -------
    Simulation
        The connection.

    Raises
    ------
    AosimError
        When the run is not found here, its name is ambiguous, or no session opens.
    """
    info = None
    if endpoints is None:
        info = find(run)
        run, endpoints = info["run_id"], info["endpoints"]
    elif credential is None:
        try:
            info = find(run)  # a run of this host named by its endpoints: its own credential
        except AosimError:
            info = None
    return Simulation(run, endpoints, timeout_s, trust=client_session_trust(run, info, credential))
