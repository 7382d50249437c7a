"""Science imaging physics: PSFImager and the image metrics (services.science)."""

from __future__ import annotations

import hashlib
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from aosim.optics import long_exposure as le
from aosim.optics import propagation
from aosim.optics.pupil import make_pupil, pupil_coordinates
from aosim.services.science import metrics
from aosim.services.science.imaging import PSFBatch, PSFImager

D = 8.0
LAM = 1.25e-6
N_PUP = 128
DX = D / N_PUP


def _imager(samples=2.0, eps=0.0, n=N_PUP):
    pupil = make_pupil(n, D, eps)
    return PSFImager(pupil, D / n, LAM, samples), pupil


def _d_eff_ratio(pupil, eps=0.0):
    """D_eff/D of the pixelated pupil: √(pixel area / exact annulus area).

    The binary pixel-centre disc is not exactly π(D/2)² in area (here +0.19 % for 128 px);
    its PSF scales like that of a disc of the same area, so widths scale as D/D_eff. This is
    the stated discretisation term of the diffraction tests.
    """
    n = pupil.shape[0]
    return float(np.sqrt(pupil.sum() / (np.pi * n * n / 4 * (1 - eps**2))))


# ----------------------------------------------------------------------------- diffraction
@pytest.mark.parametrize("samples", [2.0, 4.0])
def test_airy_strehl_fwhm_dark_ring(samples):
    im, pupil = _imager(samples)
    psf = im.psf(np.zeros((N_PUP, N_PUP), np.float32))
    assert metrics.strehl_from_peak(psf, im.diffraction_psf) == 1.0
    N = im.fft_size
    assert np.unravel_index(np.argmax(psf), psf.shape) == (N // 2, N // 2)
    ld = 1.0 / samples  # λ/D in PSF pixels⁻¹ → pixel scale in λ/D units
    k = _d_eff_ratio(pupil)
    f = metrics.fwhm(psf, ld)
    # Required: 1.03 λ/D. Exact Airy 1.028994; the pixelated disc is wider by k − 1 = 0.09 %;
    # after that correction the residual (non-circular pixel edge, metric error) is < 1e-4:
    # tolerance 3e-4 on the corrected value, 0.5 % on the raw one.
    assert abs(f / 1.03 - 1) < 5e-3
    assert abs(f * k / le.AIRY_FWHM - 1) < 3e-4
    assert abs(metrics.fwhm(psf, ld, method="mean") / f - 1) < 1e-4  # circular: both agree
    # First dark ring: minimum of the azimuthally averaged band-limited profile (1/256 λ/D
    # steps, parabolic refinement), expected 1.21967 λ/D; same D_eff correction, tol 1e-3.
    r, prof = metrics.radial_profile(psf, ld, r_max=1.6, step=1 / 256)
    sel = np.flatnonzero((r > 1.0) & (r < 1.5))
    j = sel[np.argmin(prof[sel])]
    y0, y1, y2 = prof[j - 1 : j + 2]
    r_zero = r[j] + (r[1] - r[0]) * 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
    assert abs(r_zero * k / le.AIRY_FIRST_ZERO - 1) < 1e-3
    assert prof[j] / prof[0] < 1e-4  # it is a (near) zero


def test_airy_encircled_energy():
    im, pupil = _imager(2.0)
    psf = im.diffraction_psf
    k = _d_eff_ratio(pupil)
    # The PSF is periodic over λ/dx = 128 λ/D and normalised within one period, whereas the
    # Airy EE is normalised to the infinite pattern: the energy beyond r = 64 λ/D, ≈ 2/(π²·64)
    # = 0.3 %, shifts the 50 %/80 % radii by < 0.1 %. Tolerance 1e-3 (after D_eff).
    for frac, ref in ((0.5, le.AIRY_EE50), (0.8, le.AIRY_EE80)):
        for centre in ("centroid", "peak"):
            r = metrics.encircled_energy_radius(psf, 0.5, frac, centre=centre)
            assert abs(r * k / ref - 1) < 1e-3, (frac, centre, r)
    ee = metrics.encircled_energy(psf, [le.AIRY_FIRST_ZERO / k], 0.5)
    assert abs(ee[0] - le.AIRY_EE_FIRST_ZERO) < 3e-3


def test_energy_conservation_and_pixel_scale():
    rng = np.random.default_rng(11)
    im, pupil = _imager(2.0)
    assert im.fft_size == 256
    assert im.pixel_scale_rad == LAM / (256 * DX)
    assert np.isclose(im.pixel_scale_arcsec, im.pixel_scale_rad * 180 / np.pi * 3600, rtol=1e-15)
    opd = (rng.standard_normal((N_PUP, N_PUP)) * 0.5e-6).astype(np.float32)
    psf = im.psf(opd)
    assert psf.dtype == np.float32 and psf.shape == (256, 256)
    # Parseval makes the normalisation exact; float32 pixel rounding and the float64 sum leave
    # ≤ ~1e-7 · √N² relative: tolerance 1e-5.
    assert abs(psf.astype(np.float64).sum() - 1) < 1e-5
    assert abs(im.diffraction_psf.astype(np.float64).sum() - 1) < 1e-5
    # rounding of a non-integer N: the actual pixel scale follows the rounded N
    im2 = PSFImager(make_pupil(100, D), D / 100, LAM, samples_per_lambda_over_d=2.337)
    assert im2.fft_size == 234
    assert im2.pixel_scale_rad == LAM / (234 * D / 100)
    assert abs(im2.diffraction_psf.astype(np.float64).sum() - 1) < 1e-5
    im3 = PSFImager(make_pupil(100, D), D / 100, LAM, fft_size=201)  # odd N: centre at N//2
    assert np.unravel_index(np.argmax(im3.diffraction_psf), (201, 201)) == (100, 100)
    with pytest.raises(ValueError):
        PSFImager(make_pupil(100, D), D / 100, LAM, fft_size=99)


def test_psf_matches_float64_reference():
    rng = np.random.default_rng(12)
    im, pupil = _imager(2.0, eps=0.14)
    opd = (rng.standard_normal((N_PUP, N_PUP)) * 0.3e-6).astype(np.float32)
    phi = 2 * np.pi / LAM * opd.astype(np.float64)
    ref = np.abs(np.fft.fftshift(np.fft.fft2(pupil * np.exp(1j * phi), s=(256, 256)))) ** 2
    ref /= ref.sum()
    # complex64 FFT of an n² field: relative error ~ ε32 · log2 N² ≈ 2e-6 of the peak field
    psf = im.psf(opd)
    assert np.max(np.abs(psf - ref)) < 1e-5 * ref.max()
    acc = np.zeros((256, 256), np.float64)
    im.accumulate(opd, acc, 0.5)
    im.accumulate(opd, acc, 0.5)
    assert np.max(np.abs(acc - psf)) < 1e-6 * psf.max()
    assert abs(im.strehl(opd) - metrics.strehl_from_peak(psf, im.diffraction_psf)) < 1e-6


def test_tilt_moves_psf_along_positive_axes():
    im, _ = _imager(2.0)
    x, y = pupil_coordinates(N_PUP, DX)
    a = 3.3 * im.pixel_scale_rad  # OPD slope (m/m) = 3.3 PSF pixels
    for opd, expect in ((a * x, (128 + 3.3, 128.0)), (-a * y, (128.0, 128 - 3.3))):
        psf = im.psf(opd.astype(np.float32))
        x0, y0, _ = metrics.peak_position(psf)
        assert abs(x0 - expect[0]) < 1e-3 and abs(y0 - expect[1]) < 1e-3


def test_obstructed_pupil_peak_and_width():
    eps = 0.3
    im0, p0 = _imager(2.0, 0.0)
    im1, p1 = _imager(2.0, eps)
    N = 256
    # unit-sum PSF peak = |Σ P|²/(N² Σ P²) = (pixel count)/N² for a binary pupil, exactly
    assert abs(im1.diffraction_psf.max() / (p1.sum() / N**2) - 1) < 1e-6
    # obstructed/unobstructed peak ratio = area ratio = (1 − ε²) up to the pixel-area errors
    # of the two discs (each ≲ 4/n of the perimeter pixels: measured 0.2 %): tol 1 %.
    ratio = im1.diffraction_psf.max() / im0.diffraction_psf.max()
    assert abs(ratio / (1 - eps**2) - 1) < 1e-2
    assert ratio == pytest.approx(p1.sum() / p0.sum(), rel=1e-6)
    # unobstructed peak vs π/(4 s²) (continuous disc, s = 2 samples per λ/D), same pixel term
    assert abs(im0.diffraction_psf.max() / (np.pi / 16) - 1) < 1e-2
    # the obstructed core is narrower: compare with the annular Airy FWHM (0.98 λ/D at 0.3)
    k = _d_eff_ratio(p1, eps)
    f = metrics.fwhm(im1.diffraction_psf, 0.5)
    assert abs(f * k / le.obstructed_airy_fwhm(eps) - 1) < 2e-3


def test_spiders_reduce_area():
    # Binary pixel-centre masks quantise a spider's width to whole pixel rows; with a width of
    # exactly 2 pixels at 0° the blocked band is exactly 2 rows. Four arms of 0.125 m from the
    # obstruction (r = 0.56 m) to the rim (4 m): 4 · 0.125 · 3.44 = 1.72 m², ± a few pixels
    # (0.0039 m² each) at the arm ends: tolerance 0.05 m².
    w = 2 * DX
    p = make_pupil(128, D, 0.14, n_spiders=4, spider_width_m=w, spider_angle_deg=0)
    q = make_pupil(128, D, 0.14)
    assert p.dtype == np.float32 and p.shape == (128, 128)
    lost = (q.sum() - p.sum()) * DX**2
    assert abs(lost - 4 * w * (4.0 - 0.56)) < 0.05
    np.testing.assert_array_equal(p, p[::-1, ::-1])  # 4 arms: centrosymmetric
    np.testing.assert_array_equal(p, p.T)
    p45 = make_pupil(128, D, 0.14, n_spiders=4, spider_width_m=w, spider_angle_deg=45)
    np.testing.assert_array_equal(p45, p45[::-1, ::-1])
    assert p45[64, 64 + 20] == 1 and p45[64 + 20, 64 + 20] == 0  # arms on the diagonals


# ----------------------------------------------------------------------------- Maréchal
def _low_order_modes(pupil):
    """Defocus, astigmatism ×2, coma ×2, trefoil ×2, spherical on the pupil, each with
    piston, tip and tilt removed (least squares over the pupil), flattened (k, n_in)."""
    x, y = pupil_coordinates(pupil.shape[0], DX)
    x, y = x / (D / 2), y / (D / 2)
    r2 = x * x + y * y
    polys = [
        2 * r2 - 1,
        x * x - y * y,
        2 * x * y,
        (3 * r2 - 2) * x,
        (3 * r2 - 2) * y,
        x**3 - 3 * x * y * y,
        3 * x * x * y - y**3,
        6 * r2 * r2 - 6 * r2 + 1,
    ]
    m = pupil > 0
    base = np.stack([np.ones(m.sum()), x[m], y[m]], axis=1)
    out = []
    for p in polys:
        v = p[m]
        v = v - base @ np.linalg.lstsq(base, v, rcond=None)[0]
        out.append(v / v.std())
    return np.array(out), m


@pytest.mark.parametrize("sigma", [0.1, 0.2, 0.3])
def test_marechal_low_order(sigma):
    # Extended Maréchal: S ≈ exp(−σ²). For phase with kurtosis κ the on-axis intensity
    # |⟨e^{iφ}⟩|² = 1 − σ² + (1/4 + κ/12) σ⁴ + O(σ⁶) differs from e^{−σ²} by (κ − 3)σ⁴/12
    # ≈ 0.1 % at σ = 0.3 for these modes; the peak of a tilt-free PSF is within 0.1 % of
    # the on-axis value. Required tolerance 2 %, far above both; 10 random draws each.
    im, pupil = _imager(2.0)
    modes, m = _low_order_modes(pupil)
    rng = np.random.default_rng(int(sigma * 100))
    for _ in range(10):
        opd = np.zeros((N_PUP, N_PUP))
        opd[m] = rng.standard_normal(len(modes)) @ modes
        s2 = metrics.residual_phase_variance(opd * LAM / (2 * np.pi), pupil, LAM)
        opd *= sigma / np.sqrt(s2) * LAM / (2 * np.pi)
        opd32 = opd.astype(np.float32)
        s2 = metrics.residual_phase_variance(opd32, pupil, LAM)
        assert abs(s2 / sigma**2 - 1) < 1e-4
        strehl = metrics.strehl_from_peak(im.psf(opd32), im.diffraction_psf)
        assert abs(strehl / np.exp(-s2) - 1) < 0.02, (sigma, strehl, np.exp(-s2))


@pytest.mark.parametrize("sigma", [0.15, 0.3])
def test_marechal_turbulent_screen(sigma):
    # A von Kármán screen (the project's generator) with tip/tilt removed and scaled to σ:
    # near-Gaussian phase, so exp(−σ²) holds to ≪ 2 % (deviation (κ − 3)σ⁴/12 with |κ − 3|
    # ≲ 1 for one realisation: ≤ 0.07 %). Required tolerance 2 %.
    from aosim.services.atmos.screens import InfinitePhaseScreen

    im, pupil = _imager(2.0)
    m = pupil > 0
    x, y = pupil_coordinates(N_PUP, DX)
    base = np.stack([np.ones(m.sum()), x[m], y[m]], axis=1)
    for seed in range(5):
        scr = InfinitePhaseScreen(N_PUP, DX, 0.17, 25.0, np.random.default_rng([99, seed]))
        v = scr.window.astype(np.float64)[m]
        v = v - base @ np.linalg.lstsq(base, v, rcond=None)[0]
        opd = np.zeros((N_PUP, N_PUP))
        opd[m] = v
        opd *= sigma / np.sqrt(metrics.residual_phase_variance(opd, pupil, LAM))
        opd32 = opd.astype(np.float32)
        s2 = metrics.residual_phase_variance(opd32, pupil, LAM)
        strehl = metrics.strehl_from_peak(im.psf(opd32), im.diffraction_psf)
        assert abs(strehl / np.exp(-s2) - 1) < 0.02, (sigma, strehl, np.exp(-s2))


def test_residual_phase_variance_removes_piston():
    pupil = make_pupil(64, D, 0.2)
    rng = np.random.default_rng(13)
    opd = rng.standard_normal((64, 64)) * 1e-7
    v1 = metrics.residual_phase_variance(opd, pupil, LAM)
    v2 = metrics.residual_phase_variance(opd + 3e-6, pupil, LAM)
    assert abs(v1 / v2 - 1) < 1e-9
    phi = 2 * np.pi / LAM * opd[pupil > 0]
    assert abs(v1 / phi.var() - 1) < 1e-12


# ----------------------------------------------------------------------------- engineering
_DET_SCRIPT = """
import hashlib, numpy as np
from aosim.optics.pupil import make_pupil
from aosim.services.science.imaging import PSFBatch, PSFImager
im = PSFImager(make_pupil(128, 8.0, 0.14), 8.0 / 128, 1.25e-6)
opd = (np.random.default_rng(5).standard_normal((128, 128)) * 4e-7).astype(np.float32)
print(hashlib.sha256(im.psf(opd).tobytes()).hexdigest())
"""


def test_bit_identical_across_processes():
    digests = {
        subprocess.run([sys.executable, "-c", _DET_SCRIPT], capture_output=True, text=True, check=True).stdout.strip()
        for _ in range(2)
    }
    im = PSFImager(make_pupil(128, 8.0, 0.14), 8.0 / 128, 1.25e-6)
    opd = (np.random.default_rng(5).standard_normal((128, 128)) * 4e-7).astype(np.float32)
    digests.add(hashlib.sha256(im.psf(opd).tobytes()).hexdigest())
    assert len(digests) == 1


def test_blocked_fft_matches_the_full_transform(monkeypatch):
    # The ELT-size path (PaddedIntensityFFT: pass 1 in place, pass 2 in row blocks) computes the
    # same DFT as FFT2; both are FFTW_ESTIMATE float32 transforms of the same rows and columns,
    # so they agree to float32 round-off (seen: bit-identical): tolerance 1e-6 of the peak.
    import aosim.services.science.imaging as imaging
    from aosim.optics.pupil import make_pupil

    n, N = 96, 250  # N not a multiple of the default block: the block is a divisor of N
    pupil = make_pupil(n, 8.0, 0.14, 4, 0.05, 10.0)
    opd = (np.random.default_rng(4).standard_normal((n, n)) * 8e-8).astype(np.float32)
    full = imaging.PSFImager(pupil, 8.0 / n, 1.65e-6, fft_size=N)
    monkeypatch.setattr(imaging, "BLOCKED_FFT_ABOVE", 0)
    blocked = imaging.PSFImager(pupil, 8.0 / n, 1.65e-6, fft_size=N)
    assert blocked._blocked is not None and full._blocked is None
    a, b = full.psf(opd), blocked.psf(opd)
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-6 * float(a.max()))
    assert blocked.diffraction_peak == pytest.approx(full.diffraction_peak, rel=1e-6)
    acc = np.zeros((N, N))
    blocked.accumulate(opd, acc, 0.5)
    np.testing.assert_allclose(acc, 0.5 * a, rtol=0, atol=1e-6 * float(a.max()))


def test_binned_encircled_energy_matches_the_exact_sum():
    # The ELT-size EE (OTF binned in |f|, first-order in each bin) against the exact sum over the
    # whole OTF, on an aberrated 5-frame long exposure (256², pupil 128 px). The neglected
    # second-order term is bounded by ½ (π δ R)², δ = 1/(64 N) the bin width (docstring).
    n, N = 128, 256
    pupil = make_pupil(n, 8.0, 0.14, 0, 0.0, 0.0)
    rng = np.random.default_rng(1)
    opd = np.cumsum(np.cumsum(rng.standard_normal((n, n)), 0), 1).astype(np.float32)
    opd *= np.float32(3e-7 / opd.std())
    im = PSFImager(pupil, 8.0 / n, 1.65e-6, fft_size=N)
    acc = np.zeros((N, N))
    for i in range(5):
        im.accumulate(np.roll(opd, 7 * i, 1), acc, 0.2)
    delta = 1.0 / (64 * N)
    for centre in ("centroid", (128.3, 127.9)):
        exact, binned = metrics._EE(acc, centre), metrics._BinnedEE(acc, centre)
        for r in (0.5, 2.0, 5.0, 20.0, 60.0, 127.0):
            assert abs(binned(r) - exact(r)) <= 0.5 * (np.pi * delta * r) ** 2 + 1e-12, (centre, r)


def test_metrics_every_samples_figures_but_accumulates_every_psf(tmp_path):
    # seeing-8m, 12 iterations in one process: with metrics_every = 3 the long-exposure PSF is the
    # same array as with 1 (every PSF accumulated), and STREHLTS holds iterations 0, 3, 6, 9 of
    # the every-iteration series, exactly.
    from astropy.io import fits

    from aosim.runtime.launcher import launch

    manifest = Path(__file__).resolve().parents[2] / "compose" / "seeing-8m.toml"
    out = {}
    for every in (1, 3):
        res = launch(
            manifest,
            tmp_path / str(every),
            overrides=[f"science.metrics_every={every}", "science.exposure_start=0"],
            iterations=12,
            single_process=True,
            progress=False,
        )
        assert res.status == "completed", res.error
        fits_name = next(iter(res.summary["science"].values()))["fits"]
        with fits.open(tmp_path / str(every) / fits_name) as hdus:
            out[every] = (hdus[0].data.copy(), hdus["STREHLTS"].data.copy(), hdus[0].header["METEVERY"])
            # the summary's long-exposure Strehl is the on-axis one, the peak beside it (float32 FITS: rel 1e-6)
            le_psf, diff = hdus[0].data.astype(np.float64), hdus["DIFFRACTION"].data.astype(np.float64)
            fig = next(iter(res.summary["science"].values()))
            assert fig["strehl"] == pytest.approx(metrics.strehl_on_axis(le_psf, diff), rel=1e-5)
            assert fig["strehl_peak"] == pytest.approx(metrics.strehl_from_peak(le_psf, diff), rel=1e-5)
            assert hdus[0].header["STREHL"] == pytest.approx(fig["strehl"], rel=1e-6)
    assert np.array_equal(out[1][0], out[3][0])
    assert out[3][2] == 3 and out[1][2] == 1
    np.testing.assert_array_equal(out[3][1], out[1][1][::3])


# ----------------------------------------------------------------------------- Strehl estimators
def test_on_axis_strehl_of_a_shifted_psf_is_the_diffraction_psf_at_the_offset():
    # a tilt of exactly 3 PSF pixels (3 λ/(N dx)) moves the PSF by 3 pixels, exactly (a pure phase
    # ramp with integer cycles over N): the peak Strehl stays 1, the on-axis one is the diffraction
    # PSF 3 pixels from its centre over its centre, which is what the long exposure of such frames holds
    im, pupil = _imager(n=64)
    n, N = 64, im.fft_size
    x = (np.arange(n) - (n - 1) / 2) * (D / n)
    opd = np.broadcast_to(3 * LAM / (N * D / n) * x[None, :], (n, n)).astype(np.float32)
    psf = im.psf(opd)
    c = N // 2
    assert metrics.strehl_from_peak(psf, im.diffraction_psf) == pytest.approx(1.0, abs=1e-5)
    want = im.diffraction_psf[c, c - 3] / im.diffraction_psf[c, c]
    assert metrics.strehl_on_axis(psf, im.diffraction_psf) == pytest.approx(want, rel=1e-4)


def test_on_axis_strehl_of_finite_exposures_is_unbiased_and_the_peak_is_not():
    # Synthetic exposures where the expected long-exposure Strehl is known exactly: each frame an
    # independent periodic Gaussian phase screen φ = Re Σ_f c_f e^{2πi f·x} on a 64² grid (c_f complex
    # normal, E|c_f|² = 2 W_f, W a von Kármán-like spectrum), so cov φ(Δ) = Σ_f W_f cos 2πf·Δ exactly and
    # E[I(0)] / I_diff(0) = Σ_Δ ACF_P(Δ) e^{−D_φ(Δ)/2} / Σ_Δ ACF_P(Δ) (Gaussian phase: E e^{iX} = e^{−var X/2}),
    # ~0.54 % here, the uncorrected glao-8m regime. M = 100 exposures of K = 10 frames: the mean of the
    # on-axis estimator lies within 3 standard errors (spread over the M exposures / √M) of the exact
    # value; the mean of the peak estimator is measured +8.5 % (4.4 s.e.) above it: it must be > 2.5 s.e.
    # above (its bias is what the estimator change removes).
    n, G, K, M = 32, 64, 10, 100
    pupil = make_pupil(n, D)
    im = PSFImager(pupil, D / n, LAM, fft_size=G)
    f = np.fft.fftfreq(G)
    W = 1e-4 * (f[:, None] ** 2 + f[None, :] ** 2 + G**-2.0) ** (-11 / 12)
    W[0, 0] = 0.0
    cov = np.fft.ifft2(W).real * G * G  # Σ_f W_f cos(2π f·Δ) on lags mod G
    acf = np.fft.ifft2(np.abs(np.fft.fft2(pupil.astype(np.float64), s=(G, G))) ** 2).real
    exact = float((acf * np.exp(-(cov[0, 0] - cov))).sum() / acf.sum())
    rng = np.random.default_rng(7)
    axis, peak = [], []
    for _ in range(M):
        acc = np.zeros((G, G))
        for _ in range(K):
            c = (rng.standard_normal((G, G)) + 1j * rng.standard_normal((G, G))) * np.sqrt(W)
            phi = np.fft.ifft2(c).real * G * G
            acc += im.psf((phi[:n, :n] * LAM / (2 * np.pi)).astype(np.float32))
        acc /= K
        axis.append(metrics.strehl_on_axis(acc, im.diffraction_psf))
        peak.append(metrics.strehl_from_peak(acc, im.diffraction_psf))
    axis, peak = np.array(axis), np.array(peak)
    se_axis, se_peak = axis.std(ddof=1) / np.sqrt(M), peak.std(ddof=1) / np.sqrt(M)
    assert abs(axis.mean() - exact) <= 3 * se_axis, (axis.mean(), exact, se_axis)
    assert peak.mean() - exact > 2.5 * se_peak, (peak.mean(), exact, se_peak)


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_batch_of_targets_is_each_imager_bit_for_bit(compiled):
    # the science camera images all targets with PSFBatch (NumPy passes or the compiled loops, the
    # same bits): each PSF, and the long exposure it adds to, must be the bits its own PSFImager gives
    rng = np.random.default_rng(11)
    n, N = 32, 64
    pupil = make_pupil(n, 4.0, 0.2)
    wavelengths = [1.25e-6, 1.65e-6, 0.9e-6]
    imagers = [PSFImager(pupil, 4.0 / n, wl, fft_size=N) for wl in wavelengths]
    opds = (rng.standard_normal((3, n, n)) * 2e-7).astype(np.float32)
    long_exposure = np.ones((3, N, N))
    before = propagation.kernels_compiled()
    propagation.use_compiled_kernels(compiled)
    try:
        out = PSFBatch(imagers).psfs(opds, np.full((3, N, N), np.nan, np.float32), long_exposure)
        with pytest.raises(ValueError, match="out must be"):  # the compiled loops check no bounds
            PSFBatch(imagers).psfs(opds, np.zeros((3, N, N + 8), np.float32))
        with pytest.raises(ValueError, match="long_exposure must be"):
            PSFBatch(imagers).psfs(opds, np.zeros((3, N, N), np.float32), np.zeros((3, N, N), np.float32))
    finally:
        propagation.use_compiled_kernels(before)
    for t, im in enumerate(imagers):
        own = im.psf(opds[t])
        np.testing.assert_array_equal(out[t].view(np.uint32), own.view(np.uint32))
        np.testing.assert_array_equal(long_exposure[t], 1.0 + own.astype(np.float64))
    with pytest.raises(ValueError, match="same pupil"):
        PSFBatch([imagers[0], PSFImager(pupil, 4.0 / n, 1e-6, fft_size=N + 2)])


def test_residual_variances_match_the_one_map_references():
    # the camera's batched residuals: piston-removed as residual_phase_variance (converted to m²) and
    # tip-tilt-removed as that minus TipTilt.variance, for maps with a large piston and tilt (the
    # one-pass Σwφ² − m² form must not lose them): float64 rounding only, so 1e-9 relative
    rng = np.random.default_rng(12)
    n = 40
    pupil = make_pupil(n, 8.0, 0.14)
    y, x = np.indices((n, n))
    opds = (rng.standard_normal((4, n, n)) * 1e-7).astype(np.float32)
    opds[1] += np.float32(3e-6)  # piston 30 × the rms
    opds[2] += (2e-8 * x - 1e-8 * y).astype(np.float32)  # tip-tilt
    opds[3] = (3e-8 * y + 1e-6).astype(np.float32)  # a pure plane: nothing left once tip-tilt is removed
    var, tt_removed = metrics.ResidualVariances(pupil)(opds)
    tt = metrics.TipTilt(pupil)
    k2 = (1e-6 / (2 * np.pi)) ** 2
    for t in range(4):
        ref = metrics.residual_phase_variance(opds[t], pupil, 1e-6) * k2
        assert var[t] == pytest.approx(ref, rel=1e-9)
        if t < 3:
            assert tt_removed[t] == pytest.approx(ref - tt.variance(opds[t]), rel=1e-9)
    assert tt_removed[3] <= 1e-9 * var[3]
    # a map's figures do not depend on the other maps (a camera split by targets gives the whole's bits)
    alone = metrics.ResidualVariances(pupil)(opds[2:3].copy())
    assert alone[0][0] == var[2] and alone[1][0] == tt_removed[2]
