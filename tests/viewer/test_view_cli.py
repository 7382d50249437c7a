"""`aosim view` from the command line (issue #19 item 6): on a machine without a display the error
says why (Rerun's own reason) and what to use instead; the web viewer's two ports can be fixed (for
an SSH tunnel). Real `aosim up` and `aosim view` processes, the wheel's real `rerun` binary.

Needs rerun-sdk (the ``viewer`` extra; skipped with the reason printed if it is not installed).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
import uuid

import pytest

from tests.helpers import HANG_GUARD_S, MANIFESTS, ROOT, run_cli, start_up, stop_process, wait_registered

pytest.importorskip("rerun", reason="rerun-sdk (the 'viewer' extra) is not installed")

GUARD_S = HANG_GUARD_S  # an overall guard on waiting for what a process says, never a timing expectation


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A long `aosim up` of tests/manifests/loop.toml (tiny stages) in one process; yields (env, run_id)."""
    tmp = tmp_path_factory.mktemp("viewcli")
    env = {
        **os.environ,
        "AOSIM_RUNTIME_DIR": str(tmp / "runs"),
        "AOSIM_CACHE": str(tmp / "cache"),
        "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
    }
    run_id = f"viewcli-{uuid.uuid4().hex[:6]}"
    proc = start_up(
        MANIFESTS / "loop.toml",
        tmp / "out",
        "--single-process",
        "--quiet",
        "--iterations",
        "100000000",
        "--run-id",
        run_id,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    wait_registered(proc, env["AOSIM_RUNTIME_DIR"], run_id, GUARD_S)
    try:
        yield env, run_id
    finally:
        stop_process(proc)


def headless(env: dict) -> dict:
    """``env`` as on a machine with no display at all (nothing a GUI toolkit could open)."""
    return {k: v for k, v in env.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")}


def free_ports(n: int) -> list[int]:
    """``n`` distinct loopback ports free now (held open together while chosen, so distinct)."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def test_headless_view_says_why_and_what_to_use_instead(run):
    env, run_id = run
    # --priority normal: at the default (SCHED_IDLE) a viewer on a loaded test machine may wait minutes
    got = run_cli("view", run_id, "--duration", "30", "--priority", "normal", env=headless(env), timeout=GUARD_S)
    assert got.returncode == 2, got.stderr
    err = got.stderr
    # Rerun's own reason (winit: "neither WAYLAND_DISPLAY nor WAYLAND_SOCKET nor DISPLAY is set")
    assert "the rerun server exited" in err and "DISPLAY" in err and "is set" in err, err
    assert "--serve-web" in err and "--save" in err, err


def test_web_viewer_on_ports_given_on_the_command_line(run):
    env, run_id = run
    web, grpc = free_ports(2)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "aosim.cli",
            "view",
            run_id,
            "--serve-web",
            "--web-port",
            str(web),
            "--grpc-port",
            str(grpc),
            "--duration",
            str(GUARD_S),
            "--priority",
            "normal",
        ],
        cwd=ROOT,
        env=headless(env),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + GUARD_S
        while not any("serving the web viewer" in ln for ln in lines):
            assert proc.poll() is None or any("serving" in ln for ln in lines), "".join(lines)
            assert time.monotonic() < deadline, "".join(lines)
            time.sleep(0.1)
        said = next(ln for ln in lines if "serving the web viewer" in ln)
        assert f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy" in said, said
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=30) as page:  # the viewer's page
            assert page.status == 200 and b"<html" in page.read(4096).lower()
        with socket.create_connection(("127.0.0.1", grpc), timeout=30):  # the gRPC server
            pass
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        rc = proc.wait(GUARD_S)
        reader.join(GUARD_S)
    assert rc == 0, "".join(lines)


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--save", "x.rrd", "--web-port", "9090"], "--web-port is the web viewer's port: it needs --serve-web"),
        (["--connect", "rerun+http://127.0.0.1:9876/proxy", "--grpc-port", "9876"], "--grpc-port is the port"),
        (["--serve-web", "--web-port", "70000"], "a TCP port 1-65535, got '70000'"),
    ],
)
def test_port_options_are_checked(args, expected):
    got = run_cli("view", "some-run", *args, timeout=GUARD_S)
    assert got.returncode != 0 and expected in got.stderr, got.stderr
