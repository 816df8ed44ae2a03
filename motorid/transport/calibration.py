"""Every conversion between a device's integers and SI units, in one place.

A device speaks duty counts, encoder counts, ADC counts and setpoints in 1/16 count per
period (``docs/protocol.md``); the host speaks volts, rad/s, amperes. :class:`Calibration`
holds what converts one into the other for one experiment: the device's calibration from
INFO (:class:`~motorid.transport.base.DeviceInfo`) and the sample period. The device
transports convert every SAMPLES block with it, build RUN's integers with it, and the sim
uses the same one, so that a simulated device rounds exactly as a real one does.

>>> from motorid.rig import CurrentSensor
>>> cal = Calibration(0.001, 12.0, 255, 4000, CurrentSensor(185.0, 2500.0, 5000.0, 10))
>>> float(cal.volts(np.array([255]))[0]), round(float(cal.speed(np.array([4]))[0]), 4)
(12.0, 6.2832)
>>> cal.amps(np.array([511, 512]), np.array([0, 0])).round(4).tolist()
[-0.0132, 0.0132]
>>> cal.setpoint(np.array([6.2832])).tolist(), cal.duty(np.array([6.0])).tolist()
([64], [128])
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from motorid.rig import CurrentSensor
from motorid.signals import volts_to_duty
from motorid.speed_loop import SPEED_SHIFT, setpoint_from_speed

__all__ = ["Calibration", "UnitsMissing"]


class UnitsMissing(ValueError):
    """The device did not report what a conversion needs (its supply, PWM, encoder, sensor)."""


@dataclass(frozen=True)
class Calibration:
    """The conversions of one experiment.

    Parameters
    ----------
    sample_period : float
        s.
    supply_voltage, pwm_max : float, int, optional
        Duty ±pwm_max applies ±supply_voltage.
    encoder_cpr : int, optional
        Counts per revolution after ×4 decoding.
    current_sensor : CurrentSensor, optional
        The current channel's sensor; a magnitude-only sensor is signed by the duty.
    """

    sample_period: float
    supply_voltage: float | None = None
    pwm_max: int | None = None
    encoder_cpr: int | None = None
    current_sensor: CurrentSensor | None = None

    @classmethod
    def of(cls, info: Any, sample_period: float) -> Calibration:
        """The calibration of a :class:`~motorid.transport.base.DeviceInfo` at a period."""
        return cls(sample_period, info.supply_voltage, info.pwm_max, info.encoder_cpr,
                   info.current_sensor)

    # -- device integers → SI --------------------------------------------------------------
    def _need(self, what: str, *values: Any) -> None:
        if any(v is None or v == 0 for v in values):
            raise UnitsMissing(f"the device did not report {what}")

    def volts(self, duty: np.ndarray) -> np.ndarray:
        """Applied voltage (V) of duty counts: ``u · supply / pwm_max``."""
        self._need("its supply voltage and PWM range", self.supply_voltage, self.pwm_max)
        return np.asarray(duty, dtype=np.float64) * (self.supply_voltage / self.pwm_max)

    def speed(self, dcount: np.ndarray) -> np.ndarray:
        """Mean speed (rad/s) over the period of encoder count changes."""
        self._need("its encoder resolution", self.encoder_cpr)
        return np.asarray(dcount, dtype=np.float64) * (
            2.0 * math.pi / (self.encoder_cpr * self.sample_period))

    def amps(self, adc: np.ndarray, duty: np.ndarray) -> np.ndarray:
        """Current (A) of ADC readings, each at the middle of its code:
        ``((adc + ½) · ref / 2^bits − zero) / mv_per_a``; a magnitude-only sensor's reading
        is negated where the applied duty is negative."""
        sensor = self.current_sensor
        if sensor is None:
            raise UnitsMissing("a current sensor calibration")
        i = sensor.amps(adc)
        if not sensor.bidirectional:
            i = np.where(np.asarray(duty) < 0, -i, i)
        return i

    def setpoint_speed(self, r: np.ndarray) -> np.ndarray:
        """Speed (rad/s) of setpoints in 1/16 count per period."""
        self._need("its encoder resolution", self.encoder_cpr)
        return np.asarray(r, dtype=np.float64) * (
            2.0 * math.pi / (self.encoder_cpr * self.sample_period * (1 << SPEED_SHIFT)))

    # -- SI → device integers --------------------------------------------------------------
    def duty(self, volts: Any) -> np.ndarray:
        """Duty counts (int16) of voltages, rounded to the nearest count
        (:func:`motorid.signals.volts_to_duty`, as the excitations' ``duty()`` do)."""
        self._need("its supply voltage and PWM range", self.supply_voltage, self.pwm_max)
        return volts_to_duty(volts, self.supply_voltage, self.pwm_max)

    def setpoint(self, speed: Any) -> np.ndarray:
        """Setpoints (int16) of speeds (rad/s): ``round(ω · cpr · T / 2π · 16)``, saturated."""
        self._need("its encoder resolution", self.encoder_cpr)
        return setpoint_from_speed(speed, self.encoder_cpr, self.sample_period)

    def max_setpoint_speed(self) -> float:
        """The largest speed (rad/s) a setpoint can carry at this period."""
        return float(self.setpoint_speed(np.array([32767]))[0])

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict: the scale of every column."""
        d: dict[str, Any] = {"sample_period": self.sample_period}
        if self.supply_voltage and self.pwm_max:
            d["volts_per_duty"] = self.supply_voltage / self.pwm_max
        if self.encoder_cpr:
            d["rad_s_per_count"] = 2 * math.pi / (self.encoder_cpr * self.sample_period)
            d["rad_s_per_setpoint"] = d["rad_s_per_count"] / (1 << SPEED_SHIFT)
        if self.current_sensor is not None:
            s = self.current_sensor
            d["current"] = {"amps_per_count": s.amps_per_count, "mv_per_a": s.mv_per_a,
                            "zero_mv": s.zero_mv, "ref_mv": s.ref_mv, "bits": s.bits,
                            "bidirectional": s.bidirectional}
        return d
