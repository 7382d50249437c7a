"""Theory checks for aosim.optics.turbulence: closed forms against independent integrals.

Every reference here is computed independently in the test (numerical Hankel transforms of the
PSD, the pair-distance distribution of a disc, series expansions of K_ν), never by a library
that implements the same model. Tolerances are numerical-integration accuracies (quad at
epsrel ~1e-10) unless a tabulated constant is involved, in which case they are stated.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import gamma, j0

from aosim.optics.turbulence import (
    piston_removed_variance,
    r0_at_wavelength,
    von_karman_covariance,
    von_karman_psd,
    von_karman_structure_function,
)

#: Kolmogorov structure-function constant 2 (24/5 Γ(6/5))^(5/6) = 6.8839 (Fried 1965).
KOLMO_6_88 = 2 * (24 / 5 * gamma(6 / 5)) ** (5 / 6)


def _disc_pair_pdf(s, D):
    """PDF of the distance s between two points drawn uniformly in a disc of diameter D."""
    R = D / 2
    u = np.clip(s / D, 0.0, 1.0)
    return (2 * s / R**2) * (2 / np.pi) * (np.arccos(u) - u * np.sqrt(1 - u * u))


def _piston_removed_from_sf(D, r0, L0):
    """σ² = ½ E[D_φ(|r1 − r2|)] for r1, r2 uniform in the pupil (independent of the PSD route)."""
    return (
        0.5
        * quad(
            lambda s: von_karman_structure_function(s, r0, L0) * _disc_pair_pdf(s, D),
            0.0,
            D,
            epsabs=0.0,
            epsrel=1e-11,
            limit=200,
        )[0]
    )


def test_structure_function_kolmogorov_limit():
    r = np.array([0.01, 0.1, 0.5, 1.0, 3.0])
    r0 = 0.12
    # L0 = inf branch: the familiar 6.88 (r/r0)^(5/3); 6.883877 vs 6.88 differ by 5.6e-4.
    np.testing.assert_allclose(von_karman_structure_function(r, r0, np.inf), 6.88 * (r / r0) ** (5 / 3), rtol=1e-3)
    np.testing.assert_allclose(
        von_karman_structure_function(r, r0, np.inf), KOLMO_6_88 * (r / r0) ** (5 / 3), rtol=1e-6
    )
    # Finite L0 → ∞: from the series of x^ν K_ν (ν = 5/6, x = 2π r/L0),
    # D_vK / D_Kolmo = 1 − c (r/L0)^(1/3) + O(x²), c = Γ(11/6)/Γ(1/6) · 2^(5/3) · (3/2) · (2π)^(1/3)
    # = 1.485. So the finite-L0 formula must tend to 6.88 (r/r0)^(5/3) with this known approach.
    c = gamma(11 / 6) / gamma(1 / 6) * 2 ** (5 / 3) * 1.5 * (2 * np.pi) ** (1 / 3)
    assert c == pytest.approx(1.485, abs=1e-3)
    for L0 in (1e3, 1e4, 1e5):
        ratio = von_karman_structure_function(r, r0, L0) / (KOLMO_6_88 * (r / r0) ** (5 / 3))
        x = 2 * np.pi * r / L0
        # residual O(x²) plus round-off of the (L0/r0)^(5/3) cancellation (~1e-16 · x^(-5/3))
        tol = 5 * x**2 + 1e-14 * x ** (-5 / 3) + 1e-9
        np.testing.assert_allclose(ratio, 1 - c * (r / L0) ** (1 / 3), atol=float(np.max(tol)) + 1e-6)


def test_structure_function_matches_psd_hankel_transform():
    # D(r) = 4π ∫ f Φ(f) [1 − J0(2π f r)] df, an independent route from the PSD constant 0.022896.
    r0, L0 = 0.15, 25.0
    for r in (0.05, 0.5, 2.0, 8.0):

        def g(f):
            return 4 * np.pi * f * von_karman_psd(f, r0, L0) * (1 - j0(2 * np.pi * f * r))

        edges = np.concatenate([[0.0], np.geomspace(1e-4, 1e3, 36)])
        ref = von_karman_structure_function(r, r0, L0)
        val = sum(
            quad(g, a, b, epsabs=1e-8 * ref / len(edges), epsrel=1e-8, limit=500)[0]
            for a, b in zip(edges[:-1], edges[1:])
        )
        val += 4 * np.pi * 0.022896 * r0 ** (-5 / 3) * 0.3 * (1e6 + L0**-2) ** (-5 / 6)  # tail f > 1e3
        # 0.022896 is a 5-digit constant: agreement to 2e-5 relative expected, allow 1e-4.
        assert ref == pytest.approx(val, rel=1e-4)


def test_covariance_and_structure_function_consistent():
    r = np.linspace(0.0, 60.0, 121)
    r0, L0 = 0.1, 30.0
    B = von_karman_covariance(r, r0, L0)
    np.testing.assert_allclose(2 * (B[0] - B), von_karman_structure_function(r, r0, L0), rtol=1e-10, atol=1e-9 * B[0])
    # B(0) = ∫ Φ 2πf df = 2π · 0.022896 · (3/5) (L0/r0)^(5/3) = 0.08631 (L0/r0)^(5/3), the total
    # phase variance of von Kármán turbulence (closed-form PSD integral; 5-digit constant).
    assert B[0] == pytest.approx(2 * np.pi * 0.022896 * 0.6 * (L0 / r0) ** (5 / 3), rel=1e-4)


def test_piston_removed_variance_noll_limit():
    D, r0 = 8.0, 0.15
    sigma2 = piston_removed_variance(D, r0, np.inf)
    ref = _piston_removed_from_sf(D, r0, np.inf)
    # Two independent routes (PSD × piston filter vs structure function over pair distances)
    # agree to the 5-digit PSD constant.
    assert sigma2 == pytest.approx(ref, rel=5e-5)
    # Noll (1976) tabulates Δ1 = 1.0299 (D/r0)^(5/3); both accurate routes give 1.0324, i.e.
    # Noll's table entry is 0.24 % low. Tolerance 0.3 % covers that tabulation error.
    assert sigma2 / (D / r0) ** (5 / 3) == pytest.approx(1.0299, rel=3e-3)
    assert sigma2 / (D / r0) ** (5 / 3) == pytest.approx(1.03242, rel=1e-4)


@pytest.mark.parametrize("D, L0", [(8.0, 25.0), (39.0, 25.0), (8.0, 100.0), (1.0, 1e4), (42.0, 50.0)])
def test_piston_removed_variance_outer_scale(D, L0):
    r0 = 0.15
    sigma2 = piston_removed_variance(D, r0, L0)
    assert sigma2 == pytest.approx(_piston_removed_from_sf(D, r0, L0), rel=1e-4)
    # a finite outer scale only removes power
    assert sigma2 < piston_removed_variance(D, r0, np.inf)


def test_piston_removed_variance_converges_to_kolmogorov():
    D, r0 = 8.0, 0.15
    kolmo = piston_removed_variance(D, r0, np.inf)
    deficits = [1 - piston_removed_variance(D, r0, L0) / kolmo for L0 in (1e2, 1e4, 1e6, 1e8)]
    assert all(a > b > 0 for a, b in zip(deficits[:-1], deficits[1:]))
    # leading finite-L0 correction scales as (D/L0)^(1/3): ×100 in L0 → ×100^(-1/3) in deficit
    assert deficits[2] / deficits[1] == pytest.approx(100 ** (-1 / 3), rel=0.05)
    assert deficits[3] / deficits[2] == pytest.approx(100 ** (-1 / 3), rel=0.05)
    assert deficits[-1] < 1e-2  # 0.5 % at D/L0 = 8e-8


def test_r0_wavelength_scaling():
    r0, lam0 = 0.15, 500e-9
    for lam in (1.0e-6, 1.65e-6, 2.2e-6):
        r0l = r0_at_wavelength(r0, lam0, lam)
        assert r0l == pytest.approx(r0 * (lam / lam0) ** 1.2, rel=1e-12)
        r = np.array([0.1, 1.0, 8.0])
        # phase structure function in rad² scales as λ^(-2) at any L0 (r0^(-5/3) ∝ λ^(-2))
        for L0 in (np.inf, 25.0):
            np.testing.assert_allclose(
                von_karman_structure_function(r, r0l, L0),
                von_karman_structure_function(r, r0, L0) * (lam0 / lam) ** 2,
                rtol=1e-10,
            )
