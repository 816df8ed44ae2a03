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
from motorid.ident.filtering import denominators, fir, iir, numerators, simulate, stabilize
from motorid.ident.normal_equations import inverse_spd, solve_general
from motorid.ident.regressors import cross_sums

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


def _sum_blocks(fn, blocks_y, blocks_u, active):
    total = None
    for y, u in zip(blocks_y, blocks_u, strict=True):
        part = fn(y[:, active], u[:, active])
        total = part if total is None else total + part
    return total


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


def _iterate(kind: str, start: LinearFit, orders: Orders, blocks_y: list[np.ndarray],
             blocks_u: list[np.ndarray], options: IterativeOptions) -> LinearFit:
    g, p = start.theta.shape
    theta = start.theta.copy()
    ok = start.ok.copy()
    reason = start.reason.copy()
    active = ok.copy()
    iterations = np.zeros(g, dtype=int)
    for _ in range(options.max_iterations):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        th = theta[idx]
        if kind == "sriv":
            a = stabilize(denominators(th, orders.na))
            b = numerators(th, orders.na, orders.nk)

            def sums(y, u, a=a, b=b):
                uf = iir(a, u)
                yf = iir(a, y)
                xf = iir(a, fir(b, uf))
                return cross_sums(xf, uf, yf, uf, orders)
        else:
            a = stabilize(denominators(th, orders.na))
            th_stable = np.concatenate([a[:, 1:], th[:, orders.na:]], axis=1)

            def sums(y, u, th_stable=th_stable):
                x, _ = simulate(th_stable, orders.na, orders.nk, u)
                return cross_sums(x, u, y, u, orders)

        s = _sum_blocks(sums, blocks_y, blocks_u, slice(None) if idx.size == g else idx)
        new, solved = solve_general(s[:, :, :p], s[:, :, p])
        failed = idx[~solved]
        ok[failed] = False
        active[failed] = False
        for i in failed:
            reason[i] = f"{kind}: instrument matrix is singular; {POOR_EXCITATION_HINT}"
        good = idx[solved]
        step = np.max(np.abs(new[solved] - theta[good]), axis=1)
        theta[good] = new[solved]
        iterations[good] += 1
        done = step <= options.tolerance * (1.0 + np.max(np.abs(new[solved]), axis=1))
        active[good[done]] = False
    theta[~ok] = np.nan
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
         blocks_u: list[np.ndarray], options: IterativeOptions | None = None) -> LinearFit:
    """Simplified refined IV from ``start``: IV on data prefiltered by ``1/Â``, iterated.

    Parameters and result as :func:`instrumental_variables`; the covariance
    ``σ̂² (Σ ψψᵀ)⁻¹`` is the output-error (Cramér–Rao) form.
    """
    return _iterate("sriv", start, orders, blocks_y, blocks_u, options or IterativeOptions())
