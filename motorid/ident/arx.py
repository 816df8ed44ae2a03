"""ARX least squares: batched normal equations for many fits, LDLᵀ for one pooled fit.

``theta`` minimises ``Σ (y_k − φ_kᵀ θ)²`` over the rows of each group (see
:mod:`motorid.ident.regressors`). The batched path forms the augmented Gram matrix
``Σ [y_k, φ_k][y_k, φ_k]ᵀ`` of every group by lagged product sums and solves all groups at
once; the pooled path refines its normal-equation solution from the true residual.

Both paths screen the normal equations by their smallest scaled pivot; a fit that fails
the screen is solved again by QR and SVD of its column-scaled regressor matrix
(:func:`scaled_least_squares`), which is refused only when that matrix is numerically rank
deficient, with the collinear columns named.

One record per group (``fit_each``) takes a faster path: the records are processed in
tasks of at most :data:`TASK_GROUPS` whose intermediates stay in cache (Gram entries by
:func:`~motorid.ident.regressors.gram_rows`, solution by
:func:`~motorid.ident.normal_equations.least_squares_packed`), and the tasks are shared
by ``os.cpu_count()`` threads (:mod:`motorid.ident.threads`) for batches of at least
:data:`PARALLEL_MIN` records.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from motorid.ident import threads as _threads
from motorid.ident.errors import POOR_EXCITATION_HINT, PoorExcitation
from motorid.ident.experiment import Blocks, Orders
from motorid.ident.normal_equations import (
    RANK_TOLERANCE,
    inverse_spd,
    least_squares_packed,
    solve_spd_entry_major,
)
from motorid.ident.regressors import (
    ROW_BLOCK,
    arx_columns,
    gram_rows,
    lag_stack,
    lagged_products,
    packed_index,
)

__all__ = ["LinearFit", "augmented_gram", "least_squares_batch", "least_squares_pooled",
           "scaled_least_squares", "collinearity_reason", "regressor_names"]


@dataclass
class LinearFit:
    """Result of a (batched) linear estimate; every array has one row per group.

    ``converged`` and ``iterations`` describe the iterative estimators (a linear solve is
    converged after 0 iterations); ``nuisance`` counts the initial-state parameters
    estimated beside ``theta`` (they take degrees of freedom from the noise variance);
    ``reference`` is the one-step prediction-error variance of least squares on the same
    data, the noise estimate a fit's cost is compared with.
    """

    theta: np.ndarray          # (G, p), NaN where not ok
    ok: np.ndarray             # (G,)
    rss: np.ndarray            # (G,) residual sum of squares
    n_rows: np.ndarray         # (G,)
    covariance: np.ndarray | Callable[[], np.ndarray]   # (G, p, p), or computed on demand
    reason: np.ndarray         # (G,) object: failure reason or ""
    converged: np.ndarray | None = None     # (G,) bool; None: every group
    iterations: np.ndarray | None = None    # (G,) int; None: 0
    nuisance: np.ndarray | None = None      # (G,) int; None: 0
    reference: np.ndarray | None = None     # (G,) float; None: unknown

    def __post_init__(self) -> None:
        g = self.theta.shape[0]
        if self.converged is None:
            self.converged = np.ones(g, dtype=bool)
        if self.iterations is None:
            self.iterations = np.zeros(g, dtype=int)
        if self.nuisance is None:
            self.nuisance = np.zeros(g, dtype=int)
        if self.reference is None:
            self.reference = np.full(g, np.nan)

    @property
    def noise_variance(self) -> np.ndarray:
        dof = np.maximum(self.n_rows - self.theta.shape[1] - self.nuisance, 1)
        return self.rss / dof

    @property
    def loss(self) -> np.ndarray:
        return self.rss / np.maximum(self.n_rows, 1)


def augmented_gram(blocks_y: list[np.ndarray], blocks_u: list[np.ndarray],
                   orders: Orders) -> tuple[np.ndarray, np.ndarray]:
    """``Σ [y_k, φ_k][y_k, φ_k]ᵀ`` per group, summed over blocks; and the row counts.

    Returns
    -------
    gram : ndarray, shape (p + 1, p + 1, groups)
        Entry-major, so that each entry is a contiguous vector over the groups.
    rows : ndarray, shape (groups,)
    """
    g = blocks_y[0].shape[0]
    cols = arx_columns(orders, 0, 1, target=0)
    out = np.zeros((len(cols), len(cols), g))
    rows = 0
    for y, u in zip(blocks_y, blocks_u, strict=True):
        rows += y.shape[1] * (y.shape[2] - orders.first_row)
        lagged_products([y, u], cols, cols, orders.first_row, out=out)
    return out, np.full(g, rows)


def regressor_names(orders: Orders) -> list[str]:
    """Names of the regressor columns, ``−y(k−1) … u(k−nk) …``, in ``theta`` order."""
    return ([f"−y(k−{i})" for i in range(1, orders.na + 1)]
            + [f"u(k−{lag})" if lag else "u(k)"
               for lag in range(orders.nk, orders.nk + orders.nb)])


def _param_names(orders: Orders) -> list[str]:
    return ([f"a{i}" for i in range(1, orders.na + 1)]
            + [f"b{j}" for j in range(1, orders.nb + 1)])


def collinearity_reason(null: np.ndarray, orders: Orders, what: str = "regressor columns"
                        ) -> str:
    """One line naming the combination ``null`` (unit vector over the columns) that vanishes.

    For instance ``u(k−1) − u(k−2)`` vanishing means a constant input: ``b1`` and ``b2``
    appear only through their sum.
    """
    null = np.asarray(null, dtype=float)
    null = null / np.max(np.abs(null))
    names = regressor_names(orders)
    params = _param_names(orders)
    big = [i for i in np.argsort(-np.abs(null)) if abs(null[i]) >= 0.05][:4]
    big.sort()
    terms = []
    for j, i in enumerate(big):
        c = null[i]
        sign = ("−" if c < 0 else "") if j == 0 else (" − " if c < 0 else " + ")
        mag = "" if abs(abs(c) - 1) < 5e-3 else f"{abs(c):.2g}·"
        terms.append(f"{sign}{mag}{names[i]}")
    combo = "".join(terms)
    which = ", ".join(params[i] for i in big)
    return (f"{POOR_EXCITATION_HINT.split(':')[0]}: the {what} are collinear ({combo} ≈ 0 on "
            f"every row), so the data do not determine {which} separately;"
            + POOR_EXCITATION_HINT.split(";", 1)[1])


def scaled_least_squares(blocks_y: list[np.ndarray], blocks_u: list[np.ndarray],
                         orders: Orders) -> tuple[np.ndarray | None, float, np.ndarray | None,
                                                  str]:
    """Least squares of one group by QR and SVD of its column-scaled regressor matrix.

    The accurate path for ill-conditioned data (a slow pole at a fast sample rate): its
    error grows with the condition number of the regressors, not with its square as the
    normal equations' does. It refuses only numerically rank-deficient data, whose smallest
    singular value (columns scaled to unit norm) is below ``max(rows, p) · eps`` times the
    largest, the test of :func:`numpy.linalg.matrix_rank`.

    Parameters
    ----------
    blocks_y, blocks_u : list of ndarray, shape (1, experiments, samples)
        The blocks of one group.

    Returns
    -------
    theta, rss, unscaled_inverse, reason
        ``theta`` is None (and ``reason`` says why) for rank-deficient data;
        ``unscaled_inverse`` is ``(ΦᵀΦ)⁻¹``.
    """
    parts = [lag_stack(y[:1], u[:1], orders, target=True)[0]
             for y, u in zip(blocks_y, blocks_u, strict=True)]
    x = np.concatenate(parts, axis=1)
    target, phi = x[0], x[1:].T
    norms = np.linalg.norm(phi, axis=0)
    if np.any(norms == 0):
        null = (norms == 0).astype(float)
        return None, np.nan, None, collinearity_reason(null, orders)
    a = phi / norms
    q, r = np.linalg.qr(a)
    uu, sv, vt = np.linalg.svd(r)
    if sv[-1] <= max(a.shape) * np.finfo(float).eps * sv[0]:
        return None, np.nan, None, collinearity_reason(vt[-1], orders)
    z = (uu.T @ (q.T @ target)) / sv
    theta = (vt.T @ z) / norms
    res = target - phi @ theta
    inv = (vt.T / sv**2) @ vt / np.outer(norms, norms)
    return theta, float(res @ res), inv, ""


def least_squares_batch(blocks_y: list[np.ndarray], blocks_u: list[np.ndarray],
                        orders: Orders) -> LinearFit:
    """Least squares for every group at once by its normal equations.

    A group whose Gram matrix is numerically rank deficient gets ``ok = False`` and the
    poor-excitation reason; the other groups are unaffected. One record per group (a single
    block of shape (groups, 1, n)) takes the chunked, threaded path of the module notes.
    """
    if len(blocks_y) == 1 and blocks_y[0].shape[1] == 1:
        return _least_squares_records(blocks_y[0][:, 0], blocks_u[0][:, 0], orders)
    gram, n_rows = augmented_gram(blocks_y, blocks_u, orders)
    fit = _solve_gram(gram, n_rows, orders)
    exact = {}
    for i in np.flatnonzero(~fit.ok):
        th, r, inv, why = scaled_least_squares([y[i:i + 1] for y in blocks_y],
                                               [u[i:i + 1] for u in blocks_u], orders)
        if th is None:
            fit.reason[i] = why
            continue
        fit.theta[i], fit.rss[i], fit.ok[i], fit.reason[i] = th, r, True, ""
        exact[int(i)] = inv
    dof = np.maximum(n_rows - orders.n_params, 1)
    if exact:
        base = fit.covariance

        def cov() -> np.ndarray:
            out = base() if callable(base) else base
            for i, inv in exact.items():
                out[i] = inv * (fit.rss[i] / dof[i])
            return out

        fit.covariance = cov
    fit.reference = fit.rss / dof
    return fit


def _solve_gram(gram: np.ndarray, n_rows: np.ndarray, orders: Orders) -> LinearFit:
    """:func:`least_squares_batch` from entry-major augmented Gram matrices."""
    r = gram[1:, 0]
    a = gram[1:, 1:]
    theta_t, ok, min_pivot = solve_spd_entry_major(a, r)
    rss = gram[0, 0] - np.einsum("ig,ig->g", np.where(ok, theta_t, 0.0), r)
    # cancellation leaves rounding-level negatives for exact data
    rss = np.where(ok, np.maximum(rss, 0.0), np.nan)
    theta = np.ascontiguousarray(theta_t.T)
    dof = np.maximum(n_rows - orders.n_params, 1)

    def cov() -> np.ndarray:
        inv = inverse_spd(np.moveaxis(a, -1, 0))[0]
        return inv * (rss / dof)[:, None, None]

    reason = np.full(len(ok), "", dtype=object)
    for i in np.flatnonzero(~ok):
        reason[i] = (f"{POOR_EXCITATION_HINT} (smallest scaled pivot {min_pivot[i]:.1e} ≤ "
                     f"{RANK_TOLERANCE:.0e})")
    return LinearFit(theta, ok, rss, n_rows, cov, reason)


TASK_GROUPS = 16384
"""Most records per task (work item) when threads share the batch: a task's numpy calls
are long against the hand-over of the GIL between threads, which costs more than the
spill of the solver's temporaries from L2 cache."""

SINGLE_TASK_GROUPS = 8192
"""Records per task in the calling thread alone (the solver's temporaries, 64 kB each,
stay in L2 cache)."""

GRAM_BYTES = 2**19
"""Size of the lagged-product work buffer: records per Gram chunk = this / (8 · samples),
so that a chunk's signals and product stay in a core's L2 cache."""

PARALLEL_MIN = 8192
"""Fewest records worth splitting over :data:`motorid.ident.threads.THREADS` threads."""


def _records_task(y: np.ndarray, u: np.ndarray, orders: Orders, gram: np.ndarray,
                  theta: np.ndarray, rss: np.ndarray, ok: np.ndarray, start: int,
                  stop: int) -> None:
    """Gram entries and LS solution of records ``start:stop`` (written into the outputs)."""
    n = y.shape[1]
    cols = arx_columns(orders, 0, 1, target=0)
    step = max(1, GRAM_BYTES // (8 * n))
    scratch = np.empty(-(-min(step, stop - start) // ROW_BLOCK) * ROW_BLOCK * n)
    for s in range(start, stop, step):
        e = min(s + step, stop)
        gram_rows([y[s:e], u[s:e]], cols, orders.first_row, gram[:, s:e], scratch)
    x, r, ok[start:stop] = least_squares_packed(gram[:, start:stop])
    np.maximum(r, 0.0, out=rss[start:stop])     # rounding-level negatives for exact data
    theta[start:stop].T[...] = x


def _blank_reasons(g: int) -> np.ndarray:
    reason = np.empty(g, dtype=object)
    reason[:] = ""
    return reason


def _least_squares_records(y: np.ndarray, u: np.ndarray, orders: Orders) -> LinearFit:
    """:func:`least_squares_batch` for one record per group: ``y``, ``u`` (groups, n).

    Records that fail the screen of
    :func:`~motorid.ident.normal_equations.least_squares_packed` are solved again by the
    general path, which gives their reason (or their fit, if only the screen failed).
    """
    g, n = y.shape
    p = orders.n_params
    q = p + 1
    gram = np.empty((q * (q + 1) // 2, g))
    theta = np.empty((g, p))
    rss = np.empty(g)
    ok = np.empty(g, dtype=bool)
    threads = _threads.THREADS if g >= PARALLEL_MIN else 1
    size = min(TASK_GROUPS, -(-g // threads)) if threads > 1 else SINGLE_TASK_GROUPS
    calls = [(y, u, orders, gram, theta, rss, ok, s, min(s + size, g))
             for s in range(0, g, size)]
    _threads.run_shared(_records_task, calls, threads)
    reason = _blank_reasons(g)
    bad = np.flatnonzero(~ok)
    exact: dict[int, np.ndarray] = {}
    if len(bad):
        sub_gram, _ = augmented_gram([y[bad][:, None]], [u[bad][:, None]], orders)
        sub = _solve_gram(sub_gram, np.full(len(bad), n - orders.first_row), orders)
        theta[bad], rss[bad], ok[bad], reason[bad] = sub.theta, sub.rss, sub.ok, sub.reason
        for i in range(q):
            for j in range(i + 1):
                gram[packed_index(i, j), bad] = sub_gram[i, j]
        exact = _rescue(y, u, orders, np.flatnonzero(~ok), theta, rss, ok, reason)
    n_rows = np.full(g, n - orders.first_row)
    dof = np.maximum(n_rows - p, 1)

    def cov() -> np.ndarray:
        a = np.empty((g, p, p))
        for i in range(p):
            for j in range(i + 1):
                a[:, i, j] = a[:, j, i] = gram[packed_index(i + 1, j + 1)]
        out = inverse_spd(a)[0] * (rss / dof)[:, None, None]
        for i, inv in exact.items():
            out[i] = inv * (rss[i] / dof[i])
        return out

    return LinearFit(theta, ok, rss, n_rows, cov, reason, reference=rss / dof)


def _rescue(y: np.ndarray, u: np.ndarray, orders: Orders, idx: np.ndarray, theta: np.ndarray,
            rss: np.ndarray, ok: np.ndarray, reason: np.ndarray) -> dict[int, np.ndarray]:
    """Solve records ``idx`` (``y``, ``u``: (groups, n)) by :func:`scaled_least_squares`.

    Written into the outputs; returns ``(ΦᵀΦ)⁻¹`` of each record it solved.
    """
    exact = {}
    for i in idx:
        th, r, inv, why = scaled_least_squares([y[i][None, None]], [u[i][None, None]], orders)
        if th is None:
            reason[i] = why
            continue
        theta[i], rss[i], ok[i], reason[i] = th, r, True, ""
        exact[int(i)] = inv
    return exact


def _residual(y: np.ndarray, u: np.ndarray, theta: np.ndarray, orders: Orders) -> np.ndarray:
    """``y_k − φ_kᵀ θ`` on rows ``k ≥ k0`` (zero before), for one group (1, E, n)."""
    k0 = orders.first_row
    n = y.shape[-1]
    r = np.zeros_like(y)
    rr = r[..., k0:]
    rr += y[..., k0:]
    for i in range(1, orders.na + 1):
        rr += theta[i - 1] * y[..., k0 - i: n - i]
    for j, lag in enumerate(range(orders.nk, orders.nk + orders.nb)):
        rr -= theta[orders.na + j] * u[..., k0 - lag: n - lag]
    return r


def least_squares_pooled(blocks: Blocks, orders: Orders, refine: bool = True) -> LinearFit:
    """Least squares over every row of the single group of ``blocks``.

    The normal equations are formed by lagged product sums (no regressor matrix is built),
    solved by LDLᵀ and refined once with the residual computed from the data, which gives
    the accuracy of a QR solution for any reasonably conditioned problem. Data that fail
    the normal equations' pivot screen are solved by :func:`scaled_least_squares`.

    With ``refine=False`` (a start for the iterative estimators) the refinement and the
    covariance are skipped (NaN); ``rss`` then comes from the normal equations.

    Raises
    ------
    PoorExcitation
        When the regressors are numerically collinear (rank deficient).
    """
    cols = arx_columns(orders, 0, 1)
    gram, n_rows = augmented_gram(blocks.y, blocks.u, orders)
    a = gram[1:, 1:]
    theta, ok, min_pivot = solve_spd_entry_major(a, gram[1:, 0])
    p = orders.n_params
    n = int(n_rows[0])
    if not ok[0]:
        theta1, rss1, inv, reason = scaled_least_squares(blocks.y, blocks.u, orders)
        if theta1 is None:
            raise PoorExcitation(reason)
        cov = inv * (rss1 / max(n - p, 1))
        return LinearFit(theta1[None], np.ones(1, bool), np.array([rss1]), np.array([n]),
                         cov[None], np.array([""], dtype=object),
                         reference=np.array([rss1 / max(n - p, 1)]))
    theta = theta[:, 0]
    if not refine:
        rss0 = max(float(gram[0, 0, 0] - theta @ gram[1:, 0, 0]), 0.0)
        return LinearFit(theta[None], np.ones(1, bool), np.array([rss0]), n_rows,
                         np.full((1, p, p), np.nan), np.array([""], dtype=object),
                         reference=np.array([rss0 / max(n - p, 1)]))
    # one step of iterative refinement from the true residual
    res = [_residual(y, u, theta, orders) for y, u in zip(blocks.y, blocks.u, strict=True)]
    rhs = np.zeros((orders.n_params, 1, 1))
    for y, u, r in zip(blocks.y, blocks.u, res, strict=True):
        lagged_products([y, u, r], cols, [(2, 0, 1.0)], orders.first_row, out=rhs)
    delta = solve_spd_entry_major(a, rhs[:, 0])[0][:, 0]
    rss = sum(float(np.einsum("gek,gek->", r, r)) for r in res) - float(delta @ rhs[:, 0, 0])
    theta = theta + delta
    rss = max(rss, 0.0)
    inv = inverse_spd(np.moveaxis(a, -1, 0))[0][0]
    cov = inv * (rss / max(n - p, 1))
    return LinearFit(theta[None], np.ones(1, bool), np.array([rss]), np.array([n]),
                     cov[None], np.array([""], dtype=object),
                     reference=np.array([rss / max(n - p, 1)]))
