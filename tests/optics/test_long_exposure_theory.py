"""Long-exposure theory (aosim.optics.long_exposure) and simulated turbulence against it."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.special

from aosim.optics import long_exposure as le
from aosim.optics.pupil import make_pupil
from aosim.optics.units import RAD_TO_ARCSEC
from aosim.services.science import metrics
from aosim.services.science.imaging import PSFImager

# The project's default run
D, LAM, R0, L0 = 8.0, 1.25e-6, 0.17, 25.0  # m, m, m at 500 nm, m
N_PUP = 128
DX = D / N_PUP


# ----------------------------------------------------------------------------- theory
def test_airy_constants():
    assert le.obstructed_airy_fwhm(0.0) == pytest.approx(le.AIRY_FWHM, abs=1e-9)
    assert le.AIRY_FIRST_ZERO == pytest.approx(scipy.special.jn_zeros(1, 2)[0] / np.pi, abs=1e-9)
    assert le.AIRY_SECOND_ZERO == pytest.approx(scipy.special.jn_zeros(1, 2)[1] / np.pi, abs=1e-9)
    ee = le.obstructed_airy_encircled_energy([le.AIRY_EE50, le.AIRY_EE80, le.AIRY_FIRST_ZERO])
    np.testing.assert_allclose(ee, [0.5, 0.8, le.AIRY_EE_FIRST_ZERO], atol=1e-9)
    # annulus: the EE formula reaches 1 far out, and its PSF falls to 1/2 at its FWHM
    assert le.obstructed_airy_encircled_energy(200.0, 0.3) == pytest.approx(1.0, abs=5e-3)
    assert le.obstructed_airy(le.obstructed_airy_fwhm(0.3) / 2, 0.3) == pytest.approx(0.5)


def test_telescope_otf():
    for eps in (0.0, 0.14, 0.3):
        u = np.linspace(0, D, 200001)
        t = le.telescope_otf(u, D, eps)
        assert t[0] == pytest.approx(1.0, abs=1e-12) and t[-1] == pytest.approx(0.0, abs=1e-12)
        # ∫ T 2πu du = pupil area (autocorrelation integral / its peak); trapezoid on 2e5
        # steps of a function with √ edges: error ≲ 1e-6
        area = np.trapezoid(t * 2 * np.pi * u, u)
        assert area == pytest.approx(np.pi * D**2 / 4 * (1 - eps**2), rel=1e-6)
    assert np.all(le.telescope_otf([0.0, 1.0, 100.0], np.inf) == 1.0)


def test_diffraction_limit():
    # r0 → ∞ (1e4 m at 500 nm, L0 = ∞): D_φ(D) ~ 1e-6 rad², so Airy to ~1e-6
    for eps in (0.0, 0.3):
        f = le.long_exposure_fwhm_arcsec(D, eps, LAM, 1e4, np.inf) / (LAM / D * RAD_TO_ARCSEC)
        assert f == pytest.approx(le.obstructed_airy_fwhm(eps), rel=1e-5)
        assert le.long_exposure_strehl(D, eps, LAM, 1e4, np.inf) == pytest.approx(1.0, abs=1e-5)


def test_kolmogorov_infinite_telescope():
    # Infinite telescope, L0 = ∞: FWHM = 0.9759 λ/r0 (Fried; Dierickx 1992); r0 λ-scaling.
    for lam in (0.5e-6, 2.2e-6):
        f = le.long_exposure_fwhm_arcsec(np.inf, 0.0, lam, 0.1, np.inf)
        assert f == pytest.approx(le.kolmogorov_fwhm_arcsec(lam, 0.1), rel=1e-5)
        assert f == pytest.approx(0.9759 * lam / le.r0_at_wavelength(0.1, 0.5e-6, lam) * RAD_TO_ARCSEC, rel=1e-4)


def test_large_telescope_strehl():
    # D ≫ r0, L0 = ∞: S → (r0/D)² · 8 (3/5) Γ(6/5) 3.44^(−6/5) = 1.0009 (r0/D)²; the first
    # correction from T(u) ≈ 1 − (4/π) u/D is −(4/π)⟨u⟩/D ≈ −0.3 % at D/r0 = 200: tol 1 %.
    r0 = 0.1
    s = le.long_exposure_strehl(200 * r0, 0.0, 0.5e-6, r0, np.inf)
    assert s * 200**2 == pytest.approx(1.0, rel=1e-2)


def test_tokovinin_cross_check():
    # Tokovinin (2002) is a fit, a few % off the exact von Kármán FWHM; infinite telescope:
    # measured ≤ 1.2 % low for L0/r0 ≥ 50 → tolerance 2 %. Default run (D = 8 m adds
    # diffraction, which Tokovinin ignores): measured 3.5 % → tolerance 5 %.
    for lam, r0, L0_ in ((0.5e-6, 0.2, 10.0), (0.5e-6, 0.1, 25.0), (0.5e-6, 0.1, 100.0), (1.65e-6, 0.15, 30.0)):
        r0l = le.r0_at_wavelength(r0, 0.5e-6, lam)
        if L0_ / r0l < 50:
            continue
        exact = le.long_exposure_fwhm_arcsec(np.inf, 0.0, lam, r0, L0_)
        assert le.tokovinin_fwhm_arcsec(lam, r0, L0_) / exact == pytest.approx(1.0, abs=0.02)
    exact = le.long_exposure_fwhm_arcsec(D, 0.0, LAM, R0, L0)
    assert le.tokovinin_fwhm_arcsec(LAM, R0, L0) / exact == pytest.approx(1.0, abs=0.05)
    # and the outer scale narrows the seeing disc
    assert exact < le.long_exposure_fwhm_arcsec(D, 0.0, LAM, R0, np.inf)


def test_sampled_model_matches_continuous_theory():
    # Two independent implementations: the Hankel transform of T·e^{−D_φ/2} (continuous) and
    # the FFT of the 128-px pupil's autocorrelation × e^{−D_φ/2} (the simulation's expected
    # PSF). Their difference is the simulation's discretisation error: measured 0.004 % in
    # FWHM and 0.17 % in Strehl; tolerance 0.5 %.
    pupil = make_pupil(N_PUP, D)
    im = PSFImager(pupil, DX, LAM)
    exp_psf = le.sampled_long_exposure_psf(pupil, DX, LAM, R0, L0, im.fft_size)
    fwhm = metrics.fwhm(exp_psf, im.pixel_scale_arcsec)
    strehl = metrics.strehl_from_peak(exp_psf, im.diffraction_psf)
    assert fwhm == pytest.approx(le.long_exposure_fwhm_arcsec(D, 0.0, LAM, R0, L0), rel=5e-3)
    assert strehl == pytest.approx(le.long_exposure_strehl(D, 0.0, LAM, R0, L0), rel=5e-3)


# ----------------------------------------------------------------------------- simulation
def _simulate(n_frames, n_batches, seed):
    """Mean PSFs of ``n_batches`` batches of independent frames (one new screen per frame).

    Each frame uses its own seed, so frames are independent; returns (imager, batch means
    (B, N, N) float64)."""
    from aosim.services.atmos.screens import InfinitePhaseScreen

    pupil = make_pupil(N_PUP, D)
    im = PSFImager(pupil, DX, LAM)
    per = n_frames // n_batches
    batches = np.zeros((n_batches, im.fft_size, im.fft_size))
    for k in range(per * n_batches):
        scr = InfinitePhaseScreen(N_PUP, DX, R0, L0, np.random.default_rng([seed, k]))
        im.accumulate(scr.window, batches[k % n_batches], 1.0 / per)
    return im, batches


def _jackknife(im, batches):
    """Full-sample (FWHM arcsec, peak Strehl) and their delete-one-batch jackknife standard
    errors: for a nonlinear functional of the mean PSF, the spread of the B leave-one-out
    estimates, × √((B−1)²/B), estimates the standard error of the full-sample value."""
    B = len(batches)
    total = batches.mean(axis=0)

    def both(p):
        return np.array([metrics.fwhm(p, im.pixel_scale_arcsec), metrics.strehl_from_peak(p, im.diffraction_psf)])

    full = both(total)
    loo = np.array([both((B * total - batches[b]) / (B - 1)) for b in range(B)])
    se = np.sqrt((B - 1) / B * ((loo - loo.mean(axis=0)) ** 2).sum(axis=0))
    return full, se


def _check_against_theory(n_frames, n_batches, seed, max_three_sigma):
    im, batches = _simulate(n_frames, n_batches, seed)
    (fwhm, strehl), (se_f, se_s) = _jackknife(im, batches)
    th_f = le.long_exposure_fwhm_arcsec(D, 0.0, LAM, R0, L0)
    th_s = le.long_exposure_strehl(D, 0.0, LAM, R0, L0)
    # discretisation term: the exact expectation of this sampled model vs the continuum
    exp_psf = le.sampled_long_exposure_psf(im.pupil, DX, LAM, R0, L0, im.fft_size)
    disc_f = abs(metrics.fwhm(exp_psf, im.pixel_scale_arcsec) / th_f - 1)
    disc_s = abs(metrics.strehl_from_peak(exp_psf, im.diffraction_psf) / th_s - 1)
    rel = dict(fwhm=(fwhm / th_f - 1, se_f / fwhm, disc_f), strehl=(strehl / th_s - 1, se_s / strehl, disc_s))
    print(
        {k: tuple(round(float(x), 5) for x in v) for k, v in rel.items()},
        f'fwhm {fwhm:.4f}" vs {th_f:.4f}", strehl {strehl:.5f} vs {th_s:.5f}',
    )
    for name, (dev, sig, disc) in rel.items():
        # tolerance: 3σ (jackknife) + the computed discretisation term
        assert 3 * sig <= max_three_sigma, (name, sig)
        assert abs(dev) <= 3 * sig + disc, (name, dev, sig, disc)
    return rel


def test_long_exposure_simulation_fast():
    # 1000 independent frames in 20 batches: σ ≈ 3 % (FWHM) and 2.7 % (peak Strehl), set by
    # speckle noise (the on-axis intensity of one frame is ~exponentially distributed, relative
    # std ≈ 1) and tip-tilt; tolerance 3σ + discretisation (≈ 9 %). The 3 % test is the slow one.
    _check_against_theory(1000, 20, seed=2024, max_three_sigma=0.12)


@pytest.mark.slow
def test_long_exposure_simulation_3_percent():
    # 16 000 independent frames in 40 batches: σ ≈ 0.8 % → 3σ ≈ 2.4 % ≤ 3 %, as required.
    rel = _check_against_theory(16000, 40, seed=2025, max_three_sigma=0.03)
    for dev, _, _ in rel.values():
        assert abs(dev) <= 0.03
