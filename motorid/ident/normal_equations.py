"""Batched solves of the small normal equations of many fits at once.

The matrices are ``(groups, p, p)`` with ``p`` a handful of parameters, so the loops here
run over ``p`` while every operation is vectorised over the groups. A group whose matrix is
numerically rank deficient is flagged, never allowed to fail the others.
"""

from __future__ import annotations

import numpy as np

__all__ = ["RANK_TOLERANCE", "solve_spd", "solve_spd_entry_major", "solve_general",
           "inverse_spd", "least_squares_packed", "IV_RANK_TOLERANCE"]

RANK_TOLERANCE = 1e-10
"""Smallest relative Cholesky pivot (of the unit-diagonal scaled matrix) accepted as full rank.

A pivot ``d_j`` of the scaled Gram matrix is the squared sine of the angle between
regressor column ``j`` and the span of the previous ones; below this the columns are
collinear to about 1e-5 rad and the data does not determine the parameters.
"""


def _ldl(a: np.ndarray) -> tuple[list, list, np.ndarray, np.ndarray]:
    """``A = L D Lᵀ`` of every group of an entry-major ``a`` (shape ``(p, p, groups)``).

    ``lower[i][k]`` (``k < i``) and ``diag[j]`` are vectors over the groups. The pivot
    ``d_j / A_jj`` equals the pivot of the unit-diagonal scaled matrix, which is compared
    with :data:`RANK_TOLERANCE`.
    """
    p, _, g = a.shape
    ok = np.ones(g, dtype=bool)
    for i in range(p):
        ok &= a[i, i] > 0
    lower: list[list] = [[None] * p for _ in range(p)]
    diag: list = [None] * p
    min_pivot = np.full(g, np.inf)
    for j in range(p):
        # w[k] = L_jk d_k, reused for row j and the column below
        w = [lower[j][k] * diag[k] for k in range(j)]
        d = a[j, j].copy()
        for k in range(j):
            d -= lower[j][k] * w[k]
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = d / a[j, j]
        rel = np.where(np.isfinite(rel), rel, 0.0)
        min_pivot = np.minimum(min_pivot, rel)
        good = rel > RANK_TOLERANCE
        ok &= good
        d = np.where(good, d, 1.0)
        diag[j] = d
        inv_d = 1.0 / d
        for i in range(j + 1, p):
            col = a[i, j].copy()
            for k in range(j):
                col -= lower[i][k] * w[k]
            col *= inv_d
            lower[i][j] = col
    return lower, diag, ok, min_pivot


def _ldl_solve(lower: list, diag: list, rhs: list) -> list:
    """Solve ``L D Lᵀ x = rhs`` for vectors ``rhs[i]`` over the groups."""
    p = len(diag)
    z: list = [None] * p
    for i in range(p):
        acc = rhs[i].copy()
        for k in range(i):
            acc -= lower[i][k] * z[k]
        z[i] = acc
    x: list = [None] * p
    for i in range(p - 1, -1, -1):
        acc = z[i] / diag[i]
        for k in range(i + 1, p):
            acc -= lower[k][i] * x[k]
        x[i] = acc
    return x


def solve_spd_entry_major(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray]:
    """Solve ``A x = b`` per group for entry-major ``a`` (p, p, groups) and ``b`` (p, groups).

    Returns
    -------
    x : ndarray, shape (p, groups), NaN where not ``ok``
    ok : ndarray of bool, shape (groups,)
        Full numerical rank (every scaled pivot > :data:`RANK_TOLERANCE`).
    min_pivot : ndarray, shape (groups,)
        Smallest scaled pivot (≈ 1 / condition number).
    """
    p, _, g = a.shape
    x = np.empty((p, g))
    ok = np.empty(g, dtype=bool)
    min_pivot = np.empty(g)
    # chunks keep every temporary small (cache-resident, no fresh pages per operation)
    for s in range(0, g, _CHUNK):
        sl = slice(s, s + _CHUNK)
        ac, bc = a[:, :, sl], b[:, sl]
        # NaN/inf stay within their own group: they fail its pivot test or its solution
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            lower, diag, okc, mp = _ldl(ac)
            xc = np.array(_ldl_solve(lower, diag, list(bc)))
        okc &= np.isfinite(xc).all(axis=0)
        xc[:, ~okc] = np.nan
        x[:, sl], ok[sl], min_pivot[sl] = xc, okc, mp
    return x, ok, min_pivot


_CHUNK = 16384


def least_squares_packed(gram: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least squares from packed augmented Gram matrices, by LDLᵀ elementwise over groups.

    The factorisation of :func:`solve_spd_entry_major`, trimmed for throughput: failed
    pivots are not replaced and no smallest pivot is kept.

    Parameters
    ----------
    gram : ndarray, shape ((p + 1)(p + 2) / 2, groups)
        Lower triangle of ``Σ [t_k, φ_k][t_k, φ_k]ᵀ`` (target first) packed row by row
        (see :func:`motorid.ident.regressors.packed_index`), each entry a vector over the
        groups.

    Returns
    -------
    x : ndarray, shape (p, groups)
        Solution of ``A x = r``; meaningless where not ``ok``.
    rss : ndarray, shape (groups,)
        ``t·t − x·r``, the residual sum of squares (rounding may leave it slightly negative).
    ok : ndarray of bool, shape (groups,)
        Every pivot ``d_j > RANK_TOLERANCE · A_jj`` (the scaled-pivot test of
        :func:`solve_spd_entry_major`) and a finite ``rss``. Only a screen: a group that
        fails it is to be solved again by :func:`solve_spd_entry_major` for its reason.
    """
    p = int(round((np.sqrt(8 * gram.shape[0] + 1) - 1) / 2)) - 1

    def entry(i: int, j: int) -> np.ndarray:       # A (i, j ≥ 0) or r (j = −1)
        return gram[(i + 1) * (i + 2) // 2 + j + 1]

    lower: list[list] = [[None] * p for _ in range(p)]
    diag: list = [None] * p
    inv_diag: list = [None] * p
    ok = None
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for j in range(p):
            w = [lower[j][k] * diag[k] for k in range(j)]
            d = entry(j, j)
            for k in range(j):
                d = d - lower[j][k] * w[k] if k == 0 else np.subtract(d, lower[j][k] * w[k],
                                                                      out=d)
            good = d > RANK_TOLERANCE * entry(j, j)
            ok = good if ok is None else np.logical_and(ok, good, out=ok)
            diag[j] = d
            inv_diag[j] = inv = 1.0 / d
            for i in range(j + 1, p):
                col = entry(i, j)
                for k in range(j):
                    col = col - lower[i][k] * w[k] if k == 0 else np.subtract(
                        col, lower[i][k] * w[k], out=col)
                lower[i][j] = col * inv
        z: list = [None] * p
        for i in range(p):
            acc = entry(i, -1)
            for k in range(i):
                acc = acc - lower[i][k] * z[k] if k == 0 else np.subtract(
                    acc, lower[i][k] * z[k], out=acc)
            z[i] = acc
        x = np.empty((p, gram.shape[1]))
        for i in range(p - 1, -1, -1):
            acc = np.multiply(z[i], inv_diag[i], out=x[i])
            for k in range(i + 1, p):
                acc -= lower[k][i] * x[k]
        rss = gram[0] - x[0] * entry(0, -1)
        for i in range(1, p):
            rss -= x[i] * entry(i, -1)
    ok &= np.isfinite(rss)
    return x, rss, ok


def solve_spd(a: np.ndarray, b: np.ndarray, inverse: bool = False):
    """Solve ``A x = b`` for symmetric positive (semi)definite ``A``, batched.

    Parameters
    ----------
    a : ndarray, shape (groups, p, p)
    b : ndarray, shape (groups, p)
    inverse : bool
        Also return ``A⁻¹`` (from the same factorisation).

    Returns
    -------
    x : ndarray, shape of ``b`` (NaN where not ``ok``)
    ok : ndarray of bool, shape (groups,)
    min_pivot : ndarray, shape (groups,)
    inv : ndarray, shape (groups, p, p)
        Only when ``inverse`` is true (NaN where not ``ok``).
    """
    g, p, _ = a.shape
    at = np.ascontiguousarray(np.moveaxis(a, 0, -1))
    bt = np.ascontiguousarray(b.T)
    finite = np.isfinite(at).all(axis=(0, 1)) & np.isfinite(bt).all(axis=0)
    if not finite.all():
        at = np.where(finite, at, np.eye(p)[:, :, None])
        bt = np.where(finite, bt, 0.0)
    lower, diag, ok, min_pivot = _ldl(at)
    ok &= finite
    x = np.array(_ldl_solve(lower, diag, list(bt))).T.copy()
    x[~ok] = np.nan
    if not inverse:
        return x, ok, min_pivot
    inv = np.empty((p, p, g))
    zero = np.zeros(g)
    for j in range(p):
        e = [zero] * p
        e[j] = np.ones(g)
        col = _ldl_solve(lower, diag, e)
        for i in range(p):
            inv[i, j] = col[i]
    inv = np.moveaxis(inv, -1, 0)
    inv = 0.5 * (inv + np.swapaxes(inv, 1, 2))
    inv[~ok] = np.nan
    return x, ok, min_pivot, inv


def inverse_spd(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of each symmetric positive definite ``(p, p)`` matrix; NaN where singular."""
    g, p, _ = a.shape
    _, ok, _, inv = solve_spd(a, np.zeros((g, p)), inverse=True)
    return inv, ok


IV_RANK_TOLERANCE = 1e-13
"""Smallest ``|u_jj| / max |u_ii|`` of the LU factor of the equilibrated IV matrix accepted.

Below this (about 500 rounding errors) the instruments do not determine the parameters.
"""


def solve_general(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve square ``A x = b`` per group (IV normal equations); flag ill-conditioned groups.

    Gaussian elimination with partial pivoting on the row/column-equilibrated matrix,
    vectorised over the groups; a group whose smallest pivot is below
    :data:`IV_RANK_TOLERANCE` times its largest is flagged. (Where ``u`` and ``y`` differ in
    size by more than :data:`motorid.ident.estimate.SCALE_RATIO`, the estimators scale them
    to unit RMS before they form these matrices, so that what is left to equilibrate does
    not depend on the units of the signals.)

    Parameters
    ----------
    a : ndarray, shape (groups, p, p)
    b : ndarray, shape (groups, p)

    Returns
    -------
    x : ndarray, shape of ``b`` (NaN where not ``ok``)
    ok : ndarray of bool
    """
    g, p, _ = a.shape
    ok = np.isfinite(a).all(axis=(1, 2)) & np.isfinite(b).all(axis=1)
    absa = np.abs(np.where(ok[:, None, None], a, 1.0))
    r = np.sqrt(absa.max(axis=2))
    c = np.sqrt(absa.max(axis=1))
    ok &= (r > 0).all(axis=1) & (c > 0).all(axis=1)
    r = np.where(r > 0, r, 1.0)
    c = np.where(c > 0, c, 1.0)
    scaled = np.where(ok[:, None, None], a, np.eye(p)) / (r[:, :, None] * c[:, None, :])
    sb = np.where(ok[:, None], b, 0.0) / r
    # augmented, entry-major: m[i, j, g]
    m = np.ascontiguousarray(np.moveaxis(np.concatenate([scaled, sb[:, :, None]], axis=2),
                                         0, -1))
    groups = np.arange(g)
    pivots = np.empty((p, g))
    for j in range(p):
        piv = j + np.argmax(np.abs(m[j:, j]), axis=0)
        swap = piv != j
        if swap.any():
            gs = groups[swap]
            row_j = m[j][:, gs].copy()
            m[j][:, gs] = m[piv[swap], :, gs].T
            m[piv[swap], :, gs] = row_j.T
        d = m[j, j]
        pivots[j] = np.abs(d)
        d = np.where(d != 0, d, 1.0)
        for i in range(j + 1, p):
            f = m[i, j] / d
            m[i, j:] -= f * m[j, j:]
    ok &= pivots.min(axis=0) > IV_RANK_TOLERANCE * pivots.max(axis=0)
    x = np.empty((p, g))
    for i in range(p - 1, -1, -1):
        acc = m[i, p].copy()
        for k in range(i + 1, p):
            acc -= m[i, k] * x[k]
        x[i] = acc / np.where(m[i, i] != 0, m[i, i], 1.0)
    x = x.T / c
    x[~ok] = np.nan
    return x, ok
