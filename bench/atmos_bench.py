"""Infinite phase screens at scale: set-up time, memory and extension cost per iteration.

Prints, for the paper's ELT atmosphere (three 42 m layers at ~1 cm, L0 = 25 m) and smaller
windows, the set-up time of all layers together, the peak resident memory of this process, the
cost of extending each layer for one 5 ms step (its wind speed × 5 ms) and of copying its window
out. ``--compare`` also times the dense-stencil reference (services.atmos.stencil_screen) where
it can finish (n ≤ 256 by default: it is O(n³)).

    .venv/bin/python bench/atmos_bench.py                 # the ELT case (about a minute)
    .venv/bin/python bench/atmos_bench.py --n 256 --compare
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from aosim.services.atmos.screens import InfinitePhaseScreen
from aosim.services.atmos.stencil_screen import StencilPhaseScreen

#: (height m, Cn² fraction, wind m/s, direction deg): the elt-42m manifest's layers
ELT_LAYERS = [(0.0, 0.5, 10.0, 0.0), (2000.0, 0.3, 15.0, 60.0), (10000.0, 0.2, 20.0, 135.0)]


def peak_rss_gb() -> float:
    """Peak resident set size of this process so far, GB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def bench(cls, n_px: int, pixel_m: float, r0_m: float, L0_m: float, dt_s: float, steps: int, **kw) -> dict:
    """Set up the ELT layers as ``cls`` screens of n_px and time ``steps`` wind steps of dt_s."""
    t0 = time.perf_counter()
    screens = []
    for i, (_, frac, _, direction) in enumerate(ELT_LAYERS):
        extra = {"wind_direction_deg": direction} if cls is InfinitePhaseScreen else {}
        screens.append(cls(n_px, pixel_m, r0_m * frac ** (-3 / 5), L0_m, np.random.default_rng(i), **extra, **kw))
    setup_s = time.perf_counter() - t0
    out = np.empty((n_px, n_px), dtype=np.float32)
    advance_ms, copy_ms = [], []
    for screen, (_, _, speed, direction) in zip(screens, ELT_LAYERS):
        theta = np.radians(direction)
        shift = speed * dt_s * np.array([np.cos(theta), np.sin(theta)])
        screen.copy_window(out)  # first touch of out
        t = time.perf_counter()
        for _ in range(steps):
            screen.advance(shift)
        advance_ms.append((time.perf_counter() - t) / steps * 1e3)
        t = time.perf_counter()
        for _ in range(3):
            screen.copy_window(out)
        copy_ms.append((time.perf_counter() - t) / 3 * 1e3)
    return {
        "setup_s": setup_s,
        "advance_ms": advance_ms,
        "copy_ms": copy_ms,
        "peak_gb": peak_rss_gb(),
        "period_px": getattr(screens[0], "period_px", None),
        "memory_mb": [getattr(s, "memory_bytes", 0) / 1e6 for s in screens],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4204, help="window pixels (default: 42 m at 1 cm + margin)")
    ap.add_argument("--diameter", type=float, default=42.0, help="pupil diameter, m (pixel = D / (n − 4))")
    ap.add_argument("--r0", type=float, default=0.15, help="r0 at 500 nm, m")
    ap.add_argument("--L0", type=float, default=25.0, help="outer scale, m")
    ap.add_argument("--dt", type=float, default=0.005, help="time step, s (the paper's 5 ms)")
    ap.add_argument("--steps", type=int, default=20, help="wind steps timed per layer")
    ap.add_argument("--compare", action="store_true", help="also the dense-stencil reference (small n only)")
    a = ap.parse_args()
    pixel = a.diameter / (a.n - 4)
    print(f"three layers of {a.n} px at {pixel * 100:.3f} cm (D = {a.diameter} m), L0 = {a.L0} m, dt = {a.dt * 1e3} ms")
    cases = [("fourier_ar", InfinitePhaseScreen)] + ([("stencil", StencilPhaseScreen)] if a.compare else [])
    for name, cls in cases:
        r = bench(cls, a.n, pixel, a.r0, a.L0, a.dt, a.steps)
        per_layer = ", ".join(f"{v:.1f}" for v in r["advance_ms"])
        copies = ", ".join(f"{v:.1f}" for v in r["copy_ms"])
        print(
            f"{name:>10}: set-up {r['setup_s']:.2f} s for 3 layers, peak RSS {r['peak_gb']:.2f} GB"
            + (f", P = {r['period_px']} px, buffers {sum(r['memory_mb']):.0f} MB" if r["period_px"] else "")
        )
        print(f"{'':>10}  extend per 5 ms step: {per_layer} ms per layer; copy window out: {copies} ms")


if __name__ == "__main__":
    main()
