"""NumPy twins of :mod:`aosim.optics.footprint_kernels`: the same functions, the same bits, no numba.

Each function has the signature and the float32 operations, in the same order, of its compiled twin
(tested bit for bit in ``tests/optics/test_propagation.py``), done as whole-array NumPy passes with
temporaries. They cost more per call and nothing to start: a short run reads its layers with these
and never imports numba (:func:`aosim.optics.propagation.prefer_kernels_for`).
"""

from __future__ import annotations

import numpy as np

from aosim.optics.propagation import _scratch_buffer  # the per-thread work arrays the propagation keeps


def add_shifted_bilinear(layer, ix, iy, weights, out, a, b):
    """Add a uniformly shifted, bilinearly read layer into ``out[a:b]`` (see the compiled twin).

    Parameters
    ----------
    layer : ndarray of float32, shape (M, M)
        OPD window (m).
    ix, iy : int
        Window column and row read by output pixel (0, 0) for the (0, 0) term.
    weights : ndarray of float32, shape (4,)
        The bilinear weights of the terms (0, 0), (1, 0), (0, 1), (1, 1).
    out : ndarray of float32, shape (n, n)
        Accumulator (m), changed in place.
    a, b : int
        Output rows a … b − 1.
    """
    n = out.shape[1]
    for t in range(4):
        w = weights[t]
        if w == 0.0:
            continue
        dx, dy = t & 1, t >> 1
        block = layer[iy + dy + a : iy + dy + b, ix + dx : ix + dx + n]
        if w == 1.0:
            out[a:b] += block
        else:  # into a kept work array: a star's read allocates nothing per call
            tmp = _scratch_buffer(block.shape, "twin")
            np.multiply(block, w, out=tmp)
            out[a:b] += tmp


def add_shifted_bilinear_many(layer, ix, iy, weights, out):
    """Add one layer at K uniform shifts into ``out[d]`` (see the compiled twin).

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
        add_shifted_bilinear(layer, int(ix[d]), int(iy[d]), weights[d], out[d], 0, out.shape[1])


def _cone_taps(c: np.ndarray, last: int, taps: tuple[int, ...]):
    """Rounded-down coordinates ``c`` → (taps' indices clamped to 0 … last, float32 fractions)."""
    i = np.floor(c)
    idx = np.stack([np.clip(i + t, 0, last) for t in taps], axis=-1).astype(np.intp)
    return idx, (c - i).astype(np.float32)


def add_scaled_bilinear(layer, ax, ay, offsets, out, a, b):
    """Add a bilinearly read cone footprint into ``out[a:b]`` (see the compiled twin).

    Parameters
    ----------
    layer : ndarray of float32, shape (M, M)
        OPD window (m).
    ax, ay : float
        Window coordinates (px) of the line of sight.
    offsets : ndarray of float64, shape (n,)
        Footprint offsets (px), increasing.
    out : ndarray of float32, shape (n, n)
        Accumulator (m), changed in place.
    a, b : int
        Output rows a … b − 1, a < b.
    """
    last = layer.shape[0] - 1
    cols, fx = _cone_taps(ax + offsets, last, (0, 1))
    rows, fy = _cone_taps(ay + offsets[a:b], last, (0, 1))
    y0 = rows[0, 0]
    band = layer[y0 : rows[-1, 1] + 1]
    one = np.float32(1.0)
    rows_x = band[:, cols[:, 0]] * (one - fx) + band[:, cols[:, 1]] * fx
    gy = fy[:, None]
    out[a:b] += rows_x[rows[:, 0] - y0] * (one - gy) + rows_x[rows[:, 1] - y0] * gy


def add_shifted_cubic(layer, ix, iy, wx, wy, out, a, b):
    """Add a uniformly shifted layer read with Keys' cubic convolution into ``out[a:b]`` (see the twin).

    Parameters
    ----------
    layer : ndarray of float32, shape (M, M)
        OPD window (m).
    ix, iy : int
        Rounded-down window coordinates of the (0, 0) output pixel's interpolation point.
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
    x0 = ix if x_taps == 1 else ix - 1
    y0 = iy if y_taps == 1 else iy - 1
    width = n + x_taps - 1
    if y_taps == 1:
        col = layer[iy + a : iy + b, x0 : x0 + width]
    else:
        r = [layer[y0 + j + a : y0 + j + b, x0 : x0 + width] for j in range(4)]
        col = wy[0] * r[0] + wy[1] * r[1] + wy[2] * r[2] + wy[3] * r[3]
    if x_taps == 1:
        out[a:b] += col
    else:
        out[a:b] += (
            wx[0] * col[:, 0:n] + wx[1] * col[:, 1 : n + 1] + wx[2] * col[:, 2 : n + 2] + wx[3] * col[:, 3 : n + 3]
        )


def add_shifted_cubic_many(layer, ix, iy, wx, wy, out):
    """Add one layer at K uniform shifts, Keys-cubic read, into ``out[d]`` (see the compiled twin).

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
        add_shifted_cubic(layer, int(ix[d]), int(iy[d]), wx[d], wy[d], out[d], 0, out.shape[1])


def keys_weights(f):
    """Return Keys' cubic-convolution weights (a = −1/2) of the taps −1, 0, 1, 2 for a fraction ``f``.

    Parameters
    ----------
    f : float
        Fraction in [0, 1) past tap 0 (pixels).

    Returns
    -------
    ndarray of float32, shape (4,)
        Weights, computed in float64 and rounded.
    """
    return keys_weights_many(np.array([float(f)]))[0]


def keys_weights_many(f: np.ndarray) -> np.ndarray:
    """Return :func:`keys_weights` of each fraction in ``f``, bit for bit, in four vector passes.

    Parameters
    ----------
    f : ndarray of float64, shape (K,)
        Fractions in [0, 1) past tap 0 (pixels).

    Returns
    -------
    ndarray of float32, shape (K, 4)
        Row k: the weights of f[k] (the same float64 operations, then rounded).
    """
    f = np.asarray(f, dtype=np.float64)
    f2 = f * f
    f3 = f2 * f
    w = np.empty((f.shape[0], 4), dtype=np.float32)
    w[:, 0] = 0.5 * (-f3 + 2.0 * f2 - f)
    w[:, 1] = 1.5 * f3 - 2.5 * f2 + 1.0
    w[:, 2] = -1.5 * f3 + 2.0 * f2 + 0.5 * f
    w[:, 3] = 0.5 * (f3 - f2)
    return w


def add_scaled_cubic(layer, ax, ay, offsets, out, a, b):
    """Add a Keys-cubic read cone footprint into ``out[a:b]`` (see the compiled twin).

    Parameters
    ----------
    layer : ndarray of float32, shape (M, M)
        OPD window (m).
    ax, ay : float
        Window coordinates (px) of the line of sight.
    offsets : ndarray of float64, shape (n,)
        Footprint offsets (px), increasing.
    out : ndarray of float32, shape (n, n)
        Accumulator (m), changed in place.
    a, b : int
        Output rows a … b − 1, a < b.
    """
    last = layer.shape[0] - 1
    cols, fx = _cone_taps(ax + offsets, last, (-1, 0, 1, 2))
    rows, fy = _cone_taps(ay + offsets[a:b], last, (-1, 0, 1, 2))
    wx = keys_weights_many(ax + offsets - np.floor(ax + offsets))
    wy = keys_weights_many(ay + offsets[a:b] - np.floor(ay + offsets[a:b]))
    y0 = rows[0, 0]
    band = layer[y0 : rows[-1, 3] + 1]
    rows_x = wx[:, 0] * band[:, cols[:, 0]] + wx[:, 1] * band[:, cols[:, 1]]
    rows_x += wx[:, 2] * band[:, cols[:, 2]]  # the same left-to-right sum as the compiled twin
    rows_x += wx[:, 3] * band[:, cols[:, 3]]
    w = wy[:, :, None]
    out[a:b] += (
        w[:, 0] * rows_x[rows[:, 0] - y0]
        + w[:, 1] * rows_x[rows[:, 1] - y0]
        + w[:, 2] * rows_x[rows[:, 2] - y0]
        + w[:, 3] * rows_x[rows[:, 3] - y0]
    )
