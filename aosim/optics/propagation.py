"""Geometric (ray) propagation through turbulent layers: the OPD seen by a pupil along a direction.

Conventions
-----------
* Each layer is a float32 OPD window (metres) of shape (M, M), row = y, column = x, sampled at
  ``pixel_scale_m`` (m/pixel), the same pixel scale as the output pupil. Layers of one stack may
  differ in M (each covers what its own altitude needs); on the bus such a stack travels as one
  flat float32 array of Σ M_ℓ² values with meta ``sizes_px`` (see :func:`layer_windows`).
* The telescope axis crosses each layer at the window centre c = (M − 1)/2 plus the layer's
  fractional offset o = (ox, oy) ∈ [0, 1)² pixels published with the window by the atmosphere.
* A source at sky direction θ = (θx, θy) (radians) and altitude H (m; ``inf`` for a star):
  output pixel p (0 … n_out−1 along x, same along y) reads layer ℓ at the pixel coordinate

      c + o + h·θ/pixel_scale_m + s·(p − (n_out − 1)/2),   s = 1 − h/H (s = 1 for H = inf),

  interpolated bilinearly or with Keys' cubic convolution (``interpolation``); the output is the sum
  over layers (float32, metres).
* For H = inf the shift is uniform over the footprint, so a bilinear read is a weighted sum of four
  integer-shifted slices (weights (1−fx)(1−fy), fx(1−fy), (1−fx)fy, fx·fy, added in that fixed
  order, zero weights skipped) and a cubic one a separable 4 × 4 sum: deterministic and, for integer
  shifts, an exact slice copy. The loops are compiled (:mod:`aosim.optics.footprint_kernels`).
"""

from __future__ import annotations

import math
import os
import threading

import numpy as np

from aosim.errors import ParamError
from aosim.optics.units import ARCSEC

#: How a layer is read between its pixels: ``"bilinear"`` (4 taps) or ``"cubic"`` (Keys' cubic
#: convolution, a = −1/2, 16 taps; it keeps more of the phase's power near the pixel scale).
INTERPOLATIONS = ("bilinear", "cubic")


#: Runs of at least this many loop iterations read their layers with the compiled kernels
#: (:mod:`aosim.optics.footprint_kernels`, numba); shorter ones with the NumPy twins
#: (:mod:`aosim.optics.footprint_numpy`), the same bits, which cost more per read and nothing to
#: start: numba's import and compiler cost a process about a second before its first read (3 s at a
#: load of 4 on 2 cores), which the compiled reads repay in 100-1500 iterations (glao-8m's cubic reads:
#: 2.9 ms compiled against 16.7 ms NumPy per iteration; bench/footprint_bench.py).
COMPILED_FROM_ITERATIONS = 500
_compiled = False


def use_compiled_kernels(compiled: bool) -> None:
    """Read layers with the compiled kernels (True) or their NumPy twins (False), in this process.

    Both give the same bits; the choice is one of speed only.

    Parameters
    ----------
    compiled : bool
        True: :mod:`aosim.optics.footprint_kernels` (numba is imported on the next read).
    """
    global _compiled
    _compiled = bool(compiled)


def kernels_compiled() -> bool:
    """Tell whether this process uses the compiled kernels (:func:`use_compiled_kernels`).

    Returns
    -------
    bool
        True for the compiled layer reads and imaging loops, False for their NumPy twins.
    """
    return _compiled


def compiled_for(iterations: int) -> bool:
    """Tell whether a run of ``iterations`` loop iterations reads its layers with the compiled kernels.

    ``AOSIM_COMPILED_KERNELS`` = 1 or 0 in the environment decides for every run; otherwise runs of
    at least :data:`COMPILED_FROM_ITERATIONS` iterations do.

    Parameters
    ----------
    iterations : int
        The run's loop iterations.

    Returns
    -------
    bool
        True for the compiled kernels.
    """
    forced = os.environ.get("AOSIM_COMPILED_KERNELS", "").strip().lower()
    if forced in ("1", "true", "yes", "on"):
        return True
    if forced in ("0", "false", "no", "off"):
        return False
    return int(iterations) >= COMPILED_FROM_ITERATIONS


def prefer_kernels_for(iterations: int) -> None:
    """Choose this process's layer reads for a run of ``iterations`` (:func:`compiled_for`).

    Parameters
    ----------
    iterations : int
        The run's loop iterations.
    """
    use_compiled_kernels(compiled_for(iterations))


def _kernels():
    """Return the module whose loops read the layers: the compiled kernels or their NumPy twins.

    Imported on first use: numba (and scipy, which it imports) would otherwise load in every process
    that only validates a manifest or imports a stage class.
    """
    if _compiled:
        from aosim.optics import footprint_kernels

        return footprint_kernels
    from aosim.optics import footprint_numpy

    return footprint_numpy


def imaging_kernels():
    """Return the compiled imaging loops when this process uses compiled kernels, else None.

    The loops are :mod:`aosim.optics.intensity_kernels`; None means the caller's NumPy passes (the
    same bits).

    Returns
    -------
    module or None
        The kernels module, imported on first use (numba), or None.
    """
    if not _compiled:
        return None
    from aosim.optics import intensity_kernels

    return intensity_kernels


class FootprintError(ParamError, ValueError):
    """A pupil footprint leaves its layer's window (a ValueError and an aosim ParamError).

    Parameters
    ----------
    key : str
        The message, or the parameter's dotted path when ``expected`` is given (as
        :class:`aosim.errors.ParamError`).
    expected : str, optional
        What the parameter should have been.
    """


_scratch = threading.local()


def _scratch_buffer(shape: tuple[int, ...], name: str = "") -> np.ndarray:
    """Return a float32 scratch array of ``shape``, allocated once per thread, ``name`` and shape."""
    store = getattr(_scratch, "buffers", None)
    if store is None:
        store = _scratch.buffers = {}
    buf = store.get((name, shape))
    if buf is None:
        buf = store[(name, shape)] = np.empty(shape, dtype=np.float32)
    return buf


def _split(coord: float) -> tuple[int, float]:
    """Integer part (floor) and fraction in [0, 1) of a pixel coordinate."""
    i = math.floor(coord)
    return int(i), float(coord - i)


def layer_windows(flat: np.ndarray, sizes_px) -> list[np.ndarray]:
    """Return views into a flat stack of square windows stored one after the other.

    Parameters
    ----------
    flat : ndarray, shape (Σ M_ℓ²,)
        The windows, each row-major, one after the other.
    sizes_px : sequence of int
        The M_ℓ (px), one per window.

    Returns
    -------
    list of ndarray, shape (M_ℓ, M_ℓ)
        One view per window, in order.

    Raises
    ------
    ValueError
        If the sizes do not add up (or one is < 1, or ``flat`` is not 1-D).
    """
    sizes = [int(m) for m in sizes_px]
    if any(m < 1 for m in sizes) or flat.ndim != 1 or flat.size != sum(m * m for m in sizes):
        raise ValueError(f"a flat layer stack of {flat.size} values does not hold windows of sizes {sizes}")
    out, start = [], 0
    for m in sizes:
        out.append(flat[start : start + m * m].reshape(m, m))
        start += m * m
    return out


def path_opd(
    layers: np.ndarray,
    heights_m,
    offsets_px,
    pixel_scale_m: float,
    direction_rad,
    n_out: int,
    out: np.ndarray | None = None,
    source_altitude_m: float = math.inf,
    rows: tuple[int, int] | None = None,
    accumulate: bool = False,
    interpolation: str = "bilinear",
) -> np.ndarray:
    """Sum the layers' OPD along one line of sight.

    Parameters
    ----------
    layers : ndarray of float32, shape (L, M, M), or sequence of ndarray, shape (M_ℓ, M_ℓ)
        OPD windows in metres (row = y, column = x), or a sequence of L square windows of
        different sizes; a single (M, M) window is accepted as L = 1.
    heights_m : array_like of float, shape (L,)
        Layer altitudes h (m) above the pupil.
    offsets_px : array_like of float, shape (L, 2)
        Fractional offsets [ox, oy] in pixels, in [0, 1), of each window.
    pixel_scale_m : float
        Layer and pupil pixel scale (m/pixel).
    direction_rad : array_like of float, shape (2,)
        Source direction [θx, θy] on sky (radians).
    n_out : int
        Pupil size in pixels; the output is (n_out, n_out).
    out : ndarray of float32, shape (n_out, n_out), optional
        C-contiguous array to write into; with it, a star (H = inf) allocates nothing per call
        (a per-thread scratch array is reused).
    source_altitude_m : float, default inf
        Source altitude H (m); ``inf`` for a star. A finite H (laser guide star, cone effect)
        shrinks each footprint by s = 1 − h/H about the line of sight; that path uses gathered
        indices and allocates temporaries.
    rows : tuple of (int, int), optional
        (a, b): compute only output rows a … b − 1 (the others are 0), bit for bit as in the
        whole (every output pixel is interpolated on its own); the footprint is checked for the
        whole pupil. A shard of a WFS needs only the rows of its sub-apertures.
    accumulate : bool, default False
        If True, add to what ``out`` holds instead of starting from 0 (the layers are added in
        the same order, so ``out`` holding the sum of layers 0 … k − 1 and ``layers[k:]`` given
        here is bit for bit the sum of all of them).
    interpolation : {"bilinear", "cubic"}, default "bilinear"
        How the layers are read between their pixels (:data:`INTERPOLATIONS`). Cubic needs one
        window pixel more before the footprint and two after it.

    Returns
    -------
    ndarray of float32, shape (n_out, n_out)
        The OPD in metres: ``out``, or a new array.

    Raises
    ------
    FootprintError
        (a ``ValueError``) naming the layer if any interpolation support pixel falls outside the
        window.
    ValueError
        For inconsistent shapes or h ≥ H.
    """
    layers = _checked_layers(layers)
    n_layers = len(layers)
    heights = np.asarray(heights_m, dtype=np.float64).reshape(-1)
    offsets = np.asarray(offsets_px, dtype=np.float64).reshape(-1, 2)
    if heights.shape[0] != n_layers or offsets.shape[0] != n_layers:
        raise ValueError(
            f"heights_m ({heights.shape[0]}) and offsets_px ({offsets.shape[0]}) must have "
            f"one entry per layer ({n_layers})"
        )
    theta = np.asarray(direction_rad, dtype=np.float64).reshape(2)
    n_out = int(n_out)
    if n_out < 1:
        raise ValueError(f"n_out must be ≥ 1, got {n_out}")
    if out is None:
        out = np.empty((n_out, n_out), dtype=np.float32)
    elif out.shape != (n_out, n_out) or out.dtype != np.float32:
        raise ValueError(f"out must be float32 ({n_out}, {n_out}), got {out.dtype} {out.shape}")
    H = float(source_altitude_m)
    if not H > 0:
        raise ValueError(f"source_altitude_m must be > 0, got {H}")
    cubic = _is_cubic(interpolation)

    if not accumulate:
        out[...] = 0.0
    half_out = (n_out - 1) / 2.0
    a, b = (0, n_out) if rows is None else (max(0, int(rows[0])), min(n_out, int(rows[1])))
    for ell in range(n_layers):
        centre = (layers[ell].shape[0] - 1) / 2.0
        h = float(heights[ell])
        scale = 1.0 if math.isinf(H) else 1.0 - h / H
        if scale <= 0.0:
            raise ValueError(f"layer {ell} at h = {h} m is not below the source at H = {H} m")
        # line-of-sight crossing point of this layer, in window pixel coordinates
        ax = centre + offsets[ell, 0] + h * theta[0] / pixel_scale_m
        ay = centre + offsets[ell, 1] + h * theta[1] / pixel_scale_m
        layer = layers[ell]
        if scale == 1.0:
            _add_shifted(layer, ax - half_out, ay - half_out, n_out, out, ell, h, a, b, cubic)
        else:
            _add_scaled(layer, ax, ay, scale, n_out, out, ell, h, a, b, cubic)
    return out


def _is_cubic(interpolation: str) -> bool:
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    return interpolation == "cubic"


def _checked_layers(layers):
    """(L, M, M) array or list of square float32 windows; a single (M, M) window becomes L = 1."""
    if isinstance(layers, np.ndarray):
        layers = layers[None] if layers.ndim == 2 else layers
        if layers.ndim != 3:
            raise ValueError(f"layers must be (L, M, M) or a list of (M, M) windows, got shape {layers.shape}")
    for window in layers:
        if window.ndim != 2 or window.shape[0] != window.shape[1]:
            raise ValueError(f"each layer window must be square (M, M), got shape {window.shape}")
        if window.dtype != np.float32:
            raise ValueError(f"layers must be float32, got {window.dtype}")
    return layers


def _check(lo: int, hi: int, m: int, ell: int, h: float, axis: str, coord: float) -> None:
    if lo < 0 or hi > m - 1:
        raise FootprintError(
            f"layer {ell} (h = {h:g} m): footprint needs window pixels {lo}…{hi} along {axis} "
            f"(first-pixel coordinate {coord:.4f}) but the window has 0…{m - 1}"
        )


def _add_shifted(layer, sx, sy, n, out, ell, h, a=0, b=None, cubic=False):
    """out[a:b] += interpolated layer at (sx + p, sy + q): a uniform shift, one compiled pass."""
    b = n if b is None else b
    m = layer.shape[0]
    ix, fx = _split(sx)
    iy, fy = _split(sy)
    before, after = (1, 2) if cubic else (0, 1)  # support pixels beyond the footprint, if a fraction
    _check(ix - before * (fx > 0), ix + n - 1 + after * (fx > 0), m, ell, h, "x", sx)
    _check(iy - before * (fy > 0), iy + n - 1 + after * (fy > 0), m, ell, h, "y", sy)
    if b <= a:
        return
    kernels = _kernels()
    if cubic:
        kernels.add_shifted_cubic(layer, ix, iy, kernels.keys_weights(fx), kernels.keys_weights(fy), out, a, b)
    else:
        kernels.add_shifted_bilinear(layer, ix, iy, _bilinear_weights(fx, fy), out, a, b)


def _bilinear_weights(fx: float, fy: float) -> np.ndarray:
    """(4,) float32 weights (1−fx)(1−fy), fx(1−fy), (1−fx)fy, fx·fy, each rounded from float64."""
    return np.array([(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy], dtype=np.float32)


def _add_scaled(layer, ax, ay, scale, n, out, ell, h, a=0, b=None, cubic=False):
    """out[a:b] += layer read at (ax + s(p − c), ay + s(q − c)), bilinear or cubic: the cone-effect footprint.

    Separable: the x interpolation is done once for each window row the footprint touches (about
    s·n + 2 rows, gathered from a view of those rows only, not the window's full width), then each
    output row combines its two interpolated rows. Every output value is the same float32 expression
    (x pass then y pass, same operands, same order) as interpolating each pixel on its own.
    """
    b = n if b is None else b
    m = layer.shape[0]
    p = _cone_offsets(n, scale)
    x0, x1 = ax + p[0], ax + p[-1]  # the footprint's corners, as the kernel computes them
    y0, y1 = ay + p[0], ay + p[-1]
    if cubic:  # taps ⌊x⌋ − 1 … ⌊x⌋ + 2 of every pixel (not fewer at a whole-pixel corner: kept simple)
        _check(math.floor(x0) - 1, math.floor(x1) + 2, m, ell, h, "x", x0)
        _check(math.floor(y0) - 1, math.floor(y1) + 2, m, ell, h, "y", y0)
    else:
        _check(math.floor(x0), math.floor(x1) + (x1 - math.floor(x1) > 0), m, ell, h, "x", x0)
        _check(math.floor(y0), math.floor(y1) + (y1 - math.floor(y1) > 0), m, ell, h, "y", y0)
    if b > a:
        kernels = _kernels()
        (kernels.add_scaled_cubic if cubic else kernels.add_scaled_bilinear)(layer, ax, ay, p, out, a, b)


_cone_cache: dict = {}


def _cone_offsets(n: int, scale: float) -> np.ndarray:
    """(n,) float64 footprint offsets s·(p − (n − 1)/2) in window pixels, made once per (n, s)."""
    key = (n, scale)
    p = _cone_cache.get(key)
    if p is None:
        if len(_cone_cache) > 256:
            _cone_cache.clear()
        p = _cone_cache[key] = (np.arange(n, dtype=np.float64) - (n - 1) / 2.0) * scale
        p.setflags(write=False)
    return p


def sum_stacks(
    stacks,
    pixel_scale_m: float,
    direction_rad,
    n_out: int,
    out: np.ndarray,
    scratch: np.ndarray,
    source_altitude_m: float = math.inf,
    rows: tuple[int, int] | None = None,
) -> np.ndarray:
    """Sum the OPD along one line of sight through several layer stacks (atmosphere, DM surfaces).

    Parameters
    ----------
    stacks : iterable of tuple or None
        (layers (L, M, M) float32, heights_m (L,), offsets_px (L, 2) or None[, interpolation])
        per stack, as :func:`path_opd` takes them (interpolation "bilinear" when left out); None
        entries are skipped (e.g. a delayed DM surface before its first frame).
    pixel_scale_m : float
        Layer and pupil pixel scale (m/pixel).
    direction_rad : array_like of float, shape (2,)
        Source direction [θx, θy] on sky (radians).
    n_out : int
        Pupil size in pixels.
    out : ndarray of float32, shape (n_out, n_out)
        Destination (allocated by the caller once).
    scratch : ndarray of float32, shape (n_out, n_out)
        Work array (allocated by the caller once).
    source_altitude_m : float, default inf
        Source altitude H (m); ``inf`` for a star.
    rows : tuple of (int, int), optional
        (a, b): only output rows a … b − 1 (see :func:`path_opd`).

    Returns
    -------
    ndarray of float32, shape (n_out, n_out)
        ``out`` = Σ over stacks of :func:`path_opd`, metres.
    """
    out[...] = 0.0
    for stack in stacks:
        if stack is None:
            continue
        layers, heights, offsets, interpolation = _unpacked(stack)
        path_opd(
            layers,
            heights,
            offsets,
            pixel_scale_m,
            direction_rad,
            n_out,
            out=scratch,
            source_altitude_m=source_altitude_m,
            rows=rows,
            interpolation=interpolation,
        )
        out += scratch
    return out


def _unpacked(stack):
    """(layers, heights, offsets, interpolation) of a stack tuple; no offsets: zeros, no interpolation: bilinear."""
    layers, heights, offsets = stack[:3]
    if offsets is None:
        offsets = [[0.0, 0.0]] * len(heights)
    return layers, heights, offsets, stack[3] if len(stack) > 3 else "bilinear"


def sum_stacks_many(
    stacks,
    pixel_scale_m: float,
    directions,
    n_out: int,
    out: np.ndarray,
    source_altitude_m: float = math.inf,
    rows: tuple[int, int] | None = None,
) -> np.ndarray:
    """Sum the OPDs along several lines of sight through the same layer stacks.

    ``out[d]`` is bit for bit ``sum_stacks(stacks, pixel_scale_m, directions[d], n_out, ...)``; what does
    not depend on the direction is done once: a stack's leading layers at h = 0 (no shift and, for a
    guide star at any altitude, no cone scaling), e.g. the ground layer and a ground-conjugate DM.

    Parameters
    ----------
    stacks : iterable of tuple or None
        As :func:`sum_stacks`.
    pixel_scale_m : float
        Layer and pupil pixel scale (m/pixel).
    directions : sequence of array_like of float, shape (K, 2)
        K source directions [θx, θy] (radians).
    n_out : int
        Pupil size in pixels.
    out : ndarray of float32, shape (K, n_out, n_out)
        C-contiguous destination.
    source_altitude_m : float, default inf
        Source altitude H (m); ``inf`` for a star.
    rows : tuple of (int, int), optional
        (a, b), see :func:`path_opd`.

    Returns
    -------
    ndarray of float32, shape (K, n_out, n_out)
        ``out``, OPDs in metres.

    Raises
    ------
    ValueError
        If ``out`` is not float32 (K, n_out, n_out).
    """
    K = len(directions)
    if out.shape != (K, n_out, n_out) or out.dtype != np.float32:
        raise ValueError(f"out must be float32 ({K}, {n_out}, {n_out}), got {out.dtype} {out.shape}")
    out[...] = 0.0
    scratch = _scratch_buffer((n_out, n_out), "many")  # not path_opd's own scratch
    for stack in stacks:
        if stack is None:
            continue
        layers, heights, offsets, interpolation = _unpacked(stack)
        cubic = _is_cubic(interpolation)
        if isinstance(layers, np.ndarray) and layers.ndim == 2:
            layers = layers[None]
        h = np.asarray(heights, dtype=np.float64).reshape(-1)
        offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 2)
        k = 0
        while k < len(h) and h[k] == 0.0:
            k += 1
        if K > 1 and math.isinf(float(source_altitude_m)) and rows is None and k < len(h):
            # a star, whole pupil, several directions: each layer above the ground once for all of them
            # (batched NumPy passes over (K, n, n)), the same float32 operations in the same order as the
            # loop below (for one direction the loop is cheaper: no copy of the support blocks)
            _stack_many(_checked_layers(layers), h, offsets, k, pixel_scale_m, directions, n_out, out, cubic)
            continue
        base = None
        if k:  # the same for every direction: path_opd of the leading h = 0 layers, once
            base = path_opd(
                layers[:k],
                h[:k],
                offsets[:k],
                pixel_scale_m,
                [0.0, 0.0],
                n_out,
                out=_scratch_buffer((n_out, n_out), "many-base"),
                source_altitude_m=source_altitude_m,
                rows=rows,
                interpolation=interpolation,
            )
        for d in range(K):
            if base is None:
                path_opd(
                    layers,
                    h,
                    offsets,
                    pixel_scale_m,
                    directions[d],
                    n_out,
                    out=scratch,
                    source_altitude_m=source_altitude_m,
                    rows=rows,
                    interpolation=interpolation,
                )
                out[d] += scratch
            elif k == len(h):
                out[d] += base
            else:
                np.copyto(scratch, base)
                path_opd(
                    layers[k:],
                    h[k:],
                    offsets[k:],
                    pixel_scale_m,
                    directions[d],
                    n_out,
                    out=scratch,
                    source_altitude_m=source_altitude_m,
                    rows=rows,
                    accumulate=True,
                    interpolation=interpolation,
                )
                out[d] += scratch
    return out


def _stack_many(layers, h, offsets, k, pixel_scale_m, directions, n, out, cubic=False) -> None:
    """Add each direction's sum of ``layers`` (a star) into ``out`` (K, n, n), metres.

    layers[:k] (h = 0) are summed once, the others by :func:`_add_shifted_many`; bit for bit the
    per-direction loop of :func:`sum_stacks_many`.
    """
    K = len(directions)
    acc = _scratch_buffer((K, n, n), "many-acc")
    if k:
        base = path_opd(
            layers[:k],
            h[:k],
            offsets[:k],
            pixel_scale_m,
            [0.0, 0.0],
            n,
            out=_scratch_buffer((n, n), "many-base"),
            interpolation="cubic" if cubic else "bilinear",
        )
        np.copyto(acc, base)
    else:
        acc[...] = 0.0
    theta = np.array([np.asarray(d, dtype=np.float64).reshape(2) for d in directions])
    half_out = (n - 1) / 2.0
    for ell in range(k, len(h)):
        centre = (layers[ell].shape[0] - 1) / 2.0
        hl = float(h[ell])
        # the same float64 expressions as path_opd's, for all directions at once
        sx = centre + offsets[ell, 0] + hl * theta[:, 0] / pixel_scale_m - half_out
        sy = centre + offsets[ell, 1] + hl * theta[:, 1] / pixel_scale_m - half_out
        _add_shifted_many(layers[ell], sx, sy, n, acc, ell, hl, cubic)
    out += acc  # as the loop's out[d] += scratch (0 + x turns a −0 into +0 there too)


def _add_shifted_many(layer, sx, sy, n, out, ell, h, cubic=False) -> None:
    """out[d] += bilinear(layer at (sx[d] + p, sy[d] + q)) for each direction d; sx, sy (K,) float64 px.

    Bit for bit :func:`_add_shifted` on each out[d], in one compiled call for all directions.
    """
    m = layer.shape[0]
    ix, iy = np.floor(sx), np.floor(sy)
    fx, fy = sx - ix, sy - iy
    before, after = (1, 2) if cubic else (0, 1)
    first_x, last_x = ix - before * (fx > 0), ix + (n - 1) + after * (fx > 0)
    first_y, last_y = iy - before * (fy > 0), iy + (n - 1) + after * (fy > 0)
    if first_x.min() < 0 or first_y.min() < 0 or last_x.max() > m - 1 or last_y.max() > m - 1:
        for d in range(len(sx)):  # name the first direction that leaves the window
            _check(int(first_x[d]), int(last_x[d]), m, ell, h, "x", float(sx[d]))
            _check(int(first_y[d]), int(last_y[d]), m, ell, h, "y", float(sy[d]))
    kernels = _kernels()
    if cubic:
        from aosim.optics.footprint_numpy import keys_weights_many  # NumPy only, the same bits as the kernels'

        wx, wy = keys_weights_many(fx), keys_weights_many(fy)
        kernels.add_shifted_cubic_many(layer, ix.astype(np.int64), iy.astype(np.int64), wx, wy, out)
        return
    weights = np.stack([(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy], axis=1)
    kernels.add_shifted_bilinear_many(layer, ix.astype(np.int64), iy.astype(np.int64), weights.astype(np.float32), out)


def stack_of(frame):
    """Return (layers, heights, offsets) of a runtime layer frame (array + meta), or None.

    Parameters
    ----------
    frame : InputFrame or None
        A layer frame whose meta holds ``heights_m`` and optionally ``offsets_px`` and
        ``sizes_px``.

    Returns
    -------
    tuple or None
        (layers, heights_m (L,), offsets_px (L, 2) or None, interpolation): layers is the frame's
        (L, M, M) array, or the list of its windows when the frame is a flat stack with
        ``sizes_px`` in its meta (see :func:`layer_windows`); interpolation is the meta's
        ``interpolation`` ("bilinear" when absent). None for a None frame.
    """
    if frame is None:
        return None
    meta = frame.meta
    sizes = meta.get("sizes_px")
    layers = layer_windows(frame.array, sizes) if sizes is not None else frame.array
    return layers, meta["heights_m"], meta.get("offsets_px"), meta.get("interpolation", "bilinear")


def check_footprint(
    layer_specs, position_arcsec, n_pupil: int, pixel_scale_m: float, what: str, source_altitude_m: float = math.inf
) -> None:
    """Raise ParamError if a line of sight at ``position_arcsec`` leaves any layer window.

    Parameters
    ----------
    layer_specs : iterable of PortSpec or None
        PortSpec-like objects with ``shape`` (..., M, M) (or a flat stack with ``sizes_px`` in
        ``meta``) and ``meta`` holding ``heights_m`` and ``pixel_scale_m``; None entries skipped.
    position_arcsec : sequence of float, shape (2,)
        Direction [x, y] of the line of sight (arcsec).
    n_pupil : int
        Pupil size in pixels.
    pixel_scale_m : float
        Pupil pixel scale (m/pixel); the layers must have the same.
    what : str
        Names the path in the message.
    source_altitude_m : float, default inf
        Source altitude H (m); ``inf`` for a star.

    Raises
    ------
    ParamError
        When the pixel scales differ or the footprint leaves a window.
    """
    for spec in layer_specs or []:
        if spec is None:
            continue
        got = spec.meta.get("pixel_scale_m")
        if got is not None and abs(got - pixel_scale_m) > 1e-9 * pixel_scale_m:
            raise ParamError(
                f"layers are sampled at {got:.6g} m, the pupil at {pixel_scale_m:.6g} m "
                "(telescope_diameter_m / pupil_pixels must match the atmosphere)"
            )
        heights = spec.meta.get("heights_m", [])
        sizes = spec.meta.get("sizes_px") or [spec.shape[-1]] * len(heights)
        for h, M in zip(heights, sizes):
            scale = 1.0 - h / source_altitude_m if math.isfinite(source_altitude_m) else 1.0
            shift = max(abs(v) for v in position_arcsec) * ARCSEC * h / pixel_scale_m
            if scale * (n_pupil - 1) / 2 + shift + 2 > (M - 1) / 2:
                raise ParamError(
                    f'{what} at {list(position_arcsec)}" leaves the {M}-px layer window at {h:g} m '
                    "(outside the simulated field): raise the atmosphere's field_radius_arcsec"
                )
