"""What checkpoints cost on scao-8m: size and write time of one, and the cost per iteration.

Part 1 (in this process, all stages in one ProcessRunner, no bus): runs scao-8m with
``run.checkpoint_every`` = 0 and = E alternately, times every checkpoint's state write
(``CheckpointWriter.save``: the stages' ``state()``, the npz and JSON files, fsync and rename) and
every science FITS rewrite (``Stage.checkpoint``), prints the size of a checkpoint (and per stage),
the write time, that time per iteration (/ E), and the mean loop time per iteration of both.

Part 2 (``aosim up`` children, one process and one process per service): the same manifest with
``run.checkpoint_every`` = 0 and = E, alternately (A B A B ...) so that load from elsewhere hits
both alike; prints the median over the repeats of each run's mean and median iteration time
(summary.json). A checkpoint lands on one iteration, so the *mean* carries its cost spread over E
iterations; the median hardly moves. With E > 0 the science stage also rewrites its FITS files at
each checkpoint (``Stage.checkpoint``, as before this change), so the difference is both costs.

Run: .venv/bin/python bench/checkpoint_bench.py [--every 50] [--iterations 500] [--repeat 3]
The interaction-matrix cache is warmed once (not timed), so no run calibrates.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
SCAO = HERE / "compose" / "scao-8m.toml"


def _run_in_process(every: int, iterations: int) -> dict:
    """One in-process run of scao-8m (all stages, no bus): loop wall time, and the time of every
    state write and of every ``Stage.checkpoint`` (the science FITS), sizes, per-stage sizes."""
    from aosim.compose.manifest import load_manifest
    from aosim.compose.plan import compile_plan
    from aosim.runtime import checkpoint
    from aosim.runtime.scheduler import ProcessRunner

    manifest = load_manifest(SCAO, [f"run.checkpoint_every={every}", f"run.iterations={iterations}"])
    out = Path(tempfile.mkdtemp(prefix="ck-bench-"))
    runner = ProcessRunner(
        manifest, [s.name for s in manifest.services], "ck-bench", out, log=lambda m: None, plan=compile_plan(manifest)
    )
    got: dict = {"save_s": [], "bytes": [], "fits_s": []}
    try:
        runner.setup()
        if every:
            runner.checkpoints = writer = checkpoint.CheckpointWriter(runner)
            save = writer.save

            def timed(K):
                t0 = time.perf_counter()
                save(K)
                got["save_s"].append(time.perf_counter() - t0)
                got["bytes"].append(writer.last_bytes)

            writer.save = timed
            science = runner.stages["science"]
            fits = science.checkpoint

            def timed_fits():
                t0 = time.perf_counter()
                fits()
                got["fits_s"].append(time.perf_counter() - t0)

            science.checkpoint = timed_fits
        marks = []
        runner.run(on_iteration=lambda k: marks.append(time.perf_counter()))
        got["loop_ms"] = (marks[-1] - marks[0]) / (len(marks) - 1) * 1e3  # mean, iterations 1 … n−1
        got["per_stage"] = {}
        for name, stage in runner.stages.items():
            arrays: dict = {}
            tree = checkpoint.encode(stage.state(), arrays, name)
            got["per_stage"][name] = sum(a.nbytes for a in arrays.values()) + len(json.dumps(tree))
    finally:
        runner.close()
    return got


def part1(every: int, iterations: int, repeat: int) -> None:
    runs = {0: [], every: []}
    for _ in range(repeat):  # A B A B ...: load from elsewhere hits both alike
        for e in (0, every):
            runs[e].append(_run_in_process(e, iterations))
    ck = runs[every]
    saves = [t for r in ck for t in r["save_s"]]
    fits = [t for r in ck for t in r["fits_s"]]
    print(
        f"scao-8m, one process, no bus, {iterations} iterations, run.checkpoint_every = {every}: "
        f"{len(ck[0]['save_s'])} checkpoints a run, {repeat} runs"
    )
    print(
        f"  size of one checkpoint: {statistics.median(ck[0]['bytes']) / 1e6:.2f} MB "
        f"({', '.join(f'{n} {b / 1e6:.2f}' for n, b in ck[0]['per_stage'].items())} MB)"
    )
    print(
        f"  time to write the state (state(), npz + JSON, fsync, rename): median {statistics.median(saves) * 1e3:.1f} ms, "
        f"max {max(saves) * 1e3:.1f} ms; the science FITS (Stage.checkpoint): median "
        f"{statistics.median(fits) * 1e3:.1f} ms"
    )
    print(f"  state writes per iteration: {statistics.median(saves) * 1e3 / every:.3f} ms (median write / {every})")
    m0 = [r["loop_ms"] for r in runs[0]]
    m1 = [r["loop_ms"] for r in ck]
    print(
        f"  mean ms per iteration: every=0 {statistics.median(m0):.3f} [{' '.join(f'{x:.2f}' for x in m0)}], "
        f"every={every} {statistics.median(m1):.3f} [{' '.join(f'{x:.2f}' for x in m1)}]"
    )


def run_up(every: int, mode: str, iterations: int, cache: str) -> dict:
    out = tempfile.mkdtemp(prefix="ck-bench-up-")
    cmd = [
        sys.executable,
        "-m",
        "aosim.cli",
        "up",
        str(SCAO),
        "--out",
        out,
        "--iterations",
        str(iterations),
        "--quiet",
        "--set",
        f"run.checkpoint_every={every}",
    ]
    if mode == "single":
        cmd.append("--single-process")
    proc = subprocess.run(cmd, cwd=HERE, capture_output=True, text=True, env={**os.environ, "AOSIM_CACHE": cache})
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    return json.loads((Path(out) / "summary.json").read_text())["timing"]


def part2(every: int, iterations: int, repeat: int, modes: list[str], cache: str) -> None:
    got: dict = {}
    for _ in range(repeat):
        for mode in modes:
            for e in (0, every):
                got.setdefault((mode, e), []).append(run_up(e, mode, iterations, cache))
    print(
        f"scao-8m through `aosim up`, {iterations} iterations, median of {repeat} runs "
        f"(ms per iteration: mean / median)"
    )
    for mode in modes:
        row = {
            e: (
                statistics.median(t["iteration_ms_mean"] for t in got[(mode, e)]),
                statistics.median(t["iteration_ms_median"] for t in got[(mode, e)]),
            )
            for e in (0, every)
        }
        (m0, d0), (m1, d1) = row[0], row[every]
        print(
            f"  {mode:<7} every=0: {m0:.3f} / {d0:.3f}   every={every}: {m1:.3f} / {d1:.3f}   "
            f"cost {m1 - m0:+.3f} ms per iteration ({(m1 - m0) / m0 * 100:+.1f} %)"
        )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--every", type=int, default=50)
    ap.add_argument("--iterations", type=int, default=500)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--modes", default="single,multi")
    ap.add_argument("--skip-up", action="store_true", help="part 1 only")
    args = ap.parse_args()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    print(f"load average before: {os.getloadavg()[0]:.1f} (1 min), {os.cpu_count()} CPUs")
    cache = tempfile.mkdtemp(prefix="imat-")
    run_up(0, "single", 101, cache)  # warm the interaction-matrix cache (not timed; exposure_start = 100)
    os.environ["AOSIM_CACHE"] = cache
    part1(args.every, args.iterations, args.repeat)
    if not args.skip_up:
        part2(args.every, args.iterations, args.repeat, args.modes.split(","), cache)
    print(f"load average after: {os.getloadavg()[0]:.1f} (1 min)")


if __name__ == "__main__":
    main()
