"""Sliding-window estimates of the motor's physical parameters from its current, in bounded
memory.

When the device measures the armature current ``i`` (on the sample tick, as the speed), each
window also estimates ``R, L, K, J, b, Fc`` and the driver's dead-zone drop ``u_dz`` from the
two linear equations of the DC motor of :mod:`motorid.motor` and :mod:`motorid.rig`::

    u − u_dz sgn u = R i + L di/dt + K ω          (electrical)
    K i = J dω/dt + b ω + Fc sgn ω                (mechanical; K₁ = K₂ = K in SI units)

written for what a device samples: the voltage ``u[k]`` held over the period after instant
``k`` (after PWM), the current ``i[k]`` at instant ``k``, and the encoder's mean speed
``y[k+1]`` over the period ``[t_k, t_{k+1}]``. Both are exact over one period but for the
speed's shape inside it:

- **electrical**, the exact solution over a period with ω the period's weighted mean::

      i[k+1] = α i[k] + β u[k] + γ ω̃[k] + δ sgn u[k],      α = e^{−R T/L},  β = (1 − α)/R,
      γ = −β K,  δ = −β u_dz,   ω̃[k] = y[k+1] + κ (y[k+2] − y[k]) / 2

  (``ω̃`` is the speed weighted by the current's decay ``e^{−R (t_{k+1} − s)/L}``, whose
  centroid lies ``κ T`` after the period's middle; the slope is the mean speeds').
- **mechanical**, integrated against the hat ``Λ`` that peaks at ``t_k`` and spans two periods
  (so that ``y[k+1] − y[k] = ∫ Λ ω′``)::

      c[k] = (J/K) (y[k+1] − y[k]) / T + (b/K) (y[k] + y[k+1]) / 2 + (Fc/K) sgn ω

  with ``c[k] = ∫ Λ i / T`` the hat-weighted current, exact for the current's exponential
  shape inside each period (weights on ``i[k−1], i[k], i[k+1]`` from ``α``).

The seven coefficients ``[α, β, γ, δ, J/K, b/K, Fc/K]`` are one instrumental-variable
system of two rows a sample, with the sums, batch means and HAC covariance of
:mod:`motorid.monitor.window` (the batches hold both rows of each sample, so the covariance
has the two equations' cross terms). The instruments are uncorrelated with both measurement
noises: ``i[k−1]`` for ``i[k]`` (the current's noise is white), and the baseline model's
noise-free speed ``x̂`` (simulated from ``u`` alone, :mod:`motorid.monitor.regression`) for
the encoder's mean speed and its difference. So the estimate has no equation-error bias
from the current's noise or the encoder's quantisation; what remains is the speed's shape
inside a period (``O(T²)``). The physical parameters follow, their covariance by the delta
method::

    R = (1 − α)/β,  L = −R T / ln α,  K = −γ/β,  u_dz = −δ/β,  J = K·(J/K),  b = K·(b/K),
    Fc = K·(Fc/K)

``κ`` and the hat's weights depend on ``α``: the baseline's own fit gives it (two passes
over its session), and the monitored windows use the baseline's.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from motorid.monitor.regression import Rows
from motorid.monitor.window import BatchState, HacSums, SlidingWindow, accumulate

__all__ = ["PHYSICAL_NAMES", "PHYSICAL_UNITS", "PhysicalEstimate", "PhysicalRowBuilder",
           "PhysicalMonitor", "PhysicalChange", "fit_physical_baseline",
           "physical_parameters", "changes", "hat_weights", "NEEDS_CURRENT", "MOVED_SIGMAS"]

PHYSICAL_NAMES = ("R", "L", "K", "J", "b", "Fc", "u_dz")
"""The parameters a window estimates, in this order."""
PHYSICAL_UNITS = ("Ω", "H", "V·s/rad", "kg·m²", "N·m·s/rad", "N·m", "V")
COEFFICIENTS = ("alpha", "beta", "gamma", "delta", "J_per_K", "b_per_K", "Fc_per_K")
P = len(COEFFICIENTS)
ROWS_PER_SAMPLE = 2
LOOKAHEAD = 2
"""Samples after a row's instant ``k`` it needs (``y[k+2]``, ``i[k+1]``)."""
BATCH = 200
"""Samples per batch of the covariance's batch means (0.2 s at 1 kHz: 150 batches in a 30 s
window). Longer than θ's (:data:`~motorid.monitor.window.HAC_BATCH`): the mechanical
equation's error holds the encoder's quantisation twice differenced, whose sum telescopes
within a batch but whose edge terms the batch means' half weight at lag 1 leaves in, an
overstatement of the σ of b and Fc in proportion to 1 / BATCH (on the uno-drift rig, over 25
windows, the σ of b was 12× its largest error at 20 samples, 3.4× at 200)."""
HISTORY = 1 + LOOKAHEAD
"""Samples carried from block to block (``i[k−1]`` … ``y[k+2]``)."""

MOVED_SIGMAS = 3.0
"""An alarm names the physical parameter that moved most when it moved by this many σ
(of the difference, window and baseline); below, it says none has yet (a CUSUM alarm
comes before the first window that holds the change)."""

NEEDS_CURRENT = ("the physical parameters (R, L, K, J, b, Fc) need the motor current, which "
                 "{what}; monitoring the model θ only")


def _decay_terms(alpha: float) -> tuple[float, float, float]:
    """``κ`` and the hat weights' integrals ``F, G`` for the decay ``α = e^{−x}`` of one
    period: ``F = ∫₀¹ (1 − τ) e^{−x τ} dτ``, ``G = ∫₀¹ τ e^{−x τ} dτ``."""
    x = -math.log(alpha)
    if x < 1e-4:
        return x / 12.0, 0.5 - x / 6.0, 0.5 - x / 3.0
    e = (1.0 - alpha) / x
    g = (1.0 - alpha * (1.0 + x)) / (x * x)
    kappa = 0.5 - 1.0 / x + alpha / (1.0 - alpha)
    return kappa, e - g, g


def hat_weights(alpha: float) -> np.ndarray:
    """Weights of ``i[k−1], i[k], i[k+1]`` in ``c[k] = ∫ Λ i / T`` for a current that decays
    by ``α`` a period towards its steady value (exponential inside each period; linear,
    ``[1/6, 2/3, 1/6]``, as ``α → 1``). They sum to 1.

    Examples
    --------
    >>> hat_weights(1.0 - 1e-9).round(4).tolist()
    [0.1667, 0.6667, 0.1667]
    """
    x = -math.log(alpha)
    if x < 1e-4:
        return np.array([1.0 / 6.0, 2.0 / 3.0, 1.0 / 6.0])
    _, f, g = _decay_terms(alpha)
    d = 1.0 - alpha
    return np.array([(g - alpha / 2.0) / d, (0.5 - g + f - alpha / 2.0) / d, (0.5 - f) / d])


def physical_parameters(coef: np.ndarray, dt: float) -> np.ndarray:
    """``R, L, K, J, b, Fc, u_dz`` from the coefficients ``[α, β, γ, δ, J/K, b/K, Fc/K]``
    (NaN where they are not a motor's: α outside (0, 1) or β ≤ 0)."""
    a, beta, gamma, delta, mj, mb, mf = (float(c) for c in coef)
    if not (0.0 < a < 1.0 and beta > 0.0):
        return np.full(len(PHYSICAL_NAMES), math.nan)
    R = (1.0 - a) / beta
    L = -R * dt / math.log(a)
    K = -gamma / beta
    return np.array([R, L, K, K * mj, K * mb, K * mf, -delta / beta])


def _covariance(coef: np.ndarray, cov: np.ndarray, dt: float) -> np.ndarray:
    """The delta method: ``J Σ Jᵀ`` with the Jacobian by central differences."""
    jac = np.empty((len(PHYSICAL_NAMES), P))
    for j in range(P):
        h = 1e-6 * max(abs(coef[j]), 1e-12)
        up, down = coef.copy(), coef.copy()
        up[j] += h
        down[j] -= h
        jac[:, j] = (physical_parameters(up, dt) - physical_parameters(down, dt)) / (2 * h)
    out = jac @ cov @ jac.T
    return 0.5 * (out + out.T)


@dataclass(frozen=True)
class PhysicalEstimate:
    """One window's (or the baseline's) physical parameters.

    Attributes
    ----------
    values : ndarray
        ``R, L, K, J, b, Fc, u_dz`` (:data:`PHYSICAL_NAMES`), NaN when the window does not
        determine them.
    covariance : ndarray
        Their covariance (delta method on the coefficients' HAC covariance).
    coefficients, coefficient_covariance : ndarray
        ``[α, β, γ, δ, J/K, b/K, Fc/K]`` and their covariance.
    n_rows : int
        Samples whose two equations the estimate used.
    t_end : float
        Device time of the window's last sample, s.
    """

    values: np.ndarray
    covariance: np.ndarray
    coefficients: np.ndarray
    coefficient_covariance: np.ndarray
    n_rows: int
    t_end: float

    @property
    def std(self) -> np.ndarray:
        """Standard deviations of :attr:`values`."""
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    @property
    def determined(self) -> bool:
        """Whether every parameter and its σ are finite."""
        return bool(np.all(np.isfinite(self.values)) and np.all(np.isfinite(self.std)))

    @classmethod
    def from_window(cls, coef: np.ndarray, cov: np.ndarray, n_rows: int, t_end: float,
                    dt: float) -> PhysicalEstimate:
        """From the coefficients of a window's (or a session's) sums."""
        if not (np.all(np.isfinite(coef)) and np.all(np.isfinite(cov))):
            nan = np.full(len(PHYSICAL_NAMES), math.nan)
            return cls(nan, np.full((len(nan), len(nan)), math.nan), coef, cov, n_rows, t_end)
        values = physical_parameters(coef, dt)
        covariance = (_covariance(coef, cov, dt) if np.all(np.isfinite(values))
                      else np.full((len(values), len(values)), math.nan))
        return cls(values, covariance, coef, cov, n_rows, t_end)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: each parameter's value and σ, and the covariance."""
        return {"names": list(PHYSICAL_NAMES), "units": list(PHYSICAL_UNITS),
                "values": self.values.tolist(), "std": self.std.tolist(),
                "covariance": self.covariance.tolist(), "n_rows": self.n_rows,
                "alpha": float(self.coefficients[0])}


class PhysicalRowBuilder:
    """Turns consecutive samples (``u, y, i`` and the baseline's simulated speed ``x̂``) into
    the two rows a sample of the physical system, carrying :data:`HISTORY` samples.

    Each block of ``n`` samples gives ``2 n`` rows (electrical, mechanical, interleaved),
    those of the instants ``k`` whose look-ahead ``k + 2`` is in the block: the rows run
    :data:`LOOKAHEAD` samples behind the samples.

    Parameters
    ----------
    dt : float
        Sample period, s.
    alpha : float
        The current's decay a period, ``e^{−R T/L}`` (the baseline's), for ``κ`` and the hat
        weights; 0 < α < 1.
    """

    def __init__(self, dt: float, alpha: float) -> None:
        if not 0.0 < alpha < 1.0:
            raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
        self.dt = float(dt)
        self.alpha = float(alpha)
        self.kappa = _decay_terms(alpha)[0]
        self.weights = hat_weights(alpha)
        self.restart()

    def restart(self) -> None:
        """Forget the history (a gap): the next rows wait for :data:`HISTORY` samples."""
        self._hist = np.zeros((5, HISTORY))
        self._ok = np.zeros(HISTORY, bool)

    def rows(self, u: np.ndarray, y: np.ndarray, i: np.ndarray, xhat: np.ndarray,
             settled: np.ndarray) -> Rows:
        """The ``2 n`` rows of the next ``n`` samples; ``settled`` says where the baseline's
        simulation (the instruments) holds (:class:`~motorid.monitor.regression.Rows`
        ``valid``)."""
        n = len(u)
        cur = np.vstack([np.asarray(u, float), np.asarray(y, float), np.asarray(i, float),
                         np.asarray(xhat, float), np.asarray(settled, float)])
        ext = np.concatenate([self._hist, cur], axis=1)
        ok_ext = np.r_[self._ok, np.ones(n, bool)]
        self._hist = ext[:, -HISTORY:].copy()
        self._ok = ok_ext[-HISTORY:].copy()
        # instant k at column c = 1 .. n (k − 1 at c − 1, k + 2 at c + 2)
        c = np.arange(1, n + 1)
        eu, ey, ei, ex, es = ext
        s = np.sign(eu[c])
        valid = (s != 0) & ok_ext[c - 1]
        for col, src in ((c - 1, eu), (c, ey), (c + 1, ey), (c + 2, ey)):
            valid &= np.sign(src[col]) == s
        valid &= (es[c] > 0) & (es[c + 1] > 0) & (es[c + 2] > 0)
        dt, kappa, w = self.dt, self.kappa, self.weights
        phi = np.zeros((2 * n, P))
        z = np.zeros((2 * n, P))
        target = np.empty(2 * n)
        e, m = slice(0, None, 2), slice(1, None, 2)
        target[e] = ei[c + 1]
        phi[e, 0] = ei[c]
        z[e, 0] = ei[c - 1]
        phi[e, 1] = z[e, 1] = eu[c]
        phi[e, 2] = ey[c + 1] + kappa * 0.5 * (ey[c + 2] - ey[c])
        z[e, 2] = ex[c + 1] + kappa * 0.5 * (ex[c + 2] - ex[c])
        phi[e, 3] = z[e, 3] = s
        target[m] = w[0] * ei[c - 1] + w[1] * ei[c] + w[2] * ei[c + 1]
        phi[m, 4] = (ey[c + 1] - ey[c]) / dt
        z[m, 4] = (ex[c + 1] - ex[c]) / dt
        phi[m, 5] = 0.5 * (ey[c] + ey[c + 1])
        z[m, 5] = 0.5 * (ex[c] + ex[c + 1])
        phi[m, 6] = z[m, 6] = s
        # a sample the device did not measure (nan) leaves its instant out, not the window
        finite = (np.isfinite(phi).all(axis=1) & np.isfinite(z).all(axis=1)
                  & np.isfinite(target)).reshape(n, ROWS_PER_SAMPLE).all(axis=1)
        valid &= finite
        rows_valid = np.repeat(valid, ROWS_PER_SAMPLE)
        if not finite.all():
            bad = ~rows_valid
            phi[bad], z[bad], target[bad] = 0.0, 0.0, 0.0
        return Rows(phi, z, target, np.zeros(2 * n), np.zeros((2 * n, 0)), rows_valid)


def _solve(sums: HacSums, t_end: float, dt: float) -> PhysicalEstimate:
    est = sums.solve(t_end)
    n = sums.n_rows // ROWS_PER_SAMPLE
    if est is None:
        return PhysicalEstimate.from_window(np.full(P, math.nan), np.full((P, P), math.nan),
                                            n, t_end, dt)
    return PhysicalEstimate.from_window(est.theta, est.covariance, n, t_end, dt)


def fit_physical_baseline(pieces: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                             np.ndarray]], dt: float,
                          alpha0: float = 0.5) -> PhysicalEstimate:
    """The physical parameters of a baseline session's contiguous pieces.

    Parameters
    ----------
    pieces : list of (u, y, i, xhat, settled)
        Each piece's samples, the baseline model's simulated speed and where it holds.
    dt : float
        Sample period, s.
    alpha0 : float
        The first pass's current decay a period; the second pass uses the first's estimate.
    """
    alpha = alpha0
    est: PhysicalEstimate | None = None
    for _ in range(2):
        sums = HacSums(P)
        for u, y, i, xhat, settled in pieces:
            rows = PhysicalRowBuilder(dt, alpha).rows(u, y, i, xhat, settled)
            state = BatchState(P * (P + 1))
            accumulate(sums, rows, slice(None), state, ROWS_PER_SAMPLE * BATCH)
            state.close(sums)
        est = _solve(sums, 0.0, dt)
        a = float(est.coefficients[0])
        if not (est.determined and 0.0 < a < 1.0):
            break
        alpha = a
    assert est is not None
    return est


@dataclass(frozen=True)
class PhysicalChange:
    """How far one window's physical parameter is from the baseline's."""

    name: str
    relative: float
    """(window − baseline) / baseline."""
    sigmas: float
    """(window − baseline) / √(σ² + σ₀²)."""

    def __str__(self) -> str:
        pct = 100 * self.relative
        digits = 0 if abs(pct) >= 10 else 1 if abs(pct) >= 1 else 2
        return f"{self.name} {pct:+.{digits}f} % ({abs(self.sigmas):.1f}σ)"


def changes(window: PhysicalEstimate, baseline: PhysicalEstimate) -> list[PhysicalChange]:
    """Every parameter's change against the baseline, the largest in σ first."""
    if not window.determined:
        return []
    s = np.sqrt(window.std ** 2 + baseline.std ** 2)
    out = []
    for j, name in enumerate(PHYSICAL_NAMES):
        base = baseline.values[j]
        diff = window.values[j] - base
        out.append(PhysicalChange(name, diff / base if base else math.nan,
                                  diff / s[j] if s[j] > 0 else math.inf))
    return sorted(out, key=lambda c: -abs(c.sigmas))


class PhysicalMonitor:
    """The physical half of :class:`~motorid.monitor.core.Monitor`: its rows, its sliding
    window (the same samples, hop and window length as θ's) and its verdicts.

    Parameters
    ----------
    baseline : PhysicalEstimate or None
        The baseline session's physical parameters; ``None`` when it recorded no current.
    baseline_session : str
        Its id, for the notice.
    dt : float
        Sample period, s.
    window, hop : int
        Samples.
    """

    def __init__(self, baseline: PhysicalEstimate | None, baseline_session: str, dt: float,
                 window: int, hop: int) -> None:
        self.baseline = baseline
        self.dt = dt
        self._session = baseline_session
        self.active = baseline is not None and baseline.determined
        self._told = False
        self._ready: deque[PhysicalEstimate] = deque(maxlen=2)
        if self.active:
            assert baseline is not None
            self.builder = PhysicalRowBuilder(dt, float(baseline.coefficients[0]))
            self.window = SlidingWindow(P, ROWS_PER_SAMPLE * window, ROWS_PER_SAMPLE * hop,
                                        ROWS_PER_SAMPLE * BATCH)

    def restart(self) -> None:
        """A gap in the samples."""
        if self.active:
            self.builder.restart()
            self.window.restart()

    def update(self, block: Any, rows: Rows) -> list[dict[str, Any]]:
        """Feed a block (and its θ rows: ``xhat``, ``valid``); the notice, once, when the
        physical parameters cannot be monitored."""
        if not self.active or block.i is None:
            if self._told:
                return []
            self._told = True
            if self.baseline is None:
                what = f"baseline {self._session} did not record (no i column)"
            elif not self.baseline.determined:
                what = (f"baseline {self._session} recorded, but its samples do not "
                        "determine them")
            else:
                what = "this device does not report"
            self.active = False
            return [{"t": float(block.t[0]), "event": "no_current",
                     "message": NEEDS_CURRENT.format(what=what)}]
        prow = self.builder.rows(block.u, block.y, block.i, rows.xhat, rows.valid)
        t2 = np.repeat(block.t, ROWS_PER_SAMPLE)
        for est in self.window.update(prow, t2):
            self._ready.append(PhysicalEstimate.from_window(
                est.theta, est.covariance, est.n_rows // ROWS_PER_SAMPLE, est.t_end, self.dt))
        return []

    def report(self) -> PhysicalEstimate | None:
        """The window that ended with θ's window (``None`` when not monitored)."""
        return self._ready.popleft() if self._ready else None

    def moved_most(self, window: PhysicalEstimate | None) -> PhysicalChange | None:
        """The parameter that moved most from the baseline, in σ."""
        if window is None or self.baseline is None:
            return None
        found = changes(window, self.baseline)
        return found[0] if found else None

    def annotate(self, events: list[dict[str, Any]], window: PhysicalEstimate | None) -> None:
        """Say in each alarm of ``events`` which physical parameter moved most (from the
        latest ``window``), e.g. ``b +29 % (8.1σ)``, and give every parameter's change."""
        alarms = [ev for ev in events if ev.get("event") == "alarm"]
        if not alarms or window is None or self.baseline is None:
            return
        found = changes(window, self.baseline)
        if not found:
            return
        for ev in alarms:
            ev["physical"] = _changes_json(window, found)
            top = found[0]
            if abs(top.sigmas) >= MOVED_SIGMAS:
                ev["moved_most"] = top.name
                ev["message"] += f"; moved most: {top}"
            else:
                ev["moved_most"] = None
                ev["message"] += (f"; no physical parameter has moved by {MOVED_SIGMAS:g}σ in "
                                  f"the window that ended at {window.t_end:.1f} s (the first "
                                  "window wholly after this alarm will say which did)")


    def attribution(self, window: PhysicalEstimate | None, episode: int,
                    began: float) -> dict[str, Any] | None:
        """The ``drift_attributed`` event of drift ``episode`` (begun at device time
        ``began``) from its first ``window`` wholly after the onset: the physical parameter
        that moved most, with every parameter's change; ``None`` when not monitored or the
        window does not determine them."""
        if window is None or self.baseline is None:
            return None
        found = changes(window, self.baseline)
        if not found:
            return None
        top = found[0]
        moved = abs(top.sigmas) >= MOVED_SIGMAS
        ev: dict[str, Any] = {
            "t": float(window.t_end), "event": "drift_attributed", "episode": episode,
            "moved_most": top.name if moved else None,
            "physical": _changes_json(window, found)}
        if moved:
            others = [str(c) for c in found[1:] if abs(c.sigmas) >= MOVED_SIGMAS]
            ev["message"] = (f"drift {episode} (from t = {began:.1f} s), in the first window "
                             f"wholly after it: {top}"
                             + (f"; also {', '.join(others)}" if others else ""))
        else:
            ev["message"] = (f"drift {episode} (from t = {began:.1f} s): no physical parameter "
                             f"has moved by {MOVED_SIGMAS:g}σ in the first window wholly after "
                             "it; the change is in what the physical model leaves out (a load "
                             "torque, the sensor)")
        return ev


def _changes_json(window: PhysicalEstimate, found: list[PhysicalChange]
                  ) -> dict[str, dict[str, float | None]]:
    """An event's ``physical``: each parameter's window value and change (JSON-ready)."""
    return {c.name: {"value": float(window.values[PHYSICAL_NAMES.index(c.name)]),
                     "relative": _finite(c.relative), "sigmas": _finite(c.sigmas)}
            for c in found}


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None
