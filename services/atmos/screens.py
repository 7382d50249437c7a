"""Infinite von Kármán phase screens that scale to ELT size: periodic across the wind, AR along it.

Method (a "Fourier-AR strip"; pure numpy/scipy, no I/O)
-------------------------------------------------------
The screen is a strip of *lines* (columns of the window when the wind blows mostly along x, rows
when mostly along y). Across the wind the strip is periodic with a period of P pixels, P ≥ the
window plus an alias margin (:func:`period_pixels`); along the wind it grows for ever. Expanding
each line in its P Fourier modes, φ(u, v) = Σ_j a_j(u) exp(2πi j v / P) (u along the wind, v
across, pixels), turns the screen into independent stationary 1-D processes a_j(u), one per
mode, because von Kármán turbulence is stationary and isotropic. Their exact autocovariances are

    c_j(s) = (1/P) Σ_{r ∈ ℤ} C(s Δ, r Δ) exp(−2πi j r / P),

the covariances of the grid samples of the periodised field (C is the von Kármán phase
covariance, Δ the pixel scale). A new line is drawn, mode by mode, from its Gaussian conditional
on the same mode of the existing lines at the stencil distances d ∈ {1, 2, 4, 6, 8, 11, 16, …, n}
(two nearest lines, then a √2 geometric progression, then the far window edge n):

    a_j(new) = Σ_d α_jd a_j(d) + β_j ξ_j,   α_j = C_zz⁻¹ C_zx,   β_j² = c_j(0) − C_xz α_j,

ξ_j unit complex normal (real for j = 0 and the Nyquist mode). The far lines are what keep the
large scales (tilt, piston-removed variance, the structure function near the window size) right
as the screen moves (Assémat, Wilson & Gendron 2006 showed the same for their 2-D stencil); here
every stencil line is used in full, because in the mode basis a whole line costs one number per
mode. Wind across the strip is an exact cyclic translation of the periodic strip, so any wind
direction is exact frozen flow; the strip grows along the axis with the larger wind component.

Costs (n window pixels, P period, H = P/2 + 1 modes, k ≈ 2 log₂ n stencil distances, M = n/8)
------------------------------------------------------------------------------------------------
* covariance table: O(k² · P) cubic-spline evaluations of C (the Bessel function is tabulated
  once on a log grid), O(k² P log P) FFTs;
* conditionals: one batched k × k eigendecomposition per mode for every truncated stencil used
  while the first window is built, O(k · H · k³), shared by all layers of the same geometry
  (cached in-process by (n, P, Δ, L0, stencil));
* first window: n AR steps in the mode domain, O(n k H), then one batched inverse FFT, O(n P log P);
* each new line: O(k H) plus one inverse FFT of length P;
* memory: (n + 2M) × P float32 lines plus (n + 2M) × P/2 complex64 modes: 8.1 P n bytes.
Nothing is O(n³): measured on this 2-core machine, n = 4204 (42 m at 1 cm, L0 = 25 m, P = 8192):
see ``bench/atmos_bench.py`` and bench/RESULTS.md.

What it loses
-------------
* Across the wind the covariance is periodised, C_P(r) = Σ_m C(r + mP): at lags inside the window
  the largest alias is C((P − n)Δ), at most ``alias_tolerance`` (default 10⁻⁴) of the variance,
  unless P hits ``max_period_px`` (default max(4096, 3n); very large L0 at fine sampling), where
  :attr:`InfinitePhaseScreen.alias_fraction` says what is left. The turbulence across the wind
  repeats after P pixels of cross-wind travel (exact frozen flow of a periodic strip).
* Along the wind each line is conditioned on the stencil lines only, not on the whole past.
  Measured at n = 64 (D = 8 m, r0 = 0.15 m, L0 = 25 m), 60 screens × 60 widths after 10 widths of
  travel, deviation from theory ± 1 standard error: wind along x — structure function −0.2 ± 0.2 %
  (1 px) … −0.6 ± 1.7 % (63 px) along the wind, −0.3 ± 0.2 % … −1.4 ± 1.1 % across it, tilt
  −0.7 ± 1.6 %, piston-removed variance −0.6 ± 1.0 %; wind at 30° — structure function within
  −1.4 ± 1.4 %, tilt −2.3 ± 1.5 %, piston-removed −1.0 ± 0.9 % (wind along y is the exact transpose
  of x). No deviation is resolved beyond ~1.6 σ. The default tests (tests/services/test_atmos_screens.py)
  check fresh windows, ≥ 10 widths of travel in four directions, 100 widths at 45° and the low
  orders of a 42 m window, with 4 σ + 1–2 % bands.

Units: pixel scale, r0, L0 in metres; the published window is optical path difference (OPD) in
metres, float32. Internally the covariance algebra is float64 for r0 = 1 m (α does not depend on
r0; β scales as r0^(−5/6)).
"""

from __future__ import annotations

import functools
import math

from typing import TYPE_CHECKING

import numpy as np

from aosim.optics.turbulence import von_karman_covariance

if TYPE_CHECKING:
    from scipy.interpolate import CubicSpline

# scipy is imported where it is used, not here: validating a manifest imports this module (through
# the stage) and needs none of it (docs/startup.md, "What a process imports")

__all__ = ["InfinitePhaseScreen", "move_offset", "period_pixels", "stencil_distances"]

#: Covariance below this fraction of the variance is treated as zero when folding C across the period.
_NEGLIGIBLE = 1e-10


def stencil_distances(n_px: int, n_full: int = 2, growth: float = 2**0.5, far_edge: bool = True) -> tuple[int, ...]:
    """Return the line distances d ≥ 1 the AR step conditions on.

    1 … ``n_full``, then 2·n_full and each next d = round(growth · d) while d < n_px, then d = n_px
    if ``far_edge``. Increasing, so the stencil truncated to d ≤ t (used while the first window is
    built) is a prefix.

    Parameters
    ----------
    n_px : int
        Window size in pixels (≥ 2).
    n_full : int, default 2
        Nearest lines always used (clipped to 1 … n_px).
    growth : float, default √2
        Ratio between successive far distances (> 1).
    far_edge : bool, default True
        Include the far window edge d = n_px.

    Returns
    -------
    tuple of int
        The distances in pixels, increasing.

    Raises
    ------
    ValueError
        ``n_px`` < 2 or ``growth`` ≤ 1.
    """
    if n_px < 2:
        raise ValueError(f"n_px must be at least 2, got {n_px}")
    if not growth > 1:
        raise ValueError(f"growth must be > 1, got {growth}")
    n_full = max(1, min(int(n_full), n_px))
    dists = list(range(1, n_full + 1))
    d = 2 * n_full
    while d < n_px:
        dists.append(d)
        d = max(d + 1, int(round(d * growth)))
    if far_edge and dists[-1] < n_px:
        dists.append(n_px)
    return tuple(dists)


def move_offset(offset_px: float, shift_px: float) -> tuple[float, int]:
    """Do the frozen-flow bookkeeping of one axis after the turbulence moves ``shift_px`` pixels.

    φ_new(x) = φ_old(x − d): the offset decreases.

    Parameters
    ----------
    offset_px : float
        Current sub-pixel offset, pixels, in [0, 1).
    shift_px : float
        Signed shift of the turbulence, pixels.

    Returns
    -------
    offset_px : float
        New offset in [0, 1), pixels.
    crossed : int
        Signed whole pixels crossed.
    """
    o = offset_px - shift_px
    k = math.floor(o)
    o -= k
    if o >= 1.0:  # round-off guard
        o -= 1.0
        k += 1
    return o, int(k)


def _correlation_radius_m(L0_m: float, fraction: float) -> float:
    """Smallest separation (m) beyond which the von Kármán covariance is < ``fraction`` of the variance."""
    c0 = float(von_karman_covariance(0.0, 1.0, L0_m))
    lo, hi = 0.0, L0_m
    while float(von_karman_covariance(hi, 1.0, L0_m)) > fraction * c0:
        lo, hi = hi, 2 * hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if float(von_karman_covariance(mid, 1.0, L0_m)) > fraction * c0:
            lo = mid
        else:
            hi = mid
    return hi


def period_pixels(
    n_px: int, pixel_scale_m: float, L0_m: float, alias_tolerance: float = 1e-4, max_period_px: int | None = None
) -> int:
    """Return the period P across the wind: the smallest FFT-friendly P with C((P − n)Δ) ≤ tol · C(0).

    Parameters
    ----------
    n_px : int
        Window size n in pixels.
    pixel_scale_m : float
        Pixel scale Δ in metres.
    L0_m : float
        Von Kármán outer scale in metres.
    alias_tolerance : float, default 1e-4
        Largest alias covariance tol, as a fraction of the variance C(0).
    max_period_px : int, optional
        Cap on P in pixels; None: max(4096, 3 n).

    Returns
    -------
    int
        The period P in pixels.

    Raises
    ------
    ValueError
        The cap does not exceed the window.
    """
    margin_m = _correlation_radius_m(L0_m, alias_tolerance)
    need = n_px + max(1, math.ceil(margin_m / pixel_scale_m))
    cap = max(4096, 3 * n_px) if max_period_px is None else int(max_period_px)
    if cap <= n_px:
        raise ValueError(f"max_period_px ({cap}) must exceed the window ({n_px} px)")
    import scipy.fft

    P = scipy.fft.next_fast_len(min(need, cap), real=True)
    return int(P)


def _covariance_spline(rho_max_px: float, pixel_scale_m: float, L0_m: float) -> CubicSpline:
    """Cubic spline of C(ρ) (rad², r0 = 1 m) in ln ρ for ρ ∈ [1, ρ_max] pixels.

    Why a table: scipy's Bessel K costs ~1 µs per value, and the folds need ~10⁷ values at ELT
    size. Knot spacing 2.5·10⁻⁴ in ln ρ gives a relative error ~10⁻¹⁴ (h⁴ rule; C is smooth for ρ > 0).
    """
    n_knots = max(64, int(math.ceil(math.log(max(rho_max_px, 2.0)) / 2.5e-4)) + 1)
    log_rho = np.linspace(0.0, math.log(max(rho_max_px, 2.0)), n_knots)
    values = von_karman_covariance(pixel_scale_m * np.exp(log_rho), 1.0, L0_m)
    from scipy.interpolate import CubicSpline

    return CubicSpline(log_rho, values)


def _mode_covariances(lags: np.ndarray, P: int, pixel_scale_m: float, L0_m: float) -> np.ndarray:
    """c_j(s) for the line lags s = ``lags`` (pixels, ≥ 0): float64 (len(lags), P//2 + 1), rad², r0 = 1 m.

    C(sΔ, rΔ) is summed over all r ∈ ℤ with |r| ≤ R, R the reach beyond which C < 10⁻¹⁰ C(0)
    (the neglected tail shifts any c_j by < 10⁻⁶ of the smallest c_j at the sampling limit),
    folded into one period, then Fourier transformed across it; the result is real because C is even in r.
    """
    import scipy.fft

    reach = int(math.ceil(_correlation_radius_m(L0_m, _NEGLIGIBLE) / pixel_scale_m))
    r = np.arange(reach + 1, dtype=np.float64)
    spline = _covariance_spline(math.hypot(float(lags.max()), reach) + 1.0, pixel_scale_m, L0_m)
    c0 = float(von_karman_covariance(0.0, 1.0, L0_m))
    fold_index = np.concatenate([np.arange(reach + 1), -np.arange(1, reach + 1)]) % P
    out = np.empty((len(lags), P // 2 + 1))
    for i, s in enumerate(lags):
        rho = np.hypot(float(s), r)
        half = np.empty_like(rho)
        if s == 0:
            half[0] = c0
            half[1:] = spline(np.log(rho[1:]))
        else:
            half[:] = spline(np.log(rho))
        folded = np.bincount(fold_index, weights=np.concatenate([half, half[1:]]), minlength=P)
        out[i] = scipy.fft.rfft(folded).real / P
    return out


def _conditionals(cov: np.ndarray, lag_pos: dict[int, int], dists: tuple[int, ...], prefixes):
    """Per-mode Gaussian conditionals of a new line given the lines at ``dists[:k]``, k in ``prefixes``.

    cov : (n_lags, H) c_j at the lags listed in ``lag_pos`` (lag → row).
    Returns {k: (alpha (k, H) float64, beta (H,) float64)} (rad, r0 = 1 m) with
    a_new = Σ_d alpha[d] a_d + beta ξ.

    One Cholesky factor per mode serves every prefix: the stencil is ordered by distance, so a
    truncated stencil is a leading block, whose factor is the leading block L_k of L. With
    Y = L⁻¹ C_zx: alpha_k = L_kᵀ⁻¹ Y_k and beta_k² = c(0) − |Y_k|². The correlation matrices of the
    smoothest (lowest) modes are nearly singular; a diagonal load of 10⁻¹² (raised ×10 until the
    factorisation succeeds) regularises them, i.e. conditions on the stencil known to 10⁻⁶ of its rms.
    """
    d = np.asarray(dists)
    k = len(d)
    c0 = cov[lag_pos[0]]
    safe = np.where(c0 > 0, c0, 1.0)
    czz = cov[[[lag_pos[abs(int(a) - int(b))] for b in d] for a in d]]  # (k, k, H)
    czz = np.moveaxis(czz, -1, 0) / safe[:, None, None]  # (H, k, k) correlations
    czx = cov[[lag_pos[int(a)] for a in d]].T / safe[:, None]  # (H, k)
    load = 1e-12
    while True:
        try:
            L = np.linalg.cholesky(czz + load * np.eye(k))
            break
        except np.linalg.LinAlgError:
            if load > 1e-6:
                raise
            load *= 10
    Y = np.linalg.solve(L, czx[..., None])[..., 0]  # (H, k)
    innovation = np.clip(1.0 - np.cumsum(Y**2, axis=1), 0.0, None)  # β² for every prefix
    out = {}
    for kk in prefixes:
        Lt = np.swapaxes(L[:, :kk, :kk], 1, 2)
        alpha = np.linalg.solve(Lt, Y[:, :kk, None])[..., 0]
        out[kk] = (np.ascontiguousarray(alpha.T), np.sqrt(innovation[:, kk - 1] * c0))
    return out


@functools.lru_cache(maxsize=8)
def _mode_model(n_px: int, P: int, pixel_scale_m: float, L0_m: float, dists: tuple[int, ...]):
    """Return (steady, init, sigma0), the per-mode AR model of one screen geometry.

    The conditionals of the full stencil, of every truncated stencil {d ≤ t} used while the first
    window is built (keyed by the number of distances), and the per-mode standard deviation
    c_j(0)^½ of the first line. rad, r0 = 1 m; arrays read-only. Conditionals are (alpha (k, 2H)
    float32, beta (2H,) float64), each mode's value repeated for its real and imaginary part.
    """
    lags = sorted({0} | set(dists) | {abs(a - b) for a in dists for b in dists})
    lag_pos = {s: i for i, s in enumerate(lags)}
    cov = _mode_covariances(np.asarray(lags, dtype=np.int64), P, pixel_scale_m, L0_m)
    prefixes = sorted({int(np.searchsorted(dists, t, side="right")) for t in range(1, n_px)} | {len(dists)})
    init = {}
    for k, (alpha, beta) in _conditionals(cov, lag_pos, dists, prefixes).items():
        # interleaved (re, im) float32, to act on the float32 view of the complex64 modes
        alpha2 = np.repeat(alpha, 2, axis=1).astype(np.float32)
        beta2 = np.repeat(beta, 2)
        alpha2.setflags(write=False)
        beta2.setflags(write=False)
        init[k] = (alpha2, beta2)
    sigma0 = np.sqrt(np.clip(cov[lag_pos[0]], 0.0, None))
    sigma0.setflags(write=False)
    return init[len(dists)], init, sigma0


class InfinitePhaseScreen:
    """One turbulent layer: a square window of OPD (metres, float32) that moves with the wind.

    Parameters
    ----------
    n_px : int
        Window size in pixels; the window is (n_px, n_px), row index = y, column index = x.
    pixel_scale_m : float
        Pixel pitch of the screen in metres.
    r0_m : float
        Fried parameter in metres at ``r0_wavelength_m``.
    L0_m : float
        Von Kármán outer scale in metres (finite).
    rng : numpy.random.Generator
        The only source of randomness (same seed → bit-identical windows).
    r0_wavelength_m : float, default 500e-9
        Wavelength (m) at which ``r0_m`` is given; phase φ there is converted to OPD = φ λ/(2π).
    wind_direction_deg : float, default 0.0
        Direction the wind blows towards (degrees from +x towards +y). It only chooses the axis
        the strip grows along (the one with the larger wind component); any later motion, in
        any direction, is exact frozen flow.
    **options
        ``n_full`` (int, default 2) and ``growth`` (float, default √2), ``far_edge`` (bool,
        default True): the stencil, see :func:`stencil_distances`; ``alias_tolerance`` (default
        10⁻⁴) and ``max_period_px`` (default max(4096, 3 n)): the period, see :func:`period_pixels`.

    Notes
    -----
    The continuous screen is φ(x, y). The value seen at continuous window coordinate (u, v)
    [pixels; u along columns = x, v along rows = y] is ``window`` sampled at (u + ox, v + oy)
    with bilinear interpolation, (ox, oy) = ``offset_px``. ``advance((dx, dy))`` moves the
    turbulence by (dx, dy) metres (frozen flow): φ_new(x) = φ_old(x − d). Wind towards +x
    therefore brings new turbulence in at column 0 (the column at index n_px−1 is dropped).
    """

    _OPTIONS = {"n_full", "growth", "far_edge", "alias_tolerance", "max_period_px"}

    def __init__(
        self,
        n_px: int,
        pixel_scale_m: float,
        r0_m: float,
        L0_m: float,
        rng: np.random.Generator,
        r0_wavelength_m: float = 500e-9,
        wind_direction_deg: float = 0.0,
        **options,
    ):
        if not np.isfinite(L0_m) or L0_m <= 0:
            raise ValueError("L0_m must be finite and positive")
        unknown = set(options) - self._OPTIONS
        if unknown:
            raise TypeError(f"unknown screen options: {sorted(unknown)}")
        self.n_px = n = int(n_px)
        self.pixel_scale_m = float(pixel_scale_m)
        self.r0_m = float(r0_m)
        self.L0_m = float(L0_m)
        self.r0_wavelength_m = float(r0_wavelength_m)
        self.rng = rng
        theta = math.radians(float(wind_direction_deg))
        #: "x": lines are window columns (strip grows along x); "y": lines are rows.
        self.grows_along = "x" if abs(math.cos(theta)) >= abs(math.sin(theta)) else "y"
        self.distances = stencil_distances(
            n, options.get("n_full", 2), options.get("growth", 2**0.5), options.get("far_edge", True)
        )
        self.period_px = P = period_pixels(
            n, self.pixel_scale_m, self.L0_m, options.get("alias_tolerance", 1e-4), options.get("max_period_px")
        )
        (self._alpha2, self._beta), init, sigma0 = _mode_model(n, P, self.pixel_scale_m, self.L0_m, self.distances)
        c0 = float(von_karman_covariance(0.0, 1.0, self.L0_m))
        #: Alias of the periodised covariance at the largest lag in the window, fraction of the variance.
        self.alias_fraction = float(von_karman_covariance((P - n) * self.pixel_scale_m, 1.0, self.L0_m)) / c0
        # OPD (m) per unit-r0 phase (rad): r0^(-5/6) · λ / 2π
        self._noise_scale = self.r0_m ** (-5 / 6) * self.r0_wavelength_m / (2 * np.pi)
        self._H = P // 2 + 1
        self._dist = np.asarray(self.distances, dtype=np.intp)

        # Line buffers with margins: the window's lines are c … c+n−1; new lines go into the
        # margins and both buffers are re-centred (one O(nP) copy) when a margin is used up.
        self._margin = M = max(8, n // 8)
        self._n_lines = W = n + 2 * M
        # Spatial lines, laid out so that the published window is a plain slice (rows contiguous).
        self._buf = np.zeros((P, W) if self.grows_along == "x" else (W, P), dtype=np.float32)
        self._lines = self._buf.T if self.grows_along == "x" else self._buf  # (W, P) view
        self._modes = np.zeros((W, self._H), dtype=np.complex64)  # a_j of every line, OPD units
        self._modes_f = self._modes.view(np.float32)  # (W, 2H): (re, im) pairs
        self._c = M
        self._r = 0  # first window row/column across the wind, in [0, P)
        #: Counts the advances that changed the window's pixels (a whole pixel crossed) and the
        #: restores: a copy of the window stays valid while it is unchanged (only the offsets move).
        self.window_moves = 0
        self._off = np.zeros(2, dtype=np.float64)  # [along, across] sub-pixel offsets in [0, 1)
        self._wrap: np.ndarray | None = None  # (n, n) float32, allocated the first time the window straddles the period

        # First window: line 0 from its marginal, line t from the stencil truncated to d ≤ t; the
        # noise is drawn in blocks of lines (the same stream as line by line).
        scale = self._noise_scale
        k_of_t = np.searchsorted(self._dist, np.arange(n), side="right")
        beta_scaled = {
            k: (b * scale).astype(np.float32) for k, (_, b) in init.items()
        }  # once per stencil, not per line
        block = 256
        for t0 in range(0, n, block):
            xi = self._unit_noise(min(block, n - t0))
            for i in range(xi.shape[0]):
                t = t0 + i
                if t == 0:
                    self._modes[M] = (sigma0 * scale) * xi[0].astype(np.float64).view(np.complex128)
                    continue
                k = int(k_of_t[t])
                alpha2 = init[k][0]
                self._predict(M + t, M + t - self._dist[: alpha2.shape[0]], alpha2, beta_scaled[k], xi[i])
        import scipy.fft

        for a in range(M, M + n, block):  # batched inverse FFT, bounded temporaries
            b = min(a + block, M + n)
            self._lines[a:b] = scipy.fft.irfft(self._modes[a:b], n=P, axis=1, norm="forward")
        self._beta2_scaled = (self._beta * scale).astype(np.float32)

    # ------------------------------------------------------------------ public API
    @property
    def window(self) -> np.ndarray:
        """Window, float32 (n_px, n_px) OPD in metres, row = y, column = x; read-only.

        Valid until the next :meth:`advance` (a view, or a copy when the window straddles the period).
        """
        n, P, r, c = self.n_px, self.period_px, self._r, self._c
        if r + n <= P:
            w = self._buf[r : r + n, c : c + n] if self.grows_along == "x" else self._buf[c : c + n, r : r + n]
        else:
            wrap = self._wrap
            if wrap is None:
                wrap = self._wrap = np.empty((n, n), dtype=np.float32)
            w = self.copy_window(wrap)
        w = w.view()
        w.flags.writeable = False
        return w

    def copy_window(self, out: np.ndarray) -> np.ndarray:
        """Write the window into ``out`` without a temporary.

        Parameters
        ----------
        out : ndarray of float32, shape (n_px, n_px)
            Destination, OPD in metres (row = y, column = x).

        Returns
        -------
        ndarray of float32, shape (n_px, n_px)
            ``out``.
        """
        n, P, r, c = self.n_px, self.period_px, self._r, self._c
        first = min(n, P - r)
        if self.grows_along == "x":
            out[:first] = self._buf[r : r + first, c : c + n]
            out[first:] = self._buf[: n - first, c : c + n]
        else:
            out[:, :first] = self._buf[c : c + n, r : r + first]
            out[:, first:] = self._buf[c : c + n, : n - first]
        return out

    @property
    def offset_px(self) -> np.ndarray:
        """(2,) float64 [ox, oy], each in [0, 1): sub-pixel offset, read window at index + offset."""
        along, across = self._off
        return np.array([along, across] if self.grows_along == "x" else [across, along])

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the line buffers (spatial float32 and modal complex64)."""
        return int(self._buf.nbytes + self._modes.nbytes + (0 if self._wrap is None else self._wrap.nbytes))

    def advance(self, shift_m) -> None:
        """Move the turbulence by ``shift_m`` = (dx, dy) metres (frozen flow, any direction/size).

        φ_new(x) = φ_old(x − d). The offset decreases by d / pixel_scale (mod 1). Along the axis
        the strip grows, each pixel boundary crossed adds one AR line on the upwind side; across
        it the periodic strip is translated (an index shift, exact).

        Parameters
        ----------
        shift_m : array_like of float, shape (2,)
            Shift (dx, dy) of the turbulence in metres.
        """
        dx, dy = (float(v) for v in np.asarray(shift_m, dtype=float).reshape(2))
        along, across = (dx, dy) if self.grows_along == "x" else (dy, dx)
        k_along = self._move_offset(0, along)
        k_across = self._move_offset(1, across)
        self._r = (self._r + k_across) % self.period_px
        if k_along or k_across:
            self.window_moves += 1
        while k_along < 0:
            self._add_line(before=True)
            k_along += 1
        while k_along > 0:
            self._add_line(before=False)
            k_along -= 1

    # ------------------------------------------------------------------ internals
    def _move_offset(self, axis: int, shift_m: float) -> int:
        """Apply a shift (m) to one sub-pixel offset; returns the whole pixels crossed (signed)."""
        self._off[axis], k = move_offset(self._off[axis], shift_m / self.pixel_scale_m)
        return k

    def _unit_noise(self, count: int) -> np.ndarray:
        """Return (count, 2H) float32: ξ_j of ``count`` lines as (re, im) pairs, E|ξ_j|² = 1.

        Real for j = 0 (and the Nyquist mode when P is even); P normal draws per line, line after line.
        """
        P, H = self.period_px, self._H
        g = self.rng.standard_normal((count, P), dtype=np.float32)
        xi = np.zeros((count, 2 * H), dtype=np.float32)
        n_complex = H - 2 if P % 2 == 0 else H - 1  # modes with an imaginary part
        xi[:, 0::2] = g[:, :H]
        xi[:, 3 : 2 + 2 * n_complex : 2] = g[:, H:]
        xi[:, 2 : 2 + 2 * n_complex] *= np.float32(2**-0.5)
        return xi

    def _predict(
        self, pos: int, sources: np.ndarray, alpha2: np.ndarray, beta2_scaled: np.ndarray, xi: np.ndarray
    ) -> None:
        """Write the modes of the new line ``pos`` from the lines at buffer indices ``sources`` (k,).

        Σ_d alpha[d] a_d + beta ξ, evaluated on (re, im) float32 pairs (alpha2 (k, 2H)).
        """
        modes = self._modes_f
        a = beta2_scaled * xi
        for i, src in enumerate(sources):  # no gathered copy of the k source lines
            a += alpha2[i] * modes[src]
        modes[pos] = a

    def _recentre(self) -> None:
        n, M, c = self.n_px, self._margin, self._c
        self._lines[M : M + n] = self._lines[c : c + n].copy()
        self._modes[M : M + n] = self._modes[c : c + n].copy()
        self._c = M

    def _add_line(self, before: bool) -> None:
        import scipy.fft  # in sys.modules since __init__: a dictionary look-up

        n, W = self.n_px, self._n_lines
        if (before and self._c == 0) or (not before and self._c + n == W):
            self._recentre()
        c = self._c
        pos, sources = (c - 1, c - 1 + self._dist) if before else (c + n, c + n - self._dist)
        self._predict(pos, sources, self._alpha2, self._beta2_scaled, self._unit_noise(1)[0])
        self._lines[pos] = scipy.fft.irfft(self._modes[pos], n=self.period_px, norm="forward")
        self._c = c - 1 if before else c + 1

    # ------------------------------------------------------------------ checkpoint
    def state(self) -> dict:
        """Return what changes as the screen moves, for a checkpoint.

        Returns
        -------
        dict
            ``grows_along``; ``buf``: the line buffer, float32 (P, W) or (W, P), OPD in metres;
            ``modes``: complex64 (W, P/2 + 1); ``c``, ``r``: the window position (int); ``off``:
            the sub-pixel offsets, float64 (2,) pixels; ``rng``: the generator's state. The
            buffers are the screen's own (written before the next advance).
        """
        return {
            "grows_along": self.grows_along,
            "buf": self._buf,
            "modes": self._modes,
            "c": int(self._c),
            "r": int(self._r),
            "off": self._off,
            "rng": self.rng.bit_generator.state,
        }

    def restore(self, state: dict) -> None:
        """Continue from :meth:`state` of a screen built with the same arguments (bit-identical).

        Parameters
        ----------
        state : dict
            What :meth:`state` returned.

        Raises
        ------
        ValueError
            The state is of a screen of another orientation or size.
        """
        if state["grows_along"] != self.grows_along or state["buf"].shape != self._buf.shape:
            raise ValueError(
                f"screen state grows along {state['grows_along']} with buffer {state['buf'].shape}, "
                f"this screen along {self.grows_along} with {self._buf.shape}"
            )
        self._buf[...] = state["buf"]  # in place: _lines is a view of it
        self._modes[...] = state["modes"]  # in place: _modes_f is a view of it
        self._c, self._r = int(state["c"]), int(state["r"])
        self._off[...] = state["off"]
        self.rng.bit_generator.state = state["rng"]
        self.window_moves += 1
