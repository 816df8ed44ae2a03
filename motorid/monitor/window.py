"""Sliding-window instrumental-variable estimates with their covariance, in bounded memory.

A window of ``W`` seconds is the sum of ``W / hop`` sub-windows. Each sub-window keeps only
sums: ``Zᵀ Φ`` and ``Zᵀ y`` (the IV normal equations), the row count, and the lag products
of the batch sums ``H_j = Σ_{k in batch j} V(k)`` of ``V(k) = ζ(k) [y(k), φ(k)ᵀ]`` over
batches of :data:`HAC_BATCH` samples, from which the autocorrelation-consistent
covariance of the estimate (batch means, with the neighbouring batches' products at
weight ½) is formed for *its own* residuals ``e = y − φᵀθ̂`` once ``θ̂`` is known::

    θ̂ = (Zᵀ Φ)⁻¹ Zᵀ y,     Cov θ̂ = (Zᵀ Φ)⁻¹ S (Zᵀ Φ)⁻ᵀ,
    S = Σ_j g_j g_jᵀ + ½ Σ_j (g_j g_{j−1}ᵀ + g_{j−1} g_jᵀ),   g_j = Σ_{k in batch j} ζ(k) e(k)

(``S`` is quadratic in ``θ̂``: with ``w = [1, −θ̂]``, ``g_j = H_j w``). The memory is
``W / hop`` sub-windows of ``p² (p+1)²`` numbers each, whatever the run's length.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from motorid.monitor.regression import Rows

__all__ = ["WindowEstimate", "SlidingWindow", "HacSums", "BatchState", "HAC_BATCH",
           "accumulate"]

HAC_BATCH = 20
"""Samples per batch of the covariance's batch means: many times the correlation length of
the equation error (an encoder's mean speed has its quantisation differenced, through the
model's poles: a moving average of a few samples)."""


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
    batch : int
        Samples per batch of the covariance's batch means.
    """

    def __init__(self, p: int, window: int, hop: int, batch: int = HAC_BATCH) -> None:
        if hop < 1 or window < hop or window % hop:
            raise ValueError(f"the window ({window} samples) must be a whole number of hops "
                             f"({hop} samples)")
        self.p, self.window, self.hop, self.batch = p, window, hop, batch
        self._subs: deque[HacSums] = deque(maxlen=window // hop)
        self._current = HacSums(p)
        self._state = BatchState(p * (p + 1))

    def restart(self) -> None:
        """A gap: no product spans it."""
        self._state.close(self._current)
        self._state.restart()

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
        accumulate(self._current, rows, sl, self._state, self.batch)
        if self._current.n_samples == self.hop:
            self._state.close(self._current)


class BatchState:
    """The batch in progress and the last complete one, carried from block to block."""

    def __init__(self, q: int) -> None:
        self.partial = np.zeros(q)
        self.count = 0
        self.prev: np.ndarray | None = None

    def close(self, sums: HacSums) -> None:
        """End the batch in progress (at a gap, or at the end of a piece)."""
        if self.count:
            _batches(sums, self, self.partial[None, :])
        self.partial = np.zeros_like(self.partial)
        self.count = 0

    def restart(self) -> None:
        """Forget everything (nothing spans a gap): the partial batch is dropped from the
        covariance's cross terms but its rows stay in the normal equations."""
        self.partial = np.zeros_like(self.partial)
        self.count = 0
        self.prev = None


def _batches(sums: HacSums, state: BatchState, h: np.ndarray) -> None:
    """Add complete batch sums ``h`` (rows): their products and the products of neighbours
    (Bartlett weight ½ at batch lag 1)."""
    sums.vv += h.T @ h
    cross = h[1:].T @ h[:-1] if len(h) > 1 else 0.0
    if state.prev is not None:
        cross = cross + np.outer(h[0], state.prev)
    if not np.isscalar(cross):
        sums.vv += 0.5 * (cross + cross.T)
    state.prev = h[-1].copy()


def accumulate(sums: HacSums, rows: Rows, sl: slice, state: BatchState,
               batch: int = HAC_BATCH) -> None:
    """Add ``rows[sl]`` to ``sums``, the covariance's products by batch means of
    ``batch`` samples (``state`` carries the batch in progress across calls)."""
    p = sums.p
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
    m = len(v)
    i = 0
    if state.count:
        i = min(batch - state.count, m)
        state.partial += v[:i].sum(axis=0)
        state.count += i
        if state.count == batch:
            state.close(sums)
    full = (m - i) // batch
    if full:
        h = v[i:i + full * batch].reshape(full, batch, -1).sum(axis=1)
        _batches(sums, state, h)
        i += full * batch
    if i < m:
        state.partial += v[i:].sum(axis=0)
        state.count += m - i
