"""Successive over-relaxation (SOR) Fried-geometry reconstructor — no interaction matrix (pure numpy).

This is the reconstructor the Durham ELT simulation (Basden et al.) used for 256 × 256 sub-apertures:
it solves the least-squares normal equations GᵀG φ = Gᵀ s of the Fried model
(:mod:`services.recon.geometry`) iteratively on the 2-D corner grid, so memory is O(n_act) and a
sweep costs O(n_act).

The normal equations as a stencil. With u = d(sx + sy) and v = d(sx − sy) per valid cell,
|Gφ − s|² = ½ Σ_cells [(br − tl − u)² + (tr − bl − v)²] / d², so 2d²·GᵀG = L is the unit-weight graph
Laplacian of the cell diagonals and the equations read, at every active corner p,

    deg(p)·φ_p − Σ_{q diagonal neighbour of p through a valid cell} φ_q = b_p,   b = 2d²·Gᵀs,

with b scattered from u, v by slicing: tl of each cell gets −u, br +u, tr +v, bl −v.
The neighbours of (a, b) are (a ± 1, b ± 1) only — *never* in the same row. So the correct
two-colour ("red-black") ordering is by **row parity** (even rows, then odd rows): within one colour no
point depends on another and a whole colour is updated at once with numpy slicing, which is exactly
Gauss-Seidel order. (The usual (a + b) checkerboard would be wrong here: all four diagonal neighbours
share the point's (a + b) parity, so a checkerboard "half sweep" would be a Jacobi step and diverge
for ω > 1.)

Null space (waffle). L is singular: φ constant on each connected component of the diagonal-edge
graph is unseen (piston, the global waffle, and any islands of a ragged edge). b is always
orthogonal to those modes (each edge adds +g and −g inside one component), so the system is
consistent and SOR converges for 0 < ω < 2 on the complementary subspace; the unseen components are
removed by a per-component mean subtraction (:func:`~services.recon.geometry.remove_null_space`) of
every output, which gives the minimum-norm least-squares solution, identical to pinv(G)·s. Because
every output is projected, a closed loop driven by this reconstructor never commands waffle.
(Locally waffle-like modes near the edge are seen, but weakly: they carry most of the noise; see the
noise figures in the report / tests.)

Over-relaxation factor. The Jacobi spectral radius of each rotated sub-lattice (extent ≈ n_sub nodes
along a diagonal) is ≈ cos(π/n_sub), so the classic optimum is ω ≈ 2/(1 + sin(π/n_sub)); the
default rule is :func:`default_omega` = 2/(1 + sin(π/(n_sub + 1))), clipped to [1.5, 1.99]. Measured
(cold start, von Kármán screen, sweeps to a 1e-7 residual; the rule's value in brackets): 16 × 16 best
ω ≈ 1.7 (1.69) 50 sweeps; 40 × 40 ω ≈ 1.85 (1.86) 110; 64 × 64 ω ≈ 1.9 (1.91) 160–175; 128 × 128
ω ≈ 1.95 (1.95) 325; 256 × 256 the rule's 1.976 needs 690 sweeps against 1810 at ω = 1.95 — the
often quoted 1.5–1.95 range is too low for an ELT-size grid. With a warm start and a few sweeps the
rule is also better than a smaller ω (40 × 40, moving screen, 5 sweeps: 8 % error at 1.86, 14 % at
1.7, 25 % at 1.5).

Warm start. The state (the last solution, null space removed) is kept in a padded grid and is the
starting point of the next call, multiplied by ``warm_scale``. Open loop (reconstructing the whole
turbulence, which moves little between frames) use ``warm_scale = 1``. In a closed loop with an
integrator of gain g and no extra delay, use ``warm_scale = 1 − g``: the residual at frame k + 1 is
expected to be (1 − g) times the last estimate. With a plain warm start (scale 1) and very few sweeps
per frame, the low modes of Δ_k barely move away from Δ_{k−1}, which puts a second integrator in the
loop: measured divergent at 16 × 16 with 1 sweep and at 40 × 40 with 1 or 2 sweeps (g = 0.5), stable
from 5 sweeps. A cold start (``warm_start=False``) is always stable but the low modes then converge
over frames only through the integrator (an effectively lower gain on them).
"""

from __future__ import annotations

import math

import numpy as np

from .geometry import _valid, active_corner_mask, null_space_labels, remove_null_space

__all__ = ["SORReconstructor", "default_omega"]


def default_omega(n_sub: int) -> float:
    """Return the default over-relaxation factor for n_sub sub-apertures across.

    2/(1 + sin(π/(n_sub + 1))) clipped to [1.5, 1.99]: 1.69 at 16, 1.86 at 40, 1.95 at 128, 1.976 at 256.

    Parameters
    ----------
    n_sub : int
        Sub-apertures across the pupil.

    Returns
    -------
    float
        The over-relaxation factor ω (dimensionless).
    """
    return float(min(1.99, max(1.5, 2.0 / (1.0 + math.sin(math.pi / (n_sub + 1))))))


class SORReconstructor:
    """Fried-geometry least-squares phase by red-black (row-parity) SOR with warm start.

    ``reconstruct(s)`` maps slopes (2·n_valid,) in rad to corner OPD (n_act,) in m (active corners,
    row-major), null space removed. All work arrays are allocated once here.

    Parameters
    ----------
    valid : array_like of bool, shape (n_sub_y, n_sub_x)
        Sub-aperture mask.
    d : float
        Sub-aperture pitch in metres.
    omega : float, optional
        Over-relaxation factor in (0, 2); default :func:`default_omega` of max(n_sub_y, n_sub_x).
    n_iter : int, optional
        Sweeps per call in fixed-count mode (closed loop: a few, e.g. 5–20). ``None``: tolerance mode.
    tol : float, default 1e-6
        Tolerance mode stopping rule, relative normal-equation residual ‖b − Lφ‖/‖b‖ (checked every
        ``check_every`` sweeps, costs ≈ one sweep). Ignored when ``n_iter`` is set.
    max_iter : int, optional
        Cap on sweeps in tolerance mode; default 20·n_sub + 200.
    check_every : int, default 10
        Sweeps between residual checks in tolerance mode (at least 1).
    warm_start : bool, default True
        Start each call from the previous solution (True) or from zero.
    warm_scale : float, default 1.0
        The previous solution is multiplied by this before use (1: open loop; 1 − gain in a closed
        loop with few sweeps per frame — see the module docstring).

    Attributes
    ----------
    last_iterations : int
        Sweeps done by the last call.
    last_residual : float
        Relative residual after the last call (NaN in fixed-count mode, where it is not computed).

    Raises
    ------
    ValueError
        If ``d`` ≤ 0 or ``omega`` is outside (0, 2).
    """

    def __init__(
        self,
        valid,
        d: float,
        omega: float | None = None,
        n_iter: int | None = None,
        tol: float = 1e-6,
        max_iter: int | None = None,
        check_every: int = 10,
        warm_start: bool = True,
        warm_scale: float = 1.0,
    ):
        v = _valid(valid)
        if not d > 0:
            raise ValueError("pitch d must be > 0 (m)")
        self.valid = v
        self.d = float(d)
        ny, nx = v.shape
        self.n_valid = int(v.sum())
        self.mask = active_corner_mask(v)
        self.n_act = int(self.mask.sum())
        self.omega = default_omega(max(ny, nx)) if omega is None else float(omega)
        if not 0.0 < self.omega < 2.0:
            raise ValueError("omega must be in (0, 2)")
        self.n_iter = n_iter
        self.tol = float(tol)
        self.max_iter = int(20 * max(ny, nx) + 200) if max_iter is None else int(max_iter)
        self.check_every = max(1, int(check_every))
        self.warm_start = bool(warm_start)
        self.warm_scale = float(warm_scale)
        self.labels, self.n_null = null_space_labels(v)

        # Edge weights (float 0/1) of the four diagonal neighbours, on the (ny+1, nx+1) corner grid.
        V = np.zeros((ny + 2, nx + 2))
        V[1:-1, 1:-1] = v
        self._w_se = np.ascontiguousarray(V[1:, 1:])  # cell (a, b): tl=(a,b) -> br=(a+1,b+1)
        self._w_nw = np.ascontiguousarray(V[:-1, :-1])  # cell (a-1, b-1)
        self._w_ne = np.ascontiguousarray(V[:-1, 1:])  # cell (a-1, b): bl=(a,b) -> tr=(a-1,b+1)
        self._w_sw = np.ascontiguousarray(V[1:, :-1])  # cell (a, b-1): tr=(a,b) -> bl=(a+1,b-1)
        self._deg = self._w_se + self._w_nw + self._w_ne + self._w_sw
        with np.errstate(divide="ignore"):
            self._inv_deg = np.where(self._deg > 0, 1.0 / np.maximum(self._deg, 1.0), 0.0)

        # Padded state grid P[a+1, b+1] = φ[a, b]; a zero ring so that every slice is in bounds.
        self._P = np.zeros((ny + 3, nx + 3))
        self._B = np.zeros((ny + 1, nx + 1))
        self._sx = np.zeros((ny, nx))
        self._sy = np.zeros((ny, nx))
        self._u = np.zeros((ny, nx))
        self._w = np.zeros((ny, nx))
        self._R = np.zeros((ny + 1, nx + 1))  # residual work grids
        self._R2 = np.zeros((ny + 1, nx + 1))
        self._flat = np.flatnonzero(np.pad(self.mask, 1)[:, :])  # active corners in P, flat
        self._out = np.zeros(self.n_act)
        # Per-colour views and scratch (rows a ≡ c mod 2).
        self._colour = []
        for c in (0, 1):
            rows = slice(c, ny + 1, 2)
            nr = len(range(c, ny + 1, 2))
            self._colour.append(
                dict(
                    centre=self._P[c + 1 : ny + 2 : 2, 1:-1],
                    south=self._P[c + 2 : ny + 3 : 2],
                    north=self._P[c : ny + 1 : 2],
                    w_se=self._w_se[rows],
                    w_sw=self._w_sw[rows],
                    w_ne=self._w_ne[rows],
                    w_nw=self._w_nw[rows],
                    inv_deg=self._inv_deg[rows],
                    b=self._B[rows],
                    acc=np.zeros((nr, nx + 1)),
                    tmp=np.zeros((nr, nx + 1)),
                )
            )
        self.last_iterations = 0
        self.last_residual = float("nan")

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the warm-start state (next call starts from zero)."""
        self._P.fill(0.0)

    def set_state(self, phi) -> None:
        """Set the warm-start state from a corner vector.

        Parameters
        ----------
        phi : array_like of float, shape (n_act,)
            Corner OPD in metres.
        """
        self._P.ravel()[self._flat] = phi

    @property
    def state(self) -> np.ndarray:
        """Copy of the current solution, (n_act,) m."""
        return self._P.ravel()[self._flat].copy()

    # ------------------------------------------------------------------ maths
    def rhs(self, slopes) -> np.ndarray:
        """Fill and return the right-hand side grid b = 2d²·Gᵀs.

        Parameters
        ----------
        slopes : array_like of float, shape (2 * n_valid,)
            Slopes in rad, [sx..., sy...].

        Returns
        -------
        ndarray of float, shape (n_sub_y + 1, n_sub_x + 1)
            b in metres (an internal buffer).

        Raises
        ------
        ValueError
            If ``slopes`` has the wrong shape.
        """
        s = np.asarray(slopes, dtype=float)
        nv = self.n_valid
        if s.shape != (2 * nv,):
            raise ValueError(f"slopes must have shape {(2 * nv,)}, got {s.shape}")
        self._sx[self.valid] = s[:nv]
        self._sy[self.valid] = s[nv:]
        np.add(self._sx, self._sy, out=self._u)
        self._u *= self.d
        np.subtract(self._sx, self._sy, out=self._w)
        self._w *= self.d
        B = self._B
        B.fill(0.0)
        B[:-1, :-1] -= self._u
        B[1:, 1:] += self._u
        B[:-1, 1:] += self._w
        B[1:, :-1] -= self._w
        return B

    def _sweep(self, omega: float) -> None:
        for c in self._colour:
            acc, tmp, S, N = c["acc"], c["tmp"], c["south"], c["north"]
            np.multiply(c["w_se"], S[:, 2:], out=acc)
            np.multiply(c["w_sw"], S[:, :-2], out=tmp)
            acc += tmp
            np.multiply(c["w_ne"], N[:, 2:], out=tmp)
            acc += tmp
            np.multiply(c["w_nw"], N[:, :-2], out=tmp)
            acc += tmp
            acc += c["b"]
            acc *= c["inv_deg"]
            acc -= c["centre"]
            acc *= omega
            c["centre"] += acc

    def residual_norm(self) -> float:
        """Return the relative residual ‖b − Lφ‖/‖b‖ of the current state against the current rhs.

        Returns
        -------
        float
            The residual, dimensionless (0 when b = 0).
        """
        P, R = self._P, self._R
        np.multiply(self._w_se, P[2:, 2:], out=R)
        T = self._R2
        R += np.multiply(self._w_sw, P[2:, :-2], out=T)
        R += np.multiply(self._w_ne, P[:-2, 2:], out=T)
        R += np.multiply(self._w_nw, P[:-2, :-2], out=T)
        R -= np.multiply(self._deg, P[1:-1, 1:-1], out=T)
        R += self._B
        nb = float(np.linalg.norm(self._B))
        return float(np.linalg.norm(R)) / nb if nb > 0 else 0.0

    def reconstruct(
        self, slopes, n_iter: int | None = None, tol: float | None = None, warm_start: bool | None = None, out=None
    ) -> np.ndarray:
        """Compute the least-squares Fried phase from slopes.

        ``n_iter``/``tol``/``warm_start`` override the constructor's for this call.

        Parameters
        ----------
        slopes : array_like of float, shape (2 * n_valid,)
            Slopes in rad, [sx..., sy...].
        n_iter : int, optional
            Exactly that many sweeps, no residual check.
        tol : float, optional
            Relative residual at which tolerance mode stops (dimensionless).
        warm_start : bool, optional
            Start from the previous solution.
        out : ndarray of float, shape (n_act,), optional
            Where to write the result; by default an internal buffer that the next call overwrites
            (copy it to keep it).

        Returns
        -------
        ndarray of float, shape (n_act,)
            Corner OPD in metres with the null space (piston, waffle, islands) removed; ``out`` if given.
        """
        n_iter = self.n_iter if n_iter is None else n_iter
        tol = self.tol if tol is None else tol
        warm = self.warm_start if warm_start is None else warm_start
        if not warm:
            self._P.fill(0.0)
        elif self.warm_scale != 1.0:
            self._P *= self.warm_scale
        B = self.rhs(slopes)
        om = self.omega
        if not B.any():  # zero slopes: the LS solution is exactly 0
            self._P.fill(0.0)
            n_iter, tol = 0, np.inf
        if n_iter is not None:
            for _ in range(int(n_iter)):
                self._sweep(om)
            self.last_iterations = int(n_iter)
            self.last_residual = float("nan")
        else:
            it = 0
            res = self.residual_norm()
            while res > tol and it < self.max_iter:
                k = min(self.check_every, self.max_iter - it)
                for _ in range(k):
                    self._sweep(om)
                it += k
                res = self.residual_norm()
            self.last_iterations = it
            self.last_residual = res
        o = self._out if out is None else out
        Pf = self._P.ravel()
        np.take(Pf, self._flat, out=o)
        remove_null_space(o, self.labels, self.n_null, out=o)
        Pf[self._flat] = o  # keep the projected solution as warm start
        return o
