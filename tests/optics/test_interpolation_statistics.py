"""Reading a layer between its pixels smooths the phase: by how much, for bilinear and cubic reads.

A layer read at a sub-pixel offset f is the linear filter g(x) = Σ_k w_k(f) φ(x + k) of its grid values,
so its structure function is D_g(Δ) = Σ_kl w_k w_l [D(Δ + k − l) − D(k − l)] (k, l the 2-D tap offsets,
w the product of the x and y tap weights). With the grid values of a von Kármán screen (the infinite
screens are exact at the grid points) this predicts D_g / D at small lags: the bilinear read keeps 67 %
of D at a one-pixel lag for f = (½, ½), the cubic (Keys) read 79 % (docs/physics.md). Measured here on
exact screens read by :func:`aosim.optics.propagation.path_opd`.

Tolerance: the ratio D_g(1) / D(1) is measured per screen (the same screen's grid values give D, so most
of the screen-to-screen scatter cancels); the mean over independent screens must lie within 4 standard
errors of the mean (its spread over the screens, / √S) of the prediction, plus 0.5 % for the finite
footprint's edge (the lags reach 3 px past a 150-px footprint). A wrong tap weight moves the ratio by
several per cent, far outside.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from aosim.optics.footprint_kernels import keys_weights
from aosim.optics.propagation import path_opd
from aosim.optics.turbulence import von_karman_structure_function
from aosim.services.atmos.screens import InfinitePhaseScreen

DX, R0, L0 = 0.1, 0.5, 25.0  # m/px, m (5 px), m
M, N, F = 170, 150, (0.5, 0.5)  # window, footprint (px), sub-pixel offset


def _taps(f: float, interpolation: str) -> dict[int, float]:
    if interpolation == "bilinear":
        return {0: 1.0 - f, 1: f}
    return dict(zip((-1, 0, 1, 2), (float(w) for w in keys_weights(f))))


def predicted_ratio(interpolation: str, lag_px: int = 1) -> float:
    """D_g / D at ``lag_px`` along x for the offset F, from the exact von Kármán D at the grid lags."""

    def d(ax, ay):
        return float(von_karman_structure_function(math.hypot(ax, ay) * DX, R0, L0))

    wx, wy = _taps(F[0], interpolation), _taps(F[1], interpolation)
    w = {(i, j): wx[i] * wy[j] for i in wx for j in wy}
    total = sum(
        wk * wl * (d(lag_px + k[0] - l[0], k[1] - l[1]) - d(k[0] - l[0], k[1] - l[1]))
        for k, wk in w.items()
        for l, wl in w.items()  # noqa: E741 - the tap offsets are k and l in the formula
    )
    return total / d(lag_px, 0)


def test_prediction_cubic_keeps_more_small_scale_power_than_bilinear():
    bilinear, cubic = predicted_ratio("bilinear"), predicted_ratio("cubic")
    assert 0.62 < bilinear < 0.72 and 0.75 < cubic < 0.83, (bilinear, cubic)


@pytest.mark.parametrize("interpolation", ["bilinear", "cubic"])
def test_structure_function_of_a_read_layer_is_the_predicted_one(interpolation):
    ratios = []
    for seed in range(12):
        screen = InfinitePhaseScreen(M, DX, R0, L0, np.random.default_rng(seed))
        layer = np.ascontiguousarray(screen.window)
        g = path_opd(layer[None], [0.0], [F], DX, [0.0, 0.0], N, interpolation=interpolation).astype(np.float64)
        raw = layer.astype(np.float64)
        d_read = np.mean((g[:, 1:] - g[:, :-1]) ** 2)
        d_grid = np.mean((raw[:, 1:] - raw[:, :-1]) ** 2)
        ratios.append(d_read / d_grid)
    ratios = np.array(ratios)
    mean, sem = ratios.mean(), ratios.std(ddof=1) / math.sqrt(len(ratios))
    expected = predicted_ratio(interpolation)
    assert abs(mean - expected) < 4 * sem + 0.005 * expected, (mean, sem, expected)
    print(f"{interpolation}: D_read(1) / D(1) = {mean:.4f} ± {sem:.4f}, predicted {expected:.4f}")
