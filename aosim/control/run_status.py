"""The run-wide ``status`` a launcher answers for all the processes of a run.

A client polling ``status`` (a dashboard, ``aosim ps``, a notebook widget) should wake one process per
query, not every process of the run. The launcher already follows when each process finished each
iteration (``stamps/<process>``, every 0.1 s: see stamps.py), and each process publishes its hold
state when it changes (on ``ctlstate/<process>``), so the launcher has all a status holds without
asking anyone.

The figures are those of the processes' own control servers (``ctl/_run/<process>`` still answers
``status`` exactly): ``iteration`` is the next iteration a process starts (all its services have
finished the ones before); a held process reports the iteration it holds at. A hold state and the
stamps travel on their own keys, and stamps every 0.1 s, so a running process's iteration may trail
by that much; a client that set a hold point waits for ``iteration == hold point`` (``Simulation.wait_held``).
While clients follow ``aosim/<run>/status``, the launcher also pushes this status there every 0.1 s,
so that clients polling it wake no process of the run at all (``Simulation.status``).
"""

from __future__ import annotations

import time


class RunStatus:
    """Keep the per-process status from finished iterations and hold states (no I/O; the launcher feeds it).

    Parameters
    ----------
    processes : dict of str to list of str
        ``{process: [service, ...]}``.
    calibration : int
        Iterations before the loop.
    total : int
        Calibration + loop iterations.
    """

    def __init__(self, processes: dict[str, list[str]], calibration: int, total: int):
        self.processes = {p: list(s) for p, s in processes.items()}
        self.calibration, self.total = int(calibration), int(total)
        self.states: dict[str, dict] = {}  # process -> {held, hold_at, iteration}
        self.first: dict[str, tuple[int, float]] = {}  # process -> (k, wall s) of its first finished iteration

    def on_state(self, msg: dict) -> None:
        """Take a hold state published by a process.

        Parameters
        ----------
        msg : dict
            ``{process, held, hold_at, iteration}``; anything else is ignored.
        """
        p = msg.get("process")
        if p in self.processes and isinstance(msg.get("held"), bool) and isinstance(msg.get("iteration"), int):
            hold_at = msg.get("hold_at")
            self.states[p] = {
                "held": msg["held"],
                "iteration": msg["iteration"],
                "hold_at": hold_at if isinstance(hold_at, int) else None,
            }

    def started(self, process: str, k: int, t_wall: float) -> None:
        """Note that ``process`` finished iteration ``k`` at ``t_wall``: the first starts its rate clock.

        Parameters
        ----------
        process : str
            The process.
        k : int
            The iteration it finished.
        t_wall : float
            When, in wall seconds of its clock.
        """
        if process in self.processes and process not in self.first:
            self.first[process] = (int(k), float(t_wall))

    def snapshot(self, alive: list[str], last_k: dict[str, int], now: float | None = None) -> list[dict]:
        """Return one status dict per process in ``alive`` (in manifest order), as ``ctl/_run`` answers it.

        Parameters
        ----------
        alive : list of str
            The processes alive (ready, neither done nor lost).
        last_k : dict of str to int
            ``{process: last iteration it finished}``.
        now : float, optional
            Wall seconds; default this clock.

        Returns
        -------
        list of dict
            ``process``, ``services``, ``iteration``, ``loop_iteration``, ``iterations``, ``held``,
            ``hold_at``, ``rate_hz`` (iterations finished a second since the process's first one,
            falling while it holds).
        """
        now = time.time() if now is None else now
        out = []
        for p in self.processes:
            if p not in alive:
                continue
            it = last_k.get(p, -1) + 1
            state = self.states.get(p, {})
            held = bool(state.get("held"))
            if held:
                it = state["iteration"]
            k0, t0 = self.first.get(p, (0, now))
            out.append(
                {
                    "process": p,
                    "services": self.processes[p],
                    "iteration": it,
                    "loop_iteration": it - self.calibration,
                    "iterations": self.total,
                    "held": held,
                    "hold_at": state.get("hold_at"),
                    "rate_hz": max(last_k.get(p, -1) - k0, 0) / (now - t0) if now > t0 else 0.0,
                }
            )
        return out
