"""The closed loop predicted with the device's own arithmetic, and the step metrics.

:func:`simulate_closed_loop` runs the identified model under the device's integer PI loop
(:class:`motorid.speed_loop.SpeedLoop`: clamping anti-windup, the duty limit, the runaway
detector) one sample at a time, with the encoder's quantisation: the model's mean speed is
integrated to a shaft angle, the encoder counts whole counts of it, and the loop sees the
count change over each period, exactly as the device does. :func:`step_metrics` measures a
step response, predicted or measured, the same way.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from motorid.speed_loop import SpeedLoop, SpeedLoopGains

__all__ = ["ClosedLoopResponse", "StepMetrics", "simulate_closed_loop", "step_metrics",
           "smoothing_window", "SETTLING_BAND", "METRIC_NAMES"]

SETTLING_BAND = 0.02
"""Settling: the speed stays within ±2 % of the step from then on."""

METRIC_NAMES = {"rise_time": ("rise time (10–90 %)", "s"),
                "overshoot": ("overshoot", "%"),
                "settling_time": ("settling time (±2 %)", "s"),
                "steady_state_error": ("steady-state error", "rad/s"),
                "iae": ("IAE", "rad"),
                "peak_u": ("peak u", "V")}


@dataclass(frozen=True)
class ClosedLoopResponse:
    """One closed-loop run, predicted: per-sample arrays (SI units)."""

    t: np.ndarray
    r: np.ndarray
    """Setpoint, rad/s, as the device quantises it."""
    y: np.ndarray
    """Measured speed, rad/s (the encoder's count change over the period)."""
    u: np.ndarray
    """Applied voltage, V."""
    y_model: np.ndarray
    """The model's speed before the encoder's quantisation, rad/s."""
    tripped_at: int | None
    saturated: int
    """Samples at the duty limit."""


def simulate_closed_loop(plant: Any, gains: SpeedLoopGains, setpoint: Any
                         ) -> ClosedLoopResponse:
    """The closed loop of ``plant`` (a :class:`~motorid.control.plant.Plant`) under the
    device's integer loop, from rest, for a setpoint sequence in rad/s.

    Sample ``k``: the model's speed ``y[k]`` (from the inputs before ``k``: the model's
    delay) advances the angle, the encoder's whole-count change ``dcount[k]`` enters the
    loop, and the loop's duty ``u[k]`` is applied over the period that follows.
    """
    model = plant.model
    r_int = np.clip(np.rint(np.asarray(setpoint, dtype=float) * plant.setpoint_per_speed),
                    -32768, 32767).astype(np.int64)
    n = len(r_int)
    a, b = model.a, model.b
    na, nbk = len(a) - 1, len(b)
    vpd, limit = plant.volts_per_duty, plant.limit_duty
    counts_per_rad = plant.encoder_cpr / (2 * math.pi)
    T = plant.sample_period
    loop = SpeedLoop(gains, limit)
    y = np.zeros(n)
    u = np.zeros(n)
    d = np.zeros(n, np.int64)
    angle, count_prev, tripped, sat = 0.0, 0, None, 0
    a_rest, b_list = [float(x) for x in a[1:]], [float(x) for x in b]
    for k in range(n):
        acc = 0.0
        for i in range(1, na + 1):
            if k - i >= 0:
                acc -= a_rest[i - 1] * y[k - i]
        for j in range(nbk):
            if k - j >= 0 and b_list[j]:
                acc += b_list[j] * u[k - j]
        if not abs(acc) < 1e9:
            raise ValueError("the model's closed loop diverges under this controller")
        y[k] = acc
        angle += acc * T
        count = math.floor(angle * counts_per_rad)
        d[k] = count - count_prev
        count_prev = count
        duty = loop.step(int(r_int[k]), int(d[k]))
        sat += abs(duty) == limit
        u[k] = duty * vpd
        if loop.tripped:
            tripped = k
            u[k + 1:] = 0.0
            break
    return ClosedLoopResponse(np.arange(n) * T, r_int / plant.setpoint_per_speed,
                              d * plant.speed_resolution, u, y, tripped, int(sat))


@dataclass(frozen=True)
class StepMetrics:
    """Step-response figures (NaN where undefined, e.g. never settled)."""

    rise_time: float
    overshoot: float
    settling_time: float
    steady_state_error: float
    iae: float
    peak_u: float

    def to_dict(self) -> dict[str, float | None]:
        """JSON-ready (NaN as ``None``)."""
        return {k: (None if not math.isfinite(v) else float(v))
                for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StepMetrics:
        """Inverse of :meth:`to_dict`."""
        return cls(**{k: (math.nan if d.get(k) is None else float(d[k]))
                      for k in METRIC_NAMES})


def smoothing_window(resolution: float, amplitude: float, sample_period: float,
                     max_seconds: float = 0.01) -> int:
    """Samples of the centred mean that brings the encoder's quantisation (``resolution``
    rad/s per count) below 0.5 % of the step, at most ``max_seconds`` long."""
    if amplitude == 0:
        return 1
    w = math.ceil(resolution / (0.005 * abs(amplitude)))
    return int(max(1, min(w, max(1, round(max_seconds / sample_period)))))


def _centred_mean(y: np.ndarray, w: int) -> np.ndarray:
    if w <= 1:
        return y.astype(float)
    c = np.concatenate([[0.0], np.cumsum(y, dtype=float)])
    h = w // 2
    out = np.empty(len(y))
    for_k = np.arange(len(y))
    lo = np.clip(for_k - h, 0, len(y))
    hi = np.clip(for_k - h + w, 0, len(y))
    out[:] = (c[hi] - c[lo]) / np.maximum(hi - lo, 1)
    return out


def step_metrics(t: Any, r: Any, y: Any, u: Any, window: int = 1) -> StepMetrics:
    """The step response's rise time, overshoot, settling time, steady-state error, IAE and
    peak |u|, for a setpoint ``r`` that steps once from 0 to its final value.

    Parameters
    ----------
    t, r, y, u : array_like
        Time (s), setpoint and speed (rad/s), voltage (V), one per sample.
    window : int
        The speed is first averaged over this many samples, centred (the encoder's count
        change quantises speed; see :func:`smoothing_window`). Prediction and measurement
        are measured with the same window.

    Notes
    -----
    Rise time: from 10 % to 90 % of the step. Overshoot: the largest excursion beyond the
    setpoint, in % of the step. Settling time: from the step to the last sample outside
    ±:data:`SETTLING_BAND` of the step (NaN if the last sample is outside). Steady-state
    error: setpoint minus the mean speed over the last 20 % of the record. IAE: ∫|r − y| dt
    from the step on. Peak u: the largest |u|.
    """
    t, r, y, u = (np.asarray(v, dtype=float) for v in (t, r, y, u))
    nz = np.flatnonzero(r != 0)
    if not len(nz):
        raise ValueError("the setpoint never leaves 0: there is no step to measure")
    k0, final = int(nz[0]), float(r[-1])
    T = float(t[1] - t[0]) if len(t) > 1 else 1.0
    ys = _centred_mean(y, window)[k0:] / final
    after = ys
    tt = t[k0:] - t[k0]

    def crossing(level: float) -> float:
        idx = np.flatnonzero(after >= level)
        return float(tt[idx[0]]) if len(idx) else math.nan

    rise = crossing(0.9) - crossing(0.1)
    overshoot = max(0.0, float(after.max()) - 1.0) * 100.0
    outside = np.flatnonzero(np.abs(after - 1.0) > SETTLING_BAND)
    if not len(outside):
        settling = 0.0
    elif outside[-1] == len(after) - 1:
        settling = math.nan
    else:
        settling = float(tt[outside[-1] + 1])
    tail = y[k0 + int(0.8 * (len(y) - k0)):]
    sse = final - float(tail.mean()) if len(tail) else math.nan
    iae = float(np.sum(np.abs(r[k0:] - y[k0:])) * T)
    return StepMetrics(rise, overshoot, settling, sse, iae, float(np.max(np.abs(u))))
