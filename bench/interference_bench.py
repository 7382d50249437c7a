"""What a neighbour process on the other core costs the simulation: iteration rate of scao-8m (one
process) with nothing else running, with a compute-only neighbour (a Python spin loop: registers and L1
only) and with a memory-streaming neighbour (numpy copies of a 32 MiB array: the shared L3 and DRAM),
each at ~18 % of a core (what two viewers used to take) and at 100 %.

    .venv/bin/python bench/interference_bench.py [--repeats 4] [--window 5]

It tells a viewer's CPU *time* (which a scheduling class can take off the run's core) from its *memory
traffic* (which it cannot: the cores share the last-level cache). Same phase method as
viewer_bench.py: alternating phases inside one run, each paired with the quiet phase of its repeat.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from live_run import live_scao_run  # noqa: E402  (bench/ is the script's directory)

_SPIN = """
import sys, time
busy, period = float(sys.argv[1]), float(sys.argv[2])
while True:
    t = time.perf_counter()
    while time.perf_counter() - t < busy:
        pass
    if period > busy:
        time.sleep(period - busy)
"""

_STREAM = """
import sys, time
import numpy as np
busy, period = float(sys.argv[1]), float(sys.argv[2])
a = np.ones(1 << 23, np.float32)            # 32 MiB: four times the L3
b = np.empty_like(a)
while True:
    t = time.perf_counter()
    while time.perf_counter() - t < busy:
        np.copyto(b, a)
    if period > busy:
        time.sleep(period - busy)
"""

CASES = {
    "quiet": None,
    "compute 18 %": (_SPIN, 0.0036, 0.02),
    "compute 100 %": (_SPIN, 1.0, 1.0),
    "memory 18 %": (_STREAM, 0.0036, 0.02),
    "memory 100 %": (_STREAM, 1.0, 1.0),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--window", type=float, default=5.0, help="seconds measured per phase")
    args = ap.parse_args()
    rates: dict[str, list[float]] = {c: [] for c in CASES}
    with live_scao_run("aosim-interference-", ["--single-process"]) as (_, _, env, _, iteration):
        for r in range(args.repeats):
            for case, spec in CASES.items():
                neighbour = (
                    None
                    if spec is None
                    else subprocess.Popen([sys.executable, "-c", spec[0], str(spec[1]), str(spec[2])], env=env)
                )
                time.sleep(1.5)
                k0, t0 = iteration(), time.monotonic()
                time.sleep(args.window)
                k1, t1 = iteration(), time.monotonic()
                if neighbour is not None:
                    neighbour.kill()
                    neighbour.wait()
                rates[case].append((k1 - k0) / (t1 - t0))
                print(f"[{r + 1}/{args.repeats}] {case:14s} {rates[case][-1]:7.1f} it/s", flush=True)
                time.sleep(0.5)

    print(f"\nscao-8m one process, {os.cpu_count()} CPUs, {args.repeats} repeats of {args.window:.0f} s phases:")
    for case, got in rates.items():
        slow = sorted(100 * (1 - x / q) for x, q in zip(got, rates["quiet"]))
        print(
            f"  {case:14s} {statistics.median(got):7.1f} it/s  paired slowdown median {statistics.median(slow):+5.1f} %"
            f" (range {slow[0]:+.1f} … {slow[-1]:+.1f})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
