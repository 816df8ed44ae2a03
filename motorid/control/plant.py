"""The plant a speed controller is designed for: an identified model and the device's scales.

The model maps the applied voltage (V) to the measured speed (rad/s, the encoder's mean
speed over the period) at the sample period; the device's loop works in its own integers
(duty counts, setpoints in 1/16 count per period, :mod:`motorid.speed_loop`). :class:`Plant`
holds both, and converts between SI gains and integer ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from motorid.ident import Model
from motorid.speed_loop import SPEED_SHIFT

__all__ = ["Plant", "PlantError"]


class PlantError(ValueError):
    """A session or file that does not give what a controller design needs."""


@dataclass(frozen=True, eq=False)
class Plant:
    """An identified speed model on a device.

    Parameters
    ----------
    model : motorid.ident.Model
        Voltage → speed at ``sample_period``.
    supply_voltage, pwm_max : float, int
        Duty ±pwm_max applies ±supply_voltage.
    encoder_cpr : int
        Counts per revolution after ×4 decoding.
    voltage_limit : float
        V; the loop's output is clamped to ±this (as RUN's ``limit_duty``).
    source : str
        Where the model came from (a session folder), for the record.
    speed_per_volt : float, optional
        The steady speed per volt where the model's static gain does not give it: a model
        fitted to detrended data describes the dynamics around the operating point, not the
        offset (friction) that the means removed, so the session's mean speed over its mean
        voltage is used instead.
    """

    model: Model
    supply_voltage: float
    pwm_max: int
    encoder_cpr: int
    voltage_limit: float
    source: str = ""
    speed_per_volt: float | None = None

    def __post_init__(self) -> None:
        for name in ("supply_voltage", "pwm_max", "encoder_cpr", "voltage_limit"):
            value = getattr(self, name)
            if value is None or not value > 0:
                raise PlantError(f"the plant's {name} must be > 0, got {value!r} (a closed "
                                 "loop needs a device with an encoder and a PWM duty)")

    @property
    def sample_period(self) -> float:
        """s."""
        return self.model.dt

    @property
    def volts_per_duty(self) -> float:
        """V per duty count."""
        return self.supply_voltage / self.pwm_max

    @property
    def setpoint_per_speed(self) -> float:
        """Setpoint units (1/16 count per period) per rad/s."""
        return self.encoder_cpr * self.sample_period * (1 << SPEED_SHIFT) / (2 * math.pi)

    @property
    def speed_resolution(self) -> float:
        """rad/s of one encoder count per period."""
        return 2 * math.pi / (self.encoder_cpr * self.sample_period)

    @property
    def limit_duty(self) -> int:
        """The duty limit RUN carries for :attr:`voltage_limit` (rounded as the host does)."""
        return int(min(self.pwm_max, round(self.voltage_limit / self.volts_per_duty)))

    @property
    def gain_scale(self) -> float:
        """V per rad/s of an integer gain of 1 at shift 0: ``setpoint_per_speed · V/duty``."""
        return self.setpoint_per_speed * self.volts_per_duty

    @property
    def no_load_speed(self) -> float:
        """rad/s the motor reaches at the voltage limit: the model's static gain (or
        :attr:`speed_per_volt`) × the limit."""
        gain = (abs(self.model.static_gain) if self.speed_per_volt is None
                else self.speed_per_volt)
        return gain * self.limit_duty * self.volts_per_duty

    def frequency_response(self, omega: np.ndarray) -> np.ndarray:
        """``G(e^{jωT})`` of the model (its input delay included) at ``omega`` rad/s."""
        z = np.exp(1j * np.asarray(omega, dtype=float) * self.sample_period)
        zi = 1.0 / z
        num = np.polyval(self.model.b[::-1], zi)
        den = np.polyval(self.model.a[::-1], zi)
        return num / den

    def with_model(self, model: Model) -> Plant:
        """The same device with another model (a draw from the covariance, say)."""
        return Plant(model, self.supply_voltage, self.pwm_max, self.encoder_cpr,
                     self.voltage_limit, self.source, self.speed_per_volt)

    def device_dict(self) -> dict[str, Any]:
        """What a device must match to run a controller designed on this plant."""
        return {"sample_period": self.sample_period, "supply_voltage": self.supply_voltage,
                "pwm_max": self.pwm_max, "encoder_cpr": self.encoder_cpr,
                "voltage_limit": self.voltage_limit, "limit_duty": self.limit_duty}

    @classmethod
    def from_session(cls, path: str | Path, method: str | None = None,
                     voltage_limit: float | None = None) -> Plant:
        """The plant of a session folder: its model (``method``, default the summary's)
        and its device's calibration.

        Raises
        ------
        PlantError
            No models.json, no such method, or a device without encoder or PWM.
        """
        from motorid.session import MAX_META_BYTES, MAX_MODELS_BYTES, SessionError, read_json

        folder = Path(path)
        try:
            models = read_json(folder / "models.json", MAX_MODELS_BYTES)
            meta = read_json(folder / "session.json", MAX_META_BYTES)
        except FileNotFoundError as e:
            raise PlantError(f"{folder} has no {Path(e.filename or 'models.json').name}: give a "
                             "session folder (`motorid sessions` lists them) that was fitted "
                             f"(`motorid fit {folder}`)") from None
        except (SessionError, OSError) as e:
            raise PlantError(f"{e}; fit the session first with `motorid fit {folder}`"
                             ) from None
        chosen = method or (meta.get("summary") or {}).get("method") or "oe"
        available = models.get("models") or {}
        if chosen not in available:
            raise PlantError(f"session {folder} has no {chosen!r} model; it has "
                             f"{', '.join(sorted(available)) or 'none'} (choose with --method)")
        model = Model.from_dict(available[chosen])
        cal = meta.get("calibration") or {}
        config = meta.get("config") or {}
        limit = voltage_limit or (config.get("experiment") or {}).get("voltage_limit")
        missing = [k for k in ("supply_voltage", "pwm_max", "encoder_cpr") if not cal.get(k)]
        if missing:
            raise PlantError(f"session {folder}'s device reported no {', '.join(missing)}: a "
                             "closed loop needs an encoder and a PWM duty")
        return cls(model, float(cal["supply_voltage"]), int(cal["pwm_max"]),
                   int(cal["encoder_cpr"]), float(limit), str(folder),
                   _detrended_speed_per_volt(models.get("detrended")))


def _detrended_speed_per_volt(detrended: Any) -> float | None:
    """Median of the experiments' mean speed over mean voltage (``None`` if not detrended)."""
    if not isinstance(detrended, dict):
        return None
    u = np.asarray(detrended.get("u_mean") or [], dtype=float)
    y = np.asarray(detrended.get("y_mean") or [], dtype=float)
    ok = (np.abs(u) > 1e-9) & np.isfinite(u) & np.isfinite(y)
    if len(u) != len(y) or not ok.any():
        return None
    return float(np.median(np.abs(y[ok] / u[ok])))
