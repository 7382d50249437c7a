"""The run-wide ``status`` a launcher answers for all the processes of a run.

A client polling ``status`` (a dashboard, ``aosim ps``, a notebook widget) should wake one process per
query, not every process of the run: with one process per service on two cores, five replies per
query cost the run ~2 % at 20 queries a second. The launcher already follows every service's
per-iteration progress report, and each process publishes its hold state when it changes (on
``ctlstate/<process>``), so the launcher has all a status holds without asking anyone.

The figures are those of the processes' own control servers (``ctl/_run/<process>`` still answers
``status`` exactly): ``iteration`` is the next iteration a process starts (all its services have
finished the ones before); a held process reports the iteration it holds at. A hold state and the
progress reports travel on their own keys, so a status may lag the processes by the bus latency; a
client that set a hold point waits for ``iteration == hold point`` (``Simulation.wait_held``).
"""

from __future__ import annotations

import time


class RunStatus:
    """Per-process status from progress reports and hold states (no I/O; the launcher feeds it).

    ``processes``: {process: [service, ...]}; ``calibration``: iterations before the loop;
    ``total``: calibration + loop iterations.
    """

    def __init__(self, processes: dict[str, list[str]], calibration: int, total: int):
        self.processes = {p: list(s) for p, s in processes.items()}
        self.calibration, self.total = int(calibration), int(total)
        self.states: dict[str, dict] = {}            # process -> {held, hold_at, iteration}
        self.first: dict[str, tuple[int, float]] = {}  # process -> (iteration, monotonic s) of its first report
        self.process_of = {s: p for p, names in self.processes.items() for s in names}

    def on_state(self, msg: dict) -> None:
        """A hold state published by a process: {process, held, hold_at, iteration}."""
        p = msg.get("process")
        if p in self.processes and isinstance(msg.get("held"), bool) and isinstance(msg.get("iteration"), int):
            hold_at = msg.get("hold_at")
            self.states[p] = {"held": msg["held"], "iteration": msg["iteration"],
                              "hold_at": hold_at if isinstance(hold_at, int) else None}

    def on_progress(self, service: str, k: int, now: float | None = None) -> None:
        """A service finished iteration ``k``: the first report of a process starts its rate clock."""
        p = self.process_of.get(service)
        if p is not None and p not in self.first:
            self.first[p] = (k + 1, time.monotonic() if now is None else now)

    def _next_iteration(self, process: str, progress_k: dict[str, int]) -> int:
        return min(progress_k.get(s, -1) for s in self.processes[process]) + 1

    def snapshot(self, alive: list[str], progress_k: dict[str, int], now: float | None = None) -> list[dict]:
        """One status dict per process in ``alive`` (in manifest order), as ``ctl/_run`` answers it.

        ``progress_k``: {service: last iteration it finished}. ``rate_hz``: iterations a second since
        the process's first report.
        """
        now = time.monotonic() if now is None else now
        out = []
        for p in self.processes:
            if p not in alive:
                continue
            it = self._next_iteration(p, progress_k)
            state = self.states.get(p, {})
            held = bool(state.get("held"))
            if held:
                it = state["iteration"]
            i0, t0 = self.first.get(p, (it, now))
            out.append({"process": p, "services": self.processes[p], "iteration": it,
                        "loop_iteration": it - self.calibration, "iterations": self.total, "held": held,
                        "hold_at": state.get("hold_at"),
                        "rate_hz": (it - i0) / (now - t0) if now > t0 else 0.0})
        return out
