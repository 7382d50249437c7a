"""Physics checks of the reconstructor and controller maths (services/recon, no bus, no I/O).

Fried geometry, SOR, sparse least squares, TSVD/Tikhonov control matrices and the integrator.
Fixed seeds everywhere; each tolerance says where it comes from. Timings are printed (run with -s),
never asserted.
"""

from __future__ import annotations

import resource
import time

import numpy as np
import pytest

from aosim.services.recon.controller import Integrator
from aosim.services.recon.geometry import (
    active_corner_index,
    active_corner_mask,
    circular_valid_mask,
    corners_to_grid,
    fried_gradient_operator,
    fried_slopes,
    grid_to_corners,
    null_space_basis,
    null_space_labels,
    remove_null_space,
    waffle_mode,
)
from aosim.services.recon.matrices import (
    control_matrix_tikhonov,
    control_matrix_tsvd,
    interaction_matrix_report,
    svd_interaction_matrix,
)
from aosim.services.recon.sor import SORReconstructor, default_omega
from aosim.services.recon.sparse_ls import SparseLSReconstructor, penalty_operator


# ----------------------------------------------------------------------------- helpers
def _corner_xy(valid, d):
    """x, y (m) of every corner of the (n+1) × (n+1) grid; corner (a, b) at x = b·d, y = a·d."""
    ny, nx = valid.shape
    y, x = np.mgrid[0 : ny + 1, 0 : nx + 1].astype(float) * d
    return x, y


def _von_karman_corners(valid, d, seed, r0=0.15, L0=25.0, wavelength=0.5e-6):
    """A von Kármán-like OPD screen (m) sampled at the active corners, null space (piston, waffle) removed.

    FFT screen on a 4× larger periodic grid of pixel d (so the window is not periodic), standard
    0.023 r0^(-5/3) (f² + 1/L0²)^(-11/6) phase PSD at ``wavelength``; OPD = phase·λ/2π.
    """
    rng = np.random.default_rng(seed)
    n = valid.shape[0] + 1
    N = 4 * n
    f = np.fft.fftfreq(N, d)
    f2 = f[:, None] ** 2 + f[None, :] ** 2
    psd = 0.023 * r0 ** (-5 / 3) * (f2 + 1 / L0**2) ** (-11 / 6)
    psd[0, 0] = 0.0
    c = (rng.standard_normal((N, N)) + 1j * rng.standard_normal((N, N))) * np.sqrt(psd) / (N * d)
    screen = np.fft.ifft2(c).real * N * N * wavelength / (2 * np.pi)
    phi = grid_to_corners(screen[:n, :n], valid)
    labels, n_null = null_space_labels(valid)
    return remove_null_space(phi, labels, n_null)


def _rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


# ----------------------------------------------------------------------------- 1. geometry
def test_fried_operator_exact_on_planes_and_quadratics_and_sees_no_waffle():
    d = 0.3
    valid = circular_valid_mask(16, obscuration=0.2)
    G = fried_gradient_operator(valid, d)
    nv = int(valid.sum())
    n_act = int(active_corner_mask(valid).sum())
    assert G.shape == (2 * nv, n_act) and G.nnz == 8 * nv
    x, y = _corner_xy(valid, d)
    ii, jj = np.nonzero(valid)
    xc, yc = (jj + 0.5) * d, (ii + 0.5) * d  # sub-aperture centres, row-major
    # Plane: slopes are its gradient. Quadratic: the mean gradient over a square cell is the
    # gradient at the centre, which Fried's bilinear model reproduces exactly. Tolerance: rounding.
    a0, ax, ay, qxx, qxy, qyy = 1e-6, 2e-7, -3e-7, 4e-8, -5e-8, 6e-8
    plane = a0 + ax * x + ay * y
    quad = plane + qxx * x**2 + qxy * x * y + qyy * y**2
    for grid, sx, sy in [
        (plane, np.full(nv, ax), np.full(nv, ay)),
        (quad, ax + 2 * qxx * xc + qxy * yc, ay + 2 * qyy * yc + qxy * xc),
    ]:
        expect = np.concatenate([sx, sy])
        got = G @ grid_to_corners(grid, valid)
        np.testing.assert_allclose(got, expect, rtol=0, atol=1e-12 * np.abs(expect).max())
        np.testing.assert_allclose(fried_slopes(grid, valid, d), got, rtol=0, atol=1e-13 * np.abs(expect).max())
    # Waffle (−1)^(a+b) is unseen: G·w = 0 exactly (integer ±1 arithmetic), and the null space is
    # exactly {piston, waffle} for this connected annulus: rank(G) = n_act − 2.
    w = waffle_mode(valid)
    assert np.abs(G @ w).max() == 0.0
    labels, n_null = null_space_labels(valid)
    assert n_null == 2
    Z = null_space_basis(valid)
    assert np.abs(G @ Z).max() < 1e-15
    sv = np.linalg.svd(G.toarray(), compute_uv=False)
    assert int(np.sum(sv > 1e-10 * sv[0])) == n_act - 2
    # Waffle lies in span{piston, waffle}: projecting the null space out removes it entirely.
    assert np.abs(remove_null_space(w, labels, n_null)).max() < 1e-15
    # Corner vector ↔ grid round trip (inactive corners get the fill value).
    g = corners_to_grid(w, valid, fill=np.nan)
    assert np.array_equal(grid_to_corners(g, valid), w) and np.isnan(g[~active_corner_mask(valid)]).all()
    assert np.array_equal(fried_slopes(g, valid, d), G @ w)  # NaN at inactive corners is never used


def test_null_space_islands_of_a_ragged_pupil():
    # Two cells touching at one corner: 7 corners, 4 slopes, 3 unseen modes (one per connected
    # component of the diagonal-edge graph), which the generic component labelling finds.
    valid = np.array([[True, False], [False, True]])
    G = fried_gradient_operator(valid, 1.0).toarray()
    labels, n_null = null_space_labels(valid)
    assert G.shape == (4, 7) and n_null == 3
    assert np.linalg.matrix_rank(G) == 7 - n_null
    assert np.abs(G @ null_space_basis(valid)).max() == 0.0


# ----------------------------------------------------------------------------- 2. noiseless reconstruction
@pytest.fixture(scope="module")
def small_case():
    n, d = 16, 0.5  # 8 m, 16 × 16, 15 % central obscuration
    valid = circular_valid_mask(n, obscuration=0.15)
    G = fried_gradient_operator(valid, d)
    phi = _von_karman_corners(valid, d, seed=11)
    return dict(valid=valid, d=d, G=G, Gd=G.toarray(), phi=phi, s=G @ phi)


def test_sor_and_sparse_ls_reconstruct_a_smooth_phase_and_match_dense_lstsq(small_case):
    valid, d, G, phi, s = (small_case[k] for k in ("valid", "d", "G", "phi", "s"))
    ref = np.linalg.lstsq(small_case["Gd"], s, rcond=None)[0]  # minimum-norm LS solution
    # Noiseless: s is in range(G) and φ has no null-space part, so the exact LS solution is φ itself.
    assert _rel(ref, phi) < 1e-10
    sor = SORReconstructor(valid, d, tol=1e-10)
    x_sor = sor.reconstruct(s).copy()
    lu = SparseLSReconstructor(valid, d)  # default: splu, no penalty
    x_lu = lu.reconstruct(s).copy()
    cg = SparseLSReconstructor(valid, d, method="cg", tol=1e-10)
    x_cg = cg.reconstruct(s).copy()
    print(
        f"\n16x16: SOR omega={sor.omega:.3f} {sor.last_iterations} sweeps res={sor.last_residual:.1e} "
        f"err={_rel(x_sor, phi):.1e}; splu err={_rel(x_lu, phi):.1e}; CG {cg.last_iterations} it "
        f"err={_rel(x_cg, phi):.1e}"
    )
    # Required accuracy 1e-3; the solvers are run much tighter, so they must also agree with the dense
    # lstsq to ~1e-8 (SOR/CG stop at a 1e-10 residual; conditioning of GᵀG at 16 × 16 is ~1e2).
    for x in (x_sor, x_lu, x_cg):
        assert _rel(x, phi) < 1e-3
    assert _rel(x_lu, ref) < 1e-12  # direct solve: rounding only
    assert _rel(x_sor, ref) < 1e-8
    assert _rel(x_cg, ref) < 1e-8
    # The outputs carry no null-space (piston/waffle) component.
    Z = null_space_basis(valid)
    for x in (x_sor, x_lu, x_cg):
        assert np.abs(Z.T @ x).max() < 1e-12 * np.linalg.norm(x)
    # Regularised variants: a small bias ∝ ε (smooth phase: ∂²φ/∂x∂y and ∇²φ are small); still
    # a good reconstruction. Bound 1e-2 at ε = 1e-3 (measured ≈ 5e-3 / 7e-3 on this screen).
    for pen in ("waffle", "laplacian"):
        r = SparseLSReconstructor(valid, d, penalty=pen, eps=1e-3)
        assert r.n_null == 1  # only piston left unseen
        assert _rel(r.reconstruct(s), phi) < 1e-2
    # Planes are not penalised by either penalty (zero rows on a plane).
    x, y = _corner_xy(valid, d)
    plane = grid_to_corners(3e-7 * x - 2e-7 * y, valid)
    for pen in ("waffle", "laplacian"):
        assert np.abs(penalty_operator(valid, d, pen) @ plane).max() < 1e-20
        assert np.abs(penalty_operator(valid, d, pen) @ waffle_mode(valid)).min() > 0.5 / d


def test_medium_case_defaults_reach_1e3():
    n, d = 40, 0.2
    valid = circular_valid_mask(n, obscuration=0.15)
    G = fried_gradient_operator(valid, d)
    phi = _von_karman_corners(valid, d, seed=12)
    s = G @ phi
    sor = SORReconstructor(valid, d, tol=1e-6)  # default omega = 2/(1 + sin(π/41)) ≈ 1.858
    assert sor.omega == pytest.approx(2 / (1 + np.sin(np.pi / 41)))
    x = sor.reconstruct(s)
    # Relative residual 1e-6 gives ≈1e-6…1e-7 phase error on a turbulent screen (low modes dominate).
    assert _rel(x, phi) < 1e-3
    assert _rel(SparseLSReconstructor(valid, d).reconstruct(s), phi) < 1e-10
    # Warm start: the same slopes again converge at once (0 extra sweeps beyond the first check).
    sor.reconstruct(s)
    assert sor.last_iterations == 0


def test_sor_rhs_is_2d2_GT_s_and_zero_slopes_give_zero(small_case):
    valid, d, G, s = (small_case[k] for k in ("valid", "d", "G", "s"))
    sor = SORReconstructor(valid, d, n_iter=3)
    b = grid_to_corners(sor.rhs(s), valid)
    np.testing.assert_allclose(b, 2 * d * d * (G.T @ s), rtol=0, atol=1e-14 * np.abs(b).max())
    sor.reconstruct(s)
    assert np.all(sor.reconstruct(np.zeros_like(s)) == 0.0)


# ----------------------------------------------------------------------------- 3. noise propagation
def _noise_coefficient(valid):
    """Exact mean per-corner noise variance / (σ² d²) of the min-norm LS: mean diag((GᵀG)⁺)·(1/d²), d = 1."""
    Gp = np.linalg.pinv(fried_gradient_operator(valid, 1.0).toarray())
    return float(np.mean(np.sum(Gp**2, axis=1))), Gp


def test_noise_propagation_sor_sparse_dense_agree_and_grow_like_log():
    n, d, sigma, K = 16, 0.5, 1e-6, 300
    valid = circular_valid_mask(n)
    c16, Gp = _noise_coefficient(valid)
    Gp = Gp * d  # pinv(G/d) = d·pinv(G) for pitch d
    rng = np.random.default_rng(2024)
    noise = sigma * rng.standard_normal((Gp.shape[1], K))
    x_dense = Gp @ noise
    x_lu = SparseLSReconstructor(valid, d).reconstruct(noise)
    sor = SORReconstructor(valid, d, tol=1e-10, warm_start=False)
    x_sor = np.column_stack([sor.reconstruct(noise[:, k]).copy() for k in range(K)])
    # Same realisations through the same linear map: agreement to solver accuracy.
    assert _rel(x_lu, x_dense) < 1e-10
    assert _rel(x_sor, x_dense) < 1e-7
    # Statistics: mean per-corner variance against the exact σ² d² c. The estimator's standard
    # deviation is exact for Gaussian noise: sqrt(2 tr(C²)/K)/tr(C), C = σ² Gp Gpᵀ; allow 4 of them.
    C = sigma**2 * (Gp @ Gp.T)
    expect = float(np.trace(C)) / C.shape[0]
    rel_sd = float(np.sqrt(2 * np.sum(C * C) / K) / np.trace(C))
    assert expect == pytest.approx(c16 * sigma**2 * d**2, rel=1e-12)
    for x in (x_dense, x_lu, x_sor):
        est = float(np.mean(x**2))
        assert abs(est / expect - 1) < 4 * rel_sd, (est / expect, rel_sd)
    # Log-like growth of the coefficient with the number of sub-apertures: c(8) < c(16) < c(32)
    # with increments per doubling far below a power law's (measured 1.459, 1.554, 1.682, then
    # 1.838 (64), 2.019 (128): slope d c / d ln n → 1/π ≈ 0.32, the 2-D lattice Green's function
    # asymptote, approached slowly because the pupil edge carries extra noise).
    c8, _ = _noise_coefficient(circular_valid_mask(8))
    c32, _ = _noise_coefficient(circular_valid_mask(32))
    print(
        f"\nnoise coefficient c = <var>/(sigma^2 d^2): n=8 {c8:.4f}, 16 {c16:.4f}, 32 {c32:.4f}; "
        f"MC/exact at 16: {np.mean(x_sor**2) / expect:.3f} (1 sd {rel_sd:.3f})"
    )
    assert 1.3 < c8 < c16 < c32 < 1.9
    inc1, inc2 = (c16 - c8) / np.log(2), (c32 - c16) / np.log(2)
    assert 0.05 < inc1 < inc2 < 1 / np.pi + 0.05
    # A waffle penalty damps the weakly seen near-waffle modes: less noise.
    R = SparseLSReconstructor(valid, d, penalty="waffle", eps=1e-2).reconstruct(noise)
    assert np.mean(R**2) < 0.95 * np.mean(x_dense**2)


# ----------------------------------------------------------------------------- 4a. control matrices
@pytest.fixture(scope="module")
def synthetic_D():
    """D = G·C: Fried slopes of a zonal DM whose influence functions couple 15 % to the 4 neighbours."""
    n, d = 10, 0.8
    valid = circular_valid_mask(n)
    G = fried_gradient_operator(valid, d).toarray()
    ai = np.pad(active_corner_index(valid), 1, constant_values=-1)
    n_act = int(active_corner_mask(valid).sum())
    C = np.eye(n_act)
    c = ai[1:-1, 1:-1]
    for nb in (ai[:-2, 1:-1], ai[2:, 1:-1], ai[1:-1, :-2], ai[1:-1, 2:]):
        ok = (c >= 0) & (nb >= 0)
        C[c[ok], nb[ok]] = 0.15
    return G @ C, n_act


def test_tsvd_inverts_on_kept_subspace_and_truncates_as_specified(synthetic_D):
    D, n_act = synthetic_D
    svd = svd_interaction_matrix(D)
    rep = interaction_matrix_report(D, svd=svd)
    sv = rep["singular_values"]
    # C is invertible (eigenvalues in 1 ± 0.6), so D has G's two-dimensional null space (C⁻¹ of piston and waffle).
    assert rep["numerical_rank"] == n_act - 2 and rep["condition_number"] > 1e12
    assert rep["weak_actuators"].size == 0 and rep["dead_slopes"].size == 0
    R, n_kept = control_matrix_tsvd(D, svd=svd)
    assert R.shape == (n_act, D.shape[0]) and n_kept == n_act - 2
    assert _rel(D @ R @ D, D) < 1e-12  # inverts on the kept subspace
    P = R @ D  # projector onto the kept modes
    assert _rel(P @ P, P) < 1e-12 and _rel(P, P.T) < 1e-12
    assert np.trace(P) == pytest.approx(n_kept, abs=1e-9)
    # Dropping 5 more (the smallest non-zero) modes: rank n_act − 7, D R D = the rank-k truncation of D.
    R5, k5 = control_matrix_tsvd(D, n_truncate=7, svd=svd)
    U, s, Vt = svd
    Dk = (U[:, :k5] * s[:k5]) @ Vt[:k5]
    assert k5 == n_act - 7 and _rel(D @ R5 @ D, Dk) < 1e-12
    np.testing.assert_allclose(np.linalg.svd(R5, compute_uv=False)[:k5], np.sort(1 / s[:k5])[::-1], rtol=1e-10)
    # rcond rule: keep s ≥ rcond·s_max, the count the report gives; both rules → the stricter one.
    for rc in (1e-1, 1e-2):
        _, k = control_matrix_tsvd(D, rcond=rc, svd=svd)
        assert k == rep["rank_at_rcond"][rc] == int(np.sum(sv >= rc * sv[0]))
    _, kb = control_matrix_tsvd(D, n_truncate=3, rcond=1e-1, svd=svd)
    assert kb == min(rep["rank_at_rcond"][1e-1], sv.size - 3)
    # Without a precomputed SVD: same result.
    assert _rel(control_matrix_tsvd(D)[0], R) < 1e-10


def test_tikhonov_filter_and_limit(synthetic_D):
    D, n_act = synthetic_D
    U, s, Vt = svd = svd_interaction_matrix(D)
    alpha = 0.05
    R = control_matrix_tikhonov(D, alpha, svd=svd)
    lam2 = (alpha * s[0]) ** 2
    # Mode by mode: R u_i = v_i s_i/(s_i² + λ²), λ = alpha·s_max (equivalently (DᵀD + λ²I)⁻¹Dᵀ).
    np.testing.assert_allclose(R @ U, Vt.T * (s / (s**2 + lam2)), atol=1e-12 * np.abs(R).max())
    ref = np.linalg.solve(D.T @ D + lam2 * np.eye(n_act), D.T)
    assert _rel(R, ref) < 1e-8
    # As alpha → 0, Tikhonov tends to the pseudo-inverse on the kept (well-conditioned) subspace:
    # the difference on mode i is λ²/(s_i(s_i² + λ²)) relative, ≤ (alpha s_max/s_min,kept)² ≈ 1e-8 here.
    R_t, k = control_matrix_tsvd(D, n_truncate=2, svd=svd)
    Rs = control_matrix_tikhonov(D, 1e-6, svd=svd)
    assert _rel(Rs @ U[:, :k], R_t @ U[:, :k]) < 1e-6


# ----------------------------------------------------------------------------- 4b. integrator
def test_integrator_step_response_leak_delay_saturation():
    n = 5
    phi = np.array([1.0, -2.0, 0.5, 3.0, 0.0]) * 1e-7
    # Closed loop, plant e_{k} = φ + c_{k−1} (one frame loop delay), no extra delay: e_k = (1 − g)^k φ.
    g = 0.4
    integ = Integrator(n, gain=g)
    for k in range(30):
        e = phi + integ.commands
        np.testing.assert_allclose(e, (1 - g) ** k * phi, rtol=1e-12, atol=1e-22)
        integ.step(e)
    # Leak: steady state of a constant φ is leak·φ/(leak + g).
    leak = 0.05
    integ = Integrator(n, gain=g, leak=leak)
    for _ in range(400):
        integ.step(phi + integ.commands)
    np.testing.assert_allclose(phi + integ.commands, leak * phi / (leak + g), rtol=1e-9, atol=1e-22)
    # ... and with zero error the commands decay by (1 − leak) per frame.
    c0 = integ.commands.copy()
    for k in range(1, 6):
        integ.step(np.zeros(n))
        np.testing.assert_allclose(integ.commands, (1 - leak) ** k * c0, rtol=1e-12)
    # Delay: a unit error at frame k appears in the commands returned at frame k + delay_frames.
    for D in (0, 1, 3):
        integ = Integrator(n, gain=0.5, delay_frames=D)
        k0 = 2
        out = []
        for k in range(8):
            e = np.zeros(n)
            if k == k0:
                e[1] = 1.0
            out.append(integ.step(e).copy())
        first = next(k for k, c in enumerate(out) if np.any(c != 0))
        assert first == k0 + D
        assert out[first][1] == -0.5 and np.all(out[-1] == out[first])
    # Stability with one extra frame (total latency 2): z² − z + g = 0 → stable iff g < 1.
    for gain, stable in ((0.9, True), (1.1, False)):
        integ = Integrator(n, gain=gain, delay_frames=1)
        for _ in range(300):
            integ.step(phi + integ.commands)
        assert (np.abs(phi + integ.commands).max() < 1e-3 * np.abs(phi).max()) == stable
    # Saturation: state clipped to ±stroke (no wind-up), counted; custom hook runs after the clip.
    stroke = np.full(n, 1e-7)
    integ = Integrator(n, gain=1.0, stroke=stroke, saturate=lambda c: c.__setitem__(4, 7e-8))
    c = integ.step(-phi)
    np.testing.assert_allclose(c, [1e-7, -1e-7, 0.5e-7, 1e-7, 7e-8])
    assert integ.n_saturated == 2
    with pytest.raises(ValueError):
        c[0] = 1.0  # the returned view is read-only
    # Per-command gain vector; reset; step_slopes with a matrix or a callable.
    gv = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    integ = Integrator(n, gain=gv, delay_frames=2)
    integ.step(np.ones(n))
    integ.step(np.ones(n))
    integ.step(np.ones(n))
    np.testing.assert_allclose(integ.commands, -gv)
    integ.reset()
    assert np.all(integ.commands == 0) and integ.frame == 0
    M = np.arange(2 * n * n, dtype=float).reshape(n, 2 * n)
    s = np.linspace(0, 1, 2 * n)
    a = Integrator(n, 0.5, reconstructor=M).step_slopes(s).copy()
    b = Integrator(n, 0.5, reconstructor=lambda v: M @ v).step_slopes(s)
    np.testing.assert_allclose(a, -0.5 * (M @ s))
    np.testing.assert_allclose(b, a)


def test_closed_loop_sor_one_sweep_needs_the_scaled_warm_start(small_case):
    # A frozen phase, SOR with ONE sweep per frame, gain 0.5. Warm start from (1 − g)·previous (the
    # residual expected after the last correction, delay_frames = 0) converges to the exact correction;
    # the plain warm start (scale 1) makes the barely-updated low modes of Δ_k ≈ Δ_{k−1} a second
    # integrator in the loop, which diverges (measured: 1 sweep at 16 × 16, 1–2 sweeps at 40 × 40).
    valid, d, G, phi = (small_case[k] for k in ("valid", "d", "G", "phi"))
    g = 0.5
    res = {}
    for scale in (1 - g, 1.0):
        sor = SORReconstructor(valid, d, n_iter=1, warm_scale=scale)
        integ = Integrator(sor.n_act, gain=g, reconstructor=sor.reconstruct)
        for _ in range(200):
            integ.step_slopes(G @ (phi + integ.commands))
        res[scale] = np.linalg.norm(phi + integ.commands) / np.linalg.norm(phi)
    # Measured 2e-16 (scaled) and 1e+9 (plain) after 200 frames; thresholds far from both.
    assert res[1 - g] < 1e-6
    assert res[1.0] > 10.0


# ----------------------------------------------------------------------------- 5. scaling
def test_scaling_256x256_build_and_one_solve():
    n, D_tel = 256, 42.0
    d = D_tel / n
    valid = circular_valid_mask(n, obscuration=0.28)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    phi = _von_karman_corners(valid, d, seed=13)
    t0 = time.perf_counter()
    G = fried_gradient_operator(valid, d)
    s = G @ phi
    t_g = time.perf_counter() - t0

    t0 = time.perf_counter()
    lu = SparseLSReconstructor(valid, d)
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    x_lu = lu.reconstruct(s)
    t_solve = time.perf_counter() - t0
    err_lu = _rel(x_lu, phi)

    t0 = time.perf_counter()
    sor = SORReconstructor(valid, d, tol=1e-4)
    t_sbuild = time.perf_counter() - t0
    t0 = time.perf_counter()
    x_sor = sor.reconstruct(s)
    t_ssolve = time.perf_counter() - t0
    err_sor = _rel(x_sor, phi)
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    sor_bytes = sum(a.nbytes for a in vars(sor).values() if isinstance(a, np.ndarray))
    print(
        f"\n256x256 ({lu.n_valid} valid, {lu.n_act} actuators): G build {t_g:.2f} s; "
        f"sparse-LS build+factor {t_build:.2f} s, solve {1e3 * t_solve:.1f} ms, A nnz {lu.A.nnz}, "
        f"LU nnz {lu.factor_nnz} ({lu.factor_bytes / 2**20:.1f} MiB), err {err_lu:.1e}; "
        f"SOR build {1e3 * t_sbuild:.1f} ms, cold solve {sor.last_iterations} sweeps "
        f"(omega {sor.omega:.3f}) {t_ssolve:.2f} s, state {sor_bytes / 2**20:.1f} MiB, err {err_sor:.1e}; "
        f"peak RSS +{(rss1 - rss0) / 1024:.0f} MiB"
    )
    assert lu.n_null == 2
    assert err_lu < 1e-8  # direct solve, rounding-limited
    # SOR cold to a 1e-4 relative residual: measured ≈ 5e-5 phase error at ω ≈ 1.976 (optimum rule).
    assert err_sor < 1e-3
    assert sor.omega == pytest.approx(default_omega(256)) and default_omega(256) > 1.97
