"""Local workers forked from a zygote (aosim/runtime/zygote.py, docs/startup.md): the same results,
errors, exit statuses and Ctrl-C as workers each started by Popen; real processes on a real bus."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from tests.helpers import HANG_GUARD_S, MANIFESTS, ROOT, kill_process, run_cli, start_up, wait_iterations

LOOP = MANIFESTS / "loop.toml"
ON, OFF = {"AOSIM_PRELOAD": "1"}, {"AOSIM_PRELOAD": "0"}
DIE_IN_SETUP = """
[run]
name = "z-die"
iterations = 20
setup_silence_s = 1

[[services]]
name = "slow"
impl = "tests.runtime_stages:SlowSetup"
params = { setup_s = 0.3, die_in_setup = true }

[[services]]
name = "sink"
impl = "tests.runtime_stages:Sink"
inputs = { x = ["slow.out"] }
"""


def rid(name: str) -> str:
    return f"{name}-{os.getpid()}"


def worker_pids(run_id: str, process: str = "") -> list[int]:
    pattern = f'aosim.runtime.worker.*"process": "{process}.*"run_id": "{run_id}"'
    return [int(p) for p in subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True).stdout.split()]


def parent_of(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rpartition(")")[2].split()[1])


def cmdline(pid: int) -> list[str]:
    with open(f"/proc/{pid}/cmdline", "rb") as f:
        return [a.decode() for a in f.read().split(b"\0")[:-1]]


def compare(a, b) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "bench" / "compare_runs.py"), str(a), str(b)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )


def test_default_placement_preloaded_is_identical(tmp_path):
    """scao-8m, one process per service, with the zygote and without: summary.json and every FITS
    HDU bit-identical (bench/compare_runs.py); and one more run in one process, the same."""
    short = ["scao-8m", "--iterations", "8", "--set", "science.exposure_start=3", "--quiet"]
    run_cli("up", *short, "--out", tmp_path / "on", "--run-id", rid("z-on"), env=ON, check=True, timeout=HANG_GUARD_S)
    run_cli(
        "up", *short, "--out", tmp_path / "off", "--run-id", rid("z-off"), env=OFF, check=True, timeout=HANG_GUARD_S
    )
    run_cli("up", *short, "--out", tmp_path / "one", "--single-process", check=True, timeout=HANG_GUARD_S)
    assert list((tmp_path / "on").glob("*.fits")), "no FITS written: nothing compared"
    got = compare(tmp_path / "on", tmp_path / "off")
    assert got.returncode == 0, got.stdout
    assert "IDENTICAL" in got.stdout
    # against one process: the FITS identical, summary.json too but for the placement label
    got = compare(tmp_path / "on", tmp_path / "one")
    assert got.stdout.count("DIFFERENT") == 1 and "summary.json" in got.stdout.split("DIFFERENT")[0].splitlines()[-1]
    sys.path.insert(0, str(ROOT / "bench"))
    from compare_runs import _strip

    on, one = (_strip(json.loads((tmp_path / d / "summary.json").read_text())) for d in ("on", "one"))
    assert on["run"].pop("placement") != one["run"].pop("placement") == "single-process"
    assert on == one


def test_workers_are_forked_with_their_own_command_line(tmp_path):
    """With preload on, each worker is a child of the zygote (not of the launcher), in its own session,
    with the command line a Popen-started worker has; the zygote is gone when the launcher returns."""
    launcher = start_up(
        LOOP,
        tmp_path,
        "--quiet",
        "--run-id",
        rid("z-cmd"),
        "--set",
        "run.iterations=100000",
        "--set",
        "mix.sleep_s=0.01",
        env=ON,
    )
    try:
        deadline = time.monotonic() + 300  # a guard, not an expectation: we wait on the workers appearing
        pids: list[int] = []
        while time.monotonic() < deadline and len(pids) < 5:
            pids = worker_pids(rid("z-cmd"))
            time.sleep(0.1)
        assert len(pids) == 5, f"workers seen: {pids}"
        zygotes = {parent_of(p) for p in pids}
        assert len(zygotes) == 1 and launcher.pid not in zygotes
        (zyg,) = zygotes
        assert "aosim.runtime.zygote" in cmdline(zyg)
        assert parent_of(zyg) == launcher.pid
        for p in pids:
            args = cmdline(p)
            assert len(args) == 4 and args[1:3] == ["-m", "aosim.runtime.worker"]
            assert json.loads(args[3])["run_id"] == rid("z-cmd")
            assert os.getsid(p) == p and os.getpgid(p) == p  # its own session, as start_new_session gave
        launcher.send_signal(signal.SIGTERM)
        launcher.communicate(timeout=HANG_GUARD_S)
    finally:
        kill_process(launcher)
    assert launcher.returncode == 130
    assert worker_pids(rid("z-cmd")) == []
    assert not os.path.exists(f"/proc/{zyg}")


@pytest.mark.parametrize("where", ["loop", "setup"])
def test_failing_worker_reports_as_without_preload(tmp_path, where):
    """A service failing in the loop, and a worker dying in its set-up (exit status seen by the
    launcher): the same error and status with preload on as off."""
    if where == "loop":
        manifest, args = LOOP, ["--set", "src.fail_at=10", "--set", "mix.sleep_s=0.01"]
    else:  # a worker that SIGKILLs itself in its set-up: only its exit status says what happened
        manifest, args = tmp_path / "die.toml", []
        manifest.write_text(DIE_IN_SETUP)
    out = {}
    for name, env in (("on", ON), ("off", OFF)):
        proc = run_cli(
            "up",
            manifest,
            "--out",
            tmp_path / name,
            "--quiet",
            "--run-id",
            rid(f"z-fail-{where}-{name}"),
            *args,
            env=env,
            timeout=HANG_GUARD_S,
        )
        out[name] = (proc.returncode, proc.stderr, json.loads((tmp_path / name / "summary.json").read_text()))
        assert worker_pids(rid(f"z-fail-{where}-{name}")) == []
    (rc_on, err_on, sum_on), (rc_off, err_off, sum_off) = out["on"], out["off"]
    assert rc_on == rc_off == 1, err_on
    assert sum_on["run"]["status"] == sum_off["run"]["status"] == "failed"
    assert sum_on["run"]["error"] == sum_off["run"]["error"]
    if where == "loop":
        for err in (err_on, err_off):
            assert "service src failed at iteration 10" in err and "deliberate failure" in err, err
    else:
        assert "slow: gone during set-up: process exited with signal 9 (services slow)" in sum_on["run"]["error"]


def test_ctrl_c_stops_a_preloaded_run_cleanly(tmp_path):
    launcher = start_up(
        LOOP,
        tmp_path,
        "--quiet",
        "--run-id",
        rid("z-int"),
        "--set",
        "run.iterations=100000",
        "--set",
        "mix.sleep_s=0.005",
        env=ON,
    )
    try:
        wait_iterations(rid("z-int"), launcher, 5, 2, timeout_s=HANG_GUARD_S)  # observed progress
        zygotes = {parent_of(p) for p in worker_pids(rid("z-int"))}
        assert len(zygotes) == 1 and launcher.pid not in zygotes  # the run is a preloaded one
        launcher.send_signal(signal.SIGINT)
        stdout, stderr = launcher.communicate(timeout=HANG_GUARD_S)
    finally:
        kill_process(launcher)
    assert launcher.returncode == 130, stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["run"]["status"] == "stopped"
    assert 0 < summary["run"]["iterations_done"] < 100000
    for name in ("sink", "bigsink"):
        part = json.loads((tmp_path / f"sink_{name}.json").read_text())
        assert part["count"] > 0 and part["in_order"]
    assert worker_pids(rid("z-int")) == []
    assert not any(os.path.exists(f"/proc/{z}") for z in zygotes)


def test_preload_key_and_switch(tmp_path):
    """run.preload = false (or AOSIM_PRELOAD=0) starts the workers with Popen: children of the
    launcher; a bad value is refused naming the key."""
    from aosim.compose.manifest import load_manifest
    from aosim.runtime import zygote

    assert zygote.enabled(load_manifest(LOOP)) == hasattr(os, "fork")
    assert not zygote.enabled(load_manifest(LOOP, ["run.preload=false"]))
    proc = run_cli("up", LOOP, "--out", tmp_path, "--set", "run.preload=maybe")
    assert proc.returncode == 2 and "run.preload" in proc.stderr, proc.stderr


def test_a_zygote_with_threads_execs_plain_workers(tmp_path):
    """Two BLAS threads asked for: numpy's pool starts in the zygote, so it must not fork workers that
    run Python on: it says so and each child execs a plain worker; the run completes, same frames."""
    env = {"OPENBLAS_NUM_THREADS": "2", "OMP_NUM_THREADS": "2"}
    on = run_cli(
        "up", LOOP, "--out", tmp_path / "on", "--quiet", "--run-id", rid("z-thr"), env={**env, **ON}, check=True
    )
    assert "each worker starts as a fresh `python -m aosim.runtime.worker` instead" in on.stderr, on.stderr
    run_cli(
        "up", LOOP, "--out", tmp_path / "off", "--quiet", "--run-id", rid("z-thr-off"), env={**env, **OFF}, check=True
    )
    sinks = [json.loads((tmp_path / d / "summary.json").read_text())["sinks"] for d in ("on", "off")]
    assert sinks[0] == sinks[1] and sinks[0]["sink"]["count"] == 50


def test_a_failing_warm_up_is_said_and_a_missing_module_left_to_its_worker(monkeypatch, capsys):
    # json.loads() without an argument raises: a stand-in for a kernel warm-up that fails (a stale
    # numba cache did, silently, before this was said)
    from aosim.runtime import zygote

    monkeypatch.setattr(zygote, "WARM_UP", {"json": "loads"})
    zygote.preload(["json", "aosim_no_such_module"])
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert "warm-up of json.loads failed in the zygote (TypeError" in err
    assert "aosim_no_such_module" not in err  # its worker's own import names it
