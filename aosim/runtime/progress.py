"""Progress for long work: the iteration line (rate, ETA), the start-up display, and the hook through
which a stage says what its set-up is doing.

A stage with a long ``setup`` reports its phase with :func:`report_setup`::

    from aosim.runtime.progress import report_setup

    def setup(self, ctx):
        for i, layer in enumerate(self.params.layers):
            report_setup(f"building layer {i + 1} of {len(self.params.layers)}")
            ...

The worker process publishes the latest phase in its set-up heartbeat (docs/startup.md), so the
launcher shows "atmos: setting up atmos (1/1): building layer 2 of 3". Outside a worker (tests of the
physics, single-process runs) the call does nothing; a stage that never calls it still works, and its
heartbeat says which service is setting up.
"""

from __future__ import annotations

import sys
import threading
import time

_reporter = None            # set by the worker process (worker.py) while its stages set up
_reporter_lock = threading.Lock()


def report_setup(phase: str) -> None:
    """Say what this stage's set-up is doing now ("measuring interaction matrix 120/400"); cheap
    (no I/O: the heartbeat thread sends the latest phase), safe from any thread, a no-op where no
    worker listens."""
    fn = _reporter
    if fn is not None:
        fn(str(phase)[:200])


def set_setup_reporter(fn) -> None:
    """Install (or with None remove) the process's receiver of :func:`report_setup` phases."""
    global _reporter
    with _reporter_lock:
        _reporter = fn


class Progress:
    # when output is not a terminal, a start-up line at most this often (and at least as often)
    SETUP_PLAIN_EVERY_S = 5.0

    def __init__(self, label: str, total: int, stream=sys.stderr, enabled: bool = True):
        self.label, self.total, self.stream, self.enabled = label, total, stream, enabled
        self.t0 = time.monotonic()
        self.last_print = 0.0
        self.tty = getattr(stream, "isatty", lambda: False)()
        self._last_decile = -1
        self._setup_t0 = self.t0
        self._setup_print = None    # when the last start-up line was written (None: none yet)
        self._setup_width = 0

    def update(self, done: int) -> None:
        if not self.enabled or self.total <= 0:
            return
        now = time.monotonic()
        elapsed = now - self.t0
        rate = done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        line = f"[{self.label}] {done}/{self.total}  {rate:7.1f} it/s  ETA {eta:6.1f} s"
        if self.tty:
            if now - self.last_print > 0.1 or done == self.total:
                self.stream.write("\r" + line)
                self.stream.flush()
                self.last_print = now
        else:
            decile = done * 10 // self.total
            if decile != self._last_decile:
                self._last_decile = decile
                self.stream.write(line + "\n")
                self.stream.flush()

    def setup(self, waiting: list[tuple[str, str]], ready: int, total: int) -> None:
        """While the run starts: ``waiting`` = [(participant, latest phase)] of those not ready yet.
        A terminal gets one line rewritten in place; a log a line every SETUP_PLAIN_EVERY_S."""
        if not self.enabled:
            return
        now = time.monotonic()
        who = "; ".join(f"{name}: {phase}" for name, phase in waiting) or "-"
        line = f"[{self.label}] starting {now - self._setup_t0:5.0f} s, {ready}/{total} ready; setting up: {who}"
        if self.tty:
            if self._setup_print is None or now - self._setup_print >= 0.2:
                line = line[:max(40, _columns() - 1)]
                self.stream.write("\r" + line.ljust(self._setup_width))
                self.stream.flush()
                self._setup_width, self._setup_print = max(len(line), self._setup_width), now
        elif self._setup_print is None and now - self._setup_t0 >= 1.0 or (
                self._setup_print is not None and now - self._setup_print >= self.SETUP_PLAIN_EVERY_S):
            self.stream.write(line + "\n")
            self.stream.flush()
            self._setup_print = now

    def setup_done(self, total: int) -> None:
        """Every participant is ready: say how long start-up took; the iteration clock starts now."""
        now = time.monotonic()
        if self.enabled:
            end = "\r" + " " * self._setup_width + "\r" if self.tty and self._setup_width else ""
            self.stream.write(f"{end}[{self.label}] all {total} participants ready after "
                              f"{now - self._setup_t0:.1f} s\n")
            self.stream.flush()
        self.t0 = now

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _columns() -> int:
    import shutil
    return shutil.get_terminal_size((120, 24)).columns
