"""ARX regressors ``φ_k = [−y_{k−1} … −y_{k−na}, u_{k−nk} … u_{k−nk−nb+1}]`` and their sums.

Rows start at ``k0 = max(na, nk + nb − 1)`` in every experiment, where all lags exist, so a
row never reaches into a neighbouring experiment. Signals are ``(groups, experiments, n)``;
sums run over experiments and rows of a group.
"""

from __future__ import annotations

import numpy as np

from motorid.ident.experiment import Orders

__all__ = ["lag_stack", "cross_sums", "regressor_matrix", "gram_chunk_size"]

_CHUNK_BYTES = 8 * 2**20


def lag_stack(y: np.ndarray, u: np.ndarray, orders: Orders, target: bool = False) -> np.ndarray:
    """Stack the regressor columns (and optionally the target ``y_k`` first).

    Parameters
    ----------
    y, u : ndarray, shape (groups, experiments, n)
        Output-like and input-like signals (``y`` enters negated).
    orders : Orders
    target : bool
        Put ``y_k`` itself as column 0.

    Returns
    -------
    ndarray, shape (groups, columns, experiments · rows), contiguous.
    """
    g, e, n = y.shape
    k0 = orders.first_row
    rows = n - k0
    cols = [y[..., k0:]] if target else []
    cols += [-y[..., k0 - i: n - i] for i in range(1, orders.na + 1)]
    cols += [u[..., k0 - lag: n - lag] for lag in range(orders.nk, orders.nk + orders.nb)]
    out = np.empty((g, len(cols), e, rows))
    for c, col in enumerate(cols):
        out[:, c] = col
    return out.reshape(g, len(cols), e * rows)


def regressor_matrix(y: np.ndarray, u: np.ndarray, orders: Orders) -> tuple[np.ndarray, np.ndarray]:
    """Regressor matrix ``Φ`` (rows × p) and target ``y_k`` of one 1-D record."""
    x = lag_stack(np.asarray(y, float)[None, None], np.asarray(u, float)[None, None], orders,
                  target=True)[0]
    return np.ascontiguousarray(x[1:].T), x[0].copy()


def gram_chunk_size(n_groups: int, columns: int, per_group: int) -> int:
    """Groups per chunk so that one stacked chunk stays near 8 MiB."""
    return max(1, min(n_groups, _CHUNK_BYTES // max(1, 8 * columns * per_group)))


def cross_sums(z_y: np.ndarray, z_u: np.ndarray, y: np.ndarray, u: np.ndarray,
               orders: Orders, target: np.ndarray | None = None) -> np.ndarray:
    """``Σ ζ_k [φ_k, t_k]ᵀ`` per group over experiments and rows.

    ``ζ`` are the lag columns of ``(z_y, z_u)`` (instruments), ``φ`` those of ``(y, u)``,
    ``t`` the target (default ``y`` at lag 0). Returns shape ``(groups, p, p + 1)``.
    """
    g, e, n = y.shape
    p = orders.n_params
    t = y if target is None else target
    out = np.empty((g, p, p + 1))
    step = gram_chunk_size(g, 2 * p + 1, e * (n - orders.first_row))
    for s in range(0, g, step):
        sl = slice(s, s + step)
        zeta = lag_stack(z_y[sl], z_u[sl], orders)
        phi = lag_stack(y[sl], u[sl], orders)
        k0 = orders.first_row
        tt = np.ascontiguousarray(t[sl][..., k0:]).reshape(phi.shape[0], 1, -1)
        out[sl, :, :p] = zeta @ np.swapaxes(phi, 1, 2)
        out[sl, :, p] = (zeta @ np.swapaxes(tt, 1, 2))[..., 0]
    return out
