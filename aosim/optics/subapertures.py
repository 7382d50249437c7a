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
    """Return the valid-sub-aperture mask and illuminated fractions.

    Parameters
    ----------
    pupil : ndarray, shape (n, n)
        Pupil transmission (dimensionless); n a multiple of ``n_subaps``.
    n_subaps : int
        Sub-apertures across the pupil.
    valid_threshold : float, default 0.5
        Minimum mean transmission of a valid sub-aperture (dimensionless, 0 < t <= 1).

    Returns
    -------
    valid : ndarray of bool, shape (n_subaps, n_subaps)
        True where the mean transmission is at least ``valid_threshold``.
    fraction : ndarray of float64, shape (n_subaps, n_subaps)
        Mean transmission of each sub-aperture.
    """
    n = pupil.shape[0]
    p = n // n_subaps
    frac = np.asarray(pupil, dtype=np.float64).reshape(n_subaps, p, n_subaps, p).mean(axis=(1, 3))
    # the tolerance keeps a sub-aperture lit exactly at the threshold valid despite float rounding
    return frac >= valid_threshold - 1e-12, frac


def row_shards(valid: np.ndarray, count: int) -> list[tuple[int, int]]:
    """Split the rows of sub-apertures into ``count`` contiguous bands of about equal work.

    Parameters
    ----------
    valid : ndarray of bool, shape (n_subaps, n_subaps)
        Valid-sub-aperture mask (see :func:`valid_subapertures`).
    count : int
        Number of bands, 1 … the number of rows holding a valid sub-aperture.

    Returns
    -------
    list of (int, int)
        ``[(r0, r1), …]``: band j holds rows r0 … r1 − 1; the bands cover every row in order, each
        holds at least one valid sub-aperture, and their valid counts are as equal as whole rows
        allow (cut where the running count is nearest j·n_valid/count). Valid sub-apertures being
        numbered row-major, band j is a contiguous range of the slope vector's sub-apertures.

    Raises
    ------
    ValueError
        When ``count`` is outside 1 … the number of rows holding a valid sub-aperture.
    """
    counts = np.asarray(valid, dtype=bool).sum(axis=1)
    lit = np.flatnonzero(counts)
    if not 1 <= count <= len(lit):
        raise ValueError(f"{count} bands of {len(lit)} rows holding a valid sub-aperture")
    cum = np.cumsum(counts[lit])
    ends: list[int] = []  # band j ends after lit row ends[j] − 1 (an index into lit)
    for j in range(1, count):
        target = cum[-1] * j / count
        k = int(np.searchsorted(cum, target))
        if k > 0 and abs(cum[k - 1] - target) <= abs(cum[k] - target):
            k -= 1
        end = min(max(k + 1, (ends[-1] if ends else 0) + 1), len(lit) - (count - j))
        ends.append(end)
    starts = [0] + ends
    n_rows = valid.shape[0]
    return [
        (0 if j == 0 else int(lit[starts[j]]), n_rows if j == count - 1 else int(lit[starts[j + 1]]))
        for j in range(count)
    ]
