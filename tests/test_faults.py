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
import time

import pytest

from tests.test_runtime_processes import rid, worker_pids
from tests.test_startup import Up, summary_of, write_manifest

pytestmark = pytest.mark.timeout(300)

GUARD_S = 120.0   # a hang guard, not an expectation: each wait below ends on an observed event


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
    """The set-up would hold for 10 minutes: the signal ends it now, "stopped", exit 130, outputs
    valid (the sink, which had set up, wrote its file), no process left behind."""
    pid_file = tmp_path / "slow.pid"
    manifest = write_manifest(tmp_path, f'hold_file = "{tmp_path / "never"}", hold_max_s = 600.0, '
                                        f'pid_file = "{pid_file}"')
    run_id = rid(f"flt-sig-{placement}-{sig.name}")
    up = Up(manifest, tmp_path / "o", run_id, *(["--single-process"] if placement == "single" else []))
    try:
        wait_until(lambda: pid_file.exists() and pid_file.read_text(), "the slow set-up started", proc=up.proc)
        if placement == "default":   # the sink's worker is ready too: it has set up, so it has outputs to write
            up.wait_for(lambda line: "2/3 ready" in line)
        up.proc.send_signal(sig)
        up.proc.wait(GUARD_S)        # fails (TimeoutExpired) if the held set-up is waited for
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
