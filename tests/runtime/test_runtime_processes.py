"""The runtime across real processes on a real Zenoh bus: placement, failures, Ctrl-C, bad frames."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time

import msgpack
import numpy as np

from aosim.transport import frames
from aosim.transport.bus import free_ports, zenoh_config
from tests.helpers import (
    HANG_GUARD_S,
    MANIFESTS,
    connect_when_up,
    kill_process,
    log_tail,
    run_cli,
    start_up,
    wait_iterations,
)

LOOP = MANIFESTS / "loop.toml"
GUARD_S = HANG_GUARD_S  # hang guards only: every wait here ends on something observed


def sinks(out_dir):
    return json.loads((out_dir / "summary.json").read_text())["sinks"]


def rid(name: str) -> str:
    """A run id of this test session: suites running side by side (CI shares its machine) must not
    see or kill each other's workers."""
    return f"{name}-{os.getpid()}"


def worker_pids(run_id: str) -> list[int]:
    """Worker processes of a run still alive (orphans if the launcher has returned)."""
    out = subprocess.run(["pgrep", "-f", f'aosim.runtime.worker.*"run_id": "{run_id}"'], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def test_results_do_not_depend_on_placement(tmp_path):
    """(a) one process, (b) one process per service, (c) two groups: identical frames reach the sinks."""
    a = run_cli("up", LOOP, "--out", tmp_path / "a", "--single-process", "--quiet", check=True)
    b = run_cli("up", LOOP, "--out", tmp_path / "b", "--quiet", "--run-id", rid("rt-b"), check=True)
    c = run_cli(
        "up",
        LOOP,
        "--out",
        tmp_path / "c",
        "--quiet",
        "--run-id",
        rid("rt-c"),
        "--set",
        "src.process=g1",
        "--set",
        "mix.process=g1",
        "--set",
        "sink.process=g2",
        "--set",
        "big.process=g2",
        "--set",
        "bigsink.process=g1",
        check=True,
    )
    ref = sinks(tmp_path / "a")
    assert ref["sink"]["count"] == 50 and ref["bigsink"]["count"] == 50
    assert sinks(tmp_path / "b") == ref
    assert sinks(tmp_path / "c") == ref
    for proc in (a, b, c):
        assert "completed after 50 iterations" in proc.stdout
    # the launcher removes the zero-copy segments of its run
    assert not [n for n in os.listdir("/dev/shm") if n.startswith((f"aosim-{rid('rt-b')}-", f"aosim-{rid('rt-c')}-"))]


def test_failing_service_stops_the_run_and_names_itself(tmp_path):
    # 100000 iterations (~17 min of mix's sleeps alone): the run ending at all shows the failure
    # stopped it, without a bound in seconds that a loaded machine could exceed
    proc = run_cli(
        "up",
        LOOP,
        "--out",
        tmp_path,
        "--quiet",
        "--run-id",
        rid("rt-fail"),
        "--set",
        "run.iterations=100000",
        "--set",
        "src.fail_at=10",
        "--set",
        "mix.sleep_s=0.01",
        timeout=HANG_GUARD_S,
    )
    assert proc.returncode == 1, proc.stderr
    assert "service src failed at iteration 10" in proc.stderr and "deliberate failure" in proc.stderr
    assert worker_pids(rid("rt-fail")) == []
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["run"]["status"] == "failed" and "src" in summary["run"]["error"]


def test_killed_worker_is_reported(tmp_path):
    launcher = start_up(
        LOOP,
        tmp_path,
        "--quiet",
        "--run-id",
        rid("rt-kill"),
        "--set",
        "run.iterations=100000",
        "--set",
        "mix.sleep_s=0.01",
    )
    try:
        # on observed progress: kill mix once every process has finished iterations
        wait_iterations(rid("rt-kill"), launcher, 5, 2, timeout_s=HANG_GUARD_S)
        out = subprocess.run(
            ["pgrep", "-f", f'aosim.runtime.worker.*"process": "mix".*"run_id": "{rid("rt-kill")}"'],
            capture_output=True,
            text=True,
        ).stdout.split()
        victim = int(out[0]) if out else None
        assert victim, "mix worker not found"
        os.kill(victim, signal.SIGKILL)
        stdout, stderr = launcher.communicate(timeout=GUARD_S)
    finally:
        kill_process(launcher)
    assert launcher.returncode == 1
    assert "mix" in stderr and ("signal 9" in stderr or "vanished" in stderr), stderr
    assert worker_pids(rid("rt-kill")) == []


def test_ctrl_c_leaves_valid_outputs(tmp_path):
    launcher = start_up(
        LOOP,
        tmp_path,
        "--quiet",
        "--run-id",
        rid("rt-int"),
        "--set",
        "run.iterations=100000",
        "--set",
        "mix.sleep_s=0.005",
    )
    try:
        # on observed progress (a loaded machine may take longer than any fixed wait to start):
        # Ctrl-C once every process has finished an iteration
        wait_iterations(rid("rt-int"), launcher, 5, 2, timeout_s=HANG_GUARD_S)
        launcher.send_signal(signal.SIGINT)
        stdout, stderr = launcher.communicate(timeout=GUARD_S)
    finally:
        kill_process(launcher)
    assert launcher.returncode == 130, stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["run"]["status"] == "stopped"
    assert 0 < summary["run"]["iterations_done"] < 100000
    for name in ("sink", "bigsink"):
        part = json.loads((tmp_path / f"sink_{name}.json").read_text())
        assert part["count"] > 0 and part["in_order"]
    assert worker_pids(rid("rt-int")) == []


def _insider_credential(tmp_path):
    """A credential file for the run (``aosim up --credential``) that the injector also holds: the bus
    admits no one without it (docs/security.md), so these tests inject as a participant gone wrong."""
    from aosim.transport.trust import Credential, save_credential

    path = tmp_path / "credential.json"
    save_credential(path, Credential.new())
    return path


def _inject(run_id, ports, stop, payloads, credential):
    """Join the run's bus as a participant (it holds the run's participant password) and publish
    ``payloads`` on src.out until ``stop``."""
    import zenoh

    from aosim.transport.trust import PARTICIPANT_USER, Trust, load_credential

    trust = Trust(PARTICIPANT_USER, load_credential(credential).participant_password)
    session = zenoh.open(zenoh_config([], [f"tcp/127.0.0.1:{p}" for p in ports], shm=False, trust=trust))
    try:
        pub = session.declare_publisher(f"aosim/{run_id}/data/src/out")
        lane_pub = session.declare_publisher(f"aosim/{run_id}/lane/big/out")
        while not stop.is_set():
            for kind, data in payloads:
                (lane_pub if kind == "lane" else pub).put(data)
            time.sleep(0.05)
    finally:
        session.close()


def test_malformed_frames_are_rejected_and_counted(tmp_path):
    """Junk on a data key and on a lane key is rejected and counted by every reader, and the run goes
    on unharmed: the same sinks as a clean run of as many iterations.

    On observed progress only (a loaded machine may take any time to start the run, to connect the
    injector or to deliver its junk): the run is held while the junk arrives, until the log shows both
    kinds rejected, then runs 100 iterations more and is stopped."""
    base = free_ports(1)[0] + 1000
    ports = list(range(base, base + 6))
    run_id = rid("rt-junk")
    junk_header = frames.make_header(run_id, "src", "out", 0, 0.0, np.zeros(4, np.float32))
    bad_lane = frames.make_header(
        run_id,
        "big",
        "out",
        0,
        0.0,
        (np.dtype("float32"), (262144,)),
        lane={"segment": "aosim-other", "slot": 0, "seq": 2, "offset": 64, "nbytes": 262144 * 4},
    )
    payloads = [
        ("data", b"garbage"),
        ("data", frames.encode_frame(junk_header, np.zeros(4, np.float32))[:-3]),
        ("data", msgpack.packb({"iteration": 1})),
        ("lane", frames.encode_frame(bad_lane, None)),
    ]
    stop = threading.Event()
    cred = _insider_credential(tmp_path)
    injector = threading.Thread(target=_inject, args=(run_id, ports, stop, payloads, cred), daemon=True)
    launcher = start_up(
        LOOP,
        tmp_path / "out",
        "--quiet",
        "--run-id",
        run_id,
        "--credential",
        cred,
        "--set",
        f"bus.port_base={base}",
        "--set",
        "mix.sleep_s=0.02",
        "--set",
        "big.sleep_s=0.02",
        "--set",
        "run.iterations=100000",
        log=tmp_path / "up.log",
    )
    try:
        with connect_when_up(run_id, launcher, 5) as sim:
            sim.pause()
            sim.wait_held(HANG_GUARD_S)
            injector.start()
            deadline = time.monotonic() + HANG_GUARD_S
            while not all(f"[{p}] rejected frame" in log_tail(launcher, 10**6) for p in ("mix", "bigsink")):
                assert launcher.poll() is None and time.monotonic() < deadline, log_tail(launcher)
                time.sleep(0.2)
            stop.set()
            injector.join(HANG_GUARD_S)
            end = sim.step(100)  # the readers go on: 100 iterations more, then held again
            sim.wait_held(HANG_GUARD_S, at=end)
            sim.stop()
        launcher.wait(HANG_GUARD_S)
    finally:
        stop.set()
        kill_process(launcher)
    assert launcher.returncode == 130, log_tail(launcher)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["run"]["iterations_done"] == end
    assert summary["services"]["mix"].get("rejected_frames", 0) > 0, log_tail(launcher)
    assert summary["services"]["bigsink"].get("rejected_frames", 0) > 0, log_tail(launcher)
    clean = run_cli(
        "up",
        LOOP,
        "--out",
        tmp_path / "clean",
        "--single-process",
        "--quiet",
        "--set",
        f"run.iterations={end}",
        check=True,
    )
    assert clean.returncode == 0
    assert summary["sinks"] == sinks(tmp_path / "clean")


def test_a_lost_or_repeated_frame_is_a_loud_error(tmp_path):
    base = free_ports(1)[0] + 1100
    ports = list(range(base, base + 6))
    arr = np.zeros(4, np.float32)
    replay = frames.encode_frame(frames.make_header(rid("rt-seq"), "src", "out", 3, 0.003, arr), arr)
    stop = threading.Event()
    cred = _insider_credential(tmp_path)
    injector = threading.Thread(
        target=_inject, args=(rid("rt-seq"), ports, stop, [("data", replay)], cred), daemon=True
    )
    injector.start()
    try:
        proc = run_cli(
            "up",
            LOOP,
            "--out",
            tmp_path,
            "--quiet",
            "--run-id",
            rid("rt-seq"),
            "--credential",
            cred,
            "--set",
            f"bus.port_base={base}",
            "--set",
            "mix.sleep_s=0.02",
            "--set",
            "run.iterations=300",
            timeout=HANG_GUARD_S,
        )
    finally:
        stop.set()
        injector.join(10)
    assert proc.returncode == 1
    assert "a frame was lost, repeated or reordered" in proc.stderr


def test_start_barrier_counts_a_participant_that_already_finished():
    """A stage that needs nothing from the others may pass the barrier, run and leave before a slower
    participant looks: its ready token and its link are gone, its done event is what counts."""
    from aosim.compose.manifest import BusSettings
    from aosim.transport.member import Member
    from aosim.transport.session_plan import Participant

    pa, pb = free_ports(2)
    parts = [Participant("a", "local", f"tcp/127.0.0.1:{pa}"), Participant("b", "local", f"tcp/127.0.0.1:{pb}")]
    a = Member("t-barrier", "a", parts, BusSettings())
    b = Member("t-barrier", "b", parts, BusSettings())
    try:
        a.announce_ready()
        b.announce_ready()
        b.wait_all_ready(20)
        b_zid = str(b.bus.session.info.zid())
        deadline = time.monotonic() + GUARD_S  # each wait ends on what it waits for; this only guards
        while "b" not in a.ready and time.monotonic() < deadline:
            time.sleep(0.05)
        b.event("done")
        while "b" not in a.done and time.monotonic() < deadline:
            time.sleep(0.05)
        b.close()
        while b_zid in {str(z) for z in a.bus.session.info.peers_zid()} and time.monotonic() < deadline:
            time.sleep(0.05)
        assert b_zid not in {str(z) for z in a.bus.session.info.peers_zid()}, "b's link did not go away"
        assert "b" in a.done and "b" in a.ready
        assert a._missing() == []  # ready once, linked no more, but done
        t0 = time.monotonic()
        a.wait_all_ready(5)
        assert time.monotonic() - t0 < 1.0
    finally:
        a.close()


def test_credits_hold_a_fast_producer_to_the_window(tmp_path):
    """A fast source feeding a slow sink in another process may run at most ``bus.window`` iterations
    ahead: it starts iteration k only after the sink has finished k − window (the sink's progress
    reports, which only its producers follow). Both record wall-clock stamps on this one host; the
    comparison has no tolerance beyond clock resolution, because the source waits for the report the
    sink sends after its step, so src start(k) > sink end(k − window) holds by causality. The run's
    per-iteration wall time (launcher, from the same reports read in batches) must also reflect the
    sink's 10 ms steps."""
    manifest = tmp_path / "credits.toml"
    manifest.write_text("""
[run]
name = "rt-credits"
seed = 1
dt_s = 0.001
iterations = 40

[bus]
window = 2

[[services]]
name = "src"
impl = "tests.runtime_stages:Source"
params = { size = 4, stamps = true }

[[services]]
name = "sink"
impl = "tests.runtime_stages:Sink"
inputs = { x = ["src.out"] }
params = { sleep_s = 0.01, stamps = true }
""")
    run_cli("up", manifest, "--out", tmp_path / "o", "--quiet", "--run-id", rid("rt-credits"), check=True)
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    started = summary["sources"]["src"]["started_s"]
    finished = summary["sinks"]["sink"]["finished_s"]
    assert len(started) == len(finished) == 40
    window = 2
    ahead = [k for k in range(window, 40) if started[k] < finished[k - window]]
    assert not ahead, f"the source started iterations {ahead} before the sink finished k - {window}"
    # without credits the source would finish all 40 iterations in a few ms; with them it keeps pace
    assert started[-1] - started[window] > 0.5 * 0.01 * (40 - window)
    med = summary["timing"]["iteration_ms_median"]
    assert med is not None and 9.0 <= med <= 60.0, med
