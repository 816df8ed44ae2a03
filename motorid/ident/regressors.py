"""ARX regressors ``φ_k = [−y_{k−1} … −y_{k−na}, u_{k−nk} … u_{k−nk−nb+1}]`` and their sums.

Rows start at ``k0 = max(na, nk + nb − 1)`` in every experiment, where all lags exist, so a
row never reaches into a neighbouring experiment. Signals are ``(groups, experiments, n)``;
sums run over experiments and rows of a group.
"""

from __future__ import annotations

import numpy as np

from motorid.ident.experiment import Orders

__all__ = ["lag_stack", "cross_sums", "regressor_matrix", "gram_chunk_size", "Column",
           "arx_columns", "lagged_products"]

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


Column = tuple[int, int, float]
"""A regressor column: (signal index, lag, sign) — the column is ``sign · signal[k − lag]``."""


def arx_columns(orders: Orders, y: int, u: int, target: int | None = None) -> list[Column]:
    """Columns ``[t_k], −y_{k−1} … −y_{k−na}, u_{k−nk} … u_{k−nk−nb+1}`` by signal index."""
    cols: list[Column] = [] if target is None else [(target, 0, 1.0)]
    cols += [(y, i, -1.0) for i in range(1, orders.na + 1)]
    cols += [(u, lag, 1.0) for lag in range(orders.nk, orders.nk + orders.nb)]
    return cols


def lagged_products(signals: list[np.ndarray], rows: list[Column], cols: list[Column],
                    first_row: int, out: np.ndarray | None = None,
                    sample_major: bool = False) -> np.ndarray:
    """``Σ_e Σ_{k=k0}^{n−1} r_k c_k`` for every pair of columns, per group.

    Every entry is a lagged product sum of two signals; entries sharing the signals and the
    lag difference share one full-length sum, from which only the samples outside the row
    window (all within the first and last ``k0`` samples) are subtracted.

    Parameters
    ----------
    signals : list of ndarray, each (groups, experiments, n)
        Or (n, groups, experiments) when ``sample_major``.
    rows, cols : list of Column
    first_row : int
        ``k0``; every lag must be ≤ ``k0``.
    out : ndarray, shape (len(rows), len(cols), groups), optional
        Accumulated into (``+=``) when given.

    Returns
    -------
    ndarray, shape (len(rows), len(cols), groups), entry-major.
    """
    if sample_major:
        n, g, e = signals[0].shape
    else:
        g, e, n = signals[0].shape
    k0 = first_row
    if out is None:
        out = np.zeros((len(rows), len(cols), g))
    symmetric = rows == cols
    step = g if sample_major else max(1, min(g, 2**17 // max(1, e * n)))
    for s in range(0, g, step):
        if sample_major:
            sig = signals
            head = [x[:k0] for x in sig]
            tail = [x[n - k0:] for x in sig]
        else:
            sig = [x[s:s + step] for x in signals]
            head = [np.ascontiguousarray(np.moveaxis(x[..., :k0], -1, 0)) for x in sig]
            tail = [np.ascontiguousarray(np.moveaxis(x[..., n - k0:], -1, 0)) for x in sig]
        full: dict[tuple[int, int, int], np.ndarray] = {}
        block = out[:, :, s:s + step]
        for i, (ci, li, si) in enumerate(rows):
            for j, (cj, lj, sj) in enumerate(cols):
                if symmetric and j < i:
                    block[i, j] = block[j, i]
                    continue
                (ca, la), (cb, lb) = ((ci, li), (cj, lj)) if lj >= li else ((cj, lj), (ci, li))
                d = lb - la
                key = (min(ca, cb), max(ca, cb), 0) if d == 0 else (ca, cb, d)
                if key not in full:
                    full[key] = (np.einsum("kge,kge->g", sig[ca][d:], sig[cb][: n - d])
                                 if sample_major else
                                 np.einsum("gek,gek->g", sig[ca][..., d:], sig[cb][..., : n - d]))
                total = full[key]
                lo = k0 - lb          # window m = lo … n−1−lb of m = 0 … n−1−d
                if lo > 0:
                    total = total - np.einsum("kge,kge->g", head[ca][d:d + lo], head[cb][:lo])
                if la > 0:
                    total = total - np.einsum("kge,kge->g", tail[ca][k0 - la:],
                                              tail[cb][k0 - lb: k0 - d])
                if si * sj > 0:
                    block[i, j] += total
                else:
                    block[i, j] -= total
    return out


def cross_sums(z_y: np.ndarray, z_u: np.ndarray, y: np.ndarray, u: np.ndarray,
               orders: Orders, target: np.ndarray | None = None) -> np.ndarray:
    """``Σ ζ_k [φ_k, t_k]ᵀ`` per group over experiments and rows.

    ``ζ`` are the lag columns of ``(z_y, z_u)`` (instruments), ``φ`` those of ``(y, u)``,
    ``t`` the target (default ``y`` at lag 0). Signals are sample-major
    ``(n, groups, experiments)``. Returns shape ``(groups, p, p + 1)``.
    """
    t = y if target is None else target
    signals = [z_y, z_u, y, u, t]
    rows = arx_columns(orders, 0, 1)
    cols = arx_columns(orders, 2, 3) + [(4, 0, 1.0)]
    if z_y is y and z_u is u:
        signals = [y, u, t]
        rows = arx_columns(orders, 0, 1)
        cols = rows + [(2, 0, 1.0)]
    return np.moveaxis(lagged_products(signals, rows, cols, orders.first_row,
                                       sample_major=True), -1, 0)
