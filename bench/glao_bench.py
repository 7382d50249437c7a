"""GLAO speed (issue #16 item 6): compose/glao-8m.toml, ms per iteration and set-up time.

Cases (each a fresh `aosim up` child process): one process (`single`), the manifest's default placement
(`default`: since 2026-12-18 two processes, the loop and the science camera), one process per service
and array member (`per-service`: the manifest without its `process` keys, the default until then), and
the uncorrected variant (`dm.enabled=false`) in one process.
Set-up = wall time of the child − iterations × mean iteration (start-up, calibration and the end's
files: what the loop's own iterations do not explain; until 2026-12-18 the median was used, which
counted the iterations' slow tail as set-up, ~1 s per 1000 iterations in the default placement; both
are printed); FWHM/EE at the end are switched off
(`science.shape_metrics=false`) so they do not count as set-up; the interaction matrix is measured
(cold cache, 109 calibration iterations) unless --warm-cache. Targets (#16): ≤ 10 ms single process,
≤ 15 ms default placement, set-up ≤ 10 s. The load average is printed: the machine is shared, and a
figure taken under load is not the code's.

--profile N: cProfile (CPU time of the process, so a loaded machine inflates it less than the wall
clock) of a single-process run of N iterations in this process (set-up included, the exposure from
iteration 0), the top functions by own time.

--cpu N1,N2: CPU ms per iteration in one process, from in-process runs of N1 and N2 iterations (set-up
cancels in the difference); CPU time is what a loaded machine disturbs least. With --cases '' only that.

Run: .venv/bin/python bench/glao_bench.py [--iterations 500] [--cases single,default,per-service,uncorrected]
     [--warm-cache] [--profile 200] [--cpu 100,400] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# what a long run uses (aosim.optics.propagation.compiled_for): the compiled layer reads, also for these
# short runs (AOSIM_COMPILED_KERNELS=0 in the environment measures the NumPy twins)
os.environ.setdefault("AOSIM_COMPILED_KERNELS", "1")
ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "compose" / "glao-8m.toml"


def run_case(mode: str, iterations: int, cache: str, sets: list[str] | None = None) -> dict:
    out = tempfile.mkdtemp(prefix="glao-bench-")
    manifest = MANIFEST
    if mode == "per-service":  # every service and array member its own process: drop the groups
        manifest = Path(out) / "glao-8m-per-service.toml"
        lines = MANIFEST.read_text().splitlines(keepends=True)
        manifest.write_text("".join(ln for ln in lines if not ln.startswith("process = ")))
    cmd = [
        sys.executable,
        "-m",
        "aosim.cli",
        "up",
        str(manifest),
        "--out",
        out,
        "--iterations",
        str(iterations),
        "--quiet",
        "--set",
        f"recon.cache_dir={cache}",
        "--set",
        "science.shape_metrics=false",
    ]
    for kv in sets or []:
        cmd += ["--set", kv]
    if mode in ("single", "uncorrected"):
        cmd.append("--single-process")
    if mode == "uncorrected":
        cmd += ["--set", "dm.enabled=false"]
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"glao-8m {mode} failed:\n{proc.stderr[-2000:]}")
    s = json.loads((Path(out) / "summary.json").read_text())
    t = s["timing"]
    return {
        "case": f"glao-8m ({mode})",
        "iteration_ms": t["iteration_ms_median"],
        "wall_s": wall,
        "setup_s": wall - t["iteration_ms_mean"] * iterations / 1e3,
        "setup_median_s": wall - t["iteration_ms_median"] * iterations / 1e3,
        "calibration_iterations": s["run"]["calibration_iterations"],
        "stages": {k: v["step_ms_median"] for k, v in t["stages"].items()},
        "load_before": load,
        "load_after": os.getloadavg()[0],
    }


def profile(iterations: int, top: int = 25) -> None:
    """cProfile of the stages stepped in order in this process (no bus): where the loop's time goes."""
    import cProfile
    import pstats
    from aosim.runtime.launcher import launch

    out = tempfile.mkdtemp(prefix="glao-prof-")
    # CPU time of this process, not wall: on a shared machine the wall clock counts the others' work too
    prof = cProfile.Profile(time.process_time)
    prof.enable()
    launch(
        MANIFEST,
        out,
        overrides=["science.shape_metrics=false", f"recon.cache_dir={out}/cache", "science.exposure_start=0"],
        iterations=iterations,
        single_process=True,
        progress=False,
    )
    prof.disable()
    s = json.loads((Path(out) / "summary.json").read_text())["timing"]
    print(
        f"\nprofile of {iterations} iterations in one process (includes set-up): median iteration "
        f"{s['iteration_ms_median']:.2f} ms; per stage (ms): "
        + ", ".join(f"{k} {v['step_ms_median']:.2f}" for k, v in s["stages"].items())
    )
    pstats.Stats(prof).sort_stats("tottime").print_stats(top)


def cpu_per_iteration(n1: int, n2: int, sets: list[str] | None = None) -> dict:
    """CPU ms per iteration of a single-process run, from two in-process runs of n1 and n2 iterations
    with a warm interaction-matrix cache: (CPU(n2) − CPU(n1)) / (n2 − n1), so set-up cancels. CPU time
    of this process (one thread: BLAS and FFTW use one), much less disturbed than the wall clock by
    other work on a shared machine (it still counts cache and memory-bandwidth contention)."""
    from aosim.runtime.launcher import launch

    cache = tempfile.mkdtemp(prefix="glao-cpu-cache-")
    over = ["science.shape_metrics=false", f"recon.cache_dir={cache}", "science.exposure_start=0", *(sets or [])]
    launch(
        MANIFEST,
        tempfile.mkdtemp(prefix="glao-cpu-"),
        overrides=over,
        iterations=20,
        single_process=True,
        progress=False,
    )  # fills the cache: both timed runs then skip calibration
    cpu = {}
    for n in (n1, n2):
        t0 = time.process_time()
        launch(
            MANIFEST,
            tempfile.mkdtemp(prefix="glao-cpu-"),
            overrides=over,
            iterations=n,
            single_process=True,
            progress=False,
        )
        cpu[n] = time.process_time() - t0
    return {"cpu_ms_per_iteration": (cpu[n2] - cpu[n1]) / (n2 - n1) * 1e3, "cpu_s": cpu}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--iterations", type=int, default=500)
    ap.add_argument("--cases", default="single,default,uncorrected")
    ap.add_argument("--warm-cache", action="store_true", help="reuse one cache (set-up without calibration)")
    ap.add_argument("--profile", type=int, default=0, metavar="N", help="also profile N iterations")
    ap.add_argument(
        "--cpu",
        default="",
        metavar="N1,N2",
        help="also CPU ms per iteration in one process from runs of N1 and N2 iterations",
    )
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a manifest override (repeatable)")
    args = ap.parse_args()
    if args.cpu:
        n1, n2 = (int(v) for v in args.cpu.split(","))
        la = os.getloadavg()[0]
        r = cpu_per_iteration(n1, n2, args.set)
        print(
            f"CPU per iteration, one process: {r['cpu_ms_per_iteration']:.2f} ms "
            f"(runs of {n1} and {n2} iterations: {r['cpu_s'][n1]:.1f} s and {r['cpu_s'][n2]:.1f} s CPU; "
            f"load {la:.1f}-{os.getloadavg()[0]:.1f})"
        )
        if not args.cases:
            return
    shared = tempfile.mkdtemp(prefix="imat-")
    rows = []
    for mode in [c for c in args.cases.split(",") if c]:
        cache = shared if args.warm_cache else tempfile.mkdtemp(prefix="imat-")
        rows.append(run_case(mode, args.iterations, cache, args.set))
    print(f"{'case':<24} {'ms/it':>7} {'set-up s':>9} {'(median)':>9} {'calib it':>9} {'load':>9}  per stage (ms)")
    for r in rows:
        stages = " ".join(f"{k} {v:.2f}" for k, v in r["stages"].items())
        print(
            f"{r['case']:<24} {r['iteration_ms']:7.2f} {r['setup_s']:9.2f} {r['setup_median_s']:9.2f} "
            f"{r['calibration_iterations']:9d} {r['load_before']:4.1f}-{r['load_after']:<4.1f}  {stages}"
        )
    print(f"(targets: ≤ 10 ms single process, ≤ 15 ms default placement, set-up ≤ 10 s; {os.cpu_count()} cores)")
    if args.profile:
        profile(args.profile)


if __name__ == "__main__":
    main()
