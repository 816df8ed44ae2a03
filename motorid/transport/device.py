"""Host side of the motorid device protocol, independent of the link that carries it.

:class:`DeviceProtocolTransport` speaks protocol v1 (``docs/protocol.md``) to a device:
the HELLO → INFO handshake with its version check, RUN built from an
:class:`~motorid.transport.base.ExperimentRequest` and the device's calibration, the wait
for ACK, SAMPLES converted to SI units on the device's own clock, DONE counts, a host
HEARTBEAT every 100 ms while an experiment runs, a stall timeout, FAULT, and STOP on every
way out of an experiment.

A link (serial with COBS frames, CAN ids) subclasses it and fills four hooks:

- :meth:`~DeviceProtocolTransport._connect` / :meth:`~DeviceProtocolTransport._disconnect`
  open and release the link;
- :meth:`~DeviceProtocolTransport._send_message` sends one message (called from the
  heartbeat thread too, always under a lock);
- :meth:`~DeviceProtocolTransport._recv_message` returns the next decoded device message,
  ``None`` on timeout, and raises :class:`~motorid.transport.base.LinkLost` when the link
  is gone;
- :meth:`~DeviceProtocolTransport._link_counters` returns link counters (CRC errors...)
  that end up in :attr:`ExperimentStats.link`.

This layer owns the link's state: a send or receive on a closed link is
:class:`~motorid.transport.base.LinkLost` ("is closed"), and once a hook has reported the
link lost, every later send raises that same error, while a receive first hands over what
the link still holds and then raises it (so every sample that arrived reaches the caller).
Every wait is a :class:`~motorid.transport.deadline.Deadline`.

:meth:`~DeviceProtocolTransport._link_name` and
:meth:`~DeviceProtocolTransport._no_answer_hint` shape the error lines.
"""

from __future__ import annotations

import math
import threading
import warnings
from abc import abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from motorid.protocol.messages import (
    PROTOCOL_VERSION,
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
    Run,
    Samples,
    Stop,
)
from motorid.signals import PRBS, Step, volts_to_duty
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
from motorid.transport.deadline import Deadline

__all__ = ["DeviceProtocolTransport", "ForeignInfo", "build_run", "fault_name",
           "HEARTBEAT_INTERVAL"]

HEARTBEAT_INTERVAL = 0.1
"""Seconds between host HEARTBEATs while an experiment runs (the protocol asks for 100 ms)."""

HOST_TIMEOUT_MS = 500
"""Host-silence watchdog the host asks the device for, in milliseconds."""

DONE_GRACE = 0.5
"""Seconds to wait for DONE once every sample has arrived (a lost DONE ends it then)."""

_U16 = 0xFFFF
_U32 = 1 << 32


@dataclass(frozen=True)
class ForeignInfo:
    """An INFO that does not decode as protocol v1 but names its ``protocol_version``.

    Every version keeps that byte first in INFO, so a link that cannot decode an INFO
    hands this to the handshake, which refuses the device naming both versions.
    """

    protocol_version: int

    @classmethod
    def from_payload(cls, payload: bytes) -> ForeignInfo | None:
        """The foreign INFO in ``payload``, or ``None`` if it is not one."""
        if len(payload) >= 2 and payload[0] == MessageType.INFO \
                and payload[1] != PROTOCOL_VERSION:
            return cls(payload[1])
        return None


def fault_name(code: int) -> str:
    """Name of a FAULT code, or ``code N`` for one this host does not know."""
    try:
        return FaultCode(code).name
    except ValueError:
        return f"code {code}"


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


def build_run(request: ExperimentRequest, info: DeviceInfo) -> Run:
    """The RUN message that makes the device generate ``request``'s excitation exactly.

    Volts become duty counts with :func:`motorid.signals.volts_to_duty` (the same rounding
    as :meth:`Step.duty` / :meth:`PRBS.duty`), the voltage limit becomes ``limit_duty``
    rounded the same way, so a signal within the limit is never clamped.

    Raises
    ------
    UnsupportedRequest
        The excitation is neither a step nor a PRBS, or a field does not fit the protocol.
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
    if request.n_samples > _U16:
        raise UnsupportedRequest(
            f"n_samples {request.n_samples} is above the protocol's 65535 samples per "
            "experiment; split it into several experiments"
        )
    block = request.block_size or default_block_size(request.sample_period, info.max_block)
    if not 1 <= block <= info.max_block:
        raise UnsupportedRequest(
            f"block_size {block} is outside what {info.name} accepts (1..{info.max_block})"
        )
    limit = int(volts_to_duty(min(request.voltage_limit, supply), supply, pwm_max))
    common = dict(
        experiment_id=request.experiment_id & _U16,
        sample_period_us=period_us,
        n_samples=request.n_samples,
        block_size=block,
        limit_duty=limit,
        host_timeout_ms=HOST_TIMEOUT_MS,
    )
    if isinstance(exc, (Step, PRBS)) and not 0 <= exc.delay <= _U16:
        raise UnsupportedRequest(f"excitation delay {exc.delay} is outside 0..65535 samples")
    if isinstance(exc, Step):
        level = int(volts_to_duty(exc.amplitude, supply, pwm_max))
        return Run(kind=ExcitationKind.STEP, delay=exc.delay, level=level, **common)
    if isinstance(exc, PRBS):
        if exc.clock_period > _U16:
            raise UnsupportedRequest(f"PRBS clock_period {exc.clock_period} is above 65535")
        return Run(
            kind=ExcitationKind.PRBS, delay=exc.delay, order=exc.order, taps=exc.taps,
            seed=exc.seed, clock_period=exc.clock_period,
            low=int(volts_to_duty(exc.low, supply, pwm_max)),
            high=int(volts_to_duty(exc.high, supply, pwm_max)),
            **common,
        )
    raise UnsupportedRequest(
        f"{info.name} generates its excitation itself and knows step and prbs; "
        f"{getattr(exc, 'kind', type(exc).__name__)} needs the sim transport"
    )


def device_info_from(info: Info, transport: str, name: str) -> DeviceInfo:
    """Turn an INFO message into the host's :class:`DeviceInfo` (SI units)."""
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
    )


class DeviceProtocolTransport(Transport):
    """A transport to a device that speaks the motorid protocol over some link.

    Parameters
    ----------
    handshake_timeout : float
        Seconds to wait for INFO after the first HELLO (HELLO is repeated meanwhile, which
        covers a board that resets when its port opens).
    ack_timeout : float
        Seconds to wait for the device to accept or refuse RUN.
    stall_timeout : float
        Seconds without a new sample block before :class:`StallTimeout`; the transport
        waits at least three block durations plus half a second whatever this says.
    """

    hello_interval: float = 0.25

    def __init__(self, handshake_timeout: float = 2.5, ack_timeout: float = 1.0,
                 stall_timeout: float = 1.0) -> None:
        super().__init__()
        self.handshake_timeout = float(handshake_timeout)
        self.ack_timeout = float(ack_timeout)
        self.stall_timeout = float(stall_timeout)
        self.device_info_message: Info | None = None
        self._send_lock = threading.Lock()
        self._clock_last: int | None = None
        self._connected = False
        self._lost: LinkLost | None = None

    # -- link hooks ----------------------------------------------------------------------
    @abstractmethod
    def _connect(self) -> None:
        """Open the link; raise :class:`DeviceNotFound` with one actionable line."""

    @abstractmethod
    def _disconnect(self) -> None:
        """Release the link (must not raise)."""

    @abstractmethod
    def _send_message(self, msg: Message) -> None:
        """Send one host message; raise :class:`LinkLost` when the link is gone."""

    @abstractmethod
    def _recv_message(self, timeout: float) -> Message | ForeignInfo | None:
        """Next device message within ``timeout`` s, ``None`` if none; :class:`LinkLost`.

        A payload that fails to decode is counted and skipped, except an INFO of another
        protocol version, returned as :class:`ForeignInfo`.
        """

    def _link_counters(self) -> dict[str, int]:
        """Counters of the link layer (bad frames and the like), cumulative."""
        return {}

    def _link_name(self) -> str:
        """How error lines name the device (a port and baud, a CAN channel and node)."""
        return self.scheme or type(self).__name__

    def _no_answer_hint(self) -> str:
        """What to check when the device does not answer HELLO."""
        return "check that the device is connected, powered and running motorid firmware"

    # -- helpers -------------------------------------------------------------------------
    def _closed_error(self) -> LinkLost:
        return LinkLost(f"{self._link_name()} is closed")

    def _send(self, msg: Message) -> None:
        with self._send_lock:
            if self._lost is not None:
                raise self._lost
            if not self._connected:
                raise self._closed_error()
            try:
                self._send_message(msg)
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
        while info is None:
            if deadline.expired():
                raise HandshakeTimeout(
                    f"no answer from {name} within {self.handshake_timeout:g} s; "
                    f"{self._no_answer_hint()}"
                )
            if next_hello.expired():
                self._send(Hello(PROTOCOL_VERSION))
                next_hello.restart(self.hello_interval)
            msg = self._recv(next_hello.sooner(deadline).time_left())
            if isinstance(msg, (Info, ForeignInfo)):
                info = msg
        if info.protocol_version != PROTOCOL_VERSION or isinstance(info, ForeignInfo):
            raise ProtocolMismatch(
                f"{name} speaks protocol version {info.protocol_version}, this motorid speaks "
                f"version {PROTOCOL_VERSION}; update the firmware (make -C firmware flash) "
                "or motorid so that they match"
            )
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
            f"{fault_name(code)} (the output was zeroed then); it is cleared now",
            RuntimeWarning, stacklevel=4,
        )

    def _zero_output(self) -> None:
        self._send_quietly(Stop())

    def _close(self) -> None:
        self._release()

    def _run(self, request: ExperimentRequest, stats: ExperimentStats) -> Iterator[SampleBlock]:
        info = self.info
        run = build_run(request, info)
        period_us = run.sample_period_us
        period = period_us * 1e-6
        volts_per_count = info.supply_voltage / info.pwm_max
        speed_per_count = 2.0 * math.pi / (info.encoder_cpr * period)
        block_time = run.block_size * period
        stall = max(self.stall_timeout, 3.0 * block_time + 0.5)
        exp = run.experiment_id
        counters_at_start = self._link_counters()
        stop_heartbeat = threading.Event()
        heartbeat = threading.Thread(target=self._heartbeat_loop, args=(stop_heartbeat,),
                                     name="motorid-heartbeat", daemon=True)
        next_k = 0
        try:
            self._send(run)
            self._await_ack(run)
            heartbeat.start()
            # the first block completes one period after RUN plus one block duration
            stalled = Deadline(stall + period)
            done_grace = Deadline(None)
            while True:
                if done_grace.expired():
                    # every sample is in, and DONE did not follow: it was lost
                    stats.link["done_lost"] = 1
                    return
                if stalled.expired():
                    raise StallTimeout(
                        f"experiment {request.experiment_id}: no samples from {self._link_name()}"
                        f" for {stall:.3g} s while waiting for sample {next_k} of "
                        f"{request.n_samples}; the device stalled (stop it and run again)"
                    )
                msg = self._recv(stalled.sooner(done_grace).time_left(0.1))
                if msg is None:
                    continue
                if isinstance(msg, Samples):
                    if msg.experiment_id != exp:
                        continue
                    n = len(msg.u)
                    t0 = self._unwrap_us(msg.t0_us)
                    t = (t0 + np.arange(n, dtype=np.int64) * period_us) / 1e6
                    u = msg.u.astype(np.float64) * volts_per_count
                    y = msg.dcount.astype(np.float64) * speed_per_count
                    next_k = max(next_k, msg.k0 + n)
                    yield SampleBlock(request.experiment_id, msg.seq, msg.k0, t, u, y)
                    # time the consumer spends on a block is not the device's silence
                    stalled.restart(stall)
                    if next_k >= request.n_samples:
                        done_grace.restart(DONE_GRACE)
                elif isinstance(msg, Done):
                    if msg.experiment_id != exp:
                        continue
                    stats.overruns = msg.overruns
                    stats.tx_dropped = msg.tx_dropped
                    stats.done_reason = _done_reason(msg.reason)
                    stats.link["device_samples"] = msg.n_samples
                    stats.link["device_blocks"] = msg.n_blocks
                    return
                elif isinstance(msg, Fault):
                    raise DeviceFault(
                        f"{self._link_name()} reported FAULT {fault_name(msg.code)} in "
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
        finally:
            stop_heartbeat.set()
            if heartbeat.is_alive():
                heartbeat.join(timeout=1.0)
            self._send_quietly(Stop())
            now = self._link_counters()
            for key, value in now.items():
                stats.link[key] = value - counters_at_start.get(key, 0)

    def _await_ack(self, run: Run) -> None:
        deadline = Deadline(self.ack_timeout)
        while not deadline.expired():
            msg = self._recv(deadline.time_left())
            if isinstance(msg, Ack) and msg.acked == MessageType.RUN:
                return
            if isinstance(msg, Nack) and msg.rejected == MessageType.RUN:
                raise UnsupportedRequest(
                    f"{self._link_name()} refused experiment {run.experiment_id} "
                    f"({_error_name(msg.error)}): period {run.sample_period_us} µs, "
                    f"{run.n_samples} samples, block {run.block_size}; check the request "
                    "against the device's INFO"
                )
            if isinstance(msg, Fault):
                raise DeviceFault(
                    f"{self._link_name()} reported FAULT {fault_name(msg.code)} instead of "
                    f"accepting experiment {run.experiment_id}"
                )
        raise TransportError(
            f"{self._link_name()} did not acknowledge experiment {run.experiment_id} within "
            f"{self.ack_timeout:g} s"
        )

    def _heartbeat_loop(self, stop: threading.Event) -> None:
        while not stop.wait(HEARTBEAT_INTERVAL):
            try:
                self._send(Heartbeat())
            except (TransportError, OSError):
                return
