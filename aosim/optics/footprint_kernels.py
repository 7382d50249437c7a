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


@_compiled
def add_shifted_cubic(layer, ix, iy, wx, wy, out, a, b):
    """Add a uniformly shifted layer, interpolated with Keys' cubic convolution, into ``out[a:b]``.

    out[q, p] += Σ_i wx[i] · (Σ_j wy[j] · layer[iy − 1 + j + q, ix − 1 + i + p]): the y pass (j = 0 … 3
    in order, as float32) over the n + 3 window columns, then the x pass (i = 0 … 3 in order). An axis
    whose fraction is 0 reads one tap (weights (0, 1, 0, 0)): an integer shift is an exact copy and
    needs no window pixel beyond the footprint.

    Parameters
    ----------
    layer : ndarray of float32, shape (M, M)
        OPD window (m), row = y, column = x.
    ix, iy : int
        Window column and row of the (0, 0) output pixel's interpolation point, rounded down.
    wx, wy : ndarray of float32, shape (4,)
        Keys weights of the taps −1, 0, 1, 2 along x and along y.
    out : ndarray of float32, shape (n, n)
        Accumulator (m), changed in place.
    a, b : int
        Output rows a … b − 1.
    """
    n = out.shape[1]
    x_taps = 1 if wx[0] == 0.0 and wx[2] == 0.0 and wx[3] == 0.0 else 4
    y_taps = 1 if wy[0] == 0.0 and wy[2] == 0.0 and wy[3] == 0.0 else 4
    x_first = ix if x_taps == 1 else ix - 1
    y_first = iy if y_taps == 1 else iy - 1
    width = n + x_taps - 1
    col = np.empty(width, dtype=np.float32)
    for q in range(a, b):
        if y_taps == 1:
            col[:] = layer[iy + q, x_first : x_first + width]
        else:
            r0 = layer[y_first + q, x_first : x_first + width]
            r1 = layer[y_first + q + 1, x_first : x_first + width]
            r2 = layer[y_first + q + 2, x_first : x_first + width]
            r3 = layer[y_first + q + 3, x_first : x_first + width]
            w0, w1, w2, w3 = wy[0], wy[1], wy[2], wy[3]
            for p in range(width):
                col[p] = w0 * r0[p] + w1 * r1[p] + w2 * r2[p] + w3 * r3[p]
        dst = out[q]
        if x_taps == 1:
            for p in range(n):
                dst[p] += col[p]
        else:
            v0, v1, v2, v3 = wx[0], wx[1], wx[2], wx[3]
            for p in range(n):
                dst[p] += v0 * col[p] + v1 * col[p + 1] + v2 * col[p + 2] + v3 * col[p + 3]


@_compiled
def add_shifted_cubic_many(layer, ix, iy, wx, wy, out):
    """Add one layer at K uniform shifts into ``out[d]``: :func:`add_shifted_cubic` per direction.

    Parameters
    ----------
    layer : ndarray of float32, shape (M, M)
        OPD window (m).
    ix, iy : ndarray of int64, shape (K,)
        Rounded-down window coordinates of each direction's (0, 0) output pixel.
    wx, wy : ndarray of float32, shape (K, 4)
        Each direction's Keys weights along x and y.
    out : ndarray of float32, shape (K, n, n)
        Accumulators (m), changed in place.
    """
    for d in range(out.shape[0]):
        add_shifted_cubic(layer, ix[d], iy[d], wx[d], wy[d], out[d], 0, out.shape[1])


@_compiled
def _keys4(f):
    """Return :func:`keys_weights` of ``f`` as four float32 scalars (the same float64 arithmetic, rounded)."""
    f2 = f * f
    f3 = f2 * f
    return (
        np.float32(0.5 * (-f3 + 2.0 * f2 - f)),
        np.float32(1.5 * f3 - 2.5 * f2 + 1.0),
        np.float32(-1.5 * f3 + 2.0 * f2 + 0.5 * f),
        np.float32(0.5 * (f3 - f2)),
    )


@_compiled
def keys_weights(f):
    """Return Keys' cubic-convolution weights (a = −1/2) of the taps −1, 0, 1, 2 for a fraction ``f``.

    Parameters
    ----------
    f : float
        Fraction in [0, 1) of the interpolation point past tap 0 (pixels).

    Returns
    -------
    ndarray of float32, shape (4,)
        Weights, computed in float64 and rounded; they sum to 1 and are (0, 1, 0, 0) at f = 0.
    """
    w = np.empty(4, dtype=np.float32)
    w[0], w[1], w[2], w[3] = _keys4(f)
    return w


@_compiled
def add_scaled_cubic(layer, ax, ay, offsets, out, a, b):
    """Add a footprint with per-pixel coordinates (the cone effect), Keys-cubic interpolated, into ``out[a:b]``.

    Output pixel (q, p) reads the window at x = ax + offsets[p], y = ay + offsets[q] with the taps
    ⌊x⌋ − 1 … ⌊x⌋ + 2 (and the same along y), clamped to the window (a clamped tap has weight 0 where
    the caller's check allows it): the x pass once per window row the rows touch, then the y pass, as
    float32, taps in increasing order.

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
    cols = np.empty((n, 4), dtype=np.uint64)
    wx = np.empty((n, 4), dtype=np.float32)
    for p in range(n):
        c = ax + offsets[p]
        i = np.floor(c)
        wx[p, 0], wx[p, 1], wx[p, 2], wx[p, 3] = _keys4(c - i)  # no (4,) array per pixel
        for t in range(4):
            cols[p, t] = np.uint64(min(max(i - 1.0 + t, 0.0), last))
    y_first = np.floor(ay + offsets[a]) - 1.0
    y_end = np.floor(ay + offsets[b - 1]) + 3.0  # one past the last tap
    y0 = np.uint64(max(y_first, 0.0))
    y1 = np.uint64(min(y_end, last + 1.0))
    rows_x = np.empty((int(y1 - y0), n), dtype=np.float32)
    for r in range(rows_x.shape[0]):
        src = layer[y0 + r]
        dst = rows_x[r]
        for p in range(n):
            dst[p] = (
                wx[p, 0] * src[cols[p, 0]]
                + wx[p, 1] * src[cols[p, 1]]
                + wx[p, 2] * src[cols[p, 2]]
                + wx[p, 3] * src[cols[p, 3]]
            )
    for q in range(a, b):
        c = ay + offsets[q]
        i = np.floor(c)
        w0, w1, w2, w3 = _keys4(c - i)
        t0 = rows_x[np.uint64(min(max(i - 1.0, 0.0), last)) - y0]
        t1 = rows_x[np.uint64(min(max(i, 0.0), last)) - y0]
        t2 = rows_x[np.uint64(min(max(i + 1.0, 0.0), last)) - y0]
        t3 = rows_x[np.uint64(min(max(i + 2.0, 0.0), last)) - y0]
        dst = out[q]
        for p in range(n):
            dst[p] += w0 * t0[p] + w1 * t1[p] + w2 * t2[p] + w3 * t3[p]


def warm_up() -> None:
    """Load every kernel (from numba's cache, or compile it) for the array types the propagation passes.

    The first kernel a process calls also initialises numba's compiler (about a second); the zygote
    (:mod:`aosim.runtime.zygote`) calls this once before it forks the workers, which then start with
    the kernels loaded.
    """
    layer = np.zeros((8, 8), dtype=np.float32)
    out = np.zeros((2, 2, 2), dtype=np.float32)
    w4 = np.full(4, 0.25, dtype=np.float32)
    w = np.full((2, 4), 0.25, dtype=np.float32)
    at = np.full(2, 3, dtype=np.int64)
    offsets = np.array([-0.5, 0.5])
    offsets.setflags(write=False)  # as propagation's cached cone offsets: numba compiles read-only arrays apart
    add_shifted_bilinear(layer, 3, 3, w4, out[0], 0, 2)
    add_shifted_bilinear_many(layer, at, at, w, out)
    add_scaled_bilinear(layer, 3.5, 3.5, offsets, out[0], 0, 2)
    add_shifted_cubic(layer, 3, 3, w4, w4, out[0], 0, 2)
    add_shifted_cubic_many(layer, at, at, w, w, out)
    add_scaled_cubic(layer, 3.5, 3.5, offsets, out[0], 0, 2)
    keys_weights(0.5)
