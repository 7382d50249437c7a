"""The stall watchdog: a process that makes no progress is named, "not responding" or "gone".

Every worker keeps its heartbeat (member.py, ``setup/<process>``, every 0.5 s by default) after the
start barrier, saying what its loop does now (:func:`describe`): "iteration 120: in recon.step()",
"iteration 121: waiting for wfs.slopes of iteration 120", "iteration 40: waiting for credits". The
launcher follows each process's finished iterations (stamps.py); a process that finishes none for
``run.stall_timeout_s`` (while not held by the control plane, not done, not past its last
iteration) stalls the run, and the watchdog says why, for each process that stalled:

* **gone**: its process exited, or it left the bus;
* **not responding**: its heartbeat stopped too (stopped with SIGSTOP, hung with the interpreter
  blocked, starved); its bus token may still be there. For a process of this host the launcher also
  reads its state from ``/proc`` ("stopped (SIGSTOP)", "running", ...);
* **stuck in a step**: it still heartbeats, and says it is inside a stage's ``step()``.

The others, which only wait on those, are listed with what they wait for. When a process's bus
link times out first (``bus.lease_ms``: 10 s by default, before any sensible stall timeout), its
token vanishes: :func:`lost_message` then says "not responding" if its process is still there and
"gone" if it exited, rather than one guess for both.
"""

from __future__ import annotations

import time
from pathlib import Path

HEARTBEAT_SILENT_S = 5.0  # ten heartbeat periods at the default 0.5 s (member.heartbeat_period), or
# half the stall timeout if that is shorter
_STATES = {
    "R": "running",
    "S": "sleeping",
    "D": "in uninterruptible I/O",
    "T": "stopped (SIGSTOP)",
    "t": "stopped by a tracer",
    "Z": "a zombie",
    "X": "dead",
}


def describe(activity: tuple | None) -> str:
    """Say in words what a loop does.

    Parameters
    ----------
    activity : tuple or None
        ``ProcessRunner.activity`` (scheduler.py): ``("step", service, k)``,
        ``("frame", source, port, k)`` or ``("credits", service, k)``; None before the first
        iteration.

    Returns
    -------
    str
        E.g. "iteration 120: in recon.step()".
    """
    if not activity:
        return "running: before its first iteration"
    what = activity[0]
    if what == "step":
        return f"iteration {activity[2]}: in {activity[1]}.step()"
    if what == "frame":
        return f"iteration {activity[3] + 1}: waiting for {activity[1]}.{activity[2]} of iteration {activity[3]}"
    if what == "credits":
        return f"iteration {activity[2]}: waiting for credits (its consumers of {activity[1]} are behind)"
    return f"running: {activity}"


def process_state(pid: int) -> str | None:
    """Return the state of process ``pid`` on this host in words (from /proc).

    Parameters
    ----------
    pid : int
        The process id.

    Returns
    -------
    str or None
        E.g. "running", "stopped (SIGSTOP)"; None if it is not there.
    """
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    code = stat.rsplit(")", 1)[1].split()[0]  # the command name may hold spaces and parentheses
    return _STATES.get(code, f"state {code}")


def _exit_text(rc: int) -> str:
    return f"signal {-rc}" if rc < 0 else f"code {rc}"


def lost_message(name: str, child, lease_ms: int) -> str:
    """Say why participant ``name`` left the bus before it was done.

    Parameters
    ----------
    name : str
        The participant's name.
    child : subprocess.Popen or aosim.runtime.zygote.ZygoteChild or None
        Its process when it runs on this host (None elsewhere).
    lease_ms : int
        The bus's lease (``bus.lease_ms``), in milliseconds.

    Returns
    -------
    str
        "gone: ..." or "not responding: ...".
    """
    if child is None:
        return (
            f"gone: it left the bus before finishing (its process died, stopped responding for longer than "
            f"bus.lease_ms = {lease_ms} ms, or its link was cut)"
        )
    rc = child.poll()
    if rc is not None:
        return f"gone: its process exited with {_exit_text(rc)} before finishing"
    state = process_state(child.pid) or "still there"
    return (
        f"not responding: its bus link timed out (no keep-alive within bus.lease_ms = {lease_ms} ms) "
        f"while its process {child.pid} is {state}"
    )


class StallWatchdog:
    """Find the processes that finish no iteration for ``run.stall_timeout_s``, and say why.

    Checked by the launcher's watch loop once start-up is over.

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The run's manifest (``run.stall_timeout_s``, processes).
    member : aosim.transport.member.Member
        The launcher's bus membership (heartbeat phases, who is gone).
    watcher : aosim.runtime.launcher.RunWatcher
        Who is done.
    progress : aosim.runtime.launcher.RunProgress
        The processes' finished iterations and hold states.
    children : dict
        Process name -> its ``subprocess.Popen`` (or ``ZygoteChild``), for this host's processes.
    """

    def __init__(self, manifest, member, watcher, progress, children: dict):
        self.timeout_s = float(manifest.run.stall_timeout_s)
        self.where = f"run.stall_timeout_s = {self.timeout_s:g} s, {manifest.path}"
        self.processes = list(manifest.processes)
        self.member, self.watcher, self.progress, self.children = member, watcher, progress, children
        self.total = progress.completion.total
        self.seen: dict[str, tuple[int, float]] = {}  # process -> (last iteration, when it changed)
        self.fired = False

    def _snapshot(self) -> tuple[dict, bool]:
        with self.progress.lock:
            last_k = dict(self.progress.completion.last_k)
            held = any(st.get("held") for st in self.progress.run_status.states.values())
        return last_k, held

    def check(self, now: float | None = None) -> list[tuple[str, str]]:
        """Return the stalled processes to report, once (the run then stops).

        Parameters
        ----------
        now : float, optional
            The time, in seconds of ``time.monotonic``; default now.

        Returns
        -------
        list of tuple of (str, str)
            ``(process, what)``: the culprits ("gone", "not responding", "stuck in a step" or
            "stalled") with the details; empty when nothing stalled or after it fired.
        """
        if not self.timeout_s or self.fired:
            return []
        now = time.monotonic() if now is None else now
        last_k, held = self._snapshot()
        stalled = []
        for p in self.processes:
            k = last_k.get(p, -1)
            seen = self.seen.get(p)
            # held by the control plane (hold, step), finished or done: no clock runs
            if (
                seen is None
                or seen[0] != k
                or held
                or self.watcher.is_done(p)
                or (self.total is not None and k >= self.total - 1)
            ):
                self.seen[p] = (k, now)
            elif now - seen[1] >= self.timeout_s:
                stalled.append(p)
        if not stalled:
            return []
        self.fired = True
        # the others that stopped too, a little later (they wait on the first): named with it
        quiet = self._quiet_s()
        stalled += [p for p in self.processes if p not in stalled and now - self.seen[p][1] >= quiet]
        return self._blame(stalled, now)

    def _quiet_s(self) -> float:
        """Return the silence, in seconds, that makes a heartbeat "stopped" (and an idle process one of the stalled)."""
        return min(HEARTBEAT_SILENT_S, self.timeout_s / 2)

    def _blame(self, stalled: list[str], now: float) -> list[tuple[str, str]]:
        with self.member.lock:
            heard = dict(self.member.phase)
            gone = set(self.member.gone)
        kinds, texts = {}, {}
        for p in stalled:
            text, when = heard.get(p, ("no word", float("-inf")))
            texts[p] = f"last said {text!r} {now - when:.0f} s ago" if when > float("-inf") else "never heard"
            child = self.children.get(p)
            if (child is not None and child.poll() is not None) or (child is None and p in gone):
                kinds[p] = "gone"
            elif now - when >= self._quiet_s():
                kinds[p] = "not responding"
            elif ".step()" in text:
                kinds[p] = "stuck in a step"
        culprits = [p for p in stalled if p in kinds] or stalled  # nobody to blame: a deadlock
        waiting = [p for p in stalled if p not in culprits]
        found = []
        for p in culprits:
            child = self.children.get(p)
            kind = kinds.get(p, "stalled")
            idle = now - self.seen[p][1]
            detail = [f"no iteration finished for {idle:.0f} s ({self.where})"]
            if kind == "gone":
                detail.append(
                    f"its process exited with {_exit_text(child.returncode)}"
                    if child is not None
                    else "it left the bus"
                )
            elif kind == "not responding":
                detail.append(f"no heartbeat either; its bus token is {'gone' if p in gone else 'still there'}")
                if child is not None and (state := process_state(child.pid)):
                    detail.append(f"its process {child.pid} is {state}")
            elif kind == "stuck in a step":
                detail.append("still responding, but the stage's step() does not return")
            detail.append(texts[p])
            if waiting:
                detail.append("waiting on it: " + ", ".join(f"{w} ({texts[w]})" for w in waiting))
            found.append((p, f"{kind}: " + "; ".join(detail)))
        return found
