"""The Rerun end of a viewer: the ``rerun`` binary, its ports, and the sink a recording goes to.

Servers bind to loopback by default: ``serve-web`` and ``spawn`` start the wheel's own ``rerun``
binary with ``--bind 127.0.0.1`` (the SDK's ``serve_web_viewer`` always binds 0.0.0.0), on ports
checked free first (a taken gRPC port only logs an error in Rerun and data would be silently lost).
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from pathlib import Path

from aosim.errors import AosimError

MODES = ("spawn", "connect", "serve-web", "save")
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"


def import_rerun():
    """Import the Rerun SDK (the optional ``viewer`` extra).

    Returns
    -------
    module
        The ``rerun`` module.

    Raises
    ------
    AosimError
        When rerun-sdk is not installed.
    """
    try:
        import rerun as rr
    except ImportError as exc:  # the optional extra
        raise AosimError("aosim view needs rerun-sdk (pip install 'aosim[viewer]')") from exc
    return rr


def rerun_executable() -> str:
    """Return the path of the ``rerun`` binary shipped in the rerun-sdk wheel (or on PATH).

    Returns
    -------
    str
        The executable's path.

    Raises
    ------
    AosimError
        When there is none.
    """
    try:
        import rerun_cli

        shipped = Path(rerun_cli.__file__).parent / "rerun"
        if shipped.exists():
            return str(shipped)
    except ImportError:
        pass
    exe = shutil.which("rerun", path=os.path.dirname(sys.executable)) or shutil.which("rerun")
    if not exe:
        raise AosimError("the rerun binary (from rerun-sdk) is not installed")
    return exe


def port_free(port: int, host: str = "127.0.0.1") -> bool:
    """Tell whether a TCP port can be bound.

    Parameters
    ----------
    port : int
        The port.
    host : str, default "127.0.0.1"
        The address to bind it on.

    Returns
    -------
    bool
        True when binding it succeeded (it is released at once).
    """
    s = socket.socket()
    try:
        s.bind((host, int(port)))
        return True
    except OSError:
        return False
    finally:
        s.close()


def free_port(host: str = "127.0.0.1") -> int:
    """Return a TCP port free now, as the system picks one.

    Parameters
    ----------
    host : str, default "127.0.0.1"
        The address to bind it on.

    Returns
    -------
    int
        The port (released at once, so it may be taken again before use).
    """
    s = socket.socket()
    try:
        s.bind((host, 0))
        return s.getsockname()[1]
    finally:
        s.close()


# a spawned native viewer listens first and opens its window after: on a machine without a display it
# exits a moment after it listened (measured: ~1 ms), so a spawn waits this long for it to stay up
SPAWN_SETTLE_S = 1.0
NO_DISPLAY_HINT = (
    "without a display, use `aosim view RUN --serve-web` (the web viewer, in a browser; "
    "over SSH give --web-port and --grpc-port and tunnel both: docs/control-and-viewers.md) "
    "or `aosim view RUN --save FILE.rrd` (open it later with `rerun FILE.rrd`)"
)
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def server_reason(proc: subprocess.Popen, limit: int = 800) -> str:
    """Return what the ``rerun`` process ``proc`` said before it exited.

    Parameters
    ----------
    proc : subprocess.Popen
        The process, its stderr kept as :func:`_start_rerun_server` keeps it.
    limit : int, default 800
        At most this many characters (the end is kept).

    Returns
    -------
    str
        Its error lines, else its last lines, joined by " | "; "" if none.
    """
    f = getattr(proc, "aosim_stderr", None)
    if f is None:
        return ""
    try:
        f.seek(0)
        text = _ANSI.sub("", f.read().decode("utf-8", "replace"))
    except (OSError, ValueError):
        return ""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("Error") or " ERROR " in f" {ln} " or "error:" in ln]
    said = " | ".join(errors or lines[-3:])
    return said[-limit:]


def server_exited(proc: subprocess.Popen, what: str) -> AosimError:
    """Return the error for a ``rerun`` process that exited.

    Parameters
    ----------
    proc : subprocess.Popen
        The process that exited.
    what : str
        When it exited, e.g. "before listening on H:P".

    Returns
    -------
    AosimError
        With Rerun's own reason, and where the reason is a missing display, what to use instead.
    """
    reason = server_reason(proc)
    msg = f"the rerun server exited ({proc.returncode}) {what}" + (f": {reason}" if reason else "")
    headless = sys.platform.startswith("linux") and not any(
        os.environ.get(k) for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")
    )
    if headless or "DISPLAY" in reason:
        msg += f"; {NO_DISPLAY_HINT}"
    return AosimError(msg)


def _wait_listening(port: int, host: str, proc: subprocess.Popen | None, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise server_exited(proc, f"before listening on {host}:{port}")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise AosimError(f"nothing listens on {host}:{port} after {timeout_s:.0f} s")


def web_viewer_url(web_port: int, grpc_url: str, host: str = "127.0.0.1") -> str:
    """Return the URL that opens the web viewer on a gRPC server.

    Parameters
    ----------
    web_port : int
        The web viewer's port.
    grpc_url : str
        The gRPC server's URL (``rerun+http://host:port/proxy``).
    host : str, default "127.0.0.1"
        Where this host reaches the web viewer.

    Returns
    -------
    str
        ``http://host:web_port/?url=<grpc_url, quoted>``.
    """
    return f"http://{host}:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"


def _start_rerun_server(args: list[str], log) -> subprocess.Popen:
    env = dict(os.environ)
    env.setdefault("RERUN_ANALYTICS", "false")
    cmd = [rerun_executable(), *args]
    log(f"aosim view: starting {' '.join(cmd)}")
    # its stderr goes to an unnamed file (never a pipe: nobody reads a long-lived server's pipe, and a
    # full one would block it), so that a server that exits can say why (server_reason)
    err = tempfile.TemporaryFile()
    proc = subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True, env=env
    )
    proc.aosim_stderr = err  # type: ignore[attr-defined]
    return proc


def _local(bind: str) -> str:
    """Return where this host reaches a server bound to ``bind``."""
    return "127.0.0.1" if bind in ("0.0.0.0", "::") else bind


def open_sink(
    rec, mode: str, target: str | None, bind: str, grpc_port: int | None, web_port: int | None, memory_limit: str, log
) -> tuple[str, subprocess.Popen | None]:
    """Point the recording ``rec`` at its sink.

    Parameters
    ----------
    rec : rerun.RecordingStream
        The recording.
    mode : str
        "save" (``target`` = the .rrd file), "connect" (``target`` = gRPC URL, default
        DEFAULT_CONNECT_URL), "serve-web" (a gRPC server and the web viewer on ``bind``, ports
        ``grpc_port``/``web_port`` or free ones) or "spawn" (the native viewer on
        ``bind``:``grpc_port``, detached: it stays open after the viewer ends).
    target : str or None
        The .rrd file or the gRPC URL, as ``mode`` says.
    bind : str
        The address the servers bind to.
    grpc_port : int or None
        The gRPC port; None: a free one.
    web_port : int or None
        The web viewer's port ("serve-web"); None: a free one.
    memory_limit : str
        The server's buffer (serve-web) / the native viewer's memory limit (spawn), e.g. "1GiB".
    log : callable
        Takes one message (str).

    Returns
    -------
    where : str
        What the recording goes to, in words.
    server : subprocess.Popen or None
        The server this viewer owns and stops at the end, if any.

    Raises
    ------
    AosimError
        When the .rrd file's folder does not exist, a port is taken, or the server exits or does
        not listen.
    """
    if mode == "save":
        assert target is not None  # run_viewer's argument check refuses "save" without a file
        path = Path(target)
        if not path.parent.exists():
            raise AosimError(f"cannot save to {path}: {path.parent} does not exist")
        rec.save(str(path))
        return f"saving to {path}", None
    if mode == "connect":
        url = target or DEFAULT_CONNECT_URL
        rec.connect_grpc(url)
        return f"sending to the Rerun viewer at {url}", None
    gport = int(grpc_port) if grpc_port else free_port(bind)
    if not port_free(gport, bind):
        raise AosimError(f"gRPC port {bind}:{gport} is taken (Rerun would only log an error)")
    url = f"rerun+http://{_local(bind)}:{gport}/proxy"
    if mode == "serve-web":
        wport = int(web_port) if web_port else free_port(bind)
        if wport == gport or not port_free(wport, bind):
            raise AosimError(f"web port {bind}:{wport} is taken")
        server = _start_rerun_server(
            [
                "--serve-web",
                "--bind",
                bind,
                "--port",
                str(gport),
                "--web-viewer-port",
                str(wport),
                "--server-memory-limit",
                memory_limit,
            ],
            log,
        )
        _wait_listening(gport, _local(bind), server)
        _wait_listening(wport, _local(bind), server)
        rec.connect_grpc(url)
        return f"serving the web viewer: open {web_viewer_url(wport, url, _local(bind))} (gRPC {url})", server
    # spawn: the native viewer, detached, keeps the data after we exit
    proc = _start_rerun_server(
        ["--bind", bind, "--port", str(gport), "--memory-limit", memory_limit, "--expect-data-soon"], log
    )
    _wait_listening(gport, _local(bind), proc)
    try:  # listening is not enough: without a display it exits right after (SPAWN_SETTLE_S)
        proc.wait(SPAWN_SETTLE_S)
        raise server_exited(proc, "after it started (it could not open its window)")
    except subprocess.TimeoutExpired:
        pass
    rec.connect_grpc(url)
    return f"spawned the native Rerun viewer (pid {proc.pid}, {url})", None


def stop_server(server: subprocess.Popen | None) -> None:
    """Stop a server :func:`open_sink` started (SIGTERM, then SIGKILL after 5 s) and close its stderr file.

    Parameters
    ----------
    server : subprocess.Popen or None
        The server; None does nothing.
    """
    if server is None:
        return
    server.terminate()
    try:
        server.wait(5)
    except subprocess.TimeoutExpired:
        server.kill()
        server.wait()
    err = getattr(server, "aosim_stderr", None)
    if err is not None:
        err.close()
