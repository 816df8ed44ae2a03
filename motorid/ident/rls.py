"""Recursive least squares with exponential forgetting, for live estimates during a run.

The estimator keeps the (exponentially weighted) information form of the ARX normal
equations, ``R = Σ λ^{n−k} φ_k φ_kᵀ`` and ``r = Σ λ^{n−k} φ_k y_k``, updated once per
block of samples without a Python loop over the samples. ``theta = R⁻¹ r`` is therefore the
weighted least-squares estimate of everything seen so far — with ``λ = 1`` exactly the batch
ARX estimate — and ``P = R⁻¹`` is the classic RLS matrix.
"""

from __future__ import annotations

import numpy as np

from motorid.ident.experiment import check_orders
from motorid.ident.model import Model
from motorid.ident.normal_equations import solve_spd
from motorid.ident.regressors import lag_stack

__all__ = ["RecursiveLeastSquares"]


class RecursiveLeastSquares:
    """Recursive ARX least squares over blocks of samples.

    Parameters
    ----------
    na, nb, nk : int
        Orders and input delay.
    forgetting : float
        ``λ`` in (0, 1]; the weight of a sample ``m`` samples old is ``λ^m``
        (memory of about ``1/(1 − λ)`` samples). 1 keeps everything.
    dt : float, optional
        Sample period, needed only by :meth:`model`.
    initial_theta, initial_covariance : array_like, optional
        A prior: ``θ₀`` and ``P₀`` (e.g. the previous session's model). Without them
        ``theta`` is NaN until the data determine every parameter.

    Examples
    --------
    >>> import numpy as np
    >>> rls = RecursiveLeastSquares(2, 2, 1)
    >>> u = np.r_[0.0, np.ones(31)]
    >>> y = Model([-0.9, 0.2, 0.1, 0.05], 2, 2, 1, 0.1).simulate(u)
    >>> np.round(rls.update(u, y), 6)
    array([-0.9 ,  0.2 ,  0.1 ,  0.05])
    """

    def __init__(self, na: int = 2, nb: int = 2, nk: int = 1, forgetting: float = 1.0,
                 dt: float | None = None, initial_theta: np.ndarray | None = None,
                 initial_covariance: np.ndarray | None = None) -> None:
        self.orders = check_orders(na, nb, nk)
        if not (0.0 < forgetting <= 1.0):
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}")
        if dt is not None and not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt (sample period, s) must be > 0, got {dt!r}")
        self.forgetting = float(forgetting)
        self.dt = dt
        p = self.orders.n_params
        self._info = np.zeros((p, p))
        self._r = np.zeros(p)
        self._syy = 0.0
        self._weight = 0.0      # Σ λ^{n−k}: effective number of rows
        self.n_samples = 0      # rows used (unweighted)
        self.theta = np.full(p, np.nan)
        if (initial_theta is None) != (initial_covariance is None):
            raise ValueError("give both initial_theta and initial_covariance, or neither")
        if initial_theta is not None:
            th = np.asarray(initial_theta, dtype=float).reshape(-1)
            p0 = np.asarray(initial_covariance, dtype=float)
            if th.shape != (p,) or p0.shape != (p, p):
                raise ValueError(f"initial_theta must have {p} entries and initial_covariance "
                                 f"be {p}×{p}")
            self._info = np.linalg.inv(p0)
            self._r = self._info @ th
            self._syy = float(th @ self._r)
            self.theta = th.copy()
        self._u_hist = np.zeros(0)
        self._y_hist = np.zeros(0)

    def new_experiment(self) -> None:
        """Start a new record: later rows do not reach back into the previous one.

        ``theta`` and ``P`` are kept.
        """
        self._u_hist = np.zeros(0)
        self._y_hist = np.zeros(0)

    def update(self, u_block: np.ndarray, y_block: np.ndarray) -> np.ndarray:
        """Add a block of samples of the current experiment and return the new ``theta``.

        Parameters
        ----------
        u_block, y_block : array_like, shape (m,)
            The next samples; the first rows use the end of the previous block as lags.
        """
        u = np.asarray(u_block, dtype=float).reshape(-1)
        y = np.asarray(y_block, dtype=float).reshape(-1)
        if u.shape != y.shape:
            raise ValueError(f"u_block and y_block must have the same length, got {u.size} "
                             f"and {y.size}")
        if not (np.isfinite(u).all() and np.isfinite(y).all()):
            raise ValueError("u_block or y_block contains NaN or inf")
        k0 = self.orders.first_row
        uu = np.concatenate([self._u_hist, u])
        yy = np.concatenate([self._y_hist, y])
        start_row = max(len(self._u_hist), k0)
        if len(uu) > start_row:
            # rows start_row..len−1 of this record; lag_stack starts at k0 so offset the view
            off = start_row - k0
            x = lag_stack(yy[None, None, off:], uu[None, None, off:], self.orders,
                          target=True)[0]
            m = x.shape[1]
            lam = self.forgetting
            w = lam ** np.arange(m - 1, -1, -1) if lam < 1.0 else np.ones(m)
            decay = lam ** m
            xw = x * w
            self._info = decay * self._info + xw[1:] @ x[1:].T
            self._r = decay * self._r + xw[1:] @ x[0]
            self._syy = decay * self._syy + float(xw[0] @ x[0])
            self._weight = decay * self._weight + float(w.sum())
            self.n_samples += m
            sol, ok, _ = solve_spd(self._info[None], self._r[None])
            if ok[0]:
                self.theta = sol[0]
        keep = min(len(uu), k0)
        self._u_hist = uu[len(uu) - keep:].copy()
        self._y_hist = yy[len(yy) - keep:].copy()
        return self.theta.copy()

    @property
    def P(self) -> np.ndarray:
        """``R⁻¹``, the RLS matrix (parameter covariance divided by the noise variance)."""
        return np.linalg.pinv(self._info)

    @property
    def noise_variance(self) -> float:
        """Weighted mean squared one-step residual of the current ``theta``."""
        if not np.all(np.isfinite(self.theta)) or self._weight <= self.orders.n_params:
            return float("nan")
        rss = self._syy - 2 * self.theta @ self._r + self.theta @ self._info @ self.theta
        return max(float(rss), 0.0) / (self._weight - self.orders.n_params)

    @property
    def covariance(self) -> np.ndarray:
        """Parameter covariance ``σ̂² P``."""
        return self.noise_variance * self.P

    def model(self) -> Model:
        """The current estimate as a :class:`Model` (method ``"rls"``; needs ``dt``)."""
        if self.dt is None:
            raise ValueError("RecursiveLeastSquares was created without dt; pass dt=...")
        if not np.all(np.isfinite(self.theta)):
            raise ValueError("no estimate yet: the samples so far do not determine every "
                             "parameter (poor excitation or too few samples)")
        o = self.orders
        return Model(self.theta, o.na, o.nb, o.nk, self.dt, "rls", self.covariance,
                     self.noise_variance, self.n_samples,
                     self.noise_variance * (self._weight - o.n_params) / max(self._weight, 1))
