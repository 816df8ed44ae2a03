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

from motorid.ident.experiment import Orders
from motorid.ident.filtering import denominators, iir, simulate
from motorid.ident.model import Model
from motorid.ident.regressors import cross_sums

__all__ = ["fisher_information", "cramer_rao_bound"]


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


def cramer_rao_bound(model: Model, u: np.ndarray | Sequence[np.ndarray],
                     sigma: float) -> np.ndarray:
    """Cramér–Rao bound (inverse Fisher information) on the covariance of ``theta``.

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
        If the input does not excite the model enough to determine every parameter.

    Examples
    --------
    >>> import numpy as np
    >>> from motorid.ident import Model
    >>> m = Model([-0.92439, 0.12873, 0.05414, 0.0276], 2, 2, 1, 0.1)
    >>> crb = cramer_rao_bound(m, [np.r_[0.0, np.ones(31)]] * 200, sigma=0.012)
    >>> bool(np.all(np.sqrt(np.diag(crb)) < 0.05))
    True
    """
    info = fisher_information(model, u, sigma)
    scale = np.sqrt(np.diag(info))
    if np.any(scale == 0):
        raise ValueError("the input leaves a parameter undetermined (zero information); "
                         "excite the system with a step from rest, PRBS or multisine")
    s = info / np.outer(scale, scale)
    ev = np.linalg.eigvalsh(s)
    if ev[0] <= 1e-12 * ev[-1]:
        raise ValueError(f"the Fisher information is singular (reciprocal condition "
                         f"{ev[0] / ev[-1]:.1e}): the input does not excite every parameter")
    return np.linalg.inv(s) / np.outer(scale, scale)
