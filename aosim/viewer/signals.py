"""A viewer's process: its signals (stop, pause, resume) and its CPU priority.

SIGINT/SIGTERM stop a viewer cleanly; ``kill -USR1`` pauses it (it leaves the bus, so the run stops
sending to it, and keeps its recording), ``kill -USR2`` resumes it.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable
from types import FrameType

from aosim.errors import AosimError


class Guard:
    """Route the viewer's signals to events while it runs (a context manager, main thread only).

    SIGINT/SIGTERM set ``stop``; SIGUSR1 sets ``pause`` and SIGUSR2 clears it (where the platform
    has them). The old handlers are restored after.

    Parameters
    ----------
    stop : threading.Event
        Set by SIGINT/SIGTERM.
    pause : threading.Event
        Set by SIGUSR1, cleared by SIGUSR2.
    """

    def __init__(self, stop: threading.Event, pause: threading.Event):
        self.event, self.pause = stop, pause
        self.old: dict = {}
        self.signalled = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.old[sig] = signal.signal(sig, self._handler)
            for name, action in (("SIGUSR1", self.pause.set), ("SIGUSR2", self.pause.clear)):
                if hasattr(signal, name):
                    self.old[getattr(signal, name)] = signal.signal(getattr(signal, name), _calling(action))
        return self

    def _handler(self, signum, frame):
        self.signalled = signum
        self.event.set()

    def __exit__(self, *exc):
        for sig, old in self.old.items():
            signal.signal(sig, old)


def _calling(action: Callable[[], object]) -> Callable[[int, FrameType | None], None]:
    """Return a signal handler that calls ``action()`` (a pause event's set or clear)."""

    def handler(signum: int, frame: FrameType | None) -> None:
        action()

    return handler


PRIORITIES = ("idle", "low", "normal")
LOW_NICENESS = 10


def lower_priority(priority: str) -> str:
    """Lower this process's CPU scheduling priority, for every thread it has and will create.

    The Rerun and Zenoh threads, and the Rerun server a viewer starts, inherit it. ``aosim view``
    calls it before ``run_viewer``; the library function itself leaves its caller's priority alone.

    Parameters
    ----------
    priority : str
        "idle" — Linux SCHED_IDLE, a class below every niceness: the scheduler gives the process a
        CPU only when no normal task wants it, and a waking idle task never preempts one; "low" —
        niceness +10 (about a tenth of a normal task's share of a contested CPU); "normal" —
        unchanged.

    Returns
    -------
    str
        The priority now in effect: "idle" falls back to "low" where SCHED_IDLE is not available
        (not Linux), "low" to "normal" where the niceness cannot be changed.

    Raises
    ------
    AosimError
        For a priority not in PRIORITIES.
    """
    if priority not in PRIORITIES:
        raise AosimError(f"viewer priority {priority!r}: expected one of {', '.join(PRIORITIES)}")
    if priority == "idle" and hasattr(os, "SCHED_IDLE"):
        try:
            # a policy is per thread on Linux: set it on every thread that exists already
            for tid in (int(t) for t in os.listdir("/proc/self/task")):
                os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
            return "idle"
        except (OSError, ValueError):
            pass
    if priority in ("idle", "low"):
        try:
            os.nice(LOW_NICENESS)
            return "low"
        except OSError:
            pass
    return "normal"
