"""Uncorrected glao-8m against the exact long-exposure von Kármán theory: which Strehl estimator (issue #16).

Runs compose/glao-8m.toml uncorrected on axis (``dm.enabled=false``, 100 Hz frames, as tests/study/test_glao.py)
for N seeds × I iterations, and compares with aosim.optics.long_exposure (Strehl 0.712 %, FWHM 0.344″ at
1.25 µm) three Strehl estimators of the mean PSF over seeds, each with its delete-one-seed jackknife error:

* ``peak``: max pixel of the mean PSF / max of the diffraction PSF (the estimator before this change);
* ``axis``: the mean PSF at the optical axis, pixel (N//2, N//2), / the diffraction PSF there (unbiased:
  linear in the frames, and the expectation of each frame's axis value is the theory's);
* the per-seed summaries' ``strehl`` (whatever the science stage reports), mean ± s.e.m. over seeds;

and the expected Strehl of the simulator's own model, exactly: the layers are sampled on the pupil grid
(aosim.optics.long_exposure.sampled_long_exposure_psf) *and* read between pixels (cubic or bilinear) at
each frame's sub-pixel offsets (ox, oy) of frozen flow (aosim.optics.propagation), which smooths the phase
at the pixel scale. For a layer read at offsets f the interpolated field is Σ_k w_k(f) φ(x + k) (w the
tap weights: 16 cubic, 4 bilinear), so its structure function is D_f(Δ) = Σ_kl w_k w_l [D(Δ + k − l) − D(k − l)]; with
Gaussian phase the frame's expected on-axis Strehl is Σ_Δ ACF_P(Δ) exp(−½ Σ_ℓ c_ℓ D_fℓ(Δ)) / Σ_Δ ACF_P(Δ)
(c_ℓ the Cn² fractions), averaged over the frames' actual offsets (the atmosphere's screens advanced
by the manifest's winds at the run's dt).

``--interpolation`` (default cubic, the simulator's default) runs and models the layers read with Keys'
cubic convolution (taps −1 … 2 in the sum above) or bilinearly (``atmos.interpolation``).

Run: .venv/bin/python bench/glao_uncorrected.py [--seeds 10] [--iterations 1000] [--jobs 1] [--out DIR]
     [--interpolation bilinear|cubic]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from astropy.io import fits

import aosim.optics.long_exposure as le
from aosim.optics.footprint_kernels import keys_weights
from aosim.optics.pupil import make_pupil
from aosim.services.science import metrics
from aosim.study.sweep import sweep

ROOT = Path(__file__).resolve().parent.parent
D, R0, L0, LAM, N_PUP, FFT = 8.0, 0.17, 25.0, 1.25e-6, 80, 160
UNCORRECTED = [
    "dm.enabled=false",
    "run.dt_s=0.01",
    "science.exposure_start=0",
    "atmos.field_radius_arcsec=0",
    'science.targets=[{ name = "on", wavelength_m = 1.25e-6 }]',
]


def jackknife(psfs: np.ndarray, fn) -> tuple[np.ndarray, np.ndarray]:
    """fn of the mean of B exposures, and its delete-one jackknife standard error."""
    B = len(psfs)
    total = psfs.mean(axis=0)
    full = np.asarray(fn(total), dtype=float)
    loo = np.array([fn((B * total - psfs[b]) / (B - 1)) for b in range(B)], dtype=float)
    return full, np.sqrt((B - 1) / B * ((loo - loo.mean(axis=0)) ** 2).sum(axis=0))


def tap_weights(f: float, interpolation: str) -> dict[int, float]:
    """{tap offset: weight} along one axis for a fraction f: bilinear (taps 0, 1) or Keys cubic (−1 … 2)."""
    if interpolation == "bilinear":
        return {0: 1.0 - f, 1: f}
    return dict(zip((-1, 0, 1, 2), (float(w) for w in keys_weights(f))))


def interpolated_model_strehl(frames: int, dt_s: float, interpolation: str = "bilinear") -> float:
    """Expected on-axis Strehl of glao-8m's sampled, interpolated layers (see module doc)."""
    import tomllib
    from aosim.optics.turbulence import r0_at_wavelength, von_karman_structure_function
    from aosim.services.atmos.screens import InfinitePhaseScreen

    doc = tomllib.loads((ROOT / "compose" / "glao-8m.toml").read_text())
    layers = next(s for s in doc["services"] if s["name"] == "atmos")["params"]["layers"]
    dx = D / N_PUP
    pupil = make_pupil(N_PUP, D).astype(np.float64)
    acf = np.fft.ifft2(np.abs(np.fft.fft2(pupil, s=(FFT, FFT))) ** 2).real
    lag = np.fft.fftfreq(FFT) * FFT
    LX, LY = np.meshgrid(lag, lag)  # lags in pixels, x along columns
    r0 = r0_at_wavelength(R0, 500e-9, LAM)

    def vk(ax, ay):
        return von_karman_structure_function(np.hypot(ax, ay) * dx, r0, L0)

    shifted = {(a, b): vk(LX + a, LY + b) for a in range(-3, 4) for b in range(-3, 4)}

    def d_interp(fx, fy):
        wx, wy = tap_weights(fx, interpolation), tap_weights(fy, interpolation)
        w = {(i, j): wx[i] * wy[j] for i in wx for j in wy}
        out, c = np.zeros((FFT, FFT)), 0.0
        for k, wk in w.items():
            for m, wm in w.items():
                d = (k[0] - m[0], k[1] - m[1])
                out += wk * wm * shifted[d]
                c += wk * wm * float(vk(*d))
        return out - c

    screens, vel = [], []
    for lay in layers:
        a = math.radians(lay["wind_direction_deg"])
        screens.append(
            InfinitePhaseScreen(90, dx, R0, L0, np.random.default_rng(0), wind_direction_deg=lay["wind_direction_deg"])
        )
        vel.append((lay["wind_speed_ms"] * math.cos(a) * dt_s, lay["wind_speed_ms"] * math.sin(a) * dt_s))
    total = 0.0
    for _ in range(frames):
        dphi = sum(lay["cn2_fraction"] * d_interp(*s.offset_px) for lay, s in zip(layers, screens))
        total += float((acf * np.exp(-0.5 * dphi)).sum() / acf.sum())
        for s, v in zip(screens, vel):
            s.advance(v)
    return total / frames


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", default=None)
    ap.add_argument("--interpolation", choices=("bilinear", "cubic"), default="cubic")
    args = ap.parse_args()
    out = Path(args.out or tempfile.mkdtemp(prefix="glao-unc-"))
    t0, load = time.perf_counter(), os.getloadavg()
    doc = sweep(
        ROOT / "compose" / "glao-8m.toml",
        {},
        args.seeds,
        out,
        jobs=args.jobs,
        sets=[*UNCORRECTED, f"atmos.interpolation={args.interpolation}"],
        iterations=args.iterations,
        progress=False,
    )
    psfs, diff, scale, summ = [], None, None, []
    for r in doc["runs"]:
        with fits.open(out / r["dir"] / "science_on.fits") as h:
            psfs.append(h[0].data.astype(np.float64))
            diff, scale = h["DIFFRACTION"].data.astype(np.float64), h[0].header["PIXSCALE"]
        summ.append(r["summary"]["science"]["on"]["strehl"])
    psfs = np.array(psfs)
    c = FFT // 2
    th_s = le.long_exposure_strehl(D, 0.0, LAM, R0, L0)
    th_f = le.long_exposure_fwhm_arcsec(D, 0.0, LAM, R0, L0)
    sampled = le.sampled_long_exposure_psf(make_pupil(N_PUP, D), D / N_PUP, LAM, R0, L0, FFT)
    print(
        f"{args.seeds} seeds × {args.iterations} frames at 100 Hz ({args.iterations * 0.01:g} s each), "
        f"{time.perf_counter() - t0:.0f} s wall, load {load[0]:.1f} → {os.getloadavg()[0]:.1f}; out {out}"
    )
    print(
        f"theory: Strehl {th_s * 100:.4f} %, FWHM {th_f:.4f}″; sampled model: axis Strehl "
        f"{sampled[c, c] / diff[c, c] * 100:.4f} %, peak Strehl {sampled.max() / diff.max() * 100:.4f} %"
    )
    interp = interpolated_model_strehl(args.iterations, 0.01, args.interpolation)
    print(
        f"sampled model with the frames' {args.interpolation} interpolation: axis Strehl {interp * 100:.4f} % "
        f"({(interp / th_s - 1) * 100:+.1f} % vs theory)"
    )
    rows = {
        "peak (max pixel of the mean)": lambda p: p.max() / diff.max(),
        "axis (pixel N//2, N//2 of the mean)": lambda p: p[c, c] / diff[c, c],
        "FWHM (″)": lambda p: metrics.fwhm(p, scale),
    }
    res = {}
    for name, fn in rows.items():
        v, se = jackknife(psfs, fn)
        ref = th_f if name.startswith("FWHM") else th_s
        res[name] = (float(v), float(se))
        unit, k = ("″", 1.0) if name.startswith("FWHM") else ("%", 100.0)
        extra = "" if name.startswith("FWHM") else f"; {(v - interp) / se:+.1f}σ from the interpolated model"
        print(
            f"  {name:<38} {v * k:.4f} ± {se * k:.4f} {unit}  ({(v / ref - 1) * 100:+.1f} %, "
            f"{(v - ref) / se:+.1f}σ from theory{extra})"
        )
    m = float(np.mean(summ))
    sem = float(np.std(summ, ddof=1) / math.sqrt(len(summ))) if len(summ) > 1 else float("nan")
    print(
        f"  summaries' strehl, mean ± s.e.m.       {m * 100:.4f} ± {sem * 100:.4f} %  "
        f"({(m / th_s - 1) * 100:+.1f} %, {(m - th_s) / sem:+.1f}σ)"
    )
    (out / "uncorrected.json").write_text(
        json.dumps(
            {
                "seeds": args.seeds,
                "iterations": args.iterations,
                "estimators": res,
                "summary_strehl": [m, sem],
                "interpolated_model_strehl": interp,
                "interpolation": args.interpolation,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
