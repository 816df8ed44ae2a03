"""PI speed controllers for the device's loop, designed on the discrete model.

The device computes, at each sample, ``u[k] = Kp·e[k] + Ki·Σ_{j≤k} e[j]`` from the speed
measured at that instant (:mod:`motorid.speed_loop`), so the controller is

    C(z) = Kp + Ki · z / (z − 1)

and the loop is ``C(z)·G(z)`` with the identified model ``G(z)``, whose input delay ``nk``
(one sample: the duty chosen at ``k`` acts over the period after ``k``) is the device's
one-sample delay. Both designs solve one complex equation for the two real gains:

- **Loop shaping** (:func:`design_loop_shaping`): the loop's gain crossover is at the
  bandwidth ``ωc`` with the phase margin ``φm``: ``C(e^{jωcT}) G(e^{jωcT}) = −e^{jφm}``.
- **Pole placement** (:func:`design_pole_placement`): the closed loop's dominant pole pair is
  at ``z = e^{sT}``, ``s = −ζωn ± jωn√(1−ζ²)``, with ``ζ`` from the overshoot and
  ``ωn = 4/(ζ·Ts)`` from the 2 % settling time: ``1 + C(z)G(z) = 0`` there.

Either way the gains are then turned into the device's integers (:func:`integer_gains`) and
the design is judged by the prediction with those integers, not by the formulas.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from motorid.speed_loop import SpeedLoopGains

__all__ = ["PIDesign", "DesignError", "design_loop_shaping", "design_pole_placement",
           "solve_pi", "integer_gains", "ziegler_nichols", "runaway_detection",
           "RUNAWAY_SECONDS"]

RUNAWAY_SECONDS = 0.025
"""Saturated samples, in seconds, before the device's runaway check applies: a swapped
encoder is stopped within 50 ms of the step, with room for the measurement delay."""


class DesignError(ValueError):
    """A specification a PI cannot meet on this model (one line saying why)."""


@dataclass(frozen=True)
class PIDesign:
    """A PI design: its SI gains, the device's integers and how it was specified.

    Parameters
    ----------
    kp : float
        V per rad/s.
    ki : float
        V per rad/s per sample (the device's per-sample integrator gain); ``ki / T`` is
        the continuous integral gain in V per rad.
    gains : SpeedLoopGains
        The integers the device runs.
    method : str
        ``"loop_shaping"``, ``"pole_placement"`` or ``"ziegler_nichols"``.
    targets : dict
        The specification (bandwidth_hz and phase_margin_deg, or settling_time and
        overshoot_percent).
    """

    kp: float
    ki: float
    gains: SpeedLoopGains
    method: str
    targets: dict[str, float] = field(default_factory=dict)

    def to_dict(self, plant: Any) -> dict[str, Any]:
        """JSON-ready, with the gains the integers stand for on ``plant``."""
        kp_i, ki_i = realised_gains(plant, self.gains)
        return {"method": self.method, "targets": self.targets,
                "kp": self.kp, "ki_per_sample": self.ki, "ki": self.ki / plant.sample_period,
                "integral_time": (self.kp / (self.ki / plant.sample_period)
                                  if self.ki > 0 else None),
                "realised": {"kp": kp_i, "ki": ki_i / plant.sample_period},
                "units": {"kp": "V/(rad/s)", "ki": "V/rad", "integral_time": "s"}}


def _w(z: complex) -> complex:
    return z / (z - 1.0)


def solve_pi(plant: Any, z: complex, target: complex) -> tuple[float, float]:
    """``(Kp, Ki)`` with ``C(z) = target``, ``C(z) = Kp + Ki·z/(z−1)``."""
    w = _w(z)
    if abs(w.imag) < 1e-15:
        raise DesignError("the design point is on the real axis; a PI cannot place it")
    ki = target.imag / w.imag
    kp = target.real - ki * w.real
    return float(kp), float(ki)


def _check(kp: float, ki: float, what: str) -> None:
    if not (kp > 0 and ki > 0):
        raise DesignError(f"{what} needs a PI with Kp = {kp:.3g}, Ki = {ki:.3g}: not both "
                          "positive, so a PI cannot meet it on this model; ask for less "
                          "bandwidth or more phase margin (or a longer settling time)")


def design_loop_shaping(plant: Any, bandwidth_hz: float, phase_margin_deg: float,
                        runaway: bool = True) -> PIDesign:
    """A PI whose loop crosses 0 dB at ``bandwidth_hz`` with ``phase_margin_deg``.

    Raises
    ------
    DesignError
        The bandwidth is at or beyond Nyquist, or the specification needs a negative gain.
    """
    T = plant.sample_period
    wc = 2 * math.pi * bandwidth_hz
    if not 0 < wc * T < math.pi * 0.5:
        raise DesignError(f"bandwidth {bandwidth_hz:g} Hz is not below a quarter of the "
                          f"sample rate ({0.25 / T:g} Hz); ask for less")
    if not 0 < phase_margin_deg < 90:
        raise DesignError(f"phase margin must be in (0, 90) degrees, got {phase_margin_deg:g}")
    z = complex(np.exp(1j * wc * T))
    g = complex(plant.frequency_response(np.array([wc]))[0])
    target = -np.exp(1j * math.radians(phase_margin_deg)) / g
    kp, ki = solve_pi(plant, z, complex(target))
    _check(kp, ki, f"a {bandwidth_hz:g} Hz crossover with {phase_margin_deg:g}° of margin")
    targets = {"bandwidth_hz": float(bandwidth_hz), "phase_margin_deg": float(phase_margin_deg)}
    return PIDesign(kp, ki, integer_gains(plant, kp, ki, runaway), "loop_shaping", targets)


def damping_for_overshoot(overshoot_percent: float) -> float:
    """ζ of a second-order step response with this overshoot."""
    mp = overshoot_percent / 100.0
    if mp <= 0:
        return 1.0
    lm = math.log(mp)
    return -lm / math.sqrt(math.pi ** 2 + lm ** 2)


def design_pole_placement(plant: Any, settling_time: float, overshoot_percent: float,
                          runaway: bool = True) -> PIDesign:
    """A PI that puts the closed loop's dominant poles where a second-order response has
    ``overshoot_percent`` and settles (2 %) in ``settling_time``.

    Raises
    ------
    DesignError
        The poles are beyond what the sample period resolves, or the gains are not positive.
    """
    if not 0 < overshoot_percent < 100:
        raise DesignError(f"overshoot must be in (0, 100) %, got {overshoot_percent:g}")
    T = plant.sample_period
    zeta = damping_for_overshoot(overshoot_percent)
    wn = 4.0 / (zeta * settling_time)
    wd = wn * math.sqrt(1 - zeta ** 2)
    shortest = max(20 * T, 8 * T * math.sqrt(1 - zeta ** 2) / (math.pi * zeta))
    if not wd * T < math.pi * 0.5 or settling_time < 20 * T:
        raise DesignError(f"settling in {settling_time:g} s is too fast for the sample period "
                          f"{T:g} s; ask for at least {shortest:.3g} s")
    z = complex(np.exp(complex(-zeta * wn, wd) * T))
    zi = 1.0 / z
    g = complex(np.polyval(plant.model.b[::-1], zi) / np.polyval(plant.model.a[::-1], zi))
    kp, ki = solve_pi(plant, z, complex(-1.0 / g))
    _check(kp, ki, f"settling in {settling_time:g} s with {overshoot_percent:g} % overshoot")
    targets = {"settling_time": float(settling_time),
               "overshoot_percent": float(overshoot_percent)}
    return PIDesign(kp, ki, integer_gains(plant, kp, ki, runaway), "pole_placement", targets)


def runaway_detection(plant: Any) -> tuple[int, int]:
    """``(runaway_samples, runaway_margin)`` for the device: the check applies after
    :data:`RUNAWAY_SECONDS` of saturation, and the error may grow by 2 counts (the encoder's
    quantisation) before it counts as running away."""
    return max(2, round(RUNAWAY_SECONDS / plant.sample_period)), 2


def integer_gains(plant: Any, kp: float, ki: float, runaway: bool = True) -> SpeedLoopGains:
    """The device's ``kp, ki, shift`` for SI gains: the largest shift (finest gains) with both
    integers within 0..32767.

    Raises
    ------
    DesignError
        A gain too large for the device at shift 0, or an integral gain that rounds to 0.
    """
    scale = plant.gain_scale
    kp_f, ki_f = kp / scale, ki / scale
    for shift in range(15, -1, -1):
        kp_i, ki_i = round(kp_f * (1 << shift)), round(ki_f * (1 << shift))
        if kp_i <= 32767 and ki_i <= 32767:
            break
    else:
        raise DesignError(f"Kp = {kp:.3g} V/(rad/s) is beyond the device's integer range "
                          f"(at most {32767 * scale:.3g}); ask for less bandwidth")
    if ki_i < 1:
        raise DesignError(f"Ki = {ki / plant.sample_period:.3g} V/rad rounds to 0 on the "
                          f"device (its finest step is {scale / 32768 / plant.sample_period:.3g}"
                          " V/rad); ask for more bandwidth or a faster settling")
    samples, margin = runaway_detection(plant) if runaway else (0, 0)
    return SpeedLoopGains(int(kp_i), int(ki_i), shift, samples, margin)


def realised_gains(plant: Any, gains: SpeedLoopGains) -> tuple[float, float]:
    """The SI ``(Kp, Ki per sample)`` that the device's integers stand for."""
    scale = plant.gain_scale / (1 << gains.shift)
    return gains.kp * scale, gains.ki * scale


def ziegler_nichols(plant: Any, runaway: bool = True) -> PIDesign:
    """The step-response rule of thumb: Ziegler–Nichols' PI from the model's open-loop step
    (the tangent at the inflection point: dead time ``L``, time constant ``τ``, gain ``K``):
    ``Kp = 0.9 τ / (K L)``, ``Ti = 3.33 L`` (``L`` at least one sample)."""
    T = plant.sample_period
    n = max(200, int(round(10 * max(np.nanmax(np.abs(plant.model.time_constants)), T) / T)))
    s = plant.model.step_response(min(n, 200_000))
    K = float(s[-1])
    slope = np.diff(s) / T
    i = int(np.argmax(slope))
    tangent = float(slope[i])
    t_i = (i + 1) * T
    dead = max(T, t_i - float(s[i + 1]) / tangent)
    tau = K / tangent
    kp = 0.9 * tau / (K * dead)
    ti = dead / 0.3
    ki = kp * T / ti
    return PIDesign(kp, ki, integer_gains(plant, kp, ki, runaway), "ziegler_nichols",
                    {"dead_time": dead, "time_constant": tau, "gain": K})
