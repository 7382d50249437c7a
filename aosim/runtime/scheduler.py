"""Lockstep execution of the stages of one process.

Iteration k of a stage runs when every input of iteration k − delay is there (k − delay < 0 gives
None: the feedback has not produced anything yet). Stages of the process run in the plan's order;
frames from stages in other processes arrive over the bus and are checked for sequence: a lost,
repeated or reordered frame stops the run with a SequenceError, never a silent skip. A producer
waits before iteration k until every remote consumer has finished k − window (credits), which bounds
memory and keeps zero-copy slots from being reused while a reader still holds them.

The parts: :class:`~aosim.runtime.lockstep.Lockstep` (the rules: order, history, delays, credits; no
I/O), :class:`~aosim.runtime.inbox.Inbox` (frames from other processes: checks, sequence, holding),
:class:`~aosim.runtime.outbox.Outbox` (publishers, lanes, progress, stamps) and observers (live
views, the control server) told of every iteration and output. :class:`ProcessRunner` steps the
stages and waits; with no bus attached (one process, nothing to attach) it does no I/O but its
stages' own.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from aosim.compose.graph import input_specs_for
from aosim.compose.plan import Plan, compile_plan
from aosim.errors import AosimError, ServiceFailed
from aosim.runtime.inbox import Inbox
from aosim.runtime.lockstep import Lockstep
from aosim.runtime.outbox import Outbox
from aosim.runtime.seeding import stage_rng
from aosim.runtime.timing import Durations
from aosim.stage import InputFrame, Output, Stage, StageContext
from aosim.transport import keys
from aosim.transport.bus import unpack_msg
from aosim.transport.views import ViewPublisher

if TYPE_CHECKING:
    from aosim.runtime.checkpoint import CheckpointWriter


class StopRun(Exception):
    """Raised inside the loop when a stop was requested (not an error)."""


class Observer:
    """Watch the loop without taking part in lockstep (live views, the control server).

    Both hooks run on the loop's thread and must be quick.
    """

    def before_iteration(self, k: int) -> None:
        """Run before iteration ``k`` starts (between two iterations: the stages are idle).

        Parameters
        ----------
        k : int
            The iteration about to start.
        """

    def outputs(self, name: str, k: int, values: list) -> None:
        """Take the outputs of service ``name`` at iteration ``k``.

        Parameters
        ----------
        name : str
            The service that finished iteration ``k``.
        k : int
            The iteration.
        values : list of tuple of (str, ndarray, dict)
            ``(port, array, meta)`` per output, arrays of the port's declared shape and dtype,
            which the stage may reuse after this returns.
        """


class ViewObserver(Observer):
    """Hand every output to the live-view publisher (``aosim.transport.views``).

    Parameters
    ----------
    views : aosim.transport.views.ViewPublisher
        The publisher.
    info : aosim.stage.RunInfo
        The run's timing (``loop_index``, ``dt_s`` in seconds) for the views' time stamps.
    """

    def __init__(self, views: ViewPublisher, info):
        self.views, self.info = views, info

    def outputs(self, name: str, k: int, values: list) -> None:
        views = self.views
        now = time.monotonic()
        views.refresh(now)
        t_view = max(self.info.loop_index(k), 0) * self.info.dt_s
        for port, arr, meta in values:
            views.offer((name, port), k, t_view, arr, meta, now)


class ProcessRunner:
    """Run ``services`` (names, all in this process) of a manifest in lockstep.

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The run's manifest (stage classes and parameters).
    services : list of str
        The services of this process.
    run_id : str
        The run's bus name.
    out_dir : Path
        Where stages write their files.
    log : callable
        ``log(text)``.
    plan : aosim.compose.plan.Plan, optional
        The run's plan, as the launcher compiled it (compiled here if not given).
    """

    def __init__(self, manifest, services: list[str], run_id: str, out_dir: Path, log=print, plan: Plan | None = None):
        self.m = manifest
        self.plan = plan = plan if plan is not None else compile_plan(manifest)
        self.run_id = run_id
        self.out_dir = Path(out_dir)
        self.log = log
        self._svc = {sv.name: sv for sv in manifest.services}  # looked up on the hot path
        self.lockstep = Lockstep(
            plan.order, services, {n: s.inputs for n, s in self._svc.items()}, plan.consumers, manifest.bus.window
        )
        self.local = self.lockstep.local
        self.process = self._svc[self.local[0]].process if self.local else "-"
        self.info = plan.run_info(run_id)
        self.stop_event = threading.Event()
        self.fatal: BaseException | None = None
        self.cond = threading.Condition()
        self.stages: dict[str, Stage] = {}
        self._to_close: list[str] = []  # stages whose setup completed and that close() has not closed
        self.step_ms: dict[str, Durations] = defaultdict(Durations)  # per service, ms
        self.iterations_done = 0
        self.start_iteration = 0  # > 0 when resumed from a checkpoint (aosim.runtime.checkpoint.restore_runner)
        self.checkpoints: CheckpointWriter | None = (
            None  # the CheckpointWriter, made by run() when run.checkpoint_every > 0
        )
        # what the loop is doing now, for the stall watchdog (watchdog.describe): ("step", service, k),
        # ("frame", source, port, k) or ("credits", service, k); a tuple assigned, nothing formatted
        self.activity: tuple | None = None
        self.bus = None
        self.inbox = Inbox(run_id, self.process, plan, self.lockstep.remote_sources, self.cond, self._fail, log)
        self.outbox: Outbox | None = None  # once attached to a bus
        self._views: ViewPublisher | None = None
        self.observers: list[Observer] = []
        # per local stage: (port, every, spec, dtype, shape) of each output, checked every iteration
        self._out_plan = {
            n: [
                (
                    port,
                    out.every,
                    plan.specs[n][port],
                    np.dtype(plan.specs[n][port].dtype),
                    tuple(plan.specs[n][port].shape),
                )
                for port, out in self._svc[n].cls.outputs.items()
            ]
            for n in self.local
        }

    @property
    def rejected_frames(self) -> int:
        """Number of frames from other processes the inbox rejected."""
        return self.inbox.rejected_frames

    @property
    def stamps(self):
        """The outbox's iteration-stamp batch (``stamps.StampBatch``); None before `attach`."""
        return self.outbox.stamps if self.outbox is not None else None

    # ----------------------------------------------------------------- setup
    def setup(self) -> None:
        """Make and set up every local stage (the output folder too).

        Raises
        ------
        ServiceFailed
            When a stage's set-up raises anything but an AosimError (which passes as it is).
        """
        self.out_dir.mkdir(parents=True, exist_ok=True)
        for name in self.local:
            s = self._svc[name]
            stage = s.cls(name, s.params, self.info)
            ctx = StageContext(
                name=name,
                run=self.info,
                rng=stage_rng(self.m.run.seed, s.seed_name or name),
                input_specs=input_specs_for(self.m, s, self.plan.specs),
                out_dir=self.out_dir,
                log=self.log,
            )
            try:
                stage.setup(ctx)
            except AosimError:
                raise
            except Exception as exc:
                raise ServiceFailed(
                    f"service {name} failed in setup: {type(exc).__name__}: {exc}", service=name
                ) from exc
            self.stages[name] = stage
            self._to_close.append(name)

    def attach(self, bus, progress: bool = True) -> None:
        """Declare publishers and subscribers; call before the start barrier.

        Parameters
        ----------
        bus : aosim.transport.bus.Bus
            The process's bus session.
        progress : bool, default True
            False (all stages in one process): no progress messages, nobody needs credits.
        """
        self.bus = bus
        self.outbox = Outbox(
            bus,
            self.run_id,
            self.process,
            self.plan,
            {n: tuple(self._svc[n].cls.outputs) for n in self.local},
            self.lockstep.read_elsewhere,
            progress,
        )
        self.inbox.subscribe(bus)
        # late-joining viewers: every output on view/<svc>/<port>, only while someone listens
        self._views = ViewPublisher(
            bus,
            self.run_id,
            {(n, port): self.plan.specs[n][port] for n in self.local for port in self._svc[n].cls.outputs},
            self.m.bus.view_interval_s,
            log=self.log,
        )
        self.observers.insert(0, ViewObserver(self._views, self.info))
        # credits and the final drain need the progress of this process's remote consumers only: one
        # key each, not progress/* (every service's report, every iteration, woke every process)
        for c in self.lockstep.all_remote_consumers:
            bus.subscribe(self._on_progress, keys.progress(c))

    def add_observer(self, observer: Observer) -> None:
        """Add an observer told of every iteration and output.

        Parameters
        ----------
        observer : Observer
            The observer (its hooks run on the loop's thread).
        """
        self.observers.append(observer)

    # ------------------------------------------------------------ bus input
    def _on_progress(self, data: bytes) -> None:
        msg = unpack_msg(data)
        if not msg or not isinstance(msg.get("service"), str) or not isinstance(msg.get("k"), int):
            return
        with self.cond:
            if self.lockstep.note_progress(msg["service"], msg["k"]):
                self.cond.notify_all()

    def _fail(self, exc: BaseException) -> None:
        """Stop the loop with an error; the first one is raised by `run`.

        Parameters
        ----------
        exc : BaseException
            The error.
        """
        with self.cond:
            if self.fatal is None:
                self.fatal = exc
            self.stop_event.set()
            self.cond.notify_all()

    fail = _fail

    def request_stop(self) -> None:
        """Ask the loop to stop cleanly before the next iteration or wait."""
        with self.cond:
            self.stop_event.set()
            self.cond.notify_all()

    # ------------------------------------------- what the control server uses
    def stopping(self) -> bool:
        """Tell whether a stop was requested (or the run failed).

        Returns
        -------
        bool
            True once the stop event is set.
        """
        return self.stop_event.is_set()

    def stage(self, name: str):
        """Return a local stage.

        Parameters
        ----------
        name : str
            The service's name.

        Returns
        -------
        aosim.Stage
            The stage object.
        """
        return self.stages[name]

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
        return self.plan.specs[name][port]

    def step_ms_last(self, name: str) -> float:
        """Return the duration of a service's last step.

        Parameters
        ----------
        name : str
            The service's name.

        Returns
        -------
        float
            Milliseconds; 0.0 before its first step.
        """
        ms = self.step_ms.get(name)
        return ms.last if ms is not None and ms.last is not None else 0.0

    def flush_stamps(self) -> None:
        """Send the iteration stamps held so far (nothing without a bus)."""
        if self.stamps is not None:
            self.stamps.flush()

    # ------------------------------------------------------------- the loop
    def _wait(self, ready) -> None:
        with self.cond:
            while not ready():
                if self.fatal is not None:
                    raise self.fatal
                if self.stop_event.is_set():
                    raise StopRun()
                self.cond.wait(0.2)

    def _input(self, e, k: int):
        j = k - e.delay
        if j < 0:
            return None
        src = (e.source, e.port)
        if self.lockstep.is_local(e.source):
            return self.lockstep.history(src, j)
        held = self.inbox.held[src]
        self.activity = ("frame", e.source, e.port, j)
        self._wait(lambda: j in held)
        return self.inbox.take(src, j)

    def _release(self, k: int) -> None:
        """Drop the frames no local consumer needs after iteration k (checking zero-copy slots)."""
        for src in self.lockstep.remote_sources:
            self.inbox.release(src, self.lockstep.release_through(src, k))
        self.lockstep.forget(k)

    def _gather(self, name: str, k: int) -> dict:
        """Return the inputs of ``name`` at iteration ``k``, waiting for credits and remote frames."""
        lockstep = self.lockstep
        if lockstep.remote_consumers[name]:
            self.activity = ("credits", name, k)
            self._wait(lambda: lockstep.may_start(name, k))
        kwargs = {}
        inputs = self._svc[name].cls.inputs
        for port, edges in lockstep.inputs[name].items():
            got = [self._input(e, k) for e in edges]
            kwargs[port] = got if inputs[port].many else (got[0] if got else None)
        return kwargs

    def _call_step(self, name: str, k: int, kwargs: dict) -> dict:
        self.activity = ("step", name, k)
        t0 = time.perf_counter()
        try:
            outs = self.stages[name].step(k, **kwargs)
        except AosimError as exc:
            raise ServiceFailed(f"service {name} failed at iteration {k}: {exc}", service=name) from exc
        except Exception as exc:
            raise ServiceFailed(
                f"service {name} failed at iteration {k}: {type(exc).__name__}: {exc}\n"
                + traceback.format_exc(limit=8),
                service=name,
            ) from exc
        self.step_ms[name].add((time.perf_counter() - t0) * 1e3)
        return outs or {}

    def _checked(self, name: str, k: int, outs: dict) -> list:
        """Return [(port, spec, array, meta)] of a step's outputs, checked against their specs."""
        values = []
        for port, every, spec, dtype, shape in self._out_plan[name]:
            if port not in outs:
                if every > 1 and k % every:
                    continue
                raise ServiceFailed(f"service {name} returned no {port!r} at iteration {k}", service=name)
            value = outs[port]
            arr, meta = (value.array, value.meta) if isinstance(value, Output) else (value, {})
            arr = np.ascontiguousarray(arr)
            if arr.dtype != dtype or arr.shape != shape:
                raise ServiceFailed(
                    f"service {name} output {port!r} is {arr.dtype}{list(arr.shape)}, "
                    f"declared {spec.dtype}{list(spec.shape)}",
                    service=name,
                )
            values.append((port, spec, arr, meta))
        return values

    def _step_stage(self, name: str, k: int) -> None:
        outs = self._call_step(name, k, self._gather(name, k))
        t = k * self.info.dt_s
        lockstep, outbox = self.lockstep, self.outbox
        values = self._checked(name, k, outs)
        for port, spec, arr, meta in values:
            key = (name, port)
            if lockstep.keeps(key):
                # a delayed local consumer reads it after the producer's next step: keep a copy
                keep = arr.copy() if lockstep.needs_copy(key) else arr
                lockstep.record(
                    key, k, InputFrame(keep, k, t, spec.units, {**spec.meta, **meta} if meta else spec.meta, name, port)
                )
            if outbox is not None and key in outbox.sends:
                outbox.publish(name, port, k, t, arr, meta, spec.units)
        if self.observers:
            shown = [(port, arr, meta) for port, _spec, arr, meta in values]
            for observer in self.observers:
                observer.outputs(name, k, shown)
        if outbox is not None:
            outbox.report(name, k)
        with self.cond:
            lockstep.progress[name] = k

    def run(self, iterations: int | None = None, on_iteration=None) -> dict:
        """Run the loop; stop cleanly on request.

        Parameters
        ----------
        iterations : int, optional
            Run up to this iteration (exclusive); default the run's total iterations.
        on_iteration : callable, optional
            Called with ``k`` (int) after each iteration.

        Returns
        -------
        dict
            ``{service: {"sections": ..., "status": ..., "iterations": ..., "timing": ...}}``
            (:meth:`finish`).

        Raises
        ------
        BaseException
            The first error of the run (a stage's ``ServiceFailed``, a ``SequenceError``...).
        """
        n = self.info.total_iterations if iterations is None else iterations
        every = self.m.run.checkpoint_every
        if every and self.checkpoints is None:
            from aosim.runtime.checkpoint import CheckpointWriter

            self.checkpoints = CheckpointWriter(self)
        if self.stamps is not None:
            self.stamps.k0 = self.start_iteration  # stamps count iterations from where the loop starts
        status = "completed"
        try:
            for k in range(self.start_iteration, n):
                for observer in self.observers:
                    observer.before_iteration(k)
                if self.stop_event.is_set():
                    raise StopRun()
                for name in self.local:
                    self._step_stage(name, k)
                if self.outbox is not None:
                    self.outbox.finished_iteration()
                self._release(k)
                self.iterations_done = k + 1
                if every and (k + 1) % every == 0:
                    for stage in self.stages.values():
                        stage.checkpoint()
                    if k + 1 < n and self.checkpoints is not None:
                        self.checkpoints.save(k + 1)  # the complete state, to resume at k + 1
                if on_iteration is not None:
                    on_iteration(k)
            self._drain(n)
        except StopRun:
            status = "stopped"
        if self.fatal is not None:
            raise self.fatal
        return self.finish(status)

    def _drain(self, n: int) -> None:
        """Wait until remote consumers have used the last frames (so nothing is in flight at exit)."""
        if self.lockstep.all_remote_consumers:
            self._wait(lambda: self.lockstep.drained(n))

    def finish(self, status: str) -> dict:
        """Flush the stamps, close the views and collect every local stage's results.

        Parameters
        ----------
        status : str
            The run's status: ``"completed"``, ``"stopped"`` or ``"failed"``.

        Returns
        -------
        dict
            Per service: ``sections`` (its ``finish()``), ``status``, ``iterations`` done,
            ``timing`` (``step_ms_median``, ``step_ms_mean`` in milliseconds) and
            ``rejected_frames`` when frames were rejected.
        """
        if self.stamps is not None:
            try:
                self.stamps.flush()  # before the final event: the launchers' iteration times end here
            except Exception as exc:  # the outputs below matter more
                self.log(f"[{self.process}] could not send the last iteration stamps: {exc}")
        self._close_views()
        results = {}
        for name, stage in self.stages.items():
            sections = stage.finish() or {}
            ms = self.step_ms.get(name) or Durations()
            results[name] = {
                "sections": sections,
                "status": status,
                "iterations": self.iterations_done,
                "timing": {"step_ms_median": ms.median, "step_ms_mean": ms.mean},
            }
        if self.rejected_frames:
            for r in results.values():
                r["rejected_frames"] = self.rejected_frames
        return results

    def _close_views(self) -> None:
        """Send the last partial view batches; the sender thread stops before the bus closes."""
        if self._views is not None:
            self._views.close()
            if self._views.dropped or self._views.failed:
                self.log(
                    f"[{self.process}] view frames: {self._views.dropped} dropped (sender behind), "
                    f"{self._views.failed} not sent"
                )

    def close(self) -> None:
        """Close every set-up stage, then the view sender and the zero-copy lanes (end of the process).

        A stage's ``close`` errors are logged, not raised: the run's own outcome is already decided.
        """
        closing, self._to_close = self._to_close, []  # once, even if close() is called again
        for name in closing:
            try:
                self.stages[name].close()
            except Exception as exc:
                self.log(f"[{self.process}] service {name} failed to close: {type(exc).__name__}: {exc}")
        self._close_views()
        if self.outbox is not None:
            self.outbox.close()
        self.inbox.close()
