"""The device's PI speed loop in fixed point: the one integer arithmetic of closed-loop mode.

``docs/protocol.md`` ("The speed loop") is the normative text; this module is its Python
implementation, used by the emulated device and the simulated transport, and the firmware's
C implementation must produce the same ``u`` (and integrator) for the same inputs, which the
vectors in ``tests/vectors/speed-loop-v2.txt`` pin.

Units: the setpoint ``r`` and the error are in 1/16 encoder count per sample period
(:data:`SPEED_SHIFT` = 4); ``dcount`` is the encoder count change over the period that ends
at the sample instant; ``u`` is a PWM duty count. At every sample instant of a closed-loop
experiment, after reading ``dcount[k]``::

    e     = sat16(r − 16·dcount)            i32 arithmetic, saturated to i16
    p     = kp · e                          i32
    I_new = sat32(I + ki · e)
    v     = sat32(p + I_new) >> shift       arithmetic shift: floor division by 2^shift
    u     = clamp(v, −limit_duty, +limit_duty)
    I     = I if (v > limit_duty and e > 0) or (v < −limit_duty and e < 0) else I_new

Runaway detection (``runaway_samples > 0``): a sample is saturated toward the error when
``u ≠ 0``, ``|u| = limit_duty`` and ``sign(u) = sign(e)``. A run of such samples starts
with ``e0 = |e|`` at its first; from its ``runaway_samples``-th sample on, a sample with
``|e| > e0 + 16 · runaway_margin`` trips it: the device applies 0 instead of ``u`` (the row
records ``u = 0``), sends FAULT(RUNAWAY) and DONE(FAULT). Any other sample, and an underrun,
ends the run. A streamed sample without its setpoint (an underrun) bypasses the loop: ``u``
is the underrun duty, ``I`` is held, and the row records the setpoint 0.

>>> loop = SpeedLoop(SpeedLoopGains(kp=64, ki=8, shift=6), limit_duty=200)
>>> [loop.step(160, d) for d in (0, 2, 5, 9, 10)]
[180, 164, 126, 64, 48]
>>> loop.integrator
3072
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "SPEED_SHIFT",
    "SpeedLoopGains",
    "SpeedLoop",
    "LoopTrace",
    "run_loop",
    "RigLoop",
    "setpoint_from_speed",
    "speed_from_setpoint",
    "sat16",
    "sat32",
]

SPEED_SHIFT = 4
"""Setpoints carry 2^4 = 16 steps per encoder count per sample period."""

_I16 = (-(1 << 15), (1 << 15) - 1)
_I32 = (-(1 << 31), (1 << 31) - 1)


def sat16(x: int) -> int:
    """``x`` saturated to int16."""
    return _I16[0] if x < _I16[0] else _I16[1] if x > _I16[1] else x


def sat32(x: int) -> int:
    """``x`` saturated to int32."""
    return _I32[0] if x < _I32[0] else _I32[1] if x > _I32[1] else x


@dataclass(frozen=True)
class SpeedLoopGains:
    """The CONTROL message's fields: integer gains and the runaway detection.

    Parameters
    ----------
    kp, ki : int
        Proportional and integral gains, 0..32767: ``u = (kp·e + Σ ki·e) / 2^shift``.
    shift : int
        0..15.
    runaway_samples : int
        Saturated samples before the runaway check applies (0: no runaway detection).
    runaway_margin : int
        Encoder counts per period that the error may grow by during a saturated run
        before it counts as a runaway.
    """

    kp: int
    ki: int
    shift: int
    runaway_samples: int = 0
    runaway_margin: int = 0

    def __post_init__(self) -> None:
        for name, low, high in (("kp", 0, 32767), ("ki", 0, 32767), ("shift", 0, 15),
                                ("runaway_samples", 0, 65535), ("runaway_margin", 0, 65535)):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or not low <= value <= high:
                raise ValueError(f"speed loop {name} must be an integer in {low}..{high}, "
                                 f"got {value!r}")

    def to_dict(self) -> dict[str, int]:
        """A JSON-ready dict."""
        return {"kp": self.kp, "ki": self.ki, "shift": self.shift,
                "runaway_samples": self.runaway_samples,
                "runaway_margin": self.runaway_margin}


@dataclass
class SpeedLoop:
    """One experiment's loop state: the integrator and the runaway detector.

    Parameters
    ----------
    gains : SpeedLoopGains
    limit_duty : int
        The experiment's duty limit (RUN ``limit_duty``).
    """

    gains: SpeedLoopGains
    limit_duty: int
    integrator: int = 0
    error: int = 0
    """The last sample's error ``e``."""
    tripped: bool = False
    """Set by the sample that detected a runaway; the experiment ends there."""
    _run: int = field(default=0, repr=False)
    _e0: int = field(default=0, repr=False)

    def step(self, r: int, dcount: int) -> int:
        """The duty for this sample, from its setpoint ``r`` and encoder change ``dcount``."""
        g, limit = self.gains, self.limit_duty
        e = sat16(int(r) - 16 * int(dcount))
        i_new = sat32(self.integrator + g.ki * e)
        v = sat32(g.kp * e + i_new) >> g.shift
        u = -limit if v < -limit else limit if v > limit else v
        if not ((v > limit and e > 0) or (v < -limit and e < 0)):
            self.integrator = i_new
        self.error = e
        if g.runaway_samples:
            if u != 0 and abs(u) == limit and (u > 0) == (e > 0) and e != 0:
                if self._run == 0:
                    self._e0 = abs(e)
                self._run += 1
                if self._run >= g.runaway_samples and abs(e) > self._e0 + 16 * g.runaway_margin:
                    self.tripped = True
                    return 0
            else:
                self._run = 0
        return u

    def underrun(self) -> None:
        """A streamed sample without its setpoint: the loop is bypassed, ``I`` held."""
        self._run = 0
        self.error = 0


@dataclass(frozen=True)
class LoopTrace:
    """What :func:`run_loop` computed, one entry per sample (int64 arrays)."""

    u: np.ndarray
    integrator: np.ndarray
    """The integrator after each sample."""
    tripped_at: int | None
    """Index of the sample that detected a runaway (its ``u`` is 0), else ``None``."""


def run_loop(gains: SpeedLoopGains, limit_duty: int, r: Any, dcount: Any,
             underrun: Any = None, underrun_duty: int = 0) -> LoopTrace:
    """Run the loop over recorded ``(r, dcount)`` and return the ``u`` it applies.

    ``underrun`` marks samples that ran without their streamed setpoint (``u`` is then
    ``underrun_duty`` clamped to the limit). Samples after a runaway trip are not computed:
    the traces end at the trip sample.
    """
    r = np.asarray(r, dtype=np.int64)
    dcount = np.asarray(dcount, dtype=np.int64)
    missing = np.zeros(len(r), bool) if underrun is None else np.asarray(underrun, bool)
    loop = SpeedLoop(gains, int(limit_duty))
    held = max(-limit_duty, min(limit_duty, int(underrun_duty)))
    u, integ = [], []
    for rk, dk, miss in zip(r.tolist(), dcount.tolist(), missing.tolist(), strict=True):
        if miss:
            loop.underrun()
            u.append(held)
        else:
            u.append(loop.step(rk, dk))
        integ.append(loop.integrator)
        if loop.tripped:
            return LoopTrace(np.array(u, np.int64), np.array(integ, np.int64), len(u) - 1)
    return LoopTrace(np.array(u, np.int64), np.array(integ, np.int64), None)


def setpoint_from_speed(omega: Any, encoder_cpr: int, period: float) -> np.ndarray:
    """Setpoints (int16 array) for speeds ``omega`` (rad/s):
    ``round(ω · encoder_cpr · T / 2π · 16)``, saturated to int16."""
    scale = encoder_cpr * period / (2 * math.pi) * (1 << SPEED_SHIFT)
    r = np.rint(np.asarray(omega, dtype=float) * scale)
    return np.clip(r, _I16[0], _I16[1]).astype(np.int16)


def speed_from_setpoint(r: Any, encoder_cpr: int, period: float) -> np.ndarray:
    """Speeds (rad/s) that setpoints ``r`` stand for."""
    scale = 2 * math.pi / (encoder_cpr * period * (1 << SPEED_SHIFT))
    return np.asarray(r, dtype=float) * scale


class RigLoop:
    """The loop closed around a simulated rig (:class:`motorid.rig.MotorRig` with an
    encoder), one sample instant at a time, as the emulated device and the sim run it.

    At each instant the encoder is read first (the count change over the period that ends
    now, with the rig's measurement noise in whole counts), the loop computes ``u`` from
    it, and the rig then applies ``u`` over the period; the armature current of the row is
    the one at the instant.

    ``MotorRig`` measures and advances in one call (:meth:`~motorid.rig.MotorRig.sample`),
    while the loop needs the measurement before it can choose the input; so this reads the
    instant's encoder count from the rig's state and its count reference. That reference is
    the rig's own (``MotorRig._count_prev``): a public "measure now" on the rig would
    replace the one private read here.

    Parameters
    ----------
    rig : MotorRig
        The plant, at the experiment's period, after its rest.
    volts_per_duty : float
        Supply voltage / pwm_max.
    encoder_sign : {1, -1}
        −1: the encoder's A and B are swapped (the device counts the other way).
    """

    def __init__(self, rig: Any, volts_per_duty: float, encoder_sign: int = 1) -> None:
        if not rig.options.encoder_cpr:
            raise ValueError("a closed loop needs an encoder on the rig (encoder_cpr > 0)")
        self.rig = rig
        self.volts_per_duty = float(volts_per_duty)
        self.encoder_sign = 1 if encoder_sign >= 0 else -1
        self._counts_per_rad = rig.options.encoder_cpr / (2 * math.pi)

    def _dcount_now(self) -> int:
        rig = self.rig
        count = math.floor(float(rig.x[2]) * self._counts_per_rad)
        d = count - int(rig._count_prev)
        if rig.noise_sigma:
            per_count = 2 * math.pi / (rig.options.encoder_cpr * rig.dt)
            d += int(np.rint(rig.rng.normal(0.0, rig.noise_sigma / per_count)))
        return self.encoder_sign * d

    def step(self, loop: SpeedLoop, r: int, held: int | None = None
             ) -> tuple[int, int, float]:
        """One instant: ``(u, dcount, current)``; ``held`` is the duty of an underrun (the
        loop is bypassed)."""
        d = self._dcount_now()
        if held is None:
            u = loop.step(r, d)
        else:
            loop.underrun()
            u = held
        sample = self.rig.sample(np.array([u * self.volts_per_duty]))
        return u, d, float(sample.i[0])
