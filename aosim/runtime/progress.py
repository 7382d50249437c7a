"""Progress line for long runs: iterations, rate and ETA."""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, label: str, total: int, stream=sys.stderr, enabled: bool = True):
        self.label, self.total, self.stream, self.enabled = label, total, stream, enabled
        self.t0 = time.monotonic()
        self.last_print = 0.0
        self.tty = getattr(stream, "isatty", lambda: False)()
        self._last_decile = -1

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

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()
