"""What checkpoints cost on scao-8m: size and write time of one, and the cost per iteration.

Part 1 (in this process, all stages in one ProcessRunner, no bus): runs scao-8m with
``run.checkpoint_every = E`` and times every checkpoint's state write (``CheckpointWriter.save``:
the stages' ``state()``, the npz and JSON files, fsync and rename), prints its size per process
file and per stage, and its time (median and max over the checkpoints of the run).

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


def part1(every: int, iterations: int) -> None:
    from aosim.compose.manifest import load_manifest
    from aosim.compose.plan import compile_plan
    from aosim.runtime import checkpoint
    from aosim.runtime.scheduler import ProcessRunner

    manifest = load_manifest(SCAO, [f"run.checkpoint_every={every}", f"run.iterations={iterations}"])
    out = Path(tempfile.mkdtemp(prefix="ck-bench-"))
    runner = ProcessRunner(manifest, [s.name for s in manifest.services], "ck-bench", out, log=lambda m: None,
                           plan=compile_plan(manifest))
    times, sizes = [], []
    try:
        runner.setup()
        runner.checkpoints = writer = checkpoint.CheckpointWriter(runner)
        save = writer.save

        def timed(K):
            t0 = time.perf_counter()
            save(K)
            times.append(time.perf_counter() - t0)
            sizes.append(writer.last_bytes)
        writer.save = timed
        runner.run()
        per_stage = {}
        for name, stage in runner.stages.items():
            arrays: dict = {}
            tree = checkpoint.encode(stage.state(), arrays, name)
            per_stage[name] = sum(a.nbytes for a in arrays.values()) + len(json.dumps(tree))
    finally:
        runner.close()
    print(f"scao-8m, one process, run.checkpoint_every = {every}, {iterations} iterations: "
          f"{len(times)} checkpoints")
    print(f"  size of one checkpoint: {statistics.median(sizes) / 1e6:.2f} MB "
          f"({', '.join(f'{n} {b / 1e6:.2f}' for n, b in per_stage.items())} MB)")
    print(f"  time to write one (state, npz + JSON, fsync, rename): median {statistics.median(times) * 1e3:.1f} ms, "
          f"max {max(times) * 1e3:.1f} ms")


def run_up(every: int, mode: str, iterations: int, cache: str) -> dict:
    out = tempfile.mkdtemp(prefix="ck-bench-up-")
    cmd = [sys.executable, "-m", "aosim.cli", "up", str(SCAO), "--out", out, "--iterations", str(iterations),
           "--quiet", "--set", f"run.checkpoint_every={every}"]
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
    print(f"scao-8m through `aosim up`, {iterations} iterations, median of {repeat} runs "
          f"(ms per iteration: mean / median)")
    for mode in modes:
        row = {e: (statistics.median(t["iteration_ms_mean"] for t in got[(mode, e)]),
                   statistics.median(t["iteration_ms_median"] for t in got[(mode, e)])) for e in (0, every)}
        (m0, d0), (m1, d1) = row[0], row[every]
        print(f"  {mode:<7} every=0: {m0:.3f} / {d0:.3f}   every={every}: {m1:.3f} / {d1:.3f}   "
              f"cost {m1 - m0:+.3f} ms per iteration ({(m1 - m0) / m0 * 100:+.1f} %)")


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
    run_up(0, "single", 101, cache)   # warm the interaction-matrix cache (not timed; exposure_start = 100)
    os.environ["AOSIM_CACHE"] = cache
    part1(args.every, args.iterations)
    if not args.skip_up:
        part2(args.every, args.iterations, args.repeat, args.modes.split(","), cache)
    print(f"load average after: {os.getloadavg()[0]:.1f} (1 min)")


if __name__ == "__main__":
    main()
