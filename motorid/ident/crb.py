"""The Cramér–Rao bound of the output-error model under white Gaussian output noise.

For ``y_k = B/A u_k + e_k`` with ``e_k ~ N(0, σ²)`` independent, the Fisher information of
``theta`` is ``Σ_k ψ_k ψ_kᵀ / σ²`` with ``ψ_k = ∂ŷ_k/∂θ`` (lags of ``−ŷ/A`` and ``u/A``),
so no unbiased estimator has a covariance below its inverse. It depends only on the model,
the input and σ: a user can see what error an excitation design allows before running it.
The sum runs over the rows the estimators use (``k ≥ max(na, nk + nb − 1)``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from motorid.ident.arx import collinearity_reason
from motorid.ident.experiment import Orders
from motorid.ident.filtering import denominators, iir, simulate
from motorid.ident.model import Model
from motorid.ident.regressors import cross_sums, lag_stack

__all__ = ["fisher_information", "cramer_rao_bound", "gradient_matrix"]


def _input_blocks(u: np.ndarray | Sequence[np.ndarray], orders: Orders) -> list[np.ndarray]:
    items = [np.asarray(u, dtype=float)] if isinstance(u, np.ndarray) else \
        [np.asarray(x, dtype=float) for x in u]
    if not items:
        raise ValueError("u is empty; pass an input record or a list of them")
    by_len: dict[int, list[np.ndarray]] = {}
    for i, x in enumerate(items):
        x2 = x[None, :] if x.ndim == 1 else x
        if x2.ndim != 2:
            raise ValueError(f"u[{i}] must be 1-D (samples) or 2-D (experiments × samples)")
        if not np.isfinite(x2).all():
            raise ValueError(f"u[{i}] contains NaN or inf")
        if x2.shape[1] <= orders.first_row:
            raise ValueError(f"u[{i}] has {x2.shape[1]} samples; the orders need more than "
                             f"{orders.first_row}")
        by_len.setdefault(x2.shape[1], []).append(x2)
    # sample-major, one group: (samples, 1, experiments)
    return [np.ascontiguousarray(np.concatenate(parts).T[:, None, :])
            for _n, parts in sorted(by_len.items())]


def fisher_information(model: Model, u: np.ndarray | Sequence[np.ndarray],
                       sigma: float) -> np.ndarray:
    """Fisher information ``Σ ψψᵀ / σ²`` of ``model.theta`` for input(s) ``u``.

    Parameters
    ----------
    model : Model
        The (true or assumed) system.
    u : ndarray or list of ndarray
        One input record (1-D), a batch (2-D, experiments × samples) or a list of them;
        the information of independent experiments adds up.
    sigma : float
        Standard deviation of the white output noise, > 0.
    """
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma (output noise standard deviation) must be > 0, got {sigma!r}")
    orders = model.orders
    theta = model.theta[None]
    a = denominators(theta, orders.na)
    info = np.zeros((orders.n_params, orders.n_params))
    for block in _input_blocks(u, orders):
        y_sim, w = simulate(theta, orders.na, orders.nk, block)
        v = iir(a, y_sim)
        info += cross_sums(v, w, v, w, orders)[0, :, :orders.n_params]
    return info / sigma**2


def gradient_matrix(model: Model, u: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
    """``Ψ``: the rows ``ψ_kᵀ = ∂ŷ_k/∂θ`` of every record (rows × p); ``ΨᵀΨ/σ²`` is the
    Fisher information."""
    orders = model.orders
    theta = model.theta[None]
    a = denominators(theta, orders.na)
    parts = []
    for block in _input_blocks(u, orders):
        y_sim, w = simulate(theta, orders.na, orders.nk, block)
        v = iir(a, y_sim)
        parts.append(lag_stack(np.moveaxis(v, 0, -1), np.moveaxis(w, 0, -1), orders)[0].T)
    return np.concatenate(parts)


def cramer_rao_bound(model: Model, u: np.ndarray | Sequence[np.ndarray],
                     sigma: float) -> np.ndarray:
    """Cramér–Rao bound (inverse Fisher information) on the covariance of ``theta``.

    Computed from the SVD of the gradient matrix ``Ψ`` with unit-norm columns, so that its
    accuracy depends on the condition of ``Ψ``, not of ``ΨᵀΨ`` (its square), and does not
    depend on the units of ``u`` and ``y``.

    Parameters
    ----------
    model, u, sigma
        As in :func:`fisher_information`.

    Returns
    -------
    ndarray, shape (p, p)

    Raises
    ------
    ValueError
        If the input leaves a parameter (or a combination of them) undetermined: ``Ψ`` is
        numerically rank deficient (smallest singular value of the scaled ``Ψ`` below
        ``max(rows, p) · eps`` times the largest); the message names the combination.

    Examples
    --------
    >>> import numpy as np
    >>> from motorid.ident import Model
    >>> m = Model([-0.92439, 0.12873, 0.05414, 0.0276], 2, 2, 1, 0.1)
    >>> crb = cramer_rao_bound(m, [np.r_[0.0, np.ones(31)]] * 200, sigma=0.012)
    >>> bool(np.all(np.sqrt(np.diag(crb)) < 0.05))
    True
    """
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma (output noise standard deviation) must be > 0, got {sigma!r}")
    psi = gradient_matrix(model, u)
    scale = np.linalg.norm(psi, axis=0)
    if np.any(scale == 0):
        names = ", ".join(n for n, z in zip(_param_names(model.orders), scale == 0,
                                            strict=True) if z)
        raise ValueError(f"the input leaves {names} undetermined (zero information); "
                         "excite the system with a step from rest, PRBS or multisine")
    r = np.linalg.qr(psi / scale, mode="r")
    _, sv, vt = np.linalg.svd(r)
    if sv[-1] <= max(psi.shape) * np.finfo(float).eps * sv[0]:
        why = collinearity_reason(vt[-1], model.orders, what="output gradients")
        raise ValueError(f"the Fisher information is singular (reciprocal condition "
                         f"{(sv[-1] / sv[0]) ** 2:.1e}): {why.split(': ', 1)[1]}")
    inv = (vt.T / sv**2) @ vt
    return sigma**2 * inv / np.outer(scale, scale)


def _param_names(orders: Orders) -> list[str]:
    return ([f"a{i}" for i in range(1, orders.na + 1)]
            + [f"b{j}" for j in range(1, orders.nb + 1)])
