"""Instrumental variables (IV) and simplified refined IV (SRIV), batched over groups.

With output noise the ARX regressors ``−y_{k−i}`` are correlated with the equation error,
so least squares is biased. IV replaces them, in the normal equations, by the same lags of
``x̂ = B̂/Â u`` — the noise-free simulation of the previous estimate — which are correlated
with the true regressors but not with the noise; the estimate is iterated from ARX.
SRIV (Young's simplified refined IV) also prefilters ``u``, ``y`` and ``x̂`` by ``1/Â`` each
iteration: then the instrument equals the gradient of the simulated output, and at
convergence the estimate is the output-error optimum, which reaches the Cramér–Rao bound
under white output noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from motorid.ident.arx import LinearFit
from motorid.ident.errors import POOR_EXCITATION_HINT
from motorid.ident.experiment import Orders
from motorid.ident.filtering import (
    companion_roots,
    denominators,
    iir,
    is_stable,
    numerators,
    simulate_output,
    stabilize,
    transfer,
)
from motorid.ident.initial_state import (
    free_records,
    projection_correction,
    sum_over_groups,
    transient_basis,
)
from motorid.ident.normal_equations import solve_general
from motorid.ident.regressors import arx_columns, cross_sums, lagged_products
from motorid.ident.simulation import nuisance_count, output_error_statistics

__all__ = ["IterativeOptions", "instrumental_variables", "sriv", "output_error_statistics",
           "STEP_TOLERANCE"]

STEP_TOLERANCE = 1e-9
"""Relative parameter step below which an iteration has converged, by default."""


@dataclass(frozen=True)
class IterativeOptions:
    """Stopping rule of the iterative estimators.

    Parameters
    ----------
    max_iterations : int
        Upper bound of iterations; a group that reaches it has not converged.
    tolerance : float, optional
        ``None`` (default): stop when an iteration moves θ by less than 1 % of its standard
        error (the statistical rule of SRIV and of output error) or by less than
        :data:`STEP_TOLERANCE` relative. A number: stop only when the step
        ``max |Δθ| ≤ tolerance · (1 + max |θ|)`` — tighter than the statistical rule when
        small (to reach the optimum to rounding), looser when large.
    """

    max_iterations: int = 100
    tolerance: float | None = None

    @property
    def step_tolerance(self) -> float:
        """The relative step rule's threshold."""
        return STEP_TOLERANCE if self.tolerance is None else float(self.tolerance)

    @property
    def statistical(self) -> bool:
        """Whether the statistical stopping rule applies (no explicit tolerance)."""
        return self.tolerance is None


STATISTICAL_TOLERANCE = 1e-2
"""SRIV stops when an iteration moves θ by less than this many standard errors.

The step ``d`` is measured as ``|dᵀ S d|`` with ``S = Σ ζ φfᵀ`` (the information matrix
at convergence, up to σ²) against ``σ̂²``, the output-error variance after the first
iteration.
"""


def _residual_variance(s: np.ndarray, theta: np.ndarray, p: int, dof: int) -> np.ndarray:
    """``σ̂²`` of the output error at ``theta`` from the sums of one SRIV iteration.

    ``s`` holds, per group, the instrument sums (rows ``:p``), ``Σ yf [φf, yf]`` (row ``p``)
    and ``Σ φf [φf, yf]`` (rows ``p+1:``); the output error is ``yf − φfᵀθ``, so
    ``RSS = Σ yf² − 2 θᵀ Σ φf yf + θᵀ (Σ φf φfᵀ) θ``.
    """
    f = s[:, p + 1:, :p]
    fy = s[:, p + 1:, p]
    yy = s[:, p, p]
    rss = yy - 2 * np.einsum("gi,gi->g", theta, fy) + np.einsum("gi,gij,gj->g", theta, f, theta)
    return np.maximum(rss, 0.0) / max(dof, 1)


def _take(blocks: list, keep: np.ndarray) -> list:
    return [None if b is None else np.ascontiguousarray(b[:, keep] if b.ndim == 3 else b[keep])
            for b in blocks]


def _sriv_sums(y, u, free, a, b, orders: Orders, extended: bool) -> np.ndarray:
    """Instrument sums of one block (rows ζ; with ``extended``, also yf and φf for σ̂²).

    Records marked free have the free responses of ``1/Â`` projected out of every column,
    which eliminates their unknown initial state from the IV equations.
    """
    uf = iir(a, u)
    yf = iir(a, y)
    xf = transfer(b, a, uf)
    signals = [xf, uf, yf]
    zeta = arx_columns(orders, 0, 1)
    phi = arx_columns(orders, 2, 1)
    target = [(2, 0, 1.0)]
    rows = zeta + target + phi if extended else zeta
    cols = phi + target
    out = lagged_products(signals, rows, cols, orders.first_row, sample_major=True)
    sel = free_records(free if orders.na else None)
    if sel is not None:
        gi, ei = sel
        sub = [x[:, gi, ei][:, :, None] for x in signals]
        sub.append(transient_basis(a, gi, y.shape[0], orders.first_row))
        corr = projection_correction(sub, 3, rows, cols, orders.first_row, orders.na)
        out -= sum_over_groups(corr, gi, y.shape[1])
    return np.moveaxis(out, -1, 0)


def _iterate(kind: str, start: LinearFit, orders: Orders, blocks_y: list[np.ndarray],
             blocks_u: list[np.ndarray], options: IterativeOptions,
             statistics: bool = True,
             blocks_free: list[np.ndarray | None] | None = None) -> LinearFit:
    g, p = start.theta.shape
    theta = start.theta.copy()
    ok = start.ok.copy()
    reason = start.reason.copy()
    converged = np.zeros(g, dtype=bool)
    iterations = np.zeros(g, dtype=int)
    free_all = blocks_free if blocks_free is not None else [None] * len(blocks_y)
    n_rows = sum(y.shape[2] * (y.shape[0] - orders.first_row) for y in blocks_y)
    extra = nuisance_count(blocks_free, g, orders.na)
    sigma2 = None
    pos = np.flatnonzero(ok)          # groups still iterating, and their working data
    sub_y, sub_u, sub_f = blocks_y, blocks_u, free_all
    if pos.size < g:
        sub_y, sub_u, sub_f = _take(blocks_y, pos), _take(blocks_u, pos), _take(free_all, pos)
    for _ in range(options.max_iterations):
        if pos.size == 0:
            break
        th = theta[pos]
        a = stabilize(denominators(th, orders.na))
        if kind == "sriv":
            b = numerators(th, orders.na, orders.nk)
            extended = statistics and options.statistical and sigma2 is None
            s = sum(_sriv_sums(y, u, f, a, b, orders, extended)
                    for y, u, f in zip(sub_y, sub_u, sub_f, strict=True))
        else:
            th_stable = np.concatenate([a[:, 1:], th[:, orders.na:]], axis=1)

            def sums(y, u, th_stable=th_stable):
                x = simulate_output(th_stable, orders.na, orders.nk, u)
                return cross_sums(x, u, y, u, orders)

            s = sum(sums(y, u) for y, u in zip(sub_y, sub_u, strict=True))
        new, solved = solve_general(s[:, :p, :p], s[:, :p, p])
        iterations[pos] += 1
        for i in pos[~solved]:
            ok[i] = False
            reason[i] = f"{kind}: instrument matrix is singular; {POOR_EXCITATION_HINT}"
        step = np.max(np.abs(np.where(solved[:, None], new - th, 0.0)), axis=1)
        theta[pos[solved]] = new[solved]
        still = step <= options.step_tolerance * (1.0 + np.max(np.abs(th), axis=1))
        if kind == "sriv" and statistics and options.statistical:
            if sigma2 is None:   # σ̂² of the first SRIV estimate, kept for the stopping rule
                sigma2 = _residual_variance(s, np.where(solved[:, None], new, th), p,
                                            n_rows - p) * (n_rows - p) / np.maximum(
                                                n_rows - p - extra[pos], 1)
            d = np.where(solved[:, None], new, th) - th
            moved = np.abs(np.einsum("gi,gij,gj->g", d, s[:, :p, :p], d))
            still |= moved <= STATISTICAL_TOLERANCE**2 * sigma2
        converged[pos] = solved & still
        done = ~solved | still
        if done.all():
            break
        if done.any():
            keep = np.flatnonzero(~done)
            pos = pos[keep]
            if sigma2 is not None:
                sigma2 = sigma2[keep]
            sub_y, sub_u, sub_f = _take(sub_y, keep), _take(sub_u, keep), _take(sub_f, keep)
    if not statistics:          # a start: output error stabilises it
        theta[~ok] = np.nan
        nan = np.full(g, np.nan)
        return LinearFit(theta, ok, nan, start.n_rows, np.full((g, p, p), np.nan), reason,
                         converged & ok, iterations, extra, start.reference)
    # an unstable estimate is no output-error model (and its simulation overflows)
    unstable = np.flatnonzero(ok & ~is_stable(denominators(np.where(ok[:, None], theta, 0.0),
                                                            orders.na)))
    if unstable.size:
        roots = companion_roots(denominators(theta[unstable], orders.na))
        for i, r in zip(unstable, roots, strict=True):
            ok[i] = False
            poles = ", ".join(f"{z:.4g}" for z in np.real_if_close(r))
            reason[i] = (f"{kind} ended with an unstable model (poles {poles}); the data may "
                         "not fit an output-error model of these orders")
    theta[~ok] = np.nan
    converged &= ok
    safe = np.where(ok[:, None], theta, 0.0)
    rss, n_rows_arr, _info, cov = output_error_statistics(safe, orders, blocks_y, blocks_u,
                                                          blocks_free)
    rss = np.where(ok, rss, np.nan)
    return LinearFit(theta, ok, rss, n_rows_arr, cov, reason, converged, iterations, extra,
                     start.reference)


def instrumental_variables(start: LinearFit, orders: Orders, blocks_y: list[np.ndarray],
                           blocks_u: list[np.ndarray],
                           options: IterativeOptions | None = None,
                           blocks_free: list[np.ndarray | None] | None = None) -> LinearFit:
    """Iterated IV from ``start`` (usually ARX): instruments are lags of ``x̂ = B̂/Â u``.

    Parameters
    ----------
    start : LinearFit
        Initial estimate per group.
    orders : Orders
    blocks_y, blocks_u : list of ndarray, shape (samples, groups, experiments)
        Sample-major blocks.
    options : IterativeOptions, optional
    blocks_free : list, optional
        Per block, the records whose initial state is estimated (``(groups, experiments)``
        bool, or None). The IV equations hold on the measured lags whatever the initial
        state; only the output-error statistics estimate it.

    Returns
    -------
    LinearFit
        ``rss`` and ``covariance`` are those of the output error ``y − B̂/Â u``.
    """
    return _iterate("iv", start, orders, blocks_y, blocks_u, options or IterativeOptions(),
                    blocks_free=blocks_free)


def sriv(start: LinearFit, orders: Orders, blocks_y: list[np.ndarray],
         blocks_u: list[np.ndarray], options: IterativeOptions | None = None,
         statistics: bool = True,
         blocks_free: list[np.ndarray | None] | None = None) -> LinearFit:
    """Simplified refined IV from ``start``: IV on data prefiltered by ``1/Â``, iterated.

    Parameters and result as :func:`instrumental_variables`; the covariance
    ``σ̂² (Σ ψψᵀ)⁻¹`` is the output-error (Cramér–Rao) form. With ``statistics=False``
    only ``theta``/``ok`` are computed (a start for :func:`motorid.ident.oe.output_error`).
    Records marked in ``blocks_free`` have their initial state projected out of the
    prefiltered equations.
    """
    return _iterate("sriv", start, orders, blocks_y, blocks_u, options or IterativeOptions(),
                    statistics, blocks_free)
