"""Fried geometry of a Shack-Hartmann sensor and a zonal DM (pure numpy/scipy, no I/O).

Conventions (shared with the WFS and the DM):

* ``valid``: boolean (n_sub_y, n_sub_x) mask of sub-apertures (normally square, n_sub × n_sub);
  row index i = y, column index j = x; pitch ``d`` in metres.
* Slope vector ``s``: shape (2·n_valid,), ``[sx of each valid sub-aperture in row-major order,
  then sy of each]``, in radians = mean OPD gradient over the sub-aperture (dOPD/dx, dimensionless).
* Corners (phase points = Fried actuators): an (n_sub_y + 1, n_sub_x + 1) grid; corner (a, b) is the
  top-left corner of sub-aperture (a, b). A corner is *active* when it touches at least one valid
  sub-aperture. Corner vectors (phase, DM commands) are the active corners in row-major order,
  shape (n_act,), OPD in metres.
* Fried model of sub-aperture (i, j) with tl = φ[i, j], tr = φ[i, j+1], bl = φ[i+1, j], br = φ[i+1, j+1]::

      sx = [(tr + br) − (tl + bl)] / (2d),     sy = [(bl + br) − (tl + tr)] / (2d).

Useful identity (used by :mod:`services.recon.sor`): ``sx + sy = (br − tl)/d`` and ``sx − sy =
(tr − bl)/d``, and ``sx_r² + sy_r² = ½[(sx+sy)_r² + (sx−sy)_r²]`` for the residuals, so the
Fried least-squares problem is *exactly* a least-squares integration of measured differences
along the two diagonals of each valid cell. Each diagonal joins two corners of the same parity
(a + b mod 2): the problem splits into two independent "rotated Hudgin" problems on the even and
odd corner sub-lattices, GᵀG = L_graph / (2d²) with L_graph the unit-weight graph Laplacian of the
diagonal edges. Hence the null space of G is spanned by the indicator vectors of the connected
components of that diagonal-edge graph: for a connected pupil exactly two, piston and the global
waffle (−1)^(a+b) (the difference of the two sub-lattice pistons); a ragged pupil edge can add
small islands, each with its own unseen offset.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # scipy is imported where used: validating a manifest needs none of it
    import scipy.sparse as sp

__all__ = [
    "active_corner_mask",
    "active_corner_index",
    "fried_gradient_operator",
    "fried_slopes",
    "waffle_mode",
    "null_space_labels",
    "null_space_basis",
    "remove_null_space",
    "corners_to_grid",
    "grid_to_corners",
    "circular_valid_mask",
    "diagonal_edges",
]


def _valid(valid) -> np.ndarray:
    v = np.asarray(valid, dtype=bool)
    if v.ndim != 2:
        raise ValueError(f"valid must be a 2-D boolean mask, got shape {v.shape}")
    return v


def active_corner_mask(valid) -> np.ndarray:
    """Return the active corners: those that touch at least one valid sub-aperture.

    Parameters
    ----------
    valid : array_like of bool, shape (n_sub_y, n_sub_x)
        Sub-aperture mask.

    Returns
    -------
    ndarray of bool, shape (n_sub_y + 1, n_sub_x + 1)
        True at the active corners.
    """
    v = _valid(valid)
    m = np.zeros((v.shape[0] + 1, v.shape[1] + 1), dtype=bool)
    m[:-1, :-1] |= v
    m[:-1, 1:] |= v
    m[1:, :-1] |= v
    m[1:, 1:] |= v
    return m


def active_corner_index(valid) -> np.ndarray:
    """Return the index of each corner in the corner vector (active corners, row-major).

    Parameters
    ----------
    valid : array_like of bool, shape (n_sub_y, n_sub_x)
        Sub-aperture mask.

    Returns
    -------
    ndarray of int64, shape (n_sub_y + 1, n_sub_x + 1)
        Index of each active corner in the corner vector, −1 at inactive corners.
    """
    m = active_corner_mask(valid)
    idx = np.full(m.shape, -1, dtype=np.int64)
    idx[m] = np.arange(int(m.sum()))
    return idx


def _cell_corners(valid):
    """(tl, tr, bl, br) corner-vector indices, each (n_valid,) int64, of the valid sub-apertures in row-major order."""
    v = _valid(valid)
    idx = active_corner_index(v)
    ii, jj = np.nonzero(v)  # row-major order, as the slope vector
    return idx[ii, jj], idx[ii, jj + 1], idx[ii + 1, jj], idx[ii + 1, jj + 1]


def fried_gradient_operator(valid, d: float) -> sp.csr_matrix:
    """Build the Fried-geometry slope operator G: s = G φ.

    Exact for any phase that is bilinear over each cell, in particular planes and quadratics x², y²,
    xy (the mean gradient of a quadratic over a square equals its central difference).

    Parameters
    ----------
    valid : array_like of bool, shape (n_sub_y, n_sub_x)
        Sub-aperture mask.
    d : float
        Sub-aperture pitch in metres.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (2 * n_valid, n_act)
        Entries ±1/(2d) (1/m), 8 per cell: maps active-corner OPD φ (m) to slopes (rad) in the
        shared ordering [sx..., sy...].

    Raises
    ------
    ValueError
        If ``d`` ≤ 0 or ``valid`` is not 2-D.
    """
    import scipy.sparse as sp

    if not d > 0:
        raise ValueError("pitch d must be > 0 (m)")
    tl, tr, bl, br = _cell_corners(valid)
    nv = tl.size
    n_act = int(active_corner_mask(valid).sum())
    k = np.arange(nv)
    rows = np.concatenate([k, k, k, k, k + nv, k + nv, k + nv, k + nv])
    cols = np.concatenate([tl, tr, bl, br, tl, tr, bl, br])
    h = 1.0 / (2.0 * d)
    one = np.ones(nv)
    vals = np.concatenate([-one, one, -one, one, -one, -one, one, one]) * h
    return sp.csr_matrix((vals, (rows, cols)), shape=(2 * nv, n_act))


def fried_slopes(phi_grid, valid, d: float, out=None) -> np.ndarray:
    """Compute Fried slopes straight from a corner-phase grid (no matrix), vectorised.

    Parameters
    ----------
    phi_grid : array_like of float, shape (n_sub_y + 1, n_sub_x + 1)
        Corner OPD in metres (inactive corners never enter a valid sub-aperture, so their values,
        even NaN, are ignored).
    valid : array_like of bool, shape (n_sub_y, n_sub_x)
        Sub-aperture mask.
    d : float
        Sub-aperture pitch in metres.
    out : ndarray of float, shape (2 * n_valid,), optional
        Where to write the slopes.

    Returns
    -------
    ndarray of float, shape (2 * n_valid,)
        Slopes in rad, [sx..., sy...]; ``out`` if given.

    Raises
    ------
    ValueError
        If ``phi_grid`` does not have the corner grid's shape.
    """
    v = _valid(valid)
    p = np.asarray(phi_grid, dtype=float)
    if p.shape != (v.shape[0] + 1, v.shape[1] + 1):
        raise ValueError(f"phi_grid must be {(v.shape[0] + 1, v.shape[1] + 1)}, got {p.shape}")
    tl, tr, bl, br = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]
    nv = int(v.sum())
    if out is None:
        out = np.empty(2 * nv)
    out[:nv] = ((tr + br) - (tl + bl))[v] / (2.0 * d)
    out[nv:] = ((bl + br) - (tl + tr))[v] / (2.0 * d)
    return out


def diagonal_edges(valid):
    """Return the two measured diagonals of every valid cell, as corner-vector index pairs.

    The Fried slopes measure φ[head] − φ[tail] = d·(sx + sy) on the first set and d·(sx − sy) on the
    second.

    Parameters
    ----------
    valid : array_like of bool, shape (n_sub_y, n_sub_x)
        Sub-aperture mask.

    Returns
    -------
    tail : ndarray of int64, shape (2 * n_valid,)
        Corner index of each edge's tail: tl of the valid cells (row-major), then bl.
    head : ndarray of int64, shape (2 * n_valid,)
        Corner index of each edge's head: br of the valid cells (row-major), then tr.
    """
    tl, tr, bl, br = _cell_corners(valid)
    return np.concatenate([tl, bl]), np.concatenate([br, tr])


def null_space_labels(valid):
    """Label the connected components of the Fried diagonal-edge graph (the null space of G).

    G φ = 0 exactly when φ is constant on every component. For a connected pupil
    n_components = 2 (the even and odd sub-lattices: piston and waffle).

    Parameters
    ----------
    valid : array_like of bool, shape (n_sub_y, n_sub_x)
        Sub-aperture mask.

    Returns
    -------
    labels : ndarray of int32, shape (n_act,)
        Component of each active corner, in [0, n_components).
    n_components : int
        Number of components.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    tail, head = diagonal_edges(valid)
    n_act = int(active_corner_mask(valid).sum())
    adj = sp.coo_matrix((np.ones(tail.size), (tail, head)), shape=(n_act, n_act)).tocsr()
    n, labels = connected_components(adj, directed=False)
    return labels.astype(np.int32), int(n)


def null_space_basis(valid) -> np.ndarray:
    """Return an orthonormal basis of the null space of G.

    Parameters
    ----------
    valid : array_like of bool, shape (n_sub_y, n_sub_x)
        Sub-aperture mask.

    Returns
    -------
    ndarray of float, shape (n_act, n_components)
        Column k is the indicator of component k divided by √(its size).
    """
    labels, n = null_space_labels(valid)
    z = np.zeros((labels.size, n))
    z[np.arange(labels.size), labels] = 1.0
    return z / np.sqrt(z.sum(axis=0))


def remove_null_space(phi, labels, n_components: int, out=None) -> np.ndarray:
    """Project out the Fried null space: subtract the mean of φ on every component.

    The components are piston, waffle and islands. This is the orthogonal projection onto range(Gᵀ).

    Parameters
    ----------
    phi : array_like of float, shape (n_act,) or (n_act, k)
        Corner OPD in metres.
    labels : ndarray of int, shape (n_act,)
        Component labels, from :func:`null_space_labels`.
    n_components : int
        Number of components, from :func:`null_space_labels`.
    out : ndarray of float, optional
        Where to write the result, same shape as ``phi`` (may be ``phi``).

    Returns
    -------
    ndarray of float, same shape as ``phi``
        The minimum-norm representative, metres; ``out`` if given.
    """
    phi = np.asarray(phi, dtype=float)
    if out is None:
        out = np.empty_like(phi)
    counts = np.bincount(labels, minlength=n_components).astype(float)
    if phi.ndim == 1:
        means = np.bincount(labels, weights=phi, minlength=n_components) / counts
        np.subtract(phi, means[labels], out=out)
    else:
        sums = np.zeros((n_components, phi.shape[1]))
        np.add.at(sums, labels, phi)
        np.subtract(phi, (sums / counts[:, None])[labels], out=out)
    return out


def waffle_mode(valid, normalise: bool = False) -> np.ndarray:
    """Return the global Fried waffle on the active corners.

    G · waffle = 0 exactly, for any mask.

    Parameters
    ----------
    valid : array_like of bool, shape (n_sub_y, n_sub_x)
        Sub-aperture mask.
    normalise : bool, default False
        Scale the vector to unit Euclidean norm.

    Returns
    -------
    ndarray of float, shape (n_act,)
        Values (−1)^(a+b) at corner (a, b), metres per unit amplitude (or normalised).
    """
    m = active_corner_mask(valid)
    a, b = np.nonzero(m)
    w = np.where((a + b) % 2 == 0, 1.0, -1.0)
    if normalise:
        w /= np.sqrt(w.size)
    return w


def corners_to_grid(vec, valid, fill: float = 0.0, out=None) -> np.ndarray:
    """Scatter a corner vector onto the corner grid.

    Parameters
    ----------
    vec : array_like of float, shape (n_act,)
        Corner values (OPD in metres).
    valid : array_like of bool, shape (n_sub_y, n_sub_x)
        Sub-aperture mask.
    fill : float, default 0.0
        Value at the inactive corners.
    out : ndarray of float, shape (n_sub_y + 1, n_sub_x + 1), optional
        Where to write the grid.

    Returns
    -------
    ndarray of float, shape (n_sub_y + 1, n_sub_x + 1)
        The grid; ``out`` if given.
    """
    m = active_corner_mask(valid)
    if out is None:
        out = np.empty(m.shape)
    out.fill(fill)
    out[m] = vec
    return out


def grid_to_corners(grid, valid) -> np.ndarray:
    """Gather the active corners of a corner grid into a vector (row-major).

    Parameters
    ----------
    grid : array_like, shape (n_sub_y + 1, n_sub_x + 1)
        Corner grid (OPD in metres).
    valid : array_like of bool, shape (n_sub_y, n_sub_x)
        Sub-aperture mask.

    Returns
    -------
    ndarray, shape (n_act,)
        The active corners' values.
    """
    return np.asarray(grid)[active_corner_mask(valid)]


def circular_valid_mask(n_sub: int, obscuration: float = 0.0, min_fill: float = 0.5, oversample: int = 8) -> np.ndarray:
    """Return the valid sub-apertures of a circular (annular) pupil inscribed in n_sub × n_sub.

    A sub-aperture is valid when the fraction of its area inside the annulus obscuration·R ≤ r ≤ R
    (R = n_sub/2 sub-aperture pitches) is ≥ ``min_fill``, estimated on oversample² points per
    sub-aperture. A convenience for tests and benches; the WFS owns the authoritative mask.

    Parameters
    ----------
    n_sub : int
        Sub-apertures across the pupil.
    obscuration : float, default 0.0
        Central obscuration as a fraction of the pupil diameter.
    min_fill : float, default 0.5
        Smallest illuminated fraction of a valid sub-aperture's area.
    oversample : int, default 8
        Sample points per sub-aperture and axis.

    Returns
    -------
    ndarray of bool, shape (n_sub, n_sub)
        The valid mask.
    """
    q = (np.arange(n_sub * oversample) + 0.5) / oversample - n_sub / 2.0
    r = np.hypot(q[:, None], q[None, :])
    inside = (r <= n_sub / 2.0) & (r >= obscuration * n_sub / 2.0)
    fill = inside.reshape(n_sub, oversample, n_sub, oversample).mean(axis=(1, 3))
    return fill >= min_fill
