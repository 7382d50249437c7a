"""Lockstep execution of the stages of one process.

Iteration k of a stage runs when every input of iteration k − delay is there (k − delay < 0 gives
None: the feedback has not produced anything yet). Stages of the process run in the graph's order;
frames from stages in other processes arrive over the bus and are checked for sequence: a lost,
repeated or reordered frame stops the run with a SequenceError, never a silent skip. A producer
waits before iteration k until every remote consumer has finished k − window (credits), which bounds
memory and keeps zero-copy slots from being reused while a reader still holds them.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import traceback
from collections import defaultdict
from pathlib import Path

import numpy as np

from aosim.errors import AosimError, FrameError, SequenceError, ServiceFailed
from aosim.transport import frames
from aosim.transport.bus import Bus, unpack_msg
from aosim.compose.graph import consumers, input_specs_for, run_info
from aosim.transport.lane import LaneReader, LaneWriter, segment_name
from aosim.compose.placement import channel_for, channels, lane_slots
from aosim.runtime.seeding import stage_rng
from aosim.runtime.stamps import StampBatch
from aosim.runtime.timing import Durations
from aosim.stage import InputFrame, Output, StageContext
from aosim.transport.views import ViewPublisher


class StopRun(Exception):
    """Raised inside the loop when a stop was requested (not an error)."""


@dataclasses.dataclass
class _Held:
    frame: InputFrame
    lane: tuple | None = None  # (reader, slot, seq) for zero-copy frames


class ProcessRunner:
    """Runs ``services`` (names, all in this process) of a manifest in lockstep."""

    def __init__(self, manifest, services: list[str], run_id: str, out_dir: Path, log=print):
        self.m = manifest
        self.run_id = run_id
        self.out_dir = Path(out_dir)
        self.log = log
        self.local = [n for n in manifest.order if n in set(services)]
        self.local_set = set(self.local)
        self.process = manifest.service(self.local[0]).process if self.local else "-"
        self.info = run_info(manifest, run_id)
        self.stop_event = threading.Event()
        self.fatal: BaseException | None = None
        self.cond = threading.Condition()
        self.stages = {}
        self._to_close: list[str] = []   # stages whose setup completed and that close() has not closed
        self.step_ms: dict[str, Durations] = defaultdict(Durations)   # per service, ms
        self.iterations_done = 0
        self.rejected_frames = 0
        self.progress: dict[str, int] = defaultdict(lambda: -1)
        self.bus: Bus | None = None
        self._views: ViewPublisher | None = None   # view frames for live viewers, once attached
        self.control = None              # ControlServer, when the control plane is attached
        self.last_outputs: dict = {}     # (service, port) -> (latest array, iteration, meta) for snapshots
        self._held: dict[tuple[str, str], dict[int, _Held]] = defaultdict(dict)
        self._next_iter: dict[tuple[str, str], int] = {}
        self._history: dict[tuple[str, str], dict[int, InputFrame]] = defaultdict(dict)
        self._pubs = {}
        self._lanes: dict[tuple[str, str], LaneWriter] = {}
        self._use_shm: dict[tuple[str, str], bool] = {}
        self._readers: dict[tuple[str, str], LaneReader] = {}
        self.stamps: StampBatch | None = None    # finish times for the launchers (distributed runs)
        self._svc = {sv.name: sv for sv in manifest.services}   # looked up on the hot path
        # per local stage: (port, every, spec, dtype, shape) of each output, checked every iteration
        self._out_plan = {n: [(port, out.every, manifest.specs[n][port], np.dtype(manifest.specs[n][port].dtype),
                               tuple(manifest.specs[n][port].shape))
                              for port, out in self._svc[n].cls.outputs.items()] for n in self.local}
        cons = consumers(manifest)
        self._remote_consumers = {
            n: sorted({c for port in manifest.service(n).cls.outputs for c, _, _ in cons.get((n, port), [])
                       if c not in self.local_set}) for n in self.local}
        # how long a local history entry is needed: the largest delay among local consumers
        self._keep = defaultdict(int)
        for (src, port), lst in cons.items():
            for c, _, d in lst:
                if c in self.local_set:
                    self._keep[(src, port)] = max(self._keep[(src, port)], d)
        # frames from other processes are released once the most delayed local consumer used them
        self._remote_delay = {key: d for key, d in self._keep.items() if key[0] not in self.local_set}
        self._remote_sources = sorted({(e.source, e.port) for n in self.local
                                       for edges in self._svc[n].inputs.values() for e in edges
                                       if e.source not in self.local_set})

    # ----------------------------------------------------------------- setup
    def setup(self) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        for name in self.local:
            s = self.m.service(name)
            stage = s.cls(name, s.params, self.info)
            ctx = StageContext(name=name, run=self.info, rng=stage_rng(self.m.run.seed, s.seed_name or name),
                               input_specs=input_specs_for(self.m, s, self.m.specs), out_dir=self.out_dir,
                               log=self.log)
            try:
                stage.setup(ctx)
            except AosimError:
                raise
            except Exception as exc:
                raise ServiceFailed(f"service {name} failed in setup: {type(exc).__name__}: {exc}") from exc
            self.stages[name] = stage
            self._to_close.append(name)

    def attach(self, bus: Bus, progress: bool = True) -> None:
        """Declare publishers and subscribers; call before the start barrier. ``progress=False``
        (all stages in one process): no progress messages, nobody needs credits."""
        self.bus = bus
        self._send_progress = progress
        slots = lane_slots(self.m)
        cons = consumers(self.m)
        for name in self.local:
            for port in self.m.service(name).cls.outputs:
                if all(c in self.local_set for c, _, _ in cons.get((name, port), [])):
                    continue   # every consumer runs in this process: nothing goes on the bus
                chans = channels(self.m, name, port)
                self._use_shm[(name, port)] = "shm" in chans   # decided once: the placement is fixed
                if "shm" in chans or "tcp" in chans:
                    self._pubs[(name, port, "data")] = bus.publisher("data", name, port)
                if "lane" in chans:
                    self._pubs[(name, port, "lane")] = bus.publisher("lane", name, port)
                    spec = self.m.specs[name][port]
                    self._lanes[(name, port)] = LaneWriter(segment_name(self.run_id, name, port), spec.nbytes, slots)
        for name in self.local:
            for port, edges in self.m.service(name).inputs.items():
                for e in edges:
                    src = (e.source, e.port)
                    if e.source in self.local_set or src in self._next_iter:
                        continue
                    self._next_iter[src] = 0
                    mode = channel_for(self.m, e.source, e.port, self.process)
                    if mode == "lane":
                        spec = self.m.specs[e.source][e.port]
                        self._readers[src] = LaneReader(segment_name(self.run_id, e.source, e.port),
                                                        spec.nbytes, slots)
                        bus.subscribe(lambda data, src=src: self._on_frame(src, data, lane=True),
                                      "lane", e.source, e.port)
                    else:
                        bus.subscribe(lambda data, src=src: self._on_frame(src, data, lane=False),
                                      "data", e.source, e.port)
        self._progress_pubs = {n: bus.publisher("progress", n) for n in self.local}
        if progress:
            stamp_pub = bus.publisher("stamps", self.process)
            self.stamps = StampBatch(self.process, lambda msg: bus.publish_msg(stamp_pub, msg))
        # late-joining viewers: every output on view/<svc>/<port>, only while someone listens
        self._views = ViewPublisher(bus, self.run_id, {(n, port): self.m.specs[n][port] for n in self.local
                                                       for port in self.m.service(n).cls.outputs},
                                    self.m.bus.view_interval_s, log=self.log)
        # credits and the final drain need the progress of this process's remote consumers only: one
        # key each, not progress/* (every service's report, every iteration, woke every process)
        for c in sorted({c for lst in self._remote_consumers.values() for c in lst}):
            bus.subscribe(self._on_progress, "progress", c)

    # ------------------------------------------------------------ bus input
    def _reject(self, why: str) -> None:
        self.rejected_frames += 1
        if self.rejected_frames <= 10 or self.rejected_frames % 1000 == 0:
            self.log(f"[{self.process}] rejected frame #{self.rejected_frames}: {why}")

    def _on_frame(self, src: tuple[str, str], data: bytes, lane: bool) -> None:
        try:
            header, arr = frames.decode_frame(data)
            spec = self.m.specs[src[0]][src[1]]
            if (header.run, header.producer, header.port) != (self.run_id, src[0], src[1]):
                raise FrameError(f"frame of {header.run}/{header.producer}.{header.port} on {src[0]}.{src[1]}")
            if header.dtype != spec.dtype or tuple(header.shape) != tuple(spec.shape):
                raise FrameError(f"{src[0]}.{src[1]}: {header.dtype}{list(header.shape)}, "
                                 f"expected {spec.dtype}{list(spec.shape)}")
            held_lane = None
            if lane:
                if header.lane is None:
                    raise FrameError(f"{src[0]}.{src[1]}: inline frame on the lane key")
                reader = self._readers[src]
                arr = reader.view(header)
                held_lane = (reader, header.lane["slot"], header.lane["seq"])
            elif header.lane is not None:
                raise FrameError(f"{src[0]}.{src[1]}: lane descriptor on the inline key")
        except FrameError as exc:
            self._reject(str(exc))
            return
        except Exception as exc:  # a frame must never take the service down
            self._reject(f"{type(exc).__name__}: {exc}")
            return
        frame = InputFrame(array=arr, iteration=header.iteration, time_s=header.time_s, units=header.units,
                           meta={**spec.meta, **header.meta}, producer=src[0], port=src[1])
        with self.cond:
            expected = self._next_iter[src]
            if header.iteration != expected:
                self._fail(SequenceError(f"{self.process}: frame {header.iteration} of {src[0]}.{src[1]} arrived, "
                                         f"expected {expected}: a frame was lost, repeated or reordered"))
                return
            self._next_iter[src] = expected + 1
            self._held[src][header.iteration] = _Held(frame, held_lane)
            self.cond.notify_all()

    def _on_progress(self, data: bytes) -> None:
        msg = unpack_msg(data)
        if not msg or not isinstance(msg.get("service"), str) or not isinstance(msg.get("k"), int):
            return
        with self.cond:
            if msg["k"] > self.progress[msg["service"]]:
                self.progress[msg["service"]] = msg["k"]
                self.cond.notify_all()

    def _fail(self, exc: BaseException) -> None:
        with self.cond:
            if self.fatal is None:
                self.fatal = exc
            self.stop_event.set()
            self.cond.notify_all()

    def request_stop(self) -> None:
        with self.cond:
            self.stop_event.set()
            self.cond.notify_all()

    # ------------------------------------------------------------- the loop
    def _wait(self, ready, what: str) -> None:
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
        if e.source in self.local_set:
            return self._history[src][j]
        held = self._held[src]
        self._wait(lambda: j in held, f"{src} {j}")
        h = held[j]
        if h.lane is not None:
            reader, slot, seq = h.lane
            reader.check(slot, seq)
        return h.frame

    def _release(self, k: int) -> None:
        """Drop frames no local consumer needs after iteration k (checking zero-copy slots)."""
        for src in self._remote_sources:
            held = self._held[src]
            with self.cond:
                old = [j for j in held if j <= k - self._remote_delay[src]]
                for j in old:
                    h = held.pop(j)
                    if h.lane is not None:
                        reader, slot, seq = h.lane
                        reader.check(slot, seq)
        for src, hist in self._history.items():
            for j in [j for j in hist if j < k - self._keep[src]]:
                del hist[j]

    def _publish(self, name: str, port: str, k: int, arr: np.ndarray, meta: dict) -> None:
        spec = self.m.specs[name][port]
        t = k * self.info.dt_s
        lane = self._lanes.get((name, port))
        if lane is not None:
            slot, seq, offset = lane.write(arr)
            header = frames.make_header(self.run_id, name, port, k, t, arr, units=spec.units, meta=meta,
                                        lane={"segment": lane.name, "slot": slot, "seq": seq, "offset": offset,
                                              "nbytes": arr.nbytes})
            self.bus.put(self._pubs[(name, port, "lane")], frames.encode_frame(header, None), use_shm=False)
        pub = self._pubs.get((name, port, "data"))
        if pub is not None:
            header = frames.make_header(self.run_id, name, port, k, t, arr, units=spec.units, meta=meta)
            self.bus.put(pub, frames.encode_frame(header, arr), use_shm=self._use_shm[(name, port)])

    def _step_stage(self, name: str, k: int) -> None:  # noqa: C901 (known: issue #18 item 5 breaks it up)
        s = self._svc[name]
        stage = self.stages[name]
        remote = self._remote_consumers[name]
        if remote:
            window = self.m.bus.window
            self._wait(lambda: all(self.progress[c] >= k - window for c in remote), "credits")
        kwargs = {}
        for port, edges in s.inputs.items():
            got = [self._input(e, k) for e in edges]
            kwargs[port] = got if s.cls.inputs[port].many else (got[0] if got else None)
        t0 = time.perf_counter()
        try:
            outs = stage.step(k, **kwargs)
        except AosimError as exc:
            raise ServiceFailed(f"service {name} failed at iteration {k}: {exc}") from exc
        except Exception as exc:
            raise ServiceFailed(f"service {name} failed at iteration {k}: {type(exc).__name__}: {exc}\n"
                                + traceback.format_exc(limit=8)) from exc
        self.step_ms[name].add((time.perf_counter() - t0) * 1e3)
        outs = outs or {}
        t = k * self.info.dt_s
        views = self._views
        if views is not None:
            now = time.monotonic()
            views.refresh(now)
            t_view = max(self.info.loop_index(k), 0) * self.info.dt_s
        for port, every, spec, dtype, shape in self._out_plan[name]:
            if port not in outs:
                if every > 1 and k % every:
                    continue
                raise ServiceFailed(f"service {name} returned no {port!r} at iteration {k}")
            value = outs[port]
            arr, meta = (value.array, value.meta) if isinstance(value, Output) else (value, {})
            arr = np.ascontiguousarray(arr)
            if arr.dtype != dtype or arr.shape != shape:
                raise ServiceFailed(f"service {name} output {port!r} is {arr.dtype}{list(arr.shape)}, "
                                    f"declared {spec.dtype}{list(spec.shape)}")
            key = (name, port)
            if key in self._keep:
                # a delayed local consumer reads it after the producer's next step: keep a copy
                keep = arr.copy() if self._keep[key] > 0 else arr
                self._history[key][k] = InputFrame(keep, k, t, spec.units, {**spec.meta, **meta} if meta
                                                   else spec.meta, name, port)
            if self.bus is not None:
                if (name, port, "data") in self._pubs or key in self._lanes:
                    self._publish(name, port, k, arr, meta)
            if views is not None:
                views.offer(key, k, t_view, arr, meta, now)
            if self.control is not None:
                # (array, iteration, meta): a snapshot, answered between iterations, builds the frame
                self.last_outputs[key] = (arr, k, meta)
        if self.bus is not None and self._send_progress:
            self.bus.publish_msg(self._progress_pubs[name], {"service": name, "k": k})
        with self.cond:
            self.progress[name] = k

    def run(self, iterations: int | None = None, on_iteration=None) -> dict:
        """Run the loop; returns {service: {"sections": ..., "timing": ...}}. Stops cleanly on request."""
        n = self.info.total_iterations if iterations is None else iterations
        every = self.m.run.checkpoint_every
        status = "completed"
        try:
            for k in range(n):
                if self.control is not None:
                    self.control.between(k)
                if self.stop_event.is_set():
                    raise StopRun()
                for name in self.local:
                    self._step_stage(name, k)
                if self.stamps is not None:
                    self.stamps.finished()
                self._release(k)
                self.iterations_done = k + 1
                if every and (k + 1) % every == 0:
                    for stage in self.stages.values():
                        stage.checkpoint()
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
        remote = sorted({c for lst in self._remote_consumers.values() for c in lst})
        if remote:
            self._wait(lambda: all(self.progress[c] >= n - 1 for c in remote), "drain")

    def finish(self, status: str) -> dict:
        if self.stamps is not None:
            try:
                self.stamps.flush()   # before the final event: the launchers' iteration times end here
            except Exception as exc:   # the outputs below matter more
                self.log(f"[{self.process}] could not send the last iteration stamps: {exc}")
        self._close_views()
        results = {}
        for name, stage in self.stages.items():
            sections = stage.finish() or {}
            ms = self.step_ms.get(name) or Durations()
            results[name] = {"sections": sections, "status": status, "iterations": self.iterations_done,
                             "timing": {"step_ms_median": ms.median, "step_ms_mean": ms.mean}}
        if self.rejected_frames:
            for r in results.values():
                r["rejected_frames"] = self.rejected_frames
        return results

    def _close_views(self) -> None:
        """The last partial view batches go out; the sender thread stops before the bus closes."""
        if self._views is not None:
            self._views.close()
            if self._views.dropped or self._views.failed:
                self.log(f"[{self.process}] view frames: {self._views.dropped} dropped (sender behind), "
                         f"{self._views.failed} not sent")

    def close(self) -> None:
        """End of the process: every set-up stage's ``close`` (its errors logged, not raised: the
        run's own outcome is already decided), then the view sender and the zero-copy lanes."""
        closing, self._to_close = self._to_close, []   # once, even if close() is called again
        for name in closing:
            try:
                self.stages[name].close()
            except Exception as exc:
                self.log(f"[{self.process}] service {name} failed to close: {type(exc).__name__}: {exc}")
        self._close_views()
        for lane in self._lanes.values():
            lane.close()
        for reader in self._readers.values():
            reader.close()
        self._held.clear()
