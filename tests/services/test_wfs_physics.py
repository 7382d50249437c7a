"""Shack-Hartmann WFS physics (aosim.optics.shack_hartmann / detector / centroiding).

All noise tests use fixed seeds; every tolerance is derived in the comment next to it.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.integrate import quad

from aosim.optics.pupil import make_pupil, pupil_coordinates
from aosim.optics.centroiding import Centroider, cog, thresholded_cog, weighted_cog
from aosim.optics.detector import Detector, sky_photons_per_pixel, star_photons
from aosim.optics.shack_hartmann import ShackHartmann
from aosim.optics.units import RAD_TO_ARCSEC

LAM = 600e-9
D = 8.0
N_PUP = 128
DX = D / N_PUP  # 6.25 cm: 8 phase pixels per 0.5 m sub-aperture
AS = 1.0 / RAD_TO_ARCSEC  # one arcsecond in radians


@pytest.fixture(scope="module")
def pupil():
    return make_pupil(N_PUP, D)


def scao8m(pupil, **kw):
    """The project's scao-8m WFS: 16×16 sub-apertures, 8×8 pixels of 0.25″ at 600 nm."""
    return ShackHartmann(pupil, DX, 16, LAM, 0.25 * AS, 8, **kw)


def tilt_opd(ax, ay):
    """OPD (m) of a tilt dOPD/dx = ax, dOPD/dy = ay (rad) over the pupil grid, float32."""
    x, y = pupil_coordinates(N_PUP, DX)
    return (ax * x + ay * y).astype(np.float32)


def continuous_cog_gain(shift_px, pixel_lod, n_pix):
    """CoG response / shift of a CONTINUOUS square sub-aperture (ground truth, no pupil
    sampling): 1-D pixel CoG of ∫_pixel sinc²(θ − s) (θ, s in λ/d), P pixels of width
    pixel_lod λ/d centred on 0. The 2-D spot is separable, so the x-centroid is this 1-D one."""
    s = shift_px * pixel_lod
    c = (np.arange(n_pix) - (n_pix - 1) / 2) * pixel_lod
    J = np.array([quad(lambda t: np.sinc(t - s) ** 2, cc - pixel_lod / 2, cc + pixel_lod / 2)[0] for cc in c])
    return float(J @ c / J.sum()) / s


# --- geometry ------------------------------------------------------------------------------
def test_scao8m_valid_count_and_layout(pupil):
    sh = scao8m(pupil)
    # Independent count: pixel-centre sampled circle of radius 64 px centred at (63.5, 63.5);
    # a sub-aperture is valid when ≥ 50 % of its 64 pixel centres are inside. The 8-fold
    # symmetric grid gives 52 valid per quadrant: 16·16 = 256 minus the 4·12 = 48 corner
    # sub-apertures that are under half lit (12 per quadrant: in each quadrant's outer ring,
    # rows with 3, 2, 2, 1, 1, 1, 1, 1 missing when counted from the corner) → 208.
    cnt = 0
    yy, xx = np.mgrid[0:N_PUP, 0:N_PUP]
    inside = np.hypot(xx - 63.5, yy - 63.5) <= 64.0
    for i in range(16):
        for j in range(16):
            if inside[8 * i : 8 * i + 8, 8 * j : 8 * j + 8].sum() >= 32:
                cnt += 1
    assert cnt == 208
    assert sh.n_valid == 208
    assert sh.valid.shape == (16, 16) and sh.valid.sum() == 208
    # row-major order, slopes [sx…, sy…]
    idx = sh.valid_index
    assert np.all(np.diff(idx[:, 0] * 16 + idx[:, 1]) > 0)
    assert sh.measure(np.zeros((N_PUP, N_PUP), np.float32)).shape == (416,)
    np.testing.assert_allclose(sh.subap_area_m2, 0.25 * sh.illuminated_fraction)
    # 8×8 px of 0.25″ = 2″ field; the sampled-pupil period λ/dx = 1.98″ is slightly smaller
    assert sh.field_of_view_rad / AS == pytest.approx(2.0)
    assert sh.alias_period_rad / AS == pytest.approx(1.9801, abs=1e-4)
    assert not sh.alias_free
    assert scao8m(pupil, phase_oversampling=2).alias_free
    assert sh.mosaic().shape == (128, 128)


# --- exact sampling ------------------------------------------------------------------------
def brute_force_spot(field, dx, ps, P, period, K=12):
    """Pixel integrals of |Σ a e^{−2πiθ·x/λ}|² by K-point Gauss-Legendre per pixel and axis
    (float64), clipped to |θ| ≤ period/2, with the WFS normalisation (flux 1)."""
    g, w = np.polynomial.legendre.leggauss(K)
    nodes, wts = [], []
    for c in range(P):
        a, b = max((c - P / 2) * ps, -period / 2), min((c - P / 2 + 1) * ps, period / 2)
        nodes.append((a + b) / 2 + (b - a) / 2 * g if b > a else np.zeros(K))
        wts.append((b - a) / 2 * w if b > a else np.zeros(K))
    th, wt = np.concatenate(nodes), np.concatenate(wts)
    p = field.shape[0]
    F = np.exp(-2j * np.pi * np.outer(th, np.arange(p) * dx) / LAM)
    img = np.abs(F @ field @ F.T) ** 2 * np.outer(wt, wt)
    return img.reshape(P, K, P, K).sum(axis=(1, 3)) / period**2 / p**2


@pytest.mark.parametrize("ps_arcsec, P, u", [(0.25, 8, 1), (0.2, 8, 1), (0.13, 16, 1), (0.25, 8, 2)])
def test_spots_match_brute_force_pixel_integration(ps_arcsec, P, u):
    # An obstructed pupil (partial sub-apertures) and a smooth random OPD of ~1 rad rms per
    # sub-aperture. Gauss-Legendre with 12 nodes per pixel integrates the trigonometric
    # polynomial (≤ 0.9 cycle per pixel here) to ~1e-12, so the difference is the model's
    # float32 rounding: a few 1e-7 of the peak; 2e-6 allows for 10 accumulated roundings.
    pup = make_pupil(N_PUP, D, obstruction_ratio=0.3)
    rng = np.random.default_rng(1)
    opd = (np.cumsum(np.cumsum(rng.standard_normal((N_PUP, N_PUP)), 0), 1) * 3e-9).astype(np.float32)
    sh = ShackHartmann(pup, DX, 16, LAM, ps_arcsec * AS, P, phase_oversampling=u)
    img = sh.spots(opd).copy()
    opd_s = sh._oversample(opd) if u > 1 else opd
    amp = np.repeat(np.repeat(pup, u, 0), u, 1)
    q = sh.p * u
    for b in (0, 7, 60, 111):
        i, j = sh.valid_index[b]
        sl = np.s_[i * q : (i + 1) * q, j * q : (j + 1) * q]
        field = amp[sl] * np.exp(2j * np.pi * opd_s[sl].astype(np.float64) / LAM)
        ref = brute_force_spot(field, DX / u, sh.pixel_scale_rad, P, sh.alias_period_rad)
        assert np.abs(img[b] - ref).max() < 2e-6 * ref.max()


def test_flux_normalisation(pupil):
    # FoV (2″) ≥ period (1.98″): the detector holds the whole period, so each spot sums to
    # flux × illuminated fraction whatever the phase (Parseval), to float32 rounding (1e-5).
    sh = scao8m(pupil, flux=500.0)
    rng = np.random.default_rng(3)
    opd = (rng.standard_normal((N_PUP, N_PUP)) * 50e-9).astype(np.float32)
    for o in (np.zeros_like(opd), opd):
        s = sh.spots(o).sum(axis=(1, 2))
        np.testing.assert_allclose(s, 500.0 * sh.illuminated_fraction, rtol=1e-5)
    assert sh.spots(opd, flux=2.0).sum() == pytest.approx(2.0 * sh.illuminated_fraction.sum(), rel=1e-5)


# --- tilt response -------------------------------------------------------------------------
WELL_SAMPLED = dict(ps=0.125, P=16, u=2)  # ≈ λ/2d pixels (Nyquist), 2″ field, alias-free


@pytest.mark.parametrize("shift_px", [0.1, 0.2, 0.3, 0.5])
@pytest.mark.parametrize("direction", ["x", "y", "diag"])
def test_tilt_gives_slope_well_sampled(pupil, shift_px, direction):
    # Well sampled (0.125″ ≈ λ/2d), field 16 × 0.125″ = 8 λ/d, period 2λ/dx = 3.96″ ≥ 2 × FoV:
    # for 0.1–0.5 px of motion the CoG of every fully illuminated sub-aperture returns the tilt
    # within 2 % (observed gain 0.999 → 0.988: the finite-field truncation bias, which grows
    # with the shift), the other axis ~0, and the gain agrees with the continuous-aperture
    # truth computed independently by quadrature within 0.5 % (observed ≤ 0.25 %).
    sh = ShackHartmann(
        pupil, DX, 16, LAM, WELL_SAMPLED["ps"] * AS, WELL_SAMPLED["P"], phase_oversampling=WELL_SAMPLED["u"]
    )
    B = sh.n_valid
    a = shift_px * sh.pixel_scale_rad
    ax, ay = {"x": (a, 0.0), "y": (0.0, a), "diag": (a / np.sqrt(2), a / np.sqrt(2))}[direction]
    sl = sh.measure(tilt_opd(ax, ay))
    full = sh.illuminated_fraction >= 0.999
    sx, sy = sl[:B][full], sl[B:][full]
    for s, t in ((sx, ax), (sy, ay)):
        if t:
            np.testing.assert_allclose(s, t, rtol=0.02)
        else:
            assert np.abs(s).max() < 1e-4 * a
    if direction == "x":
        truth = continuous_cog_gain(shift_px, sh.pixel_scale_rad / (LAM / sh.subap_pitch_m), sh.P)
        np.testing.assert_allclose(sx / ax, truth, rtol=0.005)


def test_tilt_scao8m_linear_range_and_bias(pupil):
    # scao-8m (0.25″ ≈ 1.01 λ/d pixels: undersampled, 2″ = 8 λ/d field, default u = 1).
    sh = scao8m(pupil)
    B = sh.n_valid
    full = sh.illuminated_fraction >= 0.999
    gains = {}
    for shift_px in (0.1, 0.2, 0.3, 0.5):
        a = shift_px * sh.pixel_scale_rad
        for ax, ay in ((a, 0.0), (0.0, a), (a / np.sqrt(2), a / np.sqrt(2))):
            sl = sh.measure(tilt_opd(ax, ay))
            g = [sl[:B][full] / ax if ax else None, sl[B:][full] / ay if ay else None]
            gains[(shift_px, ax > 0, ay > 0)] = g
            # Linear range: up to 0.2 px the slope equals the tilt within 2 % (gain 1.006, 0.993).
            if shift_px <= 0.2:
                for gg in g:
                    if gg is not None:
                        np.testing.assert_allclose(gg, 1.0, rtol=0.02)
    # Beyond it the gain drops (0.974 at 0.3 px, 0.936 at 0.5 px): finite-field truncation
    # plus the periodic wrap of the sampled pupil (period 1.98″ < 2″ field).
    g5 = gains[(0.5, True, False)][0]
    assert np.all(g5 < 0.95) and np.all(g5 > 0.9)
    # Physical cross-check: with phase oversampling 2 (period 3.96″) the model follows the
    # continuous-aperture CoG response (gain 1.032, 1.021, 1.005, 0.974 for 0.1…0.5 px — a
    # real undersampling effect) within 1 % (observed ≤ 0.6 %).
    sh2 = scao8m(pupil, phase_oversampling=2)
    for shift_px in (0.1, 0.3, 0.5):
        a = shift_px * sh2.pixel_scale_rad
        g = sh2.measure(tilt_opd(a, 0.0))[:B][full] / a
        truth = continuous_cog_gain(shift_px, sh2.pixel_scale_rad / (LAM / 0.5), 8)
        np.testing.assert_allclose(g, truth, rtol=0.01)
    # Partially lit edge sub-apertures have a lower small-tilt gain (down to ≈ 0.87): their
    # wider spots are truncated by the 8 λ/d field; slopes keep the tilt's sign.
    a = 0.1 * sh.pixel_scale_rad
    gp = sh.measure(tilt_opd(a, 0.0))[:B][~full] / a
    assert np.all(gp > 0.8) and np.all(gp < 1.02)


# --- reference, determinism, limits ---------------------------------------------------------
def test_reference_flat_is_zero_and_subtracted(pupil):
    for kw in ({}, dict(centroider="tcog", threshold=0.1), dict(centroider="wcog", weights_fwhm_px=3.0)):
        sh = scao8m(pupil, **kw)
        # a real pupil amplitude with flat phase gives a centro-symmetric spot: reference = 0
        # up to float32 rounding (1e-7 px observed)
        assert np.abs(sh.reference).max() < 1e-5 * sh.pixel_scale_rad
        assert np.abs(sh.reference_px).max() < 1e-5
        assert np.abs(sh.measure(np.zeros((N_PUP, N_PUP), np.float32))).max() < 1e-5 * sh.pixel_scale_rad
    # an artificial reference is subtracted from every measurement
    sh = scao8m(pupil)
    sh.reference = np.full(2 * sh.n_valid, 1e-7, np.float32)
    np.testing.assert_allclose(sh.measure(np.zeros((N_PUP, N_PUP), np.float32)), -1e-7, atol=1e-12)
    sh.calibrate_reference()
    assert np.abs(sh.reference).max() < 1e-5 * sh.pixel_scale_rad


def test_determinism(pupil):
    rng = np.random.default_rng(5)
    opd = (rng.standard_normal((N_PUP, N_PUP)) * 80e-9).astype(np.float32)
    det = Detector(read_noise_e=2.0, background_e_per_px=1.5, gain_e_per_adu=0.5, bits=12, bias_adu=100)
    out = []
    for _ in range(2):
        sh = scao8m(pupil, flux=300.0)
        s = sh.spots(opd).copy()
        m = sh.measure(opd, det, np.random.default_rng(42)).copy()
        out.append((s, m, sh.last_frame.copy()))
    for a, b in zip(out[0], out[1]):
        np.testing.assert_array_equal(a, b)
    # quantised frame: integer ADU × gain, minus the (known) background level 1.5·f
    fr = out[0][2] + sh.illuminated_fraction[:, None, None].astype(np.float32) * 1.5
    np.testing.assert_allclose(fr / 0.5, np.round(fr / 0.5), atol=1e-3)


def test_zero_flux_is_safe(pupil):
    sh = scao8m(pupil, flux=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with np.errstate(all="raise"):
            # no light: centroid 0, so the slope is minus the (≈ 1e-14 rad) flat reference
            s = sh.measure(tilt_opd(1e-7, 0.0))
            assert np.isfinite(s).all() and np.all(s == -sh.reference)
            s = sh.measure(tilt_opd(1e-7, 0.0), Detector(photon_noise=True), np.random.default_rng(0))
            assert np.all(s == -sh.reference)
            z = np.zeros((3, 8, 8), np.float32)
            for meth in ("cog", "tcog", "wcog"):
                c = Centroider(3, 8, meth, threshold=0.2, weights_fwhm_px=3.0)(z)
                assert np.all(c == 0)
            assert np.all(cog(z) == 0) and np.all(thresholded_cog(z, 0.2) == 0)
            assert np.all(weighted_cog(z, np.ones((8, 8))) == 0)
    # also a single dark spot among lit ones
    img = np.random.default_rng(0).random((4, 8, 8)).astype(np.float32)
    img[2] = 0
    c = Centroider(4, 8)(img)
    assert np.all(c[2] == 0) and np.isfinite(c).all()


def test_centroider_limits():
    rng = np.random.default_rng(7)
    img = (rng.random((50, 8, 8)) ** 4 * 100).astype(np.float32)
    c0 = cog(img)
    # float32 sums of 64 values ~1e2: relative rounding ~1e-6 of the range (±3.5 px)
    np.testing.assert_allclose(Centroider(50, 8, "cog")(img), c0, atol=1e-5)
    np.testing.assert_allclose(Centroider(50, 8, "tcog", threshold=0.0)(img), c0, atol=1e-5)
    np.testing.assert_allclose(Centroider(50, 8, "tcog", threshold=0.0, threshold_mode="absolute")(img), c0, atol=1e-5)
    np.testing.assert_allclose(thresholded_cog(img, 0.0), c0, atol=1e-12)
    # weight FWHM 1e4 px: W = 1 − r²/(2σ²) + …, σ = 4247 px, r ≤ 5 px → 1 − 7e-7: centroids
    # move by < 1e-6 × 3.5 px; float32 adds 1e-5
    wide = Centroider(50, 8, "wcog", weights_fwhm_px=1e4, centres_px=rng.uniform(-1, 1, (50, 2)))
    np.testing.assert_allclose(wide(img), c0, atol=2e-5)
    # thresholding: relative threshold t·max, subtract then clip (matches the float64 function)
    tc = Centroider(50, 8, "tcog", threshold=0.3)(img)
    np.testing.assert_allclose(tc, thresholded_cog(img, 0.3), atol=1e-5)
    ta = Centroider(50, 8, "tcog", threshold=20.0, threshold_mode="absolute")(img)
    np.testing.assert_allclose(ta, thresholded_cog(img, 20.0, "absolute"), atol=1e-5)


# --- noise ---------------------------------------------------------------------------------
def _theory_var(sh, spots, sigma_r=0.0, bkg=0.0):
    """Linearised CoG variance per axis (px²) for Poisson(spot + b) + N(0, σ_r²) per pixel:
    var_x = Σ_k (λ_k + b + σ_r²)(x_k − x̄)² / N²,  N = Σ λ_k, x̄ the noiseless centroid
    (the delta method on Σ x n / Σ n; exact to O(1/N) relative)."""
    P = sh.P
    c = np.arange(P) - (P - 1) / 2
    y, x = np.meshgrid(c, c, indexing="ij")
    lam = spots.astype(np.float64)
    Nph = lam.sum(axis=(1, 2))
    out = []
    for coord in (x, y):
        mean = (lam * coord).sum(axis=(1, 2)) / Nph
        d2 = (coord[None] - mean[:, None, None]) ** 2
        out.append(((lam + bkg * sh.illuminated_fraction[:, None, None] + sigma_r**2) * d2).sum(axis=(1, 2)) / Nph**2)
    return out


@pytest.mark.parametrize("sigma_r, bkg", [(0.0, 0.0), (2.0, 1.0)])
def test_noise_variance_matches_theory(pupil, sigma_r, bkg):
    # Diffraction-limited spots with a small tilt, 1000 photons per full sub-aperture, K = 300
    # frames. Each sub-aperture's slope error is normalised by its own theoretical σ (exact
    # second moment of the noiseless pixelated spot, so the theory is exact for CoG to O(1/N)),
    # and the normalised errors are pooled over 208 sub-apertures × 300 frames = 62 400
    # independent samples per axis: relative std of the variance ≈ √(2/62 400) = 0.57 %, so
    # the 15 % tolerance (and the tighter 4 %, ≥ 5σ plus ≤ 1 % delta-method bias) hold.
    sh = scao8m(pupil, flux=1000.0)
    B, K = sh.n_valid, 300
    opd = tilt_opd(0.15 * sh.pixel_scale_rad, -0.1 * sh.pixel_scale_rad)
    clean = sh.measure(opd).copy()
    vx, vy = _theory_var(sh, sh.last_spots, sigma_r, bkg)
    det = Detector(read_noise_e=sigma_r, background_e_per_px=bkg)
    rng = np.random.default_rng(2024)
    acc = np.empty((K, 2 * B))
    for k in range(K):
        acc[k] = sh.measure(opd, det, rng)
    err = (acc - clean) / sh.pixel_scale_rad  # px
    for e, v in ((err[:, :B], vx), (err[:, B:], vy)):
        ratio = np.mean(e**2 / v[None, :])
        assert abs(ratio - 1) < 0.15
        assert abs(ratio - 1) < 0.04, ratio
    # the mean slope is unbiased: |mean| ≤ 5 σ/√(K·B) pooled
    z = err[:, :B].mean(axis=0) / np.sqrt(vx / K)
    assert abs(z.mean()) < 5 / np.sqrt(B)


def test_detector_photometry_and_expected_image():
    # 10 mag star, Z = 1e10 ph/s/m², τ = 0.5, 1 ms, 0.25 m²: 1e10·1e-4·0.5·1e-3·0.25 = 125
    assert star_photons(10.0, 1e10, 1e-3, 0.25, 0.5) == pytest.approx(125.0)
    # sky 20 mag/arcsec², same band: 1e10·1e-8·0.5·1e-3·0.25·0.25² = 7.8125e-4 per pixel
    assert sky_photons_per_pixel(0.25, 1e-3, 0.25, 0.5, sky_mag_arcsec2=20.0, zero_point_ph_s_m2=1e10) == pytest.approx(
        7.8125e-4
    )
    assert sky_photons_per_pixel(0.25, 1e-3, 0.25, 0.5, sky_ph_s_m2_arcsec2=100.0) == pytest.approx(7.8125e-4)
    spots = np.random.default_rng(0).random((3, 8, 8)).astype(np.float32)
    det = Detector(read_noise_e=3.0, background_e_per_px=5.0, dark_e_per_px=1.0)
    np.testing.assert_allclose(det.expose(spots, noise=False, fraction=np.array([1, 0.5, 0.7])), spots, atol=1e-6)
    raw = Detector(background_e_per_px=5.0, subtract_background=False).expose(spots, noise=False, fraction=0.5)
    np.testing.assert_allclose(raw, spots + 2.5, atol=1e-6)
    # mean of many noisy frames → expected image (background subtracted): σ/√K with
    # σ² = λ + b + σ_r² ≤ 1 + 5 + 1 + 9 = 16, K = 4000 → 0.063; 6σ → 0.4
    rng = np.random.default_rng(1)
    m = np.mean([det.expose(spots, rng) for _ in range(4000)], axis=0)
    assert np.abs(m - spots).max() < 0.4
    with pytest.raises(ValueError):
        det.expose(spots, None)


def test_sign_convention_matches_psf_imager(pupil):
    # PSFImager: dOPD/dx = α moves the PSF by +α towards higher column index. The SH spots
    # move the same way: the spot mean column and the slope follow +α (1 px tilt in x, and
    # −1 px in y → towards lower row index).
    from aosim.services.science.imaging import PSFImager

    sh = scao8m(pupil)
    B = sh.n_valid
    a = sh.pixel_scale_rad
    opd = tilt_opd(a, -a)
    imgr = PSFImager(pupil, DX, LAM)
    psf = imgr.psf(opd)
    N = imgr.fft_size
    cc = np.arange(N) - N // 2
    px_psf = (psf.sum(0) @ cc) * imgr.pixel_scale_rad, (psf.sum(1) @ cc) * imgr.pixel_scale_rad
    assert px_psf[0] == pytest.approx(a, rel=0.05) and px_psf[1] == pytest.approx(-a, rel=0.05)
    sl = sh.measure(opd)
    assert np.all(sl[:B] > 0.8 * a) and np.all(sl[B:] < -0.8 * a)
    spots = sh.last_spots
    cols = spots.sum(axis=1) @ (np.arange(8) - 3.5)
    rows = spots.sum(axis=2) @ (np.arange(8) - 3.5)
    assert np.all(cols > 0) and np.all(rows < 0)


@pytest.mark.parametrize("oversampling", [1, 2])
def test_spots_with_the_compiled_intensity_are_the_numpy_bits(oversampling):
    # a long run forms the spots' |X|² in one compiled pass (aosim.optics.intensity_kernels): the same
    # float32 operations as the NumPy passes of a short run, so every spot must be the same bits
    from aosim.optics import propagation

    sh = ShackHartmann(
        make_pupil(64, 8.0, 0.14), 8.0 / 64, 8, 589e-9, 0.5 / RAD_TO_ARCSEC, 8, phase_oversampling=oversampling
    )
    opd = (np.random.default_rng(4).standard_normal((64, 64)) * 3e-7).astype(np.float32)
    before = propagation.kernels_compiled()
    propagation.use_compiled_kernels(False)
    try:
        numpy_spots = sh.spots(opd).copy()
        propagation.use_compiled_kernels(True)
        compiled_spots = sh.spots(opd).copy()
    finally:
        propagation.use_compiled_kernels(before)
    assert numpy_spots.sum() > 0
    np.testing.assert_array_equal(compiled_spots.view(np.uint32), numpy_spots.view(np.uint32))
