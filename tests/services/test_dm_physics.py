"""Deformable-mirror physics (services.dm.mirrors) against closed forms and Kolmogorov theory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aosim.optics import zernike as zk
from aosim.optics.pupil import make_pupil, pupil_coordinates
from aosim.optics.turbulence import von_karman_structure_function
from aosim.services.atmos.screens import InfinitePhaseScreen
from aosim.services.dm.mirrors import ModalDM, TipTiltMirror, ZonalDM

LAM_R0 = 500e-9  # wavelength of r0 and of the screens' phase (m)
RAD_PER_M = 2 * math.pi / LAM_R0  # OPD (m) → phase (rad) at LAM_R0
D, R0, L0 = 8.0, 0.5, 1e4  # m; D/r0 = 16; L0 ≫ D (see test_zernike: effect < 1e-4)


def _screens(n_px, k, seed0):
    """k independent Kolmogorov-like (L0 = 10⁴ m) phase screens (rad), float64 (k, n_px, n_px),
    one fresh InfinitePhaseScreen per seed (the AR model is cached, so each costs ~n² work)."""
    return np.stack(
        [
            InfinitePhaseScreen(n_px, D / n_px, R0, L0, np.random.default_rng(seed0 + i)).window.astype(np.float64)
            * RAD_PER_M
            for i in range(k)
        ]
    )


# ============================================================================ modal / Zernike
def test_modal_dm_surface_and_projection():
    m, dx = 96, D / 80  # window larger than the pupil: the disc of 80 px sits at the centre
    dm = ModalDM(12, m, dx, D, first_mode=2, stroke_m=1e-6)
    assert dm.n_commands == 12 and list(dm.modes) == list(range(2, 14))
    ref = zk.zernike_on_grid(12, m, dx, D, first=2)
    rng = np.random.default_rng(3)
    a = rng.normal(0, 1e-7, 12)
    s = dm.surface(a)
    assert s.dtype == np.float32 and s.shape == (m, m)
    np.testing.assert_allclose(s, np.tensordot(a, ref, 1), atol=1e-6 * np.abs(s).max())
    assert np.all(s[~dm.mask] == 0)
    np.testing.assert_allclose(dm.project(s), a, rtol=0, atol=1e-5 * np.abs(a).max())
    # a pupil from make_pupil on a window of its own size gives the same pixels
    dm2 = ModalDM(5, 80, D / 80, D)
    np.testing.assert_array_equal(dm2.mask, make_pupil(80, D) > 0)
    # stroke: clipped per coefficient and counted
    out = np.empty((m, m), np.float32)
    a[3] = 5e-6
    a[7] = -2e-6
    dm.surface(a, out=out)
    assert dm.n_saturated == 2 and dm.total_saturations == 2
    a_clip = np.clip(a, -1e-6, 1e-6)
    np.testing.assert_allclose(out, np.tensordot(a_clip, ref, 1), atol=1e-6 * np.abs(out).max())


def _expected_discrete_residual(n_px, J):
    """Exact expectation of the pupil-mean squared residual after the LS fit of Zernikes 1 … J
    on the n_px pupil pixels for Kolmogorov point statistics (in (D/r0)^(5/3) rad²):
    E = tr[(I − P) C]/N with P the LS projector; P removes piston, so C → −D_φ/2 and
    E = tr[(ZᵀZ)⁻¹ Zᵀ D_φ Z]/(2N) (D_φ = 6.88 (r/r0)^(5/3), the structure function matrix)."""
    Z = zk.zernike_basis(max(J), n_px).reshape(max(J), -1).astype(np.float64)
    inside = Z[0] > 0
    Z = Z[:, inside].T
    x, y = (c[inside.reshape(n_px, n_px)] for c in pupil_coordinates(n_px, D / n_px))
    Dm = von_karman_structure_function(np.hypot(x[:, None] - x, y[:, None] - y), R0)
    DZ = Dm @ Z
    out = {}
    for j in J:
        G = Z[:, :j].T @ Z[:, :j]
        out[j] = np.trace(np.linalg.solve(G, Z[:, :j].T @ DZ[:, :j])) / (2 * len(x)) / (D / R0) ** (5 / 3)
    return out


def test_pixel_sampling_bias_of_zernike_fit():
    """The exact expected residual of the sampled LS fit (64 px across D = 8 m, r0 = 0.5 m:
    4 px per r0) versus Noll's continuous Δ_J: +0.28 % (J = 3), +0.27 % (J = 10), +0.17 %
    (J = 54) at 64 px (and +0.15 %, +0.15 %, +0.12 % at 128 px, computed once offline): the
    sampling/rim term is negligible against the 10 % Monte-Carlo tolerance below."""
    e = _expected_discrete_residual(64, (3, 10, 54))
    for j, v in e.items():
        assert v / zk.noll_residual(j) == pytest.approx(1.0, abs=5e-3), j


def test_modal_fit_leaves_noll_residual():
    """Removing the first J Zernikes (LS fit over the pupil by ModalDM.project) from K
    independent L0 = 10⁴ m screens leaves Noll's Δ_J (D/r0)^(5/3) within 10 %, J = 3, 10, 54.

    Sample size: per-realisation relative std of the residual is ≈ 0.46 (J = 3, a few low
    orders dominate), 0.25 (J = 10), 0.12 (J = 54) (measured), so with K = 400 the std of the
    mean is ≈ 2.3 %, 1.3 %, 0.6 %: the 10 % band is ≥ 4 σ for J = 3, and the test also checks
    from the sample itself that 10 % ≥ 3 σ_mean. Measured ratios (seeds 1000…1399): 0.988,
    1.002, 1.013 (the +0.2 % sampling bias of the test above is included in the expectation)."""
    n, K = 64, 400
    pup = make_pupil(n, D)
    inside = pup > 0
    dms = {J: ModalDM(J, n, D / n, D) for J in (3, 10, 54)}
    res = {J: np.empty(K) for J in dms}
    fit = np.empty((n, n), np.float32)
    for i, ph in enumerate(_screens(n, K, 1000)):
        for J, dm in dms.items():
            a = dm.project(ph, pup)  # rad rms here (the fit is linear: units pass through)
            dm.surface(a, out=fit)
            r = (ph - fit)[inside]
            res[J][i] = np.mean(r * r) / (D / R0) ** (5 / 3)
    for J, v in res.items():
        ratio = v.mean() / zk.noll_residual(J)
        sigma = v.std(ddof=1) / math.sqrt(K) / zk.noll_residual(J)
        print(f"J = {J:2d}: <residual>/Δ_J = {ratio:.4f} ± {sigma:.4f}")
        assert 3 * sigma < 0.10, (J, sigma)
        assert ratio == pytest.approx(1.0, abs=0.10), (J, ratio)


# ============================================================================ zonal
def _pixel_aligned_dm(**kw):
    """9 × 9 actuators, pitch 0.4 m = 4 px of 0.1 m on a 41-px window: every actuator sits on a
    pixel centre, actuator (a, b) at pixel (row, col) = (4a + 4, 4b + 4)."""
    return ZonalDM(9, 0.4, kw.pop("coupling", 0.15), grid_px=41, pixel_scale_m=0.1, **kw)


def test_zonal_geometry_and_influence():
    dm = _pixel_aligned_dm()
    assert dm.n_commands == 81 and dm.method == "dense"
    np.testing.assert_allclose(dm.actuator_pixels[0], [4.0, 4.0])
    np.testing.assert_allclose(dm.actuator_positions_m[1], [-1.2, -1.6])  # (x, y) of (a=0, b=1)
    i = 4 * 9 + 4  # central actuator (4, 4) at pixel (20, 20)
    poke = np.zeros(dm.n_commands)
    poke[i] = 1e-6
    s = dm.surface(poke) / 1e-6
    assert s[20, 20] == pytest.approx(1.0, rel=1e-6)
    for r, c in ((20, 24), (20, 16), (24, 20), (16, 20)):
        assert s[r, c] == pytest.approx(0.15, rel=1e-5)
    assert s[24, 24] == pytest.approx(0.15**2, rel=1e-5)
    assert s[20, 28] == pytest.approx(0.15**4, rel=1e-4)
    # Gaussian shape along a row: exp(ln(0.15) (r/d)²)
    u = (np.arange(41) - 20) * 0.1
    np.testing.assert_allclose(s[20], np.exp(math.log(0.15) * (u / 0.4) ** 2), rtol=2e-5, atol=1e-7)
    np.testing.assert_allclose(s, dm.influence_function(i), rtol=2e-5, atol=1e-7)


def test_zonal_commands_at_actuators_and_crosstalk():
    """surface at the actuator pixels = K·c with K_ik = coupling^((Δa² + Δb²)) (explicit sum)."""
    dm = _pixel_aligned_dm(coupling=0.2)
    rng = np.random.default_rng(7)
    c = rng.normal(0, 1e-7, dm.n_commands)
    s = dm.surface(c)
    rows, cols = (4 * dm.actuator_indices + 4).T
    at = s[rows, cols].astype(np.float64)
    da = dm.actuator_indices[:, None, 0] - dm.actuator_indices[None, :, 0]
    db = dm.actuator_indices[:, None, 1] - dm.actuator_indices[None, :, 1]
    Kx = 0.2 ** (da**2 + db**2).astype(np.float64)
    np.testing.assert_allclose(at, Kx @ c, rtol=0, atol=1e-6 * np.abs(c).max())
    # the difference from the commands is the crosstalk, ≈ 4·coupling·rms for random commands
    assert np.std(at - c) == pytest.approx(np.std((Kx - np.eye(len(c))) @ c), rel=1e-4)


def test_separable_matches_explicit_and_sparse():
    """Dense and banded separable surfaces equal the explicit float64 sum of 2-D Gaussians to
    float32 precision: |Δ| ≤ 1e-6 · max|S| (≈ 8 float32 ulps; measured 1.6e-7)."""
    rng = np.random.default_rng(11)
    for n_act, m, px in ((17, 136, 8 / 128), (41, 330, 8 / 310)):
        dense = ZonalDM(n_act, 8.0 / (n_act - 1), grid_px=m, pixel_scale_m=px, pupil_diameter_m=8.0, method="dense")
        banded = ZonalDM(n_act, 8.0 / (n_act - 1), grid_px=m, pixel_scale_m=px, pupil_diameter_m=8.0, method="banded")
        c = rng.normal(0, 1e-7, dense.n_commands)
        ref = dense.surface_explicit(c)
        tol = 1e-6 * np.abs(ref).max()
        np.testing.assert_allclose(dense.surface(c), ref, rtol=0, atol=tol)
        np.testing.assert_allclose(banded.surface(c), ref, rtol=0, atol=tol)
        if n_act == 17:
            H = dense.influence_matrix()
            np.testing.assert_allclose((H @ c).reshape(m, m), ref, rtol=0, atol=tol)


def test_active_actuator_selection():
    n_sub = 16
    dm = ZonalDM(n_sub + 1, D / n_sub, grid_px=128, pixel_scale_m=D / 128, pupil_diameter_m=D)
    # corners of the 16 × 16 cells overlapping the disc: all 289 but 8 per corner region
    assert dm.n_commands == 257 and not dm.active[0, 0] and dm.active[8, 0]
    # valid sub-apertures → their corners
    valid = np.zeros((n_sub, n_sub), bool)
    valid[5, 7] = True
    dm2 = ZonalDM(n_sub + 1, D / n_sub, grid_px=128, pixel_scale_m=D / 128, valid_subapertures=valid)
    assert dm2.n_commands == 4 and dm2.active[5:7, 7:9].all()
    g = dm.command_grid(np.arange(dm.n_commands, dtype=float))
    assert g[0, 0] == 0 and np.array_equal(dm.commands_from_grid(g), np.arange(dm.n_commands))


def test_zonal_fits_defocus():
    """LS fit of 100 nm rms defocus with 17 × 17 actuators (Fried, 16 sub-apertures across):
    residual rms / input rms = 1.48 % (coupling 0.15), mostly at the rim; bound 2 %."""
    n = 128
    pup = make_pupil(n, D)
    inside = pup > 0
    dm = ZonalDM(17, D / 16, 0.15, grid_px=n, pixel_scale_m=D / n, pupil_diameter_m=D)
    z4 = zk.zernike_basis(4, n)[3] * 100e-9
    s = dm.surface(dm.fit(z4, pup))
    r = (z4 - s)[inside]
    r -= r.mean()
    rel = np.sqrt(np.mean(r * r)) / 100e-9
    print(f"defocus fitting residual: {rel:.4f} of the input rms")
    assert rel < 0.02


@pytest.mark.parametrize("coupling, a_f_measured", [(0.15, 0.249), (0.30, 0.223)])
def test_zonal_fitting_error_kolmogorov(coupling, a_f_measured):
    """Kolmogorov fitting error of a pitch-d zonal DM (LS projection on the influence functions
    over the pupil, piston removed): σ² = a_F (d/r0)^(5/3) with a_F in the classic 0.2–0.35.

    D = 8 m, 16 × 16 Fried (d = 0.5 m, 257 actuators), r0 = 0.5 m (d/r0 = 1), 128 px (8 px per
    pitch: 4 px per pitch changes a_F by < 2 %). Per-realisation relative std ≈ 6 %, K = 30 →
    σ_mean ≈ 1.1 %. Measured a_F = 0.249 ± 0.003 (coupling 0.15), 0.223 ± 0.002 (0.30);
    the rule "active ⇔ r ≤ D/2 + d/2" would lose rim actuators and give 0.42 / 0.32.
    The screens' pupil mean is removed before fitting (the L0 = 10⁴ m piston is ~10³ rad and
    the Gaussian mirror makes piston only to ~1 %)."""
    n, K = 128, 30
    d = D / 16
    pup = make_pupil(n, D)
    inside = pup > 0
    dm = ZonalDM(17, d, coupling, grid_px=n, pixel_scale_m=D / n, pupil_diameter_m=D)
    R = dm.fitting_matrix(pup)
    H = dm.influence_matrix(np.float64)[np.flatnonzero(inside.ravel())]
    res = np.empty(K)
    for i, ph in enumerate(_screens(n, K, 5000)):
        p = ph[inside]
        p -= p.mean()
        r = p - H @ (R @ p)
        r -= r.mean()
        res[i] = np.mean(r * r) / (d / R0) ** (5 / 3)
    a_f, sig = res.mean(), res.std(ddof=1) / math.sqrt(K)
    print(f"coupling {coupling}: a_F = {a_f:.4f} ± {sig:.4f}")
    assert 0.20 <= a_f <= 0.35
    assert a_f == pytest.approx(a_f_measured, abs=4 * sig + 1e-3)  # same seeds: regression guard
    # the mirror surface itself gives the same residual as the sparse product
    c = dm.fit(ph - ph[inside].mean(), pup)
    np.testing.assert_allclose(dm.surface(c)[inside], H @ c, rtol=0, atol=1e-5 * np.abs(H @ c).max())


def test_zonal_stroke_clipping():
    dm = _pixel_aligned_dm(stroke_m=1e-6)
    c = np.zeros(dm.n_commands)
    c[[3, 10, 40]] = [2e-6, -3e-6, 0.5e-6]
    keep = c.copy()
    s = dm.surface(c)
    assert dm.n_saturated == 2 and dm.total_saturations == 2
    np.testing.assert_array_equal(np.flatnonzero(dm.saturated), [3, 10])
    np.testing.assert_array_equal(c, keep)  # caller's array untouched
    np.testing.assert_allclose(s, dm.surface_explicit(np.clip(c, -1e-6, 1e-6)), atol=1e-12)
    dm.surface(c * 0.1)
    assert dm.n_saturated == 0 and dm.total_saturations == 2
    dm.reset_saturations()
    assert dm.total_saturations == 0
    with pytest.raises(ValueError):
        dm.surface(np.zeros(dm.n_commands + 1))


# ============================================================================ tip-tilt
def test_tip_tilt_mirror_exact_tilt():
    m, dx = 100, 0.08
    tt = TipTiltMirror(m, dx, 8.0, stroke_rad=5e-6)
    assert tt.n_commands == 2
    theta = np.array([1.3e-6, -0.7e-6])
    s = tt.surface(theta)
    x, y = pupil_coordinates(m, dx)  # same centre (M−1)/2 as the layer windows
    np.testing.assert_allclose(s, theta[0] * x + theta[1] * y, rtol=0, atol=1e-7 * np.abs(s).max())
    # tilt angle between two pixels: ΔOPD / Δx = θ
    assert (float(s[10, 60]) - float(s[10, 20])) / (40 * dx) == pytest.approx(theta[0], rel=1e-5)
    pup = make_pupil(m, m * dx)
    np.testing.assert_allclose(tt.project(s, pup), theta, rtol=1e-5)
    # Zernike equivalence: a_2 = θx D/4 (Z_2 = 4x/D), checked with the modal mirror's LS fit
    D_p = m * dx
    tt2 = TipTiltMirror(m, dx, D_p)
    a = ModalDM(3, m, dx, D_p).project(tt2.surface(theta), pup)
    np.testing.assert_allclose(a[1:], tt2.zernike_from_angles(theta), rtol=2e-3)  # pixelated disc
    np.testing.assert_allclose(tt2.angles_from_zernike(*tt2.zernike_from_angles(theta)), theta)
    # stroke
    tt.surface([1e-5, -1e-6])
    assert tt.n_saturated == 1
    np.testing.assert_allclose(tt.surface([1e-5, 0.0]), 5e-6 * x, atol=1e-12)
