"""Start-up without a fixed limit (docs/startup.md), across real processes on a real Zenoh bus.

Participants heartbeat their set-up phase; the barrier waits for them and fails only on one that is
gone or silent, or when ``run.start_timeout_s`` bounds the wait. No test assumes start-up within a
given time: each waits for what it observes (the launcher's start-up display, files the stage
writes); the module timeout only guards against a hang.
"""

from __future__ import annotations

import json
import os
import re
import signal
import threading

import pytest

from aosim.errors import ManifestError
from aosim.compose.manifest import load_manifest
from aosim.runtime.progress import report_setup
from tests.helpers import kill_process, start_up
from tests.runtime.test_runtime_processes import worker_pids


SILENCE_S = 1.0  # short, so that a set-up of a few seconds lasts several silence intervals
HELD = re.compile(r"slow: setting up slow \(1/1\): held ([0-9.]+) s")
SILENT = re.compile(r"slow:? silent during set-up: no heartbeat for [0-9.]+ s")


def write_manifest(tmp_path, slow: str, run: str = "", bus: str = ""):
    path = tmp_path / "start.toml"
    path.write_text(f"""
[run]
name = "rt-start"
iterations = 20
setup_silence_s = {SILENCE_S}
{run}

[bus]
{bus}

[[services]]
name = "slow"
impl = "tests.runtime_stages:SlowSetup"
params = {{ {slow} }}

[[services]]
name = "sink"
impl = "tests.runtime_stages:Sink"
inputs = {{ x = ["slow.out"] }}
""")
    return path


class Up:
    """`aosim up` in a subprocess whose output lines are collected as they come."""

    def __init__(self, manifest, out_dir, run_id, *extra):
        self.proc = start_up(manifest, out_dir, "--run-id", run_id, *extra)
        self.lines: list[str] = []
        self.cond = threading.Condition()
        self.readers = [
            threading.Thread(target=self._read, args=(s,), daemon=True) for s in (self.proc.stdout, self.proc.stderr)
        ]
        for r in self.readers:
            r.start()

    def _read(self, stream):
        for line in stream:
            with self.cond:
                self.lines.append(line.rstrip("\n"))
                self.cond.notify_all()
        with self.cond:
            self.cond.notify_all()

    @property
    def text(self) -> str:
        with self.cond:
            return "\n".join(self.lines)

    def wait_for(self, pred) -> str:
        """The first output line for which ``pred`` is true (waits for it; fails if the run ends first)."""
        seen = 0
        with self.cond:
            while True:
                for line in self.lines[seen:]:
                    if pred(line):
                        return line
                seen = len(self.lines)
                if self.proc.poll() is not None and not any(r.is_alive() for r in self.readers):
                    raise AssertionError(f"the run ended ({self.proc.returncode}) first:\n" + "\n".join(self.lines))
                self.cond.wait(0.5)

    def finish(self) -> int:
        rc = self.proc.wait()
        for r in self.readers:
            r.join()
        return rc

    def kill(self):
        kill_process(self.proc)


def resume(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGCONT)
    except ProcessLookupError:  # the launcher already killed it
        pass


def summary_of(out_dir) -> dict:
    return json.loads((out_dir / "summary.json").read_text())


def test_a_long_setup_that_keeps_heartbeating_is_waited_for(tmp_path):
    release = tmp_path / "release"
    manifest = write_manifest(tmp_path, f'hold_file = "{release}"')
    up = Up(manifest, tmp_path / "o", "rt-start-wait")
    try:
        # the launcher shows slow still setting up, with its own words, after several silence intervals
        up.wait_for(lambda line: (m := HELD.search(line)) is not None and float(m.group(1)) >= 3 * SILENCE_S)
        release.touch()
        rc = up.finish()
    finally:
        up.kill()
    assert rc == 0, up.text
    assert "all 3 participants ready after" in up.text
    summary = summary_of(tmp_path / "o")
    assert summary["run"]["status"] == "completed"
    assert summary["sinks"]["sink"]["count"] == 20


def test_b_a_participant_that_dies_in_setup_is_reported_gone(tmp_path):
    manifest = write_manifest(tmp_path, "setup_s = 0.5, die_in_setup = true")
    up = Up(manifest, tmp_path / "o", "rt-start-die", "--quiet")
    try:
        rc = up.finish()
    finally:
        up.kill()
    assert rc == 1, up.text
    error = summary_of(tmp_path / "o")["run"]["error"]
    assert "slow: gone during set-up: process exited with signal 9 (services slow)" in error, error
    assert worker_pids("rt-start-die") == []


def test_c_a_participant_alive_but_silent_is_reported_silent(tmp_path):
    release, pid_file = tmp_path / "release", tmp_path / "slow.pid"
    # a stopped process keeps its link until the Zenoh lease runs out: 30 s, so it is found silent
    # (after run.setup_silence_s) and not gone
    manifest = write_manifest(tmp_path, f'hold_file = "{release}", pid_file = "{pid_file}"', bus="lease_ms = 30000")
    up = Up(manifest, tmp_path / "o", "rt-start-silent")
    pid = None
    try:
        up.wait_for(lambda line: HELD.search(line) is not None)  # the launcher has heard it
        pid = int(pid_file.read_text())
        os.kill(pid, signal.SIGSTOP)
        up.wait_for(lambda line: SILENT.search(line) is not None)
        release.touch()
        resume(pid)  # let it go, so it leaves as soon as it sees the stop
        rc = up.finish()
    finally:
        if pid is not None:
            resume(pid)
        up.kill()
    assert rc == 1, up.text
    error = summary_of(tmp_path / "o")["run"]["error"]
    # said by the launcher ("slow: silent ...") and/or by the other worker ("participant slow silent ...")
    assert SILENT.search(error), error
    assert f"run.setup_silence_s = {SILENCE_S:g}" in error and "gone" not in error, error
    assert worker_pids("rt-start-silent") == []


def test_d_start_timeout_bounds_the_wait(tmp_path):
    release = tmp_path / "release"
    manifest = write_manifest(tmp_path, f'hold_file = "{release}"', run="start_timeout_s = 2")
    up = Up(manifest, tmp_path / "o", "rt-start-bound", "--quiet")
    try:
        up.wait_for(lambda line: "start_timeout_s" in line)
        release.touch()  # the held set-up may end now: the run must still fail
        rc = up.finish()
    finally:
        up.kill()
    assert rc == 1, up.text
    error = summary_of(tmp_path / "o")["run"]["error"]
    assert "not finished within run.start_timeout_s = 2 s" in error and "slow" in error, error
    assert worker_pids("rt-start-bound") == []


@pytest.mark.parametrize(
    "key,value",
    [
        ("start_timeout_s", "0"),
        ("start_timeout_s", "-5"),
        ("start_timeout_s", '"long"'),
        ("setup_silence_s", "0"),
        ("setup_silence_s", "inf"),
    ],
)
def test_start_keys_are_validated(tmp_path, key, value):
    manifest = write_manifest(tmp_path, "")
    with pytest.raises(ManifestError) as err:
        load_manifest(manifest, [f"run.{key}={value}"])
    assert str(err.value).startswith(f"{manifest}: run.{key}: "), err.value
    assert "number" in str(err.value)


def test_start_timeout_is_unset_by_default_and_report_setup_needs_no_worker(tmp_path):
    m = load_manifest(write_manifest(tmp_path, ""))
    assert m.run.start_timeout_s is None and m.run.setup_silence_s == SILENCE_S
    report_setup("outside any worker: nothing listens, nothing happens")


def test_ctrl_c_during_setup_stops_the_run_cleanly(tmp_path):
    """Ctrl-C while a participant still sets up: every process stops before the start, the run is
    "stopped" (not failed), and the outputs of those that had set up are written and valid."""
    release = tmp_path / "release"
    manifest = write_manifest(tmp_path, f'hold_file = "{release}"')
    up = Up(manifest, tmp_path / "o", "rt-start-int")
    try:
        # the sink has set up (it is ready: a signal during its own set-up would cut that short and
        # leave it nothing to write) and slow holds
        up.wait_for(lambda line: HELD.search(line) is not None and "2/3 ready" in line)
        up.proc.send_signal(signal.SIGINT)
        release.touch()  # the held set-up ends, then sees the stop
        rc = up.finish()
    finally:
        up.kill()
    assert rc == 130, up.text
    summary = summary_of(tmp_path / "o")
    assert summary["run"]["status"] == "stopped" and not summary["run"].get("error"), summary["run"]
    assert json.loads((tmp_path / "o" / "sink_sink.json").read_text())["count"] == 0
    assert worker_pids("rt-start-int") == []


def test_silence_counts_only_time_the_watcher_was_awake():
    """A watcher that was itself starved (here: did not look for 3 s) adds at most QUIET_TICK_CAP_S
    per look, so it does not call a participant silent the moment it wakes; it does once the silence
    goes on while it watches. One never heard from gets the longer join grace."""
    import time

    from aosim.transport.bus import free_ports
    from aosim.compose.manifest import BusSettings
    from aosim.transport.member import JOIN_GRACE_S, QUIET_TICK_CAP_S, Member
    from aosim.transport.session_plan import Participant

    silence = 1.5
    assert QUIET_TICK_CAP_S < silence < JOIN_GRACE_S
    parts = [Participant(n, "local", f"tcp/127.0.0.1:{p}") for n, p in zip("abc", free_ports(3))]
    a = Member("t-silence", "a", parts, BusSettings())
    b = Member("t-silence", "b", parts, BusSettings())
    try:
        b.start_heartbeat(lambda: "building layer 1 of 1", 0.05)
        while "b" not in a.phase:  # a hears b (no look at silence meanwhile)
            time.sleep(0.05)
        b.stop_heartbeat()  # b is still on the bus, but says nothing more
        time.sleep(3.0)  # a sleeps through twice the silence interval
        assert a.setup_problems(silence) == []  # one look after waking: at most 1 s counted
        while not (problems := a.setup_problems(silence)):
            time.sleep(0.1)
        assert [n for n, _ in problems] == ["b"], problems  # c, never heard, has JOIN_GRACE_S
        assert problems[0][1].startswith("silent during set-up") and "building layer 1 of 1" in problems[0][1]
    finally:
        b.close()
        a.close()
