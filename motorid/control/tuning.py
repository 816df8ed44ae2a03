"""``motorid tune``'s work: design, predict, check saturation and robustness, assemble the
:class:`~motorid.control.controller.Controller`."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from motorid.control.controller import Controller
from motorid.control.design import (
    DesignError,
    PIDesign,
    design_loop_shaping,
    design_pole_placement,
)
from motorid.control.margins import loop_margins
from motorid.control.predict import simulate_closed_loop, smoothing_window, step_metrics
from motorid.control.robustness import ROBUSTNESS_DRAWS, overshoot_spread

__all__ = ["Specification", "tune", "step_setpoint", "achievable_bandwidth", "STEP_DELAY"]

STEP_DELAY = 10
"""Samples at setpoint 0 before the step, in predictions and in ``run --setpoint``."""


@dataclass(frozen=True)
class Specification:
    """What the user asked for: a bandwidth and phase margin, or a settling time and
    overshoot."""

    bandwidth_hz: float | None = None
    phase_margin_deg: float = 60.0
    settling_time: float | None = None
    overshoot_percent: float = 5.0

    def design(self, plant: Any, r: np.ndarray | None = None) -> PIDesign:
        """The PI this specification gives on ``plant``.

        Pole placement is refined on the prediction for the step ``r`` when given: the PI's
        zero adds overshoot to that of the placed pair, so the pair is moved (its overshoot
        and settling time rescaled, a few fixed-point steps) until the predicted step shows
        the asked overshoot and settling time; the placed values are kept in the targets.
        """
        if self.settling_time is None:
            assert self.bandwidth_hz is not None
            return design_loop_shaping(plant, self.bandwidth_hz, self.phase_margin_deg)
        best = design_pole_placement(plant, self.settling_time, self.overshoot_percent)
        if r is None:
            return best
        window = smoothing_window(plant.speed_resolution, float(r[-1]), plant.sample_period)
        want_os, want_ts = self.overshoot_percent, self.settling_time
        placed_os, placed_ts = want_os, want_ts

        def miss(d: PIDesign) -> tuple[float, float, float]:
            resp = simulate_closed_loop(plant, d.gains, r)
            m = step_metrics(resp.t, resp.r, resp.y, resp.u, window)
            ts = m.settling_time if math.isfinite(m.settling_time) else 10 * want_ts
            return abs(m.overshoot - want_os) + 100 * abs(ts / want_ts - 1), m.overshoot, ts

        score, os_, ts = miss(best)
        for _ in range(12):
            placed_os = min(90.0, max(0.05, placed_os * (want_os + 0.5) / (os_ + 0.5)))
            placed_ts = placed_ts * want_ts / ts
            try:
                d = design_pole_placement(plant, placed_ts, placed_os)
            except DesignError:
                break
            new, os_, ts = miss(d)
            if new < score:
                best, score = d, new
        targets = {**best.targets, "settling_time": want_ts, "overshoot_percent": want_os,
                   "placed_settling_time": best.targets["settling_time"],
                   "placed_overshoot_percent": best.targets["overshoot_percent"]}
        return PIDesign(best.kp, best.ki, best.gains, best.method, targets)


def step_setpoint(speed: float, samples: int, delay: int = STEP_DELAY) -> np.ndarray:
    """The setpoint of a step to ``speed`` rad/s after ``delay`` samples."""
    r = np.zeros(int(samples))
    r[delay:] = float(speed)
    return r


def _saturates(plant: Any, design: PIDesign, r: np.ndarray) -> bool:
    return simulate_closed_loop(plant, design.gains, r).saturated > 0


def achievable_bandwidth(plant: Any, spec: Specification, r: np.ndarray) -> float | None:
    """The largest loop crossover (Hz) of the same kind of design whose predicted step does
    not reach the voltage limit (bisection; ``None`` if even a slow one does)."""
    def design_at(scale: float) -> PIDesign | None:
        try:
            if spec.settling_time is not None:
                return design_pole_placement(plant, spec.settling_time / scale,
                                             spec.overshoot_percent)
            assert spec.bandwidth_hz is not None
            return design_loop_shaping(plant, spec.bandwidth_hz * scale, spec.phase_margin_deg)
        except DesignError:
            return None

    lo, hi = 0.0, 1.0
    for _ in range(24):
        mid = (lo + hi) / 2
        d = design_at(mid) if mid > 0 else None
        if d is not None and not _saturates(plant, d, r):
            lo = mid
        else:
            hi = mid
    best = design_at(lo) if lo > 0 else None
    if best is None:
        return None
    return loop_margins(plant, best.kp, best.ki).crossover_hz


def tune(plant: Any, spec: Specification, step_speed: float, samples: int,
         draws: int = ROBUSTNESS_DRAWS, seed: int = 0) -> Controller:
    """Design a PI for ``plant`` to ``spec`` and predict its step to ``step_speed`` rad/s.

    Raises
    ------
    DesignError
        The specification cannot be met by a PI, or the step is beyond the no-load speed.
    """
    if abs(step_speed) > plant.no_load_speed:
        raise DesignError(f"a step to {step_speed:g} rad/s is beyond the no-load speed at "
                          f"the {plant.voltage_limit:g} V limit ({plant.no_load_speed:.1f} "
                          "rad/s by the model); ask for less")
    r = step_setpoint(step_speed, samples)
    design = spec.design(plant, r)
    resp = simulate_closed_loop(plant, design.gains, r)
    window = smoothing_window(plant.speed_resolution, step_speed, plant.sample_period)
    metrics = step_metrics(resp.t, resp.r, resp.y, resp.u, window)
    margins = loop_margins(plant, design.kp, design.ki)
    warnings: list[str] = []
    achievable = None
    if resp.saturated:
        achievable = achievable_bandwidth(plant, spec, r)
        what = (f"the achievable bandwidth without saturation is {achievable:.2g} Hz "
                "(crossover) for this step" if achievable is not None else
                "no design of this kind avoids saturation for this step; ask for a smaller "
                "step")
        warnings.append(
            f"saturation: the predicted step to {step_speed:g} rad/s holds the voltage "
            f"limit ±{plant.voltage_limit:g} V for {resp.saturated} samples "
            f"({resp.saturated * plant.sample_period * 1e3:.0f} ms), so the response is "
            f"the limit's, not the design's; {what}")
    if margins.phase_margin_deg < 30 or margins.ms > 2.0:
        warnings.append(f"robustness: phase margin {margins.phase_margin_deg:.0f}°, Ms "
                        f"{margins.ms:.2f} (Ms above 2 amplifies disturbances and model "
                        "error)")
    robust = overshoot_spread(plant, design.gains, r, window, draws, seed)
    prediction = {"setpoint": float(step_speed), "samples": int(samples),
                  "delay": STEP_DELAY, "smoothing_window": window,
                  "metrics": metrics.to_dict(), "saturated_samples": resp.saturated,
                  "no_load_speed": plant.no_load_speed,
                  "achievable_bandwidth_hz": achievable}
    return Controller(plant, design, prediction, margins.to_dict(), robust, warnings)


def finite(x: float | None) -> bool:
    """``x`` is a number (not None, NaN or inf)."""
    return x is not None and math.isfinite(x)
