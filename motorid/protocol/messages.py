"""Wire messages of the motorid device protocol, independent of framing.

Every message is a payload ``[type: u8][body]`` with little-endian fields. The same
payloads travel COBS-framed with a CRC-16 on serial (:mod:`motorid.protocol.frames`) and
mapped onto CAN ids on a CAN bus (:mod:`motorid.protocol.can`). ``docs/protocol.md`` is the
normative description; this module is its executable form.

Raw integers only: PWM duty counts, encoder counts, device microseconds. Conversion to
volts, rad/s and seconds happens once on the host, from the calibration in :class:`Info`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field, fields
from enum import IntEnum
from typing import ClassVar

import numpy as np

__all__ = [
    "PROTOCOL_VERSION",
    "MAX_PAYLOAD",
    "MAX_SAMPLES_PER_BLOCK",
    "MessageType",
    "ErrorCode",
    "FaultCode",
    "ExcitationKind",
    "DoneReason",
    "DeviceState",
    "ProtocolError",
    "Hello",
    "Info",
    "Run",
    "Stop",
    "Heartbeat",
    "DeviceHeartbeat",
    "Ack",
    "Nack",
    "Samples",
    "Done",
    "Fault",
    "Message",
    "decode_message",
    "decode_host_message",
    "decode_device_message",
]

PROTOCOL_VERSION = 1
"""Version of the message set; a device that answers HELLO with another one is refused."""

MAX_PAYLOAD = 250
"""Largest payload (type byte included, CRC excluded) any side may send."""

MAX_SAMPLES_PER_BLOCK = 32
"""Largest number of samples in one SAMPLES message."""


class MessageType(IntEnum):
    """Message type byte. All values are below 32 so they fit CAN's 5-bit command field."""

    HELLO = 0x01
    INFO = 0x02
    RUN = 0x03
    STOP = 0x04
    HEARTBEAT = 0x05
    ACK = 0x06
    NACK = 0x07
    SAMPLES = 0x10
    DONE = 0x11
    FAULT = 0x12


class ErrorCode(IntEnum):
    """Reason carried by NACK."""

    BAD_CRC = 1
    UNKNOWN_TYPE = 2
    BAD_LENGTH = 3
    BAD_PARAMETER = 4
    BUSY = 5
    VERSION_MISMATCH = 6
    NOT_RUNNING = 7


class FaultCode(IntEnum):
    """Reason carried by FAULT (and latched in INFO.last_fault)."""

    NONE = 0
    HOST_TIMEOUT = 1
    LIMIT = 2
    OVERRUN = 3
    BAD_COMMAND = 4
    WATCHDOG_RESET = 5


class ExcitationKind(IntEnum):
    """Excitation the device generates itself (bit-identical to :mod:`motorid.signals`)."""

    STEP = 1
    PRBS = 2


class DoneReason(IntEnum):
    """Why an experiment ended."""

    COMPLETE = 0
    STOPPED = 1
    FAULT = 2


class DeviceState(IntEnum):
    """Device state reported in the device's HEARTBEAT."""

    IDLE = 0
    RUNNING = 1
    FAULT = 2


class ProtocolError(ValueError):
    """A payload that does not decode as the message its type byte names."""


@dataclass(frozen=True)
class _Message:
    TYPE: ClassVar[MessageType]
    FORMAT: ClassVar[str] = "<"

    def pack(self) -> bytes:
        """Encode as a payload: the type byte followed by the little-endian body."""
        return bytes([self.TYPE]) + struct.pack(self.FORMAT, *self._fields())

    def _fields(self) -> tuple:
        return tuple(getattr(self, f.name) for f in fields(self))

    @classmethod
    def unpack_body(cls, body: bytes) -> _Message:
        size = struct.calcsize(cls.FORMAT)
        if len(body) != size:
            raise ProtocolError(
                f"{cls.TYPE.name} body is {len(body)} bytes, expected {size}"
            )
        return cls(*struct.unpack(cls.FORMAT, body))


@dataclass(frozen=True)
class Hello(_Message):
    """Host → device: open a session; the device answers INFO (then FAULT if one is latched)."""

    TYPE: ClassVar[MessageType] = MessageType.HELLO
    FORMAT: ClassVar[str] = "<B"
    protocol_version: int = PROTOCOL_VERSION


@dataclass(frozen=True)
class Info(_Message):
    """Device → host: identity and calibration.

    ``encoder_cpr`` is counts per revolution after ×4 quadrature decoding; ``pwm_max`` is the
    full-scale duty (duty = ±pwm_max means ±supply voltage); ``supply_mv`` the H-bridge supply.
    """

    TYPE: ClassVar[MessageType] = MessageType.INFO
    FORMAT: ClassVar[str] = "<BBBBIIIHHHBB"
    protocol_version: int
    fw_major: int
    fw_minor: int
    fw_patch: int
    clock_hz: int
    min_period_us: int
    max_period_us: int
    encoder_cpr: int
    pwm_max: int
    supply_mv: int
    max_block: int
    last_fault: int


@dataclass(frozen=True)
class Run(_Message):
    """Host → device: run one experiment.

    ``kind`` selects the excitation; the parameters of the other kind are zero.
    STEP: u = 0 for k < delay, ``level`` afterwards.
    PRBS: u = 0 for k < delay; from k = delay, ``high`` while the LFSR's bit 0 is 1 and
    ``low`` while it is 0; the LFSR (right-shift Galois, state ``seed``, mask ``taps``,
    ``order`` bits) steps after every ``clock_period`` PRBS samples.
    The device clamps every duty to ±``limit_duty`` and streams SAMPLES of ``block_size``
    samples (the last may be shorter), then DONE. With no valid host frame for
    ``host_timeout_ms`` it zeroes the output and sends FAULT(HOST_TIMEOUT).
    """

    TYPE: ClassVar[MessageType] = MessageType.RUN
    FORMAT: ClassVar[str] = "<HIHBHHBHhBHHHhh"
    experiment_id: int
    sample_period_us: int
    n_samples: int
    block_size: int
    limit_duty: int
    host_timeout_ms: int
    kind: int
    delay: int
    level: int = 0
    order: int = 0
    taps: int = 0
    seed: int = 0
    clock_period: int = 0
    low: int = 0
    high: int = 0


@dataclass(frozen=True)
class Stop(_Message):
    """Host → device: zero the output now; DONE(STOPPED) if running, then ACK."""

    TYPE: ClassVar[MessageType] = MessageType.STOP
    FORMAT: ClassVar[str] = "<"


@dataclass(frozen=True)
class Heartbeat(_Message):
    """Host → device: feed the host-timeout watchdog; the device answers DeviceHeartbeat."""

    TYPE: ClassVar[MessageType] = MessageType.HEARTBEAT
    FORMAT: ClassVar[str] = "<"


@dataclass(frozen=True)
class DeviceHeartbeat(_Message):
    """Device → host: HEARTBEAT with the device clock and state."""

    TYPE: ClassVar[MessageType] = MessageType.HEARTBEAT
    FORMAT: ClassVar[str] = "<IB"
    time_us: int
    state: int


@dataclass(frozen=True)
class Ack(_Message):
    """Device → host: the command of type ``acked`` was accepted."""

    TYPE: ClassVar[MessageType] = MessageType.ACK
    FORMAT: ClassVar[str] = "<B"
    acked: int


@dataclass(frozen=True)
class Nack(_Message):
    """Device → host: the command of type ``rejected`` was refused with ``error``."""

    TYPE: ClassVar[MessageType] = MessageType.NACK
    FORMAT: ClassVar[str] = "<BB"
    rejected: int
    error: int


_SAMPLES_HEADER = struct.Struct("<HHIHB")
_SAMPLE_DTYPE = np.dtype([("u", "<i2"), ("dcount", "<i2")])


@dataclass(frozen=True)
class Samples(_Message):
    """Device → host: one block of samples.

    ``seq`` counts SAMPLES messages of the experiment from 0; ``k0`` is the index of the
    first sample; ``t0_us`` the device time of sample ``k0``'s instant (sample ``k0 + i``
    is at ``t0_us + i · period``). Per sample: applied duty ``u`` and the encoder count
    change ``dcount`` over the period that ends at the sample instant.
    """

    TYPE: ClassVar[MessageType] = MessageType.SAMPLES
    experiment_id: int
    seq: int
    t0_us: int
    k0: int
    u: np.ndarray = field(repr=False)
    dcount: np.ndarray = field(repr=False)

    def pack(self) -> bytes:
        n = len(self.u)
        if n != len(self.dcount) or not 0 < n <= MAX_SAMPLES_PER_BLOCK:
            raise ProtocolError(f"SAMPLES holds 1..{MAX_SAMPLES_PER_BLOCK} samples, got {n}")
        rec = np.empty(n, dtype=_SAMPLE_DTYPE)
        rec["u"] = self.u
        rec["dcount"] = self.dcount
        head = _SAMPLES_HEADER.pack(self.experiment_id, self.seq, self.t0_us, self.k0, n)
        return bytes([self.TYPE]) + head + rec.tobytes()

    @classmethod
    def unpack_body(cls, body: bytes) -> Samples:
        if len(body) < _SAMPLES_HEADER.size:
            raise ProtocolError(f"SAMPLES body is {len(body)} bytes, shorter than its header")
        exp, seq, t0, k0, n = _SAMPLES_HEADER.unpack_from(body)
        if not 0 < n <= MAX_SAMPLES_PER_BLOCK or len(body) != _SAMPLES_HEADER.size + 4 * n:
            raise ProtocolError(f"SAMPLES body is {len(body)} bytes for n = {n}")
        # read-only int16 views into the body: decoding copies nothing per sample
        pairs = np.frombuffer(body, dtype="<i2", offset=_SAMPLES_HEADER.size)
        msg = cls.__new__(cls)
        msg.__dict__.update(experiment_id=exp, seq=seq, t0_us=t0, k0=k0, u=pairs[0::2],
                            dcount=pairs[1::2])
        return msg

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Samples):
            return NotImplemented
        return (self.experiment_id, self.seq, self.t0_us, self.k0) == (
            other.experiment_id, other.seq, other.t0_us, other.k0
        ) and np.array_equal(self.u, other.u) and np.array_equal(self.dcount, other.dcount)

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Done(_Message):
    """Device → host: the experiment ended; counts let the host check nothing was lost."""

    TYPE: ClassVar[MessageType] = MessageType.DONE
    FORMAT: ClassVar[str] = "<HHHHHB"
    experiment_id: int
    n_samples: int
    n_blocks: int
    overruns: int
    tx_dropped: int
    reason: int


@dataclass(frozen=True)
class Fault(_Message):
    """Device → host: the output was zeroed because of ``code``."""

    TYPE: ClassVar[MessageType] = MessageType.FAULT
    FORMAT: ClassVar[str] = "<BI"
    code: int
    time_us: int


Message = (
    Hello | Info | Run | Stop | Heartbeat | DeviceHeartbeat | Ack | Nack | Samples | Done | Fault
)

_HOST_TO_DEVICE: dict[int, type[_Message]] = {
    MessageType.HELLO: Hello,
    MessageType.RUN: Run,
    MessageType.STOP: Stop,
    MessageType.HEARTBEAT: Heartbeat,
}
_DEVICE_TO_HOST: dict[int, type[_Message]] = {
    MessageType.INFO: Info,
    MessageType.HEARTBEAT: DeviceHeartbeat,
    MessageType.ACK: Ack,
    MessageType.NACK: Nack,
    MessageType.SAMPLES: Samples,
    MessageType.DONE: Done,
    MessageType.FAULT: Fault,
}


def _decode(payload: bytes, table: dict[int, type[_Message]], direction: str) -> Message:
    if not payload:
        raise ProtocolError("empty payload")
    cls = table.get(payload[0])
    if cls is None:
        raise ProtocolError(f"unknown {direction} message type 0x{payload[0]:02x}")
    return cls.unpack_body(bytes(payload[1:]))  # type: ignore[return-value]


def decode_host_message(payload: bytes) -> Message:
    """Decode a payload sent by the host (what a device receives).

    Raises
    ------
    ProtocolError
        Unknown type byte or a body of the wrong length.
    """
    return _decode(payload, _HOST_TO_DEVICE, "host")


def decode_device_message(payload: bytes) -> Message:
    """Decode a payload sent by a device (what the host receives).

    Raises
    ------
    ProtocolError
        Unknown type byte or a body of the wrong length.
    """
    return _decode(payload, _DEVICE_TO_HOST, "device")


decode_message = decode_device_message
