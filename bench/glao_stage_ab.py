"""GLAO per-stage A/B: CPU ms per iteration of each stage group of two checkouts, in alternating rounds.

Each checkout runs a worker in its own virtual environment (ROOT/.venv/bin/python): it runs
compose/glao-8m.toml in one process for 130 iterations (the loop reached, DM frames present), keeps its
stage objects and the inputs of their last step, then on each request steps every stage group
(science; the five LGS WFSs; the atmosphere; DM and reconstructor) 40 times on those inputs and
reports CPU (process time) and wall ms per step, one BLAS thread. The driver alternates the two
workers round by round (ABBA order) and prints, per group, the minimum and median over rounds: on a
shared machine the minimum is the closest to the code's own cost, the median says how steady it was.
The same inputs every step: a figure of the steps' arithmetic, not of a run (no set-up, no runtime).

Run: .venv/bin/python bench/glao_stage_ab.py OLD_ROOT NEW_ROOT [--rounds 12] [--old-set K=V] [--new-set K=V]
     (e.g. /work/main and this checkout; each ROOT must have its .venv with aosim installed from it; the
     same ROOT twice with different overrides compares two settings of one checkout)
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

# what a long run uses (aosim.optics.propagation.compiled_for): the compiled layer reads, also for these
# short runs (AOSIM_COMPILED_KERNELS=0 in the environment measures the NumPy twins)
os.environ.setdefault("AOSIM_COMPILED_KERNELS", "1")
GROUPS = {
    "science": ["science"],
    "lgs (5)": [f"lgs.{i}" for i in range(5)],
    "atmos": ["atmos"],
    "dm+recon": ["dm", "recon"],
}
STEPS = 40


def worker(sets: list[str]) -> None:
    from threadpoolctl import threadpool_limits

    from aosim.runtime import scheduler
    from aosim.runtime.launcher import launch

    stages, inputs = {}, {}
    original = scheduler.ProcessRunner._call_step

    def keep(self, name, k, kwargs):
        stages.update(self.stages)
        inputs[name] = (k, dict(kwargs))
        return original(self, name, k, kwargs)

    scheduler.ProcessRunner._call_step = keep
    out = tempfile.mkdtemp(prefix="glao-ab-")
    over = ["science.shape_metrics=false", f"recon.cache_dir={out}/cache", "science.exposure_start=0", *sets]
    launch("compose/glao-8m.toml", out, overrides=over, iterations=130, single_process=True, progress=False)
    print("ready", flush=True)
    with threadpool_limits(1):
        for _ in sys.stdin:
            res = {}
            for group, names in GROUPS.items():
                calls = [(stages[n].step, *inputs[n]) for n in names]
                t0, w0 = time.process_time(), time.perf_counter()
                for _ in range(STEPS):
                    for step, k, kw in calls:
                        step(k, **kw)
                res[group] = ((time.process_time() - t0) / STEPS * 1e3, (time.perf_counter() - w0) / STEPS * 1e3)
            print(json.dumps(res), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("old_root")
    ap.add_argument("new_root")
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--old-set", action="append", default=[], metavar="KEY=VALUE", help="an override for OLD")
    ap.add_argument("--new-set", action="append", default=[], metavar="KEY=VALUE", help="an override for NEW")
    args = ap.parse_args()
    procs = {}
    for side, root, sets in (("old", args.old_root, args.old_set), ("new", args.new_root, args.new_set)):
        p = subprocess.Popen(
            [os.path.join(root, ".venv", "bin", "python"), os.path.abspath(__file__), "--worker", *sets],
            cwd=root,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        while (line := p.stdout.readline()) and line.strip() != "ready":
            pass
        procs[side] = p
    res: dict[str, list] = {side: [] for side in procs}
    loads = []
    for r in range(args.rounds):
        loads.append(os.getloadavg()[0])
        for side in ("old", "new") if r % 2 == 0 else ("new", "old"):
            p = procs[side]
            p.stdin.write("go\n")
            p.stdin.flush()
            res[side].append(json.loads(p.stdout.readline()))
    for p in procs.values():
        p.stdin.close()
        p.wait()
    print(
        f"{args.rounds} alternating rounds of {STEPS} steps per group; load average "
        f"{min(loads):.1f}-{max(loads):.1f}; {os.cpu_count()} cores"
    )
    print(
        f"{'group':<10} {'CPU ms old min/med':>19} {'new min/med':>14} {'wall ms old min/med':>21} {'new min/med':>14}"
    )
    totals = {side: [0.0] * 4 for side in res}
    for group in GROUPS:
        row = {}
        for side in res:
            cpu = [x[group][0] for x in res[side]]
            wall = [x[group][1] for x in res[side]]
            row[side] = (min(cpu), statistics.median(cpu), min(wall), statistics.median(wall))
            totals[side] = [a + b for a, b in zip(totals[side], row[side])]
        o, n = row["old"], row["new"]
        print(
            f"{group:<10} {o[0]:9.2f}/{o[1]:<9.2f} {n[0]:6.2f}/{n[1]:<7.2f} {o[2]:11.2f}/{o[3]:<9.2f} {n[2]:6.2f}/{n[3]:<7.2f}"
        )
    o, n = totals["old"], totals["new"]
    print(
        f"{'sum':<10} {o[0]:9.2f}/{o[1]:<9.2f} {n[0]:6.2f}/{n[1]:<7.2f} {o[2]:11.2f}/{o[3]:<9.2f} {n[2]:6.2f}/{n[3]:<7.2f}"
    )


if __name__ == "__main__":
    if "--worker" in sys.argv:
        worker(sys.argv[sys.argv.index("--worker") + 1 :])
    else:
        main()
