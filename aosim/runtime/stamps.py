"""When each process finished each iteration: batched by the processes, merged by the launchers.

A launcher needs every iteration's finish time (the run's iteration-time statistics) and each process's
latest iteration (progress line, run status), but not a message per iteration: following every
service's per-iteration ``progress/<service>`` report cost the launcher ~10 % of a core in scao-8m
(one process per service, ~1100 reports a second) and each worker a send more per iteration. A process
publishes ``stamps/<process>`` = {process, k0, t: [wall s at which it finished k0, k0 + 1, ...]} every
``interval_s`` instead, and when it holds or finishes. ``progress/<service>`` stays per iteration, for
the credits of remote consumers only.
"""

from __future__ import annotations

import time

from aosim.runtime.timing import Durations

STAMP_INTERVAL_S = 0.1


class StampBatch:
    """Batch the finish times of consecutive iterations and send them every ``interval_s`` (publisher side).

    Iterations are counted from ``k0`` (0 unless resumed) in the order they finish.

    Parameters
    ----------
    process : str
        This process's name.
    send : callable
        ``send(message)`` publishes a dict ``{process, k0, t}``, ``t`` wall times in seconds.
    interval_s : float, default STAMP_INTERVAL_S
        Seconds between two batches.
    """

    def __init__(self, process: str, send, interval_s: float = STAMP_INTERVAL_S):
        self.process, self.send, self.interval_s = process, send, float(interval_s)
        self.k0 = 0
        self.times: list[float] = []
        self.last_flush = time.monotonic()

    def finished(self) -> None:
        """Note that the process finished its next iteration (all its services)."""
        self.times.append(time.time())
        if time.monotonic() - self.last_flush >= self.interval_s:
            self.flush()

    def flush(self) -> None:
        """Send the finish times held so far (nothing if none)."""
        self.last_flush = time.monotonic()
        if not self.times:
            return
        times, self.times = self.times, []
        self.send({"process": self.process, "k0": self.k0, "t": times})
        self.k0 += len(times)


class Completion:
    """Merge the stamp batches of ``processes`` (launcher side).

    ``last_k[p]``: the last iteration process p finished. An iteration is complete when every process
    has finished it, at the latest of their finish times; ``iteration_ms`` (``Durations``, ms) holds the
    times between consecutive complete iterations from ``first_timed`` on (the loop, not calibration).
    Only unfinished iterations are kept, so memory does not grow with the run.

    Parameters
    ----------
    processes : list of str
        The run's processes.
    first_timed : int, default 0
        The first iteration of the loop (after calibration).
    total : int, optional
        Iterations of the run: no batch may reach beyond them.
    """

    def __init__(self, processes: list[str], first_timed: int = 0, total: int | None = None):
        self.processes = list(processes)
        self.first_timed = int(first_timed)
        self.total = total  # iterations of the run: no batch may reach beyond them
        self.rejected = 0  # batches refused for values out of bounds
        self.last_k: dict[str, int] = {}
        self.finished_at: dict[int, float] = {}
        self.next = 0  # next iteration to complete
        self.last: tuple[int, float] | None = None
        self.iteration_ms = Durations()

    def add(self, msg: dict) -> str | None:
        """Merge one batch.

        Parameters
        ----------
        msg : dict
            ``{process, k0, t}``, ``t`` the wall times (seconds) at which it finished k0, k0 + 1, ...

        Returns
        -------
        str or None
            Its process; None if the message is not a valid batch (or out of bounds).
        """
        p, k0, times = msg.get("process"), msg.get("k0"), msg.get("t")
        if p not in self.processes or not isinstance(k0, int) or not isinstance(times, list):
            return None
        if k0 < 0 or (self.total is not None and k0 + len(times) > self.total):
            # never trusted: one forged batch at k0 = 10**8 once froze the launcher for ~25 s
            self.rejected += 1
            return None
        for i, t in enumerate(times):
            k = k0 + i
            if isinstance(t, float) and k >= self.next:
                self.finished_at[k] = max(t, self.finished_at.get(k, 0.0))
        if times:
            self.last_k[p] = max(k0 + len(times) - 1, self.last_k.get(p, -1))
        self._complete()
        return p

    def done_through(self) -> int:
        """Return the last iteration every process has finished.

        Returns
        -------
        int
            That iteration; -1 when none yet.
        """
        return min(self.last_k.get(p, -1) for p in self.processes)

    def _complete(self) -> None:
        k_min = self.done_through()
        while self.next <= k_min:
            kc = self.next
            self.next += 1
            stamp = self.finished_at.pop(kc, None)
            if stamp is None or kc < self.first_timed - 1:
                continue  # a batch the ring dropped, or calibration: no interval
            if self.last is not None and self.last[0] == kc - 1:
                self.iteration_ms.add((stamp - self.last[1]) * 1e3)
            self.last = (kc, stamp)
