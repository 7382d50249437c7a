"""Zernike polynomials (Noll 1976 order and normalisation) and their Kolmogorov statistics.

Pure numpy/scipy: no I/O, no random draws.

Conventions
-----------
* Noll index j = 1, 2, 3, …: j = 1 piston, 2 tip (∝ x), 3 tilt (∝ y), 4 defocus, 5 astigmatism
  sin 2θ, 6 astigmatism cos 2θ, 7 coma sin θ (y), 8 coma cos θ (x), 9 trefoil sin 3θ,
  10 trefoil cos 3θ, 11 spherical, … Within a radial order n, |m| increases; for m ≠ 0 an
  even j carries cos(mθ) and an odd j carries sin(mθ) (Noll 1976, J. Opt. Soc. Am. 66, 207).
* Normalisation: unit rms over the unit disc (continuous), i.e. (1/π)∫ Z_j² dA = 1:
  Z_j = √(n+1) R_n^0(ρ) for m = 0 and √(2(n+1)) R_n^|m|(ρ) {cos, sin}(|m|θ) otherwise.
  So a coefficient a_j multiplying Z_j is the rms (over the pupil) of that term, in the unit
  of a_j (metres of OPD, radians of phase, …). Z_2 = 2x/R, Z_3 = 2y/R, Z_4 = √3 (2ρ² − 1).
* Grids follow :mod:`aosim.optics.pupil`: row = y, column = x, pixel-centre sampling, disc
  centred at pixel coordinate ((N−1)/2, (N−1)/2); a pixel belongs to the disc if its centre
  lies at ρ ≤ 1 (the same test as :func:`aosim.optics.pupil.make_pupil`) and, with a central
  obstruction ε, ρ ≥ ε. Values outside are 0. With ε > 0 the polynomials are the ordinary
  (circular) Zernikes masked to the annulus, *not* re-orthogonalised annular polynomials.
* Sampled on a finite grid, the modes are orthonormal only to O(pixel/D) (disc pixelation);
  fits should use least squares (see :class:`services.dm.mirrors.ModalDM`), not dot products.

Kolmogorov statistics (phase in rad, coefficients in rad rms, variances in units of (D/r0)^(5/3)):
the diagonal of Noll's covariance for radial order n ≥ 1,

    ⟨a_j²⟩ = c · (n + 1) Γ(n − 5/6) / [Γ(17/6)² Γ(n + 23/6)],
    c = 0.022896 · 8 π^(8/3) Γ(14/3) / 2^(14/3) = 2.24611,

obtained by integrating the phase PSD of :func:`aosim.optics.turbulence.von_karman_psd`
(coefficient 0.022896, L0 = ∞) against the azimuthally averaged Zernike filter
(n+1)[2 J_{n+1}(πDf)/(πDf)]². With this c, Σ_{j≥2} ⟨a_j²⟩ = 1.03244 exactly equals the
piston-removed variance of :func:`aosim.optics.turbulence.piston_removed_variance` (the exact
Kolmogorov Δ_1). The often-quoted constant 2.2698 (Noll 1976 eq. 25 as usually transcribed)
is 1.06 % higher and would make the sum 1.0433 > Δ_1; we use the self-consistent 2.24611.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from aosim.optics.turbulence import piston_removed_variance, von_karman_psd

__all__ = [
    "noll_to_nm",
    "nm_to_noll",
    "zernike_polynomial",
    "zernike_on_grid",
    "zernike_basis",
    "zernike_variance",
    "noll_residual",
    "NOLL_TABLE_IV",
    "von_karman_zernike_variance",
    "von_karman_residual",
]

#: Noll (1976) Table IV: residual variance Δ_J after removing the first J modes, in
#: (D/r0)^(5/3) rad², J = 1 … 21 (index 0 ↔ J = 1).
NOLL_TABLE_IV = (
    1.0299,
    0.582,
    0.134,
    0.111,
    0.0880,
    0.0648,
    0.0587,
    0.0525,
    0.0463,
    0.0401,
    0.0377,
    0.0352,
    0.0328,
    0.0304,
    0.0279,
    0.0267,
    0.0255,
    0.0243,
    0.0232,
    0.0220,
    0.0208,
)

#: c of the module docstring: ⟨a_j²⟩ prefactor consistent with the 0.022896 phase PSD.
_NOLL_C = 0.022896 * 8 * math.pi ** (8 / 3) * math.gamma(14 / 3) / 2 ** (14 / 3)


# ----------------------------------------------------------------------------- indices
def noll_to_nm(j: int) -> tuple[int, int]:
    """Return the radial order n and signed azimuthal order m of Noll index ``j``.

    Examples: 1 → (0, 0), 2 → (1, 1), 3 → (1, −1), 4 → (2, 0), 5 → (2, −2), 6 → (2, 2),
    11 → (4, 0).

    Parameters
    ----------
    j : int
        Noll index, ≥ 1.

    Returns
    -------
    n : int
        Radial order.
    m : int
        Signed azimuthal order: m > 0 a cos(mθ) term (even j); m < 0 a sin(|m|θ) term (odd j);
        m = 0 rotationally symmetric.

    Raises
    ------
    ValueError
        For ``j`` < 1.
    """
    j = int(j)
    if j < 1:
        raise ValueError(f"Noll index must be ≥ 1, got {j}")
    n = int((math.isqrt(8 * j - 7) - 1) // 2)
    k = j - n * (n + 1) // 2 - 1  # 0-based position within the radial order
    am = 2 * ((k + 1) // 2) if n % 2 == 0 else 2 * (k // 2) + 1
    if am == 0:
        return n, 0
    return n, (am if j % 2 == 0 else -am)


def nm_to_noll(n: int, m: int) -> int:
    """Return the Noll index j of radial order ``n`` and signed azimuthal order ``m``.

    Parameters
    ----------
    n : int
        Radial order, ≥ 0.
    m : int
        Signed azimuthal order (see :func:`noll_to_nm`), |m| ≤ n, n − |m| even.

    Returns
    -------
    int
        Noll index j ≥ 1.

    Raises
    ------
    ValueError
        For an invalid (n, m).
    """
    n, m = int(n), int(m)
    if n < 0 or abs(m) > n or (n - abs(m)) % 2:
        raise ValueError(f"invalid Zernike (n, m) = ({n}, {m})")
    j0 = n * (n + 1) // 2 + 1
    for j in range(j0, j0 + n + 1):
        if noll_to_nm(j) == (n, m):
            return j
    raise AssertionError("unreachable")


# ----------------------------------------------------------------------------- evaluation
def _radial(n: int, am: int, rho: np.ndarray) -> np.ndarray:
    """R_n^|m|(ρ) via the Jacobi form (−1)^k ρ^|m| P_k^(|m|,0)(1 − 2ρ²), k = (n−|m|)/2 (stable)."""
    from scipy.special import eval_jacobi  # here: importing this module needs none of scipy

    k = (n - am) // 2
    return (-1.0) ** k * rho**am * eval_jacobi(k, am, 0.0, 1.0 - 2.0 * rho * rho)


def zernike_polynomial(j: int, x, y) -> np.ndarray:
    """Evaluate Z_j at normalised coordinates.

    No masking: values outside the unit disc are the polynomial's continuation.

    Parameters
    ----------
    j : int
        Noll index, ≥ 1.
    x : float or array_like of float
        Normalised x (dimensionless; unit disc ρ ≤ 1).
    y : float or array_like of float
        Normalised y, same shape as ``x``.

    Returns
    -------
    ndarray of float64, shape of ``x``
        Z_j, dimensionless (unit rms over the unit disc).
    """
    n, m = noll_to_nm(j)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    rho = np.hypot(x, y)
    r = _radial(n, abs(m), rho)
    if m == 0:
        return math.sqrt(n + 1) * r
    theta = np.arctan2(y, x)
    ang = np.cos(m * theta) if m > 0 else np.sin(-m * theta)
    return math.sqrt(2 * (n + 1)) * r * ang


def zernike_on_grid(
    n_modes: int,
    grid_px: int,
    pixel_scale_m: float,
    diameter_m: float,
    obstruction: float = 0.0,
    first: int = 1,
    dtype=np.float32,
) -> np.ndarray:
    """Sample Zernike modes j = first … first + n_modes − 1 on a square window of M = grid_px pixels.

    The disc of diameter ``diameter_m`` (m) is centred at pixel coordinate ((M−1)/2, (M−1)/2);
    pixel (i, k) samples x = (k − (M−1)/2)·pixel_scale_m, y = (i − (M−1)/2)·pixel_scale_m (m);
    ρ = hypot(x, y)/(D/2). Memory: n_modes·M² values.

    Parameters
    ----------
    n_modes : int
        Number of modes, ≥ 0.
    grid_px : int
        Pixels M across the window, ≥ 1.
    pixel_scale_m : float
        Pixel side (m), > 0.
    diameter_m : float
        Disc diameter D (m), > 0.
    obstruction : float, default 0.0
        Central obstruction ratio ε, 0 ≤ ε < 1: zero inside ρ < ε.
    first : int, default 1
        Noll index of the first mode, ≥ 1.
    dtype : numpy dtype, default numpy.float32
        dtype of the result.

    Returns
    -------
    ndarray of ``dtype``, shape (n_modes, grid_px, grid_px)
        The modes, dimensionless (unit rms over the continuous disc); zero outside ρ ≤ 1 and
        inside ρ < ε.

    Raises
    ------
    ValueError
        For a negative ``n_modes``, ``grid_px`` < 1, ``first`` < 1, a non-positive diameter or
        pixel scale, or ``obstruction`` outside [0, 1).
    """
    n_modes, grid_px, first = int(n_modes), int(grid_px), int(first)
    if n_modes < 0 or grid_px < 1 or first < 1:
        raise ValueError("need n_modes ≥ 0, grid_px ≥ 1, first ≥ 1")
    if not diameter_m > 0 or not pixel_scale_m > 0:
        raise ValueError("diameter_m and pixel_scale_m must be > 0")
    if not 0.0 <= obstruction < 1.0:
        raise ValueError(f"obstruction must be in [0, 1), got {obstruction}")
    c = (np.arange(grid_px, dtype=np.float64) - (grid_px - 1) / 2.0) * (pixel_scale_m / (diameter_m / 2.0))
    y, x = np.meshgrid(c, c, indexing="ij")
    rho = np.hypot(x, y)
    inside = rho <= 1.0
    if obstruction > 0:
        inside &= rho >= obstruction
    out = np.zeros((n_modes, grid_px, grid_px), dtype=dtype)
    xs, ys = x[inside], y[inside]
    for i in range(n_modes):
        out[i][inside] = zernike_polynomial(first + i, xs, ys)
    return out


def zernike_basis(n_modes: int, n_px: int, obstruction: float = 0.0, first: int = 1) -> np.ndarray:
    """Sample Zernike modes j = first … first + n_modes − 1 on a pupil of ``n_px`` pixels across.

    The disc diameter is the full grid (pixel scale D/n_px, as :func:`aosim.optics.pupil.make_pupil`),
    so ``zernike_basis(k, n)[0] == make_pupil(n, D)`` for any D.

    Parameters
    ----------
    n_modes : int
        Number of modes.
    n_px : int
        Pixels across the pupil grid.
    obstruction : float, default 0.0
        Central obstruction ratio ε (pixels at ρ < ε are 0; modes not re-orthogonalised).
    first : int, default 1
        Noll index of the first mode.

    Returns
    -------
    ndarray of float32, shape (n_modes, n_px, n_px)
        The modes, dimensionless (unit rms over the unit disc), zero outside the disc.
    """
    n_px = int(n_px)
    return zernike_on_grid(n_modes, n_px, 1.0 / n_px, 1.0, obstruction=obstruction, first=first)


# ----------------------------------------------------------------------------- Kolmogorov statistics
def zernike_variance(j) -> np.ndarray | float:
    """Return the Kolmogorov variance ⟨a_j²⟩ of the Noll coefficient j.

    Closed form of the module docstring (depends on the radial order n only).

    Parameters
    ----------
    j : int or array_like of int
        Noll index (j ≥ 2; j = 1, piston, is infinite for Kolmogorov and returns inf).

    Returns
    -------
    float or ndarray of float64
        ⟨a_j²⟩ in (D/r0)^(5/3) rad²; a float for a scalar ``j``, else an array of its shape.
    """
    from scipy.special import gammaln

    ja = np.atleast_1d(np.asarray(j, dtype=np.int64))
    n = np.array([noll_to_nm(int(v))[0] for v in ja.ravel()], dtype=np.float64).reshape(ja.shape)
    with np.errstate(invalid="ignore"):
        v = np.where(
            n >= 1,
            _NOLL_C * (n + 1) * np.exp(gammaln(np.maximum(n, 1) - 5 / 6) - 2 * gammaln(17 / 6) - gammaln(n + 23 / 6)),
            np.inf,
        )
    return float(v[0]) if np.ndim(j) == 0 else v


@functools.lru_cache(maxsize=1)
def _kolmogorov_delta1() -> float:
    return piston_removed_variance(1.0, 1.0, np.inf)


def noll_residual(J, method: str = "exact"):
    """Return the Noll residual variance Δ_J after removing Zernike modes 1 … J (Kolmogorov).

    Parameters
    ----------
    J : int or array_like of int
        Number of modes removed, ≥ 1.
    method : {"exact", "table"}, default "exact"
        ``"exact"``: Δ_J = Δ_1 − Σ_{j=2..J} ⟨a_j²⟩ with the exact Δ_1 = 1.03244 from
        :func:`aosim.optics.turbulence.piston_removed_variance` and ⟨a_j²⟩ from
        :func:`zernike_variance`; this equals the tail sum Σ_{j>J} ⟨a_j²⟩ (self-consistent,
        valid for every J). ``"table"``: Noll 1976 Table IV (Δ_1 = 1.0299) for J ≤ 21 and Noll's
        asymptotic fit 0.2944 J^(−√3/2) beyond. The table is 0.06–0.5 % below the exact values
        for J ≤ 21 (it rests on Δ_1 = 1.0299); the fit is within 0.04 % at J = 54.

    Returns
    -------
    float or ndarray of float64
        Δ_J in units of (D/r0)^(5/3) rad² (multiply by (D/r0)^(5/3) for rad² at the wavelength of
        r0); a float for a scalar ``J``, else an array of its shape.

    Raises
    ------
    ValueError
        For J < 1 or an unknown ``method``.
    """
    Ja = np.atleast_1d(np.asarray(J, dtype=np.int64))
    if np.any(Ja < 1):
        raise ValueError("J must be ≥ 1")
    if method == "exact":
        jmax = int(Ja.max())
        cum = np.concatenate([[0.0, 0.0], np.cumsum(zernike_variance(np.arange(2, jmax + 1)))])
        out = _kolmogorov_delta1() - cum[Ja]
    elif method == "table":
        tab = np.asarray(NOLL_TABLE_IV)
        out = np.where(Ja <= 21, tab[np.minimum(Ja, 21) - 1], 0.2944 * Ja.astype(float) ** (-math.sqrt(3) / 2))
    else:
        raise ValueError(f"method must be 'exact' or 'table', got {method!r}")
    return float(out[0]) if np.ndim(J) == 0 else out


def von_karman_zernike_variance(j: int, diameter_m: float, r0_m: float, L0_m: float = np.inf) -> float:
    """Return the variance ⟨a_j²⟩ of Noll coefficient j for von Kármán turbulence.

    Parameters
    ----------
    j : int
        Noll index, ≥ 2.
    diameter_m : float
        Pupil diameter D (m).
    r0_m : float
        Fried parameter (m).
    L0_m : float, default inf
        Outer scale (m); inf reproduces :func:`zernike_variance` · (D/r0)^(5/3) to ≲ 1e-8
        relative.

    Returns
    -------
    float
        ⟨a_j²⟩ in rad² (phase at the wavelength of r0).

    Raises
    ------
    ValueError
        For piston (j = 1).

    Notes
    -----
    ∫ Φ(f) (n+1) [2 J_{n+1}(πDf)/(πDf)]² 2πf df by quadrature in x = πDf (x = t³ near 0 to tame
    the tilt's x^(−2/3) singularity).
    """
    from scipy.integrate import quad
    from scipy.special import jv

    n, _ = noll_to_nm(j)
    if n < 1:
        raise ValueError("piston (j = 1) variance is not defined here")
    D = float(diameter_m)

    def g(x):
        f = x / (math.pi * D)
        filt = (n + 1) * (2.0 * jv(n + 1, x) / x) ** 2 if x > 0 else 0.0
        return float(von_karman_psd(f, r0_m, L0_m)) * filt * 2 * math.pi * f / (math.pi * D)

    head = quad(lambda t: g(t**3) * 3 * t * t, 0.0, 1.0, epsabs=0.0, epsrel=1e-11, limit=200)[0]
    edges = np.concatenate([np.linspace(1.0, n + 30.0, 4 * n + 30), np.geomspace(n + 30.0, 3e3, 30)[1:]])
    body = sum(quad(g, a, b, epsabs=0.0, epsrel=1e-11, limit=400)[0] for a, b in zip(edges[:-1], edges[1:]))
    # tail x > X: ⟨J²(x)⟩ → 1/(πx), so the integrand ≈ Φ · 4(n+1)/(π x³) · 2πf/(πD); Kolmogorov
    # part integrated in closed form (outer scale irrelevant at these frequencies).
    X = edges[-1]
    coef = (
        0.022896
        * r0_m ** (-5 / 3)
        * (math.pi * D) ** (11 / 3)
        * 4
        * (n + 1)
        / math.pi
        * 2
        * math.pi
        / (math.pi * D) ** 2
    )
    tail = coef * X ** (-14 / 3) / (14 / 3)  # ∫_X^∞ x^(-11/3) x^(-3) x dx = X^(-14/3)/(14/3)
    return float(head + body + tail)


def von_karman_residual(J: int, diameter_m: float, r0_m: float, L0_m: float = np.inf) -> float:
    """Return the residual phase variance after removing Zernike modes 1 … J of von Kármán turbulence.

    piston_removed_variance(D, r0, L0) − Σ_{j=2..J} ⟨a_j²⟩(L0). Radial orders share one variance,
    so the cost is one quadrature per radial order ≤ n(J). For L0 = inf this is
    noll_residual(J) · (D/r0)^(5/3).

    Parameters
    ----------
    J : int
        Number of modes removed, ≥ 1.
    diameter_m : float
        Pupil diameter D (m).
    r0_m : float
        Fried parameter (m).
    L0_m : float, default inf
        Outer scale (m).

    Returns
    -------
    float
        Residual variance in rad² (phase at the wavelength of r0).

    Raises
    ------
    ValueError
        For J < 1.
    """
    J = int(J)
    if J < 1:
        raise ValueError("J must be ≥ 1")
    total = piston_removed_variance(diameter_m, r0_m, L0_m)
    per_order: dict[int, float] = {}
    for j in range(2, J + 1):
        n = noll_to_nm(j)[0]
        if n not in per_order:
            per_order[n] = von_karman_zernike_variance(j, diameter_m, r0_m, L0_m)
        total -= per_order[n]
    return float(total)
