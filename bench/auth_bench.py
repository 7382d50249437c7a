"""The cost of the authenticated bus on scao-8m's ms per iteration (issue #17, Measure).

Zenoh user/password authentication is checked once per link, when it is opened; access control is
checked on every message a participant receives from a client session and on declarations (its
permission cache makes later messages on a key cheap), so a run pays for it mostly at start-up. This
measures it: scao-8m with ``bus.auth = true`` (the default) and ``bus.auth = false``, one process per
service (where every frame crosses the bus) and in one process, alternating the two in one sitting
(A B A B ...) so that the machine's load drifts over both alike; the interaction matrix is measured
once beforehand (warm cache). Prints every run and the median of each configuration.

``--micro``: the per-message cost instead, with less noise than a whole run on a loaded machine: a
ping-pong of puts between two participant sessions (one listening with the dictionary and access
control, the other connecting, as in a run), 2000 round trips per block, blocks alternating with and
without trust; 1 KiB and 64 KiB payloads.

Run: .venv/bin/python bench/auth_bench.py [--rounds 4] [--iterations 500] [--modes multi,single] [--micro]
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
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCAO = ROOT / "compose" / "scao-8m.toml"


def run(mode: str, auth: bool, iterations: int, cache: str, setting: str = "auth") -> dict:
    out = tempfile.mkdtemp(prefix="auth-bench-")
    cmd = [
        sys.executable,
        "-m",
        "aosim.cli",
        "up",
        str(SCAO),
        "--out",
        out,
        "--iterations",
        str(iterations),
        "--quiet",
        "--set",
        f"recon.cache_dir={cache}",
        "--set",
        f"bus.{setting}={'true' if auth else 'false'}",
    ]
    if mode == "single":
        cmd.append("--single-process")
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env={**os.environ})
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"scao-8m {mode} {setting}={auth} failed:\n{proc.stderr[-2000:]}")
    s = json.loads((Path(out) / "summary.json").read_text())
    return {
        "mode": mode,
        "auth": auth,
        "iteration_ms": s["timing"]["iteration_ms_median"],
        "wall_s": wall,
        "strehl": s["science"]["h"]["strehl"],
    }


def ping_pong_block(trust, n: int, size: int) -> float:
    """Median round trip (µs) of ``n`` put → echo → put between two fresh sessions."""
    import threading

    import zenoh

    sys.path.insert(0, str(ROOT))
    from aosim.transport.bus import free_ports, zenoh_config

    endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    a = zenoh.open(zenoh_config([endpoint], [], shm=False, trust=trust))
    b = zenoh.open(zenoh_config([], [endpoint], shm=False, trust=trust))
    back = threading.Event()
    pong, ping = a.declare_publisher("bench/pong"), b.declare_publisher("bench/ping")
    subs = [
        a.declare_subscriber("bench/ping", lambda s: pong.put(s.payload)),
        b.declare_subscriber("bench/pong", lambda s: back.set()),
    ]
    try:
        while not list(b.info.peers_zid()):
            time.sleep(0.01)
        payload, times = bytes(size), []
        for i in range(n + 50):  # the first 50: declarations still propagating
            back.clear()
            t0 = time.perf_counter()
            ping.put(payload)
            back.wait(10)
            if i >= 50:
                times.append((time.perf_counter() - t0) * 1e6)
        return statistics.median(times)
    finally:
        for x in subs + [pong, ping]:
            x.undeclare()
        a.close()
        b.close()


def micro(rounds: int) -> None:
    sys.path.insert(0, str(ROOT))
    from aosim.transport.trust import Credential, participant_trust, write_dictionary

    cred = Credential.new()
    users = Path(tempfile.mkdtemp(prefix="auth-bench-")) / "users"
    write_dictionary(users, cred)
    trust = participant_trust(cred, users)
    print("| payload | trust | blocks of 2000 round trips | round trip µs (median of blocks) | blocks |")
    print("|---|---|---|---|---|")
    for size in (1024, 65536):
        res = {True: [], False: []}
        for r in range(rounds):
            for auth in (True, False) if r % 2 == 0 else (False, True):
                res[auth].append(ping_pong_block(trust if auth else None, 2000, size))
        for auth in (False, True):
            print(
                f"| {size} B | {'user/password + access control' if auth else 'none'} | {rounds} | "
                f"{statistics.median(res[auth]):.1f} | {', '.join(f'{x:.0f}' for x in res[auth])} |"
            )


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--iterations", type=int, default=500)
    ap.add_argument("--modes", default="multi,single")
    ap.add_argument("--micro", action="store_true", help="per-message round trips instead of whole runs")
    ap.add_argument(
        "--setting",
        default="auth",
        choices=["auth", "isolate_participants"],
        help="the bus setting switched on and off (isolate_participants: bus.auth stays on)",
    )
    args = ap.parse_args()
    if args.micro:
        micro(max(args.rounds, 2))
        print(f"\nload average at the end: {os.getloadavg()}")
        return 0
    cache = tempfile.mkdtemp(prefix="auth-bench-imat-")
    run("single", True, 101, cache)  # measure the interaction matrix once
    results = []
    for r in range(args.rounds):
        for mode in args.modes.split(","):
            for auth in (True, False) if r % 2 == 0 else (False, True):
                res = run(mode, auth, args.iterations, cache, args.setting)
                results.append(res)
                print(
                    f"round {r} {mode:6s} {args.setting}={str(auth):5s} {res['iteration_ms']:.3f} ms/iteration "
                    f"(wall {res['wall_s']:.1f} s, Strehl {res['strehl']:.4f})",
                    flush=True,
                )
    print(f"\n| placement | bus.{args.setting} | runs | ms/iteration (median of runs) | min–max | wall s (median) |")
    print("|---|---|---|---|---|---|")
    for mode in args.modes.split(","):
        med = {}
        for auth in (False, True):
            ms = [x["iteration_ms"] for x in results if x["mode"] == mode and x["auth"] == auth]
            wall = [x["wall_s"] for x in results if x["mode"] == mode and x["auth"] == auth]
            med[auth] = statistics.median(ms)
            print(
                f"| {mode} | {str(auth).lower()} | {len(ms)} | {med[auth]:.3f} | {min(ms):.3f}–{max(ms):.3f} | "
                f"{statistics.median(wall):.1f} |"
            )
        print(
            f"| {mode} | cost | | {med[True] - med[False]:+.3f} ms ({(med[True] / med[False] - 1) * 100:+.1f} %) | | |"
        )
    print(f"\nload average at the end: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
