"""The monitor: sample blocks in, window estimates, drift statistics and alarms out.

:class:`Monitor` holds only sums and a few lags (bounded memory, whatever the run's length):
the rows of each block (:mod:`motorid.monitor.regression`), the sliding window
(:mod:`motorid.monitor.window`), and the two tests (:mod:`motorid.monitor.drift`). Its
:meth:`Monitor.update` returns what happened in the block: the windows that ended
(:class:`WindowReport`) and the events (an alarm at the onset of a drift and
``drift_cleared`` at its end, and the input becoming too poor, or rich enough again, to
tell).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from motorid.monitor.baseline import Baseline
from motorid.monitor.drift import (
    BASELINE_ALLOWANCE,
    TEST_SHARE,
    Cusum,
    chi2_threshold,
    cusum_threshold,
    resolved_distance,
)
from motorid.monitor.physical import PhysicalEstimate, PhysicalMonitor
from motorid.monitor.regression import RowBuilder
from motorid.monitor.window import SlidingWindow, WindowEstimate
from motorid.transport.base import SampleBlock

__all__ = ["MonitorSettings", "WindowReport", "Monitor", "derived", "MAX_VARIANCE_RATIO"]

MAX_VARIANCE_RATIO = 100.0
"""The parameter test uses the directions of θ a window knows to within 10× the baseline's
σ (100× its variance); a window that knows none cannot tell (an idling motor, a constant
voltage without dither), says so, and does not alarm."""


@dataclass(frozen=True)
class MonitorSettings:
    """How the monitor tests (the CLI's options).

    Parameters
    ----------
    window : float
        s of samples in each estimate (``--window``).
    hop : float
        s between estimates.
    false_alarms : float
        Chosen false-alarm rate, alarms per second (``--false-alarms 1/day``).
    cusum_block : float
        s of samples in each CUSUM increment.
    max_ratio : float
        :data:`MAX_VARIANCE_RATIO`.
    clear_after : float or None
        s during which both tests must stay below their thresholds (while the input excites
        the model) before a drift is declared cleared; ``None``: the window's length.
    """

    window: float = 30.0
    hop: float = 5.0
    false_alarms: float = 1.0 / 86400.0
    cusum_block: float = 1.0
    max_ratio: float = MAX_VARIANCE_RATIO
    clear_after: float | None = None

    def __post_init__(self) -> None:
        names = ("window", "hop", "false_alarms", "cusum_block", "max_ratio") + (
            ("clear_after",) if self.clear_after is not None else ())
        for name in names:
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.hop > self.window:
            raise ValueError(f"the hop ({self.hop:g} s) is longer than the window "
                             f"({self.window:g} s)")


def derived(theta: np.ndarray, na: int, nb: int, dt: float) -> np.ndarray:
    """What a user reads from θ: the static gain (rad/s per V), the time constant (s: the
    mean delay of the model's poles, ``−dt · A′(1)/A(1)``, the sum of the time constants of
    real poles) and the speed lost to friction and dead zone (rad/s, ``−c / A(1)``)."""
    a = theta[:na]
    b = theta[na:na + nb]
    a1 = 1.0 + float(np.sum(a))
    if not a1:
        return np.full(3, math.nan)
    gain = float(np.sum(b)) / a1
    tau = -dt * float(np.sum(np.arange(1, na + 1) * a)) / a1
    loss = -float(theta[-1]) / a1
    return np.array([gain, tau, loss])


DERIVED_NAMES = ("gain", "tau", "friction_speed")
DERIVED_TITLES = ("static gain", "time constant", "friction speed")


def derived_std(theta: np.ndarray, cov: np.ndarray, na: int, nb: int, dt: float
                ) -> np.ndarray:
    """σ of :func:`derived` by the delta method (a numerical Jacobian)."""
    f0 = derived(theta, na, nb, dt)
    jac = np.empty((3, len(theta)))
    for j in range(len(theta)):
        h = 1e-6 * max(1.0, abs(theta[j]))
        t = theta.copy()
        t[j] += h
        jac[:, j] = (derived(t, na, nb, dt) - f0) / h
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", jac, cov, jac), 0.0))


@dataclass
class WindowReport:
    """One window's verdict."""

    t: float
    estimate: WindowEstimate
    excited: bool
    d2: float
    d2_threshold: float
    cusum: float
    cusum_threshold: float
    derived: np.ndarray
    derived_std: np.ndarray
    baseline_derived: np.ndarray
    why_not: str = ""
    resolved: int = 0
    """Directions of θ the parameter test used (its χ² degrees of freedom)."""
    physical: PhysicalEstimate | None = None
    """The window's R, L, K, J, b, Fc, u_dz (:mod:`motorid.monitor.physical`); ``None``
    without a current channel."""
    baseline_physical: PhysicalEstimate | None = None


@dataclass
class Monitor:
    """Monitors one continuous experiment against ``baseline``.

    Parameters
    ----------
    baseline : Baseline
    settings : MonitorSettings
    """

    baseline: Baseline
    settings: MonitorSettings = field(default_factory=MonitorSettings)

    def __post_init__(self) -> None:
        b, s = self.baseline, self.settings
        dt = b.sample_period
        self.p = b.structure.n_params
        hop = max(1, int(round(s.hop / dt)))
        window = hop * max(1, int(round(s.window / s.hop)))
        self.builder = RowBuilder(b.structure, b.theta)
        self.window = SlidingWindow(self.p, window, hop)
        self.hop_seconds = hop * dt
        self.window_seconds = window * dt
        self.d2_threshold = self._threshold(self.p, 1.0)
        """The parameter test's largest threshold: a window that resolves every direction and
        knows the best of them far better than the baseline (each window gets its own)."""
        self.cusum_n = max(1, int(round(s.cusum_block / dt)))
        self.cusum = Cusum(cusum_threshold(TEST_SHARE * s.false_alarms, self.cusum_n * dt))
        self._cu_sum = 0.0
        self._cu_psi = np.zeros(self.p)
        self._cu_valid = 0
        self._cu_n = 0
        self._expected_k: int | None = None
        self.excited: bool | None = None
        self.alarms = 0
        """Drift episodes: alarms raised (one at each onset)."""
        self.clear_after = self.window_seconds if s.clear_after is None else s.clear_after
        self.drift_since: float | None = None
        """Device time of the alarm that began the drift in progress (``None``: no drift)."""
        self._quiet_since: float | None = None
        self._last_above = -math.inf
        self._attributed = 0
        """The last drift episode whose physical parameters were said."""
        self.n_samples = 0
        self.gaps = 0
        self.underruns = 0
        self._underruns_told = 0
        self._underrun_told_at = -math.inf
        self.baseline_derived = derived(b.theta, b.structure.na, b.structure.nb, dt)
        self.last: WindowReport | None = None
        self._cusum_held = False
        self.physical = PhysicalMonitor(b.physical, b.session, dt, window, hop)

    # -- the block -----------------------------------------------------------------------
    def update(self, block: SampleBlock) -> tuple[list[WindowReport], list[dict[str, Any]]]:
        """Feed one block; the windows that ended in it and the events it raised."""
        events: list[dict[str, Any]] = []
        if self._expected_k is not None and block.k0 != self._expected_k:
            self.gaps += 1
            self.builder.restart()
            self.window.restart()
            self.physical.restart()
            events.append({"t": float(block.t[0]), "event": "gap",
                           "missing_samples": int(block.k0 - self._expected_k),
                           "message": f"{block.k0 - self._expected_k} samples missing before "
                                      f"sample {block.k0}: the estimates restart after it"})
        self._expected_k = block.k0 + len(block)
        self.n_samples += len(block)
        if block.underruns > self._underruns_told and (
                float(block.t[-1]) - self._underrun_told_at >= self.window_seconds):
            # once per window at most: a host that keeps falling behind is one line a window
            events.append({"t": float(block.t[-1]), "event": "underrun",
                           "underruns": int(block.underruns), "message":
                           f"the host fell behind: {block.underruns - self._underruns_told} "
                           "streamed samples ran at the underrun voltage (gaps in the input; "
                           f"{block.underruns} in all; the estimates leave them out)"})
            self._underruns_told = block.underruns
            self._underrun_told_at = float(block.t[-1])
        self.underruns = block.underruns
        rows = self.builder.rows(block.u, block.y)
        events += self.physical.update(block, rows)
        events += self._cusum_rows(rows, block.t)
        reports = []
        for est in self.window.update(rows, block.t):
            report = self._judge(est)
            reports.append(report)
            events += self._window_events(report)
            self.last = report
        self.physical.annotate(events, self.last.physical if self.last else None)
        events += self._attribute(reports)
        return reports, events

    def _attribute(self, reports: list[WindowReport]) -> list[dict[str, Any]]:
        """Once per drift episode, the physical parameter that moved, from the first window
        that starts after the alarm (the CUSUM's alarm comes a block after a step, before any
        window holds the change)."""
        if self.drift_since is None or self._attributed == self.alarms:
            return []
        for r in reports:
            if r.t - self.window_seconds >= self.drift_since - 1e-9:
                self._attributed = self.alarms
                ev = self.physical.attribution(r.physical, self.alarms, self.drift_since)
                return [ev] if ev is not None else []
        return []

    # -- the window test -----------------------------------------------------------------
    def _judge(self, est: WindowEstimate) -> WindowReport:
        b = self.baseline
        st = b.structure
        dt = b.sample_period
        why = ""
        excited = bool(np.all(np.isfinite(est.theta)) and np.all(np.isfinite(est.covariance)))
        if not excited:
            why = "the shaft did not turn under a varying drive in this window"
        elif est.n_rows < est.n_samples // 2:
            excited = False
            why = (f"only {100 * est.n_rows / max(est.n_samples, 1):.0f} % of the window has "
                   "the shaft turning the way it is driven")
        d2, q, lam_min = math.nan, 0, math.nan
        if excited:
            d2, q, lam_min = resolved_distance(est.theta, est.covariance, b.theta,
                                               b.covariance, self.settings.max_ratio)
            if q == 0:
                excited = False
                why = (f"the input does not excite the model: this window knows no direction "
                       f"of its parameters to within {math.sqrt(self.settings.max_ratio):.0f}× "
                       "the baseline's σ; add dither (--dither)")
        if excited:
            der = derived(est.theta, st.na, st.nb, dt)
            der_std = derived_std(est.theta, est.covariance, st.na, st.nb, dt)
        else:
            der = der_std = np.full(3, math.nan)
            d2 = math.nan
        threshold = self._threshold(q, lam_min) if q else math.nan
        return WindowReport(est.t_end, est, excited, d2, threshold,
                            self.cusum.statistic, self.cusum.h, der, der_std,
                            self.baseline_derived, why, q, self.physical.report(),
                            self.physical.baseline)

    def _threshold(self, q: int, lam_min: float) -> float:
        """``d²``'s threshold over ``q`` directions, the best known ``lam_min``: half the
        rate, baseline errors up to κ of its σ allowed (:mod:`motorid.monitor.drift`)."""
        return chi2_threshold(TEST_SHARE * self.settings.false_alarms, self.hop_seconds, q,
                              BASELINE_ALLOWANCE ** 2 / lam_min)

    def _window_events(self, r: WindowReport) -> list[dict[str, Any]]:
        events: list[dict[str, Any]] = []
        if r.excited != self.excited:
            if not r.excited:
                events.append({"t": r.t, "event": "not_exciting", "message":
                               f"cannot tell: {r.why_not}; no alarm until it can"})
            elif self.excited is not None:
                events.append({"t": r.t, "event": "exciting",
                               "message": "the input excites the model again"})
            self.excited = r.excited
        if r.excited and r.d2 > r.d2_threshold:
            ev = self._alarm("parameters", r.t, r.d2, r.d2_threshold)
            if ev is not None:
                ev["theta"] = r.estimate.theta.tolist()
                ev["std"] = r.estimate.std.tolist()
                events.append(ev)
        elif self.drift_since is not None:
            ev = self._quiet(r.t, r.excited)
            if ev is not None:
                events.append(ev)
        return events

    # -- the sequential test -------------------------------------------------------------
    def _cusum_rows(self, rows: Any, t: np.ndarray) -> list[dict[str, Any]]:
        events = []
        n = len(rows.y)
        start = 0
        resid = rows.y - rows.xhat
        while start < n:
            take = min(n - start, self.cusum_n - self._cu_n)
            sl = slice(start, start + take)
            v = rows.valid[sl]
            self._cu_sum += float(resid[sl][v].sum())
            self._cu_psi += rows.psi[sl][v].sum(axis=0)
            self._cu_valid += int(v.sum())
            self._cu_n += take
            start += take
            if self._cu_n == self.cusum_n:
                ev = self._cusum_increment(float(t[start - 1]))
                if ev is not None:
                    events.append(ev)
                self._cu_sum, self._cu_psi, self._cu_valid, self._cu_n = \
                    0.0, np.zeros(self.p), 0, 0
        return events

    def _cusum_increment(self, t: float) -> dict[str, Any] | None:
        if self._cu_valid < self.cusum_n // 2 or self.excited is False:
            return None  # the test holds while the model does not apply or cannot tell
        b = self.baseline
        mean = self._cu_sum / self._cu_valid
        psi = self._cu_psi / self._cu_valid
        # a noise-free rig (a test's) has no noise floor: any change is drift
        sigma = max(math.sqrt(b.residual_variance / self._cu_valid), 1e-12)
        beta = math.sqrt(max(float(psi @ b.covariance @ psi), 0.0))
        if self.cusum.update(mean, sigma, beta):
            stat = self.cusum.statistic
            self.cusum.reset()
            return self._alarm("residuals", t, stat, self.cusum.h)
        return None

    # -- the drift episode -------------------------------------------------------------
    def _alarm(self, test: str, t: float, statistic: float, threshold: float
               ) -> dict[str, Any] | None:
        """A test is above its threshold: the alarm event if this is the onset of a drift,
        ``None`` while the drift goes on (the monitor is in drift until it clears)."""
        self._quiet_since = None
        self._last_above = t
        if self.drift_since is not None:
            return None
        self.drift_since = t
        self.alarms += 1
        what = ("the window's parameters differ from the baseline's" if test == "parameters"
                else "the baseline model's residuals have drifted")
        name = "d²" if test == "parameters" else "CUSUM"
        return {"t": t, "event": "alarm", "test": test, "statistic": statistic,
                "threshold": threshold, "episode": self.alarms,
                "message": f"DRIFT at t = {t:.1f} s: {what} ({name} {statistic:.1f} > "
                           f"{threshold:.1f}); in drift until both tests stay below their "
                           f"thresholds for {self.clear_after:g} s"}

    def _quiet(self, t: float, excited: bool) -> dict[str, Any] | None:
        """A window below its threshold while in drift: the ``drift_cleared`` event once
        both tests have stayed below for :attr:`clear_after` s of exciting input."""
        if not excited:
            self._quiet_since = None  # cannot tell is no evidence that the drift ended
            return None
        if self._quiet_since is None:
            # quiet from the last hop on, or from the CUSUM's last crossing if later
            self._quiet_since = max(t - self.hop_seconds, self._last_above)
        if t - self._quiet_since < self.clear_after - 1e-9:
            return None
        began = self.drift_since
        self.drift_since = self._quiet_since = None
        return {"t": t, "event": "drift_cleared", "episode": self.alarms, "began": began,
                "message": f"drift cleared at t = {t:.1f} s: both tests below their "
                           f"thresholds for {self.clear_after:g} s (the drift began at "
                           f"t = {began:.1f} s)"}
