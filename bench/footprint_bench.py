"""Layer reads along pupil footprints (aosim.optics.propagation, compiled kernels): CPU ms per iteration.

glao-8m's geometry: 80-pixel pupil at 0.1 m, four layers (0, 300, 2000, 10000 m) in windows of 90, 200,
700 and 1394 pixels (1350″ field), ten science directions on a line to 1350″ (``sum_stacks_many``) and
five 90 km laser guide stars on a 250″ ring (``path_opd`` with the cone effect), bilinear and cubic, with
the NumPy twins (what a short run uses) and the compiled kernels (a long run's).
Each figure is the best of 7 repeats of 100 calls, process CPU time (a shared machine disturbs CPU time
less than the wall clock). The compile (first use after a change of the kernels' source) is done
before timing.

Run: .venv/bin/python bench/footprint_bench.py
"""

from __future__ import annotations

import os
import time

import numpy as np

from aosim.optics.propagation import path_opd, sum_stacks_many, use_compiled_kernels
from aosim.optics.units import ARCSEC

N, PIXEL_M = 80, 0.1
SIZES, HEIGHTS = [90, 200, 700, 1394], np.array([0.0, 300.0, 2000.0, 10000.0])


def cpu_ms(fn, calls: int = 100, repeats: int = 7) -> float:
    """Best CPU time of one call over ``repeats`` runs of ``calls`` calls, in ms."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        for _ in range(calls):
            fn()
        best = min(best, (time.process_time() - t0) / calls)
    return best * 1e3


def main() -> None:
    rng = np.random.default_rng(3)
    layers = [rng.standard_normal((m, m)).astype(np.float32) for m in SIZES]
    offsets = rng.random((4, 2))
    science = [np.array([x, 0.0]) * ARCSEC for x in np.linspace(0.0, 1350.0, 10)]
    lgs = [250 * ARCSEC * np.array([np.cos(a), np.sin(a)]) for a in np.linspace(0, 2 * np.pi, 6)[:5]]
    many = np.empty((10, N, N), np.float32)
    one = np.empty((N, N), np.float32)
    print(f"load {os.getloadavg()[0]:.1f}; CPU ms per iteration, best of 7 × 100 calls")
    for compiled, interpolation in [(c, i) for c in (False, True) for i in ("bilinear", "cubic")]:
        use_compiled_kernels(compiled)
        stack = [(layers, HEIGHTS, offsets, interpolation)]
        sci = cpu_ms(lambda: sum_stacks_many(stack, PIXEL_M, science, N, many))
        cone = cpu_ms(
            lambda: [
                path_opd(layers, HEIGHTS, offsets, PIXEL_M, d, N, one, 90e3, interpolation=interpolation) for d in lgs
            ]
        )
        kind = "compiled" if compiled else "NumPy"
        print(f"  {kind:<8} {interpolation:<8}  10 science directions {sci:6.3f} ms   5 LGS cone paths {cone:6.3f} ms")


if __name__ == "__main__":
    main()
