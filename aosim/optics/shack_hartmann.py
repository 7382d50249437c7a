"""Shack-Hartmann wavefront sensor physics: diffraction spots, exact detector pixels, slopes.

Geometry
--------
Pupil (n, n) at pixel scale dx (m), row = y, column = x; ``n_subaps`` across, p = n/n_subaps
phase pixels per sub-aperture, sub-aperture (i, j) = rows i·p … (i+1)·p − 1, columns
j·p … (j+1)·p − 1, pitch d = p·dx. Valid: mean pupil transmission over the sub-aperture
≥ ``valid_threshold``. Valid sub-apertures are numbered in row-major (i, then j) order; the
slope vector is [sx of every valid sub-aperture …, sy of every valid sub-aperture …], shape
(2·n_valid,), radians of spot displacement on sky (= mean OPD gradient, PSFImager sign: an
OPD slope dOPD/dx = α moves the spot by +α towards higher column index).

Spot model and exact detector sampling ("trigonometric interpolation + exact pixel integral")
-------------------------------------------------------------------------------------------
The field of sub-aperture b is a_b[r, c] = A·exp(i 2π OPD/λ) at its p′ × p′ phase samples
(p′ = u·p with the optional phase oversampling u, sample spacing dx′ = dx/u). Its far field
E(θ) = Σ a e^{−2πi θ·x/λ} gives an intensity I(θ) = |E(θ)|² that is a 2-D trigonometric
polynomial with spatial frequencies m·dx′/λ, |m| ≤ p′ − 1 (the autocorrelation lags of a),
periodic with period Λ = λ/dx′ (the replica spacing of the sampled pupil). Hence:

1. one zero-padded FFT of size N = 2p′ (≥ 2p′ − 1 samples per period: no aliasing of I)
   gives I exactly at θ_j = j·Λ/N (batched, deterministic pyFFTW plans, two 1-D passes that
   skip the zero-padded rows);
2. the trigonometric interpolation kernel L(φ) = (1/N)[1 + 2 Σ_{m=1}^{p′−1} cos(2π m φ/Λ)]
   reconstructs I(θ) = Σ_j I_j L(θ − θ_j) exactly (separably in x and y), so the integral of
   I over detector pixel c, [θ_c − s/2, θ_c + s/2] with θ_c = (c − (P − 1)/2)·s, is the
   closed form W[c, j] = ∫ L(θ − θ_j) dθ, and the pixel image is  W · I_b · Wᵀ  (two real
   matrix products, batched over sub-apertures as single GEMMs).

So the detector pixel scale s is arbitrary and exact (no rounding of λ/(N dx) onto the
pixel grid, no sub-pixel quadrature): the only error is float32 rounding (relative ~1e-6 of
the peak pixel; checked in the tests against a brute-force float64 integration).

Aliasing / field stop: the sampled-pupil intensity repeats every Λ = λ/dx′. The pixel
integrals are restricted to one period, |θ| ≤ Λ/2 (a field stop of width Λ), so no light is
counted twice; when the detector field P·s exceeds Λ the outer edge of the edge pixels sees
nothing and spot light beyond ±Λ/2 re-enters from the opposite side (the usual periodic
aliasing of FFT Shack-Hartmann models). ``alias_free`` says whether P·s ≤ Λ. With
``phase_oversampling`` u > 1 the OPD is bilinearly interpolated onto u × u samples per phase
pixel (amplitude replicated; the OPD must then be meaningful just outside the pupil, as
path_opd's is), Λ grows u times (u = 2 gives Λ ≥ 2 × FoV for the scao-8m case)
at u² more cost. Light falling outside the detector is lost (not sent to neighbours).

Flux: a sub-aperture of collected-light fraction f = mean(pupil²) (= the illuminated fraction
for a binary pupil) receives f·flux photons over one period; the detector records the part
inside its field (all of it for a compact spot). Spot images are clipped at ≥ 0 (float32
rounding can make far-wing pixels −1e-7 of the peak).

Laser guide stars
-----------------
``elongation`` (an :class:`aosim.optics.lgs.SodiumColumn`) convolves each sub-aperture's intensity with
the line image of the sodium column seen from its centre (:mod:`aosim.optics.lgs`), exactly, in the
Fourier domain of the periodic spot grid: I_b ← IDFT(DFT(I_b) · K̂_b) with the kernels K̂_b made once at
set-up (one real FFT pair of (n_valid, N, N) per frame). The line must stay clear of the period:
max |Δθ| + λ/d ≤ Λ − min(P·s, Λ)/2 (over the profile samples above 1 % of the peak weight), so no
light wraps onto the detector; otherwise a ValueError asks for a larger ``phase_oversampling``. The
reference is calibrated with the elongated spots (it absorbs the mean line offset). Without
``elongation`` (or a thin layer) nothing changes: the NGS path is bit-identical.

``remove_tip_tilt``: after the reference is subtracted, the mean x slope and the mean y slope over the
valid sub-apertures are subtracted (the LGS tip-tilt indetermination: the laser's uplink jitter makes
the LGS position on sky unknown, so its tip-tilt is not used). Unweighted mean, in float32.
"""

from __future__ import annotations

import numpy as np

from aosim.optics.centroiding import Centroider
from aosim.optics.lgs import elongation_kernels, period_problem
from aosim.optics.propagation import imaging_kernels
from aosim.optics.subapertures import valid_subapertures
from aosim.optics.units import RAD_TO_ARCSEC

#: the detector's random draws: one generator, one per row block of sub-apertures, or none
_Generators = np.random.Generator | list[np.random.Generator] | tuple[np.random.Generator, ...] | None

_FLAGS = ("FFTW_ESTIMATE",)


def pixel_integration_matrix(P: int, pixel_scale_rad: float, period_rad: float, p_samples: int) -> np.ndarray:
    """Return the pixel-integration matrix W of the trigonometric interpolation kernel.

    W[c, j] is the ∫ over detector pixel c (clipped to |θ| ≤ Λ/2) of the trigonometric
    interpolation kernel L(θ − θ_j), divided by Λ (so Σ over a period = 1/N); θ_j = j·Λ/N (FFT
    order, j = 0 … N − 1, periodic).

    Parameters
    ----------
    P : int
        Detector pixels, centred on θ = 0.
    pixel_scale_rad : float
        Detector pixel scale s (rad/pixel).
    period_rad : float
        Period Λ = λ/dx′ of the spot intensity (rad).
    p_samples : int
        Phase samples p′ across the sub-aperture; N = 2·p_samples.

    Returns
    -------
    ndarray of float64, shape (P, 2·p_samples)
        W, dimensionless.
    """
    N = 2 * p_samples
    lam = float(period_rad)
    s = float(pixel_scale_rad)
    tc = (np.arange(P) - (P - 1) / 2.0) * s
    a = np.maximum(tc - s / 2.0, -lam / 2.0)[:, None]
    b = np.minimum(tc + s / 2.0, lam / 2.0)[:, None]
    tj = (np.arange(N) * lam / N)[None, :]
    W = np.maximum(b - a, 0.0) * np.ones((1, N))
    for m in range(1, p_samples):
        w = 2.0 * np.pi * m / lam
        W += (np.sin(w * (b - tj)) - np.sin(w * (a - tj))) / (np.pi * m / lam)
    W[(b <= a)[:, 0]] = 0.0
    return W / (N * lam)


_ONE = np.float32(1.0)  # the spots' |X|² is not scaled here (the pixel integration normalises)


class _BatchedFFT2:
    """Forward 2-D DFT of a stack (B, N, N) complex64 whose rows ≥ m and columns ≥ m are zero.

    Same determinism rules as aosim.optics.fft.FFT2: FFTW_ESTIMATE, no wisdom, aligned
    buffers made once, threads fixed. Pass 1 transforms the m nonzero rows along x, pass 2
    all columns along y. Write the data into ``corner`` (B, m, m); read ``output_array``.
    """

    def __init__(self, B: int, N: int, m: int, threads: int = 1):
        import pyfftw  # here, not at the top: it imports scipy.fft, which validating a manifest needs not

        def buf(s):
            a = pyfftw.empty_aligned(s, dtype=np.complex64)
            a[...] = 0
            return a

        self.input_array = buf((B, N, N))
        self._mid = buf((B, N, N))
        self.output_array = buf((B, N, N))
        self.corner = self.input_array[:, :m, :m]
        kw = dict(direction="FFTW_FORWARD", flags=_FLAGS, threads=int(threads))
        self._p1 = pyfftw.FFTW(self.input_array[:, :m, :], self._mid[:, :m, :], axes=(2,), **kw)
        self._p2 = pyfftw.FFTW(self._mid, self.output_array, axes=(1,), **kw)

    def __call__(self) -> np.ndarray:
        self._p1.execute()
        self._p2.execute()
        return self.output_array


class ShackHartmann:
    """Shack-Hartmann WFS: diffraction spots on an exact detector grid, centroids, slopes.

    Parameters
    ----------
    pupil : ndarray, shape (n, n)
        Pupil transmission (float, usually binary), row = y, column = x.
    pupil_pixel_scale_m : float
        dx (m/pixel).
    n_subaps : int
        Sub-apertures across; n must be a multiple of it.
    wavelength_m : float
        WFS wavelength λ (m).
    pixel_scale_rad : float
        Detector pixel scale s (rad/pixel), any value (exact sampling).
    pixels_per_subap : int
        P, detector pixels per sub-aperture side (field of view P·s).
    valid_threshold : float, default 0.5
        Minimum illuminated fraction of a valid sub-aperture.
    centroider : {"cog", "tcog", "wcog"}, default "cog"
        ``"cog"``, ``"tcog"`` (thresholded CoG) or ``"wcog"`` (Gaussian-weighted CoG).
    threshold : float, default 0.0
        "tcog" level: fraction of each spot's max (threshold_mode "relative") or e⁻
        (threshold_mode "absolute"); subtracted, then clipped at 0.
    weights_fwhm_px : float, optional
        "wcog" Gaussian FWHM (detector pixels), centred on the reference spots.
    threshold_mode : {"relative", "absolute"}, default "relative"
        How ``threshold`` is read.
    flux : float, default 1.0
        Photons per frame collected by a fully illuminated sub-aperture; overridable per call.
    phase_oversampling : int, default 1
        u ≥ 1, phase samples per pupil pixel side (see module doc).
    threads : int, default 1
        FFTW threads.
    elongation : aosim.optics.lgs.SodiumColumn, optional
        Laser guide star: sodium profile and launch position; None or a thin layer: no
        elongation (see module doc).
    remove_tip_tilt : bool, default False
        Subtract the mean x and y slopes over the valid sub-apertures.
    rows : tuple of (int, int), optional
        (r0, r1): model only the valid sub-apertures of rows r0 … r1 − 1 (a shard of a sensor,
        :func:`aosim.optics.subapertures.row_shards`); their spots, frames, centroids and slopes
        are bit for bit those of the whole sensor (spots and centroids are computed row block by
        row block of sub-apertures: ``row_blocks``).

    Attributes
    ----------
    n, p, n_subaps, P : int
        Pupil pixels across, phase pixels per sub-aperture side, sub-apertures across, detector
        pixels per sub-aperture side.
    subap_pitch_m : float
        Sub-aperture side d (m).
    pixel_scale_rad, pixel_scale_arcsec : float
        Detector pixel scale s (rad/pixel, arcsec/pixel).
    wavelength_m : float
        λ (m).
    field_of_view_rad : float
        P·s (rad).
    alias_period_rad : float
        Λ = λ/dx′ (rad).
    alias_free : bool
        P·s ≤ Λ.
    fft_size : int
        N = 2·u·p.
    phase_oversampling : int
        u.
    valid : ndarray of bool, shape (n_subaps, n_subaps)
        Valid-sub-aperture mask.
    valid_index : ndarray of int, shape (n_valid, 2)
        [i, j] of each valid sub-aperture, row-major.
    n_valid : int
        Number of valid sub-apertures.
    illuminated_fraction : ndarray of float64, shape (n_valid,)
        Mean pupil transmission of each valid sub-aperture.
    flux_fraction : ndarray of float64, shape (n_valid,)
        mean(pupil²) of each valid sub-aperture.
    subap_area_m2 : ndarray of float64, shape (n_valid,)
        d²·illuminated_fraction (m²).
    reference : ndarray of float32, shape (2·n_valid,)
        Slopes (rad) of a flat wavefront, subtracted from every measurement.
    reference_px : ndarray of float64, shape (n_valid, 2)
        Reference spot centroids [cx, cy] (px).
    last_spots : ndarray of float32, shape (n_valid, P, P)
        Last noiseless spots (photons), overwritten per call.
    last_frame : ndarray of float32, shape (n_valid, P, P)
        Last centroided frame (e⁻; = last_spots if noiseless).
    last_centroids_px : ndarray of float32, shape (n_valid, 2)
        Last raw centroids [cx, cy] (pixels).
    last_slopes : ndarray of float32, shape (2·n_valid,)
        Last slopes (rad).
    subap_centres_m : ndarray of float64, shape (n_valid, 2)
        [x, y] centres of the valid sub-apertures (m, from the pupil centre).
    elongated : bool
        Whether the spots are elongated.
    line_offsets_rad : ndarray of float64, shape (n_valid, K, 2), or None
        [x, y] line-image samples (rad) when elongated, else None.
    line_weights : ndarray of float64, shape (K,), or None
        Their weights when elongated, else None.

    Raises
    ------
    ValueError
        For a non-square pupil, n not a multiple of ``n_subaps``, non-positive scales or
        wavelength, ``phase_oversampling`` or ``pixels_per_subap`` < 1, no valid sub-aperture,
        or a sodium line image that would wrap onto the detector.
    """

    def __init__(
        self,
        pupil,
        pupil_pixel_scale_m: float,
        n_subaps: int,
        wavelength_m: float,
        pixel_scale_rad: float,
        pixels_per_subap: int,
        valid_threshold: float = 0.5,
        centroider: str = "cog",
        threshold: float = 0.0,
        weights_fwhm_px: float | None = None,
        threshold_mode: str = "relative",
        flux: float = 1.0,
        phase_oversampling: int = 1,
        threads: int = 1,
        elongation=None,
        remove_tip_tilt: bool = False,
        rows: tuple[int, int] | None = None,
    ):
        pupil = np.ascontiguousarray(pupil, dtype=np.float32)
        if pupil.ndim != 2 or pupil.shape[0] != pupil.shape[1]:
            raise ValueError(f"pupil must be square (n, n), got {pupil.shape}")
        n = pupil.shape[0]
        n_subaps = int(n_subaps)
        if n_subaps < 1 or n % n_subaps:
            raise ValueError(f"pupil size {n} must be a multiple of n_subaps ({n_subaps})")
        if not (pupil_pixel_scale_m > 0 and wavelength_m > 0 and pixel_scale_rad > 0):
            raise ValueError("pupil_pixel_scale_m, wavelength_m and pixel_scale_rad must be > 0")
        u = int(phase_oversampling)
        P = int(pixels_per_subap)
        if u < 1 or P < 1:
            raise ValueError("phase_oversampling and pixels_per_subap must be ≥ 1")
        self.n, self.n_subaps, self.p, self.P = n, n_subaps, n // n_subaps, P
        self.phase_oversampling = u
        self.pupil = pupil
        self.pupil_pixel_scale_m = float(pupil_pixel_scale_m)
        self.subap_pitch_m = self.p * self.pupil_pixel_scale_m
        self.wavelength_m = float(wavelength_m)
        self.pixel_scale_rad = float(pixel_scale_rad)
        self.pixel_scale_arcsec = self.pixel_scale_rad * RAD_TO_ARCSEC
        self.field_of_view_rad = P * self.pixel_scale_rad
        pu = self.p * u
        self.fft_size = N = 2 * pu
        self.alias_period_rad = self.wavelength_m * u / self.pupil_pixel_scale_m
        self.alias_free = self.field_of_view_rad <= self.alias_period_rad * (1 + 1e-12)
        self.flux = float(flux)

        valid, frac = valid_subapertures(pupil, n_subaps, valid_threshold)
        self.rows = (0, n_subaps) if rows is None else (int(rows[0]), int(rows[1]))
        if rows is not None:
            valid = valid.copy()
            valid[: self.rows[0]] = False
            valid[self.rows[1] :] = False
        self.valid = valid
        self.valid_index = np.argwhere(valid).astype(np.int64)  # row-major
        self.n_valid = B = int(self.valid_index.shape[0])
        if B == 0:
            raise ValueError("no valid sub-aperture")
        iv, jv = self.valid_index[:, 0], self.valid_index[:, 1]
        # (row, start, stop): the valid sub-apertures of each row of sub-apertures, in slope order
        self.row_blocks = [
            (int(r), int(np.searchsorted(iv, r)), int(np.searchsorted(iv, r, side="right"))) for r in np.unique(iv)
        ]
        self.illuminated_fraction = frac[iv, jv]
        p2 = (pupil.astype(np.float64) ** 2).reshape(n_subaps, self.p, n_subaps, self.p).mean(axis=(1, 3))
        self.flux_fraction = p2[iv, jv]
        self.subap_area_m2 = self.subap_pitch_m**2 * self.illuminated_fraction
        self.subap_centres_m = (self.valid_index[:, ::-1] + 0.5 - n_subaps / 2.0) * self.subap_pitch_m
        self.remove_tip_tilt = bool(remove_tip_tilt)
        self._tt_off = False

        # gather indices of each valid sub-aperture's p′ × p′ samples in the (n·u)² grid
        nu = n * u
        r = np.arange(pu)
        sample_rows = iv[:, None] * pu + r[None, :]  # (not ``rows``: that is the band of sub-aperture rows)
        cols = jv[:, None] * pu + r[None, :]
        self._gather = (sample_rows[:, :, None] * nu + cols[:, None, :]).astype(np.intp)
        amp_full = np.repeat(np.repeat(pupil, u, axis=0), u, axis=1) if u > 1 else pupil
        self._amp = np.ascontiguousarray(amp_full.ravel()[self._gather], dtype=np.float32)
        if u > 1:
            self._setup_oversampling(n, u)

        self._k = np.float32(2.0 * np.pi / self.wavelength_m)
        self._phase = np.empty((B, pu, pu), dtype=np.float32)
        self._trig = np.empty((B, pu, pu), dtype=np.float32)
        self._fft = _BatchedFFT2(B, N, pu, threads)
        self._re = self._fft.corner.real
        self._im = self._fft.corner.imag
        self._I = np.empty((B, N, N), dtype=np.float32)
        self._I2 = np.empty((B, N, N), dtype=np.float32)
        self.elongated = elongation is not None and elongation.elongated
        self.line_offsets_rad = self.line_weights = None
        if self.elongated:
            self._setup_elongation(elongation, threads)

        # pixel-integration matrices, normalised so that Σ(image) over a period = flux_fraction
        W = pixel_integration_matrix(P, self.pixel_scale_rad, self.alias_period_rad, pu) / pu
        # separable pixel integration: image_b = W · I_b · Wᵀ as two stacked GEMMs (one per sub-aperture)
        self._WT = np.ascontiguousarray(W.T, dtype=np.float32)  # (N, P)
        self._U = np.empty((B * N, P), dtype=np.float32)
        self._Ut = np.empty((B, P, N), dtype=np.float32)
        self._V = np.empty((B * P, P), dtype=np.float32)

        self.last_spots = np.zeros((B, P, P), dtype=np.float32)
        self.last_frame = self.last_spots
        self._frame = np.empty((B, P, P), dtype=np.float32)
        self.last_slopes = np.zeros(2 * B, dtype=np.float32)
        self.last_centroids_px = np.zeros((B, 2), dtype=np.float32)
        self.centroider = Centroider(
            B, P, centroider, threshold, threshold_mode, weights_fwhm_px, blocks=[(a, b) for _, a, b in self.row_blocks]
        )
        self.reference = np.zeros(2 * B, dtype=np.float32)
        self.reference_px = np.zeros((B, 2))
        self.calibrate_reference()

    # -- set-up helpers -----------------------------------------------------------------------
    def _setup_elongation(self, column, threads: int) -> None:
        """Set up the elongation: line images, Fourier kernels and real-FFT plans.

        Line images of every valid sub-aperture, their Fourier kernels (1/N² folded in) and the
        real-FFT plans of the (B, N, N) intensity (aligned buffers, made once).
        """
        B, N, lam = self.n_valid, self.fft_size, self.alias_period_rad
        # angular step of the sampled profile ≤ λ/(4d): its replicas stay clear of the spot's band |f| < √2 d/λ
        off, w = column.offsets(self.subap_centres_m, self.wavelength_m / (4.0 * self.subap_pitch_m))
        self.line_offsets_rad, self.line_weights = off, w
        problem = period_problem(
            off, w, self.wavelength_m, self.subap_pitch_m, self.field_of_view_rad, lam, self.phase_oversampling
        )
        if problem:
            raise ValueError(problem)
        self._kernel = elongation_kernels(off, w, N, lam)
        self._kernel *= np.float32(1.0 / (N * N))
        import pyfftw  # here, not at the top: it imports scipy.fft, which validating a manifest needs not

        self._I = pyfftw.empty_aligned((B, N, N), dtype=np.float32)  # transformed in place of a copy
        self._rspec = pyfftw.empty_aligned((B, N, N // 2 + 1), dtype=np.complex64)
        kw = dict(axes=(1, 2), flags=_FLAGS, threads=int(threads))
        self._rfwd = pyfftw.FFTW(self._I, self._rspec, direction="FFTW_FORWARD", **kw)
        self._rbwd = pyfftw.FFTW(self._rspec, self._I, direction="FFTW_BACKWARD", **kw)

    def _elongate(self) -> None:
        """self._I ← its circular convolution with each sub-aperture's line image (exact, see module doc)."""
        self._rfwd.execute()
        self._rspec *= self._kernel
        self._rbwd.execute()

    def _setup_oversampling(self, n: int, u: int) -> None:
        """Make the bilinear interpolation indices/weights onto u samples per pixel.

        The outermost half-pixel of the grid is linearly extrapolated from the last two pixels (so
        a tilt stays an exact tilt).
        """
        if n < 2:
            raise ValueError("phase_oversampling needs a pupil of at least 2 pixels")
        m = np.arange(n * u)
        pos = m // u + ((m % u) + 0.5) / u - 0.5  # sample position in pupil pixels
        lo = np.clip(np.floor(pos).astype(np.intp), 0, n - 2)
        self._os_lo = lo
        self._os_hi = lo + 1
        self._os_w = (pos - lo).astype(np.float32)
        self._os_a = np.empty((n, n * u), dtype=np.float32)
        self._os_b = np.empty((n, n * u), dtype=np.float32)
        self._os_c = np.empty((n * u, n * u), dtype=np.float32)
        self._os_out = np.empty((n * u, n * u), dtype=np.float32)

    def _oversample(self, opd: np.ndarray) -> np.ndarray:
        """Bilinear OPD on the (n·u, n·u) grid (float32, metres), written to a scratch buffer."""
        w, lo, hi = self._os_w, self._os_lo, self._os_hi
        a, b = self._os_a, self._os_b
        np.take(opd, lo, axis=1, out=a)
        np.take(opd, hi, axis=1, out=b)
        b -= a
        b *= w[None, :]
        a += b  # (n, n·u): interpolated along x
        out, c = self._os_out, self._os_c
        np.take(a, lo, axis=0, out=out)
        np.take(a, hi, axis=0, out=c)
        c -= out
        c *= w[:, None]
        out += c
        return out

    # -- hot path -----------------------------------------------------------------------------
    def spots(self, opd_m: np.ndarray, flux: float | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """Form the noiseless spot images of the pupil OPD ``opd_m``.

        Parameters
        ----------
        opd_m : ndarray of float32, shape (n, n)
            Pupil OPD (m).
        flux : float, optional
            Photons of a full sub-aperture (default ``self.flux``).
        out : ndarray of float32, shape (n_valid, P, P), optional
            Destination; default ``last_spots`` (overwritten by the next call).

        Returns
        -------
        ndarray of float32, shape (n_valid, P, P)
            Photons per pixel: ``out`` or ``last_spots``.

        Raises
        ------
        ValueError
            If ``opd_m`` is not (n, n).
        """
        opd = np.asarray(opd_m, dtype=np.float32)
        if opd.shape != (self.n, self.n):
            raise ValueError(f"opd_m must be ({self.n}, {self.n}), got {opd.shape}")
        if self.phase_oversampling > 1:
            opd = self._oversample(opd)
        elif not opd.flags.c_contiguous:
            opd = np.ascontiguousarray(opd)
        ph, tr = self._phase, self._trig
        np.take(opd.reshape(-1), self._gather, out=ph)
        ph *= self._k
        np.cos(ph, out=tr)
        np.multiply(tr, self._amp, out=self._re)
        np.sin(ph, out=tr)
        np.multiply(tr, self._amp, out=self._im)
        spec = self._fft()
        I = self._I
        kernels = imaging_kernels()
        if kernels is not None:  # one pass (the same bits: |X|² · 1.0), for a long run
            B, N = I.shape[0], I.shape[1]
            flat = I.view()
            flat.shape = (B * N, N)  # raises, where reshape would copy, if I were not contiguous
            kernels.intensity_into(spec.view(np.float32).reshape(B * N, 2 * N), _ONE, flat)
        else:
            np.square(spec.real, out=I)
            np.square(spec.imag, out=self._I2)
            I += self._I2
        if self.elongated:
            self._elongate()
        dst = self.last_spots if out is None else out
        B, N, P = self.n_valid, self.fft_size, self.P
        # one product per sub-aperture (a stack), not one over all of them: BLAS kernels round a row
        # according to where it falls in the call (OpenBLAS's Haswell sgemm does), so a (B·N, N)
        # product would give a band of rows (a shard) other bits than the whole sensor
        np.matmul(I, self._WT, out=self._U.reshape(B, N, P))  # (b, ny, jx): x integrated
        np.copyto(self._Ut, self._U.reshape(B, N, P).transpose(0, 2, 1))  # (b, jx, ny)
        np.matmul(self._Ut, self._WT, out=self._V.reshape(B, P, P))  # (b, jx, jy): y integrated
        np.copyto(dst, self._V.reshape(B, P, P).transpose(0, 2, 1))
        f = self.flux if flux is None else float(flux)
        dst *= np.float32(f)
        np.maximum(dst, np.float32(0.0), out=dst)
        return dst

    def centroids(self, images: np.ndarray) -> np.ndarray:
        """Return the raw centroids of ``images`` with the configured centroider.

        Parameters
        ----------
        images : ndarray of float32, shape (n_valid, P, P)
            Spot images.

        Returns
        -------
        ndarray of float32, shape (n_valid, 2)
            [cx, cy] (pixels from the detector centre), overwritten per call.
        """
        return self.centroider(images)

    def slopes_from_images(self, images: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Return the slopes centroid·s − reference of ``images`` with the configured centroider.

        ``last_centroids_px`` is updated.

        Parameters
        ----------
        images : ndarray of float32, shape (n_valid, P, P)
            Spot images (a detector frame).
        out : ndarray of float32, shape (2·n_valid,), optional
            Destination; default ``last_slopes``.

        Returns
        -------
        ndarray of float32, shape (2·n_valid,)
            [sx…, sy…] (rad).
        """
        c = self.centroider(images)
        self.last_centroids_px[...] = c
        return self.slopes_from_centroids(c, out)

    def slopes_from_centroids(self, centroids_px: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Return the slopes centroid·s − reference of raw centroids, whoever measured them.

        The centroids may come from this sensor's centroider or another implementation of it.

        Parameters
        ----------
        centroids_px : ndarray of float32, shape (n_valid, 2)
            Raw centroids [cx, cy] in pixels.
        out : ndarray of float32, shape (2·n_valid,), optional
            Destination; default ``last_slopes``.

        Returns
        -------
        ndarray of float32, shape (2·n_valid,)
            [sx…, sy…] (rad): ``out`` or ``last_slopes``.
        """
        B = self.n_valid
        if out is None:
            out = self.last_slopes
        s = np.float32(self.pixel_scale_rad)
        np.multiply(centroids_px[:, 0], s, out=out[:B])
        np.multiply(centroids_px[:, 1], s, out=out[B:])
        out -= self.reference
        if self.remove_tip_tilt and not self._tt_off:
            out[:B] -= out[:B].mean(dtype=np.float64).astype(np.float32)
            out[B:] -= out[B:].mean(dtype=np.float64).astype(np.float32)
        return out

    def expose(self, spots: np.ndarray, detector, rng: _Generators = None, noise: bool = True) -> np.ndarray:
        """Expose noiseless ``spots`` through ``detector``.

        Each sub-aperture's sky is scaled by its illuminated fraction.

        Parameters
        ----------
        spots : ndarray of float32, shape (n_valid, P, P)
            Noiseless spots (photons).
        detector : aosim.optics.detector.Detector
            The noise model.
        rng : numpy.random.Generator or list of numpy.random.Generator, optional
            Generator of the draws; or a list of Generators, one per entry of ``row_blocks``: each
            row of sub-apertures then draws its noise from its own, so a shard draws what the
            whole sensor does.
        noise : bool, default True
            False gives the expected frame (no draws from ``rng``).

        Returns
        -------
        ndarray of float32, shape (n_valid, P, P)
            The frame (e⁻), in an internal buffer (overwritten by the next call), kept as
            ``last_frame``.
        """
        if isinstance(rng, (list, tuple)):  # one generator per row of sub-apertures: row_blocks
            frac, frame = self.illuminated_fraction, self._frame
            for (_, a, b), g in zip(self.row_blocks, rng, strict=True):
                detector.expose(spots[a:b], g, noise=noise, fraction=frac[a:b], out=frame[a:b])
        else:
            frame = detector.expose(spots, rng, noise=noise, fraction=self.illuminated_fraction, out=self._frame)
        self.last_frame = frame
        return frame

    def measure(
        self,
        opd_m: np.ndarray,
        detector=None,
        rng: _Generators = None,
        flux: float | None = None,
        noise: bool = True,
    ) -> np.ndarray:
        """Measure the slopes of the pupil OPD ``opd_m``.

        ``last_spots``, ``last_frame`` and ``last_centroids_px`` are updated.

        Parameters
        ----------
        opd_m : ndarray of float32, shape (n, n)
            Pupil OPD (m).
        detector : aosim.optics.detector.Detector, optional
            Noise model (e⁻); None → noiseless.
        rng : numpy.random.Generator or list of numpy.random.Generator, optional
            Generator of the detector's draws, or one per row block (``row_blocks``), as in
            :meth:`expose`.
        flux : float, optional
            Photons per full sub-aperture (default ``self.flux``).
        noise : bool, default True
            False → the detector's expected image (no draws).

        Returns
        -------
        ndarray of float32, shape (2·n_valid,)
            Slopes (rad): ``last_slopes``, overwritten by the next call.
        """
        spots = self.spots(opd_m, flux=flux)
        if detector is None:
            self.last_frame = frame = spots
        else:
            frame = self.expose(spots, detector, rng, noise=noise)
        return self.slopes_from_images(frame)

    def image_tables(self) -> dict:
        """Return the tables that define this sensor's image formation, for another implementation of it.

        The other implementation is services.fpga_bridge.phase_pipeline.

        Returns
        -------
        dict
            ``gather`` int (B, p′, p′) flat indices into the (n·u)² OPD grid, ``amplitude``
            float32 (B, p′, p′), ``wavenumber`` 2π/λ (rad/m), ``pixel_matrix_t`` float32 (N, P) =
            Wᵀ (normalised: Σ image = flux fraction), and with phase oversampling u > 1
            ``os_lo``/``os_hi`` int and ``os_w`` float32 (n·u,) (bilinear).

        Raises
        ------
        ValueError
            For an elongated sensor (the tables carry no elongation kernels).
        """
        if self.elongated:
            raise ValueError(
                "elongation: the image tables do not carry the sodium elongation kernels; "
                "another implementation would form unelongated spots (expected no sodium profile)"
            )
        t = {"gather": self._gather, "amplitude": self._amp, "wavenumber": float(self._k), "pixel_matrix_t": self._WT}
        if self.phase_oversampling > 1:
            t.update(os_lo=self._os_lo, os_hi=self._os_hi, os_w=self._os_w)
        return t

    # -- calibration / viewers ----------------------------------------------------------------
    def calibrate_reference(self) -> np.ndarray:
        """Measure the reference on a flat wavefront (noiseless, configured flux).

        CoG gives ``reference_px`` (where "wcog" weights are centred), then the configured
        centroider gives ``reference``.

        Returns
        -------
        ndarray of float32, shape (2·n_valid,)
            ``reference`` (rad).
        """
        flat = np.zeros((self.n, self.n), dtype=np.float32)
        flux = self.flux if self.flux > 0 else 1.0
        img = self.spots(flat, flux=flux)
        self.reference_px = Centroider(self.n_valid, self.P, "cog", blocks=self.centroider.blocks)(img).astype(
            np.float64
        )
        self.centroider.set_centres(self.reference_px)
        self.reference = np.zeros(2 * self.n_valid, dtype=np.float32)
        self._tt_off = True  # the reference keeps its tip-tilt: a flat wavefront then measures 0
        try:
            ref = self.slopes_from_images(img).copy()
        finally:
            self._tt_off = False
        self.reference = ref
        self.last_slopes[...] = 0
        return self.reference

    def mosaic(self, images: np.ndarray | None = None) -> np.ndarray:
        """Tile ``images`` into the detector mosaic (for viewers).

        Parameters
        ----------
        images : ndarray of float32, shape (n_valid, P, P), optional
            The images (default ``last_frame``).

        Returns
        -------
        ndarray of float32, shape (n_subaps·P, n_subaps·P)
            The mosaic, invalid sub-apertures zero, row = y; a sensor of ``rows`` (r0, r1) gives
            its band, ((r1 − r0)·P, n_subaps·P).
        """
        images = self.last_frame if images is None else images
        S, P = self.n_subaps, self.P
        stack = np.zeros((S * S, P, P), dtype=np.float32)
        stack[self.valid_index[:, 0] * S + self.valid_index[:, 1]] = images
        full = stack.reshape(S, S, P, P).transpose(0, 2, 1, 3).reshape(S * P, S * P)
        r0, r1 = self.rows
        return full if (r0, r1) == (0, S) else full[r0 * P : r1 * P]
