"""Compiled inner loops of :mod:`aosim.optics.propagation`: a layer read along a pupil footprint.

Each kernel adds one layer's interpolated values into rows a … b − 1 of an (n, n) float32 output,
pixel by pixel in one pass (no temporaries), with the same float32 operations in the same order as
the NumPy passes they replace, so the results are bit for bit those of the passes: numba does not
contract a multiply and an add into one fused operation unless ``fastmath`` is on, and it is off.
The callers check every index against the window first (``boundscheck`` is off here).

Compiled once per machine on first use and cached next to this file (``cache=True``); cost grows
as O(n² · L) per line of sight, memory O(1).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_compiled = njit(cache=True, nogil=True, boundscheck=False)


@_compiled
def add_shifted_bilinear(layer, ix, iy, weights, out, a, b):
    """Add a uniformly shifted, bilinearly interpolated layer into ``out[a:b]``.

    out[q, p] += Σ_t w_t · layer[iy + dy_t + q, ix + dx_t + p] for the terms t = (dx, dy) = (0, 0),
    (1, 0), (0, 1), (1, 1) in that order; a zero weight is skipped and a weight of one adds the
    value itself (as the NumPy passes did, which keeps a zero's sign).

    Parameters
    ----------
    layer : ndarray of float32, shape (M, M)
        OPD window (m), row = y, column = x.
    ix, iy : int
        Window column and row read by output pixel (0, 0) for the (0, 0) term.
    weights : ndarray of float32, shape (4,)
        The bilinear weights (1−fx)(1−fy), fx(1−fy), (1−fx)fy, fx·fy.
    out : ndarray of float32, shape (n, n)
        Accumulator (m), changed in place.
    a, b : int
        Output rows a … b − 1.
    """
    n = out.shape[1]
    w0, w1, w2, w3 = weights[0], weights[1], weights[2], weights[3]
    if w0 != 0.0 and w1 != 0.0 and w2 != 0.0 and w3 != 0.0:
        # one pass, the four terms added to each pixel in the same order as four passes would
        for q in range(a, b):
            top = layer[iy + q, ix : ix + n + 1]
            bot = layer[iy + 1 + q, ix : ix + n + 1]
            dst = out[q]
            for p in range(n):
                v = dst[p]
                v += w0 * top[p]
                v += w1 * top[p + 1]
                v += w2 * bot[p]
                v += w3 * bot[p + 1]
                dst[p] = v
        return
    for t in range(4):
        w = weights[t]
        if w == 0.0:
            continue
        dx = t & 1
        dy = t >> 1
        for q in range(a, b):
            # 1-D rows indexed from 0: no negative-index handling in the loop, which then vectorises
            src = layer[iy + dy + q, ix + dx : ix + dx + n]
            dst = out[q]
            if w == 1.0:
                for p in range(n):
                    dst[p] += src[p]
            else:
                for p in range(n):
                    dst[p] += w * src[p]


@_compiled
def add_shifted_bilinear_many(layer, ix, iy, weights, out):
    """Add one layer at K uniform shifts into ``out[d]``: :func:`add_shifted_bilinear` per direction.

    Parameters
    ----------
    layer : ndarray of float32, shape (M, M)
        OPD window (m).
    ix, iy : ndarray of int64, shape (K,)
        Window column and row read by output pixel (0, 0) of each direction.
    weights : ndarray of float32, shape (K, 4)
        Each direction's bilinear weights.
    out : ndarray of float32, shape (K, n, n)
        Accumulators (m), changed in place.
    """
    for d in range(out.shape[0]):
        add_shifted_bilinear(layer, ix[d], iy[d], weights[d], out[d], 0, out.shape[1])


@_compiled
def add_scaled_bilinear(layer, ax, ay, offsets, out, a, b):
    """Add a bilinearly interpolated footprint with per-pixel coordinates (the cone effect) into ``out[a:b]``.

    Output pixel (q, p) reads the window at x = ax + offsets[p], y = ay + offsets[q]:
    out[q, p] += (L[y0, x0]·(1−fx) + L[y0, x1]·fx)·(1−fy) + (L[y1, x0]·(1−fx) + L[y1, x1]·fx)·fy with
    x0 = ⌊x⌋, x1 = min(x0 + 1, M − 1), fx = x − x0 rounded to float32 (y likewise): the x pass once per
    window row the rows touch, then the y pass, as float32.

    Parameters
    ----------
    layer : ndarray of float32, shape (M, M)
        OPD window (m).
    ax, ay : float
        Window coordinates (px) of the line of sight.
    offsets : ndarray of float64, shape (n,)
        Footprint offsets s·(p − (n − 1)/2) (px), increasing.
    out : ndarray of float32, shape (n, n)
        Accumulator (m), changed in place.
    a, b : int
        Output rows a … b − 1, a < b.
    """
    n = out.shape[1]
    last = layer.shape[0] - 1
    one = np.float32(1.0)
    ix = np.empty(n, dtype=np.uint64)
    ix1 = np.empty(n, dtype=np.uint64)
    fx = np.empty(n, dtype=np.float32)
    for p in range(n):
        c = ax + offsets[p]
        i = np.floor(c)
        ix[p] = np.uint64(i)
        ix1[p] = np.uint64(min(i + 1.0, last))
        fx[p] = np.float32(c - i)
    y_first = np.uint64(np.floor(ay + offsets[a]))
    y_last = np.uint64(min(np.floor(ay + offsets[b - 1]) + 1.0, last))
    rows_x = np.empty((y_last + 1 - y_first, n), dtype=np.float32)
    for r in range(rows_x.shape[0]):
        src = layer[y_first + r]
        dst = rows_x[r]
        for p in range(n):
            f = fx[p]
            dst[p] = src[ix[p]] * (one - f) + src[ix1[p]] * f
    for q in range(a, b):
        c = ay + offsets[q]
        i = np.floor(c)
        gy = np.float32(c - i)
        top = rows_x[np.uint64(i) - y_first]
        bot = rows_x[np.uint64(min(i + 1.0, last)) - y_first]
        dst = out[q]
        gy0 = one - gy
        for p in range(n):
            dst[p] += top[p] * gy0 + bot[p] * gy
