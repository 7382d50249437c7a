"""Statistical and bookkeeping tests of services.atmos.screens.InfinitePhaseScreen.

Set-up: D = 8 m window (64 px × 0.125 m), r0 = 0.15 m at 500 nm, L0 = 25 m, default stencil.

How tolerances are derived (statistical tests): an estimate (structure function at a lag,
piston-removed variance, tilt variance) is formed per independent screen (its own seed), each
screen averaging many snapshots; the standard error of the grand mean is the sample standard
deviation across the K screens divided by √K (this accounts for any correlation between the
snapshots of one screen, including the L0-scale correlation of successive windows). The test
passes when |estimate/theory − 1| ≤ 4·SE/theory + MODEL, where MODEL is a stated allowance for
the stencil approximation of the AR recursion. Studies with the default stencil (K = 100-150
screens × 60 widths each, wind along x, y and 30°) found no bias resolved beyond ~2 σ, with
1 σ ≈ 0.1-0.3 % (lags ≤ 4 px), ≈ 1.2 % (lag 63 px), ≈ 1.3 % (tilt), ≈ 0.8 % (piston-removed);
the largest deviations seen were −2.8 % (structure function, 48 px, wind along y) and −1.6 %
(tilt): MODEL_SF = 1 %, MODEL_LOW = 2 %.
"""

from __future__ import annotations


import numpy as np
import pytest

from aosim.optics.turbulence import (
    piston_removed_variance,
    r0_at_wavelength,
    von_karman_covariance,
    von_karman_structure_function,
)
from aosim.services.atmos.screens import InfinitePhaseScreen

N_PX, PIX, R0, L0, LAM = 64, 0.125, 0.15, 25.0, 500e-9
LAGS = np.array([1, 2, 4, 8, 16, 32, 63])
MODEL_SF = 0.01
MODEL_LOW = 0.02
N_SIGMA = 4.0

_xs = np.arange(N_PX) - (N_PX - 1) / 2
PUPIL = (_xs[None, :] ** 2 + _xs[:, None] ** 2) <= (N_PX / 2) ** 2
D_EFF = np.sqrt(4 * PUPIL.sum() / np.pi) * PIX  # diameter of the disc with the pupil's area
_A_TILT = _xs / np.sum(_xs**2)  # least-squares slope weights (rad per pixel)
_U = np.full(N_PX, 1.0 / N_PX)


def _screen(seed, **kw):
    return InfinitePhaseScreen(N_PX, PIX, R0, L0, np.random.default_rng(seed), r0_wavelength_m=LAM, **kw)


def _phase(window, lam=LAM):
    return window.astype(np.float64) * (2 * np.pi / lam)


def _tilt_theory():
    """Variance of the LS x-slope over the square window: Σ_lags Ca(δx) Cu(δy) B(δx, δy)."""
    ca, cu = np.correlate(_A_TILT, _A_TILT, "full"), np.correlate(_U, _U, "full")
    d = np.arange(-(N_PX - 1), N_PX)
    B = von_karman_covariance(PIX * np.hypot(d[:, None], d[None, :]), R0, L0)  # [δy, δx]
    return float(cu @ B @ ca)


def _stats(ph):
    """Per-snapshot statistics of a phase window (rad): SF along x and y, tilt², piston-removed var."""
    sfx = np.array([np.mean((ph[:, k:] - ph[:, :-k]) ** 2) for k in LAGS])
    sfy = np.array([np.mean((ph[k:, :] - ph[:-k, :]) ** 2) for k in LAGS])
    tilt2 = 0.5 * ((_U @ ph @ _A_TILT) ** 2 + (_A_TILT @ ph @ _U) ** 2)
    return {"sfx": sfx, "sfy": sfy, "tilt": tilt2, "pr": np.var(ph[PUPIL])}


def _theory():
    sf = von_karman_structure_function(LAGS * PIX, R0, L0)
    return {"sfx": sf, "sfy": sf, "tilt": _tilt_theory(), "pr": piston_removed_variance(D_EFF, R0, L0)}


def _check(per_screen, theory, keys, report):
    """Assert each statistic against theory with the 4·SE + MODEL rule (see module docstring)."""
    K = len(per_screen)
    for key in keys:
        vals = np.array([p[key] for p in per_screen])
        ratio = vals.mean(0) / theory[key]
        se = vals.std(0, ddof=1) / np.sqrt(K) / theory[key]
        model = MODEL_SF if key.startswith("sf") else MODEL_LOW
        tol = N_SIGMA * se + model
        report.append((key, np.round(ratio, 4), np.round(tol, 4)))
        assert np.all(np.abs(ratio - 1) <= tol), (key, ratio, tol)


def _snapshot_means(screen, shift_m, burn_steps, n_snap, steps_between, stats=None):
    """Blow ``screen`` ``burn_steps`` steps of ``shift_m`` (m), then take ``n_snap`` snapshots
    ``steps_between`` steps apart; returns the mean of each statistic (``stats``: default _stats)."""
    stats = stats or _stats
    for _ in range(burn_steps):
        screen.advance(shift_m)
    acc = []
    for _ in range(n_snap):
        for _ in range(steps_between):
            screen.advance(shift_m)
        acc.append(stats(_phase(screen.window)))
    return {k: np.mean([a[k] for a in acc], axis=0) for k in acc[0]}


def _run(seed, direction, step_px, burn_widths, n_snap, per_width=4, **kw):
    """Blow one screen ``burn_widths`` widths, then take ``n_snap`` snapshots every 1/per_width
    of a width; returns the per-screen mean of each statistic."""
    s = _screen(seed, wind_direction_deg=np.degrees(np.arctan2(direction[1], direction[0])), **kw)
    d = np.asarray(direction, float) / np.hypot(*direction) * step_px * PIX
    steps = int(np.ceil(N_PX / step_px))  # steps per window width
    return _snapshot_means(s, d, burn_widths * steps, n_snap, steps // per_width)


def test_pupil_discretisation_small():
    # Model term for the pupil test: exact piston-removed variance of the 64-px pixel set
    # (½ mean of D over all pixel pairs) vs the continuous-disc theory at D_EFF.
    # Pair counts per lag (δx, δy) = autocorrelation of the pupil mask (zero-padded FFT).
    f = np.fft.rfft2(PUPIL.astype(float), s=(2 * N_PX, 2 * N_PX))
    counts = np.fft.fftshift(np.fft.irfft2(np.abs(f) ** 2, s=(2 * N_PX, 2 * N_PX)))
    lag = np.arange(-N_PX, N_PX)
    dd = PIX * np.hypot(lag[:, None], lag[None, :])
    npix = PUPIL.sum()
    discrete = float(np.sum(np.round(counts) * von_karman_structure_function(dd, R0, L0))) / (2 * npix**2)
    assert discrete == pytest.approx(piston_removed_variance(D_EFF, R0, L0), rel=1e-3)


def test_initial_window_statistics():
    # K independent initial windows (no motion): the exact first columns plus the AR build.
    theory = _theory()
    per = [_stats(_phase(_screen(1000 + k).window)) for k in range(256)]
    report = []
    _check(per, theory, ["sfx", "sfy", "pr", "tilt"], report)


@pytest.mark.parametrize(
    "direction, step_px, seed0",
    [
        ((1.0, 0.0), 1.0, 2000),
        ((0.0, 1.0), 1.0, 2100),
        ((np.cos(np.pi / 6), np.sin(np.pi / 6)), 1.0, 2200),
        ((-1.0, -0.6), 2.7, 2300),
    ],
    ids=["+x", "+y", "30deg", "-x-y_multipx"],
)
def test_statistics_after_ten_widths(direction, step_px, seed0):
    # 10 window widths of burn-in, then 80 snapshots a quarter width apart (20 more widths), on
    # 24 independent screens (seeds distinct per direction: with equal seeds the +x and +y runs
    # would be exact transposes of each other once the initial window is forgotten).
    theory = _theory()
    per = [_run(seed0 + k, direction, step_px, burn_widths=10, n_snap=80) for k in range(24)]
    report = []
    _check(per, theory, ["sfx", "sfy", "pr", "tilt"], report)


def test_no_drift_long_run():
    # Six screens blown 100 widths at 45° in sub-pixel steps (0.6 px per axis per step), then 20
    # snapshots one width apart each; SE from the six per-screen means (independent screens; a
    # single screen's batch means scatter far more than their count suggests, since successive
    # widths share the L0-scale modes).
    d = np.array([0.6, 0.6]) * PIX
    steps = int(np.ceil(N_PX / 0.6))
    per, means = [], []
    for seed in range(77, 83):
        s = _screen(seed, wind_direction_deg=45.0)
        for _ in range(100 * steps):
            s.advance(d)
        snaps = []
        for _ in range(20):
            for _ in range(steps):
                s.advance(d)
            ph = _phase(s.window)
            snaps.append(_stats(ph))
            means.append(float(_U @ ph @ _U))
        per.append({k: np.mean([a[k] for a in snaps], axis=0) for k in snaps[0]})
    _check(per, _theory(), ["sfx", "sfy", "pr", "tilt"], [])
    # No secular drift of the window mean (piston): every late snapshot within 5 σ of zero,
    # σ² = Σ_lags Cu(δx) Cu(δy) B(δ) the exact variance of the window mean (P(fail) ~ 1e-4 for 120).
    cu = np.correlate(_U, _U, "full")
    lag = np.arange(-(N_PX - 1), N_PX)
    var_mean = float(cu @ von_karman_covariance(PIX * np.hypot(lag[:, None], lag[None, :]), R0, L0) @ cu)
    assert np.max(np.abs(means)) < 5 * np.sqrt(var_mean)


@pytest.mark.slow
@pytest.mark.parametrize("direction", [(1.0, 0.0), (np.cos(np.pi / 6), np.sin(np.pi / 6))], ids=["x", "30deg"])
def test_statistics_high_precision(direction):
    # 60 screens × 60 widths (240 snapshots) after 10 widths; MODEL terms halved.
    global MODEL_SF, MODEL_LOW
    old = MODEL_SF, MODEL_LOW
    MODEL_SF, MODEL_LOW = 0.005, 0.01
    try:
        per = [
            _run(5000 + 100 * int(direction[1] > 0) + k, direction, 1.0, burn_widths=10, n_snap=240) for k in range(60)
        ]
        _check(per, _theory(), ["sfx", "sfy", "pr", "tilt"], [])
    finally:
        MODEL_SF, MODEL_LOW = old


# ---------------------------------------------------------------------------- bookkeeping


def test_api_shapes_and_types():
    s = _screen(1)
    w = s.window
    assert w.shape == (N_PX, N_PX) and w.dtype == np.float32
    assert not w.flags.writeable
    o = s.offset_px
    assert o.shape == (2,) and o.dtype == np.float64 and np.all(o == 0)
    # OPD in metres: rms phase ~ sqrt(B(0)) rad at 500 nm → OPD ~ 1e-6..1e-5 m
    assert 1e-8 < float(np.std(w)) < 1e-4


@pytest.mark.parametrize("shift_px", [(3, 0), (-2, 0), (0, 4), (0, -5), (2, -3), (-7, 6), (130, 0)])
def test_integer_shift_is_exact_frozen_flow(shift_px):
    # φ_new(u) = φ_old(u − d): with zero offset, window_new[r, c] = window_old[r − dy, c − dx].
    s = _screen(5)
    s.advance((0.25 * PIX, -0.4 * PIX))  # start from a non-zero sub-pixel offset
    off = s.offset_px
    old = np.array(s.window)
    dx, dy = shift_px
    s.advance((dx * PIX, dy * PIX))
    new = s.window
    np.testing.assert_allclose(s.offset_px, off, atol=1e-12)
    n = N_PX
    if abs(dx) >= n or abs(dy) >= n:
        return
    rs_new = slice(max(dy, 0), n + min(dy, 0))
    cs_new = slice(max(dx, 0), n + min(dx, 0))
    rs_old = slice(max(-dy, 0), n + min(-dy, 0))
    cs_old = slice(max(-dx, 0), n + min(-dx, 0))
    assert np.array_equal(new[rs_new, cs_new], old[rs_old, cs_old])  # bit-identical overlap


def _bilinear(w, u, v):
    """Bilinear sample of window w at continuous pixel coordinates (u along x, v along y)."""
    i0, j0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - i0, v - j0
    w = w.astype(np.float64)
    return (
        (1 - fu) * (1 - fv) * w[j0, i0]
        + fu * (1 - fv) * w[j0, i0 + 1]
        + (1 - fu) * fv * w[j0 + 1, i0]
        + fu * fv * w[j0 + 1, i0 + 1]
    )


def test_subpixel_offset_bookkeeping():
    # Random sub- and multi-pixel moves in all directions. (1) offset = frac(offset0 − P/pixel)
    # with P the accumulated shift; (2) the bilinear value at a point fixed to the turbulence
    # (window coordinate u = q + P/pixel) never changes while it stays in the window.
    rng = np.random.default_rng(3)
    s = _screen(9)
    P = np.zeros(2)
    q = np.array([[20.3, 31.7], [40.9, 25.2], [33.0, 33.0]])  # (u, v) window coords at t = 0
    ref = _bilinear(s.window, q[:, 0] + s.offset_px[0], q[:, 1] + s.offset_px[1])
    rms = float(np.std(s.window))
    for _ in range(200):
        d = rng.uniform(-0.9, 0.9, size=2) * (3.0 if rng.random() < 0.1 else 0.3)
        if np.any(np.abs(P + d)[None, :] + np.abs(q - 32).max() > 28):
            d = -np.sign(P) * np.abs(d)  # keep the tracked points inside the window
        s.advance(d * PIX)
        P += d
        o = s.offset_px
        expect = np.mod(-P, 1.0)
        assert np.all((o >= 0) & (o < 1))
        np.testing.assert_allclose(np.minimum(np.abs(o - expect), 1 - np.abs(o - expect)), 0, atol=1e-9)
        u = q + P
        val = _bilinear(s.window, u[:, 0] + o[0], u[:, 1] + o[1])
        # identical pixels, weights differ only by float64 round-off of the offsets
        np.testing.assert_allclose(val, ref, rtol=0, atol=1e-6 * rms)


def test_opd_independent_of_wavelength():
    # The same turbulence specified at 500 nm or at 2.2 µm (r0 ∝ λ^(6/5)) gives the same OPD.
    lam2 = 2.2e-6
    r0_2 = r0_at_wavelength(R0, LAM, lam2)
    a = _screen(11)
    b = InfinitePhaseScreen(N_PX, PIX, r0_2, L0, np.random.default_rng(11), r0_wavelength_m=lam2)
    for _ in range(3):
        rms = float(np.std(a.window))
        np.testing.assert_allclose(b.window, a.window, rtol=0, atol=1e-5 * rms)
        a.advance((1.7 * PIX, 0.4 * PIX))
        b.advance((1.7 * PIX, 0.4 * PIX))


def test_phase_structure_function_scales_as_lambda_minus_two():
    # Phase at λ = OPD · 2π/λ: D_φ(λ) (rad²) must match theory with r0(λ) = r0 (λ/λ0)^(6/5), i.e.
    # scale as λ^(-2). 32 independent initial windows; tolerance 4·SE + MODEL_SF as above.
    lam2 = 2.2e-6
    r0_2 = r0_at_wavelength(R0, LAM, lam2)
    th1 = von_karman_structure_function(LAGS * PIX, R0, L0)
    th2 = von_karman_structure_function(LAGS * PIX, r0_2, L0)
    np.testing.assert_allclose(th2 / th1, (LAM / lam2) ** 2, rtol=1e-10)
    per = []
    for k in range(32):
        w = _screen(3000 + k).window
        per.append({"sfx": _stats(_phase(w, lam2))["sfx"], "sfy": _stats(_phase(w, lam2))["sfy"]})
    _check(per, {"sfx": th2, "sfy": th2}, ["sfx", "sfy"], [])


def test_determinism():
    def history(seed):
        s = _screen(seed)
        rng = np.random.default_rng(0)
        for _ in range(150):
            s.advance(rng.uniform(-2.5, 2.5, size=2) * PIX)
        return np.array(s.window), s.offset_px

    w1, o1 = history(42)
    w2, o2 = history(42)
    w3, _ = history(43)
    assert np.array_equal(w1, w2) and np.array_equal(o1, o2)
    assert not np.array_equal(w1, w3)


# ---------------------------------------------------------------------------- ELT size


def test_low_orders_at_elt_size():
    # The large scales of a 42 m window (420 px × 0.1 m, L0 = 25 m: window ≫ L0, the ELT regime):
    # 12 independent screens blown 10 widths along x, then 10 snapshots one width apart each.
    # Checked: tilt of the square window, piston-removed variance over the inscribed disc, and the
    # structure function from 1 px to the window size, with the module's 4·SE + MODEL rule
    # (SE from the per-screen means). Pixel scale is coarse on purpose: the low orders do not
    # depend on it, and the 1 cm case is the benchmark's (bench/atmos_bench.py).
    n, pix = 420, 0.1
    lags = np.array([1, 10, 100, 419])
    xs = np.arange(n) - (n - 1) / 2
    pupil = (xs[None, :] ** 2 + xs[:, None] ** 2) <= (n / 2) ** 2
    d_eff = np.sqrt(4 * pupil.sum() / np.pi) * pix
    a_tilt, u = xs / np.sum(xs**2), np.full(n, 1.0 / n)
    ca, cu = np.correlate(a_tilt, a_tilt, "full"), np.correlate(u, u, "full")
    d = np.arange(-(n - 1), n)
    B = von_karman_covariance(pix * np.hypot(d[:, None], d[None, :]), R0, L0)
    theory = {
        "sfx": von_karman_structure_function(lags * pix, R0, L0),
        "sfy": von_karman_structure_function(lags * pix, R0, L0),
        "tilt": float(cu @ B @ ca),
        "pr": piston_removed_variance(d_eff, R0, L0),
    }

    def stats(ph):
        return {
            "sfx": np.array([np.mean((ph[:, k:] - ph[:, :-k]) ** 2) for k in lags]),
            "sfy": np.array([np.mean((ph[k:] - ph[:-k]) ** 2) for k in lags]),
            "tilt": 0.5 * ((u @ ph @ a_tilt) ** 2 + (a_tilt @ ph @ u) ** 2),
            "pr": np.var(ph[pupil]),
        }

    per = [
        _snapshot_means(
            InfinitePhaseScreen(n, pix, R0, L0, np.random.default_rng(9000 + seed), r0_wavelength_m=LAM),
            (pix, 0.0),
            10 * n,
            10,
            n,
            stats,
        )
        for seed in range(12)
    ]
    _check(per, theory, ["sfx", "sfy", "pr", "tilt"], [])


def test_stencil_reference_still_matches_theory():
    # screen_method = "stencil": the dense 2-D AR reference (services.atmos.stencil_screen), wind
    # along x, 10 widths of burn-in then 20 widths of snapshots, 16 screens; same 4·SE + MODEL rule.
    from aosim.services.atmos.stencil_screen import StencilPhaseScreen

    per = []
    for k in range(16):
        s = StencilPhaseScreen(N_PX, PIX, R0, L0, np.random.default_rng(8000 + k), r0_wavelength_m=LAM)
        per.append(_snapshot_means(s, (PIX, 0.0), 10 * N_PX, 80, N_PX // 4))
    _check(per, _theory(), ["sfx", "sfy", "pr", "tilt"], [])
    out = np.empty((N_PX, N_PX), dtype=np.float32)
    assert np.array_equal(s.copy_window(out), s.window)


@pytest.mark.parametrize("method", ["fourier_ar", "stencil"])
def test_stage_publishes_each_window_as_the_screen_holds_it(method, tmp_path):
    # the stage copies a layer's window into its output only when the screen crossed a whole pixel
    # (window_moves): after every step, and after the calibration's zeros, the output must still be
    # every screen's window, bit for bit, with a slow layer (many steps between copies) and a fast one
    from aosim.services.atmos import Atmosphere
    from aosim.services.atmos.stage import LayerParams
    from aosim.stage import RunInfo, StageContext

    layers = [
        LayerParams(height_m=0.0, cn2_fraction=0.6, wind_speed_ms=3.0, wind_direction_deg=10.0),
        LayerParams(height_m=5000.0, cn2_fraction=0.4, wind_speed_ms=40.0, wind_direction_deg=100.0),
    ]
    params = Atmosphere.Params(telescope_diameter_m=2.0, pupil_pixels=32, layers=layers, screen_method=method)
    run = RunInfo(name="t", run_id="t", seed=3, dt_s=0.002, iterations=40, calibration_iterations=2)
    st = Atmosphere("atmos", params, run)
    st.setup(StageContext(name="atmos", run=run, rng=np.random.default_rng(3), input_specs={}, out_dir=tmp_path))
    copies = []
    for k in range(42):
        out = st.step(k)["layers"].array
        if run.loop_index(k) < 0:
            assert not out.any()
            continue
        for window, screen in zip(st.windows, st.screens):
            np.testing.assert_array_equal(window, screen.window)
        copies.append([screen.window_moves for screen in st.screens])
    moves = np.array(copies)
    assert moves[-1, 0] < 20 < moves[-1, 1]  # the slow layer was left alone on most steps, the fast one not
