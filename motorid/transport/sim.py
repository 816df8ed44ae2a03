"""The simulated transport: a :class:`~motorid.rig.MotorRig` behind the Transport interface.

It behaves like a device: it applies the excitation (clamped to the request's voltage limit,
then saturated and quantised by the rig's supply and PWM), measures the speed the way the
rig does (``ω`` at the sample instant, or the encoder's mean speed over the period), keeps
its own clock, and carries the motor's state from one experiment to the next. Between
experiments the motor runs down at zero input for the configured rest.

It offers what a protocol-v2 device does, with the device's definitions: on a rig with PWM
the step, PRBS, square and ramp become duty counts exactly as a device generates them
(:meth:`~motorid.signals.Step.device_values`, the integers of
:mod:`motorid.protocol.excitation`), and the limit becomes ``limit_duty`` as RUN carries it;
the current channel is the rig's armature current through the configured
:class:`~motorid.rig.CurrentSensor` (``[sim.current]``: its noise and ADC quantisation,
converted back as the host converts a device's) or, without one, the exact current;
continuous experiments run until the consumer stops iterating; a streamed experiment takes
its values from the request's source after the same lead a device gets; and the closed loop
runs :mod:`motorid.speed_loop`'s integer arithmetic on the rig (it needs an encoder and a
PWM duty: ``[sim] encoder_cpr`` and ``pwm_max``), with its runaway detection.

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
from motorid.rig import CurrentSensor, MotorRig, RigOptions
from motorid.signals import DEVICE_EXCITATIONS, Chirp
from motorid.speed_loop import RigLoop, SpeedLoop
from motorid.transport.base import (
    DeviceFault,
    DeviceInfo,
    ExperimentRequest,
    ExperimentStats,
    SampleBlock,
    Transport,
    TrueModel,
    UnsupportedRequest,
)
from motorid.transport.calibration import Calibration
from motorid.transport.device import RUNAWAY_LINE
from motorid.transport.stream import SetpointSource, stream_delay

__all__ = ["SimTransport"]

MAX_BLOCK = 65535
REALTIME_BLOCK_SECONDS = 0.05
"""In real time, blocks hold about this much time so a live viewer updates smoothly."""
CONTINUOUS_BLOCK = 4096
"""Samples per block of a continuous experiment run as fast as possible."""


class SimTransport(Transport):
    """A simulated DC motor rig.

    Parameters
    ----------
    config : motorid.config.Config, optional
        Takes the motor, rig options, current sensor, seed and rest from it ([sim] and
        [experiment]).
    realtime : bool
        Pace samples to the wall clock.
    motor, rig, seed, rest, current_sensor
        Override (or, without ``config``, give) the motor, the rig options, the noise seed,
        the rest between experiments (s) and the current sensor (``None``: exact current).
    swap_encoder : bool
        The encoder's A and B swapped: the rig counts the other way (for tests of the
        closed loop's runaway detection).
    """

    scheme = "sim"

    def __init__(self, config: Any = None, realtime: bool = False, *,
                 motor: DCMotor | None = None, rig: RigOptions | None = None,
                 seed: int | None = None, rest: float | None = None,
                 current_sensor: CurrentSensor | None = None,
                 swap_encoder: bool = False) -> None:
        super().__init__()
        if config is not None:
            motor = motor or config.sim.motor
            rig = rig or config.sim.rig
            seed = config.sim.seed if seed is None else seed
            rest = config.experiment.rest if rest is None else rest
            current_sensor = current_sensor or getattr(config.sim, "current", None)
        self.motor = motor or PAPER_MOTOR
        self.rig_options = rig or RigOptions()
        self.seed = 0 if seed is None else int(seed)
        self.rest_seconds = 0.0 if rest is None else float(rest)
        self.realtime = bool(realtime)
        self.current_sensor = current_sensor
        self.encoder_sign = -1 if swap_encoder else 1
        self.rig: MotorRig | None = None
        self.device_time = 0.0
        self._last_end_wall: float | None = None
        self._ran_before = False
        self._sensor_rng = np.random.default_rng([self.seed, 1])
        self.output_zeroed = True

    # -- hooks -------------------------------------------------------------------------
    def _open(self) -> DeviceInfo:
        o = self.rig_options
        caps = {"current", "stream", "continuous"}
        if o.encoder_cpr and o.pwm_max:
            caps.add("closed_loop")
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
                "current": "sensor" if self.current_sensor is not None else "exact",
            },
            capabilities=frozenset(caps),
            current_sensor=self.current_sensor,
        )

    def _capability_hint(self, missing: list[str]) -> str:
        return ("a closed loop needs an encoder and a PWM duty on the rig: set [sim] "
                "encoder_cpr and pwm_max (with supply_voltage)")

    def check_request(self, request: ExperimentRequest) -> None:
        """Also refuse what the rig cannot do (a chirp without a length, a setpoint beyond
        what a setpoint carries)."""
        super().check_request(request)
        exc = request.excitation
        if isinstance(exc, Chirp) and request.continuous and not request.repeat:
            raise UnsupportedRequest(
                f"experiment {request.experiment_id}: a chirp sweeps over the experiment's "
                "length; a continuous one needs repeat (the sweep's length in samples)")
        if request.closed_loop and exc is not None:
            cal = self._calibration(request.sample_period)
            top = cal.max_setpoint_speed()
            if exc.peak > top:
                raise UnsupportedRequest(
                    f"setpoint {exc.peak:g} rad/s is beyond what a setpoint carries at "
                    f"{request.sample_period:g} s with {cal.encoder_cpr} counts/rev "
                    f"(±{top:.4g} rad/s); lower it or shorten the sample period")
            if not isinstance(exc, DEVICE_EXCITATIONS):
                raise UnsupportedRequest(
                    f"a closed-loop setpoint is a step, prbs, square or ramp (or streamed); "
                    f"{exc.kind} is not one a device generates")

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

    def _calibration(self, dt: float) -> Calibration:
        o = self.rig_options
        return Calibration(dt, o.supply_voltage or None, o.pwm_max or None,
                           o.encoder_cpr or None, self.current_sensor)

    # -- the experiment ------------------------------------------------------------------
    def _run(self, request: ExperimentRequest, stats: ExperimentStats) -> Iterator[SampleBlock]:
        dt, n = request.sample_period, request.n_samples
        rig = self.rig_for(dt)
        o = self.rig_options
        cal = self._calibration(dt)
        plan = _Plan(request, cal, bool(o.pwm_max))
        # the motor runs down between experiments (the first one starts from rest)
        if self._ran_before:
            rest = self.rest_seconds
            if self.realtime and self._last_end_wall is not None:
                rest = max(rest, time.monotonic() - self._last_end_wall)
            rig.rest(rest)
            self.device_time += rest
        self._ran_before = True
        peak = (request.voltage_limit if request.excitation is None or request.closed_loop
                else request.excitation.peak)
        rig.start_experiment(rig.noise_for_peak(min(peak, request.voltage_limit)))
        if request.block_size:
            block = request.block_size
        elif self.realtime:
            block = max(1, int(round(REALTIME_BLOCK_SECONDS / dt)))
        elif n is None:
            block = CONTINUOUS_BLOCK
        else:
            block = min(n, MAX_BLOCK)
        loop = None
        if request.closed_loop:
            loop = (SpeedLoop(request.controller, plan.limit_duty),
                    RigLoop(rig, o.supply_voltage / o.pwm_max, self.encoder_sign))
        t0 = self.device_time
        wall0 = time.monotonic()
        self.output_zeroed = False
        seq, k0 = 0, 0
        try:
            while n is None or k0 < n:
                k1 = k0 + block if n is None else min(n, k0 + block)
                if self.realtime:
                    # a block is complete once its last sample instant has passed
                    wait = wall0 + (k1 - 1) * dt - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                u, y, i, r, k1 = self._block(plan, rig, loop, k0, k1)
                t = t0 + np.arange(k0, k1) * dt
                self.device_time = t0 + k1 * dt
                yield SampleBlock(request.experiment_id, seq, k0, t, u, y, i, r,
                                  plan.underruns)
                stats.underruns = plan.underruns
                seq, k0 = seq + 1, k1
                if loop is not None and loop[0].tripped:
                    stats.done_reason = "fault"
                    raise DeviceFault(
                        f"simulated DC motor reported FAULT RUNAWAY: {RUNAWAY_LINE} "
                        f"(experiment {request.experiment_id}, sample {k1 - 1}); it zeroed "
                        "its output")
            stats.done_reason = "complete"
        except GeneratorExit:
            stats.done_reason = "stopped"
            raise
        finally:
            stats.underruns = plan.underruns
            self.output_zeroed = True
            self._last_end_wall = time.monotonic()

    def _block(self, plan: _Plan, rig: MotorRig, loop: tuple[SpeedLoop, RigLoop] | None,
               k0: int, k1: int) -> tuple[np.ndarray, ...]:
        """Samples ``k0 … k1 − 1``: u (V), y (rad/s), i (A or None), r (rad/s or None), and
        the end (earlier than ``k1`` when the loop tripped)."""
        values, underrun = plan.values(k0, k1)
        cal = plan.cal
        if loop is None:
            if plan.integer:
                duty = np.where(underrun, plan.underrun_value, values)
                duty = np.clip(duty, -plan.limit_duty, plan.limit_duty)
                u = cal.volts(duty)
            else:
                u = np.where(underrun, plan.underrun_value, values)
                u = np.clip(u, -plan.request.voltage_limit, plan.request.voltage_limit)
                u = rig.applied_voltage(u)
            sample = rig.sample(u)
            if sample.dcount is not None:
                y = cal.speed(self.encoder_sign * sample.dcount)
            else:
                y = sample.y
            return u, y, self._current(sample.i, u), None, k1
        speed_loop, plant = loop
        held = int(np.clip(plan.underrun_value, -plan.limit_duty, plan.limit_duty))
        m = k1 - k0
        duty, dcount, current, setpoint = (np.zeros(m, np.int64), np.zeros(m, np.int64),
                                           np.zeros(m), np.zeros(m, np.int64))
        for j, (rk, miss) in enumerate(zip(values.tolist(), underrun.tolist(), strict=True)):
            rk = 0 if miss else rk
            duty[j], dcount[j], current[j] = plant.step(speed_loop, rk, held if miss else None)
            setpoint[j] = rk
            if speed_loop.tripped:
                m = j + 1
                break
        u = cal.volts(duty[:m])
        return (u, cal.speed(dcount[:m]), self._current(current[:m], u),
                cal.setpoint_speed(setpoint[:m]), k0 + m)

    def _current(self, i: np.ndarray, u: np.ndarray) -> np.ndarray | None:
        """The current the host sees: through the sensor and its ADC, or exact."""
        sensor = self.current_sensor
        if sensor is None:
            return np.asarray(i, dtype=float).copy()
        return Calibration(1.0, current_sensor=sensor).amps(sensor.adc(i, self._sensor_rng), u)

    def _zero_output(self) -> None:
        self.output_zeroed = True

    def _close(self) -> None:
        self.rig = None


class _Plan:
    """What the sim applies at each sample of one request: the device's integers on a PWM
    rig (duty counts, or setpoints in closed loop), volts otherwise; streamed values from
    the source after the device's lead."""

    def __init__(self, request: ExperimentRequest, cal: Calibration, pwm: bool) -> None:
        self.request, self.cal = request, cal
        exc = request.excitation
        closed = request.closed_loop
        self.integer = pwm and (closed or request.streamed or isinstance(exc, DEVICE_EXCITATIONS))
        self.limit_duty = int(cal.duty(min(request.voltage_limit, cal.supply_voltage))) \
            if pwm else 0
        self.underruns = 0
        if closed:
            convert = cal.setpoint
        elif self.integer:
            convert = cal.duty
        else:
            def convert(v: np.ndarray) -> np.ndarray:
                return np.asarray(v, dtype=float)
        self._convert = convert
        self.underrun_value: Any = (int(cal.duty(request.underrun_voltage)) if pwm
                                    else float(request.underrun_voltage))
        self.delay = stream_delay(request.sample_period) if request.streamed else 0
        self._source = (SetpointSource(request.source, convert) if request.streamed
                        else None)

    def values(self, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray]:
        """The values of samples ``k0 … k1 − 1`` and which of them are underruns."""
        request = self.request
        m = k1 - k0
        if self._source is not None:
            out = np.zeros(m, dtype=np.int64 if self.integer else float)
            missing = np.zeros(m, bool)
            first = max(k0, self.delay)
            if first < k1:
                got = self._source.take(k1 - first)
                start = first - k0
                out[start:start + len(got)] = got
                missing[start + len(got):] = True
            self.underruns += int(missing.sum())
            return out, missing
        exc = request.excitation
        if self.integer:
            return (exc.device_values(k0, k1, lambda v: int(self._convert(v)), request.repeat),
                    np.zeros(m, bool))
        if isinstance(exc, Chirp):
            return exc.window(k0, k1, request.sample_period, request.repeat,
                              request.n_samples), np.zeros(m, bool)
        return exc.window(k0, k1, request.sample_period, request.repeat), np.zeros(m, bool)
