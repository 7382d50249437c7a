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

    Parameters
    ----------
    many : bool, default False
        The input takes a list of sources (e.g. atmosphere layers and DM surfaces) and ``step``
        receives a list of frames, one per source in manifest order.
    optional : bool, default False
        The manifest may leave the input unwired; ``step`` then receives None (or []).
    default : str or tuple of str, optional
        Source used when the manifest does not wire the input (``"service.port[@delay]"``).
    doc : str, default ""
        Free-text description of the input.
    needs_spec : bool, default True
        Whether ``output_specs`` needs the source's PortSpec; a DM, whose surface does not depend
        on the size of its command input, says False and so breaks the spec cycle of a loop.
    """

    many: bool = False
    optional: bool = False
    default: str | tuple[str, ...] | None = None
    doc: str = ""
    needs_spec: bool = True  # False: output_specs does not need this input's spec (breaks spec cycles)


@dataclasses.dataclass(frozen=True)
class Out:
    """An output port.

    Parameters
    ----------
    units : str, default ""
        Units of the published array (e.g. ``"m"``, ``"rad"``).
    every : int, default 1
        Publish every n-th iteration only; > 1 is for viewers, not lockstep.
    doc : str, default ""
        Free-text description of the output (e.g. its shape).
    """

    units: str = ""
    every: int = 1
    doc: str = ""


@dataclasses.dataclass(frozen=True)
class PortSpec:
    """What an output carries, known before the run: shape, dtype, units and static metadata.

    Parameters
    ----------
    shape : tuple of int
        Shape of the array of every frame.
    dtype : str
        numpy dtype name (``"float32"``).
    units : str, default ""
        Units of the values.
    meta : dict, default {}
        Static metadata, the contracts of :mod:`aosim.ports`.
    """

    shape: tuple[int, ...]
    dtype: str
    units: str = ""
    meta: dict = dataclasses.field(default_factory=dict)

    @property
    def nbytes(self) -> int:
        """Size of one frame's array in bytes."""
        return math.prod(self.shape) * np.dtype(self.dtype).itemsize


@dataclasses.dataclass(frozen=True)
class InputFrame:
    """One frame handed to ``step``.

    Parameters
    ----------
    array : ndarray
        The frame's array, of its PortSpec's shape and dtype; read-only, valid during this step
        only.
    iteration : int
        The iteration that produced it.
    time_s : float
        Simulation time of the frame (s).
    units : str
        Units of the values.
    meta : dict
        Static spec metadata merged with the frame's own.
    producer : str
        The service that published it.
    port : str
        The producer's output port.
    """

    array: np.ndarray
    iteration: int
    time_s: float
    units: str
    meta: dict
    producer: str
    port: str


@dataclasses.dataclass
class Output:
    """A returned output with per-frame metadata (e.g. the sub-pixel offsets of the layers).

    Parameters
    ----------
    array : ndarray
        The output's array, of its PortSpec's shape and dtype.
    meta : dict, default {}
        Per-frame metadata, merged over the spec's static metadata.
    """

    array: np.ndarray
    meta: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class RunInfo:
    """Run-wide settings every stage may read: seconds per iteration, iteration count, seed.

    Parameters
    ----------
    name : str
        The run's name (``run.name``).
    run_id : str
        The run's bus name.
    seed : int
        The run seed.
    dt_s : float
        Simulated time per iteration (s).
    iterations : int
        Loop iterations, after calibration.
    calibration_iterations : int, default 0
        Iterations 0 … C−1 calibrate (e.g. interaction matrix); the loop follows.
    """

    name: str
    run_id: str
    seed: int
    dt_s: float
    iterations: int
    calibration_iterations: int = 0  # iterations 0 … C−1 calibrate (e.g. interaction matrix); the loop follows

    def loop_index(self, k: int) -> int:
        """Return the index of iteration k in the simulated loop.

        Parameters
        ----------
        k : int
            Iteration, counted from the first calibration iteration.

        Returns
        -------
        int
            ``k - calibration_iterations``: negative during calibration.
        """
        return k - self.calibration_iterations

    @property
    def total_iterations(self) -> int:
        """Calibration plus loop iterations."""
        return self.calibration_iterations + self.iterations


@dataclasses.dataclass(frozen=True)
class ShardInfo:
    """Which part of a sharded service one member computes (manifest ``shards = N``).

    Parameters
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

    Parameters
    ----------
    name : str
        The service's name.
    run : RunInfo
        Run-wide settings.
    rng : numpy.random.Generator
        This stage's own generator, from SeedSequence(run seed) spawned by service name, so a
        service's draws do not change when another service changes.
    input_specs : dict of str to PortSpec or list of PortSpec
        For each input port, the PortSpec (or list of PortSpecs if ``many``) of its sources, so a
        stage can allocate everything before the first frame.
    out_dir : Path
        Where this stage writes its files (FITS...).
    log : callable or None, optional
        The process's log function, taking one message string (None: none given).
    """

    name: str
    run: RunInfo
    rng: np.random.Generator
    input_specs: dict[str, Any]
    out_dir: Path
    log: Any = None

    def report_setup(self, phase: str) -> None:
        """Say what a long set-up is doing now; cheap, no I/O.

        The worker's start-up heartbeat carries it to the launcher (docs/startup.md).

        Parameters
        ----------
        phase : str
            What is being done, e.g. ``"building layer 2/3"``.
        """
        from aosim.runtime.progress import (
            report_setup,
        )  # the runtime's hook; imported late: stage.py is the public layer

        report_setup(phase)


class Stage:
    """Base class of every stage: the complete contract between a stage and the runtime.

    Parameters
    ----------
    name : str
        The service's name in the manifest.
    params : Any
        An instance of the stage's ``Params`` dataclass.
    run : RunInfo
        Run-wide settings.

    Attributes
    ----------
    inputs : dict[str, In]
        Input ports by name; ``step`` receives one keyword argument per port.
    outputs : dict[str, Out]
        Output ports by name; ``step`` returns an array (or :class:`Output`) for each.
    Params : type
        Dataclass of the stage's parameters (fields made with :func:`aosim.compose.params.param`).
    live_params : tuple[str, ...]
        Names of the parameters a control client may change while the run goes on (default: none).
        After a change the runtime calls :meth:`params_changed` between two iterations.
    shard : ShardInfo or None
        The part of a sharded service this instance computes; None for a whole (unsharded) stage.

    Notes
    -----
    Call order: ``calibration_iterations`` and ``output_specs`` (class methods, before any process starts);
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
        """Return the iterations this stage needs before the loop (e.g. push-pull of every actuator).

        The run's calibration phase lasts the maximum over stages; every stage sees it in
        ``run.calibration_iterations`` and knows k < C is calibration (atmosphere off, noise off).

        Parameters
        ----------
        params : Any
            The stage's ``Params`` instance.
        run : RunInfo
            Run-wide settings (``calibration_iterations`` not yet known).
        input_specs : dict of str to PortSpec or list of PortSpec
            The specs of each input's sources.

        Returns
        -------
        int
            Calibration iterations needed; 0 if none (the default).
        """
        return 0

    @classmethod
    def output_specs(cls, params: Any, run: RunInfo, input_specs: dict[str, Any]) -> dict[str, PortSpec]:
        """Return the PortSpec of every output, from params and the specs of the inputs (pure, cheap).

        Parameters
        ----------
        params : Any
            The stage's ``Params`` instance.
        run : RunInfo
            Run-wide settings.
        input_specs : dict of str to PortSpec or list of PortSpec
            The specs of each input's sources (only those with ``needs_spec``).

        Returns
        -------
        dict of str to PortSpec
            One spec per output port.
        """
        raise NotImplementedError(f"{cls.__name__} must declare output_specs")

    def setup(self, ctx: StageContext) -> None:
        """Plan FFTs, precompute, allocate once.

        Parameters
        ----------
        ctx : StageContext
            The stage's generator, input specs, output folder and run settings.
        """

    # `*args: Any, **inputs: Any` is mypy's "any signature": a stage names its own input ports as
    # keyword parameters (step(self, k, slopes, dm_state)), which the runtime passes by name
    def step(self, k: int, *args: Any, **inputs: Any) -> dict[str, np.ndarray | Output]:
        """Compute iteration k from its inputs.

        Parameters
        ----------
        k : int
            Iteration, from 0 (calibration iterations first, see ``run.loop_index``).
        *args : Any
            None: the runtime passes the inputs by keyword only (``*args`` is there so that a stage
            may name its ports as parameters, see the comment above).
        **inputs : InputFrame, list of InputFrame or None
            One keyword argument per input port: a frame, a list of frames if ``many``, None (or
            []) for an unwired optional input.

        Returns
        -------
        dict of str to ndarray or Output
            One entry per output port published this iteration, of its PortSpec's shape and dtype.
        """
        raise NotImplementedError

    def checkpoint(self) -> None:
        """Write what has been accumulated so far (valid files even if the run is interrupted)."""

    def finish(self) -> dict:
        """Write the final files.

        Returns
        -------
        dict
            Summary sections to merge into summary.json (default: none).
        """
        return {}

    # -- checkpoint and resume (run.checkpoint_every, ``aosim up --resume``; docs/checkpoint.md) --
    def state(self) -> dict | None:
        """Return everything this stage needs to continue from here as if never stopped.

        Called between iterations, after ``step(K − 1)``; the runtime writes the values before the
        next ``step``, so they may be the stage's own arrays (no copies needed). Values: numpy
        arrays, Python scalars, strings, None, and lists and str-keyed dicts of these (a numpy
        Generator's ``bit_generator.state`` is such a dict). What ``setup`` rebuilds identically
        from the parameters need not be saved. A stage with nothing that changes returns ``{}``.

        Returns
        -------
        dict or None
            The state; None when the stage cannot be checkpointed (the default; then the run
            writes no checkpoints and says why).
        """
        return None

    def restore(self, state: dict) -> None:
        """Put back what :meth:`state` returned, right after ``setup`` in a resumed run.

        The next call is ``step(K)``, which must then compute bit for bit what the uninterrupted
        run did.

        Parameters
        ----------
        state : dict
            What :meth:`state` returned; arrays arrive as new arrays (write them into the stage's
            own buffers, or keep them).
        """
        if state:
            raise NotImplementedError(f"{type(self).__name__} saves a state() but has no restore()")

    # -- sharding: one stage over several processes (manifest ``shards = N``) ---------------
    @classmethod
    def shard_parts(cls, params: Any) -> int:
        """Return how many parts at most this stage's work splits into.

        A shardable stage also writes :meth:`shard_output_specs` and :meth:`gather`, and its
        ``setup``/``step`` compute only the part ``self.shard`` (a :class:`ShardInfo`) when it is set.
        The runtime gives a shard the random stream of its parent service, and a gather member,
        named like the service, publishes the whole outputs with the unsharded stage's specs, so
        consumers never know. Only outputs published every iteration are gathered; decimated ones
        (viewer images) are published by each member under its own name.

        Parameters
        ----------
        params : Any
            The stage's ``Params`` instance.

        Returns
        -------
        int
            The most parts (a WFS: its rows of sub-apertures with a valid one); 0, the default,
            means it cannot be sharded, and a manifest asking for ``shards`` > 1 is an error
            naming the key.
        """
        return 0

    @classmethod
    def shard_output_specs(
        cls, params: Any, run: RunInfo, input_specs: dict[str, Any], shard: ShardInfo
    ) -> dict[str, PortSpec]:
        """Return the PortSpec of every output of one shard: its part of each output (pure, cheap).

        Parameters
        ----------
        params : Any
            The stage's ``Params`` instance.
        run : RunInfo
            Run-wide settings.
        input_specs : dict of str to PortSpec or list of PortSpec
            The specs of each input's sources.
        shard : ShardInfo
            The part computed.

        Returns
        -------
        dict of str to PortSpec
            One spec per output port, for this shard's part.
        """
        raise NotImplementedError(f"{cls.__name__} declares shard_parts but no shard_output_specs")

    @classmethod
    def gather(cls, params: Any, port: str, parts: list[InputFrame]) -> np.ndarray | Output:
        """Assemble the whole output ``port`` of iteration k from its parts.

        Parameters
        ----------
        params : Any
            The stage's ``Params`` instance.
        port : str
            The output port.
        parts : list of InputFrame
            One frame per shard, in shard order.

        Returns
        -------
        ndarray or Output
            The whole output; must equal, bit for bit, what the unsharded stage returns.
        """
        raise NotImplementedError(f"{cls.__name__} declares shard_parts but no gather")

    # -- control hooks (called by the loop thread between iterations) -------------------------
    def control_arrays(self) -> dict[str, np.ndarray]:
        """Return the arrays a control client may read (``get``) and replace in place (``set``).

        Returns
        -------
        dict of str to ndarray
            The stage's own arrays by name (not copies): a ``set`` writes into them, keeping shape
            and dtype. Default: none.
        """
        return {}

    def params_changed(self, path: str) -> None:
        """React to a live change of a parameter, already written into ``self.params``.

        Raising refuses the change: the runtime restores the old value. Default: nothing to update.

        Parameters
        ----------
        path : str
            The parameter's dotted path (one of ``live_params``).
        """

    # -- end of the process -------------------------------------------------------------------
    def close(self) -> None:
        """Release what ``setup`` acquired (device connections, threads, files left open).

        Called once for every stage whose ``setup`` completed, when its process ends: after
        ``finish`` on a normal end, and also when the run failed or was stopped. An exception
        is logged, never hides the run's own outcome. Default: nothing to release.
        """
