"""Reference infinite phase screen with a dense 2-D AR stencil (pure numpy/scipy; small windows only).

Kept as the reference the scalable default (:mod:`services.atmos.screens`) is compared with, and
selectable with ``screen_method = "stencil"``. Set-up is O(m³) with m ≈ 3.75 n stencil points, i.e.
O(n³) time and O(n²) memory (n = window pixels): seconds at n = 256, hours at n = 4200.

Method: Assémat, Wilson & Gendron (2006), Opt. Express 14, 988. A new column (or row) X of the
screen is drawn from the stencil Z of already existing pixels as

    X = A Z + B ε,   A = C_xz C_zz⁻¹,   B Bᵀ = C_xx − A C_zx,   ε ~ N(0, 1),

with the covariances C from :func:`aosim.optics.turbulence.von_karman_covariance`. The same A and
B serve all four edges: the von Kármán covariance is isotropic, so mirroring the stencil (adding
on the other side) or transposing it (adding a row instead of a column) leaves A and B unchanged.

Stencil (see :class:`StencilSpec`): the ``n_full`` = 2 columns nearest to the new one in full,
plus sparse columns at geometrically growing distances d = 4, 6, 8, 11, 16, 23, 33, 47, … (ratio
√2) and the far edge of the window d = n_px, each sampled every ``max(1, floor(d/2))`` rows
(and always at the last row). The sparse far columns are what keeps the large scales (tilt,
piston-removed variance, the structure function near the window size) right: with only the
nearest columns the AR recursion forgets the far side of the window and the low-order power
is lost as the screen moves (Assémat et al. 2006). Measured at n_px = 64, D = 8 m, r0 = 0.15 m,
L0 = 25 m, wind along x, 9000 windows after ≥ 10 widths of travel (1 σ ≈ 1.2 % at 63 px, 1.2 %
on tilt, 0.7 % on piston-removed variance): 2 full columns only (m = 128) → structure function
at 63 px −9.5 %, tilt variance −6 %, piston-removed −2.7 %; sparse ratio 2 (m = 195) → −2 %,
−3 %, −1.7 %; ratio √2 (default, m = 242) → −0.2 %, +0.1 %, −0.4 %. With wind along y and at
30° (6000 windows each) the largest deviations were −2.8 % and +2.4 % at lags ≥ 48 px (≈ 2 σ).
The stencil size is m ≈ 3.75 n_px for any n_px (growth=2 → 3 n_px; plus sparse_step=1 → 2.5 n_px).

Units: pixel scale, r0, L0 in metres; the published window is optical path difference (OPD) in
metres, float32, so its statistics do not depend on the science wavelength. Internally the
covariance algebra is float64 and normalised to r0 = 1 m (A does not depend on r0; B scales
as r0^(-5/6)), so layers that share (n_px, pixel scale, L0, stencil) share the factorisations.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from aosim.optics.turbulence import von_karman_covariance
from .screens import move_offset

__all__ = ["StencilPhaseScreen", "StencilSpec"]


@dataclass(frozen=True)
class StencilSpec:
    """Geometry of the AR stencil, in pixels, relative to a new column at distance 0.

    Points are ordered by distance, so the stencil restricted to d ≤ k is a prefix.

    Parameters
    ----------
    n_px : int
        Window size in pixels.
    distances : tuple of int, length k
        Column distances d ≥ 1 of the stencil columns, pixels, increasing.
    rows : tuple of k tuples of int
        The row indices (0 … n_px−1) used at each distance.
    """

    n_px: int
    distances: tuple[int, ...]
    rows: tuple[tuple[int, ...], ...]

    @classmethod
    def build(
        cls,
        n_px: int,
        n_full: int = 2,
        sparse_step: float = 0.5,
        far_edge: bool = True,
        sparse: bool = True,
        growth: float = 2**0.5,
    ) -> "StencilSpec":
        """Build the default stencil: ``n_full`` full columns, then sparse columns.

        The sparse columns are at d = 2 n_full and each next d = round(growth · d) while d < n_px
        (and d = n_px if ``far_edge``), sampled every max(1, floor(sparse_step · d)) rows plus the
        last row.

        Parameters
        ----------
        n_px : int
            Window size in pixels (≥ 2).
        n_full : int, default 2
            Nearest columns used in full (clipped to 1 … n_px).
        sparse_step : float, default 0.5
            Row step of a sparse column at distance d is max(1, floor(sparse_step · d)).
        far_edge : bool, default True
            Include the far window edge d = n_px.
        sparse : bool, default True
            False keeps only the full columns (the plain few-column stencil, for studies).
        growth : float, default √2
            Ratio between successive sparse column distances.

        Returns
        -------
        StencilSpec
            The stencil.

        Raises
        ------
        ValueError
            ``n_px`` < 2.
        """
        if n_px < 2:
            raise ValueError("n_px must be at least 2")
        n_full = max(1, min(int(n_full), n_px))
        dists = list(range(1, n_full + 1))
        d = 2 * n_full
        while sparse and d < n_px:
            dists.append(d)
            d = max(d + 1, int(round(d * growth)))
        if sparse and far_edge and dists[-1] < n_px:
            dists.append(n_px)
        rows = []
        for d in dists:
            if d <= n_full:
                r = np.arange(n_px)
            else:
                step = max(1, int(math.floor(sparse_step * d)))
                r = np.unique(np.append(np.arange(0, n_px, step), n_px - 1))
            rows.append(tuple(int(v) for v in r))
        return cls(n_px=n_px, distances=tuple(dists), rows=tuple(rows))

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """Return the column distance and row index of every stencil point.

        Returns
        -------
        D : ndarray of int64, shape (m,)
            Column distance of each point, pixels.
        R : ndarray of int64, shape (m,)
            Row index of each point.
        """
        D = np.concatenate([np.full(len(r), d, dtype=np.int64) for d, r in zip(self.distances, self.rows)])
        R = np.concatenate([np.asarray(r, dtype=np.int64) for r in self.rows])
        return D, R

    @property
    def size(self) -> int:
        """Number m of stencil points."""
        return sum(len(r) for r in self.rows)


def _psd_sqrt(C: np.ndarray) -> np.ndarray:
    """Return a matrix S with S Sᵀ = C for a symmetric, possibly near-singular PSD matrix C (float64).

    Cholesky when C is numerically positive definite; otherwise (round-off of a near-singular
    conditional covariance) a symmetric eigendecomposition with negative eigenvalues clipped to 0.
    """
    import scipy.linalg  # here, not at the top: validating a manifest needs none of scipy

    C = 0.5 * (C + C.T)
    try:
        return scipy.linalg.cholesky(C, lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        w, V = scipy.linalg.eigh(C, check_finite=False)
        return V * np.sqrt(np.clip(w, 0.0, None))


def _lag_cov(T: np.ndarray, D1, R1, D2, R2) -> np.ndarray:
    """Return the covariance matrix between point sets (D1, R1) and (D2, R2).

    Integer pixel coordinates (column distance, row); looked up in the lag table T[|Δd|, |Δr|];
    built per column block so the temporaries stay O(block²).
    """
    out = np.empty((len(D1), len(D2)))
    b1 = np.flatnonzero(np.diff(D1, prepend=D1[0] - 1)).tolist() + [len(D1)]
    b2 = np.flatnonzero(np.diff(D2, prepend=D2[0] - 1)).tolist() + [len(D2)]
    for i0, i1 in zip(b1[:-1], b1[1:]):
        for j0, j1 in zip(b2[:-1], b2[1:]):
            row = T[abs(int(D1[i0]) - int(D2[j0]))]
            out[i0:i1, j0:j1] = row[np.abs(R1[i0:i1, None] - R2[None, j0:j1])]
    return out


@functools.lru_cache(maxsize=16)
def _ar_model(n_px: int, pixel_scale_m: float, L0_m: float, spec: StencilSpec):
    """Return the precomputed AR matrices for r0 = 1 m (phase in rad): see module docstring.

    Returns (steady, init, first_sqrt, n_full):
      steady = (A (n×m), B (n×n)) for the full stencil;
      init = {k_points: (A_k, B_k)} for the stencil truncated to its first k_points points
      (used while the initial window is built, when the far columns do not exist yet);
      first_sqrt = S ((n·n_full)×(n·n_full)) with S Sᵀ = exact covariance of the first n_full
      columns, flattened column by column (column 0 rows 0…n−1, then column 1, …);
      n_full = number of leading full stencil columns (distances 1 … n_full).

    Cost: one Cholesky of C_zz (m³/3) serves every truncated stencil, because the stencil
    truncated to d ≤ k is a prefix of the point list and the Cholesky factor of a leading
    block is the leading block of the factor: with L Lᵀ = C_zz and Y = L⁻¹ C_zx,
    A_k = (L_k⁻ᵀ Y_k)ᵀ and C_xx − A_k C_zx,k = C_xx − Y_kᵀ Y_k. Nothing is O(n⁴).
    """
    n = n_px
    import scipy.linalg

    D, R = spec.points()
    max_dx = max(spec.distances)
    # Covariance lookup table on the integer lag grid: T[|Δx|, |Δy|] in rad² (r0 = 1 m).
    lx = np.arange(max_dx + 1, dtype=float)
    ly = np.arange(n, dtype=float)
    T = von_karman_covariance(pixel_scale_m * np.hypot(lx[:, None], ly[None, :]), 1.0, L0_m)

    Xd = np.zeros(n, dtype=np.int64)
    Xr = np.arange(n, dtype=np.int64)
    Czz = _lag_cov(T, D, R, D, R)
    Czx = _lag_cov(T, D, R, Xd, Xr)
    Cxx = _lag_cov(T, Xd, Xr, Xd, Xr)
    m = len(D)
    jitter = 0.0
    while True:
        try:
            L = scipy.linalg.cholesky(Czz + jitter * np.eye(m), lower=True, check_finite=False)
            break
        except np.linalg.LinAlgError:  # numerically singular stencil: regularise minimally
            jitter = max(10 * jitter, 1e-13 * float(np.trace(Czz)) / m)
    Y = scipy.linalg.solve_triangular(L, Czx, lower=True, check_finite=False)

    def ar(k):
        Yk = Y[:k]
        A = scipy.linalg.solve_triangular(L[:k, :k], Yk, lower=True, trans="T", check_finite=False).T
        Bsq = _psd_sqrt(Cxx - Yk.T @ Yk)
        A.setflags(write=False)
        Bsq.setflags(write=False)
        return np.ascontiguousarray(A), Bsq

    steady = ar(m)
    n_full = 0  # leading full columns at distances 1, 2, …
    for d, r in zip(spec.distances, spec.rows):
        if len(r) == n and d == n_full + 1:
            n_full += 1
        else:
            break
    init = {}
    for k_col in range(n_full, n):  # building column k_col: existing distances 1 … k_col
        k_pts = int(np.count_nonzero(D <= k_col))
        if k_pts not in init:
            init[k_pts] = steady if k_pts == m else ar(k_pts)
    Fd = np.repeat(np.arange(n_full, dtype=np.int64), n)
    Fr = np.tile(np.arange(n, dtype=np.int64), n_full)
    first_sqrt = _psd_sqrt(_lag_cov(T, Fd, Fr, Fd, Fr))
    first_sqrt.setflags(write=False)
    return steady, init, first_sqrt, n_full


class StencilPhaseScreen:
    """One turbulent layer by the dense 2-D stencil: a square window of OPD (metres, float32).

    The same constructor arguments, window, offsets and frozen-flow semantics as
    :class:`services.atmos.screens.InfinitePhaseScreen` (see there), without
    ``wind_direction_deg``; its options are the stencil's.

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
    **stencil_options
        ``n_full`` (int, default 2): nearest columns used in full; ``sparse_step`` (float, default
        0.5): row step of a sparse stencil column at distance d is floor(sparse_step·d);
        ``far_edge`` (bool, default True): include the far window edge d = n_px; ``sparse`` (bool,
        default True): False keeps only the ``n_full`` nearest columns; ``growth`` (float, default
        √2): ratio between successive sparse column distances. See :class:`StencilSpec`.

    Raises
    ------
    ValueError
        ``L0_m`` is not finite and positive.
    TypeError
        An unknown stencil option.
    """

    def __init__(
        self,
        n_px: int,
        pixel_scale_m: float,
        r0_m: float,
        L0_m: float,
        rng: np.random.Generator,
        r0_wavelength_m: float = 500e-9,
        **stencil_options,
    ):
        if not np.isfinite(L0_m) or L0_m <= 0:
            raise ValueError("L0_m must be finite and positive")
        unknown = set(stencil_options) - {"n_full", "sparse_step", "far_edge", "sparse", "growth"}
        if unknown:
            raise TypeError(f"unknown stencil options: {sorted(unknown)}")
        self.n_px = n = int(n_px)
        self.pixel_scale_m = float(pixel_scale_m)
        self.r0_m = float(r0_m)
        self.L0_m = float(L0_m)
        self.r0_wavelength_m = float(r0_wavelength_m)
        self._rng = rng
        self.stencil = StencilSpec.build(n, **stencil_options)
        (A, B), init, first_sqrt, n_full = _ar_model(n, self.pixel_scale_m, self.L0_m, self.stencil)
        # OPD (m) per unit-r0 phase (rad): r0^(-5/6) · λ / 2π
        self._noise_scale = self.r0_m ** (-5 / 6) * self.r0_wavelength_m / (2 * np.pi)
        self._A = A
        self._B = B * self._noise_scale  # float64, (n, n)

        # Buffer with margins: window = buf[r0:r0+n, c0:c0+n]; new lines are written into the
        # margins and the window is re-centred (one O(n²) copy) only when a margin is used up.
        self._margin = M = max(8, n // 8)
        self._wb = Wb = n + 2 * M
        self._buf = np.zeros((Wb, Wb), dtype=np.float32)
        self._flat = self._buf.reshape(-1)
        self._r = M
        self._c = M
        self._off = np.zeros(2, dtype=np.float64)  # [ox, oy] in [0, 1)
        #: Counts the advances that changed the window's pixels and the restores (as the Fourier-AR screen's).
        self.window_moves = 0

        D, R = self.stencil.points()
        self._base = {  # flat index of stencil points relative to the new line's anchor
            "left": R * Wb + D,  # new column at c0-1, stencil at columns c0-1+d
            "right": R * Wb - D,  # new column at c0+n, stencil at c0+n-d
            "top": D * Wb + R,  # new row at r0-1, stencil at rows r0-1+d
            "bottom": -D * Wb + R,  # new row at r0+n, stencil at r0+n-d
        }

        # Initial window: first n_full columns exact, the rest with the (truncated) AR step.
        first = (first_sqrt @ rng.standard_normal(first_sqrt.shape[1])) * self._noise_scale
        M0 = self._c
        self._buf[self._r : self._r + n, M0 : M0 + n_full] = first.reshape(n_full, n).T
        for k in range(n_full, n):
            k_pts = int(np.count_nonzero(D <= k))
            Ak, Bk = init[k_pts]
            anchor = self._r * Wb + (M0 + k)
            z = self._flat[anchor + self._base["right"][:k_pts]].astype(np.float64)
            x = Ak @ z + (Bk @ rng.standard_normal(n)) * self._noise_scale
            self._buf[self._r : self._r + n, M0 + k] = x

    # ------------------------------------------------------------------ public API
    @property
    def window(self) -> np.ndarray:
        """Window, float32 (n_px, n_px) OPD in metres, row = y, column = x; read-only view.

        Valid until the next :meth:`advance`.
        """
        w = self._buf[self._r : self._r + self.n_px, self._c : self._c + self.n_px]
        w = w.view()
        w.flags.writeable = False
        return w

    def copy_window(self, out: np.ndarray) -> np.ndarray:
        """Write the window into ``out``.

        Parameters
        ----------
        out : ndarray of float32, shape (n_px, n_px)
            Destination, OPD in metres (row = y, column = x).

        Returns
        -------
        ndarray of float32, shape (n_px, n_px)
            ``out``.
        """
        out[...] = self.window
        return out

    @property
    def offset_px(self) -> np.ndarray:
        """(2,) float64 [ox, oy], each in [0, 1): sub-pixel offset, read window at index + offset."""
        return self._off.copy()

    def advance(self, shift_m) -> None:
        """Move the turbulence by ``shift_m`` = (dx, dy) metres (frozen flow, any direction/size).

        φ_new(x) = φ_old(x − d). The offset decreases by d / pixel_scale (mod 1); each pixel
        boundary crossed adds one AR column (x) or row (y) on the upwind side.

        Parameters
        ----------
        shift_m : array_like of float, shape (2,)
            Shift (dx, dy) of the turbulence in metres.
        """
        dx, dy = (float(v) for v in np.asarray(shift_m, dtype=float).reshape(2))
        steps = []
        for axis, d in ((0, dx), (1, dy)):
            self._off[axis], k = move_offset(self._off[axis], d / self.pixel_scale_m)
            steps.append(k)
        kx, ky = steps
        if kx or ky:
            self.window_moves += 1
        # Interleave column and row additions so that oblique multi-pixel moves stay balanced.
        while kx or ky:
            if kx:
                if kx < 0:
                    self._add("left")
                    kx += 1
                else:
                    self._add("right")
                    kx -= 1
            if ky:
                if ky < 0:
                    self._add("top")
                    ky += 1
                else:
                    self._add("bottom")
                    ky -= 1

    # ------------------------------------------------------------------ internals
    def _recentre(self) -> None:
        n, M = self.n_px, self._margin
        w = self._buf[self._r : self._r + n, self._c : self._c + n].copy()
        self._buf[M : M + n, M : M + n] = w
        self._r = self._c = M

    def _add(self, side: str) -> None:
        n, Wb = self.n_px, self._wb
        if (
            (side == "left" and self._c == 0)
            or (side == "right" and self._c + n == Wb)
            or (side == "top" and self._r == 0)
            or (side == "bottom" and self._r + n == Wb)
        ):
            self._recentre()
        r, c = self._r, self._c
        if side == "left":
            anchor = r * Wb + (c - 1)
        elif side == "right":
            anchor = r * Wb + (c + n)
        elif side == "top":
            anchor = (r - 1) * Wb + c
        else:
            anchor = (r + n) * Wb + c
        z = self._flat[anchor + self._base[side]].astype(np.float64)
        x = self._A @ z + self._B @ self._rng.standard_normal(n)
        if side == "left":
            self._buf[r : r + n, c - 1] = x
            self._c = c - 1
        elif side == "right":
            self._buf[r : r + n, c + n] = x
            self._c = c + 1
        elif side == "top":
            self._buf[r - 1, c : c + n] = x
            self._r = r - 1
        else:
            self._buf[r + n, c : c + n] = x
            self._r = r + 1

    # ------------------------------------------------------------------ checkpoint
    def state(self) -> dict:
        """Return what changes as the screen moves, for a checkpoint.

        Returns
        -------
        dict
            ``buf``: the buffer, float32 (W, W) OPD in metres, the screen's own; ``r``, ``c``: the
            window position (int); ``off``: the sub-pixel offsets, float64 (2,) pixels; ``rng``:
            the generator's state.
        """
        return {
            "buf": self._buf,
            "r": int(self._r),
            "c": int(self._c),
            "off": self._off,
            "rng": self._rng.bit_generator.state,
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
            The saved buffer's shape is not this screen's.
        """
        if state["buf"].shape != self._buf.shape:
            raise ValueError(f"screen state buffer {state['buf'].shape}, this screen {self._buf.shape}")
        self._buf[...] = state["buf"]  # in place: _flat is a view of it
        self._r, self._c = int(state["r"]), int(state["c"])
        self._off[...] = state["off"]
        self._rng.bit_generator.state = state["rng"]
        self.window_moves += 1
