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
    denominators,
    iir,
    numerators,
    simulate,
    simulate_output,
    stabilize,
    transfer,
)
from motorid.ident.normal_equations import inverse_spd, solve_general
from motorid.ident.regressors import arx_columns, cross_sums, lagged_products

__all__ = ["IterativeOptions", "instrumental_variables", "sriv", "output_error_statistics"]


@dataclass(frozen=True)
class IterativeOptions:
    """Stopping rule of the iterative estimators.

    Parameters
    ----------
    max_iterations : int
        Upper bound of iterations.
    tolerance : float
        Stop a group when ``max |Δθ| ≤ tolerance · (1 + max |θ|)``.
    """

    max_iterations: int = 30
    tolerance: float = 1e-9


def output_error_statistics(theta: np.ndarray, orders: Orders, blocks_y: list[np.ndarray],
                            blocks_u: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray, np.ndarray]:
    """Residual sum of squares of ``y − B/A u`` and ``Σ ψψᵀ`` at ``theta`` per group.

    ``ψ_k = ∂ŷ_k/∂θ`` is the output-error gradient: lags of ``−ŷ/A`` and of ``u/A``.

    Returns
    -------
    rss, n_rows, information, covariance
        ``information = Σ ψψᵀ``; ``covariance = σ̂² (Σ ψψᵀ)⁻¹`` with ``σ̂² = rss/(N − p)``.
    """
    g = theta.shape[0]
    p = orders.n_params
    k0 = orders.first_row
    rss = np.zeros(g)
    info = np.zeros((g, p, p))
    rows = 0
    a = denominators(theta, orders.na)
    for y, u in zip(blocks_y, blocks_u, strict=True):
        y_sim, w = simulate(theta, orders.na, orders.nk, u)
        e = y[k0:] - y_sim[k0:]
        rss += np.einsum("kge,kge->g", e, e)
        rows += e.shape[0] * e.shape[2]
        v = iir(a, y_sim)
        info += cross_sums(v, w, v, w, orders)[:, :, :p]
    inv, _ = inverse_spd(info)
    dof = max(rows - p, 1)
    cov = inv * (rss / dof)[:, None, None]
    return rss, np.full(g, rows), info, cov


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


def _iterate(kind: str, start: LinearFit, orders: Orders, blocks_y: list[np.ndarray],
             blocks_u: list[np.ndarray], options: IterativeOptions,
             statistics: bool = True) -> LinearFit:
    g, p = start.theta.shape
    theta = start.theta.copy()
    ok = start.ok.copy()
    reason = start.reason.copy()
    n_rows = sum(y.shape[2] * (y.shape[0] - orders.first_row) for y in blocks_y)
    sigma2 = None
    pos = np.flatnonzero(ok)          # groups still iterating, and their working data
    sub_y, sub_u = blocks_y, blocks_u
    if pos.size < g:
        sub_y = [np.ascontiguousarray(y[:, pos]) for y in blocks_y]
        sub_u = [np.ascontiguousarray(u[:, pos]) for u in blocks_u]
    for _ in range(options.max_iterations):
        if pos.size == 0:
            break
        th = theta[pos]
        a = stabilize(denominators(th, orders.na))
        if kind == "sriv":
            b = numerators(th, orders.na, orders.nk)

            def sums(y, u, a=a, b=b, plain=not statistics or sigma2 is not None):
                uf = iir(a, u)
                yf = iir(a, y)
                xf = transfer(b, a, uf)
                if plain:                # the instrument sums only
                    return cross_sums(xf, uf, yf, uf, orders)
                # rows: instruments ζ, then yf and φ (for the residual of the new θ)
                zeta = arx_columns(orders, 0, 1)
                phi = arx_columns(orders, 2, 1)
                target = [(2, 0, 1.0)]
                out = lagged_products([xf, uf, yf], zeta + target + phi, phi + target,
                                      orders.first_row, sample_major=True)
                return np.moveaxis(out, -1, 0)
        else:
            th_stable = np.concatenate([a[:, 1:], th[:, orders.na:]], axis=1)

            def sums(y, u, th_stable=th_stable):
                x = simulate_output(th_stable, orders.na, orders.nk, u)
                return cross_sums(x, u, y, u, orders)

        s = sum(sums(y, u) for y, u in zip(sub_y, sub_u, strict=True))
        new, solved = solve_general(s[:, :p, :p], s[:, :p, p])
        for i in pos[~solved]:
            ok[i] = False
            reason[i] = f"{kind}: instrument matrix is singular; {POOR_EXCITATION_HINT}"
        step = np.max(np.abs(np.where(solved[:, None], new - th, 0.0)), axis=1)
        theta[pos[solved]] = new[solved]
        done = ~solved | (step <= options.tolerance * (1.0 + np.max(np.abs(th), axis=1)))
        if kind == "sriv" and statistics:
            if sigma2 is None:   # σ̂² of the first SRIV estimate, kept for the stopping rule
                sigma2 = _residual_variance(s, np.where(solved[:, None], new, th), p,
                                            n_rows - p)
            d = np.where(solved[:, None], new, th) - th
            moved = np.abs(np.einsum("gi,gij,gj->g", d, s[:, :p, :p], d))
            done |= moved <= STATISTICAL_TOLERANCE**2 * sigma2
        if done.all():
            break
        if done.any():
            keep = np.flatnonzero(~done)
            pos = pos[keep]
            if sigma2 is not None:
                sigma2 = sigma2[keep]
            sub_y = [np.ascontiguousarray(y[:, keep]) for y in sub_y]
            sub_u = [np.ascontiguousarray(u[:, keep]) for u in sub_u]
    theta[~ok] = np.nan
    if not statistics:
        nan = np.full(g, np.nan)
        return LinearFit(theta, ok, nan, start.n_rows, np.full((g, p, p), np.nan), reason)
    safe = np.where(ok[:, None], theta, 0.0)
    rss, n_rows, _info, cov = output_error_statistics(safe, orders, blocks_y, blocks_u)
    rss = np.where(ok, rss, np.nan)
    return LinearFit(theta, ok, rss, n_rows, cov, reason)


def instrumental_variables(start: LinearFit, orders: Orders, blocks_y: list[np.ndarray],
                           blocks_u: list[np.ndarray],
                           options: IterativeOptions | None = None) -> LinearFit:
    """Iterated IV from ``start`` (usually ARX): instruments are lags of ``x̂ = B̂/Â u``.

    Parameters
    ----------
    start : LinearFit
        Initial estimate per group.
    orders : Orders
    blocks_y, blocks_u : list of ndarray, shape (samples, groups, experiments)
        Sample-major blocks.
    options : IterativeOptions, optional

    Returns
    -------
    LinearFit
        ``rss`` and ``covariance`` are those of the output error ``y − B̂/Â u``.
    """
    return _iterate("iv", start, orders, blocks_y, blocks_u, options or IterativeOptions())


def sriv(start: LinearFit, orders: Orders, blocks_y: list[np.ndarray],
         blocks_u: list[np.ndarray], options: IterativeOptions | None = None,
         statistics: bool = True) -> LinearFit:
    """Simplified refined IV from ``start``: IV on data prefiltered by ``1/Â``, iterated.

    Parameters and result as :func:`instrumental_variables`; the covariance
    ``σ̂² (Σ ψψᵀ)⁻¹`` is the output-error (Cramér–Rao) form. With ``statistics=False``
    only ``theta``/``ok`` are computed (a start for :func:`motorid.ident.oe.output_error`).
    """
    return _iterate("sriv", start, orders, blocks_y, blocks_u, options or IterativeOptions(),
                    statistics)
