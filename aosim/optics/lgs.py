"""Laser-guide-star geometry: the sodium column seen from each sub-aperture (no I/O, no draws).

Geometry
--------
The laser is launched from ``launch_m`` = r_L = [x, y] (m, in the pupil plane, from the pupil centre,
the axes of :mod:`aosim.optics.pupil`) towards the guide star; the sodium layer scatters light from
heights h (m above the telescope) with relative weights w(h). The WFS is focused at the mean altitude
H (``lgs_altitude_m``: the cone effect of :mod:`aosim.optics.propagation` is computed for a point
source at H). A sub-aperture centred at r_s sees the point of the beam at height h in the direction
(r_L − r_s)/h (+ the guide-star direction, the same for every h), so relative to the point at H its
image is displaced by

    Δθ(h) = (r_L − r_s) · (1/h − 1/H)          (rad, on sky, the slope sign convention)

(≈ (r_s − r_L)(h − H)/H²: a line pointing along the baseline b = r_s − r_L, of length ∝ |b|·Δh/H²;
a lower scatterer appears displaced towards the launch point). The spot of the sub-aperture is its
diffraction / turbulence spot convolved with this line image Σ_h w(h) δ(θ − Δθ(h)); for a Gaussian
profile of rms σ_h the line's rms length is |b| σ_h / H² to first order in σ_h/H.

Neglected: the defocus of the sub-aperture on scatterers at h ≠ H (a blur ≈ d·|1/h − 1/H|, d the
sub-aperture size: smaller than the elongation by d/|b|), the upward path of the laser (uplink
turbulence, the spot size on the sodium layer) and the intensity fall-off 1/h² across the layer
(put it in the weights if wanted).

Fourier kernels (:func:`elongation_kernels`): on the periodic spot grid of
:class:`aosim.optics.shack_hartmann.ShackHartmann` (N samples over the period Λ, an intensity that is a
trigonometric polynomial of degree < N/2), convolving with the line image is exact in the Fourier domain:
the DFT coefficient of frequency m/Λ is multiplied by K̂(m/Λ) = Σ_h w(h) exp(−2πi m·Δθ(h)/Λ).
"""

from __future__ import annotations

import numpy as np

#: a Gaussian profile is sampled over ±GAUSS_HALF_WIDTH_SIGMA σ_h (variance lost: 0.1 %)
GAUSS_HALF_WIDTH_SIGMA = 4.0
FWHM_TO_SIGMA = 1.0 / (2.0 * np.sqrt(2.0 * np.log(2.0)))


def sodium_profile(
    altitude_m: float,
    thickness_m: float = 0.0,
    heights_m=None,
    weights=None,
    n_samples: int = 0,
    max_angle_step_rad: float | None = None,
    max_baseline_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Sample the sodium profile as discrete scatterers.

    Parameters
    ----------
    altitude_m : float
        Mean altitude H (m) of a Gaussian profile (ignored when ``heights_m`` is given).
    thickness_m : float, default 0.0
        FWHM (m) of a Gaussian profile centred on H; 0 with no ``heights_m``: one scatterer at H
        (no elongation).
    heights_m : array_like of float, shape (K,), optional
        An explicit profile's heights (m, all > 0).
    weights : array_like of float, shape (K,), optional
        The explicit profile's weights (≥ 0, not all 0; normalised here). Default: equal.
    n_samples : int, default 0
        Samples of the Gaussian over ±4 σ_h; 0 chooses them so that the angular step of the
        longest line, max_baseline_m · δh / H², is at most ``max_angle_step_rad`` (rad), and at
        least 21 (made odd: one sample at H).
    max_angle_step_rad : float, optional
        See ``n_samples`` (rad).
    max_baseline_m : float, default 0.0
        See ``n_samples`` (m).

    Returns
    -------
    heights : ndarray of float64, shape (K,)
        Scatterer heights (m above the telescope).
    weights : ndarray of float64, shape (K,)
        Relative weights, Σ = 1.

    Raises
    ------
    ValueError
        For mismatched heights and weights, a height ≤ 0, negative or all-zero weights,
        ``altitude_m`` ≤ 0, or a Gaussian reaching the ground at ±4σ.
    """
    if heights_m is not None and len(heights_m):
        h = np.asarray(heights_m, dtype=np.float64).ravel()
        w = np.ones_like(h) if weights is None or not len(weights) else np.asarray(weights, dtype=np.float64).ravel()
        if w.shape != h.shape:
            raise ValueError(f"sodium_weights: expected {h.size} weights (one per height), got {w.size}")
        if np.any(h <= 0) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError("sodium_heights_m must be > 0 and sodium_weights ≥ 0, not all 0")
        return h, w / w.sum()
    H = float(altitude_m)
    if not H > 0:
        raise ValueError(f"lgs_altitude_m: a sodium profile needs a mean altitude > 0, got {H}")
    if not thickness_m > 0:
        return np.array([H]), np.array([1.0])
    sig = float(thickness_m) * FWHM_TO_SIGMA
    if not sig * GAUSS_HALF_WIDTH_SIGMA < H:
        raise ValueError(f"sodium_thickness_m: {thickness_m} m reaches the ground at ±4σ (H = {H} m)")
    K = int(n_samples)
    if K <= 0:
        K = 21
        if max_angle_step_rad and max_baseline_m > 0:
            step_h = max_angle_step_rad * H * H / max_baseline_m
            K = max(K, int(np.ceil(2 * GAUSS_HALF_WIDTH_SIGMA * sig / step_h)) + 1)
        K += 1 - K % 2  # odd: one sample at H
    z = np.linspace(-GAUSS_HALF_WIDTH_SIGMA, GAUSS_HALF_WIDTH_SIGMA, K)
    w = np.exp(-0.5 * z * z)
    return H + sig * z, w / w.sum()


def line_image_offsets(subap_centres_m: np.ndarray, launch_m, heights_m: np.ndarray, altitude_m: float) -> np.ndarray:
    """Return the line-image offsets Δθ(h) = (r_L − r_s)(1/h − 1/H) of each sub-aperture.

    Parameters
    ----------
    subap_centres_m : ndarray of float, shape (B, 2)
        Sub-aperture centres r_s, [x, y] (m) in the pupil.
    launch_m : array_like of float, shape (2,)
        Launch position r_L, [x, y] (m).
    heights_m : ndarray of float, shape (K,)
        Scatterer heights h (m).
    altitude_m : float
        Focus altitude H (m).

    Returns
    -------
    ndarray of float64, shape (B, K, 2)
        Δθ as [x, y] (rad, on sky).
    """
    rs = np.asarray(subap_centres_m, dtype=np.float64).reshape(-1, 2)
    base = np.asarray(launch_m, dtype=np.float64).reshape(1, 2) - rs  # r_L − r_s, (B, 2)
    g = 1.0 / np.asarray(heights_m, dtype=np.float64) - 1.0 / float(altitude_m)  # (K,) 1/m
    return base[:, None, :] * g[None, :, None]


def line_image_moments(offsets_rad: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the weighted mean and covariance of line images.

    Parameters
    ----------
    offsets_rad : ndarray of float, shape (B, K, 2)
        Line-image offsets [x, y] (rad).
    weights : ndarray of float, shape (K,)
        Weights, Σ = 1.

    Returns
    -------
    mean : ndarray of float64, shape (B, 2)
        Weighted mean offset (rad).
    covariance : ndarray of float64, shape (B, 2, 2)
        Weighted covariance (rad²).
    """
    w = np.asarray(weights, dtype=np.float64)
    mean = np.einsum("k,bki->bi", w, offsets_rad)
    d = offsets_rad - mean[:, None, :]
    return mean, np.einsum("k,bki,bkj->bij", w, d, d)


def elongation_kernels(offsets_rad: np.ndarray, weights: np.ndarray, N: int, period_rad: float) -> np.ndarray:
    """Return the Fourier kernels of the line images on the real-FFT grid of an (N, N) periodic spot.

    K̂_b[my, mx] = Σ_k w_k exp(−2πi (my·Δθy + mx·Δθx)/Λ), my the signed FFT index, mx ≥ 0 (rows y,
    columns x). Computed as one batched product of the separable factors
    (B, N, K) @ (B, K, N//2 + 1).

    Parameters
    ----------
    offsets_rad : ndarray of float, shape (B, K, 2)
        Line-image offsets [x, y] (rad).
    weights : ndarray of float, shape (K,)
        Weights, Σ = 1.
    N : int
        Samples across the spot grid.
    period_rad : float
        Period Λ of the spot in both axes (rad).

    Returns
    -------
    ndarray of complex64, shape (B, N, N//2 + 1)
        K̂_b per sub-aperture.
    """
    N = int(N)
    my = np.fft.fftfreq(N) * N
    mx = np.fft.rfftfreq(N) * N
    a = -2j * np.pi / float(period_rad)
    ey = np.exp(a * offsets_rad[:, :, 1][:, None, :] * my[None, :, None])  # (B, N, K)
    ex = np.exp(a * offsets_rad[:, :, 0][:, :, None] * mx[None, None, :])  # (B, K, Nx)
    ex *= np.asarray(weights, dtype=np.float64)[None, :, None]
    return (ey @ ex).astype(np.complex64)


def period_problem(
    offsets_rad: np.ndarray,
    weights: np.ndarray,
    wavelength_m: float,
    subap_pitch_m: float,
    field_of_view_rad: float,
    period_rad: float,
    phase_oversampling: int,
) -> str | None:
    """Say why line images would wrap onto the detector, or return None.

    The periodic spot model (period Λ = ``period_rad``, detector field P·s = ``field_of_view_rad``) needs
    max |Δθ| + λ/d ≤ Λ − min(P·s, Λ)/2 over the profile samples of weight ≥ 1 % of the largest, so light
    pushed past the field stop never re-enters the detector from the other side. The message names
    ``phase_oversampling`` and the value that would do (Λ grows with it).

    Parameters
    ----------
    offsets_rad : ndarray of float, shape (B, K, 2)
        Line-image offsets [x, y] (rad).
    weights : ndarray of float, shape (K,)
        Profile weights.
    wavelength_m : float
        WFS wavelength λ (m).
    subap_pitch_m : float
        Sub-aperture side d (m).
    field_of_view_rad : float
        Detector field P·s (rad).
    period_rad : float
        Spot period Λ (rad).
    phase_oversampling : int
        The sensor's phase oversampling, named in the message.

    Returns
    -------
    str or None
        The message, or None when nothing wraps.
    """
    w = np.asarray(weights, dtype=np.float64)
    seen = w >= 0.01 * w.max()
    reach = float(np.abs(offsets_rad[:, seen, :]).max()) + wavelength_m / subap_pitch_m
    room = period_rad - min(field_of_view_rad, period_rad) / 2.0
    if reach <= room:
        return None
    need = int(np.ceil(phase_oversampling * (reach + field_of_view_rad / 2.0) / period_rad))
    arcsec = 180.0 / np.pi * 3600.0
    return (
        f'phase_oversampling: the sodium line image reaches {reach * arcsec:.2f}" from the spot centre, beyond '
        f'the {room * arcsec:.2f}" that the spot period λu/dx = {period_rad * arcsec:.2f}" leaves clear; '
        f"expected phase_oversampling ≥ {need} (or a finer pupil, or a thinner profile)"
    )


class SodiumColumn:
    """A laser guide star's sodium column and launch point, the elongation input of a Shack-Hartmann.

    Parameters
    ----------
    altitude_m : float
        Mean altitude H (m) where the WFS is focused (and the cone effect is computed).
    thickness_m : float, default 0.0
        FWHM (m) of a Gaussian profile centred on H (0: thin; ignored with ``heights_m``).
    heights_m : array_like of float, shape (K,), optional
        Explicit profile heights (m).
    weights : array_like of float, shape (K,), optional
        Explicit profile relative weights.
    launch_m : array_like of float, shape (2,), default (0.0, 0.0)
        Launch position [x, y] (m) in the pupil, from its centre ([0, 0]: central launch).

    Attributes
    ----------
    elongated : bool
        False for a thin layer at H (then a sensor skips the convolution entirely).

    Raises
    ------
    ValueError
        For ``altitude_m`` ≤ 0 or an invalid profile (see :func:`sodium_profile`).
    """

    def __init__(self, altitude_m: float, thickness_m: float = 0.0, heights_m=None, weights=None, launch_m=(0.0, 0.0)):
        self.altitude_m = float(altitude_m)
        if not self.altitude_m > 0:
            raise ValueError(f"lgs_altitude_m: spot elongation needs a laser guide star altitude > 0, got {altitude_m}")
        self.thickness_m = float(thickness_m)
        self.heights_m = None if heights_m is None or not len(heights_m) else np.asarray(heights_m, np.float64)
        self.weights = None if weights is None or not len(weights) else np.asarray(weights, np.float64)
        self.launch_m = np.asarray(launch_m, dtype=np.float64).reshape(2)
        sodium_profile(self.altitude_m, self.thickness_m, self.heights_m, self.weights)  # checks
        self.elongated = self.thickness_m > 0 or (
            self.heights_m is not None and not np.all(self.heights_m == self.altitude_m)
        )

    def profile(self, max_angle_step_rad: float | None = None, max_baseline_m: float = 0.0):
        """Sample the profile as :func:`sodium_profile` does.

        Parameters
        ----------
        max_angle_step_rad : float, optional
            Largest angular step of the longest line (rad).
        max_baseline_m : float, default 0.0
            Longest baseline (m).

        Returns
        -------
        heights : ndarray of float64, shape (K,)
            Scatterer heights (m).
        weights : ndarray of float64, shape (K,)
            Relative weights, Σ = 1.
        """
        return sodium_profile(
            self.altitude_m,
            self.thickness_m,
            self.heights_m,
            self.weights,
            max_angle_step_rad=max_angle_step_rad,
            max_baseline_m=max_baseline_m,
        )

    def offsets(self, subap_centres_m: np.ndarray, max_angle_step_rad: float | None = None):
        """Return the line images of sub-apertures (see :func:`line_image_offsets`).

        Parameters
        ----------
        subap_centres_m : ndarray of float, shape (B, 2)
            Sub-aperture centres [x, y] (m).
        max_angle_step_rad : float, optional
            The Gaussian is sampled with an angular step ≤ this (rad) on the longest baseline.

        Returns
        -------
        offsets : ndarray of float64, shape (B, K, 2)
            Line-image offsets [x, y] (rad).
        weights : ndarray of float64, shape (K,)
            Relative weights, Σ = 1.
        """
        base = np.hypot(*(np.asarray(subap_centres_m, np.float64).reshape(-1, 2) - self.launch_m).T).max()
        h, w = self.profile(max_angle_step_rad, float(base))
        return line_image_offsets(subap_centres_m, self.launch_m, h, self.altitude_m), w
