"""Runtime overhead and closed-loop speed, two source trees side by side in one sitting.

Cases, each a fresh `aosim up` child (one process, or one process per service):
  loop     tests/manifests/loop.toml with tiny frames (big.size=16): five stages that do almost nothing,
           so the ms per iteration is the runtime's own cost (lockstep, frames, bus, stamps)
  scao-8m  compose/scao-8m.toml with a warm interaction-matrix cache (no calibration)
Trees are run alternately (A B A B ...) so that load from elsewhere on the machine hits both alike;
each figure is the median over the repeats of each run's median iteration time (summary.json).

Run: .venv/bin/python bench/runner_bench.py --trees /path/to/before /path/to/after [--repeat 3]
     [--iterations-loop 2000] [--iterations-scao 300] [--cases loop:single,loop:multi,...]
A tree is a checkout whose `aosim` and `services` packages are imported (the child runs with that
tree as its working directory, so `python -m aosim.cli` and the workers import from it).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent


def run_case(tree: Path, case: str, mode: str, iterations: int, cache: str) -> float:
    out = tempfile.mkdtemp(prefix="runner-bench-")
    if case == "loop":
        manifest, sets = HERE / "tests" / "manifests" / "loop.toml", ["big.size=16"]
    else:
        manifest, sets = tree / "compose" / f"{case}.toml", []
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
    ]
    for s in sets:
        cmd += ["--set", s]
    if mode == "single":
        cmd.append("--single-process")
    env = {**os.environ, "AOSIM_CACHE": cache, "PYTHONPATH": f"{tree}:{HERE}"}
    proc = subprocess.run(cmd, cwd=tree, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise SystemExit(f"{tree} {case} {mode} failed:\n{proc.stderr[-2000:]}")
    return json.loads((Path(out) / "summary.json").read_text())["timing"]["iteration_ms_median"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--trees", nargs="+", required=True, type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--iterations-loop", type=int, default=2000)
    ap.add_argument("--iterations-scao", type=int, default=300)
    ap.add_argument("--cases", default="loop:single,loop:multi,scao-8m:single,scao-8m:multi")
    args = ap.parse_args()
    cache = tempfile.mkdtemp(prefix="imat-")
    cases = [tuple(c.split(":")) for c in args.cases.split(",")]
    for case, _mode in cases:  # warm the interaction-matrix cache once (not timed)
        if case != "loop":
            run_case(args.trees[0], case, "single", 1, cache)
    ms: dict = {}
    for r in range(args.repeat):
        for case, mode in cases:
            n = args.iterations_loop if case == "loop" else args.iterations_scao
            for tree in args.trees:
                ms.setdefault((case, mode, tree), []).append(run_case(tree, case, mode, n, cache))
    print(
        f"{'case':<18}" + "".join(f"{str(t)[-28:]:>30}" for t in args.trees) + "   (ms per iteration, median of "
        f"{args.repeat} runs' medians; all runs)"
    )
    for case, mode in cases:
        row = f"{case + ' ' + mode:<18}"
        for tree in args.trees:
            v = ms[(case, mode, tree)]
            row += f"{statistics.median(v):>12.3f} [{' '.join(f'{x:.2f}' for x in v)}]".rjust(30)
        print(row)


if __name__ == "__main__":
    main()
