"""The paper's scalability study: iterations per second against the number of processes.

compose/paper-scaling.toml (three WFSs of 32 × 32 sub-apertures, two layers, one science target) is
run with its services grouped onto P processes in two ways, as in the paper's two tables:

* ``objects`` (tab:parallelsim): every service whole; for P ≤ 6 the groupings follow the paper's
  table (each direction's pupil phase, DM and WFS together; phase screens, reconstructor and
  science spread over what is left), for larger P one process per service and nothing more to split;
* ``sharded`` (tab:parallelsim2): each WFS split into ``--shards`` members (the paper's a-d) and the
  members and the other services packed onto P processes by longest-processing-time first, with
  the costs measured in the P = 1 run (each member costs its share of valid sub-apertures); each
  WFS's gather goes with the reconstructor that consumes it.

Every run is a fresh ``aosim up`` (real processes, a real Zenoh bus, one BLAS thread per process); the
rate is 1000 / the median iteration time (ms) of the loop, which for a pipelined placement is its
throughput. Speed-up and efficiency are against the unsharded single process. The "model" column is
the rate the placement would reach with one free core per process and no communication: 1000 / the
heaviest process's summed stage costs (ms, from the P = 1 run), so on a machine with fewer cores than
P the measured rate shows the overheads while the model shows what the placement can give.

Run: .venv/bin/python bench/scaling_bench.py [--iterations 60] [--processes 1,2,3,4,5,6]
     [--modes objects,sharded] [--shards 4] [--repeat 2] [--json out.json]
``--repeat R`` runs every placement R times, interleaved (all placements, then again), and keeps
the fastest: on a machine shared with other work the slow runs are the ones someone else disturbed.
Defaults use P = 1 … 6 as the paper did, and up to the cores of this machine beyond that
(``--processes`` overrides). The interaction matrix is measured once into a fresh cache and reused.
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

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "compose" / "paper-scaling.toml"
WFS = ("wfs1", "wfs2", "wfs3")
SERVICES = ("atmos", "wfs1", "wfs2", "wfs3", "recon", "dm", "science")

# tab:parallelsim with this manifest's services: wfsN is the paper's "pupil phase + WFS (direction N)",
# dm the DM every direction sees, atmos both phase screens (objects 1 and 2 of the paper)
PAPER_OBJECTS = {
    1: [SERVICES],
    2: [("atmos", "wfs1", "dm", "recon", "science"), ("wfs2", "wfs3")],
    3: [("atmos", "wfs1", "science"), ("wfs2", "recon"), ("wfs3", "dm")],
    4: [("atmos", "dm", "recon", "science"), ("wfs1",), ("wfs2",), ("wfs3",)],
    5: [("atmos", "dm"), ("wfs1",), ("wfs2",), ("wfs3",), ("recon", "science")],
    6: [("atmos",), ("wfs1",), ("wfs2",), ("wfs3",), ("recon", "dm"), ("science",)],
}


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def object_groups(P: int) -> list[tuple[str, ...]]:
    """The paper's grouping for P ≤ 6; beyond, one process per service (objects cannot split further)."""
    if P in PAPER_OBJECTS:
        return PAPER_OBJECTS[P]
    return [(s,) for s in SERVICES]


def shard_weights(shards: int) -> dict[int, float]:
    """Fraction of a WFS's valid sub-apertures in each of its members."""
    from aosim.compose.manifest import load_manifest

    m = load_manifest(MANIFEST, [f"wfs1.shards={shards}"])
    sizes = [m.specs[f"wfs1.{i}"]["slopes"].shape[0] for i in range(shards)]
    return {i: n / sum(sizes) for i, n in enumerate(sizes)}


def sharded_groups(P: int, shards: int, cost_ms: dict[str, float]) -> list[tuple[str, ...]]:
    """Members of every WFS and the other services on P processes, longest first onto the least
    loaded; the gathers join the reconstructor."""
    frac = shard_weights(shards) if shards > 1 else {0: 1.0}
    items = [(cost_ms[w] * f, f"{w}.{i}" if shards > 1 else w) for w in WFS for i, f in frac.items()]
    items += [(cost_ms[s], s) for s in SERVICES if s not in WFS]
    items.sort(key=lambda t: (-t[0], t[1]))
    loads = [0.0] * P
    groups: list[list[str]] = [[] for _ in range(P)]
    for cost, name in items:
        j = min(range(P), key=lambda i: (loads[i], i))
        loads[j] += cost
        groups[j].append(name)
    if shards > 1:
        rec = next(g for g in groups if "recon" in g)
        rec.extend(WFS)  # the gathers, named like the WFSs
    return [tuple(g) for g in groups if g]


def overrides_for(groups: list[tuple[str, ...]], shards: int) -> list[str]:
    sets = [] if shards <= 1 else [f"{w}.shards={shards}" for w in WFS]
    for j, group in enumerate(groups):
        for name in group:
            sets.append(f"{name}.process=p{j + 1}")
    return sets


HOP_MS = 0.3  # one small frame between processes (bench/RESULTS.md §1: ~0.25-0.35 ms per hop)


def model_rate(groups, cost_ms: dict[str, float], shards: int, iterations: int = 60) -> float:
    """Iterations per second of a placement with one free core per process: the lockstep schedule
    played out with the measured stage costs (ms).

    Each process runs its stages in graph order, iteration after iteration; a stage starts when its
    process is free and every input of iteration k − delay has finished (+ HOP_MS from another
    process). A member costs its share of its WFS's valid sub-apertures, a gather nothing. So the
    closed loop's own path (WFS → reconstructor → DM → WFS of the next iteration) and the order
    within a process bound the rate as they do in a run; credits (bus.window) are left out.
    """
    from aosim.compose.manifest import load_manifest

    m = load_manifest(MANIFEST, overrides_for(groups, shards))
    frac = shard_weights(shards) if shards > 1 else {}

    def cost(name):
        if name in cost_ms:
            return 0.05 if (shards > 1 and name in WFS) else cost_ms[name]
        parent, _, i = name.rpartition(".")
        return cost_ms[parent] * frac[int(i)]

    proc = {s.name: s.process for s in m.services}
    c = {name: cost(name) for name in m.order}
    free = dict.fromkeys(proc.values(), 0.0)
    done: dict[tuple[str, int], float] = {}
    for k in range(iterations):
        for name in m.order:
            start = free[proc[name]]
            for edges in m.service(name).inputs.values():
                for e in edges:
                    if k - e.delay >= 0:
                        start = max(
                            start, done[(e.source, k - e.delay)] + (HOP_MS if proc[e.source] != proc[name] else 0.0)
                        )
            done[(name, k)] = free[proc[name]] = start + c[name]
    last = max(done[(n, iterations - 1)] for n in m.order)
    mid = max(done[(n, iterations // 2 - 1)] for n in m.order)
    return 1000.0 * (iterations - iterations // 2) / (last - mid)


def run(sets: list[str], iterations: int, cache: str, single: bool = False) -> dict:
    out = tempfile.mkdtemp(prefix="scaling-bench-")
    cmd = [
        sys.executable,
        "-m",
        "aosim.cli",
        "up",
        str(MANIFEST),
        "--out",
        out,
        "--iterations",
        str(iterations),
        "--quiet",
        "--set",
        f"recon.cache_dir={cache}",
        "--set",
        "science.exposure_start=0",
    ]
    for s in sets:
        cmd += ["--set", s]
    if single:
        cmd.append("--single-process")
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"run failed ({' '.join(sets)}):\n{proc.stdout[-1500:]}\n{proc.stderr[-3000:]}")
    s = json.loads((Path(out) / "summary.json").read_text())
    t = s["timing"]
    return {
        "iteration_ms": t["iteration_ms_median"],
        "rate_hz": 1000.0 / t["iteration_ms_median"],
        "wall_s": wall,
        "stage_ms": {k: v["step_ms_median"] for k, v in t["stages"].items()},
        "strehl": {k: v.get("strehl_peak") for k, v in s.get("science", {}).items()},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=60, help="loop iterations per run (default 60)")
    ap.add_argument("--processes", default="", help="comma-separated process counts (default 1…max(6, cores))")
    ap.add_argument("--modes", default="objects,sharded")
    ap.add_argument("--shards", type=int, default=4, help="members per WFS in the sharded mode (the paper: 4)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of every placement, the fastest kept (default 1)")
    ap.add_argument("--json", default="", help="also write every figure to this file")
    args = ap.parse_args(argv)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    n_cores = cores()
    counts = [int(x) for x in args.processes.split(",") if x] if args.processes else list(range(1, max(6, n_cores) + 1))
    modes = [m for m in args.modes.split(",") if m]
    cache = tempfile.mkdtemp(prefix="scaling-bench-cache-")
    print(
        f"paper-scaling: {args.iterations} iterations per run, {n_cores} cores here, "
        f"process counts {counts}, WFS shards {args.shards}"
    )
    run([], 5, cache, single=True)  # measures the interaction matrix into the cache
    base = max((run([], args.iterations, cache, single=True) for _ in range(args.repeat)), key=lambda r: r["rate_hz"])
    cost = base["stage_ms"]
    print(
        "stage costs in one process (ms): "
        + ", ".join(f"{k} {v:.2f}" for k, v in cost.items())
        + f"; iteration {base['iteration_ms']:.1f} ms = {base['rate_hz']:.2f} it/s"
    )
    rows = []
    plans = []
    for mode in modes:
        shards = args.shards if mode == "sharded" else 1
        for P in counts:
            if mode == "objects" and P > len(SERVICES):
                continue
            plans.append((mode, P, shards, object_groups(P) if mode == "objects" else sharded_groups(P, shards, cost)))
    best: dict[int, dict] = {}
    for rep in range(args.repeat):
        for i, (mode, P, shards, groups) in enumerate(plans):
            r = run(overrides_for(groups, shards), args.iterations, cache)
            if i not in best or r["rate_hz"] > best[i]["rate_hz"]:
                best[i] = r
            print(f"  run {rep + 1}/{args.repeat}: {mode} P={P}: {r['rate_hz']:.2f} it/s", flush=True)
    model_one = model_rate([SERVICES], cost, 1)
    print(
        f"\n{'mode':<8} {'P':>3} {'it/s':>7} {'ms/it':>7} {'speed-up':>8} {'effic.':>7} {'model it/s':>10} "
        f"{'model eff.':>10}  placement"
    )
    for i, (mode, P, shards, groups) in enumerate(plans):
        r = best[i]
        speedup = r["rate_hz"] / base["rate_hz"]
        row = {
            "mode": mode,
            "processes": len(groups),
            "requested": P,
            "shards": shards,
            **r,
            "speedup": speedup,
            "efficiency": speedup / len(groups),
            "model_rate_hz": model_rate(groups, cost, shards),
            "groups": [list(g) for g in groups],
            "model_efficiency": model_rate(groups, cost, shards) / model_one / len(groups),
            "oversubscribed": len(groups) > n_cores,
        }
        rows.append(row)
        place = " | ".join("+".join(g) for g in groups)
        flag = " (more processes than cores)" if row["oversubscribed"] else ""
        print(
            f"{mode:<8} {len(groups):>3} {r['rate_hz']:>7.2f} {r['iteration_ms']:>7.1f} {speedup:>8.2f} "
            f"{row['efficiency']:>7.2f} {row['model_rate_hz']:>10.2f} {row['model_efficiency']:>10.2f}  {place}{flag}",
            flush=True,
        )
    if args.json:
        Path(args.json).write_text(
            json.dumps({"cores": n_cores, "iterations": args.iterations, "baseline": base, "runs": rows}, indent=1)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
