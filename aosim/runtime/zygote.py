r"""A fork server for the local workers: their imports paid once (issue #19 item 4, docs/startup.md).

Started by the launcher (``Workers.start``) as ``python -m aosim.runtime.zygote CMD_FD STATUS_FD
MODULES PAD``, it imports numpy, the scipy and pyfftw modules the stages set up with, the runtime
(and through it Zenoh's extension) and the shipped stage modules of this host's processes, then
forks one child per worker the launcher asks for. Each child takes its own session, as a worker
started with ``Popen(start_new_session=True)`` does, rewrites its command line to the one that worker
would have (``python -m aosim.runtime.worker CONFIG``, so tools that find workers by it still do) and
runs :func:`aosim.runtime.worker.main` with that config: the same code path, in a process that had
nothing to import.

Why it is safe to fork: the zygote never opens a bus session, starts no thread and holds no lock
(importing the Zenoh extension starts none: checked on Linux, zenoh 1.10). It counts its threads after
importing; should it find more than one (a BLAS library started a pool because no
``OPENBLAS_NUM_THREADS`` was set, say), each child ``exec``\ s the plain ``python -m
aosim.runtime.worker`` instead: slower, never wrong.

The launcher talks to it through two pipes, one JSON line per message: ``{"op": "fork", "name", "argv"}``
and ``{"op": "signal", "name", "sig"}`` to it; ``{"name", "pid"}`` and ``{"name", "rc"}`` (the exit
status as ``Popen.returncode`` gives it) back. The zygote reaps its children itself and signals only
children it has not reaped, so a pid is never signalled after it could be reused. It exits when the
launcher has closed its pipe and every child has exited. The workers' stdout and stderr are the
launcher's, as before.

Off with ``run.preload = false`` in the manifest or ``AOSIM_PRELOAD=0`` in the environment, and on a
platform with no ``fork``: the launcher then starts each worker with ``Popen`` as before.
"""

from __future__ import annotations

import importlib
import json
import os
import select
import signal
import subprocess
import sys
import threading

# imported before any fork (most of the start-up of a worker otherwise; bench/RESULTS.md §9c); not
# astropy (the science camera imports it when it writes its FITS file, after the last iteration:
# preloading it would put it before the first) nor scipy.ndimage (the end-of-run metrics)
PRELOAD = [
    "numpy",
    "scipy.fft",
    "scipy.linalg",
    "scipy.special",
    "scipy.interpolate",
    "pyfftw",
    "msgpack",
    "aosim.runtime.worker",
    "aosim.runtime.scheduler",
    "aosim.control.queryables",
    "aosim.compose.plan",
]
# after its import, a module's function that loads what its first call would (numba's compiler and the
# compiled kernels: about a second per process otherwise)
WARM_UP = {"aosim.optics.footprint_kernels": "warm_up", "aosim.optics.intensity_kernels": "warm_up"}
POLL_S = 0.05  # how often the zygote looks for exited children when the launcher says nothing


def enabled(manifest) -> bool:
    """Tell whether this host's workers start from a zygote.

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The run's manifest (``run.preload``).

    Returns
    -------
    bool
        ``run.preload`` (default true), unless ``AOSIM_PRELOAD`` is ``0``/``false``/``no``/``off``,
        and only where the platform can fork.
    """
    if os.environ.get("AOSIM_PRELOAD", "").strip().lower() in ("0", "false", "no", "off"):
        return False
    return bool(getattr(manifest.run, "preload", True)) and hasattr(os, "fork") and sys.platform != "win32"


def modules_for(manifest, processes: list[str]) -> list[str]:
    """Return the modules the zygote imports.

    A user's own stage module is imported by its worker only, after the fork.

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The run's manifest.
    processes : list of str
        This host's processes.

    Returns
    -------
    list of str
        :data:`PRELOAD`, the compiled kernels for a run that reads layers with them
        (:func:`aosim.optics.propagation.compiled_for`), and the modules of the shipped stages
        (``aosim.*``) of ``processes``.
    """
    local = {s for p in processes for s in manifest.processes[p]}
    stages = sorted(
        {s.cls.__module__ for s in manifest.services if s.name in local and s.cls.__module__.startswith("aosim.")}
    )
    from aosim.optics.propagation import compiled_for  # numpy only: the kernels are imported by the zygote

    compiled = ["aosim.optics.footprint_kernels", "aosim.optics.intensity_kernels"]
    kernels = compiled if compiled_for(manifest.run.iterations) else []
    return PRELOAD + kernels + [m for m in stages if m not in PRELOAD]


# ------------------------------------------------------------------ the launcher's side
class Zygote:
    """Start a zygote process and hold the launcher's handle on it: forks workers, tracks their exits.

    Parameters
    ----------
    modules : list of str
        What the zygote imports before forking (:func:`modules_for`).
    argvs : list of list of str
        The command lines of the workers it will fork (each child's command line is rewritten to
        its own, so the zygote's is padded to the longest).
    env : dict
        The zygote's (and so the workers') environment.
    """

    def __init__(self, modules: list[str], argvs: list[list[str]], env: dict):
        cmd_r, cmd_w = os.pipe()
        st_r, st_w = os.pipe()
        base = [sys.executable, "-m", __name__, str(cmd_r), str(st_w), json.dumps(modules)]
        need = max((len(_cmdline(a)) for a in argvs), default=0) - len(_cmdline(base)) - 1
        self.proc = subprocess.Popen(
            base + ["#" * max(need, 1)], pass_fds=(cmd_r, st_w), start_new_session=True, env=env
        )
        os.close(cmd_r)
        os.close(st_w)
        self._cmd = os.fdopen(cmd_w, "w", buffering=1)
        self._cond = threading.Condition()
        self.pids: dict[str, int] = {}
        self.codes: dict[str, int] = {}
        self.gone = False  # the zygote's status pipe closed: it exited
        threading.Thread(
            target=self._read, args=(os.fdopen(st_r, "r"),), daemon=True, name="aosim-zygote-status"
        ).start()

    def _read(self, stream) -> None:
        for line in stream:
            msg = json.loads(line)
            with self._cond:
                if "pid" in msg:
                    self.pids[msg["name"]] = msg["pid"]
                if "rc" in msg:
                    self.codes[msg["name"]] = msg["rc"]
                self._cond.notify_all()
        with self._cond:
            self.gone = True
            self._cond.notify_all()

    def _send(self, msg: dict) -> bool:
        try:
            self._cmd.write(json.dumps(msg) + "\n")
            return True
        except (BrokenPipeError, ValueError):  # the zygote exited; ValueError: we closed the pipe
            return False

    def spawn(self, name: str, argv: list[str]) -> ZygoteChild:
        """Ask the zygote to fork one worker.

        Parameters
        ----------
        name : str
            The worker's process name.
        argv : list of str
            The worker's command line (``python -m aosim.runtime.worker CONFIG``).

        Returns
        -------
        ZygoteChild
            The handle on the child.
        """
        self._send({"op": "fork", "name": name, "argv": argv})
        return ZygoteChild(self, name)

    def close(self) -> None:
        """Send no more requests and wait for the zygote, which exits once its children have."""
        try:
            self._cmd.close()
        except BrokenPipeError:
            pass
        self.proc.wait()


class ZygoteChild:
    """Handle a worker forked by a :class:`Zygote`, as the part of ``subprocess.Popen`` the launcher uses.

    That part is ``poll``, ``wait``, ``send_signal``, ``kill``, ``pid``, ``returncode``.

    Parameters
    ----------
    zygote : Zygote
        The zygote that forked it.
    name : str
        The worker's process name.
    """

    LOST = 255  # the zygote died (killed) before it could say how a child ended

    def __init__(self, zygote: Zygote, name: str):
        self.zygote, self.name = zygote, name

    @property
    def pid(self) -> int | None:
        """The child's process id; None until the zygote reported the fork."""
        return self.zygote.pids.get(self.name)

    @property
    def returncode(self) -> int | None:
        """The exit status as ``Popen.returncode`` gives it; None while running (see `poll`)."""
        return self.poll()

    def poll(self) -> int | None:
        """Return the exit status if the child has exited.

        Returns
        -------
        int or None
            The exit status as ``Popen.returncode`` gives it (negative: killed by that signal),
            ``LOST`` (255) when the zygote died before it could say; None while running.
        """
        z = self.zygote
        with z._cond:
            if self.name in z.codes:
                return z.codes[self.name]
            if not z.gone:
                return None
        pid = self.pid  # the zygote is gone: the child (if it was forked) is an orphan now
        if pid is not None and _running(pid):
            return None
        z.codes.setdefault(self.name, self.LOST)
        return z.codes[self.name]

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the child to exit.

        Parameters
        ----------
        timeout : float, optional
            Seconds to wait at most; None waits as long as it takes.

        Returns
        -------
        int
            The exit status, as `poll` gives it.

        Raises
        ------
        subprocess.TimeoutExpired
            When ``timeout`` passed first.
        """
        z = self.zygote
        with z._cond:
            if not z._cond.wait_for(lambda: self.name in z.codes or z.gone, timeout):
                raise subprocess.TimeoutExpired(self.name, timeout or 0.0)
        while (rc := self.poll()) is None:  # an orphan after the zygote died: poll until it is gone
            threading.Event().wait(POLL_S)
        return rc

    def send_signal(self, sig: int) -> None:
        """Signal the child, through the zygote while it lives (never after the child was reaped).

        Parameters
        ----------
        sig : int
            The signal number.
        """
        z = self.zygote
        if not z.gone:
            z._send({"op": "signal", "name": self.name, "sig": int(sig)})
        elif (pid := self.pid) is not None and _running(pid):
            os.kill(pid, sig)

    def terminate(self) -> None:
        """Send SIGTERM to the child."""
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        """Send SIGKILL to the child."""
        self.send_signal(signal.SIGKILL)


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rpartition(")")[2].split()[0] != "Z"
    except OSError:
        return False


def _cmdline(argv: list[str]) -> bytes:
    return b"\0".join(os.fsencode(a) for a in argv) + b"\0"


# ------------------------------------------------------------------- the zygote's side
def preload(modules: list[str]) -> None:
    """Import ``modules`` (and warm up those in :data:`WARM_UP`); one that fails is left to its worker.

    A module that fails to import is skipped silently: the worker's own import raises and names it. A
    warm-up that fails is said on stderr (one line): the run goes on, but each worker then compiles
    the kernels on its first step, which a silent failure would hide (a stale numba cache did).

    Parameters
    ----------
    modules : list of str
        Dotted module names.
    """
    for m in modules:
        try:
            module = importlib.import_module(m)
        except Exception:  # e.g. pyfftw not installed: the worker's own import says so, as before
            continue
        if m in WARM_UP:
            try:
                getattr(module, WARM_UP[m])()
            except Exception as exc:
                print(
                    f"aosim: warm-up of {m}.{WARM_UP[m]} failed in the zygote ({type(exc).__name__}: {exc}); "
                    "each worker compiles its kernels on its first step instead",
                    file=sys.stderr,
                    flush=True,
                )


def _threads() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return threading.active_count()


def serve(cmd_fd: int, st_fd: int) -> list[str] | None:
    """Fork a child per request until the launcher closes the pipe and every child has exited.

    Parameters
    ----------
    cmd_fd : int
        The pipe the launcher's requests come from (one JSON line each).
    st_fd : int
        The pipe forks and exits are reported on (one JSON line each).

    Returns
    -------
    list of str or None
        In a child only, the worker's command line; None in the zygote when it is done.
    """
    children: dict[int, str] = {}  # pid -> name, until reaped
    buf, eof = b"", False

    def say(msg: dict) -> None:
        try:
            os.write(st_fd, (json.dumps(msg) + "\n").encode())
        except OSError:  # the launcher is gone: its children go on, as workers started by Popen would
            pass

    while True:
        ready, _, _ = select.select([] if eof else [cmd_fd], [], [], POLL_S)
        if ready:
            data = os.read(cmd_fd, 65536)
            eof, buf = not data, buf + data
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            msg = json.loads(line)
            if msg["op"] == "signal":
                for pid in [pid for pid, name in children.items() if name == msg["name"]]:
                    os.kill(pid, msg["sig"])  # not reaped yet: the pid is still this child's
                continue
            pid = os.fork()
            if pid == 0:
                _become_child(cmd_fd, st_fd)
                return list(msg["argv"])
            children[pid] = msg["name"]
            say({"name": msg["name"], "pid": pid})
        for pid, rc in _reap(children):
            say({"name": children.pop(pid), "rc": rc})
        if eof and not children:
            return None


def _reap(children: dict[int, str]) -> list[tuple[int, int]]:
    """Reap every child that has exited; return its (pid, exit status as ``Popen.returncode``)."""
    done = []
    while children:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            break
        if pid == 0:
            break
        done.append((pid, os.waitstatus_to_exitcode(status)))
    return done


def _become_child(cmd_fd: int, st_fd: int) -> None:
    os.close(cmd_fd)
    os.close(st_fd)
    os.setsid()  # its own session and process group, as Popen(start_new_session=True) gave
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)


def _set_cmdline(argv: list[str]) -> None:
    """Rewrite this process's command line in the memory the kernel reads it from.

    That is ``/proc/PID/cmdline``, what ``ps`` and ``pgrep -f`` show; Linux only, a no-op
    elsewhere or if it does not fit.
    """
    import ctypes

    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rpartition(")")[2].split()
        start, end = int(fields[45]), int(fields[46])  # arg_start, arg_end: stat fields 48 and 49
    except (OSError, IndexError, ValueError):
        return
    new = _cmdline(argv)
    if len(new) <= end - start:  # the rest as spaces at the end of the last argument (JSON: ignored)
        new = new[:-1] + b" " * (end - start - len(new)) + b"\0"
        ctypes.memmove(start, new, end - start)


def main(argv: list[str]) -> int:
    """Run the zygote: preload, then serve forks; in a forked child, run the worker.

    Parameters
    ----------
    argv : list of str
        ``CMD_FD STATUS_FD MODULES PAD`` (MODULES a JSON list; PAD only lengthens the command line).

    Returns
    -------
    int
        The exit status: 0 for the zygote, the worker's (``aosim.runtime.worker.main``) in a child.
    """
    cmd_fd, st_fd, modules = int(argv[0]), int(argv[1]), json.loads(argv[2])
    preload(modules)
    threads = _threads()
    if threads != 1:
        print(
            f"aosim zygote: {threads} threads after its imports (a BLAS pool? set OPENBLAS_NUM_THREADS=1); "
            "each worker starts as a fresh `python -m aosim.runtime.worker` instead",
            file=sys.stderr,
            flush=True,
        )
    worker_argv = serve(cmd_fd, st_fd)
    if worker_argv is None:
        return 0
    if threads != 1:  # something started a thread in the zygote: forking may have copied a held lock
        os.execv(worker_argv[0], worker_argv)
    _set_cmdline(worker_argv)
    from aosim.runtime import worker

    sys.argv = [worker.__file__, *worker_argv[3:]]
    return worker.main(worker_argv[3:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
