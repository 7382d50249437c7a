"""Von Kármán turbulence statistics (theory only: no random draws, no I/O).

Conventions: r0 in metres at the wavelength where the phase is expressed, L0 (outer scale)
in metres, separations in metres, phase in radians; structure functions in rad².
r0 scales with wavelength as λ^(6/5); optical path difference (OPD, metres) does not scale.
"""

from __future__ import annotations

import functools

import numpy as np

# scipy.special is imported when first used, not with this module: validating a manifest imports the
# stages' modules, which import this one, and needs none of scipy (docs/startup.md)


@functools.cache
def _vk_constants() -> tuple[float, float]:
    """Return the two dimensionless constants of the von Kármán functions.

    (prefactor of the von Kármán structure function, 2^(1/6) Γ(11/6) / π^(8/3) · (24/5 Γ(6/5))^(5/6);
    lim x→0 of x^(5/6) K_{5/6}(x) = 2^(-1/6) Γ(5/6)), dimensionless.
    """
    from scipy.special import gamma

    return (
        2 ** (1 / 6) * gamma(11 / 6) / np.pi ** (8 / 3) * (24 / 5 * gamma(6 / 5)) ** (5 / 6),
        2 ** (-1 / 6) * gamma(5 / 6),
    )


def r0_at_wavelength(r0_m: float, r0_wavelength_m: float, wavelength_m: float) -> float:
    """Return the Fried parameter at ``wavelength_m`` given its value ``r0_m`` at ``r0_wavelength_m``.

    Parameters
    ----------
    r0_m : float
        Fried parameter (m) at ``r0_wavelength_m``.
    r0_wavelength_m : float
        Wavelength of ``r0_m`` (m).
    wavelength_m : float
        Wavelength wanted (m).

    Returns
    -------
    float
        Fried parameter (m) at ``wavelength_m``, scaled as λ^(6/5).
    """
    return float(r0_m * (wavelength_m / r0_wavelength_m) ** (6 / 5))


def von_karman_covariance(r_m, r0_m: float, L0_m: float):
    """Return the von Kármán phase covariance B(r); finite L0 only.

    Parameters
    ----------
    r_m : float or array_like of float
        Separations (m), any shape.
    r0_m : float
        Fried parameter (m) at the wavelength of the phase.
    L0_m : float
        Outer scale (m), finite.

    Returns
    -------
    ndarray of float64, same shape as ``r_m``
        B(r) in rad².
    """
    from scipy.special import kv

    _VK_PREFACTOR, _XK0 = _vk_constants()
    r = np.asarray(r_m, dtype=float)
    x = 2 * np.pi * np.abs(r) / L0_m
    scale = 0.5 * _VK_PREFACTOR * (L0_m / r0_m) ** (5 / 3)
    with np.errstate(invalid="ignore"):
        xk = np.where(x > 0, x ** (5 / 6) * kv(5 / 6, np.where(x > 0, x, 1.0)), _XK0)
    return scale * xk


def von_karman_structure_function(r_m, r0_m: float, L0_m: float = np.inf):
    """Return the von Kármán phase structure function D(r).

    Parameters
    ----------
    r_m : float or array_like of float
        Separations (m), any shape.
    r0_m : float
        Fried parameter (m) at the wavelength of the phase.
    L0_m : float, default inf
        Outer scale (m); inf gives Kolmogorov's 6.88 (r/r0)^(5/3).

    Returns
    -------
    ndarray of float64, same shape as ``r_m``
        D(r) in rad².
    """
    r = np.abs(np.asarray(r_m, dtype=float))
    if not np.isfinite(L0_m):
        return 6.883877 * (r / r0_m) ** (5 / 3)
    from scipy.special import kv

    _VK_PREFACTOR, _XK0 = _vk_constants()
    x = 2 * np.pi * r / L0_m
    with np.errstate(invalid="ignore"):
        xk = np.where(x > 0, x ** (5 / 6) * kv(5 / 6, np.where(x > 0, x, 1.0)), _XK0)
    return _VK_PREFACTOR * (L0_m / r0_m) ** (5 / 3) * (_XK0 - xk)


def von_karman_psd(f_per_m, r0_m: float, L0_m: float = np.inf):
    """Return the von Kármán phase power spectral density Φ(f).

    Parameters
    ----------
    f_per_m : float or array_like of float
        Spatial frequency (cycles/m), any shape.
    r0_m : float
        Fried parameter (m) at the wavelength of the phase.
    L0_m : float, default inf
        Outer scale (m); inf gives Kolmogorov.

    Returns
    -------
    ndarray of float64, same shape as ``f_per_m``
        Φ(f) in rad² m².
    """
    f = np.asarray(f_per_m, dtype=float)
    return 0.022896 * r0_m ** (-5 / 3) * (f**2 + (1.0 / L0_m) ** 2) ** (-11 / 6)


#: Phase PSD prefactor used by :func:`von_karman_psd` (rad² m² · m^(5/3)).
_PSD_PREFACTOR = 0.022896


def _one_minus_airy_sq(x):
    """Piston filter 1 − [2 J1(x)/x]² for x = π D f (dimensionless, any shape), series near 0."""
    from scipy.special import j1

    x = np.asarray(x, dtype=float)
    small = np.abs(x) < 1e-3
    xs = np.where(small, 1.0, x)
    exact = 1.0 - (2.0 * j1(xs) / xs) ** 2
    series = x**2 / 4.0 - 5.0 * x**4 / 192.0
    return np.where(small, series, exact)


def piston_removed_variance(D_m: float, r0_m: float, L0_m: float = np.inf) -> float:
    """Return the piston-removed phase variance over a circular pupil.

    Parameters
    ----------
    D_m : float
        Pupil diameter (m).
    r0_m : float
        Fried parameter (m) at the wavelength of the phase.
    L0_m : float, default inf
        Outer scale (m); ``np.inf`` gives Kolmogorov, where σ² → 1.0299 (D/r0)^(5/3) (Noll 1976).

    Returns
    -------
    float
        σ² in rad².

    Notes
    -----
    σ² = ∫₀^∞ Φ(f) · (1 − [2 J1(π D f)/(π D f)]²) · 2π f df, with Φ the von Kármán phase PSD of
    :func:`von_karman_psd`. Evaluated by adaptive quadrature in x = π D f: on [0, 1] with x = t³
    (removes the integrable x^(-2/3) singularity of the Kolmogorov case), on [1, X] piecewise,
    and the tail x > X = 10⁴ in closed form with the filter set to 1 (neglected term < 10⁻¹²
    relative).
    """
    from scipy.integrate import quad

    inv_L0_sq = 0.0 if not np.isfinite(L0_m) else (1.0 / L0_m) ** 2
    scale = 2 * np.pi * _PSD_PREFACTOR * r0_m ** (-5 / 3) / (np.pi * D_m)

    def g(x):
        f = x / (np.pi * D_m)
        return scale * f * (f * f + inv_L0_sq) ** (-11 / 6) * float(_one_minus_airy_sq(x))

    head, _ = quad(lambda t: g(t**3) * 3 * t * t, 0.0, 1.0, epsabs=0.0, epsrel=1e-10, limit=200)
    edges = np.concatenate([np.geomspace(1.0, 100.0, 9), np.geomspace(100.0, 1e4, 5)[1:]])
    body = 0.0
    for lo, hi in zip(edges[:-1], edges[1:]):
        body += quad(g, lo, hi, epsabs=0.0, epsrel=1e-11, limit=1000)[0]
    F = edges[-1] / (np.pi * D_m)
    # ∫_F^∞ 2π f Φ df = 2π c r0^(-5/3) · (3/5) (F² + L0^-2)^(-5/6)
    tail = 2 * np.pi * _PSD_PREFACTOR * r0_m ** (-5 / 3) * 0.6 * (F * F + inv_L0_sq) ** (-5 / 6)
    return float(head + body + tail)
