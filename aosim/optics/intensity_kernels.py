"""Compiled inner loops of the PSF imaging (:mod:`aosim.services.science.imaging`): the field and |·|².

Each kernel does in one pass what the NumPy twin in the imaging module does in several (cos · pupil
and sin · pupil into the FFT input; |X|² · norm and the long-exposure sum), with the same float32
operations in the same order, so the results are bit for bit the same: numba does not contract a
multiply and an add into one fused operation unless ``fastmath`` is on, and it is off.

Chosen with the layer reads (:func:`aosim.optics.propagation.kernels_compiled`); compiled once per
machine and cached next to this file. Cost O(n²) and O(N²) per PSF, memory O(1).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_compiled = njit(cache=True, nogil=True, boundscheck=False)


@_compiled
def fill_field(cos_t, sin_t, pupil_t, sub_f):
    """Write the pupil field P·cos φ + i P·sin φ into the FFT input's pupil corner.

    Compiled for C-contiguous (n, n) inputs and a strided corner, as the camera passes them
    (:func:`warm_up` loads that signature).

    Parameters
    ----------
    cos_t, sin_t : ndarray of float32, shape (n, n)
        cos φ and sin φ of the (transposed) pupil phase.
    pupil_t : ndarray of float32, shape (n, n)
        Transposed pupil transmission P.
    sub_f : ndarray of float32, shape (n, 2n)
        The pupil corner of the FFT input seen as (re, im) pairs (rows may be strided), overwritten.
    """
    n = cos_t.shape[1]
    for i in range(cos_t.shape[0]):
        c, s, p, d = cos_t[i], sin_t[i], pupil_t[i], sub_f[i]
        for j in range(n):
            d[2 * j] = c[j] * p[j]
            d[2 * j + 1] = s[j] * p[j]


@_compiled
def intensity_into(spec_f, norm, dst):
    """Write (Re² + Im²) · norm into ``dst``, row by row.

    Parameters
    ----------
    spec_f : ndarray of float32, shape (N, 2N)
        The transform X seen as (re, im) pairs.
    norm : float32
        Normalisation (1 / (N² Σ P²) for a PSF of sum 1).
    dst : ndarray of float32, shape (N, N)
        Destination, overwritten.
    """
    n1 = dst.shape[1]
    for i in range(dst.shape[0]):
        s, d = spec_f[i], dst[i]
        for j in range(n1):
            re = s[2 * j]
            im = s[2 * j + 1]
            d[j] = (re * re + im * im) * norm


@_compiled
def intensity_accumulate(spec_f, norm, dst, long_exposure):
    """:func:`intensity_into`, then long_exposure += dst (float64), one row at a time (cache-resident).

    The maximum is left to NumPy: a running maximum in these loops would stop their vectorisation.

    Parameters
    ----------
    spec_f : ndarray of float32, shape (N, 2N)
        The transform X seen as (re, im) pairs.
    norm : float32
        Normalisation.
    dst : ndarray of float32, shape (N, N)
        Destination, overwritten.
    long_exposure : ndarray of float64, shape (N, N)
        Running sum, changed in place.
    """
    n1 = dst.shape[1]
    for i in range(dst.shape[0]):
        s, d, acc = spec_f[i], dst[i], long_exposure[i]
        for j in range(n1):
            re = s[2 * j]
            im = s[2 * j + 1]
            d[j] = (re * re + im * im) * norm
        for j in range(n1):
            acc[j] += d[j]


def warm_up() -> None:
    """Load every kernel (from numba's cache, or compile it) for the array types the imaging passes."""
    f = np.zeros((4, 8), dtype=np.float32)
    q = np.zeros((4, 4), dtype=np.float32)
    q2 = np.zeros((2, 2), dtype=np.float32)
    fill_field(q2, q2, q2, f[:2, :4])  # what the camera passes: the pupil corner of a padded input
    fill_field(q, q, q, f)  # the whole input (n = N)
    intensity_into(f, np.float32(1.0), q)
    intensity_accumulate(f, np.float32(1.0), q, np.zeros((4, 4)))
