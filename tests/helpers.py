"""Helpers the tests import: repository paths, and running the CLI as a user would."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MANIFESTS = ROOT / "tests" / "manifests"
COMPOSE = ROOT / "compose"
# The one bound of every wait on a process, a subprocess or observed progress: a hang guard, never a
# pace. CI shares its 2 cores with other work, where a test runs 5-10× slower than on a quiet machine,
# so the guard lies far above any run that is still progressing (pytest's own per-test guard,
# pyproject's `timeout`, lies above it in turn, so that a wait's own error and output come first).
HANG_GUARD_S = 1200.0
REPLY_GUARD_S = 120.0  # the same, for one control request to a service that is up (normally milliseconds)


def run_cli(*args, timeout=HANG_GUARD_S, cwd=ROOT, env=None, check=False):
    """Run `python -m aosim.cli ...` in a subprocess; returns CompletedProcess (text)."""
    full_env = dict(os.environ)
    full_env.update(env or {})
    proc = subprocess.run(
        [sys.executable, "-m", "aosim.cli", *map(str, args)],
        cwd=cwd,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if check and proc.returncode != 0:
        raise AssertionError(
            f"aosim {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
        )
    return proc


def start_up(
    manifest,
    out,
    *args,
    env=None,
    prefix=(),
    log=None,
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    cwd=ROOT,
) -> subprocess.Popen:
    """Start ``python -m aosim.cli up MANIFEST --out OUT *args`` in the background and return it.

    ``env`` holds variables set over ``os.environ`` (as in ``run_cli``); ``prefix`` the words run
    before the interpreter (``ip netns exec NS``). With ``log`` (a path), stdout and stderr both go
    to that file, truncated first, and ``proc.log_path`` names it: a file, unlike a pipe, needs no
    reader, so workers that outlive their launcher can go on writing. The parent's handle is closed
    at once (the child holds its own). Otherwise ``stdout``/``stderr`` are as given: text pipes by
    default.
    """
    cmd = [*prefix, sys.executable, "-m", "aosim.cli", "up", str(manifest), "--out", str(out), *map(str, args)]
    full_env = {**os.environ, **(env or {})}
    if log is None:
        return subprocess.Popen(cmd, cwd=cwd, env=full_env, stdout=stdout, stderr=stderr, text=True)
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, cwd=cwd, env=full_env, stdout=f, stderr=subprocess.STDOUT, text=True)
    proc.log_path = Path(log)
    return proc


def log_tail(proc, n: int = 3000) -> str:
    """The last ``n`` characters of the log file of a run started with ``start_up(..., log=...)``;
    empty if it has none (yet)."""
    path = getattr(proc, "log_path", None)
    try:
        return Path(path).read_text()[-n:] if path else ""
    except OSError:
        return ""


def kill_process(proc) -> None:
    """SIGKILL ``proc`` if it still runs, and reap it (the clean-up after a test that stops it itself)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def stop_process(proc, timeout_s: float = HANG_GUARD_S):
    """Ask a running `aosim up` to stop like Ctrl-C does; kill it if it does not; returns its code."""
    import signal

    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def connect_when_up(run_id: str, proc, n_services: int, timeout_s: float = HANG_GUARD_S):
    """A client of ``run_id`` once all its ``n_services`` answer (the registry entry appears before
    the control plane does). ``timeout_s`` is a hang guard, not an expected start-up time: the wait
    also ends, failing, as soon as the run exits."""
    import aosim
    from aosim.errors import AosimError

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(
                f"the run exited early ({proc.returncode}): {proc.stderr.read() if proc.stderr else ''}"
            )
        sim = None
        try:
            sim = aosim.connect(run_id, timeout_s=5)
            if len(sim.services) == n_services:
                # from here each request waits as long as a loaded machine needs (a service busy in
                # a long set-up or calibration answers when it gets there), not 5 s
                sim.timeout_s = REPLY_GUARD_S
                return sim
        except AosimError:
            pass
        if sim is not None:
            sim.close()
        time.sleep(0.3)
    raise AssertionError(f"run {run_id} never answered with {n_services} services")


@contextlib.contextmanager
def connected(proc, run_id: str, n_services: int, timeout_s: float = HANG_GUARD_S):
    """A client of the run ``proc`` (``connect_when_up``) for a ``with`` block; on leaving it the
    client is closed and the run stopped like Ctrl-C does (``stop_process``), even on a failure."""
    sim = None
    try:
        sim = connect_when_up(run_id, proc, n_services, timeout_s)
        yield sim
    finally:
        if sim is not None:
            sim.close()
        stop_process(proc)


def wait_iterations(run_id: str, proc, n_services: int, n: int, timeout_s: float = HANG_GUARD_S) -> None:
    """Wait, on observed progress, until every process of the run has finished ``n`` iterations:
    a client connects once all ``n_services`` answer, polls the run's status, and is closed again.
    ``timeout_s`` guards each of the two waits against a hang; an early exit of the run fails at once."""
    with connect_when_up(run_id, proc, n_services, timeout_s) as sim:
        deadline = time.monotonic() + timeout_s
        while min(st["iteration"] for st in sim.status()) < n:
            if proc.poll() is not None:
                raise AssertionError(f"the run ended ({proc.returncode}) before {n} iterations in every process")
            if time.monotonic() > deadline:
                raise AssertionError(f"{n} iterations in every process: not seen within the {timeout_s:g} s guard")
            time.sleep(0.05)


def wait_registered(proc, runtime_dir, run_id: str, timeout_s: float = HANG_GUARD_S) -> dict:
    """The registry entry of ``run_id`` (``RUNTIME_DIR/RUN_ID.json``, parsed) once the run has
    written it (atomically: a reader never sees half a file); fails as soon as the run exits first.
    ``timeout_s`` is a hang guard, not an expected start-up time."""
    path = Path(runtime_dir) / f"{run_id}.json"
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            pass
        if proc.poll() is not None:
            raise AssertionError(f"the run exited early ({proc.returncode}): {log_tail(proc)}")
        if time.monotonic() > deadline:
            raise AssertionError(f"the run {run_id} never registered")
        time.sleep(0.1)
