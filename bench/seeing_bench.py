"""End-to-end benchmark of compose/seeing-8m.toml: single process vs one process per service.

Each placement runs in a fresh child Python process (so peak RSS is per placement) that calls
``aosim.runtime.launcher.launch(manifest, out_dir, iterations=N, single_process=..., progress=False,
run_id=...)``. Reported per placement:

  * ms per iteration (``summary["timing"]["iteration_ms_median"]`` and mean),
  * ms per stage step (``summary["timing"]["stages"][svc]["step_ms_median"]``),
  * wall time of ``launch()`` and the set-up + tear-down overhead, ``wall_s - N × iteration_ms_mean``
    (everything that is not the loop: imports in workers, stage set-up such as the atmosphere's screen
    initialisation, bus start, barrier, finish/FITS writing, process exit),
  * peak RSS: the launching process (``ru_maxrss``; in single-process mode it runs every stage) and,
    one-process-per-service, each worker's ``VmHWM`` from /proc, sampled every 0.1 s while it runs
    (its last value before exit), plus ``RUSAGE_CHILDREN`` (the largest reaped child).

  .venv/bin/python bench/seeing_bench.py                  # 200 iterations, both placements
  .venv/bin/python bench/seeing_bench.py --quick          # 20 iterations
  .venv/bin/python bench/seeing_bench.py --iterations 200 --modes multi --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = ROOT / "compose" / "seeing-8m.toml"


def _children_hwm(stop: threading.Event, found: dict) -> None:
    """Sample VmHWM (peak RSS) of this process's direct children until ``stop``."""
    me = str(os.getpid())
    while not stop.is_set():
        for pid in os.listdir("/proc"):
            if not pid.isdigit():
                continue
            try:
                with open(f"/proc/{pid}/status") as f:
                    st = f.read()
            except OSError:
                continue
            fields = dict(line.split(":", 1) for line in st.splitlines() if ":" in line)
            if fields.get("PPid", "").strip() != me or "VmHWM" not in fields:
                continue
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    cmd = f.read().split(b"\0")
                cfg = json.loads(cmd[3]) if len(cmd) > 3 and b"aosim.runtime.worker" in cmd[2] else {}
                name = cfg.get("process", pid)
            except (OSError, ValueError, IndexError):
                name = pid
            hwm_mib = int(fields["VmHWM"].split()[0]) / 1024
            found[name] = max(found.get(name, 0.0), hwm_mib)
        stop.wait(0.1)


def child(mode: str, iterations: int, out_dir: str) -> None:
    """Run one placement in this process and print one JSON line with the results."""
    from aosim.runtime.launcher import launch

    stop = threading.Event()
    workers: dict = {}
    mon = threading.Thread(target=_children_hwm, args=(stop, workers), daemon=True)
    mon.start()
    t0 = time.perf_counter()
    try:
        res = launch(
            MANIFEST,
            out_dir,
            iterations=iterations,
            single_process=(mode == "single"),
            progress=False,
            run_id=f"seeingbench{os.getpid()}",
        )
    finally:
        stop.set()
        mon.join()
    wall = time.perf_counter() - t0
    out = {
        "mode": mode,
        "status": res.status,
        "error": res.error,
        "iterations": iterations,
        "launch_wall_s": wall,
        "summary_wall_s": res.summary["run"]["wall_s"],
        "timing": res.summary["timing"],
        "placement": res.summary["run"]["placement"],
        "launcher_maxrss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "children_maxrss_mib": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
        "workers_hwm_mib": workers,
        "science": {k: v for k, v in (res.summary.get("science") or {}).items() if not isinstance(v, list)},
    }
    print("RESULT " + json.dumps(out), flush=True)


def child_setup(out_dir: str) -> None:
    """Time each service's stage set-up alone (what a worker does before the start barrier)."""
    from aosim.compose.manifest import load_manifest
    from aosim.runtime.scheduler import ProcessRunner

    t = time.perf_counter()
    m = load_manifest(MANIFEST, [])
    load_s = time.perf_counter() - t
    out = {"mode": "setup", "status": "completed", "manifest_load_s": load_s, "setup_s": {}}
    for svc in m.services:
        runner = ProcessRunner(m, [svc.name], f"seeingsetup{os.getpid()}", Path(out_dir), log=lambda *_: None)
        t = time.perf_counter()
        runner.setup()
        out["setup_s"][svc.name] = time.perf_counter() - t
        runner.close()
    out["maxrss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print("RESULT " + json.dumps(out), flush=True)


def run_mode(mode: str, iterations: int, timeout: float, keep: str | None) -> dict:
    out_dir = keep or tempfile.mkdtemp(prefix=f"seeing-bench-{mode}-")
    env = dict(os.environ)
    t = time.perf_counter()
    p = subprocess.run(
        [sys.executable, __file__, "--child", mode, "--iterations", str(iterations), "--out", out_dir],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=ROOT,
    )
    elapsed = time.perf_counter() - t
    for line in p.stdout.splitlines():
        if line.startswith("RESULT "):
            r = json.loads(line[7:])
            r["process_wall_s"] = elapsed
            r["out_dir"] = out_dir
            return r
    return {
        "mode": mode,
        "status": "failed",
        "error": f"rc {p.returncode}: {p.stderr[-2000:]}",
        "process_wall_s": elapsed,
    }


def report(results: list[dict]) -> str:
    lines = []
    stages = []
    for r in results:
        for s in (r.get("timing") or {}).get("stages", {}):
            if s not in stages:
                stages.append(s)
    hdr = ["placement", "status", "iterations", "ms/iteration median", "ms/iteration mean"]
    hdr += [f"{s} step ms median" for s in stages]
    hdr += ["launch() wall s", "set-up + tear-down s", "child process wall s", "peak RSS MiB"]
    lines.append("| " + " | ".join(hdr) + " |")
    lines.append("|" + "---|" * len(hdr))
    for r in results:
        if r.get("status") != "completed":
            lines.append(f"| {r['mode']} | {r.get('status')} | {str(r.get('error'))[:300]!r} |")
            continue
        tm = r["timing"]
        n = r["iterations"]
        overhead = r["summary_wall_s"] - n * (tm["iteration_ms_mean"] or 0) / 1e3
        if r["mode"] == "single":
            rss = f"{r['launcher_maxrss_mib']:.0f} (one process)"
        else:
            w = r["workers_hwm_mib"]
            rss = ", ".join(f"{k} {v:.0f}" for k, v in sorted(w.items())) + f"; launcher {r['launcher_maxrss_mib']:.0f}"
            rss += f"; total {sum(w.values()) + r['launcher_maxrss_mib']:.0f}"
        row = [r["mode"], r["status"], str(n), f"{tm['iteration_ms_median']:.2f}", f"{tm['iteration_ms_mean']:.2f}"]
        for s in stages:
            st = tm["stages"].get(s) or {}
            row.append(f"{st['step_ms_median']:.2f}" if st.get("step_ms_median") is not None else "-")
        row += [f"{r['launch_wall_s']:.2f}", f"{overhead:.2f}", f"{r['process_wall_s']:.2f}", rss]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iterations", type=int, default=None, help="default 200 (20 with --quick)")
    ap.add_argument("--repeat", type=int, default=1, help="run each placement this many times")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--modes", default="single,multi", help="comma-separated: single, multi")
    ap.add_argument("--timeout", type=float, default=900.0, help="per placement, s")
    ap.add_argument("--json", help="also write the raw results here")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    n = args.iterations or (20 if args.quick else 200)
    if args.child == "setup":
        child_setup(args.out)
        return 0
    if args.child:
        child(args.child, n, args.out)
        return 0
    results = []
    load0 = os.getloadavg()
    modes = [m.strip() for m in args.modes.split(",")]
    for mode in modes:
        if mode not in ("single", "multi"):
            ap.error(f"unknown mode {mode!r}")
    for rep in range(args.repeat):
        for mode in modes:
            print(f"  running {mode} ({n} iterations)...", file=sys.stderr, flush=True)
            r = run_mode(mode, n, args.timeout, None)
            print(f"  {mode}: {r.get('status')} in {r['process_wall_s']:.1f} s", file=sys.stderr, flush=True)
            results.append(r)
    setup = run_mode("setup", n, args.timeout, None)
    print(
        f"\nseeing_bench: {MANIFEST.relative_to(ROOT)}, {n} iterations, nproc {os.cpu_count()}, "
        f"MALLOC_ARENA_MAX={os.environ.get('MALLOC_ARENA_MAX', 'unset')} (workers: launcher default 2), "
        f"load average before {load0[0]:.2f} / after {os.getloadavg()[0]:.2f}\n"
    )
    print(report(results))
    if setup.get("status") == "completed":
        print(
            "\nstage set-up alone (ProcessRunner.setup of one service, fresh process): "
            + ", ".join(f"{k} {v:.3f} s" for k, v in setup["setup_s"].items())
            + f"; manifest load {setup['manifest_load_s']:.3f} s"
        )
    else:
        print(f"\nstage set-up measurement failed: {setup.get('error')}")
    for r in results:
        if r.get("status") == "completed":
            sci = {k: round(v.get("strehl", float("nan")), 4) for k, v in r["science"].items() if isinstance(v, dict)}
            print(f"{r['mode']}: placement {r['placement']!r}; long-exposure Strehl {sci}")
    results.append(setup)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0 if all(r.get("status") == "completed" for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
