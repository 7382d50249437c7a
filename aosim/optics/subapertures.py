"""Sub-aperture geometry of a square lenslet grid over a pupil, shared by the WFS and the DM.

Pupil (n, n), row = y, column = x, ``n_subaps`` sub-apertures across (n a multiple of it), p = n/n_subaps
pupil pixels per sub-aperture side: sub-aperture (i, j) covers rows i·p … (i+1)·p − 1 and columns
j·p … (j+1)·p − 1. A sub-aperture is valid when its mean pupil transmission is at least
``valid_threshold``; valid sub-apertures are numbered in row-major (i, then j) order, the order of
the slope vector (see :class:`aosim.ports.SlopesMeta`) and of a Fried DM's active corners.
"""

from __future__ import annotations

import numpy as np


def valid_subapertures(pupil: np.ndarray, n_subaps: int, valid_threshold: float = 0.5):
    """Valid-sub-aperture mask and illuminated fractions.

    Parameters
    ----------
    pupil : ndarray, shape (n, n)
        Pupil transmission (dimensionless); n a multiple of ``n_subaps``.
    n_subaps : int
        Sub-apertures across the pupil.
    valid_threshold : float
        Minimum mean transmission of a valid sub-aperture (dimensionless, 0 < t <= 1).

    Returns
    -------
    valid : ndarray of bool, shape (n_subaps, n_subaps)
    fraction : ndarray of float64, shape (n_subaps, n_subaps)
        Mean transmission of each sub-aperture.
    """
    n = pupil.shape[0]
    p = n // n_subaps
    frac = np.asarray(pupil, dtype=np.float64).reshape(n_subaps, p, n_subaps, p).mean(axis=(1, 3))
    # the tolerance keeps a sub-aperture lit exactly at the threshold valid despite float rounding
    return frac >= valid_threshold - 1e-12, frac
