"""Batched solves of the small normal equations of many fits at once.

The matrices are ``(groups, p, p)`` with ``p`` a handful of parameters, so the loops here
run over ``p`` while every operation is vectorised over the groups. A group whose matrix is
numerically rank deficient is flagged, never allowed to fail the others.
"""

from __future__ import annotations

import numpy as np

__all__ = ["RANK_TOLERANCE", "solve_spd", "solve_general", "inverse_spd"]

RANK_TOLERANCE = 1e-10
"""Smallest relative Cholesky pivot (of the unit-diagonal scaled matrix) accepted as full rank.

A pivot ``d_j`` of the scaled Gram matrix is the squared sine of the angle between
regressor column ``j`` and the span of the previous ones; below this the columns are
collinear to about 1e-5 rad and the data does not determine the parameters.
"""


def _scaled_cholesky(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cholesky factor of ``D^{-1} A D^{-1}`` (unit diagonal), with ``D = sqrt(diag A)``."""
    g, p, _ = a.shape
    diag = np.einsum("gii->gi", a)
    ok = np.all(diag > 0, axis=1) & np.all(np.isfinite(a), axis=(1, 2))
    scale = np.sqrt(np.where(diag > 0, diag, 1.0))
    s = a / (scale[:, :, None] * scale[:, None, :])
    s[~ok] = np.eye(p)
    lower = np.zeros_like(s)
    min_pivot = np.full(g, np.inf)
    for j in range(p):
        d = s[:, j, j] - np.einsum("gk,gk->g", lower[:, j, :j], lower[:, j, :j])
        min_pivot = np.minimum(min_pivot, d)
        good = d > RANK_TOLERANCE
        ok &= good
        d = np.where(good, d, 1.0)
        root = np.sqrt(d)
        lower[:, j, j] = root
        if j + 1 < p:
            col = s[:, j + 1:, j] - np.einsum("gik,gk->gi", lower[:, j + 1:, :j], lower[:, j, :j])
            lower[:, j + 1:, j] = col / root[:, None]
    min_pivot[~ok & ~np.isfinite(min_pivot)] = 0.0
    return lower, scale, ok, min_pivot


def _cholesky_solve(lower: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    g, p, _ = lower.shape
    z = np.empty_like(rhs)
    for i in range(p):
        z[:, i] = (rhs[:, i] - np.einsum("gk,gk...->g...", lower[:, i, :i], z[:, :i])) \
            / (lower[:, i, i] if rhs.ndim == 2 else lower[:, i, i][:, None])
    x = np.empty_like(rhs)
    for i in range(p - 1, -1, -1):
        x[:, i] = (z[:, i] - np.einsum("gk,gk...->g...", lower[:, i + 1:, i], x[:, i + 1:])) \
            / (lower[:, i, i] if rhs.ndim == 2 else lower[:, i, i][:, None])
    return x


def solve_spd(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solve ``A x = b`` for symmetric positive (semi)definite ``A``, batched.

    Parameters
    ----------
    a : ndarray, shape (groups, p, p)
    b : ndarray, shape (groups, p) or (groups, p, m)

    Returns
    -------
    x : ndarray, shape of ``b`` (NaN where not ``ok``)
    ok : ndarray of bool, shape (groups,)
        Full numerical rank (every scaled pivot > :data:`RANK_TOLERANCE`).
    min_pivot : ndarray, shape (groups,)
        Smallest scaled pivot (≈ 1 / condition number).
    """
    lower, scale, ok, min_pivot = _scaled_cholesky(a)
    sb = b / (scale if b.ndim == 2 else scale[:, :, None])
    x = _cholesky_solve(lower, sb)
    x = x / (scale if b.ndim == 2 else scale[:, :, None])
    x[~ok] = np.nan
    return x, ok, min_pivot


def inverse_spd(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of each symmetric positive definite ``(p, p)`` matrix; NaN where singular."""
    g, p, _ = a.shape
    eye = np.broadcast_to(np.eye(p), (g, p, p)).copy()
    inv, ok, _ = solve_spd(a, eye)
    inv = 0.5 * (inv + np.swapaxes(inv, 1, 2))
    return inv, ok


def solve_general(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve square ``A x = b`` per group (IV normal equations); flag ill-conditioned groups.

    Returns
    -------
    x : ndarray, shape of ``b`` (NaN where not ``ok``)
    ok : ndarray of bool
        Reciprocal condition number of the row/column-equilibrated matrix > ``RANK_TOLERANCE``.
    """
    g, p, _ = a.shape
    ok = np.all(np.isfinite(a), axis=(1, 2)) & np.all(np.isfinite(b), axis=tuple(range(1, b.ndim)))
    r = np.sqrt(np.max(np.abs(a), axis=2))
    c = np.sqrt(np.max(np.abs(a), axis=1))
    ok &= np.all(r > 0, axis=1) & np.all(c > 0, axis=1)
    r = np.where(r > 0, r, 1.0)
    c = np.where(c > 0, c, 1.0)
    s = a / (r[:, :, None] * c[:, None, :])
    s[~ok] = np.eye(p)
    sv = np.linalg.svd(s, compute_uv=False)
    ok &= sv[:, -1] > RANK_TOLERANCE * sv[:, 0]
    s[~ok] = np.eye(p)
    sb = b / (r if b.ndim == 2 else r[:, :, None])
    sb = np.where(ok.reshape((-1,) + (1,) * (b.ndim - 1)), sb, 0.0)
    x = np.linalg.solve(s, sb[..., None])[..., 0] if b.ndim == 2 else np.linalg.solve(s, sb)
    x = x / (c if b.ndim == 2 else c[:, :, None])
    x[~ok] = np.nan
    return x, ok
