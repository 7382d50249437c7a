"""Zernike polynomials (aosim.optics.zernike): Noll order, closed forms, orthonormality, statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import gammaln

from aosim.optics import zernike as zk
from aosim.optics.pupil import make_pupil
from aosim.optics.turbulence import piston_removed_variance

# Noll (1976) Table I: (n, m) of j = 1 … 21, m < 0 ↔ sin, m > 0 ↔ cos
NOLL_NM = [
    (0, 0),
    (1, 1),
    (1, -1),
    (2, 0),
    (2, -2),
    (2, 2),
    (3, -1),
    (3, 1),
    (3, -3),
    (3, 3),
    (4, 0),
    (4, 2),
    (4, -2),
    (4, 4),
    (4, -4),
    (5, 1),
    (5, -1),
    (5, 3),
    (5, -3),
    (5, 5),
    (5, -5),
]


def test_noll_indices():
    assert [zk.noll_to_nm(j) for j in range(1, 22)] == NOLL_NM
    for j in range(1, 500):
        n, m = zk.noll_to_nm(j)
        assert abs(m) <= n and (n - abs(m)) % 2 == 0
        assert zk.nm_to_noll(n, m) == j
        if m != 0:
            assert (m > 0) == (j % 2 == 0)  # even j ↔ cos
    with pytest.raises(ValueError):
        zk.noll_to_nm(0)


def test_explicit_polynomials():
    """Closed forms of Noll 1976 Table I at random points of the unit disc."""
    rng = np.random.default_rng(1)
    r = np.sqrt(rng.uniform(0, 1, 500))
    t = rng.uniform(-np.pi, np.pi, 500)
    x, y = r * np.cos(t), r * np.sin(t)
    r2 = x * x + y * y
    s6, s8 = math.sqrt(6), math.sqrt(8)
    expect = {
        1: np.ones_like(x),
        2: 2 * x,
        3: 2 * y,
        4: math.sqrt(3) * (2 * r2 - 1),
        5: 2 * s6 * x * y,  # √6 ρ² sin 2θ
        6: s6 * (x * x - y * y),  # √6 ρ² cos 2θ
        7: s8 * (3 * r2 - 2) * y,  # √8 (3ρ³ − 2ρ) sin θ
        8: s8 * (3 * r2 - 2) * x,
        9: s8 * (3 * x * x * y - y**3),  # √8 ρ³ sin 3θ
        10: s8 * (x**3 - 3 * x * y * y),  # √8 ρ³ cos 3θ
        11: math.sqrt(5) * (6 * r2 * r2 - 6 * r2 + 1),
        12: math.sqrt(10) * (4 * r2 - 3) * (x * x - y * y),  # √10 (4ρ⁴ − 3ρ²) cos 2θ
        13: math.sqrt(10) * (4 * r2 - 3) * 2 * x * y,
        22: math.sqrt(7) * (20 * r2**3 - 30 * r2**2 + 12 * r2 - 1),
    }
    for j, v in expect.items():
        np.testing.assert_allclose(zk.zernike_polynomial(j, x, y), v, atol=1e-12, err_msg=f"Z{j}")


def _polar_gram(js, n_r=80, n_t=None):
    """Gram matrix (1/π)∫ Z_i Z_k dA by Gauss–Legendre in r (exact for polynomials of degree
    < 2 n_r) × uniform θ (exact for trigonometric degree < n_t)."""
    nmax = max(zk.noll_to_nm(j)[0] for j in js)
    n_t = n_t or 4 * nmax + 8
    u, w = np.polynomial.legendre.leggauss(n_r)
    r = (u + 1) / 2
    wr = w / 2 * r  # dA = r dr dθ
    t = np.arange(n_t) * 2 * np.pi / n_t
    R, T = np.meshgrid(r, t, indexing="ij")
    W = (wr[:, None] * np.full(n_t, 2 * np.pi / n_t)[None, :]) / np.pi
    Z = np.array([zk.zernike_polynomial(j, R * np.cos(T), R * np.sin(T)).ravel() for j in js])
    return (Z * W.ravel()) @ Z.T


def test_orthonormal_exact_quadrature():
    """Continuous orthonormality (unit rms over the disc) to round-off, including high orders
    (n ≈ 44 at j = 1000: the Jacobi evaluation of R_n^m must stay stable)."""
    G = _polar_gram(list(range(1, 67)))
    np.testing.assert_allclose(G, np.eye(66), atol=1e-11)
    js = list(range(990, 1001))
    G = _polar_gram(js, n_r=120)
    np.testing.assert_allclose(G, np.eye(len(js)), atol=1e-9)


def test_basis_on_grid():
    """zernike_basis: zero outside the disc, piston = make_pupil, and orthonormal on a fine grid
    up to the pixelation of the rim: measured max |G − I| = 3.4e-3 at 256 px, 1.5e-3 at 512 px
    (∝ pixel/D), so 1e-2 at 256 px."""
    n = 256
    Z = zk.zernike_basis(36, n)
    assert Z.dtype == np.float32 and Z.shape == (36, n, n)
    pup = make_pupil(n, 8.0)
    np.testing.assert_array_equal(Z[0], pup)
    assert np.all(Z[:, pup == 0] == 0)
    A = Z.reshape(36, -1)[:, pup.ravel() > 0].astype(np.float64)
    G = A @ A.T / A.shape[1]
    assert np.abs(G - np.eye(36)).max() < 1e-2
    # j = 2 is +x (columns), j = 3 is +y (rows), both 2·coordinate/R at pixel centres
    c = (np.arange(n) - (n - 1) / 2) / (n / 2)
    i, k = 100, 37
    assert Z[1, i, k] == pytest.approx(2 * c[k], rel=1e-6)
    assert Z[2, i, k] == pytest.approx(2 * c[i], rel=1e-6)
    # first / obstruction
    Zs = zk.zernike_basis(5, n, first=4, obstruction=0.3)
    np.testing.assert_array_equal(Zs[0][Zs[0] != 0], Z[3][Zs[0] != 0])
    rr = np.hypot(c[:, None], c[None, :])
    assert np.all(Zs[:, rr < 0.3] == 0)


def test_kolmogorov_variances_closed_form_vs_integral():
    """⟨a_j²⟩ closed form = PSD integral with the project's von Kármán PSD at L0 = ∞."""
    D, r0 = 8.0, 0.5
    for j in (2, 4, 11, 37):
        v = zk.von_karman_zernike_variance(j, D, r0)
        assert v == pytest.approx(zk.zernike_variance(j) * (D / r0) ** (5 / 3), rel=1e-7)
    assert zk.zernike_variance(2) == pytest.approx(0.44889, abs=1e-5)


def test_noll_residual():
    """Exact Δ_J: Σ_{j≥2} ⟨a_j²⟩ = Δ_1 = piston-removed variance; Table IV within 0.6 %."""
    d1 = piston_removed_variance(1.0, 1.0)
    assert d1 == pytest.approx(1.03244, abs=1e-5)
    # sum over radial orders n ≥ 1 of (n+1) modes × ⟨a²⟩_n, to n = 10⁶, plus the integral tail
    n = np.arange(1, 1_000_001, dtype=np.float64)
    per = zk._NOLL_C * (n + 1) ** 2 * np.exp(gammaln(n - 5 / 6) - 2 * gammaln(17 / 6) - gammaln(n + 23 / 6))
    tail = zk._NOLL_C * math.exp(-2 * gammaln(17 / 6)) * (1e6) ** (-5 / 3) / (5 / 3)  # ∫ n^(-8/3)
    assert per.sum() + tail == pytest.approx(d1, rel=1e-6)
    J = np.arange(1, 22)
    exact = zk.noll_residual(J)
    np.testing.assert_allclose(exact, zk.NOLL_TABLE_IV, rtol=6e-3)
    assert zk.noll_residual(1) == pytest.approx(d1)
    assert zk.noll_residual(3) == pytest.approx(d1 - 2 * zk.zernike_variance(2))
    assert zk.noll_residual(3, method="table") == 0.134
    # Noll's asymptotic fit 0.2944 J^(−√3/2) (method="table" beyond 21) at J = 54
    assert zk.noll_residual(54, "table") == pytest.approx(zk.noll_residual(54), rel=1e-3)
    assert np.all(np.diff(zk.noll_residual(np.arange(1, 300))) < 0)


def test_outer_scale_effect_negligible_at_1e4_m():
    """At L0 = 10⁴ m, D = 8 m the von Kármán Δ_3 differs from Kolmogorov by < 1e-4 relative
    (the low-frequency cut acts on tilt, which is removed; higher orders scale as (D/L0)^(7/3)),
    which justifies comparing L0 = 10⁴ m screens with Noll's Kolmogorov Δ_J."""
    D, r0 = 8.0, 0.5
    vk = zk.von_karman_residual(3, D, r0, 1e4)
    assert vk == pytest.approx(zk.noll_residual(3) * (D / r0) ** (5 / 3), rel=1e-4)
