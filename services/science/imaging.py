"""Science-camera imaging: monochromatic Fraunhofer PSF of a pupil with an OPD map.

The PSF is |FFT(P · e^{i 2π OPD/λ})|², zero-padded to N × N, sampled at
``pixel_scale_rad = λ / (N · dx)`` (dx the pupil pixel scale), normalised to unit sum and
centred with the zero spatial frequency at pixel (N//2, N//2) (row = y, column = x).

Sign convention: an OPD gradient dOPD/dx = α (m/m) moves the PSF by +α radians along +x
(increasing column index); same for y and rows.

Hot path (``psf``/``accumulate``): phase = k·OPD + centring ramp (float32), cos and sin into
preallocated buffers, written straight into the real/imaginary parts of the FFT input's
pupil corner (the rest of the padded input stays zero, and the FFT skips its zero rows), one
deterministic FFTW transform (:class:`aosim.optics.fft.FFT2`), |·|² into the destination. The
centring is a phase ramp exp(2πi (N//2)(x + y)/N) folded into the phase, which shifts the zero frequency to N//2 without an fftshift copy. Normalisation uses
Parseval (Σ|FFT|² = N² Σ|P|², whatever the phase), so no per-call reduction is needed.
"""

from __future__ import annotations

import numpy as np

from aosim.optics.fft import FFT2, PaddedIntensityFFT
from aosim.optics.propagation import imaging_kernels
from aosim.optics.units import RAD_TO_ARCSEC

#: FFT sizes above this use the blocked transform (PaddedIntensityFFT): ~0.3 GB instead of 32 N² bytes.
BLOCKED_FFT_ABOVE = 4096


class PSFImager:
    """Monochromatic PSF generator with a fixed pupil, wavelength and sampling.

    Parameters
    ----------
    pupil : ndarray, shape (n, n)
        Pupil transmission (amplitude, usually binary 0/1); stored as float32.
    pupil_pixel_scale_m : float
        Pupil pixel scale dx (m/pixel), > 0.
    wavelength_m : float
        Wavelength λ (m), > 0.
    samples_per_lambda_over_d : float, default 2.0
        Requested PSF pixels per λ/D with D = n·dx (2 = Nyquist), > 0; used only when
        ``fft_size`` is None.
    fft_size : int, optional
        FFT size N (pixels); default ``round(samples_per_lambda_over_d · n)``; must be ≥ n.
        Above ``BLOCKED_FFT_ABOVE`` the blocked transform is used.
    threads : int, default 1
        FFTW threads (the result is deterministic either way).

    Attributes
    ----------
    n : int
        Pupil size (pixels).
    fft_size : int
        PSF size N (pixels).
    pixel_scale_rad : float
        Actual PSF pixel scale λ/(N·dx) (radians), after rounding N.
    pixel_scale_arcsec : float
        The same in arcseconds.
    samples_per_lambda_over_d : float
        Actual N/n.
    diffraction_psf : ndarray of float32, shape (N, N)
        PSF for zero OPD, same sampling and normalisation.
    diffraction_peak : float
        Maximum of ``diffraction_psf``, the Strehl reference.

    Raises
    ------
    ValueError
        If the pupil is not square or has no transmitting pixel, if ``pupil_pixel_scale_m``,
        ``wavelength_m`` or ``samples_per_lambda_over_d`` is not > 0, or if ``fft_size`` < n.
    """

    def __init__(
        self,
        pupil: np.ndarray,
        pupil_pixel_scale_m: float,
        wavelength_m: float,
        samples_per_lambda_over_d: float = 2.0,
        fft_size: int | None = None,
        threads: int = 1,
    ):
        pupil = np.ascontiguousarray(pupil, dtype=np.float32)
        if pupil.ndim != 2 or pupil.shape[0] != pupil.shape[1]:
            raise ValueError(f"pupil must be square (n, n), got {pupil.shape}")
        if not (pupil_pixel_scale_m > 0 and wavelength_m > 0):
            raise ValueError("pupil_pixel_scale_m and wavelength_m must be > 0")
        n = pupil.shape[0]
        if fft_size is None:
            if not samples_per_lambda_over_d > 0:
                raise ValueError("samples_per_lambda_over_d must be > 0")
            fft_size = int(round(samples_per_lambda_over_d * n))
        fft_size = int(fft_size)
        if fft_size < n:
            raise ValueError(f"fft_size ({fft_size}) must be ≥ the pupil size ({n})")
        energy = float(np.sum(pupil.astype(np.float64) ** 2))
        if energy <= 0:
            raise ValueError("pupil has no transmitting pixel")
        self.n = n
        self.fft_size = N = fft_size
        self.wavelength_m = float(wavelength_m)
        self.pupil_pixel_scale_m = float(pupil_pixel_scale_m)
        self.samples_per_lambda_over_d = N / n
        self.pixel_scale_rad = self.wavelength_m / (N * self.pupil_pixel_scale_m)
        self.pixel_scale_arcsec = self.pixel_scale_rad * RAD_TO_ARCSEC
        self.pupil = pupil
        self._pupil_t = np.ascontiguousarray(pupil.T)

        # The input holds the field transposed (row = x) and the plan returns the transposed
        # DFT, so the output is in the normal orientation (row = y) with no extra copy.
        # The input holds the field transposed (row = x) and the plan returns the transposed
        # DFT, so the output is in the normal orientation (row = y) with no extra copy.
        self._plan: FFT2 | None
        self._blocked: PaddedIntensityFFT | None
        if N > BLOCKED_FFT_ABOVE:
            self._plan = None
            self._blocked = PaddedIntensityFFT(n, N, threads=threads)
            self._sub = self._blocked.input_array
        else:
            self._plan = FFT2((N, N), "forward", nonzero_rows=n, transposed_output=True, threads=threads)
            self._blocked = None
            self._sub = self._plan.input_array[:n, :n]  # pupil corner of the zero-padded input
        self._sub_re = self._sub.real
        self._sub_im = self._sub.imag
        self._k = np.float32(2.0 * np.pi / self.wavelength_m)
        k0 = N // 2
        idx = np.arange(n, dtype=np.int64)
        # centring ramp 2π k0 (x + y)/N, reduced exactly modulo 2π in integers first
        ramp_int = (k0 * (idx[None, :] + idx[:, None])) % N
        self._ramp = (2.0 * np.pi * ramp_int / N).astype(np.float32)
        self._phase = np.empty((n, n), dtype=np.float32)
        self._trig = np.empty((n, n), dtype=np.float32)
        # scratch (N, N) float32: the blocked transform needs none, so accumulate/strehl make theirs on first use
        self._tmp: np.ndarray | None = None if self._blocked is not None else np.empty((N, N), dtype=np.float32)
        self._tmp2 = None if self._blocked is not None else np.empty((N, N), dtype=np.float32)
        self._norm = np.float32(1.0 / (float(N) * float(N) * energy))
        self.diffraction_psf = self.psf(np.zeros((n, n), dtype=np.float32))
        self.diffraction_peak = float(self.diffraction_psf.max())

    # -- hot path ---------------------------------------------------------------------------
    def _field_spectrum(self, opd_m: np.ndarray) -> np.ndarray | None:
        """Transform the centred pupil field for ``opd_m`` ((n, n), metres).

        Returns the plan output (None for the blocked transform, which runs in
        :meth:`_intensity_into`).
        """
        if opd_m.shape != (self.n, self.n):
            raise ValueError(f"opd_m must be ({self.n}, {self.n}), got {opd_m.shape}")
        ph = self._phase
        np.multiply(opd_m.T, self._k, out=ph, casting="unsafe")
        ph += self._ramp
        np.cos(ph, out=self._trig)
        np.multiply(self._trig, self._pupil_t, out=self._sub_re)
        np.sin(ph, out=self._trig)
        np.multiply(self._trig, self._pupil_t, out=self._sub_im)
        return None if self._plan is None else self._plan()

    def psf(self, opd_m: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Return the PSF for a pupil OPD, normalised to sum 1.

        Parameters
        ----------
        opd_m : ndarray of float32, shape (n, n)
            Pupil OPD (m), row = y.
        out : ndarray of float32, shape (N, N), optional
            C-contiguous destination; a new array if None.

        Returns
        -------
        ndarray of float32, shape (N, N)
            The PSF (sum 1), row = y, zero frequency at pixel (N//2, N//2); ``out`` if given.

        Raises
        ------
        ValueError
            If ``opd_m`` is not (n, n).
        """
        self._field_spectrum(opd_m)
        if out is None:
            out = np.empty((self.fft_size, self.fft_size), dtype=np.float32)
        if self._blocked is not None:
            return self._blocked(out, self._norm)
        self._intensity_into(out)
        out *= self._norm
        return out

    def _intensity_into(self, dst: np.ndarray) -> np.ndarray:
        """Write |plan output|² (unnormalised) into ``dst``, using the second scratch buffer."""
        if self._plan is None:  # N > BLOCKED_FFT_ABOVE: the blocked transform (exactly one of the two is set)
            assert self._blocked is not None
            return self._blocked(dst, 1.0)
        spec = self._plan.output_array
        np.square(spec.real, out=dst)
        np.square(spec.imag, out=self._tmp2)
        dst += self._tmp2
        return dst

    def _scratch(self) -> np.ndarray:
        if self._tmp is None:
            self._tmp = np.empty((self.fft_size, self.fft_size), dtype=np.float32)
        return self._tmp

    def accumulate(self, opd_m: np.ndarray, acc: np.ndarray, weight: float = 1.0) -> np.ndarray:
        """Add ``weight · psf(opd_m)`` to ``acc`` in place.

        For long exposures: the mean PSF of K frames is the accumulation with weight 1/K.
        Allocates nothing (with the blocked transform, a scratch array on first use).

        Parameters
        ----------
        opd_m : ndarray of float32, shape (n, n)
            Pupil OPD (m), row = y.
        acc : ndarray of float32 or float64, shape (N, N)
            Accumulator, updated in place.
        weight : float, default 1.0
            Weight of this frame's PSF (dimensionless).

        Returns
        -------
        ndarray, shape (N, N)
            ``acc``.

        Raises
        ------
        ValueError
            If ``opd_m`` is not (n, n).
        """
        self._field_spectrum(opd_m)
        tmp = self._intensity_into(self._scratch())
        tmp *= np.float32(float(weight) * float(self._norm))
        acc += tmp
        return acc

    def strehl(self, opd_m: np.ndarray) -> float:
        """Return the peak Strehl ratio for a pupil OPD.

        Parameters
        ----------
        opd_m : ndarray of float32, shape (n, n)
            Pupil OPD (m), row = y.

        Returns
        -------
        float
            max(PSF) / max(diffraction PSF), same sampling (dimensionless).

        Raises
        ------
        ValueError
            If ``opd_m`` is not (n, n).
        """
        self._field_spectrum(opd_m)
        tmp = self._intensity_into(self._scratch())
        return float(tmp.max()) * float(self._norm) / self.diffraction_peak

    def field_of_view_rad(self) -> float:
        """Return the full field of view of the PSF array.

        Returns
        -------
        float
            N · pixel_scale_rad = λ/dx (radians).
        """
        return self.fft_size * self.pixel_scale_rad


class PSFBatch:
    """The PSFs of several targets that share a pupil and an FFT size, from one FFT plan.

    Each PSF is bit for bit what its own :class:`PSFImager` (``psf``) gives; what does not depend on
    the target is done once for all of them: the phase, its cosine and sine as (T, n, n) passes, and
    every transform through the first imager's plan and scratch (one set, cache-resident, instead of
    cycling through each imager's own). Not thread-safe with that imager's own ``psf``.

    Parameters
    ----------
    imagers : sequence of PSFImager
        T ≥ 1 imagers of the same pupil (n, n) and FFT size N ≤ ``BLOCKED_FFT_ABOVE``; the
        wavelengths may differ.

    Raises
    ------
    ValueError
        If the imagers differ in pupil or FFT size, or use the blocked transform.
    """

    def __init__(self, imagers):
        imagers = list(imagers)
        if not imagers:
            raise ValueError("PSFBatch needs at least one imager")
        first = imagers[0]
        n, N = first.n, first.fft_size
        for im in imagers:
            if im.fft_size != N or im.n != n or not np.array_equal(im.pupil, first.pupil):
                raise ValueError("PSFBatch: every imager must have the same pupil and FFT size")
            if im._blocked is not None:
                raise ValueError(f"PSFBatch: FFT size {N} uses the blocked transform (> {BLOCKED_FFT_ABOVE})")
        T = len(imagers)
        self.n, self.fft_size, self.count = n, N, T
        # the first imager's own plan and scratch (the same shape, hence the same transform): no second
        # set of four (N, N) complex buffers, which at N = 4096 would be 0.5 GB
        assert first._plan is not None and first._tmp2 is not None
        self._plan = first._plan
        sub = self._plan.input_array[:n, :n]
        self._sub_re, self._sub_im = sub.real, sub.imag
        self._sub_f = self._plan.input_array.view(np.float32)[:n, : 2 * n]  # (re, im) pairs of the corner
        self._pupil_t = first._pupil_t
        self._ramp = first._ramp
        self._k = np.array([im._k for im in imagers], dtype=np.float32).reshape(T, 1, 1)
        self._norm = np.array([im._norm for im in imagers], dtype=np.float32).reshape(T, 1, 1)
        self._phase = np.empty((T, n, n), dtype=np.float32)
        self._cos = np.empty((T, n, n), dtype=np.float32)
        self._sin = np.empty((T, n, n), dtype=np.float32)
        self._tmp = first._tmp2

    def psfs(self, opds_m: np.ndarray, out: np.ndarray, long_exposure: np.ndarray | None = None) -> np.ndarray:
        """PSF of every target, each of sum 1, into ``out``; optionally added to a long exposure.

        Parameters
        ----------
        opds_m : ndarray of float32, shape (T, n, n)
            Pupil OPD of each target (m), row = y.
        out : ndarray of float32, shape (T, N, N)
            Destination (C-contiguous), row = y, zero frequency at pixel (N//2, N//2).
        long_exposure : ndarray of float64, shape (T, N, N), optional
            C-contiguous running sum: ``long_exposure += out`` (each PSF while it is in cache).

        Returns
        -------
        ndarray of float32, shape (T, N, N)
            ``out``; ``out[t]`` equals ``imagers[t].psf(opds_m[t])`` bit for bit, with the compiled
            loops (:mod:`aosim.optics.intensity_kernels`) or their NumPy twins alike.
        """
        T, n, N = self.count, self.n, self.fft_size
        if opds_m.shape != (T, n, n):
            raise ValueError(f"opds_m must be ({T}, {n}, {n}), got {opds_m.shape}")
        # the compiled loops do not check bounds: every destination is checked here, for both paths
        if out.shape != (T, N, N) or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"out must be C-contiguous float32 ({T}, {N}, {N}), got {out.dtype} {out.shape}")
        if long_exposure is not None and (
            long_exposure.shape != (T, N, N)
            or long_exposure.dtype != np.float64
            or not long_exposure.flags.c_contiguous
        ):
            raise ValueError(
                f"long_exposure must be C-contiguous float64 ({T}, {N}, {N}), "
                f"got {long_exposure.dtype} {long_exposure.shape}"
            )
        ph = self._phase
        np.multiply(opds_m.transpose(0, 2, 1), self._k, out=ph, casting="unsafe")
        ph += self._ramp
        np.cos(ph, out=self._cos)
        np.sin(ph, out=self._sin)
        kernels = imaging_kernels()
        for t in range(T):
            if kernels is not None:
                kernels.fill_field(self._cos[t], self._sin[t], self._pupil_t, self._sub_f)
                spec_f = self._plan().view(np.float32)
                if long_exposure is None:
                    kernels.intensity_into(spec_f, self._norm[t, 0, 0], out[t])
                else:
                    kernels.intensity_accumulate(spec_f, self._norm[t, 0, 0], out[t], long_exposure[t])
                continue
            np.multiply(self._cos[t], self._pupil_t, out=self._sub_re)
            np.multiply(self._sin[t], self._pupil_t, out=self._sub_im)
            spec = self._plan()
            dst = out[t]
            np.square(spec.real, out=dst)
            np.square(spec.imag, out=self._tmp)
            dst += self._tmp
            dst *= self._norm[t]  # here, while dst is in cache
            if long_exposure is not None:
                long_exposure[t] += dst
        return out
