"""The plan of a run: what a validated manifest compiles into, built once and never changed.

The launcher compiles the plan (:func:`compile_plan`) and hands the same plan to every process it
starts (:meth:`Plan.to_bytes` / :meth:`Plan.from_bytes`), so every process agrees on the execution
order, the output specs, the number of calibration iterations (which may depend on a cache on disk
that could appear while the processes start) and the channel of every edge, without recomputing or
negotiating them. Nothing reads these from the manifest at run time, and nothing changes the manifest
after it is built.
"""

from __future__ import annotations

import dataclasses
import pickle
from types import MappingProxyType
from typing import Mapping

from aosim.compose.graph import consumers, input_specs_for, run_info
from aosim.compose.placement import channels, lane_slots
from aosim.errors import ManifestError, ParamError
from aosim.stage import PortSpec, RunInfo

PLAN_SCHEMA = 1

Port = tuple[str, str]  # (service, port)
Consumer = tuple[str, str, int]  # (consumer service, its input port, delay in iterations)


@dataclasses.dataclass(frozen=True)
class Plan:
    """A compiled manifest (read-only mappings; build with :func:`compile_plan`).

    Parameters
    ----------
    run_name : str
        From ``[run]``: the run's name.
    seed : int
        From ``[run]``: the run's seed.
    dt_s : float
        From ``[run]``: the time step, seconds per iteration.
    iterations : int
        From ``[run]``: the loop iterations.
    calibration : int
        Iterations 0 … calibration − 1 calibrate; the loop's ``iterations`` follow.
    order : tuple of str
        Services in execution order (topological over delay-0 edges, stable in manifest order).
    specs : mapping
        service -> output port -> :class:`~aosim.stage.PortSpec` (shape, dtype, units, static meta).
    consumers : mapping
        (service, port) -> ((consumer, input port, delay), ...) for every wired output.
    channels : mapping
        (service, port) -> {"lane" | "shm" | "tcp": frozenset of consumer processes} for every output
        with a consumer in another process (``aosim.compose.placement``).
    lane_slots : int
        Slots of every zero-copy lane ring.
    """

    run_name: str
    seed: int
    dt_s: float
    iterations: int
    calibration: int
    order: tuple[str, ...]
    specs: Mapping[str, Mapping[str, PortSpec]]
    consumers: Mapping[Port, tuple[Consumer, ...]]
    channels: Mapping[Port, Mapping[str, frozenset[str]]]
    lane_slots: int

    @property
    def total_iterations(self) -> int:
        """Calibration + loop iterations."""
        return self.calibration + self.iterations

    def run_info(self, run_id: str) -> RunInfo:
        """Return what every stage reads of the run (its constructor's ``run``).

        Parameters
        ----------
        run_id : str
            The run's id (its bus name).

        Returns
        -------
        RunInfo
            Name, run id, seed, ``dt_s`` (s), loop iterations and calibration iterations.
        """
        return RunInfo(
            name=self.run_name,
            run_id=run_id,
            seed=self.seed,
            dt_s=self.dt_s,
            iterations=self.iterations,
            calibration_iterations=self.calibration,
        )

    def channel_for(self, service: str, port: str, consumer_process: str) -> str:
        """Return how (service, port) reaches ``consumer_process``.

        Parameters
        ----------
        service : str
            The publishing service.
        port : str
            Its output port.
        consumer_process : str
            A consumer's process group (in another process than the publisher).

        Returns
        -------
        str
            "lane", "shm" or "tcp".

        Raises
        ------
        KeyError
            If ``consumer_process`` does not consume (service, port) from another process.
        """
        for mode, procs in self.channels.get((service, port), {}).items():
            if consumer_process in procs:
                return mode
        raise KeyError((service, port, consumer_process))

    # ------------------------------------------------------------ serialised
    def to_bytes(self) -> bytes:
        """Return the plan as bytes for :meth:`from_bytes` in another process of the same installation.

        Returns
        -------
        bytes
            The pickled plan, with its schema number.
        """
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields["specs"] = {n: dict(ports) for n, ports in self.specs.items()}
        fields["consumers"] = dict(self.consumers)
        fields["channels"] = {k: dict(v) for k, v in self.channels.items()}
        return pickle.dumps({"schema": PLAN_SCHEMA, "plan": fields}, protocol=pickle.HIGHEST_PROTOCOL)

    @classmethod
    def from_bytes(cls, data: bytes) -> "Plan":
        """Return the plan :meth:`to_bytes` wrote (trusted input: written by this run's launcher).

        Parameters
        ----------
        data : bytes
            What :meth:`to_bytes` returned.

        Returns
        -------
        Plan
            The plan, its mappings read-only.

        Raises
        ------
        ValueError
            If ``data`` is not a plan written by this version of aosim.
        """
        got = pickle.loads(data)  # noqa: S301 - the launcher's own file, in its private (0700) directory
        if not isinstance(got, dict) or got.get("schema") != PLAN_SCHEMA:
            raise ValueError("not a plan written by this version of aosim")
        return _frozen(**got["plan"])


def _frozen(*, specs, consumers, channels, order, **fields) -> Plan:
    return Plan(
        order=tuple(order),
        specs=MappingProxyType({n: MappingProxyType(dict(p)) for n, p in specs.items()}),
        consumers=MappingProxyType({k: tuple(v) for k, v in consumers.items()}),
        channels=MappingProxyType(
            {k: MappingProxyType({m: frozenset(p) for m, p in v.items()}) for k, v in channels.items()}
        ),
        **fields,
    )


def calibration_iterations(manifest) -> int:
    """Return the largest ``calibration_iterations`` any stage asks for (0: none calibrates).

    A stage's answer may depend on files on disk (an interaction-matrix cache), so it is asked once,
    here.

    Parameters
    ----------
    manifest : Manifest
        The validated manifest (``order`` and ``specs`` set).

    Returns
    -------
    int
        Calibration iterations, >= 0.

    Raises
    ------
    ManifestError
        Naming ``services.NAME.params``, when a stage raises ParamError.
    """
    info = run_info(manifest)
    calib = 0
    for name in manifest.order:
        s = manifest.service(name)
        try:
            calib = max(
                calib, int(s.cls.calibration_iterations(s.params, info, input_specs_for(manifest, s, manifest.specs)))
            )
        except ParamError as exc:
            raise ManifestError(str(manifest.path), f"services.{name}.params", str(exc)) from None
    return calib


def compile_plan(manifest, calibration: int | None = None) -> Plan:
    """Compile the plan of a validated manifest (``load_manifest``).

    Parameters
    ----------
    manifest : Manifest
        The validated manifest.
    calibration : int or None, optional
        Calibration iterations, overriding what the stages would ask for (tests); None (default):
        :func:`calibration_iterations`.

    Returns
    -------
    Plan
        The run's plan.

    Raises
    ------
    ManifestError
        As :func:`calibration_iterations`.
    """
    r = manifest.run
    cons = consumers(manifest)
    chans = {}
    for s in manifest.services:
        for port in s.cls.outputs:
            found = channels(manifest, s.name, port)
            if found:
                chans[(s.name, port)] = found
    return _frozen(
        run_name=r.name,
        seed=r.seed,
        dt_s=r.dt_s,
        iterations=r.iterations,
        calibration=calibration_iterations(manifest) if calibration is None else int(calibration),
        order=manifest.order,
        specs=manifest.specs,
        consumers=cons,
        channels=chans,
        lane_slots=lane_slots(manifest),
    )
