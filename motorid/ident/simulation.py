"""The output-error residual ``y − B/A u`` of every group and its Gauss–Newton sums.

Shared by output error (its cost and normal equations), IV and SRIV (their statistics)
and the Cramér–Rao bound. ``ψ_k = ∂ŷ_k/∂θ`` are the lags of ``−ŷ/A`` and of ``u/A``.
Records marked free (see :mod:`motorid.ident.initial_state`) get the least-squares free
response added to their simulation, and their sums are projected on its complement.
"""

from __future__ import annotations

import numpy as np

from motorid.ident.experiment import Orders
from motorid.ident.filtering import denominators, fir, iir, numerators
from motorid.ident.initial_state import (
    fit_transient,
    free_records,
    projection_correction,
    sum_over_groups,
    transient_basis,
)
from motorid.ident.normal_equations import inverse_spd
from motorid.ident.regressors import arx_columns, cross_sums

__all__ = ["output_error_sums", "output_error_statistics", "nuisance_count"]


def nuisance_count(blocks_free: list[np.ndarray | None] | None, n_groups: int,
                   na: int) -> np.ndarray:
    """Initial-state parameters estimated per group (``na`` per free record)."""
    out = np.zeros(n_groups, dtype=int)
    if blocks_free is None or na == 0:
        return out
    for free in blocks_free:
        if free is not None:
            out += na * np.count_nonzero(free, axis=1)
    return out


def output_error_sums(theta: np.ndarray, orders: Orders, blocks_y: list[np.ndarray],
                      blocks_u: list[np.ndarray],
                      blocks_free: list[np.ndarray | None] | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cost ``Σ e²``, ``Σ ψψᵀ`` and ``Σ ψ e`` per group at ``theta`` (two IIR passes).

    ``w = u/A`` gives ``ŷ = B w`` and the ``b`` gradients; ``v = ŷ/A`` the ``a`` gradients.

    Parameters
    ----------
    theta : ndarray, shape (groups, p)
        Stable models (an unstable one overflows).
    orders : Orders
    blocks_y, blocks_u : list of ndarray, shape (samples, groups, experiments)
    blocks_free : list of (ndarray of bool, shape (groups, experiments), or None), optional
        Records whose initial state is estimated.
    """
    p = orders.n_params
    na = orders.na
    k0 = orders.first_row
    a = denominators(theta, na)
    b = numerators(theta, na, orders.nk)
    g = theta.shape[0]
    cost = np.zeros(g)
    jtj = np.zeros((g, p, p))
    jte = np.zeros((g, p))
    psi = arx_columns(orders, 0, 1)
    for i, (y, u) in enumerate(zip(blocks_y, blocks_u, strict=True)):
        w = iir(a, u)
        y_sim = fir(b, w)
        e = np.empty_like(y)
        e[:k0] = 0.0
        np.subtract(y[k0:], y_sim[k0:], out=e[k0:])
        sel = free_records(blocks_free[i] if blocks_free is not None and na else None)
        basis = None
        if sel is not None:
            gi, ei = sel
            basis = transient_basis(a, gi, y.shape[0], k0)
            t = fit_transient(basis, e[:, gi, ei], k0, na)
            y_sim[:, gi, ei] += t
            e[k0:, gi, ei] -= t[k0:]
        cost += np.einsum("kge,kge->g", e[k0:], e[k0:])
        v = iir(a, y_sim)
        s = cross_sums(v, w, v, w, orders, target=e)
        jtj += s[:, :, :p]
        jte += s[:, :, p]
        if sel is not None:
            gi, ei = sel
            sub = [v[:, gi, ei][:, :, None], w[:, gi, ei][:, :, None], basis]
            corr = projection_correction(sub, 2, psi, psi, k0, na)
            jtj -= np.moveaxis(sum_over_groups(corr, gi, g), -1, 0)
    return cost, jtj, jte


def output_error_statistics(theta: np.ndarray, orders: Orders, blocks_y: list[np.ndarray],
                            blocks_u: list[np.ndarray],
                            blocks_free: list[np.ndarray | None] | None = None
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residual sum of squares of ``y − B/A u`` and ``Σ ψψᵀ`` at ``theta`` per group.

    Returns
    -------
    rss, n_rows, information, covariance
        ``information = Σ ψψᵀ`` (projected for free records); ``covariance = σ̂² (Σ ψψᵀ)⁻¹``
        with ``σ̂² = rss/(N − p − initial-state parameters)``.
    """
    g = theta.shape[0]
    rss, info, _ = output_error_sums(theta, orders, blocks_y, blocks_u, blocks_free)
    rows = sum(y.shape[2] * (y.shape[0] - orders.first_row) for y in blocks_y)
    inv, _ = inverse_spd(info)
    extra = nuisance_count(blocks_free, g, orders.na)
    dof = np.maximum(rows - orders.n_params - extra, 1)
    cov = inv * (rss / dof)[:, None, None]
    return rss, np.full(g, rows), info, cov
