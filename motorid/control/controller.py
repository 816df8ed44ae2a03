"""``controller.json``: a designed speed controller, the prediction and the model behind it.

The file holds what the device runs (the integer gains and limits), what was designed (the
SI gains and the specification), what was predicted (step metrics, margins, Ms, the spread
over the model's uncertainty, saturation) and the plant it was designed on (the model and
the device's scales). :meth:`Controller.check_device` refuses to run it on a device whose
scales differ: gains designed at another sample period or encoder are wrong there.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from motorid.control.design import PIDesign
from motorid.control.plant import Plant
from motorid.ident import Model
from motorid.speed_loop import SpeedLoopGains

__all__ = ["Controller", "ControllerMismatch", "load_controller", "CONTROLLER_FORMAT",
           "CONTROLLER_FILE"]

CONTROLLER_FORMAT = 1
CONTROLLER_FILE = "controller.json"
MAX_CONTROLLER_BYTES = 8 << 20


class ControllerMismatch(ValueError):
    """A controller file that does not fit the device or the request (one line)."""


@dataclass
class Controller:
    """A designed PI speed controller and its prediction.

    Parameters
    ----------
    plant : Plant
    design : PIDesign
    prediction : dict
        ``{"setpoint": rad/s, "samples": n, "delay": samples, "metrics": {...},
        "saturated_samples": n}``.
    margins : dict
    robustness : dict
    warnings : list of str
    """

    plant: Plant
    design: PIDesign
    prediction: dict[str, Any] = field(default_factory=dict)
    margins: dict[str, Any] = field(default_factory=dict)
    robustness: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def gains(self) -> SpeedLoopGains:
        """The device's integers."""
        return self.design.gains

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        p = self.plant
        return {"format": CONTROLLER_FORMAT, "kind": "pi_speed",
                "device": p.device_dict(),
                "gains": self.gains.to_dict(),
                "anti_windup": "clamping (the integrator holds while the output is at the "
                               "limit and the error drives it further)",
                "design": self.design.to_dict(p),
                "prediction": self.prediction, "margins": self.margins,
                "robustness": self.robustness, "warnings": list(self.warnings),
                "model": {"source": p.source, "speed_per_volt": p.speed_per_volt,
                          **p.model.to_dict()}}

    def to_json(self) -> str:
        """The file's text."""
        return json.dumps(self.to_dict(), indent=1, allow_nan=False) + "\n"

    def save(self, path: str | Path) -> Path:
        """Write it (atomically, :mod:`motorid.safefile`)."""
        from motorid.safefile import atomic_write

        path = Path(path)
        atomic_write(path, self.to_json())
        return path

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Controller:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        ControllerMismatch
            Not a controller file of this format, or a field missing or out of range.
        """
        if not isinstance(d, dict) or d.get("kind") != "pi_speed":
            raise ControllerMismatch("not a motorid controller file (no \"kind\": "
                                     "\"pi_speed\"); write one with `motorid tune SESSION`")
        if d.get("format") != CONTROLLER_FORMAT:
            raise ControllerMismatch(f"controller format {d.get('format')!r} is not "
                                     f"{CONTROLLER_FORMAT}; tune again with this motorid")
        try:
            dev, des = d["device"], d["design"]
            model = Model.from_dict({k: v for k, v in d["model"].items()
                                     if k not in ("source", "speed_per_volt")})
            spv = d["model"].get("speed_per_volt")
            plant = Plant(model, float(dev["supply_voltage"]), int(dev["pwm_max"]),
                          int(dev["encoder_cpr"]), float(dev["voltage_limit"]),
                          str(d["model"].get("source", "")),
                          None if spv is None else float(spv))
            if not math.isclose(plant.sample_period, float(dev["sample_period"]),
                                rel_tol=1e-9):
                raise ValueError("its model's period is not its device's sample_period")
            gains = SpeedLoopGains(**d["gains"])
            design = PIDesign(float(des["kp"]), float(des["ki_per_sample"]), gains,
                              str(des["method"]), dict(des.get("targets") or {}))
        except (KeyError, TypeError, ValueError) as e:
            raise ControllerMismatch(f"controller file is damaged ({e}); tune again with "
                                     "`motorid tune SESSION`") from None
        return cls(plant, design, dict(d.get("prediction") or {}),
                   dict(d.get("margins") or {}), dict(d.get("robustness") or {}),
                   list(d.get("warnings") or []))

    def check_device(self, info: Any, sample_period: float, voltage_limit: float) -> None:
        """Refuse to run on a device or at a period this controller was not designed for.

        Raises
        ------
        ControllerMismatch
            One line naming the first difference and the fix.
        """
        p = self.plant
        fix = "tune a controller for this motor (`motorid tune SESSION` on its session)"
        if not math.isclose(sample_period, p.sample_period, rel_tol=1e-9):
            raise ControllerMismatch(
                f"the controller was designed for a {p.sample_period * 1e3:g} ms sample "
                f"period, this run's is {sample_period * 1e3:g} ms: its gains would be wrong; "
                f"run at {p.sample_period:g} s or {fix}")
        for name, theirs, unit in (("encoder_cpr", info.encoder_cpr, " counts/rev"),
                                   ("pwm_max", info.pwm_max, ""),
                                   ("supply_voltage", info.supply_voltage, " V")):
            ours = getattr(p, name)
            if theirs is None or not math.isclose(float(theirs), float(ours), rel_tol=1e-6):
                raise ControllerMismatch(
                    f"the controller was designed for a device with {name} {ours:g}{unit}, "
                    f"this device reports {theirs if theirs is not None else 'none'}: it is "
                    f"for another motor; {fix}")
        if voltage_limit + 1e-9 < p.voltage_limit:
            raise ControllerMismatch(
                f"the controller was designed for a {p.voltage_limit:g} V limit, this run's "
                f"voltage limit is {voltage_limit:g} V; raise it to {p.voltage_limit:g} V or "
                f"{fix}")


def load_controller(path: str | Path) -> Controller:
    """Read a ``controller.json`` (a session folder stands for the one in it).

    Raises
    ------
    ControllerMismatch
        Missing, not regular, not JSON, or not a controller file; one line.
    """
    from motorid.session import SessionError, read_json

    path = Path(path)
    if path.is_dir():
        path = path / CONTROLLER_FILE
    try:
        data = read_json(path, MAX_CONTROLLER_BYTES)
    except FileNotFoundError:
        raise ControllerMismatch(f"{path}: no such controller file; write one with "
                                 "`motorid tune SESSION`") from None
    except SessionError as e:
        raise ControllerMismatch(f"{path}: {e}") from None
    return Controller.from_dict(data)
