"""Cost of live viewers and control clients on the simulation: iteration rate of scao-8m (one process)
with nothing attached, with two Rerun viewers attached (saving .rrd files) and with two viewers plus
two control clients polling ``status()`` at 10 Hz.

    .venv/bin/python bench/viewer_bench.py [--window 6] [--repeats 8] [--image-hz 10] [--priority idle]
                                           [--compare-priority low,normal]

Method. Run-to-run differences on a shared machine (±10–20 % between two runs of the same manifest)
are larger than the effect measured, and this VM also changes speed now and then within a run, so
every case is measured inside **one** long run, in alternating phases: bare, case, bare, case, ...
(each repeat goes through the cases in rotated order). A phase attaches what its case needs, waits
until each viewer is attached (it prints that it follows the run's outputs: Rerun import, Zenoh
connection and discovery done, which at idle priority on a busy 2-core machine takes ~5 s at ~17 % of
a core — start-up, not the cost of an attached viewer) and ``settle`` seconds more, counts the
iterations done in ``window`` seconds through a control-client probe (two queries a phase, in every
case), then detaches. A case's slowdown is computed against the mean rate of the two bare phases
around it, so a slow drift cancels; the median and interquartile range of those figures are printed,
and "none (A/A)" is the same figure for each bare phase against its two bare neighbours: the noise
floor of the method on this machine at that time.

Cases: "viewers" (two viewers saving .rrd files), "viewers+clients" (plus two clients polling
``status()`` at 10 Hz); ``--clients`` adds the two pollers alone; ``--null`` two Zenoh peers that follow
what a viewer follows, take every frame and discard it (what publishing costs the run, without a viewer's work);
``--compare-priority`` a "viewers@P" case per listed priority. The run's CPU time per iteration (all
its processes and threads, from /proc) separates what the run itself spends on viewers (publishing)
from the slowdown caused by the other processes' load on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from live_run import live_scao_run  # noqa: E402  (bench/ is the script's directory)

BASE_CASES = ("viewers", "viewers+clients")   # each measured between two bare ("none") phases
ATTACH_TIMEOUT_S = 60.0
NOISY_FLOOR_PCT = 1.0          # an A/A IQR half-width above this (%) is too wide to judge a 5 % target


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (all threads), from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _process_tree(pid: int) -> list[int]:
    """``pid`` and all its descendants (the run's launcher and its service processes)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    todo += [int(c) for c in f.read().split()]
        except FileNotFoundError:
            pass
    return out


def _tree_cpu_s(pids: list[int]) -> float:
    total = 0.0
    for p in pids:
        try:
            total += _cpu_s(p)
        except FileNotFoundError:
            pass
    return total


def _quantile(sorted_values: list[float], q: float) -> float:
    """Linear-interpolated quantile of an ascending list."""
    if not sorted_values:
        return float("nan")
    x = q * (len(sorted_values) - 1)
    i = int(x)
    j = min(i + 1, len(sorted_values) - 1)
    return sorted_values[i] + (x - i) * (sorted_values[j] - sorted_values[i])


def _watch(proc, marker: str) -> threading.Event:
    """An event set once ``proc`` writes a stderr line containing ``marker``; its stderr is read to the
    end (so the pipe never fills)."""
    seen = threading.Event()

    def read():
        for line in proc.stderr:
            if marker in line:
                seen.set()
        seen.set()          # ended: nothing to wait for
    threading.Thread(target=read, daemon=True).start()
    return seen


def _viewer(env, run_id, rrd, duration, image_hz, priority):
    """A viewer saving to ``rrd``, and an event set once it is attached: it has found the run's
    outputs and follows them ("aosim view: following N outputs"). A viewer at idle priority on a busy
    machine takes several seconds to import and attach, at ~17 % of a core: that start-up is not what
    an attached viewer costs, so phases are measured only after it."""
    proc = subprocess.Popen([sys.executable, "-m", "aosim.cli", "view", run_id, "--save", str(rrd),
                             "--duration", str(duration), "--image-hz", str(image_hz), "--priority", priority],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return proc, _watch(proc, "aosim view: following")


_NULL_SUBSCRIBER = """
import sys, time, zenoh
from aosim.runtime.bus import zenoh_config
from aosim.runtime.registry import find
from aosim.viewer.rerun_bridge import DISCOVERY_S, _Intake, _Stats
run_id, seconds = sys.argv[1], float(sys.argv[2])
prefix = f"aosim/{run_id}/view/"
# the outputs a viewer follows, found as a viewer finds them (every key at first, then all but the
# small per-iteration vectors), so the case costs the run what a viewer's subscriptions cost it
intake = _Intake(prefix, 0.0, _Stats())
with zenoh.open(zenoh_config(listen=[], connect=list(find(run_id)["endpoints"]), shm=True)) as session:
    wildcard = session.declare_subscriber(prefix + "**", intake)
    while intake.discovered_t is None or time.monotonic() - intake.discovered_t < DISCOVERY_S:
        time.sleep(0.1)
    subs = [session.declare_subscriber(prefix + rel, lambda sample: sample.payload.to_bytes())
            for rel, c in sorted(intake.classes.items()) if c != "small"]
    wildcard.undeclare()
    print("subscribed", file=sys.stderr, flush=True)
    time.sleep(seconds)
"""


def _null_subscriber(env, run_id, duration):
    """A Zenoh peer that receives what a viewer follows and discards it: the publishing side's cost alone."""
    proc = subprocess.Popen([sys.executable, "-c", _NULL_SUBSCRIBER, run_id, str(duration)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return proc, _watch(proc, "subscribed")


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


def summarise(rows: list[dict], cases) -> None:
    """Print each case's median rate, paired slowdown (median, IQR), run CPU and viewer CPU, from the
    phase ``rows`` in the order they ran, and a note when the A/A floor is too wide to judge."""
    slow: dict[str, list[float]] = {case: [] for case in ("none", *cases)}
    for i, row in enumerate(rows):
        if row["case"] != "none":   # against the mean of the bare phases just before and after
            bare = 0.5 * (rows[i - 1]["rate_hz"] + rows[i + 1]["rate_hz"])
        elif 2 <= i < len(rows) - 2:   # A/A: a bare phase against its bare neighbours, the noise floor
            bare = 0.5 * (rows[i - 2]["rate_hz"] + rows[i + 2]["rate_hz"])
        else:
            continue
        slow[row["case"]].append(100 * (1 - row["rate_hz"] / bare))
    for case, figures in slow.items():
        mine = [row for row in rows if row["case"] == case]
        rate = statistics.median(row["rate_hz"] for row in mine)
        cpu = statistics.median(row["run_cpu_ms_per_it"] for row in mine)
        figures.sort()
        vcpu = [p for row in mine for p in row["viewer_cpu_pct"]]
        label = "none (A/A)" if case == "none" else case
        print(f"  {label:16s} {rate:7.1f} it/s  slowdown median {statistics.median(figures):+5.1f} % "
              f"(IQR {_quantile(figures, 0.25):+.1f} … {_quantile(figures, 0.75):+.1f}, n {len(figures)})   "
              f"run CPU {cpu:.3f} ms/it" + (f"   viewer CPU {statistics.median(vcpu):.1f} % each" if vcpu else ""))
    floor = slow["none"]
    if len(floor) >= 4:
        half_iqr = 0.5 * (_quantile(floor, 0.75) - _quantile(floor, 0.25))
        if half_iqr > NOISY_FLOOR_PCT:
            print(f"  NOTE: the A/A floor is ±{half_iqr:.1f} % (IQR half-width): the host's speed varied during this "
                  f"sitting, which then cannot tell apart slowdowns a few per cent apart; rerun it when the floor is "
                  f"under ±{NOISY_FLOOR_PCT:.0f} %")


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
                    help="add a 'null' case: two Zenoh peers that receive what a viewer follows and discard it")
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
        tree = _process_tree(run.pid)

        def phase(r: int, case: str) -> None:
            viewers, stop, counts = [], threading.Event(), [0, 0]
            lifetime = args.settle + args.window + ATTACH_TIMEOUT_S   # stopped by SIGINT well before
            if case == "null":
                viewers = [_null_subscriber(env, run_id, lifetime) for _ in range(2)]
            elif case not in ("none", "clients"):
                priority = case.partition("@")[2] or args.priority
                viewers = [_viewer(env, run_id, tmp / f"{r}-{case}-{i}.rrd", lifetime, args.image_hz, priority)
                           for i in range(2)]
            if case in ("viewers+clients", "clients"):
                _pollers(run_id, 2, stop, counts)
            t_attach = time.monotonic()
            for _, attached in viewers:
                attached.wait(ATTACH_TIMEOUT_S)
            attach_s = time.monotonic() - t_attach
            time.sleep(args.settle)
            procs = [v for v, _ in viewers]
            k0, c0, v0, t0 = iteration(), _tree_cpu_s(tree), [_cpu_s(v.pid) for v in procs], time.monotonic()
            n0 = sum(counts)
            time.sleep(args.window)
            k1, c1, v1, t1 = iteration(), _tree_cpu_s(tree), [_cpu_s(v.pid) for v in procs], time.monotonic()
            n1 = sum(counts)
            stop.set()
            for v in procs:
                v.send_signal(signal.SIGINT)
            for v in procs:
                try:
                    v.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    v.kill()
                    v.wait()
            row = {"repeat": r, "case": case, "rate_hz": (k1 - k0) / (t1 - t0),
                   "run_cpu_ms_per_it": 1e3 * (c1 - c0) / max(k1 - k0, 1),
                   "viewer_cpu_pct": [100 * (b - a) / (t1 - t0) for a, b in zip(v0, v1)],
                   "polls_per_s": (n1 - n0) / (t1 - t0), "attach_s": attach_s}
            rows.append(row)
            print(f"[{r + 1}/{args.repeats}] {case:16s} {row['rate_hz']:7.1f} it/s   run CPU "
                  f"{row['run_cpu_ms_per_it']:.3f} ms/it   viewers "
                  f"{' '.join(f'{p:4.1f}%' for p in row['viewer_cpu_pct']) or '-'}   "
                  f"polls {row['polls_per_s']:.1f}/s   attached after {attach_s:.1f} s", flush=True)
            time.sleep(1.0)

        # none, A, none, B, none, ...: every attached phase sits between two bare ones
        phase(0, "none")
        for r in range(args.repeats):
            for case in cases[r % len(cases):] + cases[:r % len(cases)]:
                phase(r, case)
                phase(r, "none")

    print(f"\nscao-8m {'one process per service' if args.per_service else 'one process'}, {os.cpu_count()} CPUs, "
          f"image_hz {args.image_hz}, viewer priority {args.priority}, view_interval_s {args.view_interval or 'default'}, "
          f"{args.repeats} repeats of {args.window:.0f} s phases in one run (run CPU: all its processes):")
    summarise(rows, cases)
    print(json.dumps({"rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
