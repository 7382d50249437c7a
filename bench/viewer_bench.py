"""Cost of live viewers on the simulation: iteration rate of scao-8m (single process) with no viewer,
with two Rerun viewers attached (saving .rrd files), and with two viewers plus two control clients
polling ``status()`` at 10 Hz (skipped if ``aosim.client`` cannot be imported).

    .venv/bin/python bench/viewer_bench.py [--window 10] [--repeats 2] [--image-hz 10]

Each case is its own run. The rate is the number of iterations done over ``window`` seconds once the
attachments have settled, read through a control-client probe (two queries per case, in every case);
without aosim.client it falls back to the summary's mean iteration time over the whole run. The summary's
median iteration time is printed too. Cases are interleaved and repeated: machines are noisy. On a
machine with few cores the viewers' own CPU competes with the run: the viewer CPU seconds are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _registered(env, run_id):
    try:
        return json.loads((Path(env["AOSIM_RUNTIME_DIR"]) / f"{run_id}.json").read_text())
    except (OSError, ValueError):
        return None


def _viewer(env, run_id, rrd, duration, image_hz):
    code = ("import sys; from aosim.viewer.rerun_bridge import run_viewer; "
            f"sys.exit(run_viewer({run_id!r}, 'save', target={str(rrd)!r}, duration_s={duration!r}, "
            f"image_hz={image_hz!r}))")
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def _pollers(run_id, env, n, stop, counts):
    def poll(i):
        os.environ["AOSIM_RUNTIME_DIR"] = env["AOSIM_RUNTIME_DIR"]
        from aosim.client import connect
        from aosim.errors import AosimError
        with connect(run_id) as sim:
            while not stop.is_set():
                t = time.monotonic()
                try:
                    sim.status()
                    counts[i] += 1
                except AosimError:      # the control plane comes up after the run's setup
                    pass
                stop.wait(max(0.0, 0.1 - (time.monotonic() - t)))
    threads = [threading.Thread(target=poll, args=(i,), daemon=True) for i in range(n)]
    for t in threads:
        t.start()
    return threads


def _progress_probe(env, run_id):
    """A function returning the run's current iteration (through the control client), or None."""
    try:
        os.environ["AOSIM_RUNTIME_DIR"] = env["AOSIM_RUNTIME_DIR"]
        from aosim.client import connect
        sim = connect(run_id)
    except Exception:
        return None, None
    return (lambda: max(s["iteration"] for s in sim.status())), sim


def one_case(case: str, window: float, image_hz: float, tmp: Path, settle: float = 4.0) -> dict:
    env = dict(os.environ)
    env["AOSIM_RUNTIME_DIR"] = str(tmp / "runs")
    env["AOSIM_CACHE"] = str(tmp / "cache")          # shared across cases: calibrate once
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    run_id = f"vbench-{case.replace('+', '-')}-{os.urandom(2).hex()}"
    out = tmp / run_id
    run = subprocess.Popen([sys.executable, "-m", "aosim.cli", "up", str(ROOT / "compose" / "scao-8m.toml"),
                            "--out", str(out), "--single-process", "--quiet", "--iterations", "1000000",
                            "--run-id", run_id], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    viewers, stop, counts, probe_sim = [], threading.Event(), [0, 0], None
    try:
        while _registered(env, run_id) is None:
            if run.poll() is not None:
                raise RuntimeError(f"run exited {run.returncode}")
            time.sleep(0.1)
        if case in ("viewers", "viewers+clients"):
            viewers = [_viewer(env, run_id, out.parent / f"{run_id}-{i}.rrd", settle + window + 5, image_hz)
                       for i in range(2)]
        if case == "viewers+clients":
            try:
                import aosim.client  # noqa: F401
                _pollers(run_id, env, 2, stop, counts)
            except ImportError as exc:
                print(f"  (no control client: {exc}; clients skipped)", file=sys.stderr)
        time.sleep(settle)
        probe, probe_sim = _progress_probe(env, run_id)
        rate = None
        if probe is not None:
            k0, t0 = probe(), time.monotonic()
            time.sleep(window)
            k1, t1 = probe(), time.monotonic()
            rate = (k1 - k0) / (t1 - t0)
        else:
            time.sleep(window)
    finally:
        stop.set()
        if probe_sim is not None:
            probe_sim.close()
        if run.poll() is None:
            run.send_signal(signal.SIGINT)
        try:
            run.wait(60)
        except subprocess.TimeoutExpired:
            run.kill()
            run.wait()
        errs = []
        for v in viewers:
            try:
                _, e = v.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                v.kill()
                _, e = v.communicate()
            errs.append(e)
    summary = json.loads((out / "summary.json").read_text())
    mean_ms = summary["timing"]["iteration_ms_mean"]
    median_ms = summary["timing"]["iteration_ms_median"]
    return {"case": case, "rate_hz": rate if rate is not None else 1e3 / mean_ms, "median_ms": median_ms,
            "mean_ms": mean_ms, "polls": sum(counts),
            "viewer_counts": [next((ln.split("(")[-1].rstrip(")") for ln in e.splitlines()
                                    if "viewer CPU" in ln), "?") for e in errs]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--window", type=float, default=10.0, help="seconds measured per case")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--image-hz", type=float, default=10.0)
    args = ap.parse_args()
    cases = ["none", "viewers"]
    try:
        import aosim.client  # noqa: F401
        cases.append("viewers+clients")
    except ImportError as exc:
        print(f"aosim.client not importable ({exc}): the control-client case is skipped", file=sys.stderr)
    results: dict[str, list[dict]] = {c: [] for c in cases}
    with tempfile.TemporaryDirectory(prefix="aosim-viewer-bench-") as d:
        tmp = Path(d)
        one_case("none", 1.0, args.image_hz, tmp, settle=1.0)      # warm-up: calibrates and caches
        for r in range(args.repeats):
            for c in cases:
                res = one_case(c, args.window, args.image_hz, tmp)
                results[c].append(res)
                print(f"[{r + 1}/{args.repeats}] {c:16s} {res['rate_hz']:7.1f} it/s  (run median "
                      f"{res['median_ms']:.3f} ms, mean {res['mean_ms']:.3f} ms; polls {res['polls']}) "
                      f"{' | '.join(res['viewer_counts'])}", flush=True)
    base = statistics.median(r["rate_hz"] for r in results["none"])
    base_med = statistics.median(r["median_ms"] for r in results["none"])
    print(f"\nscao-8m single process, {os.cpu_count()} CPUs, image_hz {args.image_hz}, window {args.window} s, "
          f"{args.repeats} repeats (medians):")
    for c in cases:
        rate = statistics.median(r["rate_hz"] for r in results[c])
        med = statistics.median(r["median_ms"] for r in results[c])
        print(f"  {c:16s} {rate:7.1f} it/s  slowdown {100 * (1 - rate / base):+5.1f} %   "
              f"(median iteration {med:.3f} ms, {100 * (med / base_med - 1):+5.1f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
