"""Helpers the tests import: repository paths, and running the CLI as a user would."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MANIFESTS = ROOT / "tests" / "manifests"
COMPOSE = ROOT / "compose"


def run_cli(*args, timeout=180, cwd=ROOT, env=None, check=False):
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


def stop_process(proc, timeout_s: float = 60.0):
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


def connect_when_up(run_id: str, proc, n_services: int, timeout_s: float = 600.0):
    """A client of ``run_id`` once all its ``n_services`` answer (the registry entry appears before
    the control plane does). ``timeout_s`` is a hang guard, not an expected start-up time: the wait
    also ends, failing, as soon as the run exits."""
    import time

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
                return sim
        except AosimError:
            pass
        if sim is not None:
            sim.close()
        time.sleep(0.3)
    raise AssertionError(f"run {run_id} never answered with {n_services} services")
