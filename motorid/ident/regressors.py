"""ARX regressors ``φ_k = [−y_{k−1} … −y_{k−na}, u_{k−nk} … u_{k−nk−nb+1}]`` and their sums.

Rows start at ``k0 = max(na, nk + nb − 1)`` in every experiment, where all lags exist, so a
row never reaches into a neighbouring experiment. Signals are ``(groups, experiments, n)``;
sums run over experiments and rows of a group.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.sparse import csr_matrix

from motorid.ident.experiment import Orders

__all__ = ["lag_stack", "cross_sums", "regressor_matrix", "Column",
           "arx_columns", "lagged_products", "packed_index", "window_plan", "gram_rows"]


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


Column = tuple[int, int, float]
"""A regressor column: (signal index, lag, sign) — the column is ``sign · signal[k − lag]``."""


def arx_columns(orders: Orders, y: int, u: int, target: int | None = None) -> list[Column]:
    """Columns ``[t_k], −y_{k−1} … −y_{k−na}, u_{k−nk} … u_{k−nk−nb+1}`` by signal index."""
    cols: list[Column] = [] if target is None else [(target, 0, 1.0)]
    cols += [(y, i, -1.0) for i in range(1, orders.na + 1)]
    cols += [(u, lag, 1.0) for lag in range(orders.nk, orders.nk + orders.nb)]
    return cols


def _lagged_sum(a: np.ndarray, b: np.ndarray, d: int, sample_major: bool,
                out: np.ndarray | None = None) -> np.ndarray:
    """``Σ_e Σ_m a[m + d] b[m]`` per group (BLAS dot for a single record)."""
    if sample_major:
        n = a.shape[0]
        if a.shape[1] == 1 and a.shape[2] == 1:
            value = np.array([np.dot(a[d:, 0, 0], b[: n - d, 0, 0])])
            if out is None:
                return value
            out[...] = value
            return out
        return np.einsum("kge,kge->g", a[d:], b[: n - d], out=out)
    n = a.shape[-1]
    if a.shape[0] == 1 and a.shape[1] == 1:
        value = np.array([np.dot(a[0, 0, d:], b[0, 0, : n - d])])
        if out is None:
            return value
        out[...] = value
        return out
    if a.shape[1] == 1:
        return np.einsum("gk,gk->g", a[:, 0, d:], b[:, 0, : n - d], out=out)
    return np.einsum("gek,gek->g", a[..., d:], b[..., : n - d], out=out)


@lru_cache(maxsize=256)
def _plan(rows: tuple[Column, ...], cols: tuple[Column, ...],
          k0: int) -> tuple[list, list, csr_matrix]:
    """Which sums make up every entry: full lagged sums, minus products of edge samples.

    Entry ``(r, c)`` is ``Σ_{k=k0}^{n−1} r_k c_k``. With ``la ≤ lb`` the lags of its two
    columns and ``d = lb − la``, it equals the full sum ``Σ_{m=0}^{n−1−d} a[m+d] b[m]`` minus
    the ``k0 − lb`` terms before the window and the ``la`` terms after it; those lie among
    the first and last ``k0`` samples.

    Returns
    -------
    full : list of (a, b, d)
    edge : list of (end, a, ia, b, ib)
        ``end`` 0 for the first ``k0`` samples, 1 for the last ``k0`` (index within them).
    coefficients : scipy.sparse.csr_matrix, shape (len(rows) · len(cols), len(full) + len(edge))
    """
    full: dict[tuple[int, int, int], int] = {}
    edge: dict[tuple, int] = {}
    entries = []
    for ci, li, si in rows:
        for cj, lj, sj in cols:
            (ca, la), (cb, lb) = ((ci, li), (cj, lj)) if lj >= li else ((cj, lj), (ci, li))
            d = lb - la
            key = (min(ca, cb), max(ca, cb), 0) if d == 0 else (ca, cb, d)
            terms = [(full.setdefault(key, len(full)), 1.0)]
            pairs = [(0, ca, m + d, cb, m) for m in range(k0 - lb)]
            pairs += [(1, ca, k0 - la + t, cb, k0 - lb + t) for t in range(la)]
            for end, a, ia, b, ib in pairs:
                ekey = (end, *sorted(((a, ia), (b, ib))))
                terms.append((edge.setdefault(ekey, len(edge)), -1.0, "edge"))
            entries.append((si * sj, terms))
    coef = np.zeros((len(entries), len(full) + len(edge)))
    for e, (sign, terms) in enumerate(entries):
        for term in terms:
            col = term[0] + (len(full) if len(term) == 3 else 0)
            coef[e, col] += sign * term[1]
    full_keys = sorted(full, key=full.get)
    edge_keys = [(k[0], k[1][0], k[1][1], k[2][0], k[2][1]) for k in sorted(edge, key=edge.get)]
    return full_keys, edge_keys, csr_matrix(coef)


def lagged_products(signals: list[np.ndarray], rows: list[Column], cols: list[Column],
                    first_row: int, out: np.ndarray | None = None,
                    sample_major: bool = False) -> np.ndarray:
    """``Σ_e Σ_{k=k0}^{n−1} r_k c_k`` for every pair of columns, per group.

    Every entry is a lagged product sum of two signals; entries sharing the signals and the
    lag difference share one full-length sum, from which only the samples outside the row
    window (all within the first and last ``k0`` samples) are subtracted (see
    :func:`_plan`). The entries are then one small matrix product away from those sums.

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
    full_keys, edge_keys, coef = _plan(tuple(rows), tuple(cols), k0)
    step = g if sample_major else max(1, min(g, 2**16 // max(1, e * n)))
    for s in range(0, g, step):
        if sample_major:
            sig = signals
            ends = ([x[:k0] for x in sig], [x[n - k0:] for x in sig])
        else:
            sig = [x[s:s + step] for x in signals]
            ends = ([np.ascontiguousarray(np.moveaxis(x[..., :k0], -1, 0)) for x in sig],
                    [np.ascontiguousarray(np.moveaxis(x[..., n - k0:], -1, 0)) for x in sig])
        gc = sig[0].shape[1] if sample_major else sig[0].shape[0]
        terms = np.empty((len(full_keys) + len(edge_keys), gc))
        for t, (a, b, d) in enumerate(full_keys):
            _lagged_sum(sig[a], sig[b], d, sample_major, out=terms[t])
        for t, (end, a, ia, b, ib) in enumerate(edge_keys, start=len(full_keys)):
            xa, xb = ends[end][a][ia], ends[end][b][ib]
            if xa.shape[1] == 1:
                np.multiply(xa[:, 0], xb[:, 0], out=terms[t])
            else:
                terms[t] = np.einsum("ge,ge->g", xa, xb)
        out[:, :, s:s + step] += (coef @ terms).reshape(len(rows), len(cols), gc)
    return out


def packed_index(i: int, j: int) -> int:
    """Position of entry ``(i, j)`` of a symmetric matrix in its packed lower triangle,
    stored row by row (``(0, 0), (1, 0), (1, 1), (2, 0) …``)."""
    if j > i:
        i, j = j, i
    return i * (i + 1) // 2 + j


@lru_cache(maxsize=64)
def window_plan(cols: tuple[Column, ...], first_row: int,
                n: int) -> tuple[tuple[tuple[int, int, int, tuple[int, ...]], ...], np.ndarray]:
    """How each packed Gram entry of ``cols`` (see :func:`packed_index`) sums one record.

    Entry ``(i, j)`` is ``Σ_{k=k0}^{n−1} s_i s_j a[k − l_a] b[k − l_b]``; with ``l_a ≤ l_b``,
    ``d = l_b − l_a`` and ``m = k − l_b`` it is the product ``a[m + d] b[m]`` summed over the
    window ``k0 − l_b ≤ m ≤ n − 1 − l_b``. Entries sharing ``(a, b, d)`` share one product.

    Returns
    -------
    products : tuple of (a, b, d, entries)
        Signal indices, lag difference and the packed entries that sum this product.
    weights : ndarray, shape (entries, n)
        ``s_i s_j`` on the entry's window, 0 elsewhere (one row per packed entry).
    """
    q = len(cols)
    weights = np.zeros((q * (q + 1) // 2, n))
    products: dict[tuple[int, int, int], list[int]] = {}
    for i in range(q):
        for j in range(i + 1):
            (ca, la, sa), (cb, lb, sb) = sorted((cols[i], cols[j]), key=lambda c: c[1])
            d = lb - la
            key = (min(ca, cb), max(ca, cb), 0) if d == 0 else (ca, cb, d)
            e = packed_index(i, j)
            products.setdefault(key, []).append(e)
            weights[e, first_row - lb: n - lb] = sa * sb
    weights.setflags(write=False)           # cached and shared between threads
    return tuple((a, b, d, tuple(es)) for (a, b, d), es in products.items()), weights


def gram_rows(signals: list[np.ndarray], cols: list[Column], first_row: int,
              out: np.ndarray, scratch: np.ndarray) -> np.ndarray:
    """Packed Gram entries of ``cols`` (:func:`packed_index`) for every record of ``signals``.

    Each distinct lagged product ``a[m + d] b[m]`` of the chunk is one contiguous multiply of
    the flattened records (a product that pairs the end of one record with the start of the
    next lands outside every window); a matrix–vector product with the 0/±1 window weights
    of :func:`window_plan` then sums it, per entry, over the rows of each record.

    Parameters
    ----------
    signals : list of ndarray, each (records, n)
    cols : list of Column
    first_row : int
        ``k0``; every lag must be ≤ ``k0``.
    out : ndarray, shape (entries, records)
        Each row contiguous (a column slice of a larger entry-major array is fine).
    scratch : ndarray, shape (≥ records · n,)
        Work space for one product (a larger one is made when the padded rows need it).

    Returns
    -------
    out

    Notes
    -----
    A non-finite product outside the windows (overflow across a record boundary) still
    reaches the sums of its record as NaN; callers re-check records whose solution fails.
    """
    m, n = signals[0].shape
    size = m * n
    flat = [np.ascontiguousarray(x).reshape(size) for x in signals]
    products, weights = window_plan(tuple(cols), first_row, n)
    # BLAS sums a row of the matrix–vector product the same way wherever the row sits only
    # when the row count is a multiple of its kernel's block: pad with zero rows, so that a
    # record's fit does not depend on the other records of its batch
    rows_padded = -(-m // ROW_BLOCK) * ROW_BLOCK
    if len(scratch) < rows_padded * n:
        scratch = np.empty(rows_padded * n)
    prod = scratch[:size]
    rows = scratch[:rows_padded * n].reshape(rows_padded, n)
    rows[m:] = 0.0
    sums = out if rows_padded == m else np.empty((out.shape[0], rows_padded))
    for a, b, d, entries in products:
        np.multiply(flat[a][d:], flat[b][: size - d], out=prod[: size - d])
        if d:
            prod[size - d:] = 0.0
        for e in entries:
            np.dot(rows, weights[e], out=sums[e])
    if sums is not out:
        out[...] = sums[:, :m]
    return out


ROW_BLOCK = 16
"""Rows of the window sums are padded to a multiple of this (see :func:`gram_rows`)."""


def cross_sums(z_y: np.ndarray, z_u: np.ndarray, y: np.ndarray, u: np.ndarray,
               orders: Orders, target: np.ndarray | None = None) -> np.ndarray:
    """``Σ ζ_k [φ_k, t_k]ᵀ`` per group over experiments and rows.

    ``ζ`` are the lag columns of ``(z_y, z_u)`` (instruments), ``φ`` those of ``(y, u)``,
    ``t`` the target (default ``y`` at lag 0). Signals are sample-major
    ``(n, groups, experiments)``. Returns shape ``(groups, p, p + 1)``.
    """
    t = y if target is None else target
    signals: list[np.ndarray] = []

    def index(x: np.ndarray) -> int:
        for i, known in enumerate(signals):
            if known is x:
                return i
        signals.append(x)
        return len(signals) - 1

    zy, zu, yy, uu, tt = (index(x) for x in (z_y, z_u, y, u, t))
    rows = arx_columns(orders, zy, zu)
    cols = arx_columns(orders, yy, uu) + [(tt, 0, 1.0)]
    return np.moveaxis(lagged_products(signals, rows, cols, orders.first_row,
                                       sample_major=True), -1, 0)
