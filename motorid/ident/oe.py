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
from motorid.ident.filtering import denominators, iir, is_stable, simulate, stabilize
from motorid.ident.iv import IterativeOptions, output_error_statistics
from motorid.ident.normal_equations import solve_spd
from motorid.ident.regressors import cross_sums, lag_stack

__all__ = ["output_error", "SOLVERS"]

SOLVERS = ("lm", "least_squares")


def _cost(theta: np.ndarray, orders: Orders, blocks_y, blocks_u) -> tuple[np.ndarray, list]:
    k0 = orders.first_row
    cost = np.zeros(theta.shape[0])
    sims = []
    for y, u in zip(blocks_y, blocks_u, strict=True):
        y_sim, w = simulate(theta, orders.na, orders.nk, u)
        e = y[k0:] - y_sim[k0:]
        cost += np.einsum("kge,kge->g", e, e)
        sims.append((y_sim, w))
    return cost, sims


def _normal_equations(theta, orders, blocks_y, sims):
    p = orders.n_params
    k0 = orders.first_row
    a = denominators(theta, orders.na)
    jtj = np.zeros((theta.shape[0], p, p))
    jte = np.zeros((theta.shape[0], p))
    for y, (y_sim, w) in zip(blocks_y, sims, strict=True):
        v = iir(a, y_sim)
        e = np.zeros_like(y)
        e[k0:] = y[k0:] - y_sim[k0:]
        s = cross_sums(v, w, v, w, orders, target=e)
        jtj += s[:, :, :p]
        jte += s[:, :, p]
    return jtj, jte


def _take(blocks, idx):
    return [b[:, idx] for b in blocks]


def _levenberg_marquardt(start: np.ndarray, ok: np.ndarray, orders: Orders, blocks_y, blocks_u,
                         options: IterativeOptions) -> np.ndarray:
    theta = start.copy()
    g = theta.shape[0]
    active = ok.copy()
    mu = np.full(g, 1e-3)
    idx = np.flatnonzero(active)
    if idx.size == 0:
        return theta
    sub_y, sub_u = (blocks_y, blocks_u) if idx.size == g else (_take(blocks_y, idx),
                                                              _take(blocks_u, idx))
    th = theta[idx]
    cost, sims = _cost(th, orders, sub_y, sub_u)
    jtj, jte = _normal_equations(th, orders, sub_y, sims)
    act = np.ones(idx.size, dtype=bool)
    m = mu[idx]
    for _ in range(options.max_iterations * 2):
        if not act.any():
            break
        diag = np.einsum("gii->gi", jtj)
        damped = jtj + (m[:, None] * diag)[:, :, None] * np.eye(th.shape[1])
        step, solved, _ = solve_spd(damped, jte)
        step = np.where(solved[:, None] & act[:, None], step, 0.0)
        trial = th + step
        stable = is_stable(denominators(trial, orders.na))
        trial_cost, trial_sims = _cost(np.where(stable[:, None], trial, th), orders, sub_y,
                                       sub_u)
        accept = act & solved & stable & (trial_cost <= cost)
        small = np.max(np.abs(step), axis=1) <= options.tolerance * (
            1.0 + np.max(np.abs(th), axis=1))
        flat = (cost - trial_cost) <= 1e-12 * cost
        if accept.any():
            th = np.where(accept[:, None], trial, th)
            cost = np.where(accept, trial_cost, cost)
            keep = accept[:, None]
            sims = [(np.where(keep, ys, yo), np.where(keep, ws, wo))
                    for (ys, ws), (yo, wo) in zip(trial_sims, sims, strict=True)]
            new_jtj, new_jte = _normal_equations(th, orders, sub_y, sims)
            jtj = np.where(accept[:, None, None], new_jtj, jtj)
            jte = np.where(accept[:, None], new_jte, jte)
        m = np.where(accept, np.maximum(m / 3.0, 1e-12), m * 4.0)
        act &= ~(small | (accept & flat) | (m > 1e10) | ~solved)
    theta[idx] = th
    return theta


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
    return theta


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
    theta = run(theta0, ok, orders, blocks_y, blocks_u, options)
    safe = np.where(ok[:, None], theta, 0.0)
    rss, n_rows, _info, cov = output_error_statistics(safe, orders, blocks_y, blocks_u)
    theta = np.where(ok[:, None], theta, np.nan)
    return LinearFit(theta, ok, np.where(ok, rss, np.nan), n_rows, cov, start.reason.copy())
