"""Small stages for testing the runtime without physics (importable by worker processes)."""

from __future__ import annotations

import dataclasses
import json
import time
import zlib

import numpy as np

from aosim.compose.params import param
from aosim import In, Out, Output, PortSpec, Stage


@dataclasses.dataclass
class SourceParams:
    size: int = param(4, gt=0, doc="elements per frame")
    sleep_s: float = param(0.0, ge=0.0)
    fail_at: int = param(-1, doc="raise at this iteration (-1: never)")
    stamps: bool = param(False, doc="report the wall time (s) at which each step started")
    hang_at: int = param(-1, doc="at this iteration, step() sleeps hang_s (-1: never): a stage that hangs")
    hang_s: float = param(600.0, ge=0.0, doc="how long a hung step sleeps", units="s")


class Source(Stage):
    """Frame k = k + a seeded random vector (float32, ``size`` elements)."""

    outputs = {"out": Out(units="m")}
    Params = SourceParams

    @classmethod
    def output_specs(cls, params, run, input_specs):
        return {"out": PortSpec((params.size,), "float32", "m", {"kind": "test"})}

    def setup(self, ctx):
        self.rng = ctx.rng
        self.buf = np.empty(self.params.size, dtype=np.float32)
        self.started_s: list[float] = []

    def step(self, k):
        if self.params.stamps:
            self.started_s.append(time.time())
        if k == self.params.fail_at:
            raise RuntimeError(f"deliberate failure at {k}")
        if k == self.params.hang_at:
            time.sleep(self.params.hang_s)
        if self.params.sleep_s:
            time.sleep(self.params.sleep_s)
        self.buf[...] = k + self.rng.standard_normal(self.params.size)
        return {"out": Output(self.buf, {"k": k})}

    def finish(self):
        return {"sources": {self.name: {"started_s": self.started_s}}} if self.params.stamps else {}


@dataclasses.dataclass
class MixParams:
    gain: float = param(0.5)
    sleep_s: float = param(0.0, ge=0.0)


class Mix(Stage):
    """out_k = in_k + gain * feedback_{k-d} (feedback optional): a loop with a delayed edge."""

    inputs = {"x": In(), "feedback": In(optional=True)}
    outputs = {"out": Out(units="m")}
    Params = MixParams

    @classmethod
    def output_specs(cls, params, run, input_specs):
        x = input_specs["x"]
        return {"out": PortSpec(x.shape, "float32", "m")}

    def setup(self, ctx):
        self.buf = np.empty(ctx.input_specs["x"].shape, dtype=np.float32)

    def step(self, k, x, feedback):
        if self.params.sleep_s:
            time.sleep(self.params.sleep_s)
        assert x.iteration == k
        self.buf[...] = x.array
        if feedback is not None:
            self.buf += np.float32(self.params.gain) * feedback.array
        return {"out": self.buf}


@dataclasses.dataclass
class SinkParams:
    sleep_s: float = param(0.0, ge=0.0, doc="time each step takes, s")
    stamps: bool = param(False, doc="report the wall time (s) at which each step finished")
    close_marker: bool = param(False, doc="close() writes closed_<name>.json (the runtime called it)")


class Sink(Stage):
    """Records a checksum of every frame it receives; writes sink_<name>.json."""

    inputs = {"x": In(many=True)}
    outputs = {}
    Params = SinkParams

    @classmethod
    def output_specs(cls, params, run, input_specs):
        return {}

    def setup(self, ctx):
        self.out_dir = ctx.out_dir
        self.crc = 0
        self.total = 0.0
        self.count = 0
        self.iterations_seen = []
        self.finished_s: list[float] = []

    def step(self, k, x):
        if self.params.sleep_s:
            time.sleep(self.params.sleep_s)
        for f in x:
            if f is None:
                continue
            self.crc = zlib.crc32(f.array.tobytes(), self.crc)
            self.total += float(f.array.astype(np.float64).sum())
            self.iterations_seen.append(f.iteration)
        self.count += 1
        self.finished_s.append(time.time())
        return {}

    def _result(self):
        return {
            "crc": self.crc,
            "total": self.total,
            "count": self.count,
            "in_order": self.iterations_seen == sorted(self.iterations_seen),
            **({"finished_s": self.finished_s} if self.params.stamps else {}),
        }

    def checkpoint(self):
        (self.out_dir / f"sink_{self.name}.json").write_text(json.dumps(self._result()))

    def finish(self):
        self.checkpoint()
        return {"sinks": {self.name: self._result()}}

    def close(self):
        if self.params.close_marker:
            (self.out_dir / f"closed_{self.name}.json").write_text(json.dumps({"count": self.count}))


@dataclasses.dataclass
class SlowSetupParams:
    size: int = param(4, gt=0, doc="elements per frame")
    setup_s: float = param(0.0, ge=0.0, doc="set-up sleeps this long, reporting its progress", units="s")
    hold_file: str = param("", doc="then holds the set-up until this file exists ('' : no hold)")
    hold_max_s: float = param(120.0, gt=0.0, doc="never holds longer than this", units="s")
    pid_file: str = param("", doc="write the process id here when set-up starts ('' : don't)")
    die_in_setup: bool = param(False, doc="SIGKILL its own process after the sleep (a crash in set-up)")


class SlowSetup(Stage):
    """A Source-like stage (frame k = k everywhere) whose set-up takes a while and says so through
    report_setup: "sleeping 3/10", then "held 4.2 s" while it waits for ``hold_file``."""

    outputs = {"out": Out(units="m")}
    Params = SlowSetupParams

    @classmethod
    def output_specs(cls, params, run, input_specs):
        return {"out": PortSpec((params.size,), "float32", "m")}

    def setup(self, ctx):
        import os
        import signal
        from pathlib import Path

        from aosim.runtime.progress import report_setup

        p = self.params
        if p.pid_file:
            Path(p.pid_file).write_text(str(os.getpid()))
        steps = int(round(p.setup_s / 0.1))
        for i in range(steps):
            report_setup(f"sleeping {i + 1}/{steps}")
            time.sleep(0.1)
        if p.die_in_setup:
            report_setup("about to die")
            os.kill(os.getpid(), signal.SIGKILL)
        t0 = time.monotonic()
        while p.hold_file and not Path(p.hold_file).exists() and time.monotonic() - t0 < p.hold_max_s:
            report_setup(f"held {time.monotonic() - t0:.1f} s")
            time.sleep(0.1)
        self.buf = np.zeros(p.size, dtype=np.float32)

    def step(self, k):
        self.buf[...] = k
        return {"out": self.buf}
