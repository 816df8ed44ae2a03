"""Sliding-window instrumental-variable estimates with their covariance, in bounded memory.

A window of ``W`` seconds is the sum of ``W / hop`` sub-windows. Each sub-window keeps only
sums: ``Zᵀ Φ`` and ``Zᵀ y`` (the IV normal equations), the row count, and the lag products
of ``V(k) = ζ(k) [y(k), φ(k)ᵀ]``, from which the heteroscedasticity- and
autocorrelation-consistent (HAC, Bartlett-weighted Newey–West) covariance of the estimate
is formed for *its own* residuals ``e = y − φᵀθ̂`` once ``θ̂`` is known::

    θ̂ = (Zᵀ Φ)⁻¹ Zᵀ y,     Cov θ̂ = (Zᵀ Φ)⁻¹ S (Zᵀ Φ)⁻ᵀ,
    S = Σ_{|l| ≤ m} (1 − |l|/(m+1)) Σ_k ζ(k) e(k) e(k−l) ζ(k−l)ᵀ

(``S`` is quadratic in ``θ̂``: with ``w = [1, −θ̂]``, ``ζ(k) e(k) = V(k) w``). The memory is
``W / hop`` sub-windows of ``p² (p+1)²`` numbers each, whatever the run's length.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from motorid.monitor.regression import Rows

__all__ = ["WindowEstimate", "SlidingWindow", "HacSums", "HAC_LAGS", "accumulate", "bartlett"]

HAC_LAGS = 10
"""Lags of the Newey–West sum: the equation error of an encoder's mean speed is a moving
average of a few samples (its quantisation differenced, through the model's poles)."""


@dataclass(frozen=True)
class WindowEstimate:
    """One window's estimate: ``theta`` and its ``covariance``, from ``n_rows`` rows that
    end at device time ``t_end`` (s), out of ``n_samples`` samples in the window."""

    theta: np.ndarray
    covariance: np.ndarray
    n_rows: int
    n_samples: int
    t_end: float

    @property
    def std(self) -> np.ndarray:
        """Standard deviations of ``theta``."""
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))


def bartlett(lags: int) -> np.ndarray:
    """Newey–West weights ``1 − l/(m+1)``, ``l = 0 … m``."""
    return 1.0 - np.arange(lags + 1) / (lags + 1)


class HacSums:
    """Additive sums of one stretch of rows: ``ZᵀΦ``, ``Zᵀy``, the Bartlett-weighted lag
    products of ``vec V(k)``, and the row count."""

    def __init__(self, p: int) -> None:
        self.p = p
        self.zphi = np.zeros((p, p))
        self.zy = np.zeros(p)
        self.vv = np.zeros((p * (p + 1), p * (p + 1)))
        self.n_rows = 0
        self.n_samples = 0

    def add(self, other: HacSums) -> None:
        """Add another stretch's sums to these."""
        self.zphi += other.zphi
        self.zy += other.zy
        self.vv += other.vv
        self.n_rows += other.n_rows
        self.n_samples += other.n_samples

    def solve(self, t_end: float) -> WindowEstimate | None:
        """The estimate and its HAC covariance, or ``None`` when ``ZᵀΦ`` is singular."""
        p = self.p
        if self.n_rows <= 2 * p:
            return None
        try:
            theta = np.linalg.solve(self.zphi, self.zy)
            inv = np.linalg.inv(self.zphi)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(theta)):
            return None
        w = np.r_[1.0, -theta]
        # S_ac = Σ_bd w_b w_d M[(a,b),(c,d)]
        m4 = self.vv.reshape(p, p + 1, p, p + 1)
        s = np.einsum("abcd,b,d->ac", m4, w, w)
        s = 0.5 * (s + s.T)
        cov = inv @ s @ inv.T
        return WindowEstimate(theta, 0.5 * (cov + cov.T), self.n_rows, self.n_samples, t_end)


class SlidingWindow:
    """Sliding-window IV estimates every ``hop`` samples over the last ``window`` samples.

    Parameters
    ----------
    p : int
        Parameters.
    window, hop : int
        Samples; ``window`` a multiple of ``hop``.
    lags : int
        Newey–West lags.
    """

    def __init__(self, p: int, window: int, hop: int, lags: int = HAC_LAGS) -> None:
        if hop < 1 or window < hop or window % hop:
            raise ValueError(f"the window ({window} samples) must be a whole number of hops "
                             f"({hop} samples)")
        self.p, self.window, self.hop, self.lags = p, window, hop, lags
        self.weights = bartlett(lags)
        self._subs: deque[HacSums] = deque(maxlen=window // hop)
        self._current = HacSums(p)
        self._carry = np.zeros((0, p * (p + 1)))

    def restart(self) -> None:
        """A gap: no lag product spans it."""
        self._carry = np.zeros((0, self.p * (self.p + 1)))

    @property
    def filled(self) -> bool:
        """Whether a whole window has been seen."""
        return len(self._subs) == self._subs.maxlen

    def update(self, rows: Rows, t: np.ndarray) -> list[WindowEstimate]:
        """Add the rows of a block; the estimates of every window that ended in it."""
        out = []
        start = 0
        n = len(rows.y)
        while start < n:
            take = min(n - start, self.hop - self._current.n_samples)
            sl = slice(start, start + take)
            self._add(rows, sl)
            start += take
            if self._current.n_samples == self.hop:
                self._subs.append(self._current)
                self._current = HacSums(self.p)
                if self.filled:
                    total = HacSums(self.p)
                    for sub in self._subs:
                        total.add(sub)
                    est = total.solve(float(t[start - 1]))
                    out.append(est if est is not None else
                               WindowEstimate(np.full(self.p, np.nan),
                                              np.full((self.p, self.p), np.nan),
                                              total.n_rows, total.n_samples,
                                              float(t[start - 1])))
        return out

    def _add(self, rows: Rows, sl: slice) -> None:
        self._carry = accumulate(self._current, rows, sl, self._carry, self.weights)


def accumulate(sums: HacSums, rows: Rows, sl: slice, carry: np.ndarray,
               weights: np.ndarray) -> np.ndarray:
    """Add ``rows[sl]`` to ``sums``; ``carry`` holds the last rows of ``V`` before them (for
    the lag products across the cut), and the new carry is returned."""
    p = sums.p
    lags = len(weights) - 1
    valid = rows.valid[sl]
    sums.n_samples += int(valid.size)
    z = rows.z[sl] * valid[:, None]
    phi = rows.phi[sl]
    y = rows.y[sl]
    sums.zphi += z.T @ phi
    sums.zy += z.T @ y
    sums.n_rows += int(valid.sum())
    # V(k) = ζ(k) [y(k), φ(k)ᵀ]: rows of length p (p + 1), zero where invalid
    psi = np.concatenate([y[:, None], phi], axis=1)
    v = (z[:, :, None] * psi[:, None, :]).reshape(len(y), p * (p + 1))
    c = len(carry)
    full = np.concatenate([carry, v]) if c else v
    m = len(v)
    acc = weights[0] * (v.T @ v)
    for lag in range(1, lags + 1):
        first = max(c, lag)
        if first >= c + m:
            break
        later = full[first:]
        earlier = full[first - lag:c + m - lag]
        cross = later.T @ earlier
        acc += weights[lag] * (cross + cross.T)
    sums.vv += acc
    return full[-lags:].copy() if lags else full[:0].copy()
