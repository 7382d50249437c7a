"""Fourier-transform reconstructor (services/recon/ftr.py): filter, boundary, agreement, noise, closed loop.

Fixed seeds; every tolerance says where it comes from. FTR is a *linear* map of the slopes, so at
16 × 16 its whole matrix R (n_act × 2 n_valid) is built by reconstructing unit slope vectors, and
its exact error operator and noise propagation are computed from R: the Monte-Carlo and single-phase
checks are then held to those exact figures. Timings belong in bench/ftr_bench.py, never here.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from aosim.services.recon.ftr import FTRReconstructor, fast_size, fried_filter
from aosim.services.recon.geometry import (
    circular_valid_mask,
    fried_gradient_operator,
    fried_slopes,
    grid_to_corners,
    null_space_basis,
    null_space_labels,
    remove_null_space,
)
from aosim.services.recon.sor import SORReconstructor
from aosim.services.recon.sparse_ls import SparseLSReconstructor
from tests.services.test_recon_physics import _rel, _von_karman_corners


def _dense(f: FTRReconstructor) -> np.ndarray:
    """The matrix of the (linear) reconstructor, (n_act, 2·n_valid), column k = FTR(e_k)."""
    ns = 2 * f.n_valid
    R = np.empty((f.n_act, ns))
    e = np.zeros(ns)
    for k in range(ns):
        e[k] = 1.0
        R[:, k] = f.reconstruct(e)
        e[k] = 0.0
    return R


def _xy(valid):
    """Corner coordinates normalised to the pupil radius: x, y in [-1, 1] on the (n+1)² grid."""
    n = valid.shape[0]
    y, x = (np.indices((n + 1, n + 1)) - n / 2.0) / (n / 2.0)
    return x, y


def _modes(valid, expr):
    labels, n_null = null_space_labels(valid)
    x, y = _xy(valid)
    z = grid_to_corners(expr(x, y), valid)
    return remove_null_space(z, labels, n_null) * 1e-7  # 100 nm-scale OPD


@pytest.fixture(scope="module")
def case16():
    n, d = 16, 0.5  # 8 m, 15 % obscuration (as test_recon_physics)
    valid = circular_valid_mask(n, obscuration=0.15)
    G = fried_gradient_operator(valid, d)
    f = FTRReconstructor(valid, d)
    R = _dense(f)
    P = np.eye(f.n_act) - null_space_basis(valid) @ null_space_basis(valid).T  # onto range(Gᵀ)
    return dict(valid=valid, d=d, G=G, Gd=G.toarray(), f=f, R=R, P=P)


# ----------------------------------------------------------------------------- 0. the filter itself
def test_filter_is_exact_least_squares_on_a_periodic_grid_with_this_codes_fried_slopes():
    """On a periodic grid the Fourier filter is the exact LS inverse of the Fried model.

    The slopes are made by this code's own :func:`fried_slopes` on the periodic phase (the grid
    wrapped by one corner), so a sign or offset error in Gx, Gy would show as an O(1) error.
    Periodic Fried slopes do not see piston and waffle: both are projected out of truth and result.
    Tolerance: rounding of two FFTs of size N² (≈ 1e-15 relative), allowed 1e-12.
    """
    for N in (16, 18, 30):  # even sizes (waffle is one Fourier mode)
        rng = np.random.default_rng(N)
        phi = rng.standard_normal((N, N)) * 1e-7
        wrapped = np.pad(phi, ((0, 1), (0, 1)), mode="wrap")
        full = np.ones((N, N), dtype=bool)
        s = fried_slopes(wrapped, full, 0.3)
        sx, sy = s[: N * N].reshape(N, N), s[N * N :].reshape(N, N)
        f = FTRReconstructor(np.ones((N - 1, N - 1), dtype=bool), 0.3, pad=N)
        got = f.periodic_reconstruct(sx, sy)
        a = np.indices((N, N)).sum(axis=0) % 2
        w = np.where(a == 0, 1.0, -1.0)
        proj = lambda g: (g - g.mean()) - w * np.mean((g - g.mean()) * w)  # noqa: E731
        assert _rel(proj(got), proj(phi)) < 1e-12
    # The filter's only zeros are piston and waffle; elsewhere |G|² ≥ (4/d²) sin²(π/N) (derivation
    # in the module docstring), so the filter gain is bounded by d/(2 sin(π/N)).
    hx, hy = fried_filter(16, 16, 1.0)
    gain = np.sqrt(np.abs(hx) ** 2 + np.abs(hy) ** 2)
    assert gain[0, 0] == 0.0 and gain[8, 8] == 0.0
    assert gain.max() <= 1.0 / (2 * math.sin(math.pi / 16)) * (1 + 1e-12)
    assert fast_size(86) == 90 and fast_size(258) == 270 and fast_size(512) == 512


# ----------------------------------------------------------------------------- 1. phase in the pupil
@pytest.mark.parametrize("n, obscuration", [(16, 0.15), (40, 0.28)])
def test_separable_phases_are_reconstructed_exactly(n, obscuration):
    """Slope extension (x-slopes along columns, y-slopes along rows, held constant outside the pupil,
    blended across the padding, loop closure in the empty rows/columns) is exactly the slope field
    of a periodic phase when the phase is separable, f(x) + g(y): its x-slopes do not vary along y
    nor its y-slopes along x. The zero-curl hole fill is exact for any phase. So tilt, defocus, 0°
    astigmatism and any f(x) + g(y) are reconstructed to rounding, with a central obscuration too.
    Bound 1e-10: rounding (1e-15) plus the hole fill's regularisation ε = 1e-12 (relative), which
    leaves ≈ 3e-12 at 16 × 16.
    """
    d = 8.0 / n
    valid = circular_valid_mask(n, obscuration=obscuration)
    G = fried_gradient_operator(valid, d)
    f = FTRReconstructor(valid, d)
    for expr in (
        lambda x, y: x - 0.5 * y,
        lambda x, y: x * x + y * y,
        lambda x, y: x * x - y * y,
        lambda x, y: x**3 - 2 * x + np.cos(3 * y) + y**4,
    ):
        z = _modes(valid, expr)
        assert _rel(f.reconstruct(G @ z), z) < 1e-10


def test_non_separable_error_is_the_exact_linear_error_and_refinement_converges(case16):
    """Outside the pupil the copied slopes are locally curl-free and match the measured ones at the
    edge, and the obscuration fill has zero Fried curl by construction; what is left is the one-cell
    staircase of the outer pupil edge, so for a smooth phase the relative error is O(1/n) (checked in the next test).
    Measured at 16 × 16 (15 % obscuration): 45° astigmatism 1.4 %, coma 2.7 %, trefoil 2.9 %,
    xy(x² − y²) 2.4 %, von Kármán screens (3 seeds; d = 0.5 m ≈ 3 r0, so rough at the pixel scale)
    2.6–5.2 % (2.8–6.7 % with the earlier α(x) + β(y) hole fill). Bounds 1.5 × those: 2 %, 4.5 %,
    4.5 %, 4 %, 10 %.
    Being linear, FTR's error on φ is exactly (I − R G) φ with R the reconstructor's matrix: the
    implementation must give that to rounding (1e-10). Refinement φ ← φ + R(s − Gφ) makes the error
    (I − RG)^(k+1) φ, which tends to 0 iff the spectral radius ρ of (I − RG) on range(Gᵀ) is < 1:
    computed here (0.84 at 16 × 16, 'fast' padding). After k = 8 refinements the error must be
    exactly −(I − RG)⁹ φ (to 1e-10) and, as ρ⁹ ≈ 0.2, below 0.3 × the plain error.
    """
    valid, d, G, Gd, f, R, P = (case16[k] for k in ("valid", "d", "G", "Gd", "f", "R", "P"))
    E = P @ (np.eye(f.n_act) - R @ Gd) @ P
    rho = float(np.abs(np.linalg.eigvals(E)).max())
    print(f"\nFTR 16x16: spectral radius of (I - RG) on range(G^T) = {rho:.3f}")
    assert rho < 0.9
    E9 = np.linalg.matrix_power(E, 9)
    phases = [(name, _modes(valid, expr), bound) for name, expr, bound in SMOOTH]
    phases += [(f"vk{seed}", _von_karman_corners(valid, d, seed=seed), 0.10) for seed in (11, 12, 13)]
    refined = FTRReconstructor(valid, d, n_refine=8)
    for name, phi, bound in phases:
        got = f.reconstruct(G @ phi)
        err = _rel(got, phi)
        assert np.linalg.norm(got - phi - (-E @ phi)) < 1e-10 * np.linalg.norm(phi)
        assert err < bound, (name, err)
        got8 = refined.reconstruct(G @ phi)
        err8 = _rel(got8, phi)
        assert np.linalg.norm(got8 - phi - (-E9 @ phi)) < 1e-10 * np.linalg.norm(phi), name
        assert err8 < 0.3 * err, (name, err, err8)
        print(f"  {name:10s} plain {err:.4f}  8 refinements {err8:.5f}")


SMOOTH = [
    ("astig45", lambda x, y: x * y, 0.02),
    ("coma", lambda x, y: (3 * (x * x + y * y) - 2) * x, 0.045),
    ("trefoil", lambda x, y: x**3 - 3 * x * y * y, 0.045),
    ("xy(x2-y2)", lambda x, y: x * y * (x * x - y * y), 0.04),
]


def test_smooth_phase_error_falls_like_one_over_n_also_with_a_large_obscuration():
    """The O(1/n) law of the previous test: err(32) ≤ 0.6 err(16) (theory 0.5; measured 0.38–0.47)
    and, on an ELT-like annulus (84 sub-apertures, 28 % obscuration), err(84) ≤ 1.5 × the 16 × 16
    bound scaled by 16/84 (measured 0.17–0.41 %): the central hole adds no error of its own. The
    plain linear interpolation across the hole (``gaps="linear"``), whose curl is a dipole for a
    cubic phase, gives ≥ 2 % on coma and trefoil there (measured 2.6 %): the zero-curl fill matters.
    """
    errs = {}
    for n, obs in ((16, 0.15), (32, 0.15), (84, 0.28)):
        valid = circular_valid_mask(n, obscuration=obs)
        d = 8.0 / n
        G = fried_gradient_operator(valid, d)
        f = FTRReconstructor(valid, d)
        lin = FTRReconstructor(valid, d, gaps="linear") if n == 84 else None
        for name, expr, bound in SMOOTH:
            z = _modes(valid, expr)
            errs[n, name] = _rel(f.reconstruct(G @ z), z)
            if lin is not None and name in ("coma", "trefoil"):
                assert _rel(lin.reconstruct(G @ z), z) > 0.02
    print("\n" + ", ".join(f"{k[1]}@{k[0]} {v:.4f}" for k, v in errs.items()))
    for name, expr, bound in SMOOTH:
        assert errs[32, name] <= 0.6 * errs[16, name], name
        assert errs[84, name] <= 1.5 * bound * 16 / 84, name


# ----------------------------------------------------------------------------- 2. agreement
def test_ftr_sor_sparse_ls_on_the_same_frames(case16):
    """The same slope frames (moving screen + white noise) into FTR, SOR and sparse LS.

    SOR (tolerance 1e-10) and the factorised sparse LS are the same minimum-norm LS solution: agree
    to 1e-7 (as in test_recon_physics). FTR − LS = A s with A = R − G⁺ (both exact linear maps), so
    over the frames the summed squared difference has expectation Σ‖A G φ_f‖² + σ² K ‖A‖_F² and,
    for Gaussian noise, variance Σ 4σ²‖AᵀA G φ_f‖² + 2σ⁴ K tr((AᵀA)²): the measured sum must be within
    4 standard deviations. FTR with 30 refinements tends to LS on noise-free slopes (ρ^31 ≈ 4e-3):
    within 1e-2 rms. (On noisy slopes the refinement's fixed point is (RG)⁻¹R s, not G⁺s: it
    differs from LS at the noise level, so it is not compared there.)
    """
    valid, d, G, Gd, f, R = (case16[k] for k in ("valid", "d", "G", "Gd", "f", "R"))
    Gp = np.linalg.pinv(Gd)
    A = R - Gp
    AtA = A.T @ A
    rng = np.random.default_rng(77)
    phi0 = _von_karman_corners(valid, d, seed=21)
    phi1 = _von_karman_corners(valid, d, seed=22)
    sigma = 0.05 * float(np.std(G @ phi0))  # 5 % slope noise
    sor = SORReconstructor(valid, d, tol=1e-10)
    lsq = SparseLSReconstructor(valid, d)
    fine = FTRReconstructor(valid, d, n_refine=30)
    K = 40
    sq, expect, var = 0.0, 0.0, 0.0
    for k in range(K):
        t = k / (K - 1)
        phi = math.cos(0.5 * math.pi * t) * phi0 + math.sin(0.5 * math.pi * t) * phi1
        s = G @ phi + sigma * rng.standard_normal(G.shape[0])
        x_ls = lsq.reconstruct(s).copy()
        x_sor = sor.reconstruct(s).copy()
        x_ftr = f.reconstruct(s).copy()
        assert _rel(x_sor, x_ls) < 1e-7
        assert _rel(fine.reconstruct(G @ phi), lsq.reconstruct(G @ phi)) < 1e-2  # noise-free part
        sq += float(np.sum((x_ftr - x_ls) ** 2))
        b = A @ (G @ phi)
        expect += float(b @ b) + sigma**2 * float(np.trace(AtA))
        var += 4 * sigma**2 * float(np.sum((A.T @ b) ** 2)) + 2 * sigma**4 * float(np.sum(AtA * AtA))
    sd = math.sqrt(var)
    print(
        f"\nFTR-LS squared difference over {K} frames: {sq:.3e} expected {expect:.3e} (1 sd {sd:.1e}); "
        f"rms relative {math.sqrt(sq / K) / np.linalg.norm(phi0):.3f}"
    )
    assert abs(sq - expect) < 4 * sd


# ----------------------------------------------------------------------------- 3. noise propagation
def test_noise_propagation_against_least_squares_and_the_periodic_filter():
    """White slope noise σ: per-corner phase variance = σ² d² c.

    c_LS = mean diag((GᵀG)⁺) (d = 1) and c_FTR = mean diag(R Rᵀ)/d² are exact; a Monte-Carlo of
    K = 300 frames through FTR must match c_FTR within 4 standard deviations of the estimator
    (sqrt(2 tr(C²)/K)/tr(C) for Gaussian noise, C = σ² R Rᵀ). Stated factor: c_FTR / c_LS within
    [1/1.5, 1.5] at 8, 16 and 32 sub-apertures (measured 0.70, 0.79, 0.86: the extension shares the
    edge slopes outwards, which damps the weakly seen edge modes that carry most of LS's noise) and
    at 32 with a 28 % obscuration (measured 0.96: the zero-curl hole fill carries the ring's noise
    into the hole; 0.86 with the linear fill).
    The periodic filter alone (no pupil) has c = (1/N²) Σ_k 1/(|Gx|² + |Gy|²) (d = 1), which grows
    like (1/π) ln N = 0.22 log₂ N — Poyneer et al. (2002)'s "≈ 0.2 log N": the increment per doubling
    must tend to ln 2/π (within 1 % from N = 256).
    """
    d, sigma, K = 0.5, 1e-6, 300
    for n, obs in ((8, 0.0), (16, 0.0), (32, 0.0), (32, 0.28)):
        valid = circular_valid_mask(n, obscuration=obs)
        G1 = fried_gradient_operator(valid, 1.0).toarray()
        lam = np.linalg.eigvalsh(G1.T @ G1)  # mean diag((GᵀG)⁺) = Σ 1/λ over the range / n_act
        n_null = null_space_labels(valid)[1]
        c_ls = float(np.sum(1.0 / lam[n_null:])) / lam.size
        f = FTRReconstructor(valid, d)
        R = _dense(f)
        c_ftr = float(np.mean(np.sum(R**2, axis=1))) / d**2
        print(f"\nn={n}, obscuration {obs}: c_LS {c_ls:.4f} c_FTR {c_ftr:.4f} ratio {c_ftr / c_ls:.3f}")
        assert 1 / 1.5 < c_ftr / c_ls < 1.5
        if n == 16 and obs == 0.0:
            rng = np.random.default_rng(2025)
            C = sigma**2 * (R @ R.T)
            rel_sd = float(np.sqrt(2 * np.sum(C * C) / K) / np.trace(C))
            est = np.mean([np.mean(f.reconstruct(sigma * rng.standard_normal(R.shape[1])) ** 2) for _ in range(K)])
            assert abs(est / (c_ftr * sigma**2 * d**2) - 1) < 4 * rel_sd
    cs = {}
    for N in (128, 256, 512, 1024):
        hx, hy = fried_filter(N, N, 1.0)
        p = np.abs(hx) ** 2 + np.abs(hy) ** 2  # half spectrum: weight the mirrored columns twice
        wt = np.full(p.shape[1], 2.0)
        wt[0] = 1.0
        wt[-1] = 1.0  # N even: the Nyquist column is its own mirror
        cs[N] = float(np.sum(p * wt[None, :])) / N**2
    for N in (256, 512, 1024):
        assert abs((cs[N] - cs[N // 2]) / (math.log(2) / math.pi) - 1) < 0.01, cs


# ----------------------------------------------------------------------------- 4. closed loop
def test_closed_loop_ftr_within_10_percent_of_sparse_least_squares(tmp_path):
    """scao-8m (16 × 16, Fried DM, bright NGS), 300 iterations, same seed: FTR against sparse LS.

    The loop's fixed point is where the measured slopes vanish, the same for any reconstructor of
    full rank on range(G); FTR differs only in the transient error it leaves each frame, damped by
    the integrator. Required: residual variance within 10 % of LS's (measured +2.5 %: 0.2207 against
    0.2154 rad² at 1.65 µm). Runtime ≈ 10–20 s.
    """
    from tests.services.test_closed_loop import SCAO, residual_rad2
    from aosim.runtime.launcher import launch

    res = {}
    for m in ("sparse_ls", "ftr"):
        r = launch(
            SCAO,
            tmp_path / m,
            overrides=[f"recon.method={m}", "science.exposure_start=100", "run.seed=1"],
            iterations=300,
            single_process=True,
            progress=False,
        )
        assert r.status == "completed", r.error
        res[m] = residual_rad2(r.summary)
    print(f"\nclosed loop residual (rad^2 at 1.65 um): {res}")
    assert abs(res["ftr"] / res["sparse_ls"] - 1) <= 0.10, res


@pytest.mark.slow
def test_closed_loop_ftr_within_10_percent_of_sparse_least_squares_at_40x40(tmp_path):
    """The same comparison on scao-20m-40x40 (40 × 40 sub-apertures, 300 iterations, seed 1), where the
    pupil edge (FTR's error) is a smaller share of the sub-apertures than at 16 × 16 but the loop
    sees more, finer modes. Measured +4.1 % (0.2581 against 0.2479 rad²). Runtime 40–80 s on the
    shared 2-core machine (measured 80 s at load ≈ 5), hence slow.
    """
    from tests.helpers import COMPOSE
    from aosim.runtime.launcher import launch

    res = {}
    for m in ("sparse_ls", "ftr"):
        r = launch(
            COMPOSE / "scao-20m-40x40.toml",
            tmp_path / m,
            overrides=[f"recon.method={m}", "run.seed=1"],
            iterations=300,
            single_process=True,
            progress=False,
        )
        assert r.status == "completed", r.error
        h = next(iter(r.summary["science"].values()))
        res[m] = (2 * math.pi * h["residual_rms_nm"] * 1e-9 / h["wavelength_m"]) ** 2
    print(f"\n40x40 closed loop residual (rad^2): {res}")
    assert abs(res["ftr"] / res["sparse_ls"] - 1) <= 0.10, res


@pytest.mark.slow
def test_elt_scao_closed_loop_ftr_sor_sparse_agree(tmp_path):
    """elt-42m-scao (84 × 84, three layers, 500 Hz), 200 iterations with the last 100 in the long
    exposure: FTR, SOR and sparse least squares close the same loop to residuals within 10 % of
    the sparse-LS one (the issue's bar), and each lies in the fitting + aliasing + servo band:
    0.2–0.4 (d/r0)^(5/3) rad² at 500 nm (d = 0.5 m, r0 = 0.15 m: 97–137 nm) plus a servo-lag term
    ≤ (τ/τ0)^(5/3) with τ ≤ 3 frames, τ0 = 0.314 r0 / v̄ (v̄ ≈ 13 m/s: ≤ 122 nm), i.e. 97–183 nm.
    ~3 × 1 min here."""
    from aosim.runtime.launcher import launch

    manifest = Path(__file__).resolve().parents[2] / "compose" / "elt-42m-scao.toml"
    residual = {}
    for method in ("sparse_ls", "sor", "ftr"):
        res = launch(
            manifest,
            tmp_path / method,
            overrides=[f"recon.method={method}", "science.exposure_start=100", "science.metrics_every=1"],
            iterations=200,
            single_process=True,
            progress=False,
        )
        assert res.status == "completed", res.error
        residual[method] = res.summary["science"]["k"]["residual_rms_nm"]
    for method in ("sor", "ftr"):
        assert abs(residual[method] / residual["sparse_ls"] - 1) <= 0.10, residual
    for method, r in residual.items():
        assert 97.0 <= r <= 183.0, (method, r)
