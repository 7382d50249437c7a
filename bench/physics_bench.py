"""Hot-path physics timings (printed, never asserted): screen advance, path OPD, PSF.

Run: .venv/bin/python bench/physics_bench.py
"""

from __future__ import annotations

import time

import numpy as np

from aosim.optics.propagation import path_opd
from aosim.optics.pupil import make_pupil
from aosim.services.atmos.screens import InfinitePhaseScreen
from aosim.services.science.imaging import PSFImager


def best_ms(fn, repeat=5, number=100):
    for _ in range(10):
        fn()
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t) / number)
    return best * 1e3


def main():
    pix = 8.0 / 128
    t = time.perf_counter()
    screen = InfinitePhaseScreen(256, pix, 0.17, 25.0, np.random.default_rng(0))
    setup = time.perf_counter() - t
    d = (0.8 * pix, -0.6 * pix)
    print(
        f"InfinitePhaseScreen n=256: set-up {setup:.2f} s, advance (0.8, -0.6) px {best_ms(lambda: screen.advance(d)):.3f} ms"
    )
    layers = np.random.default_rng(1).standard_normal((4, 226, 226)).astype(np.float32) * 1e-6
    out = np.empty((128, 128), np.float32)
    offs = [[0.3, 0.7]] * 4
    heights = [0, 300, 2000, 10000]
    ms = best_ms(lambda: path_opd(layers, heights, offs, pix, (1e-4, 5e-5), 128, out=out))
    print(f"path_opd 4 layers 226² -> 128²: {ms:.3f} ms")
    im = PSFImager(make_pupil(128, 8.0, 0.14), pix, 1.25e-6)
    psf = np.empty((256, 256), np.float32)
    opd = (np.random.default_rng(6).standard_normal((128, 128)) * 2e-7).astype(np.float32)
    print(f"PSFImager 128 -> 256² PSF: {best_ms(lambda: im.psf(opd, out=psf)):.3f} ms")


if __name__ == "__main__":
    main()
