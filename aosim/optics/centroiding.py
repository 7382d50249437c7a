"""Shack-Hartmann spot centroiding, vectorised over sub-apertures (no I/O, no random draws).

Conventions
-----------
* ``images`` is a float (B, P, P) stack of spot images (B sub-apertures, P × P detector pixels;
  row = y, column = x), in any linear unit (photons or e⁻).
* Centroids are in detector pixels, measured from the image centre ((P − 1)/2, (P − 1)/2), as
  an array (B, 2) of [cx, cy] (cx along +x = increasing column, cy along +y = increasing row).
  Multiply by the pixel scale (rad/pixel) to get radians on sky.
* A spot whose (thresholded / weighted) total is ≤ 0 — no flux, or read noise only — gets
  centroid 0 (no NaN, no warning).

Estimators
----------
* CoG: c = Σ x·I / Σ I.
* Thresholded CoG: I' = max(I − t, 0), then CoG of I'. ``mode="relative"``: t = threshold ×
  (each spot's own maximum), threshold dimensionless in [0, 1); ``mode="absolute"``: t =
  threshold in the images' unit (e⁻ for detector frames), the same for every spot.
* Weighted CoG: c = Σ x·W·I / Σ W·I with a Gaussian weight W of FWHM ``fwhm_px`` pixels centred
  on each sub-aperture's reference position. Its gain is < 1 (≈ σ_W²/(σ_W² + σ_spot²) for a
  Gaussian spot of rms width σ_spot): it is not corrected here; an interaction matrix
  measured with the same centroider absorbs it.

All sums are done as one matrix product (B, P²) @ (P², 3) against the fixed columns [1, x, y].
"""

from __future__ import annotations

import numpy as np

FWHM_TO_SIGMA = 1.0 / (2.0 * np.sqrt(2.0 * np.log(2.0)))


def pixel_coordinates(P: int) -> np.ndarray:
    """Return pixel-centre coordinates from the image centre.

    Parameters
    ----------
    P : int
        Pixels across the image.

    Returns
    -------
    ndarray of float64, shape (P,)
        k − (P − 1)/2 for k = 0 … P − 1 (pixels).
    """
    return np.arange(P, dtype=np.float64) - (P - 1) / 2.0


def moment_matrix(P: int, dtype=np.float32) -> np.ndarray:
    """Return the matrix whose columns are 1, x, y at each pixel of a flattened (P, P) image.

    Parameters
    ----------
    P : int
        Pixels across the image.
    dtype : numpy dtype, default numpy.float32
        dtype of the result.

    Returns
    -------
    ndarray of ``dtype``, shape (P², 3)
        Columns 1, x, y (pixels from the image centre), rows in row-major pixel order.
    """
    c = pixel_coordinates(P)
    y, x = np.meshgrid(c, c, indexing="ij")
    return np.stack([np.ones(P * P), x.ravel(), y.ravel()], axis=1).astype(dtype)


def _ratio(sums: np.ndarray, out: np.ndarray) -> np.ndarray:
    """out[:, 0:2] = sums[:, 1:3] / sums[:, 0] where sums[:, 0] > 0, else 0."""
    s0 = sums[:, 0:1]
    out[...] = 0
    np.divide(sums[:, 1:3], s0, out=out, where=s0 > 0)
    return out


def gaussian_weights(P: int, fwhm_px: float, centres_px: np.ndarray) -> np.ndarray:
    """Return Gaussian weights of peak 1, one per spot.

    Parameters
    ----------
    P : int
        Pixels across each image.
    fwhm_px : float
        FWHM of the Gaussian (pixels).
    centres_px : ndarray of float, shape (B, 2)
        Centres [cx, cy] in pixels from the image centre.

    Returns
    -------
    ndarray of float32, shape (B, P, P)
        The weights, row = y.
    """
    c = pixel_coordinates(P)
    centres_px = np.asarray(centres_px, dtype=np.float64).reshape(-1, 2)
    s2 = 2.0 * (float(fwhm_px) * FWHM_TO_SIGMA) ** 2
    wx = np.exp(-((c[None, :] - centres_px[:, 0:1]) ** 2) / s2)  # (B, P)
    wy = np.exp(-((c[None, :] - centres_px[:, 1:2]) ** 2) / s2)
    return (wy[:, :, None] * wx[:, None, :]).astype(np.float32)


def cog(images: np.ndarray) -> np.ndarray:
    """Return the centre of gravity of each spot (see module doc).

    Parameters
    ----------
    images : ndarray, shape (B, P, P)
        Spot images, any linear unit.

    Returns
    -------
    ndarray of float64, shape (B, 2)
        [cx, cy] in pixels from the image centre; 0 for a spot of total ≤ 0.
    """
    images = np.asarray(images)
    B, P = images.shape[0], images.shape[-1]
    sums = images.reshape(B, P * P).astype(np.float64) @ moment_matrix(P, np.float64)
    return _ratio(sums, np.empty((B, 2)))


def thresholded_cog(images: np.ndarray, threshold: float, mode: str = "relative") -> np.ndarray:
    """Return the thresholded CoG: the CoG of max(I − t, 0), t per ``mode`` (see module doc).

    Parameters
    ----------
    images : ndarray, shape (B, P, P)
        Spot images, any linear unit.
    threshold : float
        ``"relative"``: dimensionless fraction of each spot's maximum; ``"absolute"``: a level in
        the images' unit. threshold = 0 is the plain CoG.
    mode : {"relative", "absolute"}, default "relative"
        ``"relative"`` → t = threshold·max(I) per spot, ``"absolute"`` → t = threshold.

    Returns
    -------
    ndarray of float64, shape (B, 2)
        [cx, cy] in pixels from the image centre.

    Raises
    ------
    ValueError
        For an unknown ``mode``.
    """
    images = np.asarray(images, dtype=np.float64)
    t = _threshold_levels(images, threshold, mode)
    return cog(np.maximum(images - t, 0.0))


def weighted_cog(images: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Return the weighted CoG Σ x W I / Σ W I.

    Parameters
    ----------
    images : ndarray, shape (B, P, P)
        Spot images, any linear unit.
    weights : ndarray, shape (B, P, P) or (P, P)
        Weights W (dimensionless).

    Returns
    -------
    ndarray of float64, shape (B, 2)
        [cx, cy] in pixels from the image centre.
    """
    images = np.asarray(images, dtype=np.float64)
    return cog(images * np.asarray(weights, dtype=np.float64))


def _threshold_levels(images, threshold, mode):
    if mode == "relative":
        return float(threshold) * images.max(axis=(1, 2), keepdims=True)
    if mode == "absolute":
        return float(threshold)
    raise ValueError(f"threshold mode must be 'relative' or 'absolute', got {mode!r}")


class Centroider:
    """Preallocated, vectorised centroider for a fixed stack shape (B, P, P), float32 hot path.

    ``__call__(images)`` returns float32 (B, 2) centroids in pixels, overwritten each call;
    the sums are accumulated in float32 by a single (B, P²) @ (P², 3) product.

    Parameters
    ----------
    n_spots : int
        B, number of sub-apertures.
    P : int
        Detector pixels per sub-aperture side.
    method : {"cog", "tcog", "wcog"}, default "cog"
        ``"cog"``, ``"tcog"`` (thresholded) or ``"wcog"`` (Gaussian-weighted).
    threshold : float, default 0.0
        For "tcog": dimensionless fraction of each spot's max (``threshold_mode="relative"``) or
        a level in the images' unit, e⁻ (``"absolute"``).
    threshold_mode : {"relative", "absolute"}, default "relative"
        How ``threshold`` is read.
    weights_fwhm_px : float, optional
        For "wcog" (required, > 0): FWHM of the Gaussian weight (pixels).
    centres_px : ndarray of float, shape (B, 2), optional
        Weight centres [cx, cy] (pixels from the image centre); default 0. :meth:`set_centres`
        changes them (the WFS puts the reference spot positions there).
    blocks : list of (int, int), optional
        [(start, stop), …] ranges of spots covering 0 … B, summed by one product each instead of
        one for the whole stack. A float32 GEMM's result for a row depends on the matrix's
        height (the BLAS picks its kernels by size), so a sensor passes its rows of
        sub-apertures here: a sensor holding only some of those rows (a shard) then computes
        their centroids bit for bit as the whole sensor does.

    Raises
    ------
    ValueError
        For an unknown ``method`` or ``threshold_mode``, "wcog" without ``weights_fwhm_px`` > 0,
        or ``blocks`` that do not cover the B spots.
    """

    def __init__(
        self,
        n_spots: int,
        P: int,
        method: str = "cog",
        threshold: float = 0.0,
        threshold_mode: str = "relative",
        weights_fwhm_px: float | None = None,
        centres_px: np.ndarray | None = None,
        blocks: list[tuple[int, int]] | None = None,
    ):
        if method not in ("cog", "tcog", "wcog"):
            raise ValueError(f"centroider must be 'cog', 'tcog' or 'wcog', got {method!r}")
        if threshold_mode not in ("relative", "absolute"):
            raise ValueError(f"threshold_mode must be 'relative' or 'absolute', got {threshold_mode!r}")
        if method == "wcog" and not (weights_fwhm_px is not None and weights_fwhm_px > 0):
            raise ValueError("centroider 'wcog' needs weights_fwhm_px > 0")
        self.n_spots, self.P = int(n_spots), int(P)
        self.method = method
        self.threshold = float(threshold)
        self.threshold_mode = threshold_mode
        self.weights_fwhm_px = None if weights_fwhm_px is None else float(weights_fwhm_px)
        B, P = self.n_spots, self.P
        self._M = moment_matrix(P, np.float32)
        self._work = np.empty((B, P, P), dtype=np.float32)
        self._max = np.empty((B, 1, 1), dtype=np.float32)
        self._sums = np.empty((B, 3), dtype=np.float32)
        self._out = np.empty((B, 2), dtype=np.float32)
        self.blocks = [(0, B)] if blocks is None else [(int(a), int(b)) for a, b in blocks]
        if sum(b - a for a, b in self.blocks) != B or any(b <= a for a, b in self.blocks):
            raise ValueError(f"blocks must be non-empty ranges covering the {B} spots, got {blocks}")
        self.weights: np.ndarray | None = None  # (B, P, P) for "wcog", set by set_centres
        self.set_centres(np.zeros((B, 2)) if centres_px is None else centres_px)

    def set_centres(self, centres_px: np.ndarray) -> None:
        """Centre the "wcog" weights on ``centres_px``.

        Parameters
        ----------
        centres_px : ndarray of float, shape (B, 2)
            [cx, cy] in pixels from the image centre.
        """
        self.centres_px = np.array(centres_px, dtype=np.float64).reshape(self.n_spots, 2)
        if self.method == "wcog":
            assert self.weights_fwhm_px is not None  # __init__ refuses "wcog" without it
            self.weights = gaussian_weights(self.P, self.weights_fwhm_px, self.centres_px)

    def __call__(self, images: np.ndarray) -> np.ndarray:
        """Return the centroids of ``images``.

        Parameters
        ----------
        images : ndarray of float32, shape (B, P, P)
            Spot images, any linear unit.

        Returns
        -------
        ndarray of float32, shape (B, 2)
            [cx, cy] in pixels from the image centre, overwritten by the next call.
        """
        B, P = self.n_spots, self.P
        if self.method == "cog":
            src = images
        elif self.method == "tcog":
            src = self._work
            if self.threshold_mode == "relative":
                np.max(images, axis=(1, 2), keepdims=True, out=self._max)
                self._max *= np.float32(self.threshold)
                np.subtract(images, self._max, out=src)
            else:
                np.subtract(images, np.float32(self.threshold), out=src)
            np.maximum(src, np.float32(0.0), out=src)
        else:
            src = self._work
            assert self.weights is not None  # "wcog": set by set_centres
            np.multiply(images, self.weights, out=src)
        flat = src.reshape(B, P * P)
        for a, b in self.blocks:
            np.matmul(flat[a:b], self._M, out=self._sums[a:b])
        return _ratio(self._sums, self._out)
