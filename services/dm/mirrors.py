"""Deformable-mirror physics: zonal (Gaussian influence functions), modal (Zernike) and tip-tilt.

Pure numpy/scipy: no I/O, no bus. Each mirror exposes ``n_commands``, ``surface(cmd, out=None)``,
``stroke_m`` (or ``stroke_rad``) with clipping and saturation counters, and a least-squares fit.

Common conventions
------------------
* Grid: a square (M, M) window, row = y, column = x, pixel scale ``pixel_scale_m`` (m/pixel),
  the same geometry as the layer windows of :mod:`aosim.optics.propagation`: the telescope axis
  crosses the window at its centre c = (M − 1)/2, so pixel (i, k) sits at
  x = (k − c)·pixel_scale_m, y = (i − c)·pixel_scale_m (metres). A pupil made by
  :func:`aosim.optics.pupil.make_pupil` (n = M, pixel scale D/n) is centred on the same point.
* ``surface`` returns the mirror's optical path difference, float32 (M, M), **metres of OPD**
  (any factor 2 of the reflection is already in the commands). The module applies no sign:
  ``fit``/``project`` return commands whose surface approximates the given OPD, so the usual
  corrected wavefront is ``opd_turbulence − surface(fit(opd_turbulence))``.
* Stroke: commands are clipped to ±stroke before use (the caller's array is not modified);
  ``n_saturated`` counts the commands clipped by the last ``surface`` call, ``saturated`` is the
  (n_commands,) bool mask of those, and ``total_saturations`` accumulates ``n_saturated`` over
  calls (``reset_saturations()`` zeroes it). Default stroke: unlimited (inf).
* Objects hold preallocated work arrays: one mirror object is not safe for concurrent calls from
  several threads.
"""

from __future__ import annotations

import math

from typing import TYPE_CHECKING

import numpy as np

from aosim.optics.zernike import zernike_polynomial

if TYPE_CHECKING:
    import scipy.sparse  # imported where used: validating a manifest needs none of scipy

__all__ = ["ZonalDM", "ModalDM", "TipTiltMirror"]


def _window_coords(grid_px: int, pixel_scale_m: float) -> np.ndarray:
    """(M,) float64 pixel-centre coordinates (m) relative to the window centre (M−1)/2."""
    return (np.arange(grid_px, dtype=np.float64) - (grid_px - 1) / 2.0) * pixel_scale_m


class _Stroke:
    """Clipping to ±limit and saturation bookkeeping shared by the mirrors."""

    def _init_stroke(self, n: int, limit: float) -> None:
        limit = float(limit)
        if not limit > 0:
            raise ValueError(f"stroke must be > 0 (inf for unlimited), got {limit}")
        self._limit = limit
        self._cmd = np.zeros(n, dtype=np.float32)
        self.saturated = np.zeros(n, dtype=bool)
        self.n_saturated = 0
        self.total_saturations = 0

    def reset_saturations(self) -> None:
        """Zero ``total_saturations`` (and the last-call counters)."""
        self.total_saturations = 0
        self.n_saturated = 0
        self.saturated[:] = False

    def clip(self, cmd) -> np.ndarray:
        """Clip commands to ±stroke; update ``saturated``, ``n_saturated`` and ``total_saturations``.

        Parameters
        ----------
        cmd : array_like of float, n_commands values
            Commands (metres; radians for the tip-tilt mirror); any shape with n_commands elements.

        Returns
        -------
        ndarray of float32, shape (n_commands,)
            The clipped commands (an internal buffer, valid until the next call).

        Raises
        ------
        ValueError
            If ``cmd`` has the wrong number of elements or a non-finite value.
        """
        c = np.asarray(cmd)
        if c.shape != self._cmd.shape:
            c = c.reshape(-1)
            if c.shape != self._cmd.shape:
                raise ValueError(f"expected {self._cmd.shape[0]} commands, got {np.asarray(cmd).size}")
        if not np.all(np.isfinite(c)):
            raise ValueError("commands must be finite")
        if math.isinf(self._limit):
            self._cmd[...] = c
            if self.n_saturated:
                self.saturated[:] = False
            self.n_saturated = 0
            return self._cmd
        np.greater(np.abs(c), self._limit, out=self.saturated)
        self.n_saturated = int(np.count_nonzero(self.saturated))
        self.total_saturations += self.n_saturated
        np.clip(c, -self._limit, self._limit, out=self._cmd, casting="unsafe")
        return self._cmd

    def _check_out(self, out, m: int) -> np.ndarray:
        if out is None:
            return np.empty((m, m), dtype=np.float32)
        if out.shape != (m, m) or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"out must be C-contiguous float32 ({m}, {m}), got {out.dtype} {out.shape}")
        return out


# ============================================================================ zonal
def _fried_corners(cells: np.ndarray) -> np.ndarray:
    """(N, N) bool: actuators at a corner of at least one True cell of the (N−1, N−1) grid."""
    k = cells.shape[0]
    act = np.zeros((k + 1, k + 1), dtype=bool)
    for da in (0, 1):
        for db in (0, 1):
            act[da : da + k, db : db + k] |= cells
    return act


def _overlapping_cells(pos: np.ndarray, diameter_m: float, obstruction: float) -> np.ndarray:
    """Return the (N−1, N−1) bool mask of cells whose open square overlaps the clear annulus.

    Cell (a, b) is [pos_b, pos_b+1] × [pos_a, pos_a+1] (m); the annulus is ε·D/2 < r < D/2
    (closest point inside the outer circle, farthest point outside the obstruction).
    """
    lo, hi = pos[:-1], pos[1:]
    near = np.where((lo < 0) & (hi > 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))  # (N−1,)
    far = np.maximum(np.abs(lo), np.abs(hi))
    rmin = np.hypot(near[:, None], near[None, :])
    rmax = np.hypot(far[:, None], far[None, :])
    cells = rmin < diameter_m / 2.0
    if obstruction > 0:
        cells &= rmax > obstruction * diameter_m / 2.0
    return cells


class ZonalDM(_Stroke):
    """Zonal deformable mirror with Gaussian influence functions in Fried geometry.

    Parameters
    ----------
    n_actuators : int
        Actuators N across (N = n_sub + 1 for an n_sub × n_sub Shack-Hartmann).
    pitch_m : float
        Actuator pitch d in metres.
    coupling : float, default 0.15
        Influence of an actuator at its 4 nearest neighbours, 0 < coupling < 1.
    grid_px : int
        Window size M in pixels.
    pixel_scale_m : float
        Window pixel scale in metres per pixel.
    active : array_like of bool, shape (N, N), optional
        Active actuators (see Notes).
    valid_subapertures : array_like of bool, shape (N − 1, N − 1), optional
        Valid sub-apertures whose corners are the active actuators (see Notes).
    pupil_diameter_m : float, optional
        Pupil diameter D in metres, for the active actuators (see Notes).
    obstruction : float, default 0.0
        Central obstruction ε as a fraction of D.
    stroke_m : float, default inf
        ±limit on each command, metres.
    influence : {"gaussian"}, default "gaussian"
        Influence function (the only one implemented).
    truncation : float, default 1e-10
        1-D influence factors below this are set to 0.
    method : {"auto", "dense", "banded"}, default "auto"
        How ``surface`` evaluates S (see Notes).

    Attributes
    ----------
    active : ndarray of bool, shape (N, N)
        The active actuators (read-only).
    n_commands : int
        Number of active actuators.
    actuator_indices : ndarray of int, shape (n_commands, 2)
        (row a, column b) of each command's actuator.
    actuator_positions_m : ndarray of float64, shape (n_commands, 2)
        Actuator (x, y) in metres relative to the axis.
    actuator_pixels : ndarray of float64, shape (n_commands, 2)
        Actuator (column, row) in window pixel coordinates.

    Raises
    ------
    ValueError
        If N < 1, ``pitch_m`` or ``pixel_scale_m`` ≤ 0, ``coupling`` is outside (0, 1),
        ``influence`` or ``method`` is unknown, or a mask has the wrong shape.

    Notes
    -----
    Geometry: ``n_actuators`` N across (N = n_sub + 1 for an n_sub × n_sub Shack-Hartmann, actuators at
    the sub-aperture corners), pitch d = ``pitch_m``. Actuator (a, b) (a = row ↔ y, b = column ↔ x,
    0 … N−1) sits at x_b = (b − (N−1)/2)·d, y_a = (a − (N−1)/2)·d metres from the axis, i.e. at
    window pixel coordinate (column, row) = (c + x_b/px, c + y_a/px), c = (M−1)/2.

    Influence function (``influence="gaussian"``, the only one implemented):
    IF(x, y) = exp(ln(coupling)·((x − x_b)² + (y − y_a)²)/d²): 1 at its own actuator,
    ``coupling`` at the 4 nearest neighbours (distance d), coupling² at the diagonal ones,
    1/e half-width d/√(−ln coupling) (0.72 d for coupling 0.15). It is separable,
    IF = g(x − x_b)·g(y − y_a) with g(u) = exp(ln(coupling)·u²/d²), so for the command grid
    C (N × N, zero at inactive actuators) the surface is

        S = B_y · C · B_xᵀ,   B_y[i, a] = g(y_i − y_a),  B_x[k, b] = g(x_k − x_b)   (M × N each).

    1-D factors below ``truncation`` (default 1e-10, i.e. beyond 3.5 d for coupling 0.15) are set
    to 0; the relative change of the surface is < 1e-10, far below float32 resolution.
    ``method="dense"`` evaluates S with two BLAS products (cost ≈ 2 M² N flops);
    ``method="banded"`` first forms T = C · B_xᵀ (N × M, dense) and then each block of output
    rows from the few actuator rows whose factor is non-zero there (cost ≈ 2 M² w, w ≈ 9 rows);
    ``"auto"`` picks banded for N > 48. No sparse M² × N influence matrix is needed for
    ``surface``; :meth:`influence_matrix` builds one (CSR) for fitting small systems.

    Active actuators: ``active`` (N, N) bool, if given; else, with ``valid_subapertures`` ((N−1, N−1) bool), the
    corners of every valid sub-aperture; else, with ``pupil_diameter_m`` D, the corners of every
    actuator cell (d × d square between 4 actuators, i.e. a Fried sub-aperture) that overlaps the
    clear annulus ε·D/2 < r < D/2 at all (``obstruction`` ε); else all N².
    (The tighter rule "r ≤ D/2 + d/2" drops edge actuators that the least-squares fit of the
    pupil rim needs: with 17 × 17, coupling 0.15 it raises the Kolmogorov fitting error from
    a_F ≈ 0.25 to 0.42.)
    Commands are the strokes of the active actuators in row-major (a, b) order: metres of OPD,
    float (n_commands,); the surface at an actuator is its command plus the neighbours'
    crosstalk (e.g. + coupling · Σ 4-neighbours + coupling² · Σ diagonals).
    """

    def __init__(
        self,
        n_actuators: int,
        pitch_m: float,
        coupling: float = 0.15,
        *,
        grid_px: int,
        pixel_scale_m: float,
        active=None,
        valid_subapertures=None,
        pupil_diameter_m: float | None = None,
        obstruction: float = 0.0,
        stroke_m: float = math.inf,
        influence: str = "gaussian",
        truncation: float = 1e-10,
        method: str = "auto",
    ):
        n = self.n_actuators = int(n_actuators)
        if n < 1:
            raise ValueError("n_actuators must be ≥ 1")
        if not pitch_m > 0 or not pixel_scale_m > 0:
            raise ValueError("pitch_m and pixel_scale_m must be > 0")
        if not 0.0 < coupling < 1.0:
            raise ValueError(f"coupling must be in (0, 1), got {coupling}")
        if influence != "gaussian":
            raise ValueError(f"unknown influence {influence!r} (only 'gaussian')")
        if method not in ("auto", "dense", "banded"):
            raise ValueError(f"method must be 'auto', 'dense' or 'banded', got {method!r}")
        self.pitch_m = float(pitch_m)
        self.coupling = float(coupling)
        self.grid_px = m = int(grid_px)
        self.pixel_scale_m = float(pixel_scale_m)
        self.influence = influence
        self.truncation = float(truncation)
        self.method = ("banded" if n > 48 else "dense") if method == "auto" else method

        pos = (np.arange(n, dtype=np.float64) - (n - 1) / 2.0) * self.pitch_m  # actuator x_b = y_a
        if active is not None:
            act = np.asarray(active, dtype=bool)
            if act.shape != (n, n):
                raise ValueError(f"active must be ({n}, {n}), got {act.shape}")
        elif valid_subapertures is not None:
            v = np.asarray(valid_subapertures, dtype=bool)
            if v.shape != (n - 1, n - 1):
                raise ValueError(f"valid_subapertures must be ({n - 1}, {n - 1}), got {v.shape}")
            act = _fried_corners(v)
        elif pupil_diameter_m is not None:
            act = _fried_corners(_overlapping_cells(pos, pupil_diameter_m, obstruction))
        else:
            act = np.ones((n, n), dtype=bool)
        self.active = act.copy()
        self.active.flags.writeable = False
        self._flat_active = np.flatnonzero(act.ravel())
        self.n_commands = int(self._flat_active.size)
        rows, cols = np.divmod(self._flat_active, n)
        #: (n_commands, 2) int: (row a, column b) of each command's actuator.
        self.actuator_indices = np.stack([rows, cols], axis=1)
        #: (n_commands, 2) float64: actuator (x, y) in metres relative to the axis.
        self.actuator_positions_m = np.stack([pos[cols], pos[rows]], axis=1)
        #: (n_commands, 2) float64: actuator (column, row) in window pixel coordinates.
        self.actuator_pixels = self.actuator_positions_m / self.pixel_scale_m + (m - 1) / 2.0

        self._k = math.log(self.coupling) / self.pitch_m**2
        u = _window_coords(m, self.pixel_scale_m)
        g = np.exp(self._k * (u[:, None] - pos[None, :]) ** 2)  # (M, N), same along x and y
        g[g < self.truncation] = 0.0
        self._B = np.ascontiguousarray(g, dtype=np.float32)  # B_y = B_x (square geometry)
        self._BT = np.ascontiguousarray(self._B.T)  # (N, M)
        self._C = np.zeros((n, n), dtype=np.float32)  # command grid
        self._T = np.empty((n, m), dtype=np.float32)  # C · B_xᵀ
        self._blocks = self._row_blocks() if self.method == "banded" else None
        self._init_stroke(self.n_commands, stroke_m)
        self._fit_cache: tuple[tuple[bytes, float], np.ndarray] | None = None  # ((pupil, rcond), R)

    @property
    def stroke_m(self) -> float:
        """± stroke limit (m of OPD) on each command."""
        return self._limit

    @property
    def flat_gain(self) -> float:
        """OPD at an interior actuator per unit of a uniform command (m per m of command).

        The separable Gaussian gives the actuator at lattice offset (i, j) pitches the weight
        coupling^(i²)·coupling^(j²), so a flat command c makes c·(Σ_i coupling^(i²))² there; the sum
        stops at |i| = 4 (the next term, coupling^25, is < 1e-20 for coupling 0.15). A reconstructor
        that estimates the phase at the actuators divides by it to keep the loop gain it was asked for.
        """
        return sum(self.coupling ** (i * i) for i in range(-4, 5)) ** 2

    def _row_blocks(self):
        """[(r0, r1, a0, a1)]: output rows r0:r1 need actuator rows a0:a1 only."""
        m, n = self.grid_px, self.n_actuators
        step = max(4, int(round(self.pitch_m / self.pixel_scale_m)))
        nz = self._B != 0
        has = nz.any(axis=1)
        first = np.where(has, nz.argmax(axis=1), n)
        last = np.where(has, n - nz[:, ::-1].argmax(axis=1), 0)
        blocks = []
        for r0 in range(0, m, step):
            r1 = min(m, r0 + step)
            a0, a1 = int(first[r0:r1].min()), int(last[r0:r1].max())
            blocks.append((r0, r1, a0, a1))
        return blocks

    # ------------------------------------------------------------------ commands
    def command_grid(self, cmd) -> np.ndarray:
        """Scatter a command vector onto the actuator grid (row a ↔ y, column b ↔ x).

        Parameters
        ----------
        cmd : array_like of float, shape (n_commands,)
            Commands in metres.

        Returns
        -------
        ndarray of float32, shape (N, N)
            The actuator grid, 0 at inactive actuators.
        """
        grid = np.zeros((self.n_actuators, self.n_actuators), dtype=np.float32)
        grid.reshape(-1)[self._flat_active] = np.asarray(cmd, dtype=np.float32).reshape(-1)
        return grid

    def commands_from_grid(self, grid) -> np.ndarray:
        """Read the commands from an actuator grid (inactive actuators ignored).

        Parameters
        ----------
        grid : array_like of float, shape (N, N)
            Actuator grid in metres.

        Returns
        -------
        ndarray of float32, shape (n_commands,)
            The commands (a copy).
        """
        return np.asarray(grid, dtype=np.float32).reshape(-1)[self._flat_active].copy()

    # ------------------------------------------------------------------ surface
    def surface(self, cmd, out: np.ndarray | None = None) -> np.ndarray:
        """Compute the mirror OPD Σ_i c_i IF_i.

        Parameters
        ----------
        cmd : array_like of float, shape (n_commands,)
            Commands in metres (clipped to ±stroke_m first).
        out : ndarray of float32, shape (M, M), optional
            C-contiguous; with it nothing of size M² is allocated.

        Returns
        -------
        ndarray of float32, shape (M, M)
            The surface, metres of OPD; ``out`` if given.
        """
        out = self._check_out(out, self.grid_px)
        c = self.clip(cmd)
        self._C.reshape(-1)[self._flat_active] = c
        np.matmul(self._C, self._BT, out=self._T)  # T = C · B_xᵀ  (N × M)
        if self._blocks is None:
            np.matmul(self._B, self._T, out=out)  # S = B_y · T
        else:
            B, T = self._B, self._T
            for r0, r1, a0, a1 in self._blocks:
                if a1 > a0:
                    np.matmul(B[r0:r1, a0:a1], T[a0:a1], out=out[r0:r1])
                else:
                    out[r0:r1] = 0.0
        return out

    def influence_function(self, i: int) -> np.ndarray:
        """Evaluate the influence function of one command on the window, in closed form.

        No truncation.

        Parameters
        ----------
        i : int
            Command index, in [0, n_commands).

        Returns
        -------
        ndarray of float64, shape (M, M)
            IF_i, dimensionless (1 at the actuator).
        """
        x0, y0 = self.actuator_positions_m[int(i)]
        u = _window_coords(self.grid_px, self.pixel_scale_m)
        return np.exp(self._k * ((u[None, :] - x0) ** 2 + (u[:, None] - y0) ** 2))

    def surface_explicit(self, cmd) -> np.ndarray:
        """Compute the reference surface Σ_i c_i IF_i with each IF evaluated in full 2-D.

        float64 sums, no truncation, no stroke clipping. Slow (n_commands·M²): tests only.

        Parameters
        ----------
        cmd : array_like of float, shape (n_commands,)
            Commands in metres.

        Returns
        -------
        ndarray of float32, shape (M, M)
            The surface, metres of OPD.
        """
        cmd = np.asarray(cmd, dtype=np.float64).reshape(-1)
        acc = np.zeros((self.grid_px, self.grid_px))
        for i in np.flatnonzero(cmd):
            acc += cmd[i] * self.influence_function(int(i))
        return acc.astype(np.float32)

    def influence_matrix(self, dtype=np.float32) -> scipy.sparse.csr_matrix:
        """Build the sparse influence matrix H, truncated like :meth:`surface`.

        H @ cmd = surface(cmd) (flattened, stroke ignored). Memory ≈ 8·n_commands·(support)² bytes
        (support ≈ 7 d / px pixels for coupling 0.15): fine for ≲ 100 × 100 actuators on ≲ 500 px,
        not for 257² on 4200².

        Parameters
        ----------
        dtype : numpy dtype, default numpy.float32
            dtype of the entries.

        Returns
        -------
        scipy.sparse.csr_matrix, shape (M * M, n_commands)
            Column i is IF_i flattened row-major (pixel index i_row·M + i_col), dimensionless.
        """
        import scipy.sparse

        m = self.grid_px
        rows_l, cols_l, vals_l = [], [], []
        for i, (a, b) in enumerate(self.actuator_indices):
            sy = np.flatnonzero(self._B[:, a])
            sx = np.flatnonzero(self._B[:, b])
            block = np.outer(self._B[sy, a].astype(np.float64), self._B[sx, b])
            rows_l.append((sy[:, None] * m + sx[None, :]).ravel())
            cols_l.append(np.full(block.size, i, dtype=np.int64))
            vals_l.append(block.ravel())
        H = scipy.sparse.csc_matrix(
            (np.concatenate(vals_l).astype(dtype), (np.concatenate(rows_l), np.concatenate(cols_l))),
            shape=(m * m, self.n_commands),
        )
        return H.tocsr()

    # ------------------------------------------------------------------ fitting
    def fitting_matrix(self, pupil, rcond: float = 1e-6) -> np.ndarray:
        """Build the least-squares fitting operator R: c = R @ opd minimises Σ_pupil (opd − surface(c))².

        Pseudo-inverse of the pupil-restricted influence matrix via the eigendecomposition of HᵀH,
        eigenvalues below rcond·max discarded (rcond on HᵀH, i.e. √rcond on the singular values:
        actuators that barely see the pupil get no command rather than a huge one). Cached for the
        last (pupil, rcond).

        Parameters
        ----------
        pupil : array_like, shape (M, M)
            The fit uses the pixels where ``pupil`` > 0.
        rcond : float, default 1e-6
            Relative eigenvalue cut-off on HᵀH.

        Returns
        -------
        ndarray of float64, shape (n_commands, n_pupil_pixels)
            R, metres of command per metre of OPD, for an OPD sampled on the pupil pixels
            (row-major order).

        Raises
        ------
        ValueError
            If ``pupil`` is not (M, M).
        """
        mask = np.asarray(pupil) > 0
        if mask.shape != (self.grid_px, self.grid_px):
            raise ValueError(f"pupil must be ({self.grid_px}, {self.grid_px}), got {mask.shape}")
        key = (mask.tobytes(), float(rcond))
        if self._fit_cache is not None and self._fit_cache[0] == key:
            return self._fit_cache[1]
        H = self.influence_matrix(np.float64)[np.flatnonzero(mask.ravel())]
        G = (H.T @ H).toarray()
        w, V = np.linalg.eigh(G)
        keep = w > rcond * w.max()
        Ginv = (V[:, keep] / w[keep]) @ V[:, keep].T
        R = np.asarray((H @ Ginv).T)  # (HᵀH)⁺ Hᵀ
        self._fit_cache = (key, R)
        return R

    def fit(self, opd_m, pupil, rcond: float = 1e-6) -> np.ndarray:
        """Fit the commands whose surface best matches an OPD over a pupil (least squares).

        Pure LS: the OPD's piston is fitted too (a Gaussian-IF mirror makes piston only
        approximately: subtract the pupil mean first when the OPD carries a large piston).

        Parameters
        ----------
        opd_m : array_like of float, shape (M, M)
            The OPD to fit, metres.
        pupil : array_like, shape (M, M)
            The fit uses the pixels where ``pupil`` > 0.
        rcond : float, default 1e-6
            Relative eigenvalue cut-off, as in :meth:`fitting_matrix`.

        Returns
        -------
        ndarray of float64, shape (n_commands,)
            Commands in metres, not clipped to the stroke.
        """
        mask = np.asarray(pupil) > 0
        R = self.fitting_matrix(mask, rcond)
        return R @ np.asarray(opd_m, dtype=np.float64)[mask]


# ============================================================================ modal
class ModalDM(_Stroke):
    """Modal mirror: Zernike modes j = first_mode … first_mode + n_modes − 1.

    Noll order and normalisation (:mod:`aosim.optics.zernike`), over a pupil of diameter
    ``diameter_m`` (m) centred in the (M, M) window at pixel ((M−1)/2, (M−1)/2), zero outside
    ρ ≤ 1 (and inside ρ < ``obstruction``).

    Commands: mode coefficients, metres of rms OPD over the (continuous) pupil disc, float
    (n_modes,); surface = Σ a_j Z_j, float32 (M, M) metres. The modes are stored only on the N_p
    pupil pixels (n_modes·N_p float32 values: e.g. 100 modes on a 4200-px pupil would need 5.5 GB).

    Parameters
    ----------
    n_modes : int
        Number of modes (≥ 1).
    grid_px : int
        Window size M in pixels.
    pixel_scale_m : float
        Window pixel scale in metres per pixel.
    diameter_m : float
        Pupil diameter in metres.
    first_mode : int, default 1
        Noll index of the first mode.
    obstruction : float, default 0.0
        Central obstruction as a fraction of the diameter.
    stroke_m : float, default inf
        ±limit on each coefficient, metres rms OPD.

    Attributes
    ----------
    modes : ndarray of int, shape (n_modes,)
        Noll indices of the commands.
    mask : ndarray of bool, shape (M, M)
        Pixels where the modes are defined.

    Raises
    ------
    ValueError
        If ``n_modes`` < 1 or the pupil covers no pixel of the window.
    """

    def __init__(
        self,
        n_modes: int,
        grid_px: int,
        pixel_scale_m: float,
        diameter_m: float,
        first_mode: int = 1,
        *,
        obstruction: float = 0.0,
        stroke_m: float = math.inf,
    ):
        self.n_modes = self.n_commands = int(n_modes)
        if self.n_modes < 1:
            raise ValueError("n_modes must be ≥ 1")
        self.first_mode = int(first_mode)
        self.grid_px = m = int(grid_px)
        self.pixel_scale_m = float(pixel_scale_m)
        self.diameter_m = float(diameter_m)
        self.obstruction = float(obstruction)
        #: (n_modes,) int Noll indices of the commands.
        self.modes = np.arange(self.first_mode, self.first_mode + self.n_modes)
        c = _window_coords(m, self.pixel_scale_m) / (self.diameter_m / 2.0)
        rho = np.hypot(c[None, :], c[:, None])
        inside = rho <= 1.0
        if self.obstruction > 0:
            inside &= rho >= self.obstruction
        #: (M, M) bool: pixels where the modes are defined.
        self.mask = inside
        self._idx = np.flatnonzero(inside.ravel())
        if self._idx.size == 0:
            raise ValueError("the pupil covers no pixel of the window")
        # evaluate on the pupil pixels only (no (n_modes, M, M) temporary)
        iy, ix = np.divmod(self._idx, m)
        self._Z = np.empty((self.n_modes, self._idx.size), dtype=np.float32)  # (n, N_p)
        for k, j in enumerate(self.modes):
            self._Z[k] = zernike_polynomial(int(j), c[ix], c[iy])
        self._vals = np.empty(self._idx.size, dtype=np.float32)
        self._init_stroke(self.n_modes, stroke_m)
        self._proj_cache: tuple[bytes, np.ndarray, np.ndarray] | None = None  # (pupil, pinv, mask)

    @property
    def stroke_m(self) -> float:
        """± limit (m rms OPD) on each mode coefficient."""
        return self._limit

    def basis(self) -> np.ndarray:
        """Return the modes on the window (allocates).

        Returns
        -------
        ndarray of float32, shape (n_modes, M, M)
            The modes, dimensionless, zero outside the pupil.
        """
        out = np.zeros((self.n_modes, self.grid_px * self.grid_px), dtype=np.float32)
        out[:, self._idx] = self._Z
        return out.reshape(self.n_modes, self.grid_px, self.grid_px)

    def surface(self, coeffs, out: np.ndarray | None = None) -> np.ndarray:
        """Compute the mirror OPD Σ_j a_j Z_j.

        Parameters
        ----------
        coeffs : array_like of float, shape (n_modes,)
            Mode coefficients in metres rms OPD (clipped to ±stroke_m).
        out : ndarray of float32, shape (M, M), optional
            C-contiguous; with it nothing of size M² is allocated.

        Returns
        -------
        ndarray of float32, shape (M, M)
            The surface, metres of OPD; ``out`` if given.
        """
        out = self._check_out(out, self.grid_px)
        c = self.clip(coeffs)
        np.dot(c, self._Z, out=self._vals)
        out[...] = 0.0
        out.reshape(-1)[self._idx] = self._vals
        return out

    def project(self, opd_m, pupil=None) -> np.ndarray:
        """Fit the mode coefficients of an OPD over a pupil (least squares).

        The fit minimises Σ_pupil (opd − Σ a_j Z_j)² on the sampled pixels (the sampled modes are
        not exactly orthonormal); pupil pixels outside the modes' disc, where every mode is 0, only
        add to the residual. The pseudo-inverse is cached for the last pupil.

        Parameters
        ----------
        opd_m : array_like of float, shape (M, M)
            The OPD to fit, metres.
        pupil : array_like, shape (M, M), optional
            The fit uses the pixels where ``pupil`` > 0 (default: the modes' own disc).

        Returns
        -------
        ndarray of float64, shape (n_modes,)
            Mode coefficients, metres rms OPD.

        Raises
        ------
        ValueError
            If ``pupil`` is not (M, M).
        """
        mask = self.mask if pupil is None else (np.asarray(pupil) > 0)
        if mask.shape != (self.grid_px, self.grid_px):
            raise ValueError(f"pupil must be ({self.grid_px}, {self.grid_px}), got {mask.shape}")
        key = mask.tobytes()
        if self._proj_cache is None or self._proj_cache[0] != key:
            sel = mask.ravel()[self._idx]  # pupil ∧ disc, on disc pixels
            A = np.zeros((int(np.count_nonzero(mask)), self.n_modes))
            pos = np.searchsorted(np.flatnonzero(mask.ravel()), self._idx[sel])
            A[pos] = self._Z[:, sel].T
            self._proj_cache = (key, np.linalg.pinv(A), mask.copy())
        P, m = self._proj_cache[1], self._proj_cache[2]
        return P @ np.asarray(opd_m, dtype=np.float64)[m]


# ============================================================================ tip-tilt
class TipTiltMirror(_Stroke):
    """Flat steering mirror: commands [θx, θy], float (2,), are OPD-gradient angles in **radians**.

    The wavefront tilt is the angle the beam is steered by. surface(x, y) = θx·x + θy·y metres over the whole (M, M) window (a plane, not masked to the
    pupil; zero at the window centre (M−1)/2), x, y in metres as in the module docstring.
    Equivalent Zernike coefficients over the pupil of diameter D = ``diameter_m``:
    a_2 = θx·D/4, a_3 = θy·D/4 (m rms), since Z_2 = 4x/D.

    Parameters
    ----------
    grid_px : int
        Window size M in pixels.
    pixel_scale_m : float
        Window pixel scale in metres per pixel.
    diameter_m : float
        Pupil diameter D in metres.
    stroke_rad : float, default inf
        ±limit on each axis, radians.
    """

    n_commands = 2

    def __init__(self, grid_px: int, pixel_scale_m: float, diameter_m: float, *, stroke_rad: float = math.inf):
        self.grid_px = int(grid_px)
        self.pixel_scale_m = float(pixel_scale_m)
        self.diameter_m = float(diameter_m)
        self._u = _window_coords(self.grid_px, self.pixel_scale_m).astype(np.float32)
        self._ux = np.empty(self.grid_px, dtype=np.float32)
        self._uy = np.empty((self.grid_px, 1), dtype=np.float32)
        self._init_stroke(2, stroke_rad)

    @property
    def stroke_rad(self) -> float:
        """± limit (rad) on each tilt angle."""
        return self._limit

    stroke_m = stroke_rad  # uniform attribute name across mirrors (value in radians here)

    def angles_from_zernike(self, a2_m: float, a3_m: float) -> np.ndarray:
        """Convert Zernike tip/tilt coefficients to tilt angles: θ = 4a/D.

        Parameters
        ----------
        a2_m : float
            Zernike tip coefficient a_2, metres rms OPD.
        a3_m : float
            Zernike tilt coefficient a_3, metres rms OPD.

        Returns
        -------
        ndarray of float64, shape (2,)
            [θx, θy] in radians.
        """
        return np.array([a2_m, a3_m], dtype=np.float64) * 4.0 / self.diameter_m

    def zernike_from_angles(self, theta_rad) -> np.ndarray:
        """Convert tilt angles to Zernike tip/tilt coefficients: a = θ·D/4.

        Parameters
        ----------
        theta_rad : array_like of float, shape (2,)
            [θx, θy] in radians.

        Returns
        -------
        ndarray of float64, shape (2,)
            [a_2, a_3] in metres rms OPD.
        """
        return np.asarray(theta_rad, dtype=np.float64).reshape(2) * self.diameter_m / 4.0

    def surface(self, theta_rad, out: np.ndarray | None = None) -> np.ndarray:
        """Compute the mirror OPD θx·x + θy·y.

        Parameters
        ----------
        theta_rad : array_like of float, shape (2,)
            [θx, θy] in radians (clipped to ±stroke_rad).
        out : ndarray of float32, shape (M, M), optional
            C-contiguous; with it nothing of size M² is allocated.

        Returns
        -------
        ndarray of float32, shape (M, M)
            The surface, metres of OPD; ``out`` if given.
        """
        out = self._check_out(out, self.grid_px)
        tx, ty = (float(v) for v in self.clip(theta_rad))
        np.multiply(self._u, np.float32(tx), out=self._ux)
        np.multiply(self._u[:, None], np.float32(ty), out=self._uy)
        np.add(self._uy, self._ux[None, :], out=out)
        return out

    def project(self, opd_m, pupil) -> np.ndarray:
        """Fit the tilt angles of an OPD over a pupil (least squares).

        Fits piston + θx·x + θy·y; the piston is discarded.

        Parameters
        ----------
        opd_m : array_like of float, shape (M, M)
            The OPD to fit, metres.
        pupil : array_like, shape (M, M)
            The fit uses the pixels where ``pupil`` > 0.

        Returns
        -------
        ndarray of float64, shape (2,)
            [θx, θy] in radians.
        """
        mask = np.asarray(pupil) > 0
        iy, ix = np.nonzero(mask)
        u = self._u.astype(np.float64)
        A = np.stack([np.ones(ix.size), u[ix], u[iy]], axis=1)
        sol = np.linalg.lstsq(A, np.asarray(opd_m, dtype=np.float64)[mask], rcond=None)[0]
        return sol[1:]
