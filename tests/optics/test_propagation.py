"""Geometric propagation through layers (aosim.optics.propagation.path_opd)."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from aosim.optics import propagation
from aosim.optics.propagation import FootprintError, path_opd, sum_stacks, sum_stacks_many

PS = 0.25  # m / pixel


@pytest.fixture(autouse=True, params=["numpy", "compiled"])
def kernels(request):
    """Every test here runs with the NumPy twins and with the compiled kernels (the same bits)."""
    propagation.use_compiled_kernels(request.param == "compiled")
    yield request.param
    propagation.use_compiled_kernels(False)


def _ramp(m, a=3.0, b=5.0, c=7.0):
    """Linear ramp a·x + b·y + c on an (m, m) grid (row = y), small integers: exact in float32."""
    y, x = np.mgrid[0:m, 0:m]
    return (a * x + b * y + c).astype(np.float32)


def test_integer_shift_is_exact_slicing():
    rng = np.random.default_rng(1)
    m, n = 48, 20
    layers = rng.standard_normal((2, m, m)).astype(np.float32)
    heights = np.array([0.0, 1000.0])
    # h·θ/ps = (+3, −2) pixels on the upper layer, 0 on the ground layer
    theta = np.array([3.0, -2.0]) * PS / 1000.0
    out = path_opd(layers, heights, np.zeros((2, 2)), PS, theta, n)
    c0 = (m - n) // 2  # window centre minus output half-size, both layers (same parity)
    expect = np.float32(0) + layers[0, c0 : c0 + n, c0 : c0 + n]
    expect = expect + layers[1, c0 - 2 : c0 - 2 + n, c0 + 3 : c0 + 3 + n]
    np.testing.assert_array_equal(out, expect)  # bit-exact: the same float32 additions
    one = path_opd(layers[1:], heights[1:], np.zeros((1, 2)), PS, theta, n)
    np.testing.assert_array_equal(one, layers[1, c0 - 2 : c0 - 2 + n, c0 + 3 : c0 + 3 + n])


@pytest.mark.parametrize("ox, oy", [(0.25, 0.5), (0.75, 0.125), (0.5, 0.0)])
def test_subpixel_shift_of_ramp_is_exact_dyadic(ox, oy):
    # Dyadic fractions and small-integer ramp values: every product and sum is exact in
    # float32, and bilinear interpolation of a linear function is exact, so equality holds.
    m, n = 32, 16
    layer = _ramp(m)
    out = path_opd(layer[None], [0.0], [[ox, oy]], PS, [0.0, 0.0], n)
    p = np.arange(n) - (n - 1) / 2
    x = (m - 1) / 2 + ox + p
    y = (m - 1) / 2 + oy + p
    expect = (3.0 * x[None, :] + 5.0 * y[:, None] + 7.0).astype(np.float32)
    np.testing.assert_array_equal(out, expect)


def test_subpixel_shift_of_ramp_random_fraction():
    # Arbitrary fractions: exact up to float32 rounding. Each of the 4 weighted terms and the
    # 4 additions rounds to ≤ ½ ulp of a value ≤ max|ramp|, so |error| ≤ 8 · ½ · ε32 · max|ramp|;
    # the float32 weights add ≤ 4 · ε32 · max|ramp|  →  bound 8 ε32 max|ramp|.
    rng = np.random.default_rng(2)
    m, n = 40, 24
    layer = _ramp(m, 1.5, -2.25, 100.0)
    for _ in range(20):
        o = rng.random(2)
        th = rng.uniform(-1, 1, 2) * 3 * PS / 500.0
        out = path_opd(layer[None], [500.0], o[None], PS, th, n)
        p = np.arange(n) - (n - 1) / 2
        x = (m - 1) / 2 + o[0] + 500.0 * th[0] / PS + p
        y = (m - 1) / 2 + o[1] + 500.0 * th[1] / PS + p
        expect = 1.5 * x[None, :] - 2.25 * y[:, None] + 100.0
        tol = 8 * np.finfo(np.float32).eps * np.abs(layer).max()
        assert np.max(np.abs(out - expect)) <= tol


def test_offaxis_shift_equals_h_theta():
    # A delta at window pixel (iy, ix) appears in the output where the read coordinate
    # c + (p − (n−1)/2) + h θ/ps hits it; h θ/ps = (4, −6) px exactly here.
    m, n, h = 64, 32, 8000.0
    layer = np.zeros((m, m), np.float32)
    iy, ix = 30, 37
    layer[iy, ix] = 1.0
    theta = np.array([4.0, -6.0]) * PS / h
    out = path_opd(layer[None], [h], [[0.0, 0.0]], PS, theta, n)
    py, px = np.unravel_index(np.argmax(out), out.shape)
    c, half = (m - 1) / 2, (n - 1) / 2
    assert (px, py) == (ix - c - 4.0 + half, iy - c + 6.0 + half)
    assert out.sum() == 1.0
    # fractional h θ: equal to the on-axis ground layer read with the same sub-pixel offset
    rng = np.random.default_rng(3)
    layer = rng.standard_normal((m, m)).astype(np.float32)
    shift = np.array([2.375, -1.625])  # px, dyadic so h θ/ps is exact
    off = path_opd(layer[None], [h], [[0.0, 0.0]], PS, shift * PS / h, n)
    ref = path_opd(layer[None], [0.0], [[0.375, 0.375]], PS, [0.0, 0.0], n)  # 2.375 = 2 + .375
    ref2 = path_opd(np.roll(layer, (-(-2), -2), axis=(0, 1))[None], [0.0], [[0.375, 0.375]], PS, [0.0, 0.0], n)
    # −1.625 = −2 + 0.375: roll the layer by +2 rows (reads row − 2) and −2 columns (col + 2)
    np.testing.assert_array_equal(off, ref2)
    assert not np.array_equal(off, ref)


def test_out_of_window_raises_and_names_layer():
    m, n = 32, 24
    layers = np.zeros((3, m, m), np.float32)
    heights = [0.0, 5000.0, 10000.0]
    zero = np.zeros((3, 2))
    # margin: (m − n)/2 = 4 px each side; layer 2 at 10 km reads 10000 θ/ps px off axis
    ok = np.array([4.0, 0.0]) * PS / 10000.0  # layer 2 touches the last column exactly
    path_opd(layers, heights, zero, PS, ok, n)
    with pytest.raises(ValueError, match="layer 2"):
        path_opd(layers, heights, zero, PS, ok * 1.01, n)  # now needs one pixel more
    with pytest.raises(FootprintError, match="layer 2"):
        path_opd(layers, heights, zero, PS, -ok * 1.26, n)  # 5.04 px the other way
    off = zero.copy()
    off[2] = [0.5, 0.0]  # the fraction needs the pixel after the last one
    with pytest.raises(ValueError, match="layer 2"):
        path_opd(layers, heights, off, PS, ok, n)
    with pytest.raises(ValueError):
        path_opd(layers, heights[:2], zero, PS, ok, n)


def test_no_allocation_with_out_and_deterministic():
    rng = np.random.default_rng(4)
    m, n = 160, 128
    layers = rng.standard_normal((4, m, m)).astype(np.float32)
    heights = np.array([0.0, 2000.0, 6000.0, 12000.0])
    offs = rng.random((4, 2))
    theta = np.array([1.3e-5, -0.7e-5])
    out = np.empty((n, n), np.float32)
    path_opd(layers, heights, offs, PS, theta, n, out=out)  # warm-up: per-thread scratch
    first = out.copy()
    tracemalloc.start()
    for _ in range(5):
        path_opd(layers, heights, offs, PS, theta, n, out=out)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    # The only transient is numpy's fixed ufunc iterator buffer (8192 elements, ~33 KB, the
    # same for any n) used by ``out += strided_slice``; one (n, n) float32 array is 64 KB.
    assert peak < 40_000 < n * n * 4
    np.testing.assert_array_equal(out, first)


def test_cone_effect_ramp():
    # A finite source: the footprint at height h shrinks by s = 1 − h/H about the line of
    # sight; for a ramp the bilinear read is exact up to float32 rounding (8 ε32 max|ramp|).
    m, n, h, H = 64, 32, 9000.0, 90000.0
    layer = _ramp(m, 2.0, -1.0, 200.0)
    theta = np.array([10.0, 5.0]) * PS / h
    o = np.array([0.3, 0.6])
    out = path_opd(layer[None], [h], o[None], PS, theta, n, source_altitude_m=H)
    s = 1 - h / H
    p = (np.arange(n) - (n - 1) / 2) * s
    x = (m - 1) / 2 + o[0] + h * theta[0] / PS + p
    y = (m - 1) / 2 + o[1] + h * theta[1] / PS + p
    expect = 2.0 * x[None, :] - 1.0 * y[:, None] + 200.0
    assert np.max(np.abs(out - expect)) <= 8 * np.finfo(np.float32).eps * np.abs(layer).max()
    # ground layer: no cone effect, identical to the star path
    rng = np.random.default_rng(5)
    lay = rng.standard_normal((1, m, m)).astype(np.float32)
    a = path_opd(lay, [0.0], [[0.2, 0.7]], PS, theta, n, source_altitude_m=H)
    b = path_opd(lay, [0.0], [[0.2, 0.7]], PS, theta, n)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        path_opd(lay, [H], [[0.0, 0.0]], PS, [0.0, 0.0], n, source_altitude_m=H)


def _cone_reference(layer, ax, ay, s, n):
    """The cone footprint pixel by pixel: float32 bilinear weights, x pass then y pass, as documented."""
    out = np.zeros((n, n), dtype=np.float32)
    p = (np.arange(n, dtype=np.float64) - (n - 1) / 2.0) * s
    for q in range(n):
        cy = ay + p[q]
        iy = int(np.floor(cy))
        fy = np.float32(cy - iy)
        for r in range(n):
            cx = ax + p[r]
            ix = int(np.floor(cx))
            fx = np.float32(cx - ix)
            top = layer[iy, ix] * (np.float32(1) - fx) + layer[iy, ix + 1] * fx
            bot = layer[iy + 1, ix] * (np.float32(1) - fx) + layer[iy + 1, ix + 1] * fx
            out[q, r] = top * (np.float32(1) - fy) + bot * fy
    return out


def test_cone_footprint_is_every_pixel_interpolated_on_its_own():
    # the separable implementation (x pass once per window row, then rows combined) gives, bit for bit,
    # each pixel's own bilinear interpolation (same float32 operations in the same order)
    rng = np.random.default_rng(11)
    m, n, H = 300, 24, 90e3
    layer = rng.standard_normal((m, m)).astype(np.float32)
    for h, o, th in ((10000.0, (0.37, 0.81), (40.0, -25.0)), (2000.0, (0.0, 0.5), (0.0, 0.0))):
        theta = np.array(th) * PS / h
        got = path_opd(layer[None], [h], [o], PS, theta, n, source_altitude_m=H)
        ax = (m - 1) / 2 + o[0] + h * theta[0] / PS
        ay = (m - 1) / 2 + o[1] + h * theta[1] / PS
        np.testing.assert_array_equal(got, _cone_reference(layer, ax, ay, 1 - h / H, n))
        rows = path_opd(layer[None], [h], [o], PS, theta, n, source_altitude_m=H, rows=(5, 13))
        np.testing.assert_array_equal(rows[5:13], got[5:13])
        assert not rows[:5].any() and not rows[13:].any()


def _four_slice_reference(layer, sx, sy, n):
    """A star's bilinear footprint as four float32 NumPy passes: Σ_t float32(w_t) · slice_t, in order."""
    ix, iy = int(np.floor(sx)), int(np.floor(sy))
    fx, fy = sx - ix, sy - iy
    out = np.zeros((n, n), np.float32)
    for w, dx, dy in (((1 - fx) * (1 - fy), 0, 0), (fx * (1 - fy), 1, 0), ((1 - fx) * fy, 0, 1), (fx * fy, 1, 1)):
        if w != 0.0:
            out += np.float32(w) * layer[iy + dy : iy + dy + n, ix + dx : ix + dx + n]
    return out


@pytest.mark.parametrize("offset", [(0.37, 0.81), (0.0, 0.5), (0.25, 0.0), (0.0, 0.0)])
def test_shifted_footprint_is_the_four_slice_float32_sum(offset):
    # the compiled one-pass kernel (aosim.optics.footprint_kernels) gives, bit for bit, four float32 passes
    # (each weight rounded to float32, the terms added in a fixed order, zero weights skipped); a change of
    # operation order or a fused multiply-add (fastmath) would fail here
    rng = np.random.default_rng(12)
    m, n, h = 200, 40, 3000.0
    layer = rng.standard_normal((m, m)).astype(np.float32)
    for th in ((0.0, 0.0), (17.3, -9.6), (-30.0, 22.0)):
        theta = np.array(th) * PS / h
        got = path_opd(layer[None], [h], [offset], PS, theta, n)
        sx = (m - 1) / 2 + offset[0] + h * theta[0] / PS - (n - 1) / 2
        sy = (m - 1) / 2 + offset[1] + h * theta[1] / PS - (n - 1) / 2
        np.testing.assert_array_equal(got.view(np.uint32), _four_slice_reference(layer, sx, sy, n).view(np.uint32))


@pytest.mark.parametrize("interpolation", ["bilinear", "cubic"])
@pytest.mark.parametrize("H", [np.inf, 90e3])
def test_many_directions_equal_one_at_a_time(H, interpolation):
    # sum_stacks_many shares the h = 0 layers between directions; every direction's OPD is bit for bit
    # sum_stacks for it alone (atmosphere with a ground layer, an absent stack, a ground-conjugate DM)
    rng = np.random.default_rng(3)
    sizes, heights = [40, 60, 90], [0.0, 500.0, 4000.0]
    atmos = [rng.standard_normal((s, s)).astype(np.float32) for s in sizes]
    dm = rng.standard_normal((1, 32, 32)).astype(np.float32)
    n = 24
    stacks = [(atmos, heights, rng.random((3, 2)), interpolation), None, (dm, [0.0], None)]
    dirs = [np.array(d) * 1e-4 for d in ((0, 0), (3.0, -1.5), (-2.2, 2.9))]
    out = sum_stacks_many(stacks, PS, dirs, n, np.empty((3, n, n), np.float32), source_altitude_m=H)
    for d, theta in enumerate(dirs):
        one = sum_stacks(
            stacks, PS, theta, n, np.empty((n, n), np.float32), np.empty((n, n), np.float32), source_altitude_m=H
        )
        np.testing.assert_array_equal(out[d].view(np.uint32), one.view(np.uint32))


def test_many_directions_batched_edge_cases_equal_one_at_a_time():
    # the star path of sum_stacks_many adds each layer for all directions in (K, n, n) passes; directions
    # at an integer coordinate (a zero bilinear weight, skipped one at a time) and a stack with no h = 0
    # layer must still give sum_stacks's bits, and a footprint off its window the same error
    rng = np.random.default_rng(5)
    sizes, heights = [60, 90], [500.0, 4000.0]
    atmos = [rng.standard_normal((s, s)).astype(np.float32) for s in sizes]
    offsets = np.array([[0.0, 0.25], [0.5, 0.0]])  # layer 0: integer x for θ = 0; layer 1: integer y
    n = 24
    stacks = [(atmos, heights, offsets), (rng.standard_normal((1, 32, 32)).astype(np.float32), [0.0], None)]
    dirs = [np.array(d) * PS / 500.0 for d in ((0, 0), (2.0, 1.0), (0.3, -1.7), (-2.0, 0.0))]
    out = sum_stacks_many(stacks, PS, dirs, n, np.full((4, n, n), np.nan, np.float32))
    for d, theta in enumerate(dirs):
        one = sum_stacks(stacks, PS, theta, n, np.empty((n, n), np.float32), np.empty((n, n), np.float32))
        np.testing.assert_array_equal(out[d].view(np.uint32), one.view(np.uint32))
    far = [*dirs, np.array([40.0, 0.0]) * PS / 500.0]  # 40 px at 500 m: beyond the 60-px window
    with pytest.raises(FootprintError, match="layer 0"):
        sum_stacks_many(stacks, PS, far, n, np.empty((5, n, n), np.float32))


def _keys_reference(layer, xs, ys):
    """Keys' cubic convolution (a = −1/2) at the points (xs[p], ys[q]), in float64, pixel by pixel."""

    def w(f):
        return np.array(
            [
                (-(f**3) + 2 * f**2 - f) / 2,
                1.5 * f**3 - 2.5 * f**2 + 1,
                -1.5 * f**3 + 2 * f**2 + f / 2,
                (f**3 - f**2) / 2,
            ]
        )

    out = np.zeros((len(ys), len(xs)))
    for q, y in enumerate(ys):
        iy = int(np.floor(y))
        for p, x in enumerate(xs):
            ix = int(np.floor(x))
            out[q, p] = w(y - iy) @ layer[iy - 1 : iy + 3, ix - 1 : ix + 3].astype(np.float64) @ w(x - ix)
    return out


@pytest.mark.parametrize("H", [np.inf, 90e3])
def test_cubic_read_is_keys_cubic_convolution(H):
    # star (uniform shift) and laser guide star (cone): each pixel Keys' 4 × 4 taps, to float32 rounding
    # (values ~1, so 1e-6); a band of rows is bit for bit the same rows of the whole
    rng = np.random.default_rng(13)
    m, n, h = 120, 30, 3000.0
    layer = rng.standard_normal((m, m)).astype(np.float32)
    s = 1.0 if np.isinf(H) else 1 - h / H
    for o, th in (((0.37, 0.81), (10.0, -7.0)), ((0.0, 0.5), (0.0, 0.0))):
        theta = np.array(th) * PS / h
        got = path_opd(layer[None], [h], [o], PS, theta, n, source_altitude_m=H, interpolation="cubic")
        p = s * (np.arange(n) - (n - 1) / 2)
        xs = (m - 1) / 2 + o[0] + h * theta[0] / PS + p
        ys = (m - 1) / 2 + o[1] + h * theta[1] / PS + p
        np.testing.assert_allclose(got, _keys_reference(layer, xs, ys), rtol=0, atol=1e-6)
        rows = path_opd(layer[None], [h], [o], PS, theta, n, source_altitude_m=H, rows=(4, 11), interpolation="cubic")
        np.testing.assert_array_equal(rows[4:11].view(np.uint32), got[4:11].view(np.uint32))
        assert not rows[:4].any() and not rows[11:].any()


def test_cubic_read_is_exact_for_a_ramp_and_an_integer_shift():
    # Keys' kernel reproduces polynomials to degree 2: a ramp of small integers read at dyadic fractions
    # is exact in float32; a whole-pixel offset reads one tap per axis, an exact slice copy
    m, n = 64, 20
    ramp = _ramp(m)
    got = path_opd(ramp[None], [0.0], [(0.5, 0.25)], PS, [0.0, 0.0], n, interpolation="cubic")
    first = (m - 1) / 2 - (n - 1) / 2
    xs, ys = first + 0.5 + np.arange(n), first + 0.25 + np.arange(n)
    np.testing.assert_array_equal(got, (3.0 * xs[None, :] + 5.0 * ys[:, None] + 7.0).astype(np.float32))
    layer = np.random.default_rng(2).standard_normal((m, m)).astype(np.float32)
    whole = path_opd(layer[None], [0.0], [(0.0, 0.0)], PS, [0.0, 0.0], n, interpolation="cubic")
    c = int(first)  # (m − 1)/2 − (n − 1)/2 = 22: a whole pixel
    np.testing.assert_array_equal(whole, layer[c : c + n, c : c + n])


def test_cubic_read_needs_its_wider_support_and_names_it():
    # a footprint whose first support pixel is 1 and last 39 (of 0 … 39) fits the bilinear read, and not
    # the cubic one (support 0 … 40)
    m, n = 40, 38
    layer = np.zeros((m, m), np.float32)
    path_opd(layer[None], [0.0], [(0.5, 0.5)], PS, [0.0, 0.0], n)
    with pytest.raises(FootprintError, match="layer 0"):
        path_opd(layer[None], [0.0], [(0.5, 0.5)], PS, [0.0, 0.0], n, interpolation="cubic")
    with pytest.raises(ValueError, match="interpolation must be one of"):
        path_opd(layer[None], [0.0], [(0.5, 0.5)], PS, [0.0, 0.0], n, interpolation="nearest")


@pytest.mark.parametrize("interpolation", ["bilinear", "cubic"])
def test_numpy_twins_give_the_compiled_kernels_bits(interpolation, kernels):
    # a run reads its layers with either (aosim.optics.propagation.compiled_for): the same bits for
    # stars, laser guide stars, bands of rows and many directions, whole-pixel and sub-pixel offsets
    if kernels == "compiled":
        pytest.skip("compares both: once is enough")
    rng = np.random.default_rng(21)
    for trial in range(40):
        L, n = int(rng.integers(1, 4)), int(rng.integers(4, 30))
        layers = [rng.standard_normal((n + 40, n + 40)).astype(np.float32) for _ in range(L)]
        h = np.sort(rng.uniform(0, 12000, L))
        offs = rng.random((L, 2))
        if trial % 4 == 0:
            offs[0] = [0.0, rng.random()]
        H = np.inf if trial % 2 else 90e3
        rows = None if trial % 3 else (int(rng.integers(0, n // 2)), int(rng.integers(n // 2, n + 1)))
        theta = rng.uniform(-1.5, 1.5, 2) * PS / max(h[-1], 1.0)
        dirs = [theta, -theta, np.zeros(2)]
        got = {}
        for mode in (False, True):
            propagation.use_compiled_kernels(mode)
            one = path_opd(layers, h, offs, PS, theta, n, source_altitude_m=H, rows=rows, interpolation=interpolation)
            many = sum_stacks_many(
                [(layers, h, offs, interpolation)], PS, dirs, n, np.empty((3, n, n), np.float32), source_altitude_m=H
            )
            got[mode] = (one.copy(), many.copy())
        for a, b in zip(got[False], got[True]):
            np.testing.assert_array_equal(a.view(np.uint32), b.view(np.uint32))
