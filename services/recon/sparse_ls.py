"""Sparse least-squares Fried reconstructor that scales to 256 × 256 sub-apertures (pure scipy.sparse).

    φ = argmin ‖G φ − s‖² + ε ‖L φ‖²,     A φ = Gᵀ s,   A = GᵀG + ε LᵀL   (n_act × n_act, sparse)

G is :func:`~services.recon.geometry.fried_gradient_operator` (1/m), s slopes in rad, φ corner OPD in
m. No dense matrix is ever formed: A has ≤ 9 (G only) or ≤ 25 non-zeros per row.

Penalties L (rows in slope units, so ε is a dimensionless weight relative to the slope misfit):

* ``None`` (default, ε ignored): the exact minimum-norm least-squares solution pinv(G)·s — identical
  to :class:`~services.recon.sor.SORReconstructor` and to a dense lstsq. A is singular (its null space
  is the Fried null space: per-component piston = piston + waffle + edge islands); the factorised
  solve grounds one corner per component (φ = 0 there, which makes A non-singular and leaves the
  solution otherwise unchanged) and then subtracts the component means. Default because it is
  unbiased, matches the other reconstructors exactly, and never commands waffle.
* ``"waffle"``: one row per valid cell, (φ_tl − φ_tr − φ_bl + φ_br)/(2d) = (d/2)·∂²φ/∂x∂y — the local
  waffle content of the cell, the combination the cell's slopes do not see. It couples the two
  sub-lattices, so only piston stays unseen (removed by a zero mean); planes are not penalised.
* ``"laplacian"``: one row per active corner whose four neighbours are active,
  (Σ₄ φ_nb − 4 φ_c)/d = d·∇²φ; waffle costs 8/d per corner, planes nothing (no boundary rows, which
  would bias the tilt). Only piston stays unseen.

Both penalties damp the weakly seen near-waffle modes (most of the noise) at the price of a bias
∝ ε on the curvature; ε ~ 1e-3…1e-2 is a typical choice.

Solvers: ``method="splu"`` (default) factorises A once (SuperLU, symmetric mode, minimum-degree
ordering on AᵀA+A) and each frame is one pair of triangular solves: for a fixed geometry this is the
fastest per frame by a large factor and exact to rounding. Measured on 2 cores (circular pupil,
15 %/28 % obscuration): 16 × 16 factor 4 ms, solve 0.07 ms; 40 × 40 factor 7 ms, solve 0.17 ms (faster
than the dense 1324 × 2464 control-matrix product, 0.86 ms); 256 × 256 (48 096 actuators) factor
0.29 s, solve 8.7 ms, L+U 2.2 M non-zeros = 25 MiB (``factor_nnz`` / ``factor_bytes``), against
≈ 250 ms for a warm-started CG to 1e-6 (≈ 420 iterations). ``method="cg"`` keeps only A (no factor), warm-starts from the
previous solution and stops at ``tol`` (relative residual); an optional Jacobi preconditioner is
offered but the diagonal of A is nearly constant, so it helps little. CG works on the singular A
directly (the right-hand side Gᵀs is always orthogonal to the null space) and the null space is
projected out of every output.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # scipy is imported where used: validating a manifest needs none of it
    import scipy.sparse as sp

from .geometry import (
    _cell_corners,
    _valid,
    active_corner_index,
    active_corner_mask,
    fried_gradient_operator,
    null_space_labels,
    remove_null_space,
)

__all__ = ["SparseLSReconstructor", "penalty_operator"]


def penalty_operator(valid, d: float, kind: str) -> sp.csr_matrix:
    """Build the regularisation operator L, rows in slope units (1/m acting on OPD in m).

    Parameters
    ----------
    valid : array_like of bool, shape (n_sub_y, n_sub_x)
        Sub-aperture mask.
    d : float
        Sub-aperture pitch in metres.
    kind : {"waffle", "laplacian"}
        ``"waffle"``: one row (φ_tl − φ_tr − φ_bl + φ_br)/(2d) per valid cell. ``"laplacian"``: one
        row (Σ₄ φ_nb − 4 φ_c)/d per active corner with 4 active neighbours.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (n_rows, n_act)
        L, with n_rows = n_valid ("waffle") or n_interior ("laplacian").

    Raises
    ------
    ValueError
        If ``kind`` is neither.
    """
    import scipy.sparse as sp

    v = _valid(valid)
    n_act = int(active_corner_mask(v).sum())
    if kind == "waffle":
        tl, tr, bl, br = _cell_corners(v)
        k = np.arange(tl.size)
        rows = np.concatenate([k, k, k, k])
        cols = np.concatenate([tl, tr, bl, br])
        one = np.ones(tl.size)
        vals = np.concatenate([one, -one, -one, one]) / (2.0 * d)
        return sp.csr_matrix((vals, (rows, cols)), shape=(tl.size, n_act))
    if kind == "laplacian":
        idx = np.pad(active_corner_index(v), 1, constant_values=-1)
        c = idx[1:-1, 1:-1]
        nbs = [idx[:-2, 1:-1], idx[2:, 1:-1], idx[1:-1, :-2], idx[1:-1, 2:]]
        interior = (c >= 0) & np.logical_and.reduce([q >= 0 for q in nbs])
        centre = c[interior]
        k = np.arange(centre.size)
        rows = np.concatenate([k] * 5)
        cols = np.concatenate([centre] + [q[interior] for q in nbs])
        vals = np.concatenate([np.full(centre.size, -4.0)] + [np.ones(centre.size)] * 4) / d
        return sp.csr_matrix((vals, (rows, cols)), shape=(centre.size, n_act))
    raise ValueError(f"unknown penalty {kind!r}: use None, 'waffle' or 'laplacian'")


class SparseLSReconstructor:
    """Sparse (regularised) least-squares Fried reconstructor; see the module docstring.

    ``reconstruct(s)``: slopes (2·n_valid,) rad, or (2·n_valid, k) for k frames at once (splu), →
    corner OPD (n_act,) / (n_act, k) in m, unseen modes removed (zero mean per component).

    Parameters
    ----------
    valid : array_like of bool, shape (n_sub_y, n_sub_x)
        Sub-aperture mask.
    d : float
        Sub-aperture pitch in metres.
    penalty : {None, "waffle", "laplacian"}, default None
        None: exact min-norm LS.
    eps : float, default 0.0
        Dimensionless penalty weight ε (ignored when penalty is None).
    method : {"splu", "cg"}, default "splu"
        "splu": factorise once, two triangular solves per frame; "cg": conjugate gradients.
    tol : float, default 1e-8
        CG relative residual tolerance.
    maxiter : int, optional
        CG cap on iterations (default 10·n_act).
    warm_start : bool, default True
        CG starts from the previous solution.
    preconditioner : {None, "jacobi"}, default None
        CG only.

    Attributes
    ----------
    G : scipy.sparse.csr_matrix, shape (2 * n_valid, n_act)
        The Fried slope operator (1/m).
    A : scipy.sparse.csr_matrix, shape (n_act, n_act)
        The normal matrix GᵀG + ε LᵀL.
    n_act : int
        Number of active corners.
    n_valid : int
        Number of valid sub-apertures.
    factor_nnz : int
        Non-zeros of L + U (splu; 0 for CG).
    factor_bytes : int
        Memory of the factor in bytes (splu; 0 for CG).
    last_iterations : int
        CG iterations of the last call (1 for splu).
    build_seconds : float
        Set-up time in seconds.

    Raises
    ------
    ValueError
        If ``d`` ≤ 0, ``method``, ``penalty`` or ``preconditioner`` is not one of the values above,
        or the penalty leaves more unseen modes than A has components on this pupil.
    """

    def __init__(
        self,
        valid,
        d: float,
        penalty: str | None = None,
        eps: float = 0.0,
        method: str = "splu",
        tol: float = 1e-8,
        maxiter: int | None = None,
        warm_start: bool = True,
        preconditioner: str | None = None,
    ):
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla
        from scipy.sparse.csgraph import connected_components
        import time

        t0 = time.perf_counter()
        v = _valid(valid)
        if not d > 0:
            raise ValueError("pitch d must be > 0 (m)")
        if method not in ("splu", "cg"):
            raise ValueError("method must be 'splu' or 'cg'")
        self.valid, self.d, self.method = v, float(d), method
        self.penalty = penalty if (penalty is not None and eps > 0) else None
        self.eps = float(eps) if self.penalty is not None else 0.0
        self.G = fried_gradient_operator(v, d)
        self.GT = self.G.T.tocsr()
        self.n_valid = int(v.sum())
        self.n_act = self.G.shape[1]
        A = self.GT @ self.G
        if self.penalty is not None:
            L = penalty_operator(v, d, self.penalty)
            A = A + self.eps * (L.T @ L)
        self.A = A.tocsr()
        self.A.sum_duplicates()

        # Null space of A: for G alone, the Fried components; with a penalty, piston per component of
        # A's graph — checked on the small matrix ZᵀAZ (null(A) ⊂ null(G) = span Z).
        if self.penalty is None:
            self.labels, self.n_null = null_space_labels(v)
        else:
            n, lab = connected_components(self.A, directed=False)
            self.labels, self.n_null = lab.astype(np.int32), int(n)
            glab, gn = null_space_labels(v)
            Z = sp.csr_matrix((np.ones(self.n_act), (np.arange(self.n_act), glab)), shape=(self.n_act, gn))
            M = (Z.T @ (self.A @ Z)).toarray()
            sz = np.bincount(glab, minlength=gn).astype(float)
            ev = np.linalg.eigvalsh(M / np.sqrt(np.outer(sz, sz)))
            k = int(np.sum(ev <= 1e-10 * max(ev.max(), 1e-300)))
            if k != self.n_null:
                raise ValueError(
                    f"penalty {self.penalty!r} leaves {k} unseen modes but A has {self.n_null} "
                    "components on this pupil; use penalty=None"
                )

        self.tol = float(tol)
        self.maxiter = int(10 * self.n_act) if maxiter is None else int(maxiter)
        self.warm_start = bool(warm_start)
        self._x = np.zeros(self.n_act)  # warm start (CG) / grounded solution
        self._rhs = np.zeros(self.n_act)
        self._out = np.zeros(self.n_act)
        self.last_iterations = 0
        self.factor_nnz = 0
        self.factor_bytes = 0
        self._M = None
        if method == "splu":
            # Ground the first corner of every component: row/column replaced by the identity.
            _, first = np.unique(self.labels, return_index=True)  # first corner of each component
            self._ground = first
            keep = np.ones(self.n_act)
            keep[first] = 0.0
            Kd = sp.diags(keep)
            Ag = (Kd @ self.A @ Kd + sp.diags(1.0 - keep)).tocsc()
            self._lu = spla.splu(
                Ag, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True)
            )
            self.factor_nnz = int(self._lu.L.nnz + self._lu.U.nnz)
            self.factor_bytes = int(self.factor_nnz * (8 + 4))
        elif preconditioner == "jacobi":
            dia = self.A.diagonal()
            inv = np.where(dia > 0, 1.0 / np.where(dia > 0, dia, 1.0), 0.0)
            self._M = sp.diags(inv)
        elif preconditioner is not None:
            raise ValueError("preconditioner must be None or 'jacobi'")
        self.build_seconds = time.perf_counter() - t0

    def reset(self) -> None:
        """Forget the CG warm-start state."""
        self._x.fill(0.0)

    def reconstruct(self, slopes, out=None) -> np.ndarray:
        """Reconstruct corner OPD from slopes, unseen modes removed.

        Parameters
        ----------
        slopes : array_like of float, shape (2 * n_valid,) or (2 * n_valid, k)
            Slopes in rad, [sx..., sy...], one column per frame for 2-D input.
        out : ndarray of float, shape (n_act,) or (n_act, k), optional
            Where to write the result.

        Returns
        -------
        ndarray of float, shape (n_act,) or (n_act, k)
            Corner OPD in metres; ``out`` if given, else a new array for 2-D input, an internal
            buffer (overwritten next call) for 1-D input.

        Raises
        ------
        ValueError
            If ``slopes`` has the wrong shape.
        """
        import scipy.sparse.linalg as spla

        s = np.asarray(slopes, dtype=float)
        if s.shape[0] != 2 * self.n_valid or s.ndim > 2:
            raise ValueError(f"slopes must have shape ({2 * self.n_valid},) or ({2 * self.n_valid}, k), got {s.shape}")
        if s.ndim == 2:
            if self.method != "splu":
                res = np.column_stack([self.reconstruct(s[:, k]).copy() for k in range(s.shape[1])])
            else:
                rhs = self.GT @ s
                rhs[self._ground] = 0.0
                res = self._lu.solve(rhs)
            return remove_null_space(res, self.labels, self.n_null, out=out)
        rhs = self._rhs
        rhs[:] = self.GT @ s
        if self.method == "splu":
            rhs[self._ground] = 0.0
            self._x[:] = self._lu.solve(rhs)
            self.last_iterations = 1
        else:
            x0 = self._x if self.warm_start else None
            count = [0]

            def cb(_):
                count[0] += 1

            x, info = spla.cg(self.A, rhs, x0=x0, rtol=self.tol, atol=0.0, maxiter=self.maxiter, M=self._M, callback=cb)
            self._x[:] = x
            self.last_iterations = count[0]
        o = self._out if out is None else out
        remove_null_space(self._x, self.labels, self.n_null, out=o)
        if self.method == "cg":
            self._x[:] = o  # warm start from the projected solution
        return o
