"""FTR against SOR and sparse least squares: set-up and ms per reconstruction (printed, never asserted).

Geometry: circular pupil of n × n Fried sub-apertures with a 28 % central obscuration (an ELT-like
annulus), pitch 42 m / n; slopes of a von Kármán screen (r0 = 0.15 m at 500 nm, L0 = 25 m) from
tests/services/test_recon_physics.py. For every reconstructor: set-up time (one construction), then the best
of ``--repeat`` batches of ``--number`` calls on the same slopes (ms per call), and the relative
difference from the exact least-squares phase (sparse LS, splu), piston and waffle removed.

Rows:
- ftr: plain Fourier filter with slope extension, 'fast' padding (smallest even 2-3-5-7 size ≥ n + 2)
- ftr double: the same on a grid ≥ 2n
- ftr +k: with k refinement steps
- sor 10 sweeps: the stage's default (10 warm-started sweeps per frame, as in a closed loop); its
  "difference from LS" is that of a single call from the previous frame's (same) slopes, so it is
  converged and not meaningful for a moving screen
- sor cold 1e-4: from zero to a 1e-4 relative residual (one call, number = 1)
- sparse LS: splu factorisation at set-up, two triangular solves per frame

Run: .venv/bin/python bench/ftr_bench.py [--sizes 84,256] [--repeat 5] [--number 20] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.physics_bench import best_ms  # noqa: E402  (10 warm-up calls, then best of `repeat` batches)
from aosim.services.recon.ftr import FTRReconstructor  # noqa: E402
from aosim.services.recon.geometry import circular_valid_mask, fried_gradient_operator  # noqa: E402
from aosim.services.recon.sor import SORReconstructor  # noqa: E402
from aosim.services.recon.sparse_ls import SparseLSReconstructor  # noqa: E402
from tests.services.test_recon_physics import _von_karman_corners  # noqa: E402


def timed(build):
    t = time.perf_counter()
    obj = build()
    return obj, (time.perf_counter() - t) * 1e3


def rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def bench(n: int, repeat: int, number: int):
    d = 42.0 / n
    valid = circular_valid_mask(n, obscuration=0.28)
    G = fried_gradient_operator(valid, d)
    phi = _von_karman_corners(valid, d, seed=13)
    s = G @ phi
    rows = []
    lsq, t_ls = timed(lambda: SparseLSReconstructor(valid, d))
    ref = lsq.reconstruct(s).copy()
    specs = [
        ("ftr", lambda: FTRReconstructor(valid, d), number),
        ("ftr double", lambda: FTRReconstructor(valid, d, pad="double"), number),
        ("ftr +1", lambda: FTRReconstructor(valid, d, n_refine=1), number),
        ("ftr +2", lambda: FTRReconstructor(valid, d, n_refine=2), number),
        ("sor 10 sweeps", lambda: SORReconstructor(valid, d, n_iter=10), max(1, number // 4)),
    ]
    for name, build, num in specs:
        r, t_set = timed(build)
        ms = best_ms(lambda: r.reconstruct(s), repeat, num)
        rows.append(
            dict(
                method=name,
                n=n,
                setup_ms=t_set,
                ms=ms,
                rel_diff_ls=rel(r.reconstruct(s), ref),
                grid=list(getattr(r, "shape", ())),
                nbytes=int(getattr(r, "nbytes", 0)),
            )
        )
    sor, t_set = timed(lambda: SORReconstructor(valid, d, tol=1e-4, warm_start=False))
    t = time.perf_counter()
    x = sor.reconstruct(s)
    rows.append(
        dict(
            method="sor cold 1e-4",
            n=n,
            setup_ms=t_set,
            ms=(time.perf_counter() - t) * 1e3,
            rel_diff_ls=rel(x, ref),
            sweeps=sor.last_iterations,
        )
    )
    rows.append(
        dict(
            method="sparse LS",
            n=n,
            setup_ms=t_ls,
            ms=best_ms(lambda: lsq.reconstruct(s), repeat, number),
            rel_diff_ls=0.0,
            nbytes=lsq.factor_bytes,
        )
    )
    return rows, int(valid.sum()), lsq.n_act


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="84,256")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--number", type=int, default=20)
    ap.add_argument("--json", default="")
    a = ap.parse_args(argv)
    print(
        f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f}, nproc {os.cpu_count()}, "
        f"numpy {np.__version__}"
    )
    out = []
    for n in (int(x) for x in a.sizes.split(",")):
        rows, nv, na = bench(n, a.repeat, a.number)
        print(f"\n{n} x {n} sub-apertures (28 % obscuration): {nv} valid, {na} actuators")
        print(f"  {'method':16s} {'set-up ms':>10s} {'ms/recon':>9s} {'vs LS':>8s}  notes")
        for r in rows:
            note = []
            if r.get("grid"):
                note.append(f"grid {r['grid'][0]}x{r['grid'][1]}")
            if r.get("nbytes"):
                note.append(f"{r['nbytes'] / 2**20:.1f} MiB")
            if "sweeps" in r:
                note.append(f"{r['sweeps']} sweeps")
            print(
                f"  {r['method']:16s} {r['setup_ms']:10.1f} {r['ms']:9.2f} {r['rel_diff_ls']:8.4f}  {', '.join(note)}"
            )
        out += rows
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
