"""Cost of live viewers and control clients on the simulation: iteration rate of scao-8m (one process)
with nothing attached, with two Rerun viewers attached (saving .rrd files) and with two viewers plus
two control clients polling ``status()`` at 10 Hz.

    .venv/bin/python bench/viewer_bench.py [--window 6] [--repeats 8] [--image-hz 10] [--priority idle]
                                           [--per-service] [--clients] [--null] [--host-probe]
                                           [--toggle --settle 1 --window 1 --repeats 190]
                                           [--cases viewers,viewers+clients] [--compare-priority low,normal]
                                           [--rows PATH] [--summarise PATH ...]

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

Verdict. Each case's median comes with a distribution-free 95 % interval (binomial order statistics,
``median_ci``), and the bench says whether that interval lies under, over or across the 5 % target.
On a host whose speed drifts (seen 2026-12-16: a fixed FFT loop's 5 s rate varied ±6 %, a per-service
run's ±12 %) the interval narrows only as 1/sqrt(repeats); ``--host-probe`` then also times a small
fixed kernel throughout and prints the figures again on rates divided by the host's speed, which takes
most of that drift out but may take out part of the viewers' effect too (biased low, if at all), so
those never decide "under".

``--toggle`` (fast alternation). That host's speed also wandered at every time scale (the rate of
0.5 s windows ±15 %, of 5 s windows ±12 %), so the precision of a sitting is set by how many phases it
has, not how long they are. With ``--toggle`` the two viewers are started once and then paused and
resumed (SIGUSR1/SIGUSR2: a paused viewer leaves the bus and the run stops sending to it; it costs
~0 % CPU), and the clients' polling is switched on and off, so a phase is ``--settle 1 --window 1``
seconds instead of ~12 s: ~5× the phases an hour. The bare phases then have two paused viewers
present, and the viewers' start-up is never measured (the default method leaves it out too).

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

BASE_CASES = ("viewers", "viewers+clients")  # each measured between two bare ("none") phases
ATTACH_TIMEOUT_S = 60.0
NOISY_FLOOR_PCT = 1.0  # an A/A IQR half-width above this (%) is too wide to judge a 5 % target
TARGET_PCT = 5.0  # the target: under 5 % slowdown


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
        seen.set()  # ended: nothing to wait for

    threading.Thread(target=read, daemon=True).start()
    return seen


def _viewer(env, run_id, rrd, duration, image_hz, priority):
    """A viewer saving to ``rrd``, and an event set once it is attached: it has found the run's
    outputs and follows them ("aosim view: following N outputs"). A viewer at idle priority on a busy
    machine takes several seconds to import and attach, at ~17 % of a core: that start-up is not what
    an attached viewer costs, so phases are measured only after it."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "aosim.cli",
            "view",
            run_id,
            "--save",
            str(rrd),
            "--duration",
            str(duration),
            "--image-hz",
            str(image_hz),
            "--priority",
            priority,
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    return proc, _watch(proc, "aosim view: following")


_NULL_SUBSCRIBER = """
import sys, time
from aosim.control.registry import client_session_trust, find
from aosim.transport import keys
from aosim.transport.attach import Attachment
from aosim.viewer.intake import DISCOVERY_S, Intake, Stats
run_id, seconds = sys.argv[1], float(sys.argv[2])
# the outputs a viewer follows, found as a viewer finds them (every key at first, then all but the
# small per-iteration vectors), so the case costs the run what a viewer's subscriptions cost it
intake = Intake(keys.view_prefix(), 0.0, Stats())
info = find(run_id)
bus = Attachment(run_id, list(info["endpoints"]), shm=True, trust=client_session_trust(run_id, info))
wildcard = bus.subscribe(keys.views(), intake)
while intake.discovered_t is None or time.monotonic() - intake.discovered_t < DISCOVERY_S:
    time.sleep(0.1)
subs = [bus.subscribe(keys.view(*rel.split("/", 1)), lambda key, payload: payload.to_bytes())
        for rel, c in sorted(intake.classes.items()) if c != "small"]
wildcard.undeclare()
print("subscribed", file=sys.stderr, flush=True)
time.sleep(seconds)
bus.close()
"""


def _null_subscriber(env, run_id, duration):
    """A Zenoh peer that receives what a viewer follows and discards it: the publishing side's cost alone."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _NULL_SUBSCRIBER, run_id, str(duration)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    return proc, _watch(proc, "subscribed")


def _pollers(run_id, n, stop, counts, active: threading.Event | None = None):
    """``n`` threads, each a control client polling ``status()`` at 10 Hz until ``stop`` (only while
    ``active`` is set, if given); ``counts[i]``: polls answered."""
    from aosim.control.client import connect
    from aosim.errors import AosimError

    def poll(i):
        with connect(run_id) as sim:
            while not stop.is_set():
                if active is not None and not active.is_set():
                    stop.wait(0.02)
                    continue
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


def median_ci(figures: list[float], level: float = 0.95) -> tuple[float, float]:
    """Distribution-free confidence interval (``level``, two-sided) of the median of a case's paired
    slowdowns (%): the order statistics x_(k) and x_(n+1-k), with k the largest integer for which
    P(Binomial(n, 1/2) < k) <= (1 - level)/2, since each figure falls below the true median with
    probability 1/2. Exact for independent figures of any distribution. A case's figures are nearly
    independent (the phases between them differ; only where the rotated case order puts one case twice
    in a row do two of them share a bare neighbour); a simulation of this phase layout with white rate
    noise gave 94–97 % coverage at n = 10–60. NaN below the n (6) at which a 95 % interval exists."""
    from scipy.stats import binom

    x = sorted(figures)
    n = len(x)
    alpha = (1.0 - level) / 2
    k = int(binom.ppf(alpha, n, 0.5)) if n else 0
    while k > 0 and binom.cdf(k - 1, n, 0.5) > alpha:
        k -= 1
    if k < 1:
        return float("nan"), float("nan")
    return x[k - 1], x[n - k]


def verdict(lo: float, hi: float, target: float = TARGET_PCT) -> str:
    """What a confidence interval [lo, hi] (%) of a slowdown says about ``target`` (%)."""
    if lo != lo or hi != hi:  # NaN: too few phases for an interval
        return "too few phases for a 95 % interval"
    if hi < target:
        return f"under {target:.0f} %"
    if lo > target:
        return f"over {target:.0f} %"
    return "undecided (the interval straddles the target: more repeats or a quieter host)"


def paired_slowdowns(rows: list[dict], cases, rates: list[float]) -> dict[str, list[float]]:
    """Each phase's slowdown (%) against the bare phases around it, by case, from the phases' ``rates``
    (it/s, in the order the ``rows`` ran): a case phase against the mean of the bare phases just before
    and after (a slow drift cancels); a bare phase against its two bare neighbours ("none", A/A: the
    method's noise floor at that time). Rows of several sittings (key "sitting", set by ``--summarise``
    with more than one file) are paired only within their own sitting; a case phase without a bare
    phase after it (a sitting stopped early) is left out."""
    slow: dict[str, list[float]] = {case: [] for case in ("none", *cases)}
    for i, row in enumerate(rows):
        step = 1 if row["case"] != "none" else 2
        if i - step < 0 or i + step >= len(rows):
            continue
        if not rows[i - step].get("sitting") == row.get("sitting") == rows[i + step].get("sitting"):
            continue
        bare = 0.5 * (rates[i - step] + rates[i + step])
        slow[row["case"]].append(100 * (1 - rates[i] / bare))
    return slow


def host_speed_adjusted(rows: list[dict]) -> tuple[list[float], float, float, float] | None:
    """Rates (it/s) divided by the host's speed in each phase to the power beta, with beta fitted
    (least squares, log rate against log speed) on the bare phases only; the speed is 1 / the median
    CPU time of the host probe's fixed kernel during the phase (``probe_ms``). Returns (adjusted rates,
    beta, spread of the bare phases' rates before and after, % std/mean), or None without probe data.

    On a VM whose speed drifts with the host's load this takes most of the drift out (correlation of
    0.91 between 5 s rates of a per-service run and the probe, 2026-12-16). It can also take out part
    of what is measured: whatever the viewers do to the cores' speed (SMT or cache contention, if the
    two vCPUs share a physical core) slows the probe's kernel too, and is then divided away. So an
    adjusted slowdown can be biased low (never high), and it is noisier where the fitted beta is
    small; the raw figures are the unbiased ones and the only ones that can say "under"."""
    import numpy as np

    if not all(row.get("probe_ms") for row in rows):
        return None
    rate = np.array([row["rate_hz"] for row in rows])
    speed = 1.0 / np.array([row["probe_ms"] for row in rows])
    bare = np.array([row["case"] == "none" for row in rows])
    if bare.sum() < 3:
        return None
    beta = float(np.polyfit(np.log(speed[bare]), np.log(rate[bare]), 1)[0])
    adjusted = rate * (np.median(speed) / speed) ** beta
    spread = lambda v: float(100 * v.std() / v.mean())  # noqa: E731
    return adjusted.tolist(), beta, spread(rate[bare]), spread(adjusted[bare])


def _print_slowdowns(rows: list[dict], slow: dict[str, list[float]], cases, biased_low: bool = False) -> None:
    for case, figures in slow.items():
        mine = [row for row in rows if row["case"] == case]
        rate = statistics.median(row["rate_hz"] for row in mine)
        cpu = statistics.median(row["run_cpu_ms_per_it"] for row in mine)
        lo, hi = median_ci(figures)
        ordered = sorted(figures)
        vcpu = [p for row in mine for p in row["viewer_cpu_pct"]]
        label = "none (A/A)" if case == "none" else case
        if not ordered:  # a sitting too short for this figure (A/A needs five phases)
            print(f"  {label:16s} {rate:7.1f} it/s  no paired figure (too few phases)")
            continue
        print(
            f"  {label:16s} {rate:7.1f} it/s  slowdown median {statistics.median(ordered):+5.1f} % "
            f"(IQR {_quantile(ordered, 0.25):+.1f} … {_quantile(ordered, 0.75):+.1f}, n {len(ordered)}; "
            f"95 % CI {lo:+.1f} … {hi:+.1f})   run CPU {cpu:.3f} ms/it"
            + (f"   viewer CPU {statistics.fmean(vcpu):.1f} % each" if vcpu else "")
        )
    for case in cases:
        lo, hi = median_ci(slow[case])
        if not biased_low:
            print(f"  {case}: {verdict(lo, hi)}")
        elif lo > TARGET_PCT:  # figures that can be biased low can only show a case over the target
            print(f"  {case}: over {TARGET_PCT:.0f} % even so")


def summarise(rows: list[dict], cases) -> None:
    """Print each case's median rate, paired slowdown (median, IQR, 95 % interval of the median and
    what it says about the 5 % target), run CPU and viewer CPU, from the phase ``rows`` in the order
    they ran; a note when the A/A floor is wide; and, where the host probe ran, the same figures on
    host-speed-adjusted rates (can be biased low). The A/A interval is the method's check of itself: it
    should hold 0."""
    slow = paired_slowdowns(rows, cases, [row["rate_hz"] for row in rows])
    _print_slowdowns(rows, slow, cases)
    floor = sorted(slow["none"])
    if len(floor) >= 4:
        half_iqr = 0.5 * (_quantile(floor, 0.75) - _quantile(floor, 0.25))
        if half_iqr > NOISY_FLOOR_PCT:
            print(
                f"  NOTE: the A/A floor is ±{half_iqr:.1f} % (IQR half-width): the host's speed varied during this "
                f"sitting; only the intervals above can decide the target, and they narrow as 1/sqrt(repeats)"
            )
    adjusted = host_speed_adjusted(rows)
    if adjusted is not None:
        rates, beta, before, after = adjusted
        print(
            f"\n  host-speed adjusted (rate / speed^{beta:.2f}; bare phases' spread {before:.1f} % → {after:.1f} %): "
            f"can be biased low, never says under, see host_speed_adjusted()"
        )
        _print_slowdowns(rows, paired_slowdowns(rows, cases, rates), cases, biased_low=True)


_HOST_PROBE = """
import sys, time, numpy as np
a = np.random.default_rng(0).standard_normal((64, 64)).astype(np.complex64)
while True:
    c0 = time.thread_time()
    for _ in range(5):
        np.fft.fft2(a)
    print(time.monotonic(), time.thread_time() - c0, flush=True)
    time.sleep(0.1)
"""


class HostProbe:
    """A process that times a fixed, cache-resident kernel (five 64² FFTs, ~0.45 ms of CPU) every 0.1 s
    by its own CPU time, which moves with the host's speed but not with waiting for a core: ~0.5 % of a
    core, the same in every phase. ``median_ms(t0, t1)``: its median kernel time in a window."""

    def __init__(self, env):
        self.samples: list[tuple[float, float]] = []
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _HOST_PROBE], env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
        )
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            t, c = line.split()
            self.samples.append((float(t), float(c)))

    def median_ms(self, t0: float, t1: float) -> float | None:
        inside = [c for t, c in self.samples if t0 <= t < t1]
        return 1e3 * statistics.median(inside) if inside else None

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()


def _measure(iteration, tree, procs, counts, probe, window_s: float) -> dict:
    """Count the run's iterations over ``window_s`` seconds: its rate (it/s), CPU per iteration (ms,
    all its processes), each of ``procs``' CPU (% of a core), polls answered per second and the host
    probe's median kernel time (ms, or None)."""
    k0, c0, v0, t0, n0 = iteration(), _tree_cpu_s(tree), [_cpu_s(v.pid) for v in procs], time.monotonic(), sum(counts)
    time.sleep(window_s)
    k1, c1, v1, t1, n1 = iteration(), _tree_cpu_s(tree), [_cpu_s(v.pid) for v in procs], time.monotonic(), sum(counts)
    return {
        "rate_hz": (k1 - k0) / (t1 - t0),
        "run_cpu_ms_per_it": 1e3 * (c1 - c0) / max(k1 - k0, 1),
        "viewer_cpu_pct": [100 * (b - a) / (t1 - t0) for a, b in zip(v0, v1)],
        "polls_per_s": (n1 - n0) / (t1 - t0),
        "probe_ms": probe.median_ms(t0, t1) if probe else None,
    }


def _alternate(cases, repeats: int, run_phase) -> None:
    """none, A, none, B, none, ...: every case phase sits between two bare ones; each repeat goes
    through the cases in rotated order. ``run_phase(repeat, case)`` runs one phase."""
    run_phase(0, "none")
    for r in range(repeats):
        for case in cases[r % len(cases) :] + cases[: r % len(cases)]:
            run_phase(r, case)
            run_phase(r, "none")


def _stop_all(procs) -> None:
    """SIGINT each viewer (it flushes its .rrd and exits), then wait; killed after 60 s."""
    for v in procs:
        v.send_signal(signal.SIGINT)
    for v in procs:
        try:
            v.wait(timeout=60)
        except subprocess.TimeoutExpired:
            v.kill()
            v.wait()


TOGGLE_CASES = ("viewers", "viewers+clients", "clients")


class RowLog(list):
    """The phase rows of a sitting, in the order they ran; each is also written as one JSON line to
    ``path`` (if given) as soon as it is measured, so that a sitting stopped early keeps its data
    (``--summarise PATH`` prints the summary of such a file)."""

    def __init__(self, path: str | None = None):
        super().__init__()
        self.file = open(path, "a", encoding="utf-8") if path else None

    def append(self, row: dict) -> None:
        super().append(row)
        if self.file is not None:
            self.file.write(json.dumps(row) + "\n")
            self.file.flush()


def saved_rows(path: str) -> list[dict]:
    """The rows a ``--rows`` file holds (a partly written last line, from a sitting killed mid-write, is left out)."""
    rows = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def toggle_sitting(args, cases, run_id, env, tmp, iteration, tree, probe, rows: list) -> None:
    """The fast-alternation method (``--toggle``): two viewers are started once and then paused and
    resumed (SIGUSR1/SIGUSR2: they leave the bus and come back; the run sends to a viewer only while it
    subscribes), and the clients' polling is switched on and off, so a phase needs no start-up and
    lasts ``settle`` (the run notices a viewer come or go within 0.5 s + bus.view_interval_s) plus
    ``window`` seconds. On a host whose speed wanders at every time scale (5 s rates ±12 %, 0.5 s
    rates ±15 %, 2026-12-16) many short phases pin the median down much faster than few long ones.
    The bare phases have the two viewers present but paused (their idle CPU is printed as the bare
    case's viewer CPU). Each phase's row is appended to ``rows`` (a RowLog) as it is measured."""
    stop, active, counts = threading.Event(), threading.Event(), [0, 0]
    viewers = [
        _viewer(env, run_id, tmp / f"toggle-{i}.rrd", 7 * 86400.0, args.image_hz, args.priority) for i in range(2)
    ]
    procs = [v for v, _ in viewers]
    try:
        for _, attached in viewers:
            if not attached.wait(ATTACH_TIMEOUT_S):
                raise RuntimeError("a viewer did not attach")
        _pollers(run_id, 2, stop, counts, active)
        following = True

        def window(r: int, case: str) -> None:
            nonlocal following
            want = case in ("viewers", "viewers+clients")
            if want != following:
                for v in procs:
                    v.send_signal(signal.SIGUSR2 if want else signal.SIGUSR1)
                following = want
            (active.set if case in ("viewers+clients", "clients") else active.clear)()
            time.sleep(args.settle)
            rows.append(
                {
                    "repeat": r,
                    "case": case,
                    "attach_s": 0.0,
                    **_measure(iteration, tree, procs, counts, probe, args.window),
                }
            )
            if (len(rows) - 1) % 20 == 0:
                row = rows[-1]
                print(
                    f"[{r + 1}/{args.repeats}] {case:16s} {row['rate_hz']:7.1f} it/s   run CPU "
                    f"{row['run_cpu_ms_per_it']:.3f} ms/it   viewers "
                    f"{' '.join(f'{p:4.1f}%' for p in row['viewer_cpu_pct'])}   polls {row['polls_per_s']:.1f}/s",
                    flush=True,
                )

        _alternate(cases, args.repeats, window)
    finally:
        stop.set()
        _stop_all(procs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--window", type=float, default=6.0, help="seconds measured per phase")
    ap.add_argument("--settle", type=float, default=3.0, help="seconds between attaching and measuring")
    ap.add_argument("--repeats", type=int, default=8)
    ap.add_argument("--image-hz", type=float, default=10.0)
    ap.add_argument("--priority", default="idle", help="viewer scheduling (aosim view --priority)")
    ap.add_argument(
        "--per-service",
        action="store_true",
        help="run the manifest's placement (one process per service) instead of one process",
    )
    ap.add_argument(
        "--clients", action="store_true", help="add a 'clients' case: the two 10 Hz status pollers without viewers"
    )
    ap.add_argument(
        "--null",
        action="store_true",
        help="add a 'null' case: two Zenoh peers that receive what a viewer follows and discard it",
    )
    ap.add_argument(
        "--compare-priority",
        default="",
        help="comma-separated priorities, each an extra 'viewers@P' case (e.g. low,normal)",
    )
    ap.add_argument(
        "--cases",
        default=",".join(BASE_CASES),
        help=f"comma-separated base cases, each measured between two bare phases: {', '.join(BASE_CASES)}, clients (default {','.join(BASE_CASES)})",
    )
    ap.add_argument(
        "--host-probe",
        action="store_true",
        help="also time a small fixed kernel throughout (~0.5 %% of a core) and print host-speed-adjusted "
        "figures beside the raw ones (can be biased low; for hosts whose speed drifts)",
    )
    ap.add_argument(
        "--toggle",
        action="store_true",
        help="fast alternation: two viewers started once, paused and resumed, clients switched on "
        "and off (cases viewers, viewers+clients, clients; use a short --settle/--window, e.g. 1 and 1)",
    )
    ap.add_argument(
        "--view-interval",
        type=float,
        default=None,
        help="bus.view_interval_s of the run (default: the manifest's, 0.5 s)",
    )
    ap.add_argument(
        "--rows",
        default=None,
        metavar="PATH",
        help="append each phase's row to PATH as a JSON line as it is measured (kept if the sitting stops early)",
    )
    ap.add_argument(
        "--summarise",
        nargs="+",
        default=None,
        metavar="PATH",
        help="print the summary of the rows saved (by --rows) in PATH, pooled over several files "
        "of the same configuration, and exit; measures nothing",
    )
    args = ap.parse_args()
    if args.summarise:
        saved = [{**row, "sitting": i} for i, path in enumerate(args.summarise) for row in saved_rows(path)]
        found = tuple(dict.fromkeys(row["case"] for row in saved if row["case"] != "none"))
        print(f"{len(saved)} phases saved in {', '.join(args.summarise)} (each paired within its own file):")
        summarise(saved, found)
        return 0
    base = tuple(c for c in args.cases.split(",") if c)
    unknown = [c for c in base if c not in (*BASE_CASES, "clients")]
    if unknown:
        ap.error(f"--cases: unknown case(s) {', '.join(unknown)}; expected some of {', '.join(BASE_CASES)}, clients")
    cases = tuple(
        dict.fromkeys(
            base
            + (("clients",) if args.clients else ())
            + (("null",) if args.null else ())
            + tuple(f"viewers@{p}" for p in args.compare_priority.split(",") if p)
        )
    )

    if args.toggle and [c for c in cases if c not in TOGGLE_CASES]:
        ap.error(f"--toggle measures only {', '.join(TOGGLE_CASES)} (no --null, no --compare-priority)")
    extra = [
        *([] if args.per_service else ["--single-process"]),
        *(["--set", f"bus.view_interval_s={args.view_interval}"] if args.view_interval else []),
    ]
    rows = RowLog(args.rows)
    with live_scao_run("aosim-viewer-bench-", extra) as (run, run_id, env, tmp, iteration):
        tree = _process_tree(run.pid)
        probe = HostProbe(env) if args.host_probe else None
        if args.toggle:
            try:
                toggle_sitting(args, cases, run_id, env, tmp, iteration, tree, probe, rows)
            except BaseException:
                if probe:
                    probe.close()
                raise

        def phase(r: int, case: str) -> None:
            viewers, stop, counts = [], threading.Event(), [0, 0]
            lifetime = args.settle + args.window + ATTACH_TIMEOUT_S  # stopped by SIGINT well before
            if case == "null":
                viewers = [_null_subscriber(env, run_id, lifetime) for _ in range(2)]
            elif case not in ("none", "clients"):
                priority = case.partition("@")[2] or args.priority
                viewers = [
                    _viewer(env, run_id, tmp / f"{r}-{case}-{i}.rrd", lifetime, args.image_hz, priority)
                    for i in range(2)
                ]
            if case in ("viewers+clients", "clients"):
                _pollers(run_id, 2, stop, counts)
            t_attach = time.monotonic()
            for _, attached in viewers:
                attached.wait(ATTACH_TIMEOUT_S)
            attach_s = time.monotonic() - t_attach
            time.sleep(args.settle)
            procs = [v for v, _ in viewers]
            row = {
                "repeat": r,
                "case": case,
                "attach_s": attach_s,
                **_measure(iteration, tree, procs, counts, probe, args.window),
            }
            stop.set()
            _stop_all(procs)
            rows.append(row)
            print(
                f"[{r + 1}/{args.repeats}] {case:16s} {row['rate_hz']:7.1f} it/s   run CPU "
                f"{row['run_cpu_ms_per_it']:.3f} ms/it   viewers "
                f"{' '.join(f'{p:4.1f}%' for p in row['viewer_cpu_pct']) or '-'}   "
                f"polls {row['polls_per_s']:.1f}/s   attached after {attach_s:.1f} s"
                + (f"   probe {row['probe_ms']:.3f} ms" if row["probe_ms"] else ""),
                flush=True,
            )
            time.sleep(1.0)

        try:
            if not args.toggle:
                _alternate(cases, args.repeats, phase)
        finally:
            if probe:
                probe.close()

    print(
        f"\nscao-8m {'one process per service' if args.per_service else 'one process'}, {os.cpu_count()} CPUs, "
        f"image_hz {args.image_hz}, viewer priority {args.priority}, view_interval_s {args.view_interval or 'default'}, "
        f"{args.repeats} repeats of {args.window:g} s phases in one run{' (toggled viewers)' if args.toggle else ''} "
        f"(run CPU: all its processes):"
    )
    summarise(rows, cases)
    print(json.dumps({"rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
