"""The device side of the motorid protocol as a pure state machine, independent of the link.

:class:`EmulatedDevice` behaves as ``docs/protocol.md`` says a device does, driven by the
same plant as the sim transport (:class:`motorid.rig.MotorRig`: exact zero-order hold with
the shaft angle as a state, and the rig's friction, load and noise). A link layer (a
pseudo-terminal with COBS frames, a CAN node) feeds it host messages and device time, and
sends what it returns:

- :meth:`EmulatedDevice.receive` — a host message arrived at device time ``now``; returns
  the replies, preceded by any sample blocks that fell due before it;
- :meth:`EmulatedDevice.poll` — SAMPLES, DONE and FAULT due by device time ``now``;
- :meth:`EmulatedDevice.next_event_time` — when to poll next (``None`` while idle).

Measurement model: the encoder count is ``floor(θ · encoder_cpr / 2π)``; at each sample
instant the device reads the count, applies the new duty (clamped to ``±limit_duty``) and
records ``(duty, count[k] − count[k−1])`` (:meth:`MotorRig.measure_counts`). The motor
voltage is ``duty · supply / pwm_max`` and is held until the next instant; the last duty is
held for one period, then the output goes to zero and DONE is sent (as the firmware does).

Faults for tests (:class:`DeviceFaults`): a lost block, a stall, a device that vanishes in
the middle of an experiment, a wrong protocol version. Byte-level faults (corrupt bytes,
garbage between frames) belong to the link layer.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from motorid.motor import PAPER_MOTOR, DCMotor
from motorid.protocol.messages import LEGACY_VERSION as PROTOCOL_VERSION
from motorid.protocol.messages import (
    Ack,
    DeviceHeartbeat,
    DeviceState,
    Done,
    DoneReason,
    ErrorCode,
    ExcitationKind,
    Fault,
    FaultCode,
    Heartbeat,
    Hello,
    Info,
    Message,
    MessageType,
    Nack,
    ProtocolError,
    Run,
    Samples,
    Stop,
    decode_host_message,
)
from motorid.rig import MotorRig, RigOptions

__all__ = ["DeviceFaults", "EmulatedDevice", "run_duty", "DEFAULT_HOST_TIMEOUT_MS"]

DEFAULT_HOST_TIMEOUT_MS = 500
"""Host-silence watchdog used when RUN asks for 0."""

_U32 = 1 << 32


@dataclass(frozen=True)
class DeviceFaults:
    """Faults the emulated device injects, for tests of the host's handling of them.

    Parameters
    ----------
    drop_blocks : frozenset of int
        SAMPLES sequence numbers lost in every experiment (as if lost on the link: the
        device counts them as sent, so only the host's gap count shows them).
    stall_at : int, optional
        Sample index at which streaming stops in every experiment: from the block that
        holds it on, the device sends nothing more but stays running and answers
        HEARTBEAT, until STOP or HELLO.
    disconnect_after : int, optional
        Experiments completed before the device vanishes: halfway through the next one it
        stops answering and sets :attr:`EmulatedDevice.disconnected`; the link then closes.
    protocol_version : int
        Version announced in INFO.
    """

    drop_blocks: frozenset[int] = field(default_factory=frozenset)
    stall_at: int | None = None
    disconnect_after: int | None = None
    protocol_version: int = PROTOCOL_VERSION


def run_duty(run: Run) -> np.ndarray:
    """The duty sequence (``int16``, before clamping) a device applies for ``run``.

    Implements the STEP and PRBS definitions of ``docs/protocol.md`` directly from the RUN
    fields, independently of the host's :mod:`motorid.signals`.
    """
    n, delay = run.n_samples, run.delay
    duty = np.zeros(n, dtype=np.int16)
    if run.kind == ExcitationKind.STEP:
        duty[min(delay, n):] = run.high
        return duty
    if run.kind != ExcitationKind.PRBS:
        raise ValueError(f"unknown excitation kind {run.kind}")
    state, mask = run.seed, run.taps
    for j in range(max(n - delay, 0)):
        duty[delay + j] = run.high if state & 1 else run.low
        if (j + 1) % run.clock_period == 0:
            lsb = state & 1
            state >>= 1
            if lsb:
                state ^= mask
    return duty


@dataclass
class _Experiment:
    run: Run
    duty: np.ndarray
    t_first_us: int
    host_timeout_us: int
    next_k: int = 0
    seq: int = 0
    n_blocks: int = 0
    stalled: bool = False

    def due_us(self, k_last: int) -> int:
        return self.t_first_us + k_last * self.run.sample_period_us

    def next_event_us(self) -> int:
        """When the next block is complete, or (all sent) when the output zeroes and DONE goes."""
        left = self.run.n_samples - self.next_k
        if left <= 0:
            return self.due_us(self.run.n_samples)
        return self.due_us(self.next_k + min(self.run.block_size, left) - 1)


class EmulatedDevice:
    """A motorid device in software: a state machine fed with host messages and time.

    Parameters
    ----------
    motor : DCMotor
        Physics of the emulated motor.
    encoder_cpr : int
        Encoder counts per revolution (after ×4 decoding), at most 65535.
    pwm_max : int
        Full-scale duty.
    supply_mv : int
        H-bridge supply in millivolts.
    min_period_us, max_period_us : int
        Sample-period range announced in INFO.
    max_block : int
        Largest block the device accepts, 1..32.
    clock_hz : int
        CPU clock announced in INFO.
    firmware_version : tuple of int
        ``(major, minor, patch)`` announced in INFO.
    faults : DeviceFaults
        Faults to inject.
    time_scale : float
        Device seconds per host second when the link runs the device faster than real
        time; the host-silence watchdog is stretched by it so host heartbeats still count.
    rig : RigOptions, optional
        Friction, load torque and measurement noise of the emulated rig (as ``[sim]`` gives
        them to ``motorid run --sim``); its encoder, supply and PWM are this device's.
    seed : int
        Seed of the rig's noise and random load.

    Notes
    -----
    Device time ``now`` is in seconds since the device started; timestamps on the wire are
    its microseconds modulo 2³².
    """

    def __init__(self, motor: DCMotor = PAPER_MOTOR, *, encoder_cpr: int = 16384,
                 pwm_max: int = 255, supply_mv: int = 12000, min_period_us: int = 100,
                 max_period_us: int = 1_000_000, max_block: int = 32,
                 clock_hz: int = 16_000_000, firmware_version: tuple[int, int, int] = (0, 1, 0),
                 faults: DeviceFaults | None = None, time_scale: float = 1.0,
                 rig: RigOptions | None = None, seed: int = 0) -> None:
        if not 0 < encoder_cpr <= 0xFFFF:
            raise ValueError(f"encoder_cpr must be in 1..65535, got {encoder_cpr}")
        if not 0 < pwm_max <= 0x7FFF:
            raise ValueError(f"pwm_max must be in 1..32767, got {pwm_max}")
        if not 1 <= max_block <= 32:
            raise ValueError(f"max_block must be in 1..32, got {max_block}")
        if not 0 < min_period_us <= max_period_us:
            raise ValueError("need 0 < min_period_us <= max_period_us")
        if not time_scale > 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        self.motor = motor
        self.encoder_cpr = int(encoder_cpr)
        self.pwm_max = int(pwm_max)
        self.supply_mv = int(supply_mv)
        self.min_period_us = int(min_period_us)
        self.max_period_us = int(max_period_us)
        self.max_block = int(max_block)
        self.clock_hz = int(clock_hz)
        self.firmware_version = tuple(firmware_version)
        self.faults = faults or DeviceFaults()
        self.time_scale = float(time_scale)
        self.disconnected = False
        """Set when the disconnect fault fires; the link must close and stop serving."""
        self.experiments_completed = 0
        self.latched_fault = FaultCode.NONE
        self._exp: _Experiment | None = None
        self._last_host_us = 0
        options = dataclasses.replace(rig or RigOptions(), encoder_cpr=self.encoder_cpr,
                                      supply_voltage=self.supply_mv / 1000.0,
                                      pwm_max=self.pwm_max)
        self.rig = MotorRig(motor, 1e-3, options, seed=seed)
        """The plant; its state is the motor's at device time :attr:`_x_us`."""
        self._x_us = 0

    # -- public ------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        """Whether an experiment is in progress."""
        return self._exp is not None

    @property
    def motor_state(self) -> np.ndarray:
        """Motor state ``[i, ω, θ]`` at the last sample instant or idle update."""
        return self.rig.state

    def info(self) -> Info:
        """The INFO this device answers HELLO with."""
        major, minor, patch = self.firmware_version
        return Info(self.faults.protocol_version, major, minor, patch, self.clock_hz,
                    self.min_period_us, self.max_period_us, self.encoder_cpr, self.pwm_max,
                    self.supply_mv, self.max_block, int(self.latched_fault))

    def receive_payload(self, payload: bytes, now: float) -> list[Message]:
        """A frame with a valid CRC arrived: decode it and :meth:`receive`, or NACK it."""
        try:
            msg = decode_host_message(payload)
        except ProtocolError:
            if self.disconnected:
                return []
            kind = payload[0] if payload else 0
            known = kind in (MessageType.HELLO, MessageType.RUN, MessageType.STOP,
                             MessageType.HEARTBEAT)
            error = ErrorCode.BAD_LENGTH if known else ErrorCode.UNKNOWN_TYPE
            return [*self.poll(now), Nack(kind, error)]
        return self.receive(msg, now)

    def receive_bad_crc(self, now: float) -> list[Message]:
        """A frame failed its CRC: ``NACK(0, BAD_CRC)`` (it does not feed the watchdog)."""
        if self.disconnected:
            return []
        return [*self.poll(now), Nack(0, ErrorCode.BAD_CRC)]

    def receive(self, msg: Message, now: float) -> list[Message]:
        """Handle one host message at device time ``now`` (s); return what to send."""
        if self.disconnected:
            return []
        out = self.poll(now)
        if self.disconnected:
            return out
        now_us = self._us(now)
        self._last_host_us = now_us
        if isinstance(msg, Hello):
            if self._exp is not None:
                out.append(self._finish(DoneReason.STOPPED, now_us))
            out.append(self.info())
            if self.latched_fault != FaultCode.NONE:
                out.append(Fault(int(self.latched_fault), now_us % _U32))
                self.latched_fault = FaultCode.NONE
        elif isinstance(msg, Run):
            out.append(self._start(msg, now_us))
        elif isinstance(msg, Stop):
            if self._exp is not None:
                out.append(self._finish(DoneReason.STOPPED, now_us))
            out.append(Ack(MessageType.STOP))
        elif isinstance(msg, Heartbeat):
            state = (DeviceState.RUNNING if self._exp is not None
                     else DeviceState.FAULT if self.latched_fault != FaultCode.NONE
                     else DeviceState.IDLE)
            out.append(DeviceHeartbeat(now_us % _U32, int(state)))
        else:
            out.append(Nack(int(getattr(msg, "TYPE", 0)), ErrorCode.UNKNOWN_TYPE))
        return out

    def poll(self, now: float) -> list[Message]:
        """SAMPLES, DONE and FAULT due by device time ``now`` (s), in order."""
        out: list[Message] = []
        exp = self._exp
        if exp is None or self.disconnected:
            return out
        now_us = self._us(now)
        expiry = self._last_host_us + exp.host_timeout_us
        while self._exp is not None and not exp.stalled:
            due = exp.next_event_us()
            if due > now_us or due > expiry:
                break
            if exp.next_k >= exp.run.n_samples:
                out.append(self._finish(DoneReason.COMPLETE, due))
                break
            block = self._next_block(exp)
            if self.disconnected:
                return out
            if block is not None:
                out.append(block)
        if self._exp is not None and expiry <= now_us:
            out.append(Fault(FaultCode.HOST_TIMEOUT, expiry % _U32))
            out.append(self._finish(DoneReason.FAULT, expiry))
            self.latched_fault = FaultCode.HOST_TIMEOUT
        return out

    def next_event_time(self) -> float | None:
        """Device time (s) of the next block, DONE or watchdog expiry; ``None`` when idle."""
        exp = self._exp
        if exp is None or self.disconnected:
            return None
        expiry = self._last_host_us + exp.host_timeout_us
        t = expiry if exp.stalled else min(exp.next_event_us(), expiry)
        return t * 1e-6

    # -- internals -----------------------------------------------------------------------
    @staticmethod
    def _us(now: float) -> int:
        return math.floor(now * 1e6 + 1e-6)

    def _refuse(self, reason: ErrorCode) -> Nack:
        return Nack(MessageType.RUN, reason)

    def _start(self, run: Run, now_us: int) -> Ack | Nack:
        if self._exp is not None:
            return self._refuse(ErrorCode.BUSY)
        ok = (self.min_period_us <= run.sample_period_us <= self.max_period_us
              and run.n_samples >= 1 and 1 <= run.block_size <= self.max_block
              and run.kind in (ExcitationKind.STEP, ExcitationKind.PRBS))
        if ok and run.kind == ExcitationKind.PRBS:
            ok = 2 <= run.order <= 16 and run.seed != 0 and run.clock_period != 0
        if not ok:
            return self._refuse(ErrorCode.BAD_PARAMETER)
        limit = min(run.limit_duty, self.pwm_max)
        duty = np.clip(run_duty(run), -limit, limit).astype(np.int16)
        timeout_ms = run.host_timeout_ms or DEFAULT_HOST_TIMEOUT_MS
        t_first = now_us + run.sample_period_us
        # the motor coasts at zero output until sample 0, whose count difference covers the
        # period before it
        self.rig = self.rig.with_period(run.sample_period_us * 1e-6)
        self._idle_until(t_first)
        peak = float(np.max(np.abs(duty))) * self.supply_mv / 1000.0 / self.pwm_max
        self.rig.start_experiment(self.rig.noise_for_peak(peak))
        self._exp = _Experiment(run, duty, t_first,
                                round(timeout_ms * 1000 * self.time_scale))
        return Ack(MessageType.RUN)

    def _idle_until(self, t_us: int) -> None:
        """Let the motor coast with zero output up to device time ``t_us``."""
        if t_us > self._x_us:
            self.rig.rest((t_us - self._x_us) * 1e-6)
            self._x_us = t_us

    def _next_block(self, exp: _Experiment) -> Samples | None:
        run, faults = exp.run, self.faults
        k0 = exp.next_k
        n = min(run.block_size, run.n_samples - k0)
        if (faults.disconnect_after is not None
                and self.experiments_completed >= faults.disconnect_after
                and k0 + n > run.n_samples // 2):
            self.disconnected = True
            self._exp = None
            return None
        if faults.stall_at is not None and k0 <= faults.stall_at < k0 + n:
            exp.stalled = True
            return None
        duty = exp.duty[k0:k0 + n]
        volts = duty * (self.supply_mv / 1000.0 / self.pwm_max)
        dcount = self.rig.measure_counts(volts)
        self._x_us = exp.due_us(k0 + n)
        exp.next_k = k0 + n
        seq = exp.seq
        exp.seq += 1
        exp.n_blocks += 1
        if seq in faults.drop_blocks:
            return None
        return Samples(run.experiment_id, seq & 0xFFFF, exp.due_us(k0) % _U32, k0,
                       duty.copy(), np.clip(dcount, -32768, 32767).astype(np.int16))

    def _finish(self, reason: DoneReason, t_us: int) -> Done:
        exp = self._exp
        assert exp is not None
        self._exp = None
        if reason == DoneReason.COMPLETE:
            self.experiments_completed += 1
        # the output is zero from here on
        return Done(exp.run.experiment_id, exp.next_k, exp.n_blocks, 0, 0, int(reason))
