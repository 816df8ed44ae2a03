"""Output error by prediction-error minimisation: ``min Σ (y_k − B/A u)²`` from SRIV.

Two solvers share the analytic Jacobian ``∂ŷ/∂θ = ψ`` (lags of ``−ŷ/A`` and ``u/A``):

- ``"lm"`` — a Levenberg–Marquardt iteration vectorised over groups: every group takes its
  damped Gauss–Newton step from its own small normal equations, accepts it only when the
  cost falls and ``Â`` stays stable, and stops on its own.
- ``"least_squares"`` — :func:`scipy.optimize.least_squares` per group (the reference).

Records that do not start at rest (see :mod:`motorid.ident.initial_state`) have their
initial state estimated at every evaluation and projected out of the normal equations.

Convergence is judged on the *undamped* Gauss–Newton step: its predicted decrease of the
cost, ``δᵀ Jᵀe``, equals ``δᵀ (JᵀJ) δ``, the squared length of the step in units of the
parameter standard errors times ``σ̂²``. A group has converged when that step would move θ
by less than :data:`STATISTICAL_TOLERANCE` standard errors (or, with an explicit
``tolerance``, by less than ``tolerance · (1 + max |θ|)``), or when the decrease it
predicts is below rounding. A group that reaches ``max_iterations`` first, for which no
damped step lowers the cost, or whose cost has stalled (:data:`STALL_ITERATIONS`), is returned
with ``converged = False``.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from motorid.ident.arx import LinearFit
from motorid.ident.experiment import Orders
from motorid.ident.filtering import denominators, iir, is_stable, simulate, stabilize
from motorid.ident.initial_state import fit_transient, free_records, transient_basis
from motorid.ident.iv import IterativeOptions
from motorid.ident.normal_equations import inverse_spd, solve_spd
from motorid.ident.regressors import lag_stack
from motorid.ident.simulation import (
    nuisance_count,
    output_error_statistics,
    output_error_sums,
)

__all__ = ["output_error", "SOLVERS", "STATISTICAL_TOLERANCE"]

SOLVERS = ("lm", "least_squares")

STATISTICAL_TOLERANCE = 1e-2
"""LM stops when the Gauss–Newton step would move θ by less than this many standard errors.

Below ``(1e-2)² σ̂²`` of predicted decrease, further iterations change the estimate by less
than 1 % of its standard error, which adds about 1e-4 of its variance to its mean squared
error.
"""

PRECISION = 1e-13
"""A predicted decrease below this share of the cost is lost in rounding: converged."""

MAX_DAMPING = 1e10
"""Marquardt factor beyond which no damped step lowers the cost: the search stops there."""

BOUNDARY = 1e-3
"""A pole within this of the unit circle touches the stability boundary."""

BOUNDARY_SCALE = (1.0 - BOUNDARY) ** -np.arange(64)
"""``a_i / ρ^i``: the polynomial whose roots are those of ``A`` over ``ρ = 1 − BOUNDARY``."""

STALL_ITERATIONS = 5
"""A search whose cost fell by less than ``STATISTICAL_TOLERANCE² σ̂²`` over the last this
many iterations has stalled: its steps no longer change the fit by anything the noise would
show, though the Gauss–Newton model still predicts more (a flat, curved valley). It stops
there, with ``converged`` false. A slow but real search (the curved valleys of slow poles)
lowers its cost by far more."""


def _take(blocks, idx):
    return [None if b is None else np.ascontiguousarray(b[:, idx] if b.ndim == 3 else b[idx])
            for b in blocks]


def _levenberg_marquardt(start: np.ndarray, ok: np.ndarray, orders: Orders, blocks_y, blocks_u,
                         blocks_free, options: IterativeOptions):
    """Returns ``theta``, the cost, ``Σ ψψᵀ``, ``converged`` and ``iterations`` per group.

    Every trial point is evaluated together with its normal equations, so an accepted step
    costs two filter passes. Groups that have stopped are dropped from the working arrays,
    so late iterations cost only what the remaining groups need.
    """
    theta = start.copy()
    g, p = theta.shape
    pos = np.flatnonzero(ok)
    cost_all = np.full(g, np.nan)
    info_all = np.full((g, p, p), np.nan)
    conv_all = np.zeros(g, dtype=bool)
    iters_all = np.zeros(g, dtype=int)
    if pos.size == 0:
        return theta, cost_all, info_all, conv_all, iters_all
    free_all = blocks_free if blocks_free is not None else [None] * len(blocks_y)
    n_rows = sum(y.shape[2] * (y.shape[0] - orders.first_row) for y in blocks_y)
    dof = np.maximum(n_rows - p - nuisance_count(blocks_free, g, orders.na), 1)[pos]
    if pos.size == g:
        sub_y, sub_u, sub_f = blocks_y, blocks_u, free_all
    else:
        sub_y, sub_u, sub_f = _take(blocks_y, pos), _take(blocks_u, pos), _take(free_all, pos)
    th = theta[pos]
    cost, jtj, jte = output_error_sums(th, orders, sub_y, sub_u, sub_f)
    m = np.full(pos.size, 1e-3)
    nu = np.full(pos.size, 2.0)
    it = np.zeros(pos.size, dtype=int)
    conv = np.zeros(pos.size, dtype=bool)
    eye = np.eye(p)

    def retire(done: np.ndarray) -> None:
        theta[pos[done]] = th[done]
        cost_all[pos[done]] = cost[done]
        info_all[pos[done]] = jtj[done]
        conv_all[pos[done]] = conv[done]
        iters_all[pos[done]] = it[done]

    ref_cost = cost.copy()                  # the cost STALL_ITERATIONS iterations ago
    pinned = np.zeros(pos.size, dtype=bool)  # a pole on the stability boundary
    for _ in range(options.max_iterations + 1):
        diag = np.einsum("gii->gi", jtj)
        scale = 1.0 + np.max(np.abs(th), axis=1)
        threshold = STATISTICAL_TOLERANCE**2 * cost / dof
        damped = jtj + (m[:, None] * diag)[:, :, None] * eye
        step, solved_step, _ = solve_spd(damped, jte)
        step = np.where(solved_step[:, None], step, 0.0)
        # the stopping rule looks at the undamped Gauss–Newton step (a trace of damping
        # keeps it defined where the model is over-parametrised); its decrease is never
        # smaller than the damped step's, so only groups whose damped step would pass need it
        if options.statistical:
            maybe = solved_step & ((np.einsum("gi,gi->g", step, jte) <= threshold)
                                   | (np.max(np.abs(step), axis=1)
                                      <= options.step_tolerance * scale))
        else:
            maybe = np.ones(pos.size, dtype=bool)
        done = np.zeros(pos.size, dtype=bool)
        idx = np.flatnonzero(maybe)
        if idx.size:
            jtj_c = jtj[idx]
            gn, solved, _ = solve_spd(jtj_c + (1e-12 * diag[idx])[:, :, None] * eye, jte[idx])
            gn = np.where(solved[:, None], gn, 0.0)
            decrement = np.einsum("gi,gi->g", gn, jte[idx])
            small = np.max(np.abs(gn), axis=1) <= options.step_tolerance * scale[idx]
            rule = (decrement <= threshold[idx]) | small if options.statistical else small
            done[idx] = solved & (rule | (decrement <= PRECISION * cost[idx]))
        conv = done
        act = ~done & (m <= MAX_DAMPING) & (it < options.max_iterations)
        # a search that has lowered its cost by less than the statistical threshold over the
        # last STALL_ITERATIONS iterations has stalled: it stops, unconverged
        check = (it > 0) & (it % STALL_ITERATIONS == 0)
        stall = threshold if options.statistical else PRECISION * cost
        act &= ~(check & (ref_cost - cost <= stall)) & ~pinned
        ref_cost = np.where(check, cost, ref_cost)
        if not act.any():
            break
        if np.count_nonzero(act) < 0.7 * act.size:
            retire(~act)
            keep = np.flatnonzero(act)
            (pos, th, cost, jtj, jte, m, nu, act, it, conv, dof, step, solved_step, ref_cost,
             pinned, diag) = (x[keep] for x in (pos, th, cost, jtj, jte, m, nu, act, it, conv,
                                                dof, step, solved_step, ref_cost, pinned, diag))
            sub_y, sub_u, sub_f = _take(sub_y, keep), _take(sub_u, keep), _take(sub_f, keep)
        step = np.where((act & solved_step)[:, None], step, 0.0)
        trial = th + step
        stable = is_stable(denominators(trial, orders.na))
        trial = np.where(stable[:, None], trial, th)
        trial_cost, trial_jtj, trial_jte = output_error_sums(trial, orders, sub_y, sub_u,
                                                             sub_f)
        accept = act & solved_step & stable & (trial_cost < cost)
        # the optimum lies beyond the stability boundary when a step out of a model whose pole
        # already touches it is refused: the search ends there, unconverged
        touching = act & ~stable
        if touching.any():
            edge = np.flatnonzero(touching)
            near = ~is_stable(denominators(th[edge], orders.na)
                              * BOUNDARY_SCALE[: orders.na + 1])
            pinned[edge[near]] = True
        # Nielsen's damping update: by how well the quadratic model predicted the decrease
        # (JᵀJ + mD) δ = Jᵀe, so the predicted decrease 2δᵀJᵀe − δᵀJᵀJδ = δᵀJᵀe + m δᵀDδ
        predicted = np.einsum("gi,gi->g", step, jte + m[:, None] * diag * step)
        with np.errstate(divide="ignore", invalid="ignore"):
            rho = np.where(predicted > 0, (cost - trial_cost) / predicted, 0.0)
        shrink = np.maximum(1.0 / 3.0, 1.0 - (2.0 * np.clip(rho, 0.0, 1.0) - 1.0) ** 3)
        if accept.all():
            th, cost, jtj, jte = trial, trial_cost, trial_jtj, trial_jte
        elif accept.any():
            th = np.where(accept[:, None], trial, th)
            cost = np.where(accept, trial_cost, cost)
            jtj = np.where(accept[:, None, None], trial_jtj, jtj)
            jte = np.where(accept[:, None], trial_jte, jte)
        m = np.where(accept, np.maximum(m * shrink, 1e-12), np.where(act, m * nu, m))
        nu = np.where(accept, 2.0, np.where(act, nu * 2.0, nu))
        it += act
    retire(np.ones(pos.size, dtype=bool))
    return theta, cost_all, info_all, conv_all, iters_all


def _projected(psi: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """``psi`` (rows, p) minus its least-squares fit by the columns of ``basis``."""
    if basis.shape[1] == 0:
        return psi
    coef = np.linalg.lstsq(basis, psi, rcond=1e-12)[0]
    return psi - basis @ coef


def _scipy_least_squares(start: np.ndarray, ok: np.ndarray, orders: Orders, blocks_y, blocks_u,
                         blocks_free, options: IterativeOptions):
    theta = start.copy()
    k0 = orders.first_row
    na = orders.na
    free_all = blocks_free if blocks_free is not None else [None] * len(blocks_y)
    converged = np.zeros(len(theta), dtype=bool)
    iterations = np.zeros(len(theta), dtype=int)
    for j in np.flatnonzero(ok):
        ys = [y[:, j:j + 1] for y in blocks_y]
        us = [u[:, j:j + 1] for u in blocks_u]
        fs = [None if f is None else f[j:j + 1] for f in free_all]

        def pieces(th, ys=ys, us=us, fs=fs):
            """(residual, ψ, basis) of every record of group j at ``th``, rows k ≥ k0."""
            th = th[None]
            a = denominators(th, na)
            out = []
            for y, u, f in zip(ys, us, fs, strict=True):
                y_sim, w = simulate(th, na, orders.nk, u)
                e = y - y_sim
                basis = None
                sel = free_records(f if na else None)
                if sel is not None:
                    gi, ei = sel
                    basis = transient_basis(a, gi, y.shape[0], k0)
                    t = fit_transient(basis, e[:, gi, ei], k0, na)
                    y_sim[:, gi, ei] += t
                    e[:, gi, ei] -= t
                v = iir(a, y_sim)
                psi = lag_stack(np.moveaxis(v, 0, -1), np.moveaxis(w, 0, -1), orders)[0]
                rows = y.shape[0] - k0
                for r in range(y.shape[2]):
                    ps = psi[:, r * rows:(r + 1) * rows].T
                    if sel is not None and r in set(ei.tolist()):
                        col = int(np.flatnonzero(ei == r)[0])
                        gb = np.column_stack([basis[k0 - i: y.shape[0] - i, col, 0]
                                              for i in range(na)])
                        ps = _projected(ps, gb)
                    out.append((e[k0:, 0, r], ps))
            return out

        def residuals(th):
            return np.concatenate([e for e, _ in pieces(th)])

        def jacobian(th):
            return np.concatenate([-ps for _, ps in pieces(th)])

        res = least_squares(residuals, theta[j], jac=jacobian, method="lm",
                            xtol=options.step_tolerance, ftol=1e-12, gtol=1e-12,
                            max_nfev=100 * (orders.n_params + 1))
        iterations[j] = int(res.nfev)
        if np.all(np.isfinite(res.x)) and is_stable(denominators(res.x[None], na))[0]:
            theta[j] = res.x
            converged[j] = bool(res.status > 0)
    return theta, None, None, converged, iterations


def output_error(start: LinearFit, orders: Orders, blocks_y: list[np.ndarray],
                 blocks_u: list[np.ndarray], options: IterativeOptions | None = None,
                 solver: str = "lm",
                 blocks_free: list[np.ndarray | None] | None = None) -> LinearFit:
    """Minimise the simulation error of every group from ``start`` (usually SRIV).

    Parameters
    ----------
    start : LinearFit
    orders : Orders
    blocks_y, blocks_u : list of ndarray, shape (samples, groups, experiments)
        Sample-major blocks.
    options : IterativeOptions, optional
    solver : {"lm", "least_squares"}
    blocks_free : list, optional
        Per block, the records whose initial state is estimated (``(groups, experiments)``
        bool, or None).

    Returns
    -------
    LinearFit
        With the output-error residual sum of squares, covariance ``σ̂² (Σ ψψᵀ)⁻¹``,
        ``converged`` and ``iterations``.
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    options = options or IterativeOptions()
    ok = start.ok.copy()
    theta0 = np.where(ok[:, None], start.theta, 0.0)
    a0 = stabilize(denominators(theta0, orders.na))
    theta0 = np.concatenate([a0[:, 1:], theta0[:, orders.na:]], axis=1)
    run = _levenberg_marquardt if solver == "lm" else _scipy_least_squares
    theta, rss, info, converged, iterations = run(theta0, ok, orders, blocks_y, blocks_u,
                                                  blocks_free, options)
    extra = nuisance_count(blocks_free, theta.shape[0], orders.na)
    if info is None:
        safe = np.where(ok[:, None], theta, 0.0)
        rss, n_rows, _info, cov = output_error_statistics(safe, orders, blocks_y, blocks_u,
                                                          blocks_free)
    else:
        n_rows = np.full(theta.shape[0], sum(y.shape[2] * (y.shape[0] - orders.first_row)
                                             for y in blocks_y))
        inv, _ = inverse_spd(np.where(ok[:, None, None], info, np.eye(orders.n_params)))
        dof = np.maximum(n_rows - orders.n_params - extra, 1)
        cov = inv * (rss / dof)[:, None, None]
    theta = np.where(ok[:, None], theta, np.nan)
    return LinearFit(theta, ok, np.where(ok, rss, np.nan), n_rows, cov, start.reason.copy(),
                     converged & ok, iterations, extra, start.reference)
