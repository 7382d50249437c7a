"""Where the start-up of the default placement goes (issue #19 item 4): a 1-iteration run of a
manifest with one process per service, timed phase by phase, beside the same run in one process.

For each worker process it prints when it was first seen in each start-up phase it reports in its
heartbeat (docs/startup.md): "no word yet" (Python starting, the bus opening), "loading the manifest
(importing service code)", "setting up SERVICE", "attaching to the bus", "ready"; then the launcher's
"all participants ready" and the first loop iteration. The workers' own import times come from
``PYTHONPROFILEIMPORTTIME`` (their stderr), summed by top-level package; a lone process importing the
same modules with no other worker of the run beside it gives the figure one process pays. The runtime is not
changed: the launcher's progress display is replaced by a recorder of what it is shown.

    .venv/bin/python bench/startup_bench.py                  # scao-8m, 1 iteration
    .venv/bin/python bench/startup_bench.py --manifest seeing-8m --repeats 3

Two source trees side by side (before/after a change), alternately, each run a fresh Python process
started the way `aosim up` starts (``import aosim.cli``, then the launcher): the time from spawning
that process to the first finished iteration, to every participant ready, and to the end, for the
default placement and for ``--single-process``; the load average before each run:

    .venv/bin/python bench/startup_bench.py --trees /tmp/before . --repeats 3
    .venv/bin/python bench/startup_bench.py --trees . --preload both --repeats 5   # zygote on/off
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PHASES = ["no word yet", "loading the manifest", "setting up", "attaching to the bus", "ready"]


def phase_of(text: str) -> str:
    for p in PHASES:
        if text.startswith(p) or (p == "setting up" and text.startswith("setup")):
            return p
    return text.split(" (")[0][:40]


def recorder(events: list, t0: float):
    from aosim.runtime import progress

    class Recorder(progress.Progress):
        def setup(self, waiting, ready, total):
            events.append((time.monotonic() - t0, "waiting", [(n, phase_of(p)) for n, p in waiting]))

        def setup_done(self, total):
            events.append((time.monotonic() - t0, "all ready", None))
            super().setup_done(total)

        def update(self, done):
            if done > 0 and not any(e[1] == "first iteration" for e in events):
                events.append((time.monotonic() - t0, "first iteration", done))

    return Recorder


def import_figures(text: str) -> dict[str, float]:
    """{top-level package: s} of the modules' own import times (``self``, so nothing counts twice),
    summed over every process whose import log is in ``text``; aosim's stages as ``aosim.services``."""
    out: dict[str, float] = collections.defaultdict(float)
    for line in text.splitlines():
        m = re.match(r"import time:\s+(\d+) \|\s+(\d+) \| *(\S+)", line)
        if m:
            parts = m.group(3).split(".")
            key = "aosim.services" if parts[:2] == ["aosim", "services"] else parts[0]
            out[key] += int(m.group(1)) / 1e6
    return dict(out)


def distributed(manifest: str, out: Path) -> tuple[float, list, dict, int]:
    from aosim.runtime import launcher

    events: list = []
    t0 = time.monotonic()
    launcher.Progress = recorder(events, t0)
    log = out / "workers.stderr"
    saved = os.dup(2)
    os.environ["PYTHONPROFILEIMPORTTIME"] = "1"
    try:
        with open(log, "w") as f:
            os.dup2(f.fileno(), 2)
            result = launcher.launch(
                manifest,
                out / "run",
                iterations=1,
                progress=True,
                allow_implausible=True,
                log=lambda msg: print(msg, file=sys.stdout),
            )
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.environ.pop("PYTHONPROFILEIMPORTTIME", None)
    wall = time.monotonic() - t0
    assert result.status == "completed", result.error
    return wall, events, import_figures(log.read_text()), len(result.summary["services"])


def phase_table(events: list) -> dict[str, dict[str, float]]:
    """{participant: {phase: first time seen}} and when it left the waiting list (ready)."""
    seen: dict[str, dict[str, float]] = collections.defaultdict(dict)
    last_waiting: set[str] = set()
    for t, kind, data in events:
        if kind != "waiting":
            continue
        names = set()
        for name, phase in data:
            names.add(name)
            seen[name].setdefault(phase, t)
        for gone in last_waiting - names:
            seen[gone].setdefault("ready", t)
        last_waiting = names
    end = next((t for t, kind, _ in events if kind == "all ready"), None)
    for name in last_waiting:
        if end is not None:
            seen[name].setdefault("ready", end)
    return seen


def lone_imports(manifest: str) -> tuple[float, dict]:
    code = (
        "import time; t = time.perf_counter(); import aosim.runtime.worker, aosim.control.queryables, "
        "aosim.runtime.scheduler; from aosim.compose.manifest import load_manifest, validate_manifest; "
        f"t1 = time.perf_counter(); m = load_manifest({manifest!r}); t2 = time.perf_counter(); "
        "validate_manifest({**m.raw, 'services': [{k: v for k, v in s.items() if k != '_cls'} "
        "for s in m.raw['services']]}, 'again'); t3 = time.perf_counter(); "
        "print(t1 - t, t2 - t1, t3 - t2)"
    )
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", code], capture_output=True, text=True, cwd=ROOT, env=env, check=True
    )
    runtime_s, load_s, again_s = map(float, proc.stdout.strip().splitlines()[-1].split())
    return (runtime_s, load_s, again_s), import_figures(proc.stderr)


def single(manifest: str, out: Path) -> float:
    t = time.monotonic()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "aosim.cli",
            "up",
            manifest,
            "--single-process",
            "--quiet",
            "--iterations",
            "1",
            "--allow-implausible",
            "--out",
            str(out),
        ],
        check=True,
        capture_output=True,
        cwd=ROOT,
    )
    return time.monotonic() - t


def child(manifest: str, mode: str, out: Path, t_spawn: float) -> None:
    """One run in this (fresh) process, as `aosim up` would run it; prints one JSON line of times
    (s since ``t_spawn``, the parent's wall clock when it spawned this process)."""
    import json

    t_python = time.time() - t_spawn
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # as aosim.cli.main does before numpy loads (workers inherit it)
    import aosim.cli  # noqa: F401 - what `aosim up` imports before it launches
    from aosim.runtime import launcher

    events: list = []
    t0 = time.monotonic()
    launcher.Progress = recorder(events, t0)
    result = launcher.launch(
        manifest,
        out,
        iterations=1,
        progress=True,
        single_process=mode == "single",
        allow_implausible=True,  # 1 iteration: no frame reaches the long exposure
        log=lambda msg: print(msg, file=sys.stderr),
    )
    assert result.status == "completed", result.error
    offset = time.time() - time.monotonic() - t_spawn  # monotonic -> seconds since spawn
    first = {kind: t + t0 + offset for t, kind, _ in events if kind in ("first iteration", "all ready")}
    print(
        json.dumps(
            {
                "python_s": t_python,
                "first_s": first.get("first iteration"),
                "ready_s": first.get("all ready"),
                "end_s": time.time() - t_spawn,
            }
        )
    )


def compare_trees(trees: list[Path], manifest: str, repeats: int, preload: str = "tree") -> None:
    """Each tree's start-up, alternately (A B A B ...), each placement in a fresh process.
    ``preload``: ``tree`` (as the tree does by default), ``on``, ``off`` or ``both`` (the default
    placement twice per tree, ``AOSIM_PRELOAD=1`` then ``0``: the local workers forked from a zygote
    or each started by ``Popen``; aosim/runtime/zygote.py)."""
    import json
    import statistics

    rows: dict = collections.defaultdict(list)
    settings = {"tree": [None], "on": ["1"], "off": ["0"], "both": ["1", "0"]}[preload]
    runs = [
        (mode, tree, pre)
        for mode in ("multi", "single")
        for tree in trees
        for pre in (settings if mode == "multi" else [settings[0]])
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            for n_run, (mode, tree, pre) in enumerate(runs):
                load = os.getloadavg()[0]
                env = {**os.environ, "PYTHONPATH": str(tree.resolve())}
                if pre is not None:
                    env["AOSIM_PRELOAD"] = pre
                label = str(tree)[-30:] + (
                    "" if pre is None or mode == "single" else f" preload {'on' if pre == '1' else 'off'}"
                )
                t = time.time()
                proc = subprocess.run(
                    [
                        sys.executable,
                        __file__,
                        "--child",
                        mode,
                        "--manifest",
                        manifest,
                        "--out",
                        f"{tmp}/{r}-{n_run}",
                        "--t-spawn",
                        repr(t),
                    ],
                    env=env,
                    cwd=tmp,
                    capture_output=True,
                    text=True,
                )
                if proc.returncode:
                    sys.exit(f"{tree} {mode}: failed\n{proc.stderr[-3000:]}")
                got = json.loads(proc.stdout.strip().splitlines()[-1])
                got["load"] = load
                rows[(label, mode)].append(got)
                print(
                    f"repeat {r + 1} {mode:<6} {label:>42}: first iteration {got['first_s']:5.2f} s, "
                    f"all ready {got['ready_s'] or 0:5.2f} s, end {got['end_s']:5.2f} s "
                    f"(Python up {got['python_s']:.2f} s; load {load:.1f})",
                    flush=True,
                )
    print("\nfirst iteration, s since `aosim up` was spawned: median [min-max] (load averages)")
    for (tree, mode), got in rows.items():
        firsts = [g["first_s"] for g in got]
        print(
            f"  {mode:<6} {tree:>42}: {statistics.median(firsts):5.2f} [{min(firsts):.2f}-{max(firsts):.2f}]"
            f"  (load {min(g['load'] for g in got):.1f}-{max(g['load'] for g in got):.1f})"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--manifest", default="scao-8m")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--trees", nargs="+", type=Path, help="source trees to compare (PYTHONPATH of each run)")
    ap.add_argument(
        "--preload",
        choices=["tree", "on", "off", "both"],
        default="tree",
        help="with --trees: the default placement with its local workers forked from a zygote "
        "(on), each started by Popen (off), both alternately, or as the tree does (tree)",
    )
    ap.add_argument("--child", choices=["multi", "single"], help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--t-spawn", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.manifest, args.child, args.out, args.t_spawn)
    if args.trees:
        return compare_trees(args.trees, args.manifest, args.repeats, args.preload)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    (runtime_s, load_s, again_s), lone = lone_imports(args.manifest)
    top = sorted(lone.items(), key=lambda kv: -kv[1])[:8]
    print(
        f"one process alone: runtime imports {runtime_s:.2f} s, load_manifest (service imports + "
        f"validation + specs) {load_s:.2f} s, the same validation again (imports done) {again_s:.2f} s; "
        "imports by top-level package (s): " + ", ".join(f"{k} {v:.2f}" for k, v in top)
    )
    for r in range(args.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            one = single(args.manifest, tmp / "single")
            wall, events, imports, n = distributed(args.manifest, tmp)
        print(
            f"\nrepeat {r + 1}: one process per service: {wall:.1f} s wall for 1 iteration; "
            f"--single-process: {one:.1f} s"
        )
        for t, kind, data in events:
            if kind != "waiting":
                print(f"  {t:6.1f} s  {kind}")
        table = phase_table(events)
        print(f"  {'participant':<14}" + "".join(f"{p[:18]:>20}" for p in PHASES))
        for name, phases in table.items():
            print(f"  {name:<14}" + "".join(f"{phases[p]:>19.1f}s" if p in phases else f"{'-':>20}" for p in PHASES))
        workers = max(1, n)
        top = sorted(imports.items(), key=lambda kv: -kv[1])[:8]
        print(
            f"  workers' imports, summed over {workers} processes (s): "
            + ", ".join(f"{k} {v:.2f}" for k, v in top)
            + f"; total {sum(imports.values()):.1f} s of import time"
        )


if __name__ == "__main__":
    main()
