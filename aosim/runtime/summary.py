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
    """Merge per-service results ({service: {"sections", "timing", ...}}) into one summary;
    ``plan``: the run's ``aosim.compose.plan.Plan``; ``iteration_ms``: the loop's iteration times."""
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
