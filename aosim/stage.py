"""The stage contract: typed inputs and outputs, params, ``setup`` and ``step(k, ...)``.

A stage is a class; the runtime instantiates it once per service, calls ``setup(ctx)`` once and
``step(k, **inputs)`` for every iteration k, then ``finish()``, and ``close()`` when the process
ends (however it ends). It never sees the bus: inputs arrive as :class:`InputFrame` objects,
outputs are returned as arrays (or :class:`Output`), and the runtime moves them between processes.

Every hook the runtime may call is declared on :class:`Stage` with its default, so a new stage
reads its whole contract here and overrides only what it needs; the runtime never probes a stage
with ``hasattr``. What each port carries is described by the typed contracts of :mod:`aosim.ports`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from aosim.compose.params import NoParams


@dataclasses.dataclass(frozen=True)
class In:
    """An input port.

    ``many``: the input takes a list of sources (e.g. atmosphere layers and DM surfaces) and
    ``step`` receives a list of frames, one per source in manifest order.
    ``optional``: the manifest may leave the input unwired; ``step`` then receives None (or []).
    ``needs_spec``: whether ``output_specs`` needs the source's PortSpec; a DM, whose surface does
    not depend on the size of its command input, says False and so breaks the spec cycle of a loop.
    ``default``: source used when the manifest does not wire the input ("service.port[@delay]").
    """

    many: bool = False
    optional: bool = False
    default: str | tuple[str, ...] | None = None
    doc: str = ""
    needs_spec: bool = True  # False: output_specs does not need this input's spec (breaks spec cycles)


@dataclasses.dataclass(frozen=True)
class Out:
    """An output port. ``every`` > 1 publishes only every n-th iteration (for viewers, not lockstep)."""

    units: str = ""
    every: int = 1
    doc: str = ""


@dataclasses.dataclass(frozen=True)
class PortSpec:
    """What an output carries, known before the run: shape, dtype, units and static metadata."""

    shape: tuple[int, ...]
    dtype: str
    units: str = ""
    meta: dict = dataclasses.field(default_factory=dict)

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * np.dtype(self.dtype).itemsize


@dataclasses.dataclass(frozen=True)
class InputFrame:
    """One frame handed to ``step``: the array (read-only, valid during this step only), its
    iteration, simulation time (s), units and metadata (static spec metadata merged with the
    frame's own)."""

    array: np.ndarray
    iteration: int
    time_s: float
    units: str
    meta: dict
    producer: str
    port: str


@dataclasses.dataclass
class Output:
    """A returned output with per-frame metadata (e.g. the sub-pixel offsets of the layers)."""

    array: np.ndarray
    meta: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class RunInfo:
    """Run-wide settings every stage may read: seconds per iteration, iteration count, seed."""

    name: str
    run_id: str
    seed: int
    dt_s: float
    iterations: int
    calibration_iterations: int = 0  # iterations 0 … C−1 calibrate (e.g. interaction matrix); the loop follows

    def loop_index(self, k: int) -> int:
        """Index of iteration k in the simulated loop (negative during calibration)."""
        return k - self.calibration_iterations

    @property
    def total_iterations(self) -> int:
        return self.calibration_iterations + self.iterations


@dataclasses.dataclass(frozen=True)
class ShardInfo:
    """Which part of a sharded service one member computes (manifest ``shards = N``).

    Attributes
    ----------
    parent : str
        The service's name in the manifest (``wfs``); the member is ``wfs.<index>``, and its random
        stream is the parent's, so a shard draws exactly what the unsharded stage draws for its part.
    index : int
        This member's part, 0 … count − 1.
    count : int
        How many members the service is split into.
    """

    parent: str
    index: int
    count: int


@dataclasses.dataclass
class StageContext:
    """What ``setup`` receives.

    ``rng``: this stage's own generator, from SeedSequence(run seed) spawned by service name, so a
    service's draws do not change when another service changes.
    ``input_specs``: for each input port, the PortSpec (or list of PortSpecs if ``many``) of its
    sources, so a stage can allocate everything before the first frame.
    ``out_dir``: where this stage writes its files (FITS...).
    ``report_setup(phase)``: say what a long set-up is doing now ("building layer 2/3"); the
    worker's start-up heartbeat carries it to the launcher (docs/startup.md). Cheap, no I/O.
    """

    name: str
    run: RunInfo
    rng: np.random.Generator
    input_specs: dict[str, Any]
    out_dir: Path
    log: Any = None

    def report_setup(self, phase: str) -> None:
        from aosim.runtime.progress import (
            report_setup,
        )  # the runtime's hook; imported late: stage.py is the public layer

        report_setup(phase)


class Stage:
    """Base class of every stage: the complete contract between a stage and the runtime.

    Class attributes
    ----------------
    inputs : dict[str, In]
        Input ports by name; ``step`` receives one keyword argument per port.
    outputs : dict[str, Out]
        Output ports by name; ``step`` returns an array (or :class:`Output`) for each.
    Params : type
        Dataclass of the stage's parameters (fields made with :func:`aosim.compose.params.param`).
    live_params : tuple[str, ...]
        Names of the parameters a control client may change while the run goes on (default: none).
        After a change the runtime calls :meth:`params_changed` between two iterations.

    Call order
    ----------
    ``calibration_iterations`` and ``output_specs`` (class methods, before any process starts);
    then in the stage's process ``__init__``, ``setup``, ``step`` for k = 0, 1, …, with
    ``checkpoint`` and ``state`` every ``run.checkpoint_every`` iterations (``restore`` instead,
    right after ``setup``, when a run resumes from a checkpoint) and the control hooks
    (``control_arrays``, ``params_changed``) between iterations, ``finish`` at the end of the run
    and ``close`` last, also after a failure.
    """

    inputs: ClassVar[dict[str, In]] = {}
    outputs: ClassVar[dict[str, Out]] = {}
    Params: ClassVar[type] = NoParams
    live_params: ClassVar[tuple[str, ...]] = ()
    #: the part of a sharded service this instance computes; None for a whole (unsharded) stage
    shard: ShardInfo | None = None

    def __init__(self, name: str, params: Any, run: RunInfo):
        self.name = name
        self.params = params
        self.run = run

    @classmethod
    def calibration_iterations(cls, params: Any, run: RunInfo, input_specs: dict[str, Any]) -> int:
        """Iterations this stage needs before the loop (e.g. push-pull of every actuator); 0 if none.

        The run's calibration phase lasts the maximum over stages; every stage sees it in
        ``run.calibration_iterations`` and knows k < C is calibration (atmosphere off, noise off).
        """
        return 0

    @classmethod
    def output_specs(cls, params: Any, run: RunInfo, input_specs: dict[str, Any]) -> dict[str, PortSpec]:
        """PortSpec of every output, from params and the specs of the inputs (pure, cheap)."""
        raise NotImplementedError(f"{cls.__name__} must declare output_specs")

    def setup(self, ctx: StageContext) -> None:
        """Plan FFTs, precompute, allocate once."""

    def step(self, k: int, **inputs) -> dict[str, np.ndarray | Output]:
        """Iteration k: inputs -> {output port: array or Output}."""
        raise NotImplementedError

    def checkpoint(self) -> None:
        """Write what has been accumulated so far (valid files even if the run is interrupted)."""

    def finish(self) -> dict:
        """Write the final files; return summary sections to merge into summary.json."""
        return {}

    # -- checkpoint and resume (run.checkpoint_every, ``aosim up --resume``; docs/checkpoint.md) --
    def state(self) -> dict | None:
        """Everything this stage needs to continue from here as if never stopped, or None: it
        cannot be checkpointed (the default; then the run writes no checkpoints and says why).

        Called between iterations, after ``step(K − 1)``; the runtime writes the values before the
        next ``step``, so they may be the stage's own arrays (no copies needed). Values: numpy
        arrays, Python scalars, strings, None, and lists and str-keyed dicts of these (a numpy
        Generator's ``bit_generator.state`` is such a dict). What ``setup`` rebuilds identically
        from the parameters need not be saved. A stage with nothing that changes returns ``{}``.
        """
        return None

    def restore(self, state: dict) -> None:
        """Put back what :meth:`state` returned, right after ``setup`` in a resumed run; the next
        call is ``step(K)``, which must then compute bit for bit what the uninterrupted run did.
        Arrays arrive as new arrays (write them into the stage's own buffers, or keep them)."""
        if state:
            raise NotImplementedError(f"{type(self).__name__} saves a state() but has no restore()")

    # -- sharding: one stage over several processes (manifest ``shards = N``) ---------------
    @classmethod
    def shard_parts(cls, params: Any) -> int:
        """How many parts at most this stage's work splits into (a WFS: its rows of sub-apertures
        with a valid one); 0, the default, means it cannot be sharded, and a manifest asking for
        ``shards`` > 1 is an error naming the key.

        A shardable stage also writes :meth:`shard_output_specs` and :meth:`gather`, and its
        ``setup``/``step`` compute only the part ``self.shard`` (a :class:`ShardInfo`) when it is set.
        The runtime gives a shard the random stream of its parent service, and a gather member,
        named like the service, publishes the whole outputs with the unsharded stage's specs, so
        consumers never know. Only outputs published every iteration are gathered; decimated ones
        (viewer images) are published by each member under its own name.
        """
        return 0

    @classmethod
    def shard_output_specs(
        cls, params: Any, run: RunInfo, input_specs: dict[str, Any], shard: ShardInfo
    ) -> dict[str, PortSpec]:
        """PortSpec of every output of one shard: its part of each output (pure, cheap)."""
        raise NotImplementedError(f"{cls.__name__} declares shard_parts but no shard_output_specs")

    @classmethod
    def gather(cls, params: Any, port: str, parts: list[InputFrame]) -> np.ndarray | Output:
        """The whole output ``port`` of iteration k from its parts, one frame per shard in shard
        order; must equal, bit for bit, what the unsharded stage returns."""
        raise NotImplementedError(f"{cls.__name__} declares shard_parts but no gather")

    # -- control hooks (called by the loop thread between iterations) -------------------------
    def control_arrays(self) -> dict[str, np.ndarray]:
        """Arrays a control client may read (``get``) and replace in place (``set``), by name.

        Returns the stage's own arrays (not copies): a ``set`` writes into them, keeping shape and
        dtype. Default: none.
        """
        return {}

    def params_changed(self, path: str) -> None:
        """React to a live change of the parameter at dotted ``path`` (one of ``live_params``),
        already written into ``self.params``. Raising refuses the change: the runtime restores the
        old value. Default: nothing to update."""

    # -- end of the process -------------------------------------------------------------------
    def close(self) -> None:
        """Release what ``setup`` acquired (device connections, threads, files left open).

        Called once for every stage whose ``setup`` completed, when its process ends: after
        ``finish`` on a normal end, and also when the run failed or was stopped. An exception
        is logged, never hides the run's own outcome. Default: nothing to release.
        """
