"""Streaming duration statistics: exact count, mean and last; the median within its 0.25 % bound."""

from __future__ import annotations

import statistics

import numpy as np
import pytest

from aosim.runtime.timing import Durations


def test_empty_has_no_figures():
    d = Durations()
    assert (d.count, d.mean, d.median, d.last, len(d)) == (0, None, None, None, 0)


@pytest.mark.parametrize("n", [1, 2, 7, 1000, 20001])
def test_median_within_a_quarter_percent_of_the_exact_one(n):
    rng = np.random.default_rng(n)
    values = rng.lognormal(np.log(3.0), 0.4, n)  # iteration times around 3 ms
    d = Durations()
    for v in values:
        d.add(float(v))
    assert d.count == n and d.last == values[-1]
    assert d.mean == pytest.approx(float(values.mean()), rel=1e-12)
    # the median is read as the centre of its bin, at most half a 0.5 %-wide bin from the true value
    assert d.median == pytest.approx(statistics.median(values), rel=2.5e-3)


def test_out_of_range_values_are_counted_in_the_end_bins():
    d = Durations()
    for v in (0.0, -1.0, 1e-12, 1e12):
        d.add(v)
    assert d.count == 4 and d.median is not None and d.median < 1e-5


def test_memory_does_not_grow_with_the_count():
    d = Durations()
    size = d._bins.nbytes
    for _ in range(100_000):
        d.add(2.5)
    assert d._bins.nbytes == size and d.median == pytest.approx(2.5, rel=2.5e-3)
