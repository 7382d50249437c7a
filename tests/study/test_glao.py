"""compose/glao-8m.toml uncorrected (``dm.enabled=false``) against the exact long-exposure von Kármán PSF.

The uncorrected seeing of the paper's GLAO case (8 m, r0 = 0.17 m at 500 nm, L0 = 25 m, four layers):
at 1.25 µm the exact long-exposure theory (aosim.optics.long_exposure, Hankel transform of
T(u)·exp(−D_φ(u)/2)) gives Strehl 0.712 % and FWHM 0.344″; the paper quotes "about 0.75 %" and 0.35″.

Statistics: each seed is one exposure of frozen-flow layers, so its frames are strongly correlated and a
single exposure of a few seconds is sharper than the long-exposure limit (the image wander is not
averaged out). The expected PSF of any exposure is the long-exposure PSF (linearity), so the test averages
the PSFs of the seeds (independent exposures) and computes the figures of that mean; their standard
errors are the delete-one-seed jackknife (as tests/optics/test_long_exposure_theory.py does with batches).
Tolerance: 3σ (jackknife) plus the discretisation term (the sampled model's exact expectation,
aosim.optics.long_exposure.sampled_long_exposure_psf, against the continuum: 0.03 % in FWHM and 0.09 %
in Strehl at 80 pupil pixels and a 160-pixel FFT). The 100 Hz frame rate (``run.dt_s = 0.01``) samples
the same exposure as 500 Hz would at a fifth of the cost: consecutive frames 10 ms apart are nearly
identical (the fastest layer moves 0.18 m, 1.8 phase pixels).
Figures: FWHM, the peak Strehl of the mean PSF and its on-axis Strehl (the summaries' ``strehl``). The
cubic read of the layers at sub-pixel offsets (the default ``atmos.interpolation``) raises the expected
Strehl by +1.4 % over the theory (bilinear: +4.4 %; docs/physics.md, bench/glao_uncorrected.py); either is
inside the 3σ tolerance at these lengths.
"""

from __future__ import annotations

import numpy as np
import pytest
from astropy.io import fits

import aosim.optics.long_exposure as le
from aosim.optics.pupil import make_pupil
from aosim.study.sweep import sweep
from aosim.services.science import metrics
from tests.helpers import COMPOSE


D, R0, L0, LAM, N_PUP, FFT = 8.0, 0.17, 25.0, 1.25e-6, 80, 160
UNCORRECTED = [
    "dm.enabled=false",
    "run.dt_s=0.01",
    "science.exposure_start=0",
    "atmos.field_radius_arcsec=0",  # on axis only: the uncorrected PSF is isoplanatic
    'science.targets=[{ name = "on", wavelength_m = 1.25e-6 }]',
]


def _exposures(tmp_path, seeds, iterations):
    doc = sweep(
        COMPOSE / "glao-8m.toml",
        {},
        seeds,
        tmp_path / "sw",
        jobs=2,
        sets=UNCORRECTED,
        iterations=iterations,
        progress=False,
    )
    assert doc["n_completed"] == seeds
    psfs, diff, scale = [], None, None
    for r in doc["runs"]:
        with fits.open(tmp_path / "sw" / r["dir"] / "science_on.fits") as h:
            assert h[0].header["NEXP"] == iterations
            psfs.append(h[0].data.astype(np.float64))
            diff, scale = h["DIFFRACTION"].data.astype(np.float64), h[0].header["PIXSCALE"]
    return np.array(psfs), diff, scale


def _check(tmp_path, seeds, iterations, max_three_sigma):
    psfs, diff, scale = _exposures(tmp_path, seeds, iterations)

    def figures(p):  # FWHM, peak Strehl of the mean PSF, and its on-axis Strehl (what summaries report)
        return np.array([metrics.fwhm(p, scale), metrics.strehl_from_peak(p, diff), metrics.strehl_on_axis(p, diff)])

    B = len(psfs)
    total = psfs.mean(axis=0)
    full = figures(total)
    loo = np.array([figures((B * total - psfs[b]) / (B - 1)) for b in range(B)])
    se = np.sqrt((B - 1) / B * ((loo - loo.mean(axis=0)) ** 2).sum(axis=0))
    th_strehl = le.long_exposure_strehl(D, 0.0, LAM, R0, L0)
    theory = np.array([le.long_exposure_fwhm_arcsec(D, 0.0, LAM, R0, L0), th_strehl, th_strehl])
    sampled = figures(le.sampled_long_exposure_psf(make_pupil(N_PUP, D), D / N_PUP, LAM, R0, L0, FFT))
    disc = np.abs(sampled / theory - 1)
    print(
        f'{B} seeds × {iterations * 0.01:g} s: FWHM {full[0]:.4f} ± {se[0]:.4f}" (theory {theory[0]:.4f}), '
        f"Strehl {full[1] * 100:.4f} ± {se[1] * 100:.4f} % peak, {full[2] * 100:.4f} ± {se[2] * 100:.4f} % on axis "
        f"(theory {theory[1] * 100:.4f})"
    )
    for i, name in enumerate(("fwhm", "strehl", "strehl_on_axis")):
        rel_se = se[i] / full[i]
        assert 3 * rel_se <= max_three_sigma, (name, rel_se)
        assert abs(full[i] / theory[i] - 1) <= 3 * rel_se + disc[i], (name, full[i], theory[i], rel_se)
    return full, se


def test_uncorrected_glao_matches_long_exposure_theory(tmp_path):
    # 6 seeds × 4 s: measured FWHM 0.3247 ± 0.0199" (σ 6.1 %), Strehl 0.790 ± 0.069 % (σ 8.8 %), so 3σ is
    # 18 % and 26 %; the bound 40 % on 3σ only catches statistics far worse than that (seeds that repeat)
    _check(tmp_path, seeds=6, iterations=400, max_three_sigma=0.40)


@pytest.mark.slow
def test_uncorrected_glao_converged_exposures(tmp_path):
    # 10 seeds × 10 s: measured FWHM 0.3376 ± 0.0067" (−1.8 %, 0.9σ), Strehl 0.760 ± 0.018 % (+6.7 %, 2.7σ):
    # 3σ ≈ 6-7 %; the Strehl passes only just (docs/studies.md discusses the sign they share)
    _check(tmp_path, seeds=10, iterations=1000, max_three_sigma=0.12)


def _paired(values):
    n = len(values)
    mean = sum(values) / n
    return mean, (sum((v - mean) ** 2 for v in values) / (n - 1) / n) ** 0.5


@pytest.mark.slow
def test_glao_corrects_inside_the_ring_and_falls_off_beyond(tmp_path):
    # The paper's trends, closed loop, ring radii 250" and 700", 3 seeds × 10 s (5000 iterations, the
    # first 100 out of the exposure); the seeds are the same turbulence for both radii, so statistics
    # are taken seed by seed (standard error of the mean of the seeds' values, ddof = 1).
    # Measured (these six runs are part of the study in docs/studies.md; on-axis Strehl):
    # on axis 1.351 ± 0.067 % (R = 250") and 1.225 ± 0.087 % (R = 700") against 0.712 % uncorrected
    # (z = 9.6 and 5.9); Strehl of the inner three targets (0-300") minus the outer three (1050-1350"),
    # averaged over both radii, +0.19 ± 0.08 % (z = 2.6; R = 250" alone +0.30 ± 0.08, R = 700" +0.08 ± 0.09).
    # Until the Strehl was taken at the optical axis this test ran 3 × 1.8 s and asserted the fall-off at
    # 3σ (+0.41 ± 0.09 %, z = 4.5): that was the peak estimator's bias (the on-axis value of those runs
    # is +0.12 ± 0.12 %). Asserted at 3σ: the on-axis correction for both radii, and the fall-off for the
    # 250" ring, whose outer targets are 4-5 ring radii out. For the 700" ring they are 1.5-1.9 radii out,
    # where the ground-layer correction is only partly lost, and 3 seeds do not resolve a fall-off there
    # (+0.08 ± 0.09 %); neither do they resolve a smaller ring correcting better on axis (+0.13 ± 0.11 %)
    # or falling off faster (+0.16 ± 0.08 %): docs/studies.md reports these with their error bars.
    doc = sweep(
        COMPOSE / "glao-8m.toml",
        {"lgs.ring_radius_arcsec": [250.0, 700.0]},
        3,
        tmp_path / "sw",
        jobs=2,
        sets=[f"recon.cache_dir={tmp_path / 'cache'}"],
        iterations=5000,
        progress=False,
    )
    assert doc["n_completed"] == 6
    runs = {}
    for r in doc["runs"]:
        runs.setdefault(r["values"]["lgs.ring_radius_arcsec"], {})[r["seed"]] = r["summary"]["science"]
    seeds = sorted(runs[250.0])
    uncorrected = le.long_exposure_strehl(D, 0.0, LAM, R0, L0)
    for radius, by_seed in runs.items():
        m, se = _paired([by_seed[s]["f0"]["strehl"] - uncorrected for s in seeds])
        assert m > 3 * se, (radius, m, se)

    def inner_minus_outer(sci):
        return (sum(sci[f"f{i}"]["strehl"] for i in range(3)) - sum(sci[f"f{i}"]["strehl"] for i in range(7, 10))) / 3

    m, se = _paired([inner_minus_outer(runs[250.0][s]) for s in seeds])
    print(f'R = 250": inner − outer Strehl {m * 100:+.3f} ± {se * 100:.3f} %')
    assert m > 3 * se, (m, se)
