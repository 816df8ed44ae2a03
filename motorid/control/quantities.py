"""The quantities ``motorid tune`` and ``motorid run --setpoint`` take, with their units:
``8Hz``, ``0.3s`` or ``300ms``, ``5%``, ``50rad/s`` or ``480rpm``, ``step:50rad/s``.

>>> frequency("8Hz"), duration("300ms"), percent("5%"), speed("60rpm") > 6.28
(8.0, 0.3, 5.0, True)
>>> setpoint_profile("step:50rad/s")
('step', 50.0)
"""

from __future__ import annotations

import argparse
import math
import re

__all__ = ["frequency", "duration", "percent", "speed", "setpoint_profile", "PROFILES"]

PROFILES = ("step",)

_NUMBER = r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)"


def _parse(text: str, units: dict[str, float], what: str, example: str) -> float:
    m = re.fullmatch(_NUMBER + r"\s*([A-Za-z/%]*)", text.strip())
    if not m:
        raise argparse.ArgumentTypeError(f"expected {what} such as {example}, got {text!r}")
    unit = m.group(2)
    if unit not in units:
        raise argparse.ArgumentTypeError(
            f"unknown unit {unit!r} for {what}; use one of "
            f"{', '.join(u for u in units if u) or 'none'}, e.g. {example}")
    value = float(m.group(1)) * units[unit]
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite {what}, got {text!r}")
    return value


def _positive(value: float, what: str, text: str) -> float:
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected {what} > 0, got {text!r}")
    return value


def frequency(text: str) -> float:
    """Hz (``8Hz``, ``8``, ``0.5kHz``)."""
    return _positive(_parse(text, {"": 1.0, "Hz": 1.0, "kHz": 1e3}, "a frequency", "8Hz"),
                     "a frequency", text)


def duration(text: str) -> float:
    """s (``0.3s``, ``300ms``, ``0.3``)."""
    return _positive(_parse(text, {"": 1.0, "s": 1.0, "ms": 1e-3}, "a duration", "0.3s"),
                     "a duration", text)


def percent(text: str) -> float:
    """% (``5%``, ``5``)."""
    value = _parse(text, {"": 1.0, "%": 1.0}, "a percentage", "5%")
    if not 0 < value < 100:
        raise argparse.ArgumentTypeError(f"expected a percentage in (0, 100), got {text!r}")
    return value


def speed(text: str) -> float:
    """rad/s (``50rad/s``, ``480rpm``, ``50``)."""
    return _parse(text, {"": 1.0, "rad/s": 1.0, "rpm": 2 * math.pi / 60}, "a speed",
                  "50rad/s")


def setpoint_profile(text: str) -> tuple[str, float]:
    """``KIND:SPEED``, e.g. ``step:50rad/s``: a step from rest to the speed."""
    kind, sep, value = text.partition(":")
    if not sep or kind.strip() not in PROFILES:
        raise argparse.ArgumentTypeError(
            f"expected a setpoint profile such as step:50rad/s (kinds: {', '.join(PROFILES)}),"
            f" got {text!r}")
    v = speed(value)
    if v == 0:
        raise argparse.ArgumentTypeError(f"a step to 0 rad/s is no step; give a speed, got "
                                         f"{text!r}")
    return kind.strip(), v
