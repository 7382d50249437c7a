"""Durations of a run's steps and iterations in memory that does not grow with the run.

A day-long study of scao-8m does ~2·10⁷ iterations: a Python list of every step time of five
services would hold ~3 GB by its end. ``Durations`` keeps the count, the sum, the last value and a
histogram with logarithmic bins 0.5 % wide, from which the median is read to within half a bin
(≤ 0.25 %); values outside [1 ns, 10⁶ s] land in the end bins.
"""

from __future__ import annotations

import math

import numpy as np

_LO_MS = 1e-6  # 1 ns
_HI_MS = 1e9  # 10⁶ s
_RATIO = 1.005  # bin width: 0.5 %
_LOG_RATIO = math.log(_RATIO)
_N_BINS = int(math.ceil(math.log(_HI_MS / _LO_MS) / _LOG_RATIO)) + 1


class Durations:
    """Keep streaming statistics of durations in ms: ``add``, ``count``, ``mean``, ``last``, ``median``."""

    def __init__(self):
        self.count = 0
        self.total = 0.0
        self.last: float | None = None
        self._bins = np.zeros(_N_BINS, dtype=np.int64)  # ~37 KB

    def add(self, ms: float) -> None:
        """Add one duration.

        Parameters
        ----------
        ms : float
            The duration, in milliseconds.
        """
        self.count += 1
        self.total += ms
        self.last = ms
        i = int(math.log(ms / _LO_MS) / _LOG_RATIO) if ms > _LO_MS else 0
        self._bins[min(max(i, 0), _N_BINS - 1)] += 1

    def __len__(self) -> int:
        return self.count

    @property
    def mean(self) -> float | None:
        """Mean duration in milliseconds; None before the first."""
        return self.total / self.count if self.count else None

    @property
    def median(self) -> float | None:
        """Median duration in milliseconds, to within 0.25 %; None before the first.

        The middle value (mean of the two middle ones for an even count), read as the geometric
        centre of the bin that holds it.
        """
        if not self.count:
            return None
        cum = np.cumsum(self._bins)
        mids = [(self.count - 1) // 2, self.count // 2]  # 0-based ranks of the middle values
        vals = [_LO_MS * _RATIO ** (int(np.searchsorted(cum, r, side="right")) + 0.5) for r in mids]
        return 0.5 * (vals[0] + vals[1])
