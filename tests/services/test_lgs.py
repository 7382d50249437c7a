"""Laser guide stars: spot elongation, LGS photometry and noise, tip-tilt removal, tip-tilt-removed residual.

Physics in aosim.optics.lgs and aosim.optics.shack_hartmann; every tolerance is derived next to its test.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from aosim.errors import ParamError
from aosim.optics import shack_hartmann_sensor as shs
from aosim.optics.centroiding import cog
from aosim.optics.detector import Detector
from aosim.optics.lgs import SodiumColumn, line_image_moments, sodium_profile
from aosim.optics.pupil import make_pupil
from aosim.optics.shack_hartmann import ShackHartmann
from aosim.optics.units import ARCSEC
from aosim.ports import content_key
from aosim.compose.params import to_plain
from aosim.services.science.metrics import TipTilt, residual_phase_variance

LAM = 589e-9  # sodium D2
D, N_PUP, S = 8.0, 160, 10
DX = D / N_PUP  # 5 cm: 16 phase pixels per 0.8 m sub-aperture
PERIOD = LAM / DX  # Λ = 2.43″: spot period of the sampled pupil
P = 16
PIX = PERIOD / P  # detector field = one period exactly: nothing lost, nothing counted twice
H = 90e3


@pytest.fixture(scope="module")
def gaussian_pupil():
    """Every sub-aperture a Gaussian amplitude of σ_a = 0.1 m (edge amplitude e^-8): its spot is a
    Gaussian of finite second moments (a square sub-aperture's sinc² has none)."""
    c = (np.arange(N_PUP // S) - (N_PUP // S - 1) / 2) * DX
    g = np.exp(-(c**2) / (2 * 0.1**2))
    return np.tile(np.outer(g, g), (S, S)).astype(np.float32)


def sensor(pupil, **kw):
    return ShackHartmann(pupil, DX, S, LAM, PIX, P, valid_threshold=0.01, **kw)


def second_moments(img):
    """Pixel-image covariance float64 (B, 2, 2) rad² about each spot's own centroid (no centroider)."""
    img = img.astype(np.float64)
    x = (np.arange(P) - (P - 1) / 2) * PIX
    tot = img.sum(axis=(1, 2))
    px, py = img.sum(axis=1), img.sum(axis=2)  # (B, x), (B, y)
    mx, my = px @ x / tot, py @ x / tot
    dx, dy = x[None] - mx[:, None], x[None] - my[:, None]
    cxx = (px * dx**2).sum(1) / tot
    cyy = (py * dy**2).sum(1) / tot
    cxy = np.einsum("byx,by,bx->b", img, dy, dx) / tot
    return np.stack([np.stack([cxx, cxy], -1), np.stack([cxy, cyy], -1)], -1)


def flat():
    return np.zeros((N_PUP, N_PUP), np.float32)


# --- elongation geometry -----------------------------------------------------------------------
@pytest.mark.parametrize("fwhm_m, launch", [(5e3, (0.0, 0.0)), (3e3, (4.5, 0.0)), (3e3, (-1.0, 3.0))])
def test_elongation_length_and_direction_match_geometry(gaussian_pupil, fwhm_m, launch):
    # Convolution adds second moments exactly, so elongated − thin covariance of the pixel images =
    # the line image's covariance: rms |b|·σ_h/H²·(1 + 4σ_h²/H²) along b = r_s − r_L (the 1/h
    # nonlinearity to second order: var(1/(1+u) − 1) = s² + 8s⁴, s = σ_h/H), zero across.
    # Deterministic; what remains is the ±4σ truncation of the sampled profile (−0.05 % in rms), the
    # periodic field (spot + line reach ≥ 3.7σ of the field edge: < 0.3 % of the variance) and float32:
    # 0.5 % on the rms (measured 0.9993–0.9996), the minor axis < 2 % of the major, the angle < 0.1°.
    col = SodiumColumn(H, fwhm_m, launch_m=launch)
    thin, thick = sensor(gaussian_pupil), sensor(gaussian_pupil, elongation=col)
    assert thick.elongated and not thin.elongated
    excess = second_moments(thick.spots(flat())) - second_moments(thin.spots(flat()))
    b = thick.subap_centres_m - np.array(launch)
    length = np.hypot(b[:, 0], b[:, 1])
    s = fwhm_m / (2 * np.sqrt(2 * np.log(2))) / H
    expected = length * s / H * (1 + 4 * s * s)
    ev, evec = np.linalg.eigh(excess)
    major, minor = np.sqrt(ev[:, 1]), np.sqrt(np.abs(ev[:, 0]))
    np.testing.assert_allclose(major, expected, rtol=5e-3)
    assert minor.max() < 0.02 * major.max()
    far = length > 0.5
    angle = np.degrees(np.arctan2(evec[far, 1, 1], evec[far, 0, 1]) - np.arctan2(b[far, 1], b[far, 0]))
    assert np.abs((angle + 90) % 180 - 90).max() < 0.1
    # flux is conserved by the convolution (the kernel has K̂(0) = 1)
    np.testing.assert_allclose(thick.last_spots.sum(axis=(1, 2)), thin.spots(flat()).sum(axis=(1, 2)), rtol=1e-5)


def test_explicit_profile_and_single_scatterer(gaussian_pupil):
    # An explicit two-peak profile: the excess covariance equals the discrete line's own covariance
    # (exact geometry, no expansion), same 0.5 % budget as above.
    col = SodiumColumn(H, heights_m=[86e3, 89e3, 93e3], weights=[0.2, 0.5, 0.3], launch_m=(0.0, -2.0))
    thin, thick = sensor(gaussian_pupil), sensor(gaussian_pupil, elongation=col)
    excess = second_moments(thick.spots(flat())) - second_moments(thin.spots(flat()))
    _, cov = line_image_moments(thick.line_offsets_rad, thick.line_weights)
    scale = np.abs(cov).max()
    np.testing.assert_allclose(excess, cov, atol=5e-3 * scale)
    # a single scatterer at h: a pure shift of every spot by (r_L − r_s)(1/h − 1/H), its sign
    # included (a lower scatterer appears towards the launch point). CoG of a Gaussian spot in a
    # field of one period: exact to the spot's wing light at the edges (≪ 1 %); 1 % tolerance.
    one = sensor(gaussian_pupil, elongation=SodiumColumn(H, heights_m=[87e3], launch_m=(1.0, 0.0)))
    shift = (cog(one.spots(flat())) - cog(thin.spots(flat()))) * PIX
    expect = (np.array([1.0, 0.0]) - one.subap_centres_m) * (1 / 87e3 - 1 / H)
    np.testing.assert_allclose(shift, expect, atol=0.01 * np.abs(expect).max())


def test_reference_absorbs_elongation_and_tilt_is_measured(gaussian_pupil):
    # The reference is calibrated on the elongated spots: a flat wavefront gives zero slopes, and a
    # tilt of 0.1 Λ is measured along and across the elongation (Gaussian spots, field = one
    # period: CoG gain 1 within the wing light at the edges, ≤ 2 % with the line at 3σ).
    col = SodiumColumn(H, 5e3)
    sh = sensor(gaussian_pupil, elongation=col)
    assert np.abs(sh.measure(flat())).max() < 1e-4 * PIX
    x = (np.arange(N_PUP) - (N_PUP - 1) / 2) * DX
    a = 0.1 * PERIOD
    opd = np.broadcast_to(a * x[None, :], (N_PUP, N_PUP)).astype(np.float32)
    sl = sh.measure(opd)
    np.testing.assert_allclose(sl[: sh.n_valid], a, rtol=0.02)
    assert np.abs(sl[sh.n_valid :]).max() < 0.02 * a
    # deterministic: a second sensor built the same way gives the same bits (fixed FFTW plans)
    again = sensor(gaussian_pupil, elongation=SodiumColumn(H, 5e3))
    assert np.array_equal(again.measure(opd), sl) and np.array_equal(again.last_spots, sh.last_spots)


def test_thin_layer_and_defaults_change_nothing():
    # defaults: no sodium column, no tip-tilt removal; a thin layer is skipped; the calibration key of
    # default parameters is the key they had before the LGS parameters existed (cached matrices hold)
    pupil = make_pupil(128, 8.0)
    a = ShackHartmann(pupil, 8.0 / 128, 16, 600e-9, 0.25 * ARCSEC, 8)
    b = ShackHartmann(pupil, 8.0 / 128, 16, 600e-9, 0.25 * ARCSEC, 8, elongation=SodiumColumn(H, 0.0))
    rng = np.random.default_rng(3)
    opd = (rng.standard_normal((128, 128)) * 3e-8).astype(np.float32)
    assert not b.elongated
    assert np.array_equal(a.measure(opd), b.measure(opd)) and np.array_equal(a.last_spots, b.last_spots)
    p = shs.ShackHartmannParams(telescope_diameter_m=8.0, pupil_pixels=128)
    assert p.sodium_column() is None
    old = {k: v for k, v in to_plain(p).items() if k not in shs.NOISE_ONLY and k not in shs.LGS_DEFAULTS}
    assert shs.slopes_meta(p, "o").calibration_key == content_key(["o", old])
    assert shs.slopes_meta(
        dataclasses.replace(p, lgs_altitude_m=H, sodium_thickness_m=1e4), "o"
    ).calibration_key != content_key(["o", old])


def test_bad_lgs_parameters_name_the_key():
    p = shs.ShackHartmannParams(
        telescope_diameter_m=8.0,
        pupil_pixels=160,
        n_subaps=10,
        pixels_per_subap=16,
        wavelength_m=LAM,
        pixel_scale_arcsec=PIX / ARCSEC,
        valid_threshold=0.5,
    )
    with pytest.raises(ParamError) as e:
        dataclasses.replace(p, sodium_thickness_m=1e4).validate()
    assert e.value.key == "lgs_altitude_m"
    with pytest.raises(ParamError) as e:
        dataclasses.replace(p, lgs_altitude_m=H, sodium_heights_m=[85e3, 95e3], sodium_weights=[1.0]).validate()
    assert e.value.key == "sodium_weights"
    with pytest.raises(ParamError) as e:
        dataclasses.replace(p, lgs_altitude_m=H, sodium_heights_m=[85e3, -1.0]).validate()
    assert e.value.key == "sodium_heights_m"
    # a 20 km thick layer seen from a side launch spans more than the 2.43″ spot period: refused
    # before any process starts, naming phase_oversampling and the value that would do
    side = dataclasses.replace(p, lgs_altitude_m=H, sodium_thickness_m=2e4, launch_position_m=[4.0, 0.0])
    with pytest.raises(ParamError) as e:
        shs.check_elongation(side, side.sodium_column())
    assert e.value.key == "phase_oversampling" and "expected phase_oversampling ≥" in str(e.value)
    thinner = dataclasses.replace(side, sodium_thickness_m=2e3)
    shs.check_elongation(thinner, thinner.sodium_column())  # a 2 km layer fits


def test_sodium_profile_sampling():
    h, w = sodium_profile(H, 1e4, max_angle_step_rad=LAM / 3.2, max_baseline_m=8.0)
    assert h.size % 2 == 1 and h[h.size // 2] == pytest.approx(H) and w.sum() == pytest.approx(1.0)
    sig = 1e4 / (2 * np.sqrt(2 * np.log(2)))
    # variance of the ±4σ-truncated sampled Gaussian: 1 − 8φ(4)/(2Φ(4) − 1) = 0.99893 of σ²
    assert np.sqrt(w @ (h - H) ** 2) / sig == pytest.approx(np.sqrt(0.99893), rel=1e-3)
    # angular step of the longest line ≤ the requested one
    assert 8.0 * np.diff(h).max() / H**2 <= LAM / 3.2 * (1 + 1e-12)
    hh, ww = sodium_profile(H, heights_m=[80e3, 100e3], weights=[1, 3])
    np.testing.assert_allclose(ww, [0.25, 0.75])


# --- LGS photometry and noise ------------------------------------------------------------------
def test_return_flux_photometry():
    # N = F·τ·t·d²: 5e6 ph/s/m² · 0.4 · 2 ms · 0.8² m² = 2560 photons per sub-aperture and frame
    p = shs.ShackHartmannParams(
        telescope_diameter_m=8.0, pupil_pixels=160, n_subaps=10, return_flux_ph_s_m2=5e6, throughput=0.4
    )
    assert p.star_flux(2e-3) == pytest.approx(2560.0)
    assert dataclasses.replace(p, return_flux_ph_s_m2=0.0).star_flux(2e-3) != pytest.approx(2560.0)
    assert "return_flux_ph_s_m2" in shs.NOISE_ONLY


def test_elongated_spot_photon_noise_matches_centroid_theory(gaussian_pupil):
    # Photon-noise CoG variance per axis: σ²_c = Σ_k λ_k (x_k − x̄)²/N²  = σ²_spot/N_ph (Rousset; the
    # delta method on Σxn/Σn, exact to O(1/N)), with σ_spot the rms width of the pixel image along that
    # axis: along an elongated spot σ²_spot = σ²_0 + σ²_line, so the noise grows with the elongation.
    # N_ph = 2000, read noise 0.5 e⁻ (adds σ_r² Σ(x − x̄)²/N², included), K = 120 frames × 100
    # sub-apertures = 12 000 samples per axis, each normalised by its own theory: the pooled ratio has a
    # relative std √(2/12 000) = 1.3 %; 6 % is > 4.5σ (plus ≤ 1 % delta-method bias at N_ph = 2000).
    col = SodiumColumn(H, 3e3, launch_m=(4.5, 0.0))
    sh = sensor(gaussian_pupil, elongation=col)
    sh.flux = 2000.0 / sh.flux_fraction.mean()  # photons of a full (unapodised) sub-aperture
    B, K, sr = sh.n_valid, 120, 0.5
    clean = sh.measure(flat()).copy()
    lam = sh.last_spots.astype(np.float64)
    c = np.arange(P) - (P - 1) / 2
    y, x = np.meshgrid(c, c, indexing="ij")
    N = lam.sum(axis=(1, 2))
    theory = []
    for coord in (x, y):
        m = (lam * coord).sum(axis=(1, 2)) / N
        theory.append((((lam + sr**2) * (coord[None] - m[:, None, None]) ** 2).sum(axis=(1, 2))) / N**2)
    det = Detector(read_noise_e=sr)
    rng = np.random.default_rng(16)
    err = np.array([sh.measure(flat(), det, rng).copy() for _ in range(K)]) - clean
    err /= PIX
    for e, v in ((err[:, :B], theory[0]), (err[:, B:], theory[1])):
        assert np.mean(e**2 / v[None, :]) == pytest.approx(1.0, abs=0.06)
    # and the width in that formula is the geometric one: the photon term Σλ(x − x̄)²/N² times N_ph
    # is σ²_0 + σ²_line (the thin spot's second moment plus the line's, as in the elongation tests:
    # 0.5 %), so along the launch baseline the noise grows by (σ²_0 + σ²_line)/σ²_0, > 1.5 for the
    # far sub-apertures of the row through the launch point, and the measured noise there follows:
    # 16 sub-apertures × 120 frames pooled, relative std √(2/1920) = 3.2 %, 15 % tolerance
    photon_x = (lam * (x[None] - ((lam * x).sum(axis=(1, 2)) / N)[:, None, None]) ** 2).sum(axis=(1, 2)) / N**2
    thin = sensor(gaussian_pupil)
    s0 = second_moments(thin.spots(flat()))[:, 0, 0]
    _, cov = line_image_moments(sh.line_offsets_rad, sh.line_weights)
    np.testing.assert_allclose(photon_x * N * PIX**2, s0 + cov[:, 0, 0], rtol=5e-3)
    far = (np.abs(sh.subap_centres_m[:, 1]) < 1.0) & (np.abs(sh.subap_centres_m[:, 0] - 4.5) > 4.0)
    assert far.sum() >= 8 and ((s0 + cov[:, 0, 0]) / s0)[far].min() > 1.5
    assert np.mean(err[:, :B][:, far] ** 2 / theory[0][None, far]) == pytest.approx(1.0, abs=0.15)


# --- tip-tilt indetermination ------------------------------------------------------------------
def test_remove_tip_tilt_leaves_zero_mean_slopes():
    pupil = make_pupil(128, 8.0, 0.14)
    kw = dict(
        pupil=pupil,
        pupil_pixel_scale_m=8.0 / 128,
        n_subaps=16,
        wavelength_m=600e-9,
        pixel_scale_rad=0.25 * ARCSEC,
        pixels_per_subap=8,
    )
    full, lgs = ShackHartmann(**kw), ShackHartmann(**kw, remove_tip_tilt=True)
    rng = np.random.default_rng(5)
    x = (np.arange(128) - 63.5) * 8.0 / 128
    for _ in range(3):
        opd = (rng.standard_normal((128, 128)) * 2e-8 + 0.2e-6 * x[None, :] - 0.1e-6 * x[:, None]).astype(np.float32)
        s_full, s_lgs = full.measure(opd).copy(), lgs.measure(opd).copy()
        B = lgs.n_valid
        for sl in (s_lgs[:B], s_lgs[B:]):
            assert abs(sl.astype(np.float64).mean()) < 1e-6 * np.abs(sl).max()  # float32 rounding
        # exactly the full slopes less their means
        np.testing.assert_allclose(s_lgs[:B], s_full[:B] - s_full[:B].mean(), atol=1e-6 * np.abs(s_full).max())
        np.testing.assert_allclose(s_lgs[B:], s_full[B:] - s_full[B:].mean(), atol=1e-6 * np.abs(s_full).max())
    # a flat wavefront still gives zero (the reference keeps its own tip-tilt)
    assert np.abs(lgs.measure(np.zeros((128, 128), np.float32))).max() < 1e-12


# --- tip-tilt-removed residual -----------------------------------------------------------------
def test_tip_tilt_removed_residual():
    # TipTilt against a direct least-squares plane fit; TT-removed ≤ piston-removed; equal (to float
    # rounding, 1e-6 relative of the float32 OPD) when the input has no tip-tilt
    pupil = make_pupil(128, 8.0, 0.14)
    tt = TipTilt(pupil)
    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[0:128, 0:128]
    m = pupil > 0
    A = np.c_[np.ones(m.sum()), xx[m], yy[m]]
    for tilt in (0.0, 3e-9, 3e-10):
        opd = (rng.standard_normal((128, 128)) * 1e-7 + tilt * (xx - 2 * yy)).astype(np.float32)
        coef, *_ = np.linalg.lstsq(A, opd[m].astype(np.float64), rcond=None)
        direct = np.var(opd[m] - A @ coef)
        piston = residual_phase_variance(opd, pupil, 2 * np.pi)  # λ = 2π m: rad² = m²
        removed = piston - tt.variance(opd)
        assert removed == pytest.approx(direct, rel=1e-9)
        assert removed <= piston
    plane_free = opd.copy()
    plane_free[m] = (opd[m] - A @ coef).astype(np.float32)
    assert tt.variance(plane_free) < 1e-6 * residual_phase_variance(plane_free, pupil, 2 * np.pi)


# --- the loop: tip-tilt from an NGS sensor -----------------------------------------------------
def test_ngs_tip_tilt_sensor_replaces_the_lgs_tip_tilt(tmp_path):
    # One ground layer (no cone effect), an elongated LGS 10 × 10 (80 valid) with its tip-tilt removed and a 2 × 2
    # NGS on axis, least squares over both onto 20 Zernike modes. Same seed, same atmosphere in each
    # run, so the comparisons are systematic, not statistical (measured: NGS tip-tilt 377 nm against
    # ideal LGS 376 nm; without any tip-tilt sensor 575 nm, tip-tilt-removed 374 nm in all three).
    from aosim.runtime.launcher import launch
    from astropy.io import fits
    from tests.helpers import MANIFESTS

    def run(tag, *sets):
        res = launch(
            MANIFESTS / "lgs-ngs-tt.toml",
            tmp_path / tag,
            single_process=True,
            progress=False,
            overrides=[f"recon.cache_dir={tmp_path / 'cache'}", "run.iterations=150", *sets],
        )
        assert res.status == "completed", res.error
        return res.summary

    ngs = run("ngs")
    ideal = run("ideal", "lgs.remove_tip_tilt=false")
    blind = run("blind", "ngs.remove_tip_tilt=true")
    assert ngs["recon"]["recon"]["n_slopes"] == 2 * 80 + 2 * 4
    j = {k: s["science"]["j"] for k, s in (("ngs", ngs), ("ideal", ideal), ("blind", blind))}
    for r in j.values():
        assert r["residual_tt_removed_rms_nm"] <= r["residual_rms_nm"]
    # the NGS sensor gives the tip-tilt the LGS cannot: as good as an LGS that measured it
    assert j["ngs"]["residual_rms_nm"] == pytest.approx(j["ideal"]["residual_rms_nm"], rel=0.1)
    # with no sensor seeing tip-tilt, the TSVD drops the two unseen modes; tip-tilt stays uncorrected
    # while the higher orders are corrected as well as before
    assert blind["recon"]["recon"]["modes_kept"] == 18 and ngs["recon"]["recon"]["modes_kept"] == 20
    assert j["blind"]["residual_rms_nm"] > 1.3 * j["ngs"]["residual_rms_nm"]
    assert j["blind"]["residual_tt_removed_rms_nm"] == pytest.approx(j["ngs"]["residual_tt_removed_rms_nm"], rel=0.05)
    with fits.open(tmp_path / "ngs" / "science_j.fits") as f:
        assert f[0].header["RESRMS"] == pytest.approx(j["ngs"]["residual_rms_nm"])
        assert f[0].header["RESTTRMS"] == pytest.approx(j["ngs"]["residual_tt_removed_rms_nm"])


def test_a_glao_run_with_the_compiled_kernels_is_the_numpy_run_bit_for_bit(tmp_path, monkeypatch):
    # a long run reads its layers and forms its PSFs and spots with the compiled loops, a short one with
    # the NumPy passes (aosim.optics.propagation.compiled_for): the same run both ways must give the same
    # bits end to end — LGS cone paths and spots, the science camera's ten targets in one batch, the long
    # exposure from its first frame on, the residuals, and the calibration that made the interaction matrix
    import aosim
    from aosim.optics import propagation

    sets = {"shared.pupil_pixels": 50, "science.exposure_start": 3, "science.shape_metrics": False}
    before = propagation.kernels_compiled()
    results = {}
    try:
        for compiled in ("0", "1"):
            monkeypatch.setenv("AOSIM_COMPILED_KERNELS", compiled)
            run_sets = {**sets, "recon.cache_dir": str(tmp_path / f"cache{compiled}")}
            results[compiled] = aosim.simulate("glao-8m", iterations=12, set=run_sets, out_dir=tmp_path / compiled)
    finally:
        propagation.use_compiled_kernels(before)
    numpy_run, compiled_run = results["0"], results["1"]
    assert set(numpy_run.psf) == set(compiled_run.psf) and len(numpy_run.psf) == 10
    for name, psf in numpy_run.psf.items():
        assert psf.any()
        np.testing.assert_array_equal(compiled_run.psf[name].view(np.uint32), psf.view(np.uint32))
        np.testing.assert_array_equal(compiled_run.strehl_series[name], numpy_run.strehl_series[name])
    assert compiled_run.summary["science"] == numpy_run.summary["science"]
