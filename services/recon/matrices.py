"""Control matrices from a measured interaction matrix (pure numpy, no I/O).

D: interaction matrix, (n_slopes, n_commands): slopes (rad) per unit command (m of stroke), i.e. rad/m
(any consistent units work). R: control matrix, (n_commands, n_slopes), in the inverse units (m/rad),
so that Δ = R·s is the command-space estimate of the error that produced slopes s (D·Δ ≈ s). With the
:class:`~services.recon.controller.Integrator` convention c ← c − g·Δ this closes the loop whatever the
DM's sign convention, because D was measured through the real DM.

All functions take an optional precomputed thin SVD ``svd=(U, sv, Vt)`` of D (from
:func:`svd_interaction_matrix`) so that the report and several truncations share one decomposition
(the SVD is the cost: O(n_slopes · n_commands²), ≈ 1–3 s for 40 × 40 sub-apertures on 2 cores).
"""

from __future__ import annotations

import numpy as np

__all__ = ["svd_interaction_matrix", "control_matrix_tsvd", "control_matrix_tikhonov", "interaction_matrix_report"]


def svd_interaction_matrix(D):
    """Compute the thin SVD of an interaction matrix.

    Parameters
    ----------
    D : array_like of float, shape (n_slopes, n_commands)
        Interaction matrix, slopes (rad) per unit command (m).

    Returns
    -------
    U : ndarray of float, shape (n_slopes, k)
        Left singular vectors, k = min(n_slopes, n_commands).
    sv : ndarray of float, shape (k,)
        Singular values, descending (D's units).
    Vt : ndarray of float, shape (k, n_commands)
        Right singular vectors.

    Raises
    ------
    ValueError
        If ``D`` is not 2-D.
    """
    D = np.asarray(D, dtype=float)
    if D.ndim != 2:
        raise ValueError("D must be 2-D (n_slopes, n_commands)")
    return np.linalg.svd(D, full_matrices=False)


def _svd(D, svd):
    return svd_interaction_matrix(D) if svd is None else svd


def control_matrix_tsvd(D, n_truncate: int | None = None, rcond: float | None = None, svd=None):
    """Compute the truncated-SVD pseudo-inverse R = V_k diag(1/s_k) U_kᵀ.

    Both ``n_truncate`` and ``rcond`` given → both rules apply (the stricter wins). Neither → drop
    only s < max(D.shape)·eps·s_max (numerical rank, as numpy.linalg.pinv). On the kept subspace
    D·R·D = D (exactly, to rounding, when nothing above the threshold is dropped) and R·D = V_k V_kᵀ,
    the projector onto the kept modes.

    Parameters
    ----------
    D : array_like of float, shape (n_slopes, n_commands)
        Interaction matrix, slopes (rad) per unit command (m).
    n_truncate : int, optional
        Drop this many of the *smallest* singular values (of the min(n_slopes, n_commands) there are).
    rcond : float, optional
        Also drop the singular values s < rcond·s_max (dimensionless, relative).
    svd : tuple of ndarray, optional
        Precomputed thin SVD ``(U, sv, Vt)`` of D, from :func:`svd_interaction_matrix`.

    Returns
    -------
    R : ndarray of float, shape (n_commands, n_slopes)
        Control matrix, m/rad.
    n_kept : int
        Number of singular values kept.

    Raises
    ------
    ValueError
        If ``n_truncate`` is outside [0, min(n_slopes, n_commands)].
    """
    U, sv, Vt = _svd(D, svd)
    k = sv.size
    smax = sv[0] if k else 0.0
    keep = np.ones(k, dtype=bool)
    if rcond is None and n_truncate is None:
        rcond = max(np.shape(D)) * np.finfo(float).eps
    if rcond is not None:
        keep &= sv >= rcond * smax
    if n_truncate is not None:
        if not 0 <= n_truncate <= k:
            raise ValueError(f"n_truncate must be in [0, {k}]")
        keep[k - n_truncate :] = False
    keep &= sv > 0
    n_kept = int(keep.sum())
    inv = np.zeros(k)
    inv[keep] = 1.0 / sv[keep]
    R = (Vt.T * inv) @ U.T
    return R, n_kept


def control_matrix_tikhonov(D, alpha: float, svd=None) -> np.ndarray:
    """Compute the Tikhonov (ridge) control matrix R = (DᵀD + λ² I)⁻¹ Dᵀ with λ = alpha·s_max.

    Computed from the SVD as V diag(s/(s² + λ²)) Uᵀ (numerically stable; modes with s ≫ λ are
    inverted as 1/s, those with s ≪ λ are damped as s/λ²).

    Parameters
    ----------
    D : array_like of float, shape (n_slopes, n_commands)
        Interaction matrix, slopes (rad) per unit command (m).
    alpha : float
        Regularisation, dimensionless, relative to s_max; 0 gives the pseudo-inverse (zero
        singular values → 0).
    svd : tuple of ndarray, optional
        Precomputed thin SVD ``(U, sv, Vt)`` of D, from :func:`svd_interaction_matrix`.

    Returns
    -------
    ndarray of float, shape (n_commands, n_slopes)
        Control matrix R, m/rad.

    Raises
    ------
    ValueError
        If ``alpha`` < 0.
    """
    if alpha < 0:
        raise ValueError("alpha must be ≥ 0")
    U, sv, Vt = _svd(D, svd)
    lam2 = (alpha * (sv[0] if sv.size else 0.0)) ** 2
    den = sv**2 + lam2
    filt = np.divide(sv, den, out=np.zeros_like(sv), where=den > 0)
    return (Vt.T * filt) @ U.T


def interaction_matrix_report(D, rconds=(1e-1, 1e-2, 1e-3, 1e-4, 1e-6), svd=None, weak_column=1e-3) -> dict:
    """Make a cheap quality report of an interaction matrix.

    Uses singular values only (no U, V) unless ``svd`` is given.

    Parameters
    ----------
    D : array_like of float, shape (n_slopes, n_commands)
        Interaction matrix, slopes (rad) per unit command (m).
    rconds : sequence of float, default (1e-1, 1e-2, 1e-3, 1e-4, 1e-6)
        Relative thresholds at which to count the singular values (``rank_at_rcond``).
    svd : tuple of ndarray, optional
        Precomputed thin SVD ``(U, sv, Vt)`` of D, from :func:`svd_interaction_matrix`.
    weak_column : float, default 1e-3
        A column whose norm is below ``weak_column`` × the median column norm is a weak actuator.

    Returns
    -------
    dict
        ``shape``; ``singular_values`` (k,) descending (D's units); ``s_max``, ``s_min``;
        ``condition_number`` s_max/s_min (inf if s_min = 0); ``numerical_rank``
        (s > max(shape)·eps·s_max); ``rank_at_rcond`` {rcond: number of s ≥ rcond·s_max};
        ``column_norms`` (n_commands,) (actuator response, slope units per command unit) and
        ``weak_actuators`` (indices with column norm below ``weak_column`` × median: dead / unseen
        actuators); ``dead_slopes`` (rows with zero response).
    """
    D = np.asarray(D, dtype=float)
    sv = np.linalg.svd(D, compute_uv=False) if svd is None else svd[1]
    smax = float(sv[0]) if sv.size else 0.0
    smin = float(sv[-1]) if sv.size else 0.0
    cn = np.linalg.norm(D, axis=0)
    rn = np.linalg.norm(D, axis=1)
    med = float(np.median(cn)) if cn.size else 0.0
    return dict(
        shape=D.shape,
        singular_values=sv,
        s_max=smax,
        s_min=smin,
        condition_number=(smax / smin) if smin > 0 else float("inf"),
        numerical_rank=int(np.sum(sv > max(D.shape) * np.finfo(float).eps * smax)),
        rank_at_rcond={float(r): int(np.sum(sv >= r * smax)) for r in rconds},
        column_norms=cn,
        weak_actuators=np.flatnonzero(cn < weak_column * med),
        dead_slopes=np.flatnonzero(rn == 0),
    )
