"""Control plane: queryables per service and per process, on the run's bus.

Keys: ``aosim/<run>/ctl/<service>`` (status, params, get, set, snapshot, exec),
``aosim/<run>/ctl/_run/<process>`` (status, pause, hold, resume, stop) and ``aosim/<run>/ctl/_status``
(the status of every process in one reply: answered here in a single-process run, else by the
launcher from the ``stamps/*`` batches and the hold states each process publishes on
``ctlstate/<process>`` when they change; see ``run_status.py``). Requests and replies are msgpack
maps; arrays travel as aosim frames (bytes) inside them. Everything that reads or changes a stage is
done by the loop thread **between iterations**, so a change takes effect at a well-defined iteration,
which is recorded with it in ``audit-<process>.jsonl`` in the run's output directory.

Pause is two-phase so every process holds at the same iteration: ``pause`` makes each process hold
before its next iteration and reply with it; the client then sends ``hold H`` with H the largest of
those, and the processes that are behind run up to H. ``step N`` is ``hold H + N``; ``resume`` clears it.

``exec`` (arbitrary Python in the simulation) exists only when the run was started with exec enabled
and a secret (AOSIM_EXEC_SECRET): each request carries HMAC-SHA256(secret, request fields, nonce,
timestamp); missing, wrong, stale (> 30 s) or replayed authenticators are refused and logged.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import hmac
import io
import json
import queue
import threading
import time
import traceback
import typing
from typing import NoReturn

import msgpack
import numpy as np

from aosim.errors import AosimError, ParamError
from aosim.transport import frames, keys
from aosim.compose.params import coerce, describe_params, to_plain

EXEC_WINDOW_S = 30.0


def pack(obj) -> bytes:
    """Encode a request or reply as msgpack, arrays as aosim frames.

    Parameters
    ----------
    obj : object
        Maps, lists, scalars, str, bytes, numpy scalars and arrays (any shape and dtype).

    Returns
    -------
    bytes
        The msgpack bytes; each array is ``{"__frame__": frame bytes}``.

    Raises
    ------
    TypeError
        For a value of another type.
    """
    return msgpack.packb(obj, use_bin_type=True, default=_default)


def _default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return {"__frame__": array_frame(obj)}
    raise TypeError(f"cannot send {type(obj).__name__}")


def array_frame(arr: np.ndarray, run="ctl", producer="ctl", port="value", iteration=0) -> bytes:
    """Encode an array as an aosim frame (``aosim.transport.frames``).

    Parameters
    ----------
    arr : ndarray
        Any shape and dtype (made C-contiguous).
    run : str, default "ctl"
        The frame header's run.
    producer : str, default "ctl"
        The frame header's producer.
    port : str, default "value"
        The frame header's port.
    iteration : int, default 0
        The frame header's iteration (time 0.0 s).

    Returns
    -------
    bytes
        The encoded frame, header and data.
    """
    arr = np.ascontiguousarray(arr)
    return frames.encode_frame(frames.make_header(run, producer, port, iteration, 0.0, arr), arr)


def answer(payload: bytes, handle) -> bytes:
    """Return the reply to a request: every failure is a reply, never a dead queryable (``Bus.queryable``).

    Parameters
    ----------
    payload : bytes
        The request: a msgpack map with a ``verb``.
    handle : callable
        Takes the request map, returns the result (anything :func:`pack` takes).

    Returns
    -------
    bytes
        Packed ``{ok: True, result}``, or ``{ok: False, error}`` with the error message.
    """
    try:
        req = unpack(payload) if payload else {}
        if not isinstance(req, dict) or not isinstance(req.get("verb"), str):
            raise AosimError("a request is a map with a 'verb'")
        return pack({"ok": True, "result": handle(req)})
    except Exception as exc:
        msg = str(exc) if isinstance(exc, AosimError) else f"{type(exc).__name__}: {exc}"
        return pack({"ok": False, "error": msg})


def unpack(data: bytes):
    """Decode what :func:`pack` encoded, frames back to arrays.

    Parameters
    ----------
    data : bytes
        The msgpack bytes.

    Returns
    -------
    object
        The maps, lists and scalars, each ``{"__frame__": ...}`` decoded to its ndarray.
    """

    def hook(obj):
        if isinstance(obj, dict) and set(obj) == {"__frame__"}:
            return frames.decode_frame(obj["__frame__"])[1]
        return obj

    return msgpack.unpackb(data, raw=False, object_hook=hook, max_bin_len=1 << 31, max_str_len=1 << 24)


def mac(secret: bytes, fields: list) -> str:
    """Return the authenticator of an exec request.

    Parameters
    ----------
    secret : bytes
        The run's exec secret (AOSIM_EXEC_SECRET).
    fields : list
        The request fields (:func:`exec_fields`), msgpack-encoded before hashing.

    Returns
    -------
    str
        HMAC-SHA256 of the fields, in hex.
    """
    return hmac.new(secret, msgpack.packb(fields, use_bin_type=True), hashlib.sha256).hexdigest()


def exec_fields(run_id: str, service: str, code: str, nonce: str, ts: float) -> list:
    """Return the fields of an exec request that its authenticator covers.

    Parameters
    ----------
    run_id : str
        The run's bus id.
    service : str
        The service the code runs in.
    code : str
        The Python source.
    nonce : str
        A random string used once.
    ts : float
        The request's time, in seconds since the epoch (rounded to microseconds).

    Returns
    -------
    list
        ``[run_id, service, "exec", code, nonce, ts]``.
    """
    return [run_id, service, "exec", code, nonce, round(float(ts), 6)]


def _get_path(obj, path: list[str]):
    for part in path:
        if isinstance(obj, (list, tuple)):
            obj = obj[int(part)]
        elif isinstance(obj, dict):
            obj = obj[part]
        else:
            obj = getattr(obj, part)
    return obj


def _field_type(params, path: list[str]):
    """Return (type, metadata) of a dotted parameter path (list indices allowed)."""
    obj, tp, meta = params, type(params), {}
    for part in path:
        if dataclasses.is_dataclass(obj):
            hints = typing.get_type_hints(type(obj))
            fields = {f.name: f for f in dataclasses.fields(obj)}
            if part not in fields:
                raise ParamError(".".join(path), f"unknown parameter {part!r}; valid: {', '.join(sorted(fields))}")
            tp, meta = hints[part], dict(fields[part].metadata)
            obj = getattr(obj, part)
        elif isinstance(obj, list):
            tp = typing.get_args(tp)[0] if typing.get_args(tp) else typing.Any
            if not part.isdigit() or int(part) >= len(obj):
                raise ParamError(".".join(path), f"{part!r} is not an index below {len(obj)}")
            obj = obj[int(part)]
        else:
            raise ParamError(part, "not a parameter path")
    return tp, meta


def _arrays_note(arrays) -> str:
    """Return `` (arrays: a, b)`` for after a parameter error, naming the control arrays a path may also be."""
    return f" (arrays: {', '.join(sorted(arrays))})" if arrays else ""


class ControlledLoop(typing.Protocol):
    """Declare what the control server needs of the loop it serves (``aosim.runtime.scheduler.ProcessRunner``).

    ``cond`` is the loop's condition: the server changes its hold state under it and notifies it; the
    loop waits on it. Everything else is read, or called, only from the loop's own thread between two
    iterations (``before_iteration``), except ``request_stop`` and ``stopping``.

    Parameters
    ----------
    *args, **kwargs
        None: a Protocol is a type, never instantiated.
    """

    process: str  # this process's name
    local: list[str]  # its services, in execution order
    run_id: str
    info: typing.Any  # aosim.stage.RunInfo
    cond: threading.Condition
    stages: dict  # service -> its Stage (the exec namespace)

    def stopping(self) -> bool:
        """Tell whether a stop was requested.

        Returns
        -------
        bool
            True once the loop is stopping.
        """
        ...

    def request_stop(self) -> None:
        """Ask the loop to stop at the next iteration boundary."""
        ...

    def stage(self, name: str):
        """Return a local stage.

        Parameters
        ----------
        name : str
            The service's name.

        Returns
        -------
        aosim.Stage
            Its stage object.
        """
        ...

    def spec(self, name: str, port: str):
        """Return an output port's spec.

        Parameters
        ----------
        name : str
            The service's name.
        port : str
            The output port.

        Returns
        -------
        aosim.stage.PortSpec
            Shape, dtype, units and static meta of the port.
        """
        ...

    def step_ms_last(self, name: str) -> float:
        """Return the duration of a service's last step.

        Parameters
        ----------
        name : str
            The service's name.

        Returns
        -------
        float
            Milliseconds.
        """
        ...

    def flush_stamps(self) -> None:
        """Send the iteration stamps held so far."""
        ...

    def add_observer(self, observer) -> None:
        """Add an observer of the loop (``before_iteration``, ``outputs``).

        Parameters
        ----------
        observer : aosim.runtime.scheduler.Observer
            The observer.
        """
        ...


class ControlServer:
    """Serve the control plane of the stages in one process (see the module docstring).

    It is an observer of the loop (``before_iteration``: apply requests, hold; ``outputs``: keep
    the latest for snapshots).

    Parameters
    ----------
    runner : ControlledLoop
        The loop served (``aosim.runtime.scheduler.ProcessRunner``).
    bus : aosim.transport.bus.Bus
        The process's bus session (``trust`` says who may reach the queryables).
    manifest : aosim.compose.manifest.Manifest
        The run's manifest.
    out_dir : pathlib.Path
        The run's output folder (``audit-<process>.jsonl``).
    log : callable, default print
        Takes one message (str).
    exec_secret : bytes, optional
        The exec secret; None: exec is refused.
    serve_run_status : bool, default False
        Answer ``ctl/_status`` too (when no launcher follows the run's progress).
    """

    def __init__(
        self,
        runner: ControlledLoop,
        bus,
        manifest,
        out_dir,
        log=print,
        exec_secret: bytes | None = None,
        serve_run_status: bool = False,
    ):
        self.runner, self.bus, self.m, self.log = runner, bus, manifest, log
        self.last_outputs: dict = {}  # (service, port) -> (latest array, iteration, meta) for snapshots
        self.process = runner.process if len(runner.local) < len(manifest.services) else "all"
        self.exec_secret = exec_secret
        self.requests: queue.Queue = queue.Queue()
        self.hold_at: int | None = None
        self.next_k = 0
        self.waiting = False  # True while the loop sits in between() (no iteration running)
        self.holding = False  # True while between() holds the loop at a hold point
        self.t_start = time.monotonic()
        self.nonces: dict[str, float] = {}
        self.audit_path = out_dir / f"audit-{self.process}.jsonl"
        # who could have sent a request, as Zenoh established it (docs/security.md): with an
        # authenticated bus only a session that presented the run's client (or participant) password
        # reaches these queryables; ``client`` in an entry is the name the client gave itself
        self.identity = session_identity(getattr(bus, "trust", None))
        self.lock = threading.RLock()  # _authorise holds it when a refusal is audited
        # replies carry each queryable's own key: replies to a wildcard query are consolidated by key
        for name in runner.local:
            bus.queryable(lambda data, n=name: self._on_query(data, n), keys.ctl(name))
        bus.queryable(lambda data: self._on_query(data, None), keys.ctl_run(self.process))
        if serve_run_status:
            bus.queryable(lambda data: self._on_query(data, keys.STATUS_TARGET), keys.ctl_status())
        self._state_pub = bus.publisher(keys.ctlstate(runner.process))
        runner.add_observer(self)

    # ------------------------------------------------------------- queries
    def _on_query(self, data: bytes, service: str | None) -> bytes:
        return answer(data, lambda req: self._handle(req, service))

    def _handle(self, req: dict, service: str | None):
        verb = req["verb"]
        if service is None:
            return self._run_verb(verb, req)
        if service == keys.STATUS_TARGET:
            if verb != "status":
                raise AosimError(f"unknown verb {verb!r} on _status: expected status")
            with self.runner.cond:
                return [self._process_status()]
        if verb == "status":
            return self._status(service)
        if verb == "exec":
            self._authorise(req, service)
        return self._in_loop(lambda: self._service_verb(service, verb, req), req.get("timeout_s", 10.0))

    def _in_loop(self, fn, timeout_s: float):
        """Run ``fn`` in the loop thread between iterations; wait for its result."""
        box: dict = {}
        done = threading.Event()
        self.requests.put((fn, box, done))
        if not done.wait(timeout_s):
            raise AosimError(f"the simulation did not reach an iteration boundary within {timeout_s:.0f} s")
        if "error" in box:
            raise box["error"]
        return box["result"]

    def _run_verb(self, verb: str, req: dict):
        with self.runner.cond:
            if verb == "status":
                return self._process_status()
            if verb == "pause":
                # the next boundary: this one if the loop waits here, else the end of the running iteration
                nxt = self.next_k if self.waiting else self.next_k + 1
                if self.hold_at is None or self.hold_at > nxt:
                    self.hold_at = nxt
                self._hold_changed()
                return {"held_at": self.hold_at}
            if verb == "hold":
                self.hold_at = int(req["at"])
                self._hold_changed()
                return {"hold_at": self.hold_at}
            if verb == "resume":
                self.hold_at = None
                self._hold_changed()
                return {"resumed_at": self.next_k}
        if verb == "stop":
            self.runner.request_stop()
            return {"stopping_at": self.next_k}
        raise AosimError(f"unknown verb {verb!r}: expected status, pause, hold, resume, stop")

    def _hold_changed(self) -> None:
        """Wake the loop and tell the launcher the new hold point (call holding ``runner.cond``)."""
        self.runner.cond.notify_all()
        self._publish_state()

    def _publish_state(self) -> None:
        # rare (pause, hold, resume, entering or leaving a hold): the launcher's run status follows it
        try:
            self.bus.publish_msg(
                self._state_pub,
                {
                    "process": self.runner.process,
                    "held": self.holding,
                    "hold_at": self.hold_at,
                    "iteration": self.next_k,
                },
            )
        except Exception as exc:
            self.log(f"[control] could not publish the hold state: {exc}")

    def _process_status(self):
        elapsed = time.monotonic() - self.t_start
        return {
            "process": self.process,
            "services": list(self.runner.local),
            "iteration": self.next_k,
            "loop_iteration": self.runner.info.loop_index(self.next_k),
            "iterations": self.runner.info.total_iterations,
            "held": self.hold_at is not None and self.next_k >= self.hold_at,
            "hold_at": self.hold_at,
            "rate_hz": self.next_k / elapsed if elapsed > 0 else 0.0,
        }

    def _status(self, service: str):
        st = self._process_status()
        last = self.runner.step_ms_last(service)
        return {
            **st,
            "service": service,
            "impl": self.m.service(service).impl,
            "step_ms_last": last,
            "outputs": sorted(self.m.service(service).cls.outputs),
        }

    # --------------------------------------------------------- in the loop
    def outputs(self, name: str, k: int, values: list) -> None:
        """Keep the latest outputs: a snapshot, answered between iterations, builds its frame from these.

        Parameters
        ----------
        name : str
            The service that finished iteration ``k``.
        k : int
            The iteration.
        values : list of tuple of (str, ndarray, dict)
            ``(port, array, meta)`` per output (``Observer.outputs``).
        """
        last = self.last_outputs
        for port, arr, meta in values:
            last[(name, port)] = (arr, k, meta)

    def before_iteration(self, k: int) -> None:
        """Apply queued requests and hold while paused, before iteration k (the observer hook).

        Parameters
        ----------
        k : int
            The iteration about to start.
        """
        self.between(k)

    def between(self, k: int) -> None:
        """Apply queued requests and hold while paused; called by the loop before iteration k.

        Parameters
        ----------
        k : int
            The iteration about to start.
        """
        with self.runner.cond:
            self.next_k = k
            self.waiting = True
        try:
            while True:
                self._drain()
                with self.runner.cond:
                    held = self.hold_at is not None and k >= self.hold_at
                    if not held or self.runner.stopping():
                        return
                    if not self.holding:
                        self.holding = True
                        self.runner.flush_stamps()  # the launchers see every iteration before the hold
                        self._publish_state()
                    self.runner.cond.wait(0.05)
        finally:
            with self.runner.cond:
                self.waiting = False
                if self.holding:
                    self.holding = False
                    self._publish_state()

    def _drain(self) -> None:
        while True:
            try:
                fn, box, done = self.requests.get_nowait()
            except queue.Empty:
                return
            try:
                box["result"] = fn()
            except Exception as exc:
                box["error"] = exc if isinstance(exc, AosimError) else AosimError(f"{type(exc).__name__}: {exc}")
            done.set()

    def _audit(self, service: str, verb: str, path: str, value, client: str) -> dict:
        entry = {
            "iteration": self.next_k,
            "loop_iteration": self.runner.info.loop_index(self.next_k),
            "service": service,
            "verb": verb,
            "path": path,
            "value": value,
            "identity": self.identity,
            "client": client,
            "time": time.time(),
        }
        with self.lock, open(self.audit_path, "a") as f:
            f.write(json.dumps(entry, default=lambda o: repr(o)) + "\n")
        return entry

    def _service_verb(self, service: str, verb: str, req: dict):
        stage = self.runner.stage(service)
        client = str(req.get("client", "?"))
        if verb == "params":
            live = set(stage.live_params)
            return [{**d, "live": d["name"] in live} for d in describe_params(stage.params)]
        if verb == "get":
            path = str(req["path"])
            arrays = stage.control_arrays()
            if path in arrays:
                return np.array(arrays[path])
            try:
                _field_type(stage.params, path.split("."))
            except ParamError as exc:
                raise ParamError(f"{service}.{exc.key}", exc.expected + _arrays_note(arrays)) from None
            return to_plain(_get_path(stage.params, path.split(".")))
        if verb == "set":
            return self._set(stage, service, str(req["path"]), req.get("value"), req.get("units"), client)
        if verb == "snapshot":
            port = str(req["port"])
            last = self.last_outputs.get((service, port))
            if last is None:
                raise AosimError(f"{service}.{port}: no frame yet (outputs: {sorted(stage.outputs)})")
            arr, iteration, meta = last
            spec = self.runner.spec(service, port)
            meta = {**spec.meta, **meta}
            return {
                "iteration": iteration,
                "units": spec.units,
                "array": np.array(arr),
                "meta": {k: v for k, v in meta.items() if isinstance(v, (str, int, float, bool, list))},
            }
        if verb == "exec":
            return self._exec(service, str(req["code"]), client)
        raise AosimError(f"unknown verb {verb!r}: expected status, params, get, set, snapshot, exec")

    def _set(self, stage, service, path, value, units, client):
        arrays = stage.control_arrays()
        if path in arrays:
            target = arrays[path]
            new = np.asarray(value)
            if new.shape != target.shape:
                raise ParamError(
                    f"{service}.{path}", f"expected an array of shape {list(target.shape)}, got {list(new.shape)}"
                )
            if not np.all(np.isfinite(new)):
                raise ParamError(f"{service}.{path}", "values must be finite")
            target[...] = new.astype(target.dtype)
            entry = self._audit(
                service,
                "set",
                path,
                f"array{list(new.shape)} sha256:{hashlib.sha256(new.tobytes()).hexdigest()[:16]}",
                client,
            )
            return {"applied_at": entry["iteration"]}
        live = set(stage.live_params)
        head = path.split(".")[0]
        try:
            _field_type(stage.params, path.split("."))
        except ParamError as exc:
            raise ParamError(f"{service}.{exc.key}", exc.expected + _arrays_note(arrays)) from None
        if head not in live and path not in live:
            raise ParamError(
                f"{service}.{path}",
                f"not settable while running (live: {sorted(live) or 'none'}; arrays: {sorted(arrays) or 'none'})",
            )
        parts = path.split(".")
        tp, meta = _field_type(stage.params, parts)
        if units is not None and units != meta.get("units", ""):
            raise ParamError(f"{service}.{path}", f"expected units {meta.get('units', '')!r}, got {units!r}")
        new = coerce(tp, value, f"{service}.{path}", meta)
        parent = _get_path(stage.params, parts[:-1])
        old = to_plain(_get_path(stage.params, parts))
        if isinstance(parent, list):
            parent[int(parts[-1])] = new
        else:
            setattr(parent, parts[-1], new)
        try:
            stage.params_changed(path)
        except Exception:
            if isinstance(parent, list):
                parent[int(parts[-1])] = old
            else:
                setattr(parent, parts[-1], old)
            raise
        entry = self._audit(service, "set", path, to_plain(new), client)
        return {"applied_at": entry["iteration"], "old": old, "new": to_plain(new)}

    def _authorise(self, req: dict, service: str) -> None:
        who = str(req.get("client", "?"))

        def refuse(why: str) -> NoReturn:
            self.log(f"[control] refused exec on {service} from {who}: {why}")
            self._audit(service, "exec-refused", "", why, who)
            raise AosimError(f"exec refused: {why}")

        if self.exec_secret is None:
            refuse("exec is not enabled for this run (start it with --enable-exec and AOSIM_EXEC_SECRET)")
        code, nonce, ts, tag = req.get("code"), req.get("nonce"), req.get("ts"), req.get("mac")
        if not tag or not isinstance(nonce, str) or not isinstance(ts, (int, float)) or not isinstance(code, str):
            refuse("no authenticator (mac, nonce, ts)")
        expected = mac(self.exec_secret, exec_fields(self.runner.run_id, service, code, nonce, ts))
        if not hmac.compare_digest(str(tag), expected):
            refuse("wrong authenticator")
        now = time.time()
        if abs(now - float(ts)) > EXEC_WINDOW_S:
            refuse(f"stale request ({now - float(ts):.0f} s old)")
        with self.lock:
            for n, t in list(self.nonces.items()):
                if now - t > 2 * EXEC_WINDOW_S:
                    del self.nonces[n]
            if nonce in self.nonces:
                refuse("replayed request (nonce already used)")
            self.nonces[nonce] = now

    def _exec(self, service: str, code: str, client: str):
        namespace = {
            "np": np,
            "stage": self.runner.stage(service),
            "stages": self.runner.stages,
            "k": self.next_k,
            "result": None,
        }
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            try:
                exec(compile(code, f"<exec {service}>", "exec"), namespace)  # noqa: S102 - authenticated expert verb
            except Exception:
                raise AosimError("exec raised:\n" + traceback.format_exc(limit=4)) from None
        self._audit(service, "exec", "", code, client)
        result = namespace.get("result")
        try:
            pack(result)
        except Exception:
            result = repr(result)
        return {"stdout": out.getvalue(), "result": result}


def session_identity(trust) -> str:
    """Say what Zenoh authenticated about whoever can reach this process's queryables.

    Parameters
    ----------
    trust : aosim.transport.trust.Trust or None
        The bus session's trust settings (``.tls``); None on an unauthenticated bus.

    Returns
    -------
    str
        The identity recorded in the audit log.
    """
    if trust is None:
        return "unauthenticated (bus.auth = false)"
    how = "Zenoh user/password" + (" over mutual TLS (certificate signed by the run's CA)" if trust.tls else "")
    return f"holder of the run's credential ({how})"


def attach_control(runner, bus, manifest, out_dir, log=print, serve_run_status: bool = False):
    """Start a control server for the stages of ``runner``.

    Exec is enabled when ``AOSIM_ENABLE_EXEC=1`` and ``AOSIM_EXEC_SECRET`` is set.

    Parameters
    ----------
    runner : ControlledLoop
        The loop served (``aosim.runtime.scheduler.ProcessRunner``).
    bus : aosim.transport.bus.Bus
        The process's bus session.
    manifest : aosim.compose.manifest.Manifest
        The run's manifest.
    out_dir : pathlib.Path
        The run's output folder (the audit log).
    log : callable, default print
        Takes one message (str).
    serve_run_status : bool, default False
        True when no launcher follows the run's progress (one process for the whole run): the
        server then answers ``ctl/_status`` itself.

    Returns
    -------
    ControlServer
        The server, already an observer of ``runner``.

    Raises
    ------
    AosimError
        When exec is enabled with a secret shorter than 16 characters.
    """
    import os

    secret = os.environ.get("AOSIM_EXEC_SECRET") if os.environ.get("AOSIM_ENABLE_EXEC") == "1" else None
    if secret is not None and len(secret) < 16:
        raise AosimError("AOSIM_EXEC_SECRET must be at least 16 characters to enable exec")
    return ControlServer(runner, bus, manifest, out_dir, log, secret.encode() if secret else None, serve_run_status)
