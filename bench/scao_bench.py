"""Closed-loop speed: ms per iteration (median, per stage), set-up time and peak memory.

Cases: scao-8m in one process and one process per service, scao-20m-40x40 in one process. Each case
runs in a fresh child process (peak RSS of that child and its workers); the interaction-matrix cache
is a fresh directory per case unless --warm-cache, so set-up includes measuring the matrix.

Run: .venv/bin/python bench/scao_bench.py [--iterations 500] [--cases scao-8m:single,scao-8m:multi,...]
Set-up = wall time of the whole run − loop time (iterations × median iteration), so it includes the
imports, screens, plans, the calibration phase (push-pull through the services), the SVD and the bus start.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run_case(manifest: str, mode: str, iterations: int, cache: str) -> dict:
    out = tempfile.mkdtemp(prefix="scao-bench-")
    cmd = [
        sys.executable,
        "-m",
        "aosim.cli",
        "up",
        str(ROOT / "compose" / f"{manifest}.toml"),
        "--out",
        out,
        "--iterations",
        str(iterations),
        "--quiet",
        "--set",
        f"recon.cache_dir={cache}",
    ]
    if mode == "single":
        cmd.append("--single-process")
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env={**os.environ})
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{manifest} {mode} failed:\n{proc.stderr[-2000:]}")
    s = json.loads((Path(out) / "summary.json").read_text())
    t = s["timing"]
    loop_s = t["iteration_ms_median"] * iterations / 1e3
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return {
        "case": f"{manifest} ({mode})",
        "iteration_ms": t["iteration_ms_median"],
        "stages": {k: v["step_ms_median"] for k, v in t["stages"].items()},
        "wall_s": wall,
        "setup_s": wall - loop_s,
        "calibration_iterations": s["run"]["calibration_iterations"],
        "strehl": {k: v["strehl"] for k, v in s["science"].items()},
        "peak_rss_mib_largest_child": max(peak, before) / 1024,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--iterations", type=int, default=500)
    ap.add_argument("--cases", default="scao-8m:single,scao-8m:multi,scao-20m-40x40:single")
    ap.add_argument("--warm-cache", action="store_true", help="reuse one cache (set-up without calibration)")
    args = ap.parse_args()
    shared = tempfile.mkdtemp(prefix="imat-")
    rows = []
    for case in args.cases.split(","):
        manifest, mode = case.split(":")
        cache = shared if args.warm_cache else tempfile.mkdtemp(prefix="imat-")
        rows.append(run_case(manifest, mode, args.iterations, cache))
    print(f"{'case':<28} {'ms/it':>7} {'set-up s':>9} {'calib it':>9} {'peak MiB':>9}  per stage (ms)  Strehl")
    for r in rows:
        stages = " ".join(f"{k} {v:.2f}" for k, v in r["stages"].items())
        strehl = " ".join(f"{k} {v:.3f}" for k, v in r["strehl"].items())
        print(
            f"{r['case']:<28} {r['iteration_ms']:7.2f} {r['setup_s']:9.2f} {r['calibration_iterations']:9d} "
            f"{r['peak_rss_mib_largest_child']:9.0f}  {stages}  {strehl}"
        )


if __name__ == "__main__":
    main()
