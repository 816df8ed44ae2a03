"""Host side of the motorid device protocol, independent of the link that carries it.

:class:`DeviceProtocolTransport` speaks protocol v2, and v1 to a device that only knows
that (``docs/protocol.md``): the HELLO → INFO handshake that settles the version, CONTROL and
RUN built from an :class:`~motorid.transport.base.ExperimentRequest` and the device's
calibration, the waits for ACK, SAMPLES converted to SI units on the device's own clock
(:class:`~motorid.transport.calibration.Calibration`), DONE counts, a host HEARTBEAT every
100 ms while an experiment runs, the SETPOINTS of a streamed experiment
(:mod:`motorid.transport.stream`), a stall timeout, FAULT, and STOP on every way out of an
experiment — including a consumer that stops iterating over a continuous one, after which
the DONE that the STOP brings is collected.

A link (serial with COBS frames, CAN ids) subclasses it and fills its hooks:

- :meth:`~DeviceProtocolTransport._connect` / :meth:`~DeviceProtocolTransport._disconnect`
  open and release the link;
- :meth:`~DeviceProtocolTransport._send_message` sends one message in a protocol version
  (called from the heartbeat and setpoint threads too, always under a lock);
- :meth:`~DeviceProtocolTransport._recv_message` returns the next decoded device message,
  ``None`` on timeout, and raises :class:`~motorid.transport.base.LinkLost` when the link
  is gone; until :meth:`~DeviceProtocolTransport._set_version` it decodes either version
  (an INFO only in its own version's framing);
- :meth:`~DeviceProtocolTransport._set_version` narrows the link to the negotiated version;
- :meth:`~DeviceProtocolTransport._link_counters` returns link counters (CRC errors...)
  that end up in :attr:`ExperimentStats.link`.

The link's reader calls :meth:`~DeviceProtocolTransport._observe` with what it decodes, so
that a streamed experiment is paced by what arrives rather than by what the consumer has
taken. This layer owns the link's state: a send or receive on a closed link is
:class:`~motorid.transport.base.LinkLost` ("is closed"), and once a hook has reported the
link lost, every later send raises that same error, while a receive first hands over what
the link still holds and then raises it (so every sample that arrived reaches the caller).
Every wait is a :class:`~motorid.transport.deadline.Deadline`.

:meth:`~DeviceProtocolTransport._link_name` and
:meth:`~DeviceProtocolTransport._no_answer_hint` shape the error lines.
"""

from __future__ import annotations

import threading
import warnings
from abc import abstractmethod
from collections.abc import Iterator
from typing import Any

import numpy as np

from motorid.protocol.messages import (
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
    ForeignInfo,
    Heartbeat,
    Hello,
    Info,
    Message,
    MessageType,
    Mode,
    Nack,
    Run,
    Samples,
    Stop,
    max_rows,
)
from motorid.rig import CurrentSensor
from motorid.signals import PRBS, Ramp, Square, Step
from motorid.transport.base import (
    DeviceFault,
    DeviceInfo,
    ExperimentRequest,
    ExperimentStats,
    HandshakeTimeout,
    LinkLost,
    ProtocolMismatch,
    SampleBlock,
    StallTimeout,
    Transport,
    TransportError,
    UnsupportedRequest,
)
from motorid.transport.calibration import Calibration
from motorid.transport.deadline import Deadline
from motorid.transport.stream import SetpointSender, SetpointSource, StreamPacer, stream_delay

__all__ = ["DeviceProtocolTransport", "ForeignInfo", "build_run", "device_info_from",
           "fault_name", "fault_line", "default_block_size", "HEARTBEAT_INTERVAL",
           "RUNAWAY_LINE", "FIRMWARE_UPDATE"]

HEARTBEAT_INTERVAL = 0.1
"""Seconds between host HEARTBEATs while an experiment runs (the protocol asks for 100 ms)."""

HOST_TIMEOUT_MS = 500
"""Host-silence watchdog the host asks the device for, in milliseconds."""

DONE_GRACE = 0.5
"""Seconds to wait for DONE once every sample has arrived (a lost DONE ends it then)."""

STOP_GRACE = 1.0
"""Seconds to wait for the DONE that a STOP brings, when the consumer stopped iterating."""

FAULT_DONE_GRACE = 1.0
"""Seconds to wait for the DONE(FAULT) that follows a FAULT, for its counts."""

RUNAWAY_LINE = ("the measured speed ran away from the setpoint with full drive: the "
                "encoder's A and B (or the motor's leads) are swapped; swap one pair and run "
                "again")
"""How FAULT RUNAWAY is reported."""

FIRMWARE_UPDATE = "update the firmware (make -C firmware flash)"

_CAPABILITY_BITS = {"current": Capability.CURRENT, "stream": Capability.STREAM,
                    "closed_loop": Capability.CLOSED_LOOP, "continuous": Capability.CONTINUOUS}
_U16 = 0xFFFF
_U32 = 1 << 32


def fault_name(code: int) -> str:
    """Name of a FAULT code, or ``code N`` for one this host does not know."""
    try:
        return FaultCode(code).name
    except ValueError:
        return f"code {code}"


def fault_line(code: int) -> str:
    """What a FAULT means for the user (the name, and for RUNAWAY the likely swap)."""
    if code == FaultCode.RUNAWAY:
        return f"RUNAWAY: {RUNAWAY_LINE}"
    return fault_name(code)


def _error_name(code: int) -> str:
    try:
        return ErrorCode(code).name
    except ValueError:
        return f"error {code}"


def _done_reason(code: int) -> str:
    try:
        return DoneReason(code).name.lower()
    except ValueError:
        return f"reason {code}"


def default_block_size(sample_period: float, max_block: int) -> int:
    """Samples per block so that a block spans about 20 ms, within ``1..max_block``."""
    return int(min(max(round(0.02 / sample_period), 1), max_block))


def _levels(request: ExperimentRequest, cal: Calibration, info: DeviceInfo
            ) -> tuple[str, Any]:
    """The unit and converter of the excitation's levels: volts → duty, rad/s → setpoint."""
    if not request.closed_loop:
        return "V", lambda v: int(cal.duty(v))
    top = cal.max_setpoint_speed()

    def setpoint(speed: float) -> int:
        if abs(speed) > top:
            raise UnsupportedRequest(
                f"setpoint {speed:g} rad/s is beyond what a setpoint carries at "
                f"{request.sample_period:g} s with {info.encoder_cpr} counts/rev "
                f"(±{top:.4g} rad/s); lower it or shorten the sample period")
        return int(cal.setpoint(speed))

    return "rad/s", setpoint


def build_run(request: ExperimentRequest, info: DeviceInfo,
              version: int = PROTOCOL_VERSION) -> Run:
    """The RUN message that makes the device run ``request`` exactly.

    Volts become duty counts with :meth:`Calibration.duty` (the same rounding as the
    excitations' ``duty()``), the voltage limit becomes ``limit_duty`` rounded the same way,
    so a signal within the limit is never clamped; closed-loop levels in rad/s become
    setpoints. A streamed experiment starts with :func:`~motorid.transport.stream.stream_delay`
    samples at zero.

    Raises
    ------
    UnsupportedRequest
        The excitation is not one a device generates, the request needs protocol v2 from a
        v1 device, or a field does not fit the protocol.
    """
    supply, pwm_max = info.supply_voltage, info.pwm_max
    if supply is None or pwm_max is None:
        raise UnsupportedRequest(f"{info.name} did not report its supply voltage and PWM range")
    exc = request.excitation
    period_us = round(request.sample_period * 1e6)
    if abs(period_us * 1e-6 - request.sample_period) > 1e-9 or not 0 < period_us < _U32:
        raise UnsupportedRequest(
            f"sample period {request.sample_period!r} s is not a whole number of microseconds "
            "in 1..4294967295; the device clock counts microseconds"
        )
    v1 = version == 1
    if v1:
        needs = dict(request.needs())
        if request.repeat:
            needs["repeat"] = "a repeated excitation"
        if isinstance(exc, (Square, Ramp)):
            needs["kind"] = f"the {exc.kind} excitation"
        if needs:
            raise UnsupportedRequest(
                f"experiment {request.experiment_id} needs {', '.join(needs.values())}, and "
                f"{info.name} speaks protocol v1, which has none of that; {FIRMWARE_UPDATE}"
            )
    n = 0 if request.n_samples is None else request.n_samples
    top = _U16 if v1 else _U32 - 1
    if n > top:
        raise UnsupportedRequest(
            f"n_samples {n} is above the protocol's {top} samples per experiment"
            + ("; split it into several experiments" if v1 else "")
        )
    channels = (Channel.CURRENT if request.current else 0) | (
        Channel.SETPOINT if request.closed_loop else 0)
    largest = min(info.max_block, max_rows(version, channels))
    if request.block_size:
        block = request.block_size
    else:
        # a block that fills a whole frame fits only an empty transmit buffer, so a reply the
        # device sends meanwhile (ACK, HEARTBEAT) makes it wait or be dropped at the highest
        # rates: by default a block takes at most three quarters of a frame's rows
        block = default_block_size(request.sample_period,
                                   min(largest, max(1, 3 * max_rows(version, channels) // 4)))
        if request.streamed and info.setpoint_buffer:
            block = max(1, min(block, info.setpoint_buffer // 4))
    if not 1 <= block <= largest:
        raise UnsupportedRequest(
            f"block_size {block} is outside what {info.name} accepts with these columns "
            f"(1..{largest})"
        )
    cal = Calibration.of(info, period_us * 1e-6)
    limit = int(cal.duty(min(request.voltage_limit, supply)))
    fields: dict[str, Any] = dict(
        experiment_id=request.experiment_id & _U16,
        sample_period_us=period_us,
        n_samples=n,
        block_size=block,
        limit_duty=limit,
        host_timeout_ms=HOST_TIMEOUT_MS,
    )
    if not v1:
        fields.update(mode=Mode.CLOSED_LOOP if request.closed_loop else Mode.OPEN_LOOP,
                      channels=channels, repeat=request.repeat)
        if request.repeat > _U32 - 1:
            raise UnsupportedRequest(f"repeat {request.repeat} is above 4294967295 samples")
    if request.streamed:
        return Run(kind=ExcitationKind.STREAM, delay=stream_delay(request.sample_period),
                   underrun_duty=int(cal.duty(request.underrun_voltage)), **fields)
    delay = getattr(exc, "delay", 0)
    if isinstance(exc, (Step, PRBS, Square, Ramp)) and not 0 <= delay <= _U16:
        raise UnsupportedRequest(f"excitation delay {delay} is outside 0..65535 samples")
    _, level = _levels(request, cal, info)
    if isinstance(exc, Step):
        return Run(kind=ExcitationKind.STEP, delay=delay, high=level(exc.amplitude), **fields)
    if isinstance(exc, PRBS):
        if exc.clock_period > _U16:
            raise UnsupportedRequest(f"PRBS clock_period {exc.clock_period} is above 65535")
        return Run(kind=ExcitationKind.PRBS, delay=delay, order=exc.order, taps=exc.taps,
                   seed=exc.seed, clock_period=exc.clock_period, low=level(exc.low),
                   high=level(exc.high), **fields)
    if isinstance(exc, Square):
        if exc.half_period > _U16:
            raise UnsupportedRequest(f"square half_period {exc.half_period} is above 65535")
        return Run(kind=ExcitationKind.SQUARE, delay=delay, clock_period=exc.half_period,
                   low=level(exc.low), high=level(exc.high), **fields)
    if isinstance(exc, Ramp):
        if exc.length > _U16:
            raise UnsupportedRequest(f"ramp length {exc.length} is above 65535 samples")
        return Run(kind=ExcitationKind.RAMP, delay=delay, clock_period=exc.length,
                   low=level(exc.start), high=level(exc.end), **fields)
    kinds = "step and prbs" if v1 else "step, prbs, square and ramp"
    raise UnsupportedRequest(
        f"{info.name} generates its excitation itself and knows {kinds}; "
        f"{getattr(exc, 'kind', type(exc).__name__)} needs the sim transport"
    )


def device_info_from(info: Info, transport: str, name: str) -> DeviceInfo:
    """Turn an INFO message into the host's :class:`DeviceInfo` (SI units)."""
    caps = frozenset(n for n, bit in _CAPABILITY_BITS.items()
                     if info.protocol_version >= 2 and info.capabilities & bit)
    sensor = None
    if ("current" in caps and info.current_sense != CurrentSense.NONE
            and info.current_mv_per_a > 0 and 1 <= info.current_adc_bits <= 16
            and info.current_ref_mv > 0):
        sensor = CurrentSensor(mv_per_a=float(info.current_mv_per_a),
                               zero_mv=float(info.current_zero_mv),
                               ref_mv=float(info.current_ref_mv), bits=info.current_adc_bits,
                               bidirectional=info.current_sense == CurrentSense.BIDIRECTIONAL)
    else:
        caps -= {"current"}  # a channel without a usable calibration is no channel
    return DeviceInfo(
        transport=transport,
        name=name,
        min_sample_period=info.min_period_us / 1e6,
        max_sample_period=info.max_period_us / 1e6,
        max_block=info.max_block,
        protocol_version=info.protocol_version,
        firmware_version=f"{info.fw_major}.{info.fw_minor}.{info.fw_patch}",
        clock_hz=info.clock_hz,
        encoder_cpr=info.encoder_cpr,
        pwm_max=info.pwm_max,
        supply_voltage=info.supply_mv / 1000.0,
        extra={"supply_mv": info.supply_mv, "last_fault": fault_name(info.last_fault)},
        capabilities=caps,
        setpoint_buffer=info.setpoint_buffer if "stream" in caps else 0,
        current_sensor=sensor,
    )


class DeviceProtocolTransport(Transport):
    """A transport to a device that speaks the motorid protocol over some link.

    Parameters
    ----------
    handshake_timeout : float
        Seconds to wait for INFO after the first HELLO (HELLO is repeated meanwhile, which
        covers a board that resets when its port opens).
    ack_timeout : float
        Seconds to wait for the device to accept or refuse CONTROL and RUN.
    stall_timeout : float
        Seconds without a new sample block before :class:`StallTimeout`; the transport
        waits at least three block durations plus half a second whatever this says.
    """

    hello_interval: float = 0.25
    handshake_versions: tuple[int, ...] = (2, 1)
    """The HELLOs sent in turn during the handshake, each framed in its own version."""

    def __init__(self, handshake_timeout: float = 2.5, ack_timeout: float = 1.0,
                 stall_timeout: float = 1.0) -> None:
        super().__init__()
        self.handshake_timeout = float(handshake_timeout)
        self.ack_timeout = float(ack_timeout)
        self.stall_timeout = float(stall_timeout)
        self.device_info_message: Info | None = None
        self.protocol_version: int | None = None
        """The version negotiated with the device (``None`` before the handshake)."""
        self._send_lock = threading.Lock()
        self._clock_last: int | None = None
        self._connected = False
        self._lost: LinkLost | None = None
        self._pacer: StreamPacer | None = None

    # -- link hooks ----------------------------------------------------------------------
    @abstractmethod
    def _connect(self) -> None:
        """Open the link; raise :class:`DeviceNotFound` with one actionable line."""

    @abstractmethod
    def _disconnect(self) -> None:
        """Release the link (must not raise)."""

    @abstractmethod
    def _send_message(self, msg: Message, version: int) -> None:
        """Send one host message in protocol ``version``; :class:`LinkLost` when gone."""

    @abstractmethod
    def _recv_message(self, timeout: float) -> Message | ForeignInfo | None:
        """Next device message within ``timeout`` s, ``None`` if none; :class:`LinkLost`.

        A payload that fails to decode is counted and skipped, except an INFO of a
        version this host does not speak, returned as :class:`ForeignInfo`.
        """

    def _set_version(self, version: int) -> None:
        """The handshake settled on ``version``: frame and decode only that from now on."""

    def _link_counters(self) -> dict[str, int]:
        """Counters of the link layer (bad frames and the like), cumulative."""
        return {}

    def _link_name(self) -> str:
        """How error lines name the device (a port and baud, a CAN channel and node)."""
        return self.scheme or type(self).__name__

    def _no_answer_hint(self) -> str:
        """What to check when the device does not answer HELLO."""
        return "check that the device is connected, powered and running motorid firmware"

    def _observe(self, msg: Any) -> None:
        """Called by the link's reader with each decoded device message (any thread)."""
        pacer = self._pacer
        if pacer is not None:
            pacer.observe(msg)

    # -- helpers -------------------------------------------------------------------------
    def _closed_error(self) -> LinkLost:
        return LinkLost(f"{self._link_name()} is closed")

    def _send(self, msg: Message, version: int | None = None) -> None:
        with self._send_lock:
            if self._lost is not None:
                raise self._lost
            if not self._connected:
                raise self._closed_error()
            try:
                self._send_message(msg, version or self.protocol_version or PROTOCOL_VERSION)
            except LinkLost as lost:
                self._lost = lost
                raise

    def _recv(self, timeout: float) -> Message | ForeignInfo | None:
        """Next device message within ``timeout`` s (``None`` if none), or :class:`LinkLost`."""
        if not self._connected:
            raise self._closed_error()
        if self._lost is not None:
            msg = self._recv_message(0.0)  # what arrived before the loss comes first
            if msg is None:
                raise self._lost
            return msg
        try:
            return self._recv_message(timeout)
        except LinkLost as lost:
            self._lost = lost
            raise

    def _send_quietly(self, msg: Message) -> None:
        try:
            self._send(msg)
        except Exception:  # the link may be gone; nothing else to do
            pass

    def _unwrap_us(self, t_us: int) -> int:
        """Unwrap a 32-bit device timestamp into microseconds since the device's epoch."""
        last = self._clock_last
        if last is None:
            self._clock_last = t_us
            return t_us
        delta = (t_us - last) % _U32
        if delta >= _U32 // 2:
            delta -= _U32  # a timestamp slightly older than the newest one seen
        value = last + delta
        if delta > 0:
            self._clock_last = value
        return value

    # -- Transport hooks -----------------------------------------------------------------
    def _open(self) -> DeviceInfo:
        self._lost = None
        self.protocol_version = None
        self._connect()
        self._connected = True
        try:
            return self._handshake()
        except BaseException:
            self._release()
            raise

    def _release(self) -> None:
        with self._send_lock:  # a heartbeat in flight finishes first; none starts after
            self._connected = False
        self._disconnect()

    def _handshake(self) -> DeviceInfo:
        name = self._link_name()
        deadline = Deadline(self.handshake_timeout)
        next_hello = Deadline(0.0)
        info: Info | ForeignInfo | None = None
        turn = 0
        while info is None:
            if deadline.expired():
                raise HandshakeTimeout(
                    f"no answer from {name} within {self.handshake_timeout:g} s; "
                    f"{self._no_answer_hint()}"
                )
            if next_hello.expired():
                version = self.handshake_versions[turn % len(self.handshake_versions)]
                self._send(Hello(version), version)
                turn += 1
                next_hello.restart(self.hello_interval)
            msg = self._recv(next_hello.sooner(deadline).time_left())
            if isinstance(msg, (Info, ForeignInfo)):
                info = msg
        version = info.protocol_version
        if isinstance(info, ForeignInfo) or version not in PROTOCOL_VERSIONS:
            raise ProtocolMismatch(
                f"{name} speaks protocol version {version}, this motorid speaks versions "
                f"{' and '.join(map(str, PROTOCOL_VERSIONS))}; {FIRMWARE_UPDATE} or "
                "update motorid so that they match"
            )
        self.protocol_version = version
        self._set_version(version)
        self.device_info_message = info
        if info.last_fault != FaultCode.NONE:
            self._collect_latched_fault(info.last_fault)
        return device_info_from(info, self.scheme, name)

    def _collect_latched_fault(self, code: int) -> None:
        deadline = Deadline(0.5)
        while not deadline.expired():
            msg = self._recv(deadline.time_left())
            if isinstance(msg, Fault):
                break
        warnings.warn(
            f"{self._link_name()} reports a fault latched since its last session: "
            f"{fault_line(code)} (the output was zeroed then); it is cleared now",
            RuntimeWarning, stacklevel=4,
        )

    def _capability_hint(self, missing: list[str]) -> str:
        if self.protocol_version == 1:
            return f"it speaks protocol v1: {FIRMWARE_UPDATE}"
        return ("its INFO does not list that capability; a firmware built with it, or "
                "another device, can")

    def check_request(self, request: ExperimentRequest) -> None:
        """Also refuse, before anything is sent, what RUN cannot carry to this device."""
        super().check_request(request)
        build_run(request, self.info, self.protocol_version or PROTOCOL_VERSION)

    def _zero_output(self) -> None:
        self._send_quietly(Stop())

    def _close(self) -> None:
        self._release()

    def _run(self, request: ExperimentRequest, stats: ExperimentStats) -> Iterator[SampleBlock]:
        info = self.info
        version = self.protocol_version or PROTOCOL_VERSION
        run = build_run(request, info, version)
        period_us = run.sample_period_us
        period = period_us * 1e-6
        cal = Calibration.of(info, period)
        current = bool(run.channels & Channel.CURRENT)
        setpoint = bool(run.channels & Channel.SETPOINT)
        lag = period if current else 0.0  # rows with the current are complete a period later
        stall = max(self.stall_timeout, 3.0 * run.block_size * period + 0.5) + lag
        exp = run.experiment_id
        n = request.n_samples
        if version == 1:
            stats.rx_overflows = stats.quadrature_errors = stats.underruns = None
        counters_at_start = self._link_counters()
        stop_heartbeat = threading.Event()
        heartbeat = threading.Thread(target=self._heartbeat_loop, args=(stop_heartbeat,),
                                     name="motorid-heartbeat", daemon=True)
        sender: SetpointSender | None = None
        next_k = 0
        try:
            if request.closed_loop:
                self._send_control(request)
            if request.streamed:
                self._pacer = StreamPacer(exp, period_us, max(info.setpoint_buffer, 1))
                convert = cal.setpoint if request.closed_loop else cal.duty
                sender = SetpointSender(SetpointSource(request.source, convert), self._send,
                                        self._pacer, run.delay, n)
            self._send(run)
            if sender is not None:
                try:
                    sender.send_first()
                except BaseException as err:  # the user's source failed
                    sender.error = err
            self._await_ack(run)
            heartbeat.start()
            if sender is not None:
                sender.start()
            # the first block completes one period after RUN plus one block duration
            stalled = Deadline(stall + period)
            done_grace = Deadline(None)
            while True:
                if sender is not None and sender.error is not None:
                    raise TransportError(
                        f"experiment {request.experiment_id}: the setpoint source failed "
                        f"before sample {sender.k_sent} ({sender.error!r}); fix the source"
                    )
                if done_grace.expired():
                    # every sample is in, and DONE did not follow: it was lost
                    stats.link["done_lost"] = 1
                    return
                if stalled.expired():
                    of = "" if n is None else f" of {n}"
                    raise StallTimeout(
                        f"experiment {request.experiment_id}: no samples from {self._link_name()}"
                        f" for {stall:.3g} s while waiting for sample {next_k}{of}; the "
                        "device stalled (stop it and run again)"
                    )
                msg = self._recv(stalled.sooner(done_grace).time_left(0.1))
                if msg is None:
                    continue
                if isinstance(msg, Samples):
                    if msg.experiment_id != exp:
                        continue
                    count = len(msg.u)
                    t0 = self._unwrap_us(msg.t0_us)
                    t = (t0 + np.arange(count, dtype=np.int64) * period_us) / 1e6
                    i = (cal.amps(msg.current, msg.u)
                         if current and msg.current is not None else None)
                    r = (cal.setpoint_speed(msg.setpoint)
                         if setpoint and msg.setpoint is not None else None)
                    next_k = max(next_k, msg.k0 + count)
                    yield SampleBlock(request.experiment_id, msg.seq, msg.k0, t,
                                      cal.volts(msg.u), cal.speed(msg.dcount), i, r,
                                      msg.underruns)
                    # time the consumer spends on a block is not the device's silence
                    stalled.restart(stall)
                    if n is not None and next_k >= n:
                        done_grace.restart(DONE_GRACE + lag)
                elif isinstance(msg, Done):
                    if msg.experiment_id != exp:
                        continue
                    self._take_done(msg, stats, version)
                    return
                elif isinstance(msg, Fault):
                    self._collect_done(exp, stats, version, FAULT_DONE_GRACE)
                    raise DeviceFault(
                        f"{self._link_name()} reported FAULT {fault_line(msg.code)} in "
                        f"experiment {request.experiment_id} before sample {next_k}; it zeroed "
                        "its output"
                    )
                elif isinstance(msg, DeviceHeartbeat) and msg.state != DeviceState.RUNNING:
                    # sent after the experiment ended: its DONE (or FAULT) was lost on the way
                    if msg.state == DeviceState.FAULT:
                        raise DeviceFault(
                            f"{self._link_name()} stopped experiment {request.experiment_id} "
                            f"on a fault before sample {next_k} (its FAULT message was lost); "
                            "it zeroed its output"
                        )
                    stats.link["done_lost"] = 1
                    return
                elif isinstance(msg, Nack) and msg.rejected_type == MessageType.SETPOINTS:
                    key = f"setpoints_{_error_name(msg.error).lower()}"
                    stats.link[key] = stats.link.get(key, 0) + 1
        except GeneratorExit:
            # the consumer stopped iterating (the end of a continuous experiment, or an
            # early exit): stop the device now and collect the DONE that STOP brings
            self._stop_and_collect(exp, stats, version)
            raise
        finally:
            stop_heartbeat.set()
            if sender is not None:
                sender.stop()
                stats.link["setpoints_sent"] = sender.messages
            self._pacer = None
            if heartbeat.is_alive():
                heartbeat.join(timeout=1.0)
            self._send_quietly(Stop())
            now = self._link_counters()
            for key, value in now.items():
                stats.link[key] = value - counters_at_start.get(key, 0)

    def _take_done(self, msg: Done, stats: ExperimentStats, version: int) -> None:
        stats.overruns = msg.overruns
        stats.tx_dropped = msg.tx_dropped
        if version >= 2:
            stats.rx_overflows = msg.rx_overflows
            stats.quadrature_errors = msg.quadrature_errors
            stats.underruns = msg.underruns
        stats.done_reason = _done_reason(msg.reason)
        stats.link["device_samples"] = msg.n_samples
        stats.link["device_blocks"] = msg.n_blocks

    def _stop_and_collect(self, exp: int, stats: ExperimentStats, version: int) -> None:
        try:
            self._send(Stop())
        except TransportError:
            return  # the link is gone: nothing to collect
        self._collect_done(exp, stats, version, STOP_GRACE)

    def _collect_done(self, exp: int, stats: ExperimentStats, version: int,
                      seconds: float) -> None:
        """Wait up to ``seconds`` for the experiment's DONE and record its counts."""
        try:
            deadline = Deadline(seconds)
            while not deadline.expired():
                msg = self._recv(deadline.time_left())
                if isinstance(msg, Done) and msg.experiment_id == exp:
                    self._take_done(msg, stats, version)
                    return
        except TransportError:
            pass  # the link is gone: nothing to collect

    def _await_reply(self, msg_type: int, what: str, refused: Any) -> None:
        deadline = Deadline(self.ack_timeout)
        while not deadline.expired():
            msg = self._recv(deadline.time_left())
            if isinstance(msg, Ack) and msg.acked_type == msg_type:
                return
            if isinstance(msg, Nack) and msg.rejected_type == msg_type:
                raise UnsupportedRequest(refused(msg.error))
            if isinstance(msg, Fault):
                raise DeviceFault(
                    f"{self._link_name()} reported FAULT {fault_line(msg.code)} instead of "
                    f"accepting {what}"
                )
        raise TransportError(
            f"{self._link_name()} did not acknowledge {what} within {self.ack_timeout:g} s"
        )

    def _await_ack(self, run: Run) -> None:
        def refused(error: int) -> str:
            hint = ("it has no speed loop set: send CONTROL first"
                    if error == ErrorCode.NO_CONTROLLER
                    else "check the request against the device's INFO")
            return (f"{self._link_name()} refused experiment {run.experiment_id} "
                    f"({_error_name(error)}): period {run.sample_period_us} µs, "
                    f"{run.n_samples or 'continuous'} samples, block {run.block_size}; {hint}")

        self._await_reply(MessageType.RUN, f"experiment {run.experiment_id}", refused)

    def _send_control(self, request: ExperimentRequest) -> None:
        g = request.controller
        assert g is not None
        self._send(Control(g.kp, g.ki, g.shift, 0, g.runaway_samples, g.runaway_margin))

        def refused(error: int) -> str:
            return (f"{self._link_name()} refused the speed loop of experiment "
                    f"{request.experiment_id} ({_error_name(error)}): kp {g.kp}, ki {g.ki}, "
                    f"shift {g.shift}; check the gains")

        self._await_reply(MessageType.CONTROL, "the speed loop (CONTROL)", refused)

    def _heartbeat_loop(self, stop: threading.Event) -> None:
        while not stop.wait(HEARTBEAT_INTERVAL):
            try:
                self._send(Heartbeat())
            except (TransportError, OSError):
                return
