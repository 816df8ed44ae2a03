"""The simulated transport: a :class:`~motorid.rig.MotorRig` behind the Transport interface.

It behaves like a device: it applies the excitation (clamped to the request's voltage limit,
then saturated and quantised by the rig's supply and PWM), measures the speed the way the
rig does (``ω`` at the sample instant, or the encoder's mean speed over the period), keeps
its own clock, and carries the motor's state from one experiment to the next. Between
experiments the motor runs down at zero input for the configured rest.

By default it runs as fast as it can and lets its clock run virtually (``DeviceInfo.extra
["virtual_time"]`` is true, so the runner does not wait for the rest). With
``realtime=True`` it paces every block to the wall clock, as a device would.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from motorid.motor import PAPER_MOTOR, DCMotor
from motorid.rig import MotorRig, RigOptions
from motorid.transport.base import (
    DeviceInfo,
    ExperimentRequest,
    ExperimentStats,
    SampleBlock,
    Transport,
    TrueModel,
)

__all__ = ["SimTransport"]

MAX_BLOCK = 65535
REALTIME_BLOCK_SECONDS = 0.05
"""In real time, blocks hold about this much time so a live viewer updates smoothly."""


class SimTransport(Transport):
    """A simulated DC motor rig.

    Parameters
    ----------
    config : motorid.config.Config, optional
        Takes the motor, rig options, seed and rest from it ([sim] and [experiment]).
    realtime : bool
        Pace samples to the wall clock.
    motor, rig, seed, rest
        Override (or, without ``config``, give) the motor, the rig options, the noise seed
        and the rest between experiments (s).
    """

    scheme = "sim"

    def __init__(self, config: Any = None, realtime: bool = False, *,
                 motor: DCMotor | None = None, rig: RigOptions | None = None,
                 seed: int | None = None, rest: float | None = None) -> None:
        super().__init__()
        if config is not None:
            motor = motor or config.sim.motor
            rig = rig or config.sim.rig
            seed = config.sim.seed if seed is None else seed
            rest = config.experiment.rest if rest is None else rest
        self.motor = motor or PAPER_MOTOR
        self.rig_options = rig or RigOptions()
        self.seed = 0 if seed is None else int(seed)
        self.rest_seconds = 0.0 if rest is None else float(rest)
        self.realtime = bool(realtime)
        self.rig: MotorRig | None = None
        self.device_time = 0.0
        self._last_end_wall: float | None = None
        self._ran_before = False
        self.output_zeroed = True

    # -- hooks -------------------------------------------------------------------------
    def _open(self) -> DeviceInfo:
        o = self.rig_options
        return DeviceInfo(
            transport="sim",
            name="simulated DC motor",
            min_sample_period=1e-5,
            max_sample_period=10.0,
            max_block=MAX_BLOCK,
            encoder_cpr=o.encoder_cpr or None,
            pwm_max=o.pwm_max or None,
            supply_voltage=o.supply_voltage or None,
            extra={
                "motor": self.motor.to_dict(),
                "measurement": o.measurement,
                "noise_std": o.noise_std,
                "noise_percent": o.noise_percent,
                "friction": o.friction,
                "load": {"kind": o.load.kind, "torque": o.load.torque, "at": o.load.at,
                         "correlation_time": o.load.correlation_time},
                "seed": self.seed,
                "realtime": self.realtime,
                "virtual_time": not self.realtime,
            },
        )

    def rig_for(self, sample_period: float) -> MotorRig:
        """The rig discretised at ``sample_period``; the motor's state is kept."""
        if self.rig is None:
            self.rig = MotorRig(self.motor, sample_period, self.rig_options, seed=self.seed)
        self.rig = self.rig.with_period(sample_period)
        return self.rig

    def true_model(self, sample_period: float) -> TrueModel:
        """The exact discrete model of what this rig measures, and its motor."""
        theta, na, nb, nk = MotorRig(self.motor, sample_period, self.rig_options).true_theta()
        return TrueModel(theta, na, nb, nk, self.motor)

    def _run(self, request: ExperimentRequest, stats: ExperimentStats) -> Iterator[SampleBlock]:
        dt, n = request.sample_period, request.n_samples
        rig = self.rig_for(dt)
        limit = request.voltage_limit
        u_req = np.clip(request.excitation.generate(n, dt), -limit, limit)
        u = rig.applied_voltage(u_req)
        if self.rig_options.pwm_max:
            # like a device, clamp the duty to the largest step inside the limit
            step = self.rig_options.supply_voltage / self.rig_options.pwm_max
            limit_duty = np.floor(limit / step + 1e-9)
            u = np.clip(u, -limit_duty * step, limit_duty * step)
        # the motor runs down between experiments (the first one starts from rest)
        if self._ran_before:
            rest = self.rest_seconds
            if self.realtime and self._last_end_wall is not None:
                rest = max(rest, time.monotonic() - self._last_end_wall)
            rig.rest(rest)
            self.device_time += rest
        self._ran_before = True
        rig.start_experiment(rig.noise_for_peak(min(request.excitation.peak, limit)))
        if request.block_size:
            block = request.block_size
        elif self.realtime:
            block = max(1, int(round(REALTIME_BLOCK_SECONDS / dt)))
        else:
            block = min(n, MAX_BLOCK)
        t0 = self.device_time
        wall0 = time.monotonic()
        self.output_zeroed = False
        try:
            for seq, k0 in enumerate(range(0, n, block)):
                k1 = min(n, k0 + block)
                if self.realtime:
                    # a block is complete once its last sample instant has passed
                    wait = wall0 + (k1 - 1) * dt - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                y = rig.measure(u[k0:k1])
                t = t0 + np.arange(k0, k1) * dt
                self.device_time = t0 + k1 * dt
                yield SampleBlock(request.experiment_id, seq, k0, t, u[k0:k1].copy(), y)
            stats.done_reason = "complete"
        finally:
            self.output_zeroed = True
            self._last_end_wall = time.monotonic()

    def _zero_output(self) -> None:
        self.output_zeroed = True

    def _close(self) -> None:
        self.rig = None
