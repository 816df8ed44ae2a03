"""Output error by prediction-error minimisation: ``min Σ (y_k − B/A u)²`` from SRIV.

Two solvers share the analytic Jacobian ``∂ŷ/∂θ = ψ`` (lags of ``−ŷ/A`` and ``u/A``):

- ``"lm"`` — a Levenberg–Marquardt iteration vectorised over groups: every group takes its
  damped Gauss–Newton step from its own small normal equations, accepts it only when the
  cost falls and ``Â`` stays stable, and stops on its own.
- ``"least_squares"`` — :func:`scipy.optimize.least_squares` per group (the reference).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from motorid.ident.arx import LinearFit
from motorid.ident.experiment import Orders
from motorid.ident.filtering import (
    denominators,
    fir,
    iir,
    is_stable,
    numerators,
    simulate,
    stabilize,
)
from motorid.ident.iv import IterativeOptions, output_error_statistics
from motorid.ident.normal_equations import inverse_spd, solve_spd
from motorid.ident.regressors import cross_sums, lag_stack

__all__ = ["output_error", "SOLVERS"]

SOLVERS = ("lm", "least_squares")


def _evaluate(theta: np.ndarray, orders: Orders, blocks_y, blocks_u):
    """Cost ``Σ e²``, ``Σ ψψᵀ`` and ``Σ ψ e`` per group at ``theta`` (two IIR passes).

    ``w = u/A`` gives ``ŷ = B w`` and the ``b`` gradients; ``v = ŷ/A`` the ``a`` gradients.
    """
    p = orders.n_params
    k0 = orders.first_row
    a = denominators(theta, orders.na)
    b = numerators(theta, orders.na, orders.nk)
    g = theta.shape[0]
    cost = np.zeros(g)
    jtj = np.zeros((g, p, p))
    jte = np.zeros((g, p))
    for y, u in zip(blocks_y, blocks_u, strict=True):
        w = iir(a, u)
        y_sim = fir(b, w)
        e = np.empty_like(y)
        e[:k0] = 0.0
        np.subtract(y[k0:], y_sim[k0:], out=e[k0:])
        cost += np.einsum("kge,kge->g", e[k0:], e[k0:])
        v = iir(a, y_sim)
        s = cross_sums(v, w, v, w, orders, target=e)
        jtj += s[:, :, :p]
        jte += s[:, :, p]
    return cost, jtj, jte


def _take(blocks, idx):
    return [np.ascontiguousarray(b[:, idx]) for b in blocks]


STATISTICAL_TOLERANCE = 1e-2
"""LM stops when the Gauss–Newton step would move θ by less than this many standard errors.

The predicted decrease ``δᵀ Jᵀe`` of a full Gauss–Newton step equals ``δᵀ (JᵀJ) δ``, the
squared length of the step measured in units of the parameter standard errors times σ̂²;
below ``(1e-2)² σ̂²`` further iterations change the estimate by less than 1 % of its
standard error, which adds about 1e-4 of its variance to its mean squared error.
"""


def _levenberg_marquardt(start: np.ndarray, ok: np.ndarray, orders: Orders, blocks_y, blocks_u,
                         options: IterativeOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Returns ``theta``, the cost ``Σ e²`` and ``Σ ψψᵀ`` at ``theta`` (for every group).

    Every trial point is evaluated together with its normal equations, so an accepted step
    costs two filter passes. Groups that have converged are dropped from the working
    arrays, so late iterations cost only what the remaining groups need.
    """
    theta = start.copy()
    g, p = theta.shape
    pos = np.flatnonzero(ok)
    cost_all = np.full(g, np.nan)
    info_all = np.full((g, p, p), np.nan)
    if pos.size == 0:
        return theta, cost_all, info_all
    n_rows = sum(y.shape[2] * (y.shape[0] - orders.first_row) for y in blocks_y)
    dof = max(n_rows - p, 1)
    sub_y, sub_u = (blocks_y, blocks_u) if pos.size == g else (_take(blocks_y, pos),
                                                              _take(blocks_u, pos))
    th = theta[pos]
    cost, jtj, jte = _evaluate(th, orders, sub_y, sub_u)
    m = np.full(pos.size, 1e-3)
    eye = np.eye(p)
    flat = np.zeros(pos.size, dtype=bool)

    def retire(done: np.ndarray) -> None:
        theta[pos[done]] = th[done]
        cost_all[pos[done]] = cost[done]
        info_all[pos[done]] = jtj[done]

    for _ in range(options.max_iterations):
        diag = np.einsum("gii->gi", jtj)
        damped = jtj + (m[:, None] * diag)[:, :, None] * eye
        step, solved, _ = solve_spd(damped, jte)
        step = np.where(solved[:, None], step, 0.0)
        small = np.max(np.abs(step), axis=1) <= options.tolerance * (
            1.0 + np.max(np.abs(th), axis=1))
        decrement = np.einsum("gi,gi->g", step, jte)
        resolved = decrement <= STATISTICAL_TOLERANCE**2 * cost / dof
        act = solved & ~small & ~resolved & ~flat & (m <= 1e8)
        if not act.any():
            break
        if np.count_nonzero(act) < 0.7 * act.size:
            retire(~act)
            keep = np.flatnonzero(act)
            pos, th, cost, jtj, jte, m, step, act = (
                x[keep] for x in (pos, th, cost, jtj, jte, m, step, act))
            sub_y, sub_u = _take(sub_y, keep), _take(sub_u, keep)
        step = np.where(act[:, None], step, 0.0)
        trial = th + step
        stable = is_stable(denominators(trial, orders.na))
        trial = np.where(stable[:, None], trial, th)
        trial_cost, trial_jtj, trial_jte = _evaluate(trial, orders, sub_y, sub_u)
        accept = act & stable & (trial_cost <= cost)
        flat = accept & (cost - trial_cost <= 1e-10 * cost)
        if accept.all():
            th, cost, jtj, jte = trial, trial_cost, trial_jtj, trial_jte
        elif accept.any():
            th = np.where(accept[:, None], trial, th)
            cost = np.where(accept, trial_cost, cost)
            jtj = np.where(accept[:, None, None], trial_jtj, jtj)
            jte = np.where(accept[:, None], trial_jte, jte)
        m = np.where(accept, np.maximum(m / 3.0, 1e-12), np.where(act, m * 4.0, m))
    retire(np.ones(pos.size, dtype=bool))
    return theta, cost_all, info_all


def _scipy_least_squares(start: np.ndarray, ok: np.ndarray, orders: Orders, blocks_y, blocks_u,
                         options: IterativeOptions) -> np.ndarray:
    theta = start.copy()
    k0 = orders.first_row
    for j in np.flatnonzero(ok):
        ys = [y[:, j:j + 1] for y in blocks_y]
        us = [u[:, j:j + 1] for u in blocks_u]

        def residuals(th, ys=ys, us=us):
            th = th[None]
            out = []
            for y, u in zip(ys, us, strict=True):
                y_sim, _ = simulate(th, orders.na, orders.nk, u)
                out.append(np.moveaxis(y[k0:] - y_sim[k0:], 0, -1).ravel())
            return np.concatenate(out)

        def jacobian(th, ys=ys, us=us):
            th = th[None]
            a = denominators(th, orders.na)
            out = []
            for u in us:
                y_sim, w = simulate(th, orders.na, orders.nk, u)
                v = iir(a, y_sim)
                psi = lag_stack(np.moveaxis(v, 0, -1), np.moveaxis(w, 0, -1), orders)[0]
                out.append(-psi.T)
            return np.concatenate(out)

        res = least_squares(residuals, theta[j], jac=jacobian, method="lm",
                            xtol=options.tolerance, ftol=1e-12, gtol=1e-12,
                            max_nfev=100 * (orders.n_params + 1))
        if np.all(np.isfinite(res.x)) and is_stable(denominators(res.x[None], orders.na))[0]:
            theta[j] = res.x
    return theta, None, None


def output_error(start: LinearFit, orders: Orders, blocks_y: list[np.ndarray],
                 blocks_u: list[np.ndarray], options: IterativeOptions | None = None,
                 solver: str = "lm") -> LinearFit:
    """Minimise the simulation error of every group from ``start`` (usually SRIV).

    Parameters
    ----------
    start : LinearFit
    orders : Orders
    blocks_y, blocks_u : list of ndarray, shape (samples, groups, experiments)
        Sample-major blocks.
    options : IterativeOptions, optional
    solver : {"lm", "least_squares"}

    Returns
    -------
    LinearFit
        With the output-error residual sum of squares and covariance ``σ̂² (Σ ψψᵀ)⁻¹``.
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    options = options or IterativeOptions()
    ok = start.ok.copy()
    theta0 = np.where(ok[:, None], start.theta, 0.0)
    a0 = stabilize(denominators(theta0, orders.na))
    theta0 = np.concatenate([a0[:, 1:], theta0[:, orders.na:]], axis=1)
    run = _levenberg_marquardt if solver == "lm" else _scipy_least_squares
    theta, rss, info = run(theta0, ok, orders, blocks_y, blocks_u, options)
    if info is None:
        safe = np.where(ok[:, None], theta, 0.0)
        rss, n_rows, _info, cov = output_error_statistics(safe, orders, blocks_y, blocks_u)
    else:
        n_rows = np.full(theta.shape[0], sum(y.shape[2] * (y.shape[0] - orders.first_row)
                                             for y in blocks_y))
        inv, _ = inverse_spd(np.where(ok[:, None, None], info, np.eye(orders.n_params)))
        cov = inv * (rss / np.maximum(n_rows - orders.n_params, 1))[:, None, None]
    theta = np.where(ok[:, None], theta, np.nan)
    return LinearFit(theta, ok, np.where(ok, rss, np.nan), n_rows, cov, start.reason.copy())
