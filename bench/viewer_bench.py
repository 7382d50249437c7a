"""Cost of live viewers and control clients on the simulation: iteration rate of scao-8m (one process)
with nothing attached, with two Rerun viewers attached (saving .rrd files) and with two viewers plus
two control clients polling ``status()`` at 10 Hz.

    .venv/bin/python bench/viewer_bench.py [--window 6] [--repeats 8] [--image-hz 10] [--priority idle]
                                           [--compare-priority low,normal]

Method. Run-to-run differences on a shared machine (±10–20 % between two runs of the same manifest)
are larger than the effect measured, so every case is measured inside **one** long run, in
alternating phases: each repeat goes through the cases (in rotated order), attaching what the case
needs, waiting ``settle`` seconds (viewer start-up: Rerun import, Zenoh connection), counting the
iterations done in ``window`` seconds through a control-client probe (two queries a phase, in every
case), then detaching. ``--compare-priority`` adds a "viewers@P" case per listed priority: two viewers at
that scheduling priority, in the same rotation; ``--null`` a "null" case: two Zenoh peers that take
every view frame and discard it (what publishing costs the run, without a viewer's work); ``--clients``
a "clients" case: the two pollers alone. A case's slowdown is computed against the no-attachment phase of the *same*
repeat (paired), and the median and range of those paired figures are printed. The run's CPU time per
iteration in each phase (all its threads, from /proc) separates what the run itself spends on viewers
(publishing) from the slowdown caused by the other processes' load on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from live_run import live_scao_run  # noqa: E402  (bench/ is the script's directory)

BASE_CASES = ("none", "viewers", "viewers+clients")


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (all threads), from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _viewer(env, run_id, rrd, duration, image_hz, priority):
    return subprocess.Popen([sys.executable, "-m", "aosim.cli", "view", run_id, "--save", str(rrd),
                             "--duration", str(duration), "--image-hz", str(image_hz), "--priority", priority],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


_NULL_SUBSCRIBER = """
import sys, time, zenoh
from aosim.runtime.bus import zenoh_config
from aosim.runtime.registry import find
run_id, seconds = sys.argv[1], float(sys.argv[2])
with zenoh.open(zenoh_config(listen=[], connect=list(find(run_id)["endpoints"]), shm=False)) as session:
    session.declare_subscriber(f"aosim/{run_id}/view/**", lambda sample: sample.payload.to_bytes())
    time.sleep(seconds)
"""


def _null_subscriber(env, run_id, duration):
    """A Zenoh peer that receives every view frame and discards it: the publishing side's cost alone."""
    return subprocess.Popen([sys.executable, "-c", _NULL_SUBSCRIBER, run_id, str(duration)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _pollers(run_id, n, stop, counts):
    from aosim.client import connect
    from aosim.errors import AosimError

    def poll(i):
        with connect(run_id) as sim:
            while not stop.is_set():
                t = time.monotonic()
                try:
                    sim.status()
                    counts[i] += 1
                except AosimError:
                    pass
                stop.wait(max(0.0, 0.1 - (time.monotonic() - t)))
    threads = [threading.Thread(target=poll, args=(i,), daemon=True) for i in range(n)]
    for t in threads:
        t.start()
    return threads


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--window", type=float, default=6.0, help="seconds measured per phase")
    ap.add_argument("--settle", type=float, default=3.0, help="seconds between attaching and measuring")
    ap.add_argument("--repeats", type=int, default=8)
    ap.add_argument("--image-hz", type=float, default=10.0)
    ap.add_argument("--priority", default="idle", help="viewer scheduling (aosim view --priority)")
    ap.add_argument("--per-service", action="store_true",
                    help="run the manifest's placement (one process per service) instead of one process")
    ap.add_argument("--clients", action="store_true",
                    help="add a 'clients' case: the two 10 Hz status pollers without viewers")
    ap.add_argument("--null", action="store_true",
                    help="add a 'null' case: two Zenoh peers that receive every view frame and discard it")
    ap.add_argument("--compare-priority", default="",
                    help="comma-separated priorities, each an extra 'viewers@P' case (e.g. low,normal)")
    ap.add_argument("--view-interval", type=float, default=None,
                    help="bus.view_interval_s of the run (default: the manifest's, 0.2 s)")
    args = ap.parse_args()
    cases = BASE_CASES + (("clients",) if args.clients else ()) + (("null",) if args.null else ()) + tuple(f"viewers@{p}" for p in args.compare_priority.split(",") if p)

    extra = [*([] if args.per_service else ["--single-process"]),
             *(["--set", f"bus.view_interval_s={args.view_interval}"] if args.view_interval else [])]
    rows: list[dict] = []
    with live_scao_run("aosim-viewer-bench-", extra) as (run, run_id, env, tmp, iteration):
        for r in range(args.repeats):
            order = cases[r % len(cases):] + cases[:r % len(cases)]
            for case in order:
                viewers, stop, counts = [], threading.Event(), [0, 0]
                if case == "null":
                    viewers = [_null_subscriber(env, run_id, args.settle + args.window + 1) for _ in range(2)]
                elif case not in ("none", "clients"):
                    priority = case.partition("@")[2] or args.priority
                    viewers = [_viewer(env, run_id, tmp / f"{r}-{case}-{i}.rrd", args.settle + args.window + 1,
                                       args.image_hz, priority) for i in range(2)]
                if case in ("viewers+clients", "clients"):
                    _pollers(run_id, 2, stop, counts)
                time.sleep(args.settle)
                k0, c0, v0, t0 = iteration(), _cpu_s(run.pid), [_cpu_s(v.pid) for v in viewers], time.monotonic()
                time.sleep(args.window)
                k1, c1, v1, t1 = iteration(), _cpu_s(run.pid), [_cpu_s(v.pid) for v in viewers], time.monotonic()
                stop.set()
                for v in viewers:
                    try:
                        v.communicate(timeout=60)
                    except subprocess.TimeoutExpired:
                        v.kill()
                        v.communicate()
                row = {"repeat": r, "case": case, "rate_hz": (k1 - k0) / (t1 - t0),
                       "run_cpu_ms_per_it": 1e3 * (c1 - c0) / max(k1 - k0, 1),
                       "viewer_cpu_pct": [100 * (b - a) / (t1 - t0) for a, b in zip(v0, v1)],
                       "polls_per_s": sum(counts) / (t1 - t0 + args.settle)}
                rows.append(row)
                print(f"[{r + 1}/{args.repeats}] {case:16s} {row['rate_hz']:7.1f} it/s   run CPU "
                      f"{row['run_cpu_ms_per_it']:.3f} ms/it   viewers "
                      f"{' '.join(f'{p:4.1f}%' for p in row['viewer_cpu_pct']) or '-'}   "
                      f"polls {row['polls_per_s']:.1f}/s", flush=True)
                time.sleep(1.0)

    print(f"\nscao-8m {'one process per service' if args.per_service else 'one process'}, {os.cpu_count()} CPUs, image_hz {args.image_hz}, viewer priority {args.priority}, "
          f"view_interval_s {args.view_interval or 'default'}, "
          f"{args.repeats} repeats of {args.window:.0f} s phases in one run:")
    base = {row["repeat"]: row for row in rows if row["case"] == "none"}
    for case in cases:
        mine = [row for row in rows if row["case"] == case]
        rate = statistics.median(row["rate_hz"] for row in mine)
        cpu = statistics.median(row["run_cpu_ms_per_it"] for row in mine)
        slow = sorted(100 * (1 - row["rate_hz"] / base[row["repeat"]]["rate_hz"]) for row in mine)
        vcpu = [p for row in mine for p in row["viewer_cpu_pct"]]
        print(f"  {case:16s} {rate:7.1f} it/s  paired slowdown median {statistics.median(slow):+5.1f} % "
              f"(range {slow[0]:+.1f} … {slow[-1]:+.1f})   run CPU {cpu:.3f} ms/it"
              + (f"   viewer CPU {statistics.median(vcpu):.1f} % each" if vcpu else ""))
    print(json.dumps({"rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
