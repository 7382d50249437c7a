"""Faults are named and nothing is lost (docs/runtime.md, "Faults"), with real processes on a real bus.

SIGINT/SIGTERM during a set-up that would otherwise last minutes; a stage that stops making progress
(the stall watchdog: "not responding" or "gone"); the launcher killed with SIGKILL. Every test waits
on what it observes (files a stage writes, the launcher's output, processes exiting); the generous
guards only turn a hang into a failure.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest

from aosim.control.registry import runtime_dir
from tests.helpers import HANG_GUARD_S, kill_process, start_up, wait_iterations
from tests.runtime.test_runtime_processes import LOOP, rid, worker_pids
from tests.runtime.test_startup import Up, summary_of, write_manifest


LOOP_SERVICES = 5  # tests/manifests/loop.toml, one process each by default
GUARD_S = HANG_GUARD_S  # a hang guard, not an expectation: each wait below ends on an observed event


def wait_until(pred, what: str, guard_s: float = GUARD_S, proc=None):
    """Poll ``pred()`` until true; fail naming ``what`` after ``guard_s`` or if ``proc`` exits first."""
    deadline = time.monotonic() + guard_s
    while not (value := pred()):
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the run ended ({proc.returncode}) before {what}")
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not seen within the {guard_s:g} s guard")
        time.sleep(0.05)
    return value


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.parametrize("placement", ["single", "default"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_during_a_long_setup_stops_at_once(tmp_path, placement, sig):
    """The set-up would hold for an hour (beyond the hang guard): the signal ends it now, "stopped", exit 130, outputs
    valid (the sink, which had set up, wrote its file), no process left behind."""
    pid_file = tmp_path / "slow.pid"
    manifest = write_manifest(
        tmp_path, f'hold_file = "{tmp_path / "never"}", hold_max_s = 3600.0, pid_file = "{pid_file}"'
    )
    run_id = rid(f"flt-sig-{placement}-{sig.name}")
    up = Up(manifest, tmp_path / "o", run_id, *(["--single-process"] if placement == "single" else []))
    try:
        wait_until(lambda: pid_file.exists() and pid_file.read_text(), "the slow set-up started", proc=up.proc)
        if placement == "default":  # the sink's worker is ready too: it has set up, so it has outputs to write
            up.wait_for(lambda line: "2/3 ready" in line)
        up.proc.send_signal(sig)
        up.proc.wait(GUARD_S)  # fails (TimeoutExpired) if the held set-up is waited for
        rc = up.finish()
    finally:
        up.kill()
    assert rc == 130, up.text
    summary = summary_of(tmp_path / "o")
    assert summary["run"]["status"] == "stopped" and not summary["run"].get("error"), summary["run"]
    assert summary["run"]["iterations_done"] == 0
    # the slow stage itself stopped (it was not killed after a grace period, which leaves it "missing")
    assert summary["services"]["slow"] == {"status": "stopped", "iterations": 0, "setup": "interrupted"}, summary
    if placement == "default":
        assert json.loads((tmp_path / "o" / "sink_sink.json").read_text())["count"] == 0
    assert worker_pids(run_id) == []


def test_the_launcher_killed_leaves_outputs_a_partial_summary_and_no_registration(tmp_path):
    """kill -9 of the launcher of a run with one process per service: every worker notices its
    launcher's token is gone, stops, writes its outputs and its results; the last one leaves a
    summary of them all ("interrupted") and the run's registration is removed."""
    run_id, out = rid("flt-orphan"), tmp_path / "o"
    launcher = start_up(
        LOOP,
        out,
        "--quiet",
        "--run-id",
        run_id,
        "--set",
        "run.iterations=100000",
        "--set",
        "mix.sleep_s=0.005",
        log=tmp_path / "launcher.log",  # a file, not a pipe: the workers outlive the launcher
    )
    try:
        wait_iterations(run_id, launcher, LOOP_SERVICES, 2, timeout_s=GUARD_S)
        workers = worker_pids(run_id)
        assert len(workers) == LOOP_SERVICES
        assert list(runtime_dir().glob(f"{run_id}*")), "the run registered itself"
        launcher.kill()
        launcher.wait()
        wait_until(lambda: not any(pid_alive(p) for p in workers), "every worker exited after the launcher")
    finally:
        kill_process(launcher)
        for p in worker_pids(run_id):
            os.kill(p, signal.SIGKILL)
    text = (tmp_path / "launcher.log").read_text()
    summary = summary_of(out)
    assert summary["run"]["status"] == "interrupted", summary["run"]
    assert "the launcher (launcher-local) vanished" in summary["run"]["error"], summary["run"]
    assert sorted(summary["run"]["reported_by"]) == sorted(["src", "mix", "sink", "bigsink", "big"]), text
    assert 0 < summary["run"]["iterations_done"] < 100000
    for name in ("sink", "bigsink"):
        assert summary["services"][name]["status"] == "stopped"
        part = json.loads((out / f"sink_{name}.json").read_text())
        assert part["count"] > 0 and part["in_order"]
        assert summary["sinks"][name] == part  # the summary holds what the sink wrote
    assert not list(runtime_dir().glob(f"{run_id}*")), "registration and credential files removed"


def _process_pid(run_id: str, process: str) -> int:
    out = subprocess.run(
        ["pgrep", "-f", f'aosim.runtime.worker.*"process": "{process}".*"run_id": "{run_id}"'],
        capture_output=True,
        text=True,
    ).stdout.split()
    assert len(out) == 1, out
    return int(out[0])


def _stalled_run(tmp_path, run_id, *sets):
    """A loop.toml run of 100000 iterations, one process per service; returns its launcher once
    every process has finished iterations."""
    args = [a for s in ("run.iterations=100000", "mix.sleep_s=0.005", *sets) for a in ("--set", s)]
    launcher = start_up(LOOP, tmp_path / "o", "--quiet", "--run-id", run_id, *args)
    wait_iterations(run_id, launcher, LOOP_SERVICES, 2, timeout_s=GUARD_S)
    return launcher


def _finish(launcher, stopped_pid=None):
    try:
        _, stderr = launcher.communicate(timeout=GUARD_S)
    finally:
        if stopped_pid is not None and pid_alive(stopped_pid):
            os.kill(stopped_pid, signal.SIGCONT)
        kill_process(launcher)
    return stderr


def test_a_stopped_worker_is_named_not_responding_by_the_stall_watchdog(tmp_path):
    """SIGSTOP of one worker, its bus lease longer than the stall timeout (so its token stays):
    the watchdog names it "not responding", says its token is still there and that its process is
    stopped, and lists who waits on it; no "crashed" guess."""
    run_id = rid("flt-stall")
    launcher = _stalled_run(tmp_path, run_id, "run.stall_timeout_s=10", "bus.lease_ms=600000")
    victim = _process_pid(run_id, "mix")
    os.kill(victim, signal.SIGSTOP)
    stderr = _finish(launcher, victim)
    assert launcher.returncode == 1, stderr
    error = summary_of(tmp_path / "o")["run"]["error"]
    assert "mix: not responding: no iteration finished for" in error, error
    assert "run.stall_timeout_s = 10 s" in error and "its bus token is still there" in error, error
    assert f"its process {victim} is stopped (SIGSTOP)" in error, error
    assert "waiting on it: " in error and "crashed" not in error, error
    assert worker_pids(run_id) == []


def test_a_stopped_worker_whose_lease_ran_out_is_not_responding_not_crashed(tmp_path):
    """The same with the default watchdog (300 s) and a short lease: the token goes when the lease
    runs out, and the launcher, which sees the process still there, says "not responding"."""
    run_id = rid("flt-lease")
    launcher = _stalled_run(tmp_path, run_id, "bus.lease_ms=2000")
    victim = _process_pid(run_id, "mix")
    os.kill(victim, signal.SIGSTOP)
    stderr = _finish(launcher, victim)
    assert launcher.returncode == 1, stderr
    error = summary_of(tmp_path / "o")["run"]["error"]
    assert "mix: not responding: its bus link timed out (no keep-alive within bus.lease_ms = 2000 ms)" in error, error
    assert f"while its process {victim} is stopped (SIGSTOP)" in error, error
    assert "crashed" not in error, error


def test_a_step_that_never_returns_is_named_by_the_stall_watchdog(tmp_path):
    """A stage whose step() hangs (its process still heartbeats): named as stuck in its step."""
    run_id = rid("flt-hang")
    launcher = _stalled_run(tmp_path, run_id, "run.stall_timeout_s=10", "src.hang_at=400")
    stderr = _finish(launcher)
    assert launcher.returncode == 1, stderr
    error = summary_of(tmp_path / "o")["run"]["error"]
    assert "src: stuck in a step: no iteration finished for" in error, error
    assert "in src.step()" in error and "iteration 400" in error, error
    # the sinks, waiting on it, stopped and wrote their outputs
    assert json.loads((tmp_path / "o" / "sink_sink.json").read_text())["count"] >= 2
    assert worker_pids(run_id) == []


@pytest.mark.parametrize("value", ["-1", "inf", "nan", '"soon"'])
def test_stall_timeout_is_validated(tmp_path, value):
    from aosim.compose.manifest import load_manifest
    from aosim.errors import ManifestError

    with pytest.raises(ManifestError) as err:
        load_manifest(LOOP, [f"run.stall_timeout_s={value}"])
    assert str(err.value).startswith(f"{LOOP}: run.stall_timeout_s: "), err.value
    assert load_manifest(LOOP).run.stall_timeout_s == 300.0
    assert load_manifest(LOOP, ["run.stall_timeout_s=0"]).run.stall_timeout_s == 0
