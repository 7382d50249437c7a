"""A long scao-8m run for benches that measure what something attached to it costs: started in its
own runtime directory, reachable through a control-client probe, stopped cleanly at the end."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@contextlib.contextmanager
def live_scao_run(prefix: str, extra_args: list[str] = (), settle_s: float = 3.0):
    """Yield (run Popen, run_id, env for child processes, tmp Path, iteration()) for scao-8m running
    "for ever" (1e8 iterations). ``iteration()`` is the run's current iteration (highest over its
    processes), read through a control client; ``settle_s`` seconds pass after the run answers (past
    calibration and the first-iteration costs) before this yields."""
    with tempfile.TemporaryDirectory(prefix=prefix) as d:
        tmp = Path(d)
        env = dict(os.environ, AOSIM_RUNTIME_DIR=str(tmp / "runs"), AOSIM_CACHE=str(tmp / "cache"))
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        os.environ["AOSIM_RUNTIME_DIR"] = env["AOSIM_RUNTIME_DIR"]
        from aosim.control.client import connect

        run_id = f"{prefix.strip('-')}-{os.urandom(3).hex()}"
        run = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "aosim.cli",
                "up",
                str(ROOT / "compose" / "scao-8m.toml"),
                "--out",
                str(tmp / "out"),
                "--quiet",
                "--iterations",
                "100000000",
                "--run-id",
                run_id,
                *extra_args,
            ],
            cwd=ROOT,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        probe = None
        try:
            deadline = time.monotonic() + 120
            while probe is None:
                if run.poll() is not None:
                    raise RuntimeError(f"run exited {run.returncode}")
                if time.monotonic() > deadline:
                    raise RuntimeError("the run did not come up within 120 s")
                try:
                    probe = connect(run_id)
                    probe.status()
                except Exception:
                    probe = None
                    time.sleep(0.5)
            time.sleep(settle_s)
            yield run, run_id, env, tmp, lambda: max(s["iteration"] for s in probe.status())
        finally:
            if probe is not None:
                probe.close()
            if run.poll() is None:
                run.send_signal(signal.SIGINT)
            try:
                run.wait(60)
            except subprocess.TimeoutExpired:
                run.kill()
                run.wait()
