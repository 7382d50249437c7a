"""Long-exposure (seeing-limited) PSF theory: exact von Kármán, plus reference constants.

The long-exposure optical transfer function of a telescope through von Kármán turbulence is

    OTF_LE(u) = T(u) · exp(−½ D_φ(u)),   u = λ f  (baseline in metres, f in cycles/rad),

T the telescope OTF (pupil autocorrelation normalised to T(0) = 1, annular pupil of outer
diameter D and central obstruction ε·D, spiders ignored) and D_φ the phase structure function
at λ (:func:`aosim.optics.turbulence.von_karman_structure_function`, with r0 scaled to λ as
λ^(6/5)). Both factors are circularly symmetric, so the PSF is a Hankel transform,

    PSF(θ) = (2π/λ²) ∫_0^{u_max} T(u) e^{−D_φ(u)/2} J0(2π u θ/λ) u du     [sr⁻¹, ∫PSF dΩ = 1],

evaluated by composite Gauss–Legendre quadrature on panels much finer than r0, D and the
J0 period λ/θ (relative accuracy ~1e-10). The peak Strehl is PSF_LE(0)/PSF_diff(0) =
∫ T e^{−D_φ/2} u du / ∫ T u du, and the FWHM solves PSF(θ) = PSF(0)/2 (Brent).

Units: lengths (D, r0, L0, λ, u) in metres, angles in radians unless the name says arcsec,
r0 given at ``r0_wavelength_m`` (500 nm by default).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.integrate
import scipy.optimize
import scipy.special

from aosim.optics.units import RAD_TO_ARCSEC
from aosim.optics.turbulence import r0_at_wavelength, von_karman_structure_function


#: Airy pattern (unobstructed circular pupil), in units of λ/D
AIRY_FWHM = 1.0289939700  # full width at half maximum
AIRY_FIRST_ZERO = 1.2196698912  # first dark ring radius (j_{1,1}/π)
AIRY_SECOND_ZERO = 2.2331305943  # second dark ring radius (j_{1,2}/π)
AIRY_FIRST_MAX = 1.6347  # first bright ring radius
AIRY_EE50 = 0.5348321477  # radius holding 50 % of the energy
AIRY_EE80 = 0.8969421026  # radius holding 80 % of the energy
AIRY_EE_FIRST_ZERO = 0.8377848692  # energy inside the first dark ring
#: Kolmogorov long-exposure FWHM for an infinite telescope, in units of λ/r0
KOLMOGOROV_FWHM = 0.975863

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


# ----------------------------------------------------------------------------- diffraction
def _lens_area(a: float, b: float, d: np.ndarray) -> np.ndarray:
    """Overlap area (m²) of two discs of radii a, b (m) with centres d (m, array) apart."""
    d = np.asarray(d, dtype=np.float64)
    out = np.zeros_like(d)
    if a <= 0 or b <= 0:
        return out
    inside = d <= abs(a - b)
    out[inside] = math.pi * min(a, b) ** 2
    part = (~inside) & (d < a + b)
    dd = d[part]
    ca = np.clip((dd**2 + a * a - b * b) / (2 * dd * a), -1, 1)
    cb = np.clip((dd**2 + b * b - a * a) / (2 * dd * b), -1, 1)
    k = (-dd + a + b) * (dd + a - b) * (dd - a + b) * (dd + a + b)
    out[part] = a * a * np.arccos(ca) + b * b * np.arccos(cb) - 0.5 * np.sqrt(np.maximum(k, 0))
    return out


def telescope_otf(u_m, diameter_m: float, obstruction_ratio: float = 0.0) -> np.ndarray:
    """Return the diffraction OTF T(u) of an annular pupil, T(0) = 1.

    Exact geometric autocorrelation of the annulus (outer radius D/2, inner ε D/2).

    Parameters
    ----------
    u_m : float or array_like of float
        Baselines (m), any shape.
    diameter_m : float
        Outer diameter D (m); inf gives T ≡ 1 (no telescope diffraction).
    obstruction_ratio : float, default 0.0
        Central obstruction ε (diameter / D, dimensionless).

    Returns
    -------
    ndarray of float64, shape of ``u_m``
        T(u), dimensionless.
    """
    u = np.abs(np.asarray(u_m, dtype=np.float64))
    if math.isinf(diameter_m):
        return np.ones_like(u)
    R = diameter_m / 2.0
    r = obstruction_ratio * R
    area = math.pi * (R * R - r * r)
    acf = _lens_area(R, R, u) - 2.0 * _lens_area(R, r, u) + _lens_area(r, r, u)
    return acf / area


def obstructed_airy(theta_ld, obstruction_ratio: float = 0.0) -> np.ndarray:
    """Return the annular-pupil diffraction PSF normalised to 1 at θ = 0.

    I(x) = [2J1(x)/x − ε² 2J1(εx)/(εx)]² / (1 − ε²)², x = π θ D/λ.

    Parameters
    ----------
    theta_ld : float or array_like of float
        Angle θ in units of λ/D, any shape.
    obstruction_ratio : float, default 0.0
        Central obstruction ε (dimensionless).

    Returns
    -------
    ndarray of float64, shape of ``theta_ld``
        I(θ), dimensionless.
    """
    x = np.pi * np.asarray(theta_ld, dtype=np.float64)
    e = obstruction_ratio

    def jinc(z):
        z = np.asarray(z, dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(z == 0, 1.0, 2 * scipy.special.j1(z) / np.where(z == 0, 1, z))

    amp = (jinc(x) - e * e * jinc(e * x)) / (1 - e * e)
    return amp * amp


def obstructed_airy_fwhm(obstruction_ratio: float = 0.0) -> float:
    """Return the FWHM of the annular-pupil diffraction PSF (1.029 λ/D for ε = 0).

    Parameters
    ----------
    obstruction_ratio : float, default 0.0
        Central obstruction ε (dimensionless).

    Returns
    -------
    float
        FWHM in units of λ/D.
    """
    return 2.0 * scipy.optimize.brentq(lambda t: obstructed_airy(t, obstruction_ratio) - 0.5, 0.1, 1.0, xtol=1e-13)


def obstructed_airy_encircled_energy(theta_ld, obstruction_ratio: float = 0.0) -> np.ndarray | float:
    """Return the encircled energy fraction of the annular Airy pattern within radius θ.

    Mahajan's formula: EE = [1 − J0²(x) − J1²(x) + ε²(1 − J0²(εx) − J1²(εx))
    − 4ε ∫_0^x J1(t) J1(εt)/t dt] / (1 − ε²), x = π θ D/λ.

    Parameters
    ----------
    theta_ld : float or array_like of float
        Radius θ in units of λ/D, any shape.
    obstruction_ratio : float, default 0.0
        Central obstruction ε (dimensionless).

    Returns
    -------
    float or ndarray of float64
        Energy fraction (0 … 1): the shape of ``theta_ld``, a float for a scalar θ.
    """
    e = obstruction_ratio
    xs = np.pi * np.atleast_1d(np.asarray(theta_ld, dtype=np.float64))
    j0, j1 = scipy.special.j0, scipy.special.j1
    out = np.empty_like(xs)
    for i, x in enumerate(xs.ravel()):
        v = 1 - j0(x) ** 2 - j1(x) ** 2
        if e > 0:
            v += e * e * (1 - j0(e * x) ** 2 - j1(e * x) ** 2)
            integral = scipy.integrate.quad(lambda t: j1(t) * j1(e * t) / t if t > 0 else 0.0, 0, x, limit=400)[0]
            v -= 4 * e * integral
        out.ravel()[i] = v / (1 - e * e)
    return out if np.ndim(theta_ld) else float(out[0])


# ----------------------------------------------------------------------------- long exposure
class _LongExposure:
    """Quadrature set-up for one (D, ε, λ, r0, L0)."""

    def __init__(self, diameter_m, obstruction_ratio, wavelength_m, r0_m, L0_m, r0_wavelength_m):
        self.D = float(diameter_m)
        self.eps = float(obstruction_ratio)
        self.lam = float(wavelength_m)
        self.r0 = r0_at_wavelength(r0_m, r0_wavelength_m, wavelength_m)
        self.L0 = float(L0_m)
        # integrate until the atmospheric OTF is negligible: e^{−D_φ/2} < e^{−target}, where
        # target = 60, or just below the saturation value σ² = D_φ(∞)/2 for a finite L0 (the
        # constant e^{−σ²} "coherent core" left beyond is then < e^{−25} relative: ignored)
        sat = math.inf if math.isinf(self.L0) else self._sf(1e4 * self.L0) / 2
        target = min(60.0, sat - 1.0)
        if math.isinf(self.D) and target < 25.0:
            raise ValueError(
                "infinite D with weak turbulence (σ² < 26 rad²): the PSF has a "
                "coherent delta core; use a finite diameter"
            )
        u = min(self.r0, self.D)
        while u < self.D and self._sf(u) / 2 < target:
            u *= 1.25
        self.u_max = min(self.D, u)

    def _sf(self, u):
        return float(von_karman_structure_function(u, self.r0, self.L0))

    def nodes(self, theta_max):
        scales = [self.r0, self.u_max]
        if not math.isinf(self.D):
            scales.append(self.D)
        if theta_max > 0:
            scales.append(self.lam / theta_max)
        h = min(scales) / 32.0
        n_panels = int(min(max(64, math.ceil(self.u_max / h)), 400_000))
        edges = np.linspace(0.0, self.u_max, n_panels + 1)
        mid = 0.5 * (edges[1:] + edges[:-1])
        half = 0.5 * (edges[1:] - edges[:-1])
        u = (mid[:, None] + half[:, None] * _GL_X[None, :]).ravel()
        w = (half[:, None] * _GL_W[None, :]).ravel()
        otf = telescope_otf(u, self.D, self.eps) * np.exp(-0.5 * von_karman_structure_function(u, self.r0, self.L0))
        return u, w * otf * u

    def psf(self, theta_rad):
        th = np.atleast_1d(np.asarray(theta_rad, dtype=np.float64))
        u, wu = self.nodes(float(np.max(np.abs(th))))
        out = np.array([np.dot(wu, scipy.special.j0(2 * np.pi * u * t / self.lam)) for t in th.ravel()])
        return (2 * np.pi / self.lam**2) * out.reshape(th.shape)

    def peak(self):
        u, wu = self.nodes(0.0)
        return (2 * np.pi / self.lam**2) * float(wu.sum())

    def diffraction_peak(self):
        # ∫ T(u) 2π u du = pupil area, so PSF_diff(0) = A / λ²
        area = math.pi * (self.D / 2) ** 2 * (1 - self.eps**2)
        return area / self.lam**2

    def fwhm_rad(self):
        p0 = self.peak()
        lo = 0.0
        hi = 0.5 * self.lam / min(self.r0, self.D if not math.isinf(self.D) else self.r0)
        while float(self.psf(hi)[0]) > 0.5 * p0:
            lo, hi = hi, 2 * hi
        return 2 * scipy.optimize.brentq(
            lambda t: float(self.psf(t)[0]) - 0.5 * p0, lo, hi, xtol=1e-12 * hi, rtol=1e-12
        )


def long_exposure_psf(
    theta_rad, diameter_m, obstruction_ratio, wavelength_m, r0_m, L0_m, r0_wavelength_m: float = 500e-9
) -> np.ndarray:
    """Return the exact von Kármán long-exposure PSF, normalised to ∫ PSF dΩ = 1.

    Parameters
    ----------
    theta_rad : float or array_like of float
        Angles from the axis (rad), any shape.
    diameter_m : float
        Telescope diameter D (m); inf gives no telescope diffraction.
    obstruction_ratio : float
        Central obstruction ε (diameter / D, dimensionless).
    wavelength_m : float
        Wavelength λ of the PSF (m).
    r0_m : float
        Fried parameter (m) at ``r0_wavelength_m``.
    L0_m : float
        Outer scale (m); inf gives Kolmogorov.
    r0_wavelength_m : float, default 500e-9
        Wavelength of ``r0_m`` (m).

    Returns
    -------
    ndarray of float64, shape of ``theta_rad``
        PSF in sr⁻¹.

    Raises
    ------
    ValueError
        For an infinite D with weak turbulence (a coherent delta core).
    """
    le = _LongExposure(diameter_m, obstruction_ratio, wavelength_m, r0_m, L0_m, r0_wavelength_m)
    return le.psf(theta_rad)


def long_exposure_otf(
    u_m, diameter_m, obstruction_ratio, wavelength_m, r0_m, L0_m, r0_wavelength_m: float = 500e-9
) -> np.ndarray:
    """Return the long-exposure OTF_LE(u) = T(u) exp(−D_φ(u)/2); OTF(0) = 1.

    Parameters
    ----------
    u_m : float or array_like of float
        Baselines u = λ f (m), any shape.
    diameter_m : float
        Telescope diameter D (m); inf gives no telescope diffraction.
    obstruction_ratio : float
        Central obstruction ε (diameter / D, dimensionless).
    wavelength_m : float
        Wavelength λ of the PSF (m).
    r0_m : float
        Fried parameter (m) at ``r0_wavelength_m``.
    L0_m : float
        Outer scale (m); inf gives Kolmogorov.
    r0_wavelength_m : float, default 500e-9
        Wavelength of ``r0_m`` (m).

    Returns
    -------
    ndarray of float64, shape of ``u_m``
        OTF_LE(u), dimensionless.
    """
    r0 = r0_at_wavelength(r0_m, r0_wavelength_m, wavelength_m)
    return telescope_otf(u_m, diameter_m, obstruction_ratio) * np.exp(
        -0.5 * von_karman_structure_function(u_m, r0, L0_m)
    )


def long_exposure_fwhm_arcsec(
    diameter_m, obstruction_ratio, wavelength_m, r0_m, L0_m, r0_wavelength_m: float = 500e-9
) -> float:
    """Return the FWHM of the exact von Kármán long-exposure PSF (see module docstring).

    Parameters
    ----------
    diameter_m : float
        Telescope diameter D (m); inf gives no telescope diffraction.
    obstruction_ratio : float
        Central obstruction ε (diameter / D, dimensionless).
    wavelength_m : float
        Wavelength λ of the PSF (m).
    r0_m : float
        Fried parameter (m) at ``r0_wavelength_m``.
    L0_m : float
        Outer scale (m); inf gives Kolmogorov.
    r0_wavelength_m : float, default 500e-9
        Wavelength of ``r0_m`` (m).

    Returns
    -------
    float
        FWHM (arcsec).
    """
    le = _LongExposure(diameter_m, obstruction_ratio, wavelength_m, r0_m, L0_m, r0_wavelength_m)
    return le.fwhm_rad() * RAD_TO_ARCSEC


def long_exposure_strehl(
    diameter_m, obstruction_ratio, wavelength_m, r0_m, L0_m, r0_wavelength_m: float = 500e-9
) -> float:
    """Return the peak Strehl of the long-exposure PSF: PSF_LE(0)/PSF_diffraction(0).

    = ∫ T e^{−D_φ/2} u du / ∫ T u du; ≈ (r0/D)² for D ≫ r0 and L0 = inf.

    Parameters
    ----------
    diameter_m : float
        Telescope diameter D (m), finite.
    obstruction_ratio : float
        Central obstruction ε (diameter / D, dimensionless).
    wavelength_m : float
        Wavelength λ of the PSF (m).
    r0_m : float
        Fried parameter (m) at ``r0_wavelength_m``.
    L0_m : float
        Outer scale (m); inf gives Kolmogorov.
    r0_wavelength_m : float, default 500e-9
        Wavelength of ``r0_m`` (m).

    Returns
    -------
    float
        Strehl ratio (dimensionless).

    Raises
    ------
    ValueError
        For an infinite diameter.
    """
    if math.isinf(diameter_m):
        raise ValueError("the Strehl ratio needs a finite diameter")
    le = _LongExposure(diameter_m, obstruction_ratio, wavelength_m, r0_m, L0_m, r0_wavelength_m)
    return le.peak() / le.diffraction_peak()


def kolmogorov_fwhm_arcsec(wavelength_m, r0_m, r0_wavelength_m: float = 500e-9) -> float:
    """Return the seeing FWHM ε0 = 0.976 λ/r0, infinite telescope, L0 = inf (Fried/Dierickx).

    Parameters
    ----------
    wavelength_m : float
        Wavelength λ of the PSF (m).
    r0_m : float
        Fried parameter (m) at ``r0_wavelength_m``.
    r0_wavelength_m : float, default 500e-9
        Wavelength of ``r0_m`` (m).

    Returns
    -------
    float
        ε0 (arcsec).
    """
    r0 = r0_at_wavelength(r0_m, r0_wavelength_m, wavelength_m)
    return KOLMOGOROV_FWHM * wavelength_m / r0 * RAD_TO_ARCSEC


def tokovinin_fwhm_arcsec(wavelength_m, r0_m, L0_m, r0_wavelength_m: float = 500e-9) -> float:
    """Return Tokovinin's (2002, PASP 114, 1156) approximation of the von Kármán seeing FWHM.

    ε_vK ≈ ε0 √(1 − 2.183 (r0/L0)^0.356), r0 at λ, infinite telescope. A fit good to a few %
    for L0/r0 ≳ 20; use it as a cross-check only, the exact value is
    :func:`long_exposure_fwhm_arcsec`.

    Parameters
    ----------
    wavelength_m : float
        Wavelength λ of the PSF (m).
    r0_m : float
        Fried parameter (m) at ``r0_wavelength_m``.
    L0_m : float
        Outer scale (m).
    r0_wavelength_m : float, default 500e-9
        Wavelength of ``r0_m`` (m).

    Returns
    -------
    float
        ε_vK (arcsec).

    Raises
    ------
    ValueError
        When r0/L0 is too large for the formula.
    """
    r0 = r0_at_wavelength(r0_m, r0_wavelength_m, wavelength_m)
    arg = 1.0 - 2.183 * (r0 / L0_m) ** 0.356
    if arg <= 0:
        raise ValueError("Tokovinin's formula is not valid for r0/L0 this large")
    return kolmogorov_fwhm_arcsec(wavelength_m, r0_m, r0_wavelength_m) * math.sqrt(arg)


def sampled_long_exposure_psf(
    pupil, pupil_pixel_scale_m, wavelength_m, r0_m, L0_m, fft_size: int, r0_wavelength_m: float = 500e-9
) -> np.ndarray:
    """Return the expected long-exposure PSF of the *sampled* model.

    What an FFT imager (:class:`services.science.imaging.PSFImager` geometry) averages to over
    infinitely many exact von Kármán screens sampled at the pupil pixels:
    E|F|² = DFT of [pupil autocorrelation(lag) · exp(−D_φ(|lag|·dx)/2)]. Its difference from
    the continuous theory is the discretisation (pupil pixels, periodic PSF) error of the
    simulation, separate from the statistical one.

    Parameters
    ----------
    pupil : ndarray, shape (n, n)
        Pupil transmission (dimensionless).
    pupil_pixel_scale_m : float
        Pupil pixel side dx (m/pixel).
    wavelength_m : float
        Wavelength λ of the PSF (m).
    r0_m : float
        Fried parameter (m) at ``r0_wavelength_m``.
    L0_m : float
        Outer scale (m); inf gives Kolmogorov.
    fft_size : int
        FFT size N ≥ 2n − 1.
    r0_wavelength_m : float, default 500e-9
        Wavelength of ``r0_m`` (m).

    Returns
    -------
    ndarray of float64, shape (N, N)
        The PSF, unit sum, zero frequency at (N//2, N//2).

    Raises
    ------
    ValueError
        For ``fft_size`` < 2n − 1.
    """
    P = np.asarray(pupil, dtype=np.float64)
    n = P.shape[0]
    N = int(fft_size)
    if N < 2 * n - 1:
        raise ValueError("fft_size must be ≥ 2n − 1 for an alias-free autocorrelation")
    F = np.fft.fft2(P, s=(N, N))
    acf = np.fft.ifft2(np.abs(F) ** 2).real  # circular = linear autocorrelation here
    lag = np.fft.fftfreq(N) * N * pupil_pixel_scale_m
    r = np.hypot(lag[:, None], lag[None, :])
    r0 = r0_at_wavelength(r0_m, r0_wavelength_m, wavelength_m)
    otf = acf * np.exp(-0.5 * von_karman_structure_function(r, r0, L0_m))
    psf = np.fft.fftshift(np.fft.fft2(otf).real)  # zero frequency at (N//2, N//2)
    return psf / psf.sum()
