"""summary.json: the figures of a run, merged from every service's finish()."""

from __future__ import annotations


import numpy as np

import aosim
from aosim.runtime.timing import Durations


def _plain(value):
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def build_summary(
    manifest,
    plan,
    run_id: str,
    results: dict,
    iteration_ms: Durations,
    status: str,
    placement: str,
    wall_s: float,
    error: str | None = None,
) -> dict:
    """Merge per-service results into one summary (what ``summary.json`` holds).

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The run's manifest.
    plan : aosim.compose.plan.Plan
        The run's plan (order, calibration length).
    run_id : str
        The run's bus id.
    results : dict
        ``{service: {"sections", "timing", ...}}`` (``ProcessRunner.finish``).
    iteration_ms : aosim.runtime.timing.Durations
        The loop's iteration times, in milliseconds.
    status : str
        The run's status.
    placement : str
        The placement line (``orphan.placement``) or ``"single-process"``.
    wall_s : float
        The run's wall time, in seconds.
    error : str, optional
        The run's error message.

    Returns
    -------
    dict
        ``run``, ``timing``, ``services`` and every section of the services' results, as plain
        JSON values (numpy values become lists and scalars).
    """
    summary: dict = {
        "run": {
            "name": manifest.run.name,
            "run_id": run_id,
            "manifest": str(manifest.path),
            "seed": manifest.run.seed,
            "dt_s": manifest.run.dt_s,
            "iterations_requested": manifest.run.iterations,
            "calibration_iterations": plan.calibration,
            "iterations_done": max(
                0, min([r.get("iterations", 0) for r in results.values()] or [0]) - plan.calibration
            ),
            "status": status,
            "placement": placement,
            "wall_s": wall_s,
            "aosim_version": aosim.__version__,
        },
        "timing": {"iteration_ms_median": iteration_ms.median, "iteration_ms_mean": iteration_ms.mean, "stages": {}},
        "services": {},
    }
    if error:
        summary["run"]["error"] = error
    for name in plan.order:
        r = results.get(name)
        if r is None:
            summary["services"][name] = {"status": "missing"}
            continue
        summary["timing"]["stages"][name] = r["timing"]
        summary["services"][name] = {k: v for k, v in r.items() if k not in ("sections", "timing")}
        for section, content in (r.get("sections") or {}).items():
            if isinstance(content, dict):
                summary.setdefault(section, {}).update(content)
            else:
                summary[section] = content
    return _plain(summary)
