"""The device side of the motorid protocol as a pure state machine, independent of the link.

:class:`EmulatedDevice` behaves as ``docs/protocol.md`` says a device does — protocol v2, or
v1 when built with ``protocol_version=1`` (a real v1 device: v1 layouts, v1 framing on its
link, no capabilities) — driven by the same plant as the sim transport
(:class:`motorid.rig.MotorRig`: exact zero-order hold with the shaft angle as a state, and
the rig's friction, load and noise). A link layer (a pseudo-terminal with COBS frames, a CAN
node) feeds it host messages and device time, and sends what it returns:

- :meth:`EmulatedDevice.receive` — a host message arrived at device time ``now``; returns
  the replies, preceded by any sample blocks that fell due before it;
- :meth:`EmulatedDevice.poll` — SAMPLES, DONE and FAULT due by device time ``now``;
- :meth:`EmulatedDevice.next_event_time` — when to poll next (``None`` while idle).

Measurement model: the encoder count is ``floor(θ · encoder_cpr / 2π)``; at each sample
instant the device reads the count, applies the new duty (clamped to ``±min(limit_duty,
pwm_max)``; in closed loop the PI speed loop's output, :class:`motorid.speed_loop.SpeedLoop`)
and records ``(duty, count[k] − count[k−1], [current], [setpoint])``
(:meth:`MotorRig.sample`). The current is the armature current at the instant, read by the
device's :class:`~motorid.rig.CurrentSensor` (its noise and ADC quantisation); its
calibration is what INFO reports. The motor voltage is ``duty · supply / pwm_max`` and is held
until the next instant; the last duty is held for one period, then the output goes to zero
and DONE is sent (as the firmware does). With the current column each block is sent one
period after its last instant, as the firmware's ADC timing makes it.

The samples of a block are computed when the block falls due, or earlier when something
needs them: a STOP, HELLO or watchdog expiry (the rows up to that instant are sent), and in a
STREAM experiment every SETPOINTS (a value for a sample whose instant has passed is late).
Streamed values live in a ring of ``setpoint_buffer`` entries tagged with their sample index.

Faults for tests (:class:`DeviceFaults`): a lost block, a stall, a device that vanishes in
the middle of an experiment, an announced protocol version that is not the device's own (a
pure mismatch: the framing and layouts stay the device's), an encoder wired the wrong way
round. Byte-level faults (corrupt bytes, garbage between frames) belong to the link layer.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from motorid.motor import PAPER_MOTOR, DCMotor
from motorid.protocol.excitation import excitation_values
from motorid.protocol.messages import (
    HOST_TYPES,
    PROTOCOL_VERSION,
    PROTOCOL_VERSIONS,
    Ack,
    Capability,
    Channel,
    Control,
    CurrentSense,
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
    Mode,
    Nack,
    ProtocolError,
    Run,
    Samples,
    Setpoints,
    Stop,
    decode_host_message,
    max_rows,
)
from motorid.rig import CurrentSensor, MotorRig, RigOptions
from motorid.speed_loop import RigLoop, SpeedLoop, SpeedLoopGains

__all__ = ["DeviceFaults", "EmulatedDevice", "run_duty", "DEFAULT_HOST_TIMEOUT_MS",
           "DEFAULT_CURRENT_SENSOR", "DEFAULT_SETPOINT_BUFFER"]

DEFAULT_HOST_TIMEOUT_MS = 500
"""Host-silence watchdog used when RUN asks for 0."""

DEFAULT_CURRENT_SENSOR = CurrentSensor(mv_per_a=185.0, zero_mv=2500.0, ref_mv=5000.0, bits=10)
"""An ACS712-05B Hall sensor on a 10-bit ADC at 5 V (±13.5 A, 26 mA per count), noise-free."""

DEFAULT_SETPOINT_BUFFER = 256
"""Setpoints the emulated device holds ahead in a STREAM experiment."""

_U16 = 0xFFFF
_U32 = 1 << 32
_KINDS = {1: {ExcitationKind.STEP, ExcitationKind.PRBS},
          2: {ExcitationKind.STEP, ExcitationKind.PRBS, ExcitationKind.SQUARE,
              ExcitationKind.RAMP, ExcitationKind.STREAM}}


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
    protocol_version : int, optional
        Version announced in INFO instead of the device's own (whose framing and layouts
        it keeps): a mismatch for the host to refuse.
    swap_encoder : bool
        The encoder's A and B channels are swapped: the device counts the shaft's turning
        the other way (in closed loop its speed then runs away from the setpoint).
    """

    drop_blocks: frozenset[int] = field(default_factory=frozenset)
    stall_at: int | None = None
    disconnect_after: int | None = None
    protocol_version: int | None = None
    swap_encoder: bool = False


def run_duty(run: Run) -> np.ndarray:
    """The duty sequence (``int16``, before clamping) a device applies for a finite ``run``.

    The definitions of ``docs/protocol.md`` from the RUN fields
    (:func:`motorid.protocol.excitation.excitation_values`), independently of the host's
    :mod:`motorid.signals`.
    """
    return excitation_values(run, 0, run.n_samples).astype(np.int16)


def _sat16(x: int) -> int:
    return min(x, _U16)


@dataclass
class _Experiment:
    run: Run
    t_first_us: int
    host_timeout_us: int
    limit: int
    lag_us: int
    """With the current column a row is complete one period after its instant."""
    loop: SpeedLoop | None = None
    next_k: int = 0
    """The next sample to compute (every sample before it has its row)."""
    block_k0: int = 0
    rows: list[list[np.ndarray]] = field(default_factory=lambda: [[], [], [], []])
    """The open block's rows, by column (duty, dcount, current, setpoint), in chunks."""
    ready: list[tuple[int, list[np.ndarray | None], int]] = field(default_factory=list)
    """Blocks whose rows are all computed, not sent yet: ``(k0, columns, underruns)``."""
    seq: int = 0
    n_blocks: int = 0
    underruns: int = 0
    stalled: bool = False
    tripped_at: int | None = None
    ring_values: np.ndarray | None = None
    ring_tags: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Samples of the experiment (0: continuous, capped at 2³² − 1)."""
        return self.run.n_samples or _U32 - 1

    @property
    def last(self) -> int:
        """One past the last sample the experiment will have."""
        return self.n if self.tripped_at is None else self.tripped_at + 1

    def instant_us(self, k: int) -> int:
        return self.t_first_us + k * self.run.sample_period_us

    def samples_by(self, t_us: int) -> int:
        """Samples whose instant is at or before ``t_us``."""
        if t_us < self.t_first_us:
            return 0
        return min((t_us - self.t_first_us) // self.run.sample_period_us + 1, self.last)

    def block_end(self) -> int:
        size = self.run.block_size
        return min((self.block_k0 // size + 1) * size, self.last)

    def next_event_us(self) -> int:
        """When the next block is complete; once all are sent, when DONE goes."""
        if self.ready:
            k0, cols, _ = self.ready[0]
            return self.instant_us(k0 + len(cols[0]) - 1) + self.lag_us
        if self.next_k >= self.last and not self.rows[0]:
            if self.tripped_at is not None:
                return self.instant_us(self.tripped_at) + self.lag_us
            return self.instant_us(self.n)
        return self.instant_us(self.block_end() - 1) + self.lag_us

    def all_sent(self) -> bool:
        return self.next_k >= self.last and not self.rows[0] and not self.ready

    def seal(self) -> None:
        """The open block's rows become a block of their own (complete, or the last)."""
        rows = self.rows
        if rows[0]:
            cols = [np.concatenate(c) if c else None for c in rows]
            self.ready.append((self.block_k0, cols, self.underruns))
        self.rows = [[], [], [], []]
        self.block_k0 = self.next_k


class EmulatedDevice:
    """A motorid device in software: a state machine fed with host messages and time.

    Parameters
    ----------
    motor : DCMotor
        Physics of the emulated motor.
    encoder_cpr : int
        Encoder counts per revolution (after ×4 decoding), at most 65535.
    pwm_max : int
        Full-scale duty, at most 32767.
    supply_mv : int
        H-bridge supply in millivolts.
    min_period_us, max_period_us : int
        Sample-period range announced in INFO.
    max_block : int
        Largest block the device accepts: 1..32 in protocol v1, 1..58 in v2.
    clock_hz : int
        CPU clock announced in INFO.
    firmware_version : tuple of int, optional
        ``(major, minor, patch)`` announced in INFO (default 0.2.0, or 0.1.0 for v1).
    faults : DeviceFaults
        Faults to inject.
    time_scale : float
        Device seconds per host second when the link runs the device faster than real
        time; the host-silence watchdog is stretched by it so host heartbeats still count.
    rig : RigOptions, optional
        Friction, load torque and measurement noise of the emulated rig (as ``[sim]`` gives
        them to ``motorid run --sim``); its encoder, supply and PWM are this device's.
    seed : int
        Seed of the rig's noise and random load (and, with ``seed + 1``, of the sensor's).
    protocol_version : {1, 2}
        The protocol the device speaks (its layouts; its link frames with it).
    current_sensor : CurrentSensor, optional
        The current channel's sensor (integer mV calibration, as INFO carries it);
        ``None``: no current channel.
    setpoint_buffer : int
        Setpoints held ahead in a STREAM experiment (v2).

    Notes
    -----
    Device time ``now`` is in seconds since the device started; timestamps on the wire are
    its microseconds modulo 2³².
    """

    def __init__(self, motor: DCMotor = PAPER_MOTOR, *, encoder_cpr: int = 16384,
                 pwm_max: int = 255, supply_mv: int = 12000, min_period_us: int = 100,
                 max_period_us: int = 1_000_000, max_block: int = 32,
                 clock_hz: int = 16_000_000,
                 firmware_version: tuple[int, int, int] | None = None,
                 faults: DeviceFaults | None = None, time_scale: float = 1.0,
                 rig: RigOptions | None = None, seed: int = 0,
                 protocol_version: int = PROTOCOL_VERSION,
                 current_sensor: CurrentSensor | None = DEFAULT_CURRENT_SENSOR,
                 setpoint_buffer: int = DEFAULT_SETPOINT_BUFFER) -> None:
        if protocol_version not in PROTOCOL_VERSIONS:
            raise ValueError(f"protocol_version must be one of "
                             f"{', '.join(map(str, PROTOCOL_VERSIONS))}, got {protocol_version}")
        if not 0 < encoder_cpr <= 0xFFFF:
            raise ValueError(f"encoder_cpr must be in 1..65535, got {encoder_cpr}")
        if not 0 < pwm_max <= 0x7FFF:
            raise ValueError(f"pwm_max must be in 1..32767, got {pwm_max}")
        top = max_rows(protocol_version, 0)
        if not 1 <= max_block <= top:
            raise ValueError(f"max_block must be in 1..{top} in protocol v{protocol_version}, "
                             f"got {max_block}")
        if not 0 < min_period_us <= max_period_us:
            raise ValueError("need 0 < min_period_us <= max_period_us")
        if not time_scale > 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        if not 1 <= setpoint_buffer <= _U16:
            raise ValueError(f"setpoint_buffer must be in 1..65535, got {setpoint_buffer}")
        if current_sensor is not None:
            _check_sensor(current_sensor)
        self.protocol_version = int(protocol_version)
        self.motor = motor
        self.encoder_cpr = int(encoder_cpr)
        self.pwm_max = int(pwm_max)
        self.supply_mv = int(supply_mv)
        self.min_period_us = int(min_period_us)
        self.max_period_us = int(max_period_us)
        self.max_block = int(max_block)
        self.clock_hz = int(clock_hz)
        self.firmware_version = tuple(firmware_version or
                                      ((0, 2, 0) if protocol_version >= 2 else (0, 1, 0)))
        self.faults = faults or DeviceFaults()
        self.time_scale = float(time_scale)
        v2 = self.protocol_version >= 2
        self.current_sensor = current_sensor if v2 else None
        self.setpoint_buffer = int(setpoint_buffer) if v2 else 0
        self.capabilities = 0 if not v2 else int(
            Capability.STREAM | Capability.CLOSED_LOOP | Capability.CONTINUOUS
            | (Capability.CURRENT if self.current_sensor is not None else 0))
        self.disconnected = False
        """Set when the disconnect fault fires; the link must close and stop serving."""
        self.experiments_completed = 0
        self.latched_fault = FaultCode.NONE
        self.controller: SpeedLoopGains | None = None
        """The speed loop CONTROL set (``None`` since power-on until one is accepted)."""
        self._exp: _Experiment | None = None
        self._last_host_us = 0
        options = dataclasses.replace(rig or RigOptions(), encoder_cpr=self.encoder_cpr,
                                      supply_voltage=self.supply_mv / 1000.0,
                                      pwm_max=self.pwm_max)
        self.rig = MotorRig(motor, 1e-3, options, seed=seed)
        """The plant; its state is the motor's at device time :attr:`_x_us`."""
        self._sensor_rng = np.random.default_rng(seed + 1)
        self._x_us = 0
        self._volts_per_duty = self.supply_mv / 1000.0 / self.pwm_max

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
        announced = self.faults.protocol_version
        version = self.protocol_version if announced is None else announced
        v2: dict[str, int] = {}
        if self.protocol_version >= 2:
            s = self.current_sensor
            v2 = dict(capabilities=self.capabilities, setpoint_buffer=self.setpoint_buffer)
            if s is not None:
                v2.update(current_ref_mv=round(s.ref_mv), current_adc_bits=s.bits,
                          current_mv_per_a=round(s.mv_per_a), current_zero_mv=round(s.zero_mv),
                          current_sense=(CurrentSense.BIDIRECTIONAL if s.bidirectional
                                         else CurrentSense.MAGNITUDE))
        return Info(version, major, minor, patch, self.clock_hz, self.min_period_us,
                    self.max_period_us, self.encoder_cpr, self.pwm_max, self.supply_mv,
                    self.max_block, int(self.latched_fault), **v2)

    def receive_payload(self, payload: bytes, now: float) -> list[Message]:
        """A frame with a valid CRC arrived: decode it and :meth:`receive`, or NACK it."""
        try:
            msg = decode_host_message(payload, self.protocol_version)
        except ProtocolError:
            if self.disconnected:
                return []
            kind = payload[0] if payload else 0
            known = kind in HOST_TYPES[self.protocol_version]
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
        exp = self._exp
        if isinstance(msg, Hello):
            if exp is not None:
                out += self._end(exp, DoneReason.STOPPED, now_us)
            out.append(self.info())
            if self.latched_fault != FaultCode.NONE:
                out.append(Fault(int(self.latched_fault), now_us % _U32))
                self.latched_fault = FaultCode.NONE
        elif isinstance(msg, Run):
            out.append(self._start(msg, now_us))
        elif isinstance(msg, Stop):
            if exp is not None:
                out += self._end(exp, DoneReason.STOPPED, now_us)
            out.append(Ack(MessageType.STOP))
        elif isinstance(msg, Heartbeat):
            out.append(self.heartbeat(now))
        elif isinstance(msg, Setpoints):
            out += self._setpoints(msg, now_us)
        elif isinstance(msg, Control):
            out.append(self._control(msg))
        else:
            out.append(Nack(int(getattr(msg, "TYPE", 0)), ErrorCode.UNKNOWN_TYPE))
        return out

    def heartbeat(self, now: float) -> DeviceHeartbeat:
        """The HEARTBEAT this device sends at device time ``now``."""
        now_us = self._us(now)
        exp = self._exp
        state = (DeviceState.RUNNING if exp is not None
                 else DeviceState.FAULT if self.latched_fault != FaultCode.NONE
                 else DeviceState.IDLE)
        if self.protocol_version < 2:
            return DeviceHeartbeat(now_us % _U32, int(state))
        level = underruns = 0
        if exp is not None:
            if exp.ring_tags is not None:
                self._compute(exp, exp.samples_by(now_us))
                level = int(np.count_nonzero(exp.ring_tags >= exp.next_k))
            underruns = _sat16(exp.underruns)
        return DeviceHeartbeat(now_us % _U32, int(state), stream_level=level,
                               underruns=underruns)

    def stream_position(self, now: float) -> tuple[int, int] | None:
        """``(experiment_id, k_next)`` of the running STREAM experiment at ``now``, else None
        (the CAN mapping places SETPOINTS frames by it)."""
        exp = self._exp
        if exp is None or exp.ring_tags is None:
            return None
        self._compute(exp, exp.samples_by(self._us(now)))
        return exp.run.experiment_id, exp.next_k

    def poll(self, now: float) -> list[Message]:
        """SAMPLES, DONE and FAULT due by device time ``now`` (s), in order."""
        out: list[Message] = []
        exp = self._exp
        if exp is None or self.disconnected:
            return out
        now_us = self._us(now)
        expiry = self._last_host_us + exp.host_timeout_us
        while self._exp is exp and not exp.stalled and not self.disconnected:
            due = exp.next_event_us()
            if due > now_us or due > expiry:
                break
            if exp.all_sent():
                if exp.tripped_at is not None:
                    out.append(Fault(FaultCode.RUNAWAY, exp.instant_us(exp.tripped_at) % _U32))
                    out.append(self._finish(exp, DoneReason.FAULT))
                    self.latched_fault = FaultCode.RUNAWAY
                else:
                    out.append(self._finish(exp, DoneReason.COMPLETE))
                break
            out += self._emit_block(exp)
        if self._exp is exp and expiry <= now_us and not self.disconnected:
            out += self._end(exp, DoneReason.FAULT, expiry, Fault(FaultCode.HOST_TIMEOUT,
                                                                 expiry % _U32))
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

    # -- commands ------------------------------------------------------------------------
    @staticmethod
    def _us(now: float) -> int:
        return math.floor(now * 1e6 + 1e-6)

    def _refuse(self, reason: ErrorCode) -> Nack:
        return Nack(MessageType.RUN, reason)

    def _valid(self, run: Run) -> bool:
        v = self.protocol_version
        channels = run.channels
        if not (self.min_period_us <= run.sample_period_us <= self.max_period_us
                and run.kind in _KINDS[v] and run.mode in (Mode.OPEN_LOOP, Mode.CLOSED_LOOP)
                and not channels & ~int(Channel.CURRENT | Channel.SETPOINT)
                and 1 <= run.block_size <= min(self.max_block, max_rows(v, channels))):
            return False
        if run.n_samples == 0 and not self.capabilities & Capability.CONTINUOUS:
            return False
        if channels & Channel.CURRENT and self.current_sensor is None:
            return False
        if channels & Channel.SETPOINT and run.mode != Mode.CLOSED_LOOP:
            return False
        if run.kind == ExcitationKind.STREAM:
            return run.repeat == 0
        if run.kind == ExcitationKind.PRBS:
            return 2 <= run.order <= 16 and run.seed != 0 and run.clock_period != 0
        if run.kind in (ExcitationKind.SQUARE, ExcitationKind.RAMP):
            return run.clock_period != 0
        return True

    def _start(self, run: Run, now_us: int) -> Ack | Nack:
        if self._exp is not None:
            return self._refuse(ErrorCode.BUSY)
        if not self._valid(run):
            return self._refuse(ErrorCode.BAD_PARAMETER)
        closed = run.mode == Mode.CLOSED_LOOP
        if closed and self.controller is None:
            return self._refuse(ErrorCode.NO_CONTROLLER)
        limit = min(run.limit_duty, self.pwm_max)
        timeout_ms = run.host_timeout_ms or DEFAULT_HOST_TIMEOUT_MS
        t_first = now_us + run.sample_period_us
        # the motor coasts at zero output until sample 0, whose count difference covers the
        # period before it
        self.rig = self.rig.with_period(run.sample_period_us * 1e-6)
        self._idle_until(t_first)
        if closed:
            peak = limit
        elif run.kind == ExcitationKind.STREAM:
            peak = limit
        else:
            probe = excitation_values(run, 0, min(run.n_samples or 4096, 4096))
            peak = int(np.max(np.abs(np.clip(probe, -limit, limit)))) if len(probe) else 0
        self.rig.start_experiment(self.rig.noise_for_peak(peak * self._volts_per_duty))
        lag = run.sample_period_us if run.channels & Channel.CURRENT else 0
        exp = _Experiment(run, t_first, round(timeout_ms * 1000 * self.time_scale), limit, lag)
        if closed:
            exp.loop = SpeedLoop(self.controller, limit)
        if run.kind == ExcitationKind.STREAM:
            exp.ring_values = np.zeros(self.setpoint_buffer, dtype=np.int64)
            exp.ring_tags = np.full(self.setpoint_buffer, -1, dtype=np.int64)
        self._exp = exp
        return Ack(MessageType.RUN)

    def _control(self, msg: Control) -> Ack | Nack:
        if not self.capabilities & Capability.CLOSED_LOOP:
            return Nack(MessageType.CONTROL, ErrorCode.UNKNOWN_TYPE)
        if self._exp is not None:
            return Nack(MessageType.CONTROL, ErrorCode.BUSY)
        try:
            if msg.flags:
                raise ValueError("reserved flags")
            gains = SpeedLoopGains(msg.kp, msg.ki, msg.shift, msg.runaway_samples,
                                   msg.runaway_margin)
        except ValueError:
            return Nack(MessageType.CONTROL, ErrorCode.BAD_PARAMETER)
        self.controller = gains
        return Ack(MessageType.CONTROL)

    def _setpoints(self, msg: Setpoints, now_us: int) -> list[Message]:
        exp = self._exp
        if exp is None or exp.ring_tags is None or msg.experiment_id != exp.run.experiment_id:
            return [Nack(MessageType.SETPOINTS, ErrorCode.BAD_PARAMETER)]
        # every sample whose instant has passed has taken its value (or underrun) first
        self._compute(exp, exp.samples_by(now_us))
        k = msg.k0 + np.arange(len(msg.values), dtype=np.int64)
        size = len(exp.ring_tags)
        keep = (k >= exp.next_k) & (k >= exp.run.delay)
        if exp.run.n_samples:
            keep &= k < exp.run.n_samples
        full = keep & (k >= exp.next_k + size)
        keep &= ~full
        index = k[keep] % size
        exp.ring_values[index] = np.asarray(msg.values, dtype=np.int64)[keep]
        exp.ring_tags[index] = k[keep]
        return [Nack(MessageType.SETPOINTS, ErrorCode.BUFFER_FULL)] if full.any() else []

    # -- the sample loop ---------------------------------------------------------------
    def _idle_until(self, t_us: int) -> None:
        """Let the motor coast with zero output up to device time ``t_us``."""
        if t_us > self._x_us:
            self.rig.rest((t_us - self._x_us) * 1e-6)
            self._x_us = t_us

    def _values(self, exp: _Experiment, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray]:
        """The excitation values of samples ``k0 … k1 − 1`` and which are underruns."""
        run = exp.run
        if exp.ring_tags is None:
            return excitation_values(run, k0, k1), np.zeros(k1 - k0, bool)
        k = np.arange(k0, k1, dtype=np.int64)
        index = k % len(exp.ring_tags)
        have = exp.ring_tags[index] == k
        streamed = k >= run.delay
        values = np.where(have & streamed, exp.ring_values[index], 0)
        return values, streamed & ~have

    def _compute(self, exp: _Experiment, k_end: int) -> None:
        """Compute the rows of samples ``next_k … k_end − 1`` (never past a block's end in
        one piece, so a block's rows are those of its own samples)."""
        while (exp.next_k < min(k_end, exp.last) and not exp.stalled
               and self._exp is exp):
            k0 = exp.next_k
            k1 = min(k_end, exp.block_end())  # the block end is within the last sample
            values, underrun = self._values(exp, k0, k1)
            run = exp.run
            if exp.loop is None:
                duty = np.where(underrun, run.underrun_duty, values)
                duty = np.clip(duty, -exp.limit, exp.limit).astype(np.int64)
                sample = self.rig.sample(duty * self._volts_per_duty)
                dcount, current, setpoint = sample.dcount, sample.i, None
                if self.faults.swap_encoder:
                    dcount = -dcount
            else:
                duty, dcount, current, setpoint = self._closed_loop(exp, k0, values, underrun)
                k1 = k0 + len(duty)
            exp.underruns += int(np.count_nonzero(underrun[:k1 - k0]))
            self._x_us = exp.instant_us(k1)
            rows = exp.rows
            rows[0].append(duty)
            rows[1].append(np.clip(dcount, -32768, 32767))
            if run.channels & Channel.CURRENT:
                rows[2].append(self.current_sensor.adc(current, self._sensor_rng))
            if setpoint is not None:
                rows[3].append(setpoint)
            exp.next_k = k1
            if k1 >= exp.block_end():
                exp.seal()

    def _closed_loop(self, exp: _Experiment, k0: int, values: np.ndarray,
                     underrun: np.ndarray) -> tuple[np.ndarray, ...]:
        loop, held = exp.loop, max(-exp.limit, min(exp.limit, exp.run.underrun_duty))
        plant = RigLoop(self.rig, self._volts_per_duty,
                        -1 if self.faults.swap_encoder else 1)
        n = len(values)
        duty = np.zeros(n, np.int64)
        dcount = np.zeros(n, np.int64)
        current = np.zeros(n)
        setpoint = np.zeros(n, np.int64)
        for j, (r, miss) in enumerate(zip(values.tolist(), underrun.tolist(), strict=True)):
            r = 0 if miss else max(-32768, min(32767, r))
            u, d, i = plant.step(loop, r, held if miss else None)
            duty[j], dcount[j], current[j], setpoint[j] = u, d, i, r
            if loop.tripped:
                exp.tripped_at = k0 + j
                n = j + 1
                break
        return duty[:n], dcount[:n], current[:n], setpoint[:n]

    def _emit_block(self, exp: _Experiment) -> list[Message]:
        """Send the next block (computing its rows first if they are not yet)."""
        run, faults = exp.run, self.faults
        if exp.ready:
            k0, end = exp.ready[0][0], exp.ready[0][0] + len(exp.ready[0][1][0])
        else:
            k0, end = exp.block_k0, exp.block_end()
        if (faults.disconnect_after is not None
                and self.experiments_completed >= faults.disconnect_after
                and end > (run.n_samples or exp.n) // 2):
            self.disconnected = True
            self._exp = None
            return []
        if faults.stall_at is not None and k0 <= faults.stall_at < end:
            exp.stalled = True
            return []
        if not exp.ready:
            self._compute(exp, end)
            exp.seal()
        return self._send_block(exp)

    def _send_block(self, exp: _Experiment) -> list[Message]:
        if not exp.ready:
            return []
        k0, cols, underruns = exp.ready.pop(0)
        seq = exp.seq
        exp.seq += 1
        exp.n_blocks += 1
        if seq in self.faults.drop_blocks:
            return []
        run = exp.run
        extra = {}
        if self.protocol_version >= 2:
            extra = dict(current=None if cols[2] is None else cols[2].astype(np.uint16),
                         setpoint=None if cols[3] is None else cols[3].astype(np.int16),
                         underruns=_sat16(underruns))
        return [Samples(run.experiment_id, seq & _U16, exp.instant_us(k0) % _U32, k0 % _U32,
                        cols[0].astype(np.int16), cols[1].astype(np.int16), **extra)]

    def _end(self, exp: _Experiment, reason: DoneReason, t_us: int,
             fault: Fault | None = None) -> list[Message]:
        """End the experiment at device time ``t_us``: the rows of the instants that have
        passed (a row whose current conversion runs is completed), then FAULT, DONE."""
        out: list[Message] = []
        if not exp.stalled:
            self._compute(exp, exp.samples_by(t_us))
            exp.seal()
            while exp.ready:
                out += self._send_block(exp)
        if fault is not None:
            out.append(fault)
        out.append(self._finish(exp, reason))
        return out

    def _finish(self, exp: _Experiment, reason: DoneReason) -> Done:
        self._exp = None
        if reason == DoneReason.COMPLETE:
            self.experiments_completed += 1
        extra = {}
        if self.protocol_version >= 2:
            extra = dict(underruns=_sat16(exp.underruns))
        # the output is zero from here on
        return Done(exp.run.experiment_id, exp.next_k % _U32, exp.n_blocks % _U32, 0, 0,
                    int(reason), **extra)


def _check_sensor(sensor: CurrentSensor) -> None:
    """INFO carries the calibration in whole millivolts: u16 reference and sensitivity,
    i16 zero."""
    for name, value, low, high in (("ref_mv", sensor.ref_mv, 1, _U16),
                                   ("mv_per_a", sensor.mv_per_a, 1, _U16),
                                   ("zero_mv", sensor.zero_mv, -32768, 32767)):
        if value != round(value) or not low <= value <= high:
            raise ValueError(f"current sensor {name} = {value:g} must be a whole number of mV "
                             f"in {low}..{high} (INFO carries it so)")
