"""Reusable, deterministic pyFFTW plans for complex64 2-D transforms.

Determinism: every plan is made once with the fixed planner flag ``FFTW_ESTIMATE`` and no wisdom
import, so identical inputs give bit-identical outputs in every process on the same machine
(``FFTW_MEASURE``/``PATIENT`` time candidate algorithms and may pick a different one, hence
different rounding, in each process). Buffers come from ``pyfftw.empty_aligned`` (SIMD-aligned)
and are created once; the plan is executed in place on them, nothing is allocated per call.

Speed: with ``FFTW_ESTIMATE`` a single 2-D plan of a 256² complex64 array runs ~7× slower here
than a measured one, because the heuristic picks a poor strided column pass. :class:`FFT2`
therefore does the 2-D transform as two batched contiguous 1-D passes with an explicit
transpose between them (row-column algorithm), as fast as an ``FFTW_MEASURE`` 2-D plan and
still deterministic. It also skips the rows known to be zero (``nonzero_rows``), which halves
the first pass for a zero-padded pupil.

Transforms are unnormalised in the forward direction, X[k0, k1] = Σ x[n0, n1]
e^{−2πi (k0 n0/N0 + k1 n1/N1)}, and normalised by 1/(N0·N1) in the backward one (sign +).
"""

from __future__ import annotations

import numpy as np

_FLAGS = ("FFTW_ESTIMATE",)


class FFT2:
    """2-D complex64 DFT of fixed shape (N0, N1), planned once, executed many times.

    Usage: write into ``input_array`` (complex64 (N0, N1); keep the object, do not rebind it),
    call the plan, read ``output_array``; it is overwritten by the next call.

    Parameters
    ----------
    shape : tuple of (int, int) or int
        (N0, N1), or N for a square transform (pixels).
    direction : {"forward", "backward"}, default "forward"
        ``"forward"`` (e^{−2πi…}, unnormalised) or ``"backward"`` (e^{+2πi…}, × 1/(N0 N1)).
    nonzero_rows : int, optional
        Only rows 0 … nonzero_rows−1 of ``input_array`` are read; the others are treated as zero
        whatever they hold (default: all N0 rows).
    transposed_output : bool, default False
        If True, ``output_array`` has shape (N1, N0) and holds the transpose of the DFT,
        output[k1, k0] = X[k0, k1] (saves the final transpose copy); if False ``output_array``
        is (N0, N1) with output[k0, k1] = X[k0, k1].
    threads : int, default 1
        FFTW threads.

    Raises
    ------
    ValueError
        For an unknown ``direction`` or ``nonzero_rows`` outside 1 … N0.
    """

    def __init__(
        self,
        shape: tuple[int, int] | int,
        direction: str = "forward",
        nonzero_rows: int | None = None,
        transposed_output: bool = False,
        threads: int = 1,
    ):
        if isinstance(shape, (int, np.integer)):
            shape = (int(shape), int(shape))
        n0, n1 = int(shape[0]), int(shape[1])
        self.shape = (n0, n1)
        if direction not in ("forward", "backward"):
            raise ValueError(f"direction must be 'forward' or 'backward', got {direction!r}")
        m = n0 if nonzero_rows is None else int(nonzero_rows)
        if not 1 <= m <= n0:
            raise ValueError(f"nonzero_rows must be in 1…{n0}, got {nonzero_rows}")
        self.direction = direction
        self.nonzero_rows = m
        self.transposed_output = bool(transposed_output)
        fdir = "FFTW_FORWARD" if direction == "forward" else "FFTW_BACKWARD"
        kw = dict(direction=fdir, flags=_FLAGS, threads=int(threads))

        import pyfftw  # here, not at the top: it imports scipy.fft, which validating a manifest needs not

        def buf(s):
            a = pyfftw.empty_aligned(s, dtype=np.complex64)
            a[...] = 0
            return a

        self.input_array = buf((n0, n1))
        self._pass1_out = buf((m, n1))  # rows transformed along axis 1
        self._trans = buf((n1, n0))  # its transpose; columns m… stay zero
        self._trans_view = self._trans[:, :m]
        self._pass2_out = buf((n1, n0))  # transformed along axis 0 (as rows)
        self._p1 = pyfftw.FFTW(self.input_array[:m], self._pass1_out, axes=(1,), **kw)
        self._p2 = pyfftw.FFTW(self._trans, self._pass2_out, axes=(1,), **kw)
        if self.transposed_output:
            self.output_array = self._pass2_out
            self._final = None
        else:
            self.output_array = buf((n0, n1))
            self._final = self._pass2_out.T
        self._scale = np.float32(1.0 / (n0 * n1)) if direction == "backward" else None

    def __call__(self) -> np.ndarray:
        """Transform ``input_array`` into ``output_array`` and return ``output_array``.

        Returns
        -------
        ndarray of complex64, shape (N0, N1), or (N1, N0) if ``transposed_output``
            ``output_array``, overwritten by the next call.
        """
        self._p1.execute()
        np.copyto(self._trans_view, self._pass1_out.T)
        self._p2.execute()
        if self._final is not None:
            np.copyto(self.output_array, self._final)
        if self._scale is not None:
            self.output_array *= self._scale
        return self.output_array


class PaddedIntensityFFT:
    """Scaled intensity s·|X|² of the DFT of an (n, n) complex64 field zero-padded to (N, N), in blocks.

    For PSFs too large for :class:`FFT2`'s four (N, N) buffers (an ELT's 4096² pupil padded to
    8192²: 2.1 GB): pass 1 transforms the n non-zero rows in place in one (n, N) buffer; pass 2
    transforms ``block`` output rows at a time, each from a transposed slice of pass 1, and writes
    their intensity straight into the caller's (N, N) float32 array. Memory: 8 n N + 8 b N bytes
    (0.28 GB at n = 4096, N = 8192), against 32 N² for FFT2. Deterministic (FFTW_ESTIMATE, fixed
    batch shapes), unnormalised forward transform as in :class:`FFT2`.

    Usage: write the field, **transposed** (row = x), into ``input_array`` (complex64 (n, n)); call
    with ``out`` (float32 C-contiguous (N, N)) and the scale s; ``out[ky, kx] = s |X[kx, ky]ᵀ|²``,
    i.e. the intensity in the normal orientation (row = y), as ``FFT2(..., transposed_output=True)``.

    Parameters
    ----------
    n : int
        Pixels across the field, 1 ≤ n ≤ N.
    N : int
        Pixels across the padded transform.
    block : int, default 256
        Output rows per pass-2 batch; the largest divisor of N not above it is used.
    threads : int, default 1
        FFTW threads.

    Raises
    ------
    ValueError
        Unless 1 ≤ n ≤ N.
    """

    def __init__(self, n: int, N: int, block: int = 256, threads: int = 1):
        if not 1 <= n <= N:
            raise ValueError(f"need 1 ≤ n ≤ N, got n = {n}, N = {N}")
        b = max(d for d in range(1, min(block, N) + 1) if N % d == 0)  # fixed batch shape
        self.n, self.N, self.block = n, N, b
        kw = dict(direction="FFTW_FORWARD", flags=_FLAGS, threads=int(threads))
        import pyfftw  # here, not at the top: it imports scipy.fft, which validating a manifest needs not

        self._rows = pyfftw.empty_aligned((n, N), dtype=np.complex64)
        self._rows[...] = 0
        self.input_array = self._rows[:, :n]
        self._p1 = pyfftw.FFTW(self._rows, self._rows, axes=(1,), **kw)
        self._cols = pyfftw.empty_aligned((b, N), dtype=np.complex64)
        self._cols[...] = 0
        self._p2 = pyfftw.FFTW(self._cols, self._cols, axes=(1,), **kw)
        self._square = np.empty((b, N), dtype=np.float32)

    def __call__(self, out: np.ndarray, scale) -> np.ndarray:
        """Compute out = scale · |DFT(padded input)|² (row = y).

        Parameters
        ----------
        out : ndarray of float32, shape (N, N)
            C-contiguous destination, row = y.
        scale : float
            The scale s.

        Returns
        -------
        ndarray of float32, shape (N, N)
            ``out``.
        """
        n, N, b = self.n, self.N, self.block
        self._rows[:, n:] = 0  # pass 1 ran in place: the padding holds last call's spectrum
        self._p1.execute()
        cols = self._cols
        for j0 in range(0, N, b):
            np.copyto(cols[:, :n], self._rows[:, j0 : j0 + b].T)
            cols[:, n:] = 0
            self._p2.execute()
            dst = out[j0 : j0 + b]
            np.square(cols.real, out=dst)
            np.square(cols.imag, out=self._square)
            dst += self._square
            dst *= np.float32(scale)
        return out
