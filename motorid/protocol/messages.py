"""Wire messages of the motorid device protocol, versions 1 and 2, independent of framing.

Every message is a payload ``[type: u8][body]`` with little-endian fields. The same
payloads travel COBS-framed with a CRC-16 on serial (:mod:`motorid.protocol.frames`) and
mapped onto CAN ids on a CAN bus (:mod:`motorid.protocol.can`). ``docs/protocol.md`` is the
normative description; this module is its executable form.

One class per message serves both versions: its fields are version 2's, and the fields that
version 1 lacks are keyword-only with a default that means "absent" (``Info.capabilities``
0, ``Done.rx_overflows`` 0, ``Samples.current`` ``None``...). :meth:`pack` and the
``decode_*`` functions take the protocol ``version``; packing a message for version 1 whose
version-2 fields are set raises :class:`ProtocolError`, so nothing is silently dropped.

The ``version`` arguments default to 1, the wire format every caller written before
version 2 speaks (the firmware harness among them); the host passes the version it
negotiated with the device.

Raw integers only: PWM duty counts, encoder counts, ADC counts, setpoints in 1/16 count per
period, device microseconds. Conversion to SI happens once on the host
(:mod:`motorid.transport.calibration`), from the calibration in :class:`Info`.
"""

from __future__ import annotations

import struct
from dataclasses import KW_ONLY, InitVar, dataclass, field, fields
from enum import IntEnum, IntFlag
from typing import Any, ClassVar

import numpy as np

__all__ = [
    "PROTOCOL_VERSION",
    "PROTOCOL_VERSIONS",
    "LEGACY_VERSION",
    "MAX_PAYLOAD",
    "MAX_SAMPLES_PER_BLOCK",
    "MAX_SETPOINTS",
    "SAMPLES_HEADER_BYTES",
    "MessageType",
    "ErrorCode",
    "FaultCode",
    "ExcitationKind",
    "DoneReason",
    "DeviceState",
    "Capability",
    "Channel",
    "Mode",
    "CurrentSense",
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
    "Setpoints",
    "Control",
    "ForeignInfo",
    "Message",
    "HOST_TYPES",
    "row_bytes",
    "max_rows",
    "decode_message",
    "decode_host_message",
    "decode_device_message",
]

PROTOCOL_VERSION = 2
"""The newest version of the message set, the one this host prefers."""

PROTOCOL_VERSIONS = (1, 2)
"""Every version this host speaks; a device of another one is refused."""

LEGACY_VERSION = 1
"""What ``version`` defaults to in the codecs (callers written before version 2)."""

MAX_PAYLOAD = 250
"""Largest payload (type byte included, CRC excluded) any side may send."""

MAX_SAMPLES_PER_BLOCK = 32
"""Largest number of samples in one version-1 SAMPLES message."""

MAX_SETPOINTS = 100
"""Largest number of values in one SETPOINTS message."""

SAMPLES_HEADER_BYTES = {1: 11, 2: 16}
"""Bytes of the SAMPLES header after the type byte, by version."""


class MessageType(IntEnum):
    """Message type byte. All values are below 32 so they fit CAN's 5-bit command field,
    and none is one of the CAN mapping's extra command ids (0x08–0x0F, 0x13, 0x16–0x1C)."""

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
    SETPOINTS = 0x14
    CONTROL = 0x15


class ErrorCode(IntEnum):
    """Reason carried by NACK."""

    BAD_CRC = 1
    UNKNOWN_TYPE = 2
    BAD_LENGTH = 3
    BAD_PARAMETER = 4
    BUSY = 5
    VERSION_MISMATCH = 6
    NOT_RUNNING = 7
    BUFFER_FULL = 8
    NO_CONTROLLER = 9


class FaultCode(IntEnum):
    """Reason carried by FAULT (and latched in INFO.last_fault)."""

    NONE = 0
    HOST_TIMEOUT = 1
    LIMIT = 2
    OVERRUN = 3
    BAD_COMMAND = 4
    WATCHDOG_RESET = 5
    RUNAWAY = 6


class ExcitationKind(IntEnum):
    """Excitation of a RUN (bit-identical to :mod:`motorid.protocol.excitation` and
    :mod:`motorid.signals`). SQUARE, RAMP and STREAM are version 2."""

    STEP = 1
    PRBS = 2
    SQUARE = 3
    RAMP = 4
    STREAM = 5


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


class Capability(IntFlag):
    """Bits of ``Info.capabilities`` (version 2; a version-1 device has none)."""

    CURRENT = 0x01
    STREAM = 0x02
    CLOSED_LOOP = 0x04
    CONTINUOUS = 0x08


class Channel(IntFlag):
    """Bits of ``Run.channels`` / ``Samples.channels``: the optional columns of a row."""

    CURRENT = 0x01
    SETPOINT = 0x02


class Mode(IntEnum):
    """``Run.mode``: what the excitation drives."""

    OPEN_LOOP = 0
    CLOSED_LOOP = 1


class CurrentSense(IntEnum):
    """``Info.current_sense``: what the current sensor reports."""

    NONE = 0
    BIDIRECTIONAL = 1
    MAGNITUDE = 2


class ProtocolError(ValueError):
    """A payload that does not decode as the message its type byte names, or a message
    that the requested protocol version cannot carry."""


_ALL = 0  # layout key: the same in every version


def _check_version(version: int) -> None:
    if version not in PROTOCOL_VERSIONS:
        raise ProtocolError(f"protocol version {version!r} is not one of "
                            f"{', '.join(map(str, PROTOCOL_VERSIONS))}")


@dataclass(frozen=True)
class _Message:
    """A message with a fixed layout per version: ``WIRE = {version: (format, names)}``;
    version key 0 means every version. Fields absent from a version's names must be at
    their default for :meth:`pack` in that version."""

    TYPE: ClassVar[MessageType]
    WIRE: ClassVar[dict[int, tuple[str, str]]] = {_ALL: ("<", "")}
    SINCE: ClassVar[int] = 1
    _codec: ClassVar[dict[int, tuple[struct.Struct, tuple[str, ...]]]]

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        cls._codec = {v: (struct.Struct(fmt), tuple(names.split()))
                      for v, (fmt, names) in cls.WIRE.items()}

    @classmethod
    def _layout(cls, version: int) -> tuple[struct.Struct, tuple[str, ...]]:
        _check_version(version)
        if version < cls.SINCE:
            raise ProtocolError(f"{cls.TYPE.name} does not exist in protocol v{version}")
        return cls._codec.get(version) or cls._codec[_ALL]

    def _value(self, name: str) -> Any:
        return getattr(self, name)

    def _absent_fields_unset(self, names: tuple[str, ...], version: int) -> None:
        for f in fields(self):
            if f.name in names:
                continue
            value, default = getattr(self, f.name), f.default
            if value != default:
                shown = int(value) if isinstance(value, int) else value
                raise ProtocolError(
                    f"{self.TYPE.name} field {f.name} = {shown!r} does not exist in protocol "
                    f"v{version}; the device needs protocol v{PROTOCOL_VERSION}")

    def pack(self, version: int = LEGACY_VERSION) -> bytes:
        """Encode as a payload: the type byte followed by the little-endian body."""
        st, names = self._layout(version)
        self._absent_fields_unset(names, version)
        try:
            body = st.pack(*(self._value(n) for n in names))
        except struct.error as err:
            raise ProtocolError(f"{self.TYPE.name} does not fit its layout: {err}") from None
        return bytes([self.TYPE]) + body

    @classmethod
    def _from_values(cls, values: dict[str, Any], version: int) -> _Message:
        return cls(**values)

    @classmethod
    def unpack_body(cls, body: bytes, version: int = LEGACY_VERSION) -> _Message:
        """Decode a body (the payload without its type byte)."""
        st, names = cls._layout(version)
        if len(body) != st.size:
            raise ProtocolError(f"{cls.TYPE.name} body is {len(body)} bytes, expected "
                                f"{st.size}")
        return cls._from_values(dict(zip(names, st.unpack(body), strict=True)), version)


@dataclass(frozen=True)
class Hello(_Message):
    """Host → device: open a session; the device answers INFO (then FAULT if one is latched).

    Its layout never changes: ``[0x01][u8 protocol_version]`` in every version.
    """

    TYPE: ClassVar[MessageType] = MessageType.HELLO
    WIRE: ClassVar[dict[int, tuple[str, str]]] = {_ALL: ("<B", "protocol_version")}
    protocol_version: int = PROTOCOL_VERSION


_INFO_V1 = ("protocol_version fw_major fw_minor fw_patch clock_hz min_period_us max_period_us "
            "encoder_cpr pwm_max supply_mv max_block last_fault")
_INFO_V2 = (_INFO_V1 + " capabilities setpoint_buffer current_ref_mv current_adc_bits "
            "current_mv_per_a current_zero_mv current_sense")


@dataclass(frozen=True)
class Info(_Message):
    """Device → host: identity and calibration.

    ``encoder_cpr`` is counts per revolution after ×4 quadrature decoding; ``pwm_max`` is the
    full-scale duty (duty = ±pwm_max means ±supply voltage); ``supply_mv`` the H-bridge supply.
    Version 2 adds ``capabilities`` (:class:`Capability` bits), the setpoint buffer and the
    current sensor's calibration: ``i = ((adc + ½) · current_ref_mv / 2^current_adc_bits −
    current_zero_mv) / current_mv_per_a`` (``docs/protocol.md``, "INFO").
    """

    TYPE: ClassVar[MessageType] = MessageType.INFO
    WIRE: ClassVar[dict[int, tuple[str, str]]] = {
        1: ("<BBBBIIIHHHBB", _INFO_V1),
        2: ("<BBBBIIIHHHBBBHHBHhB", _INFO_V2),
    }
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
    _: KW_ONLY
    capabilities: int = 0
    setpoint_buffer: int = 0
    current_ref_mv: int = 0
    current_adc_bits: int = 0
    current_mv_per_a: int = 0
    current_zero_mv: int = 0
    current_sense: int = 0

    def pack(self, version: int | None = None) -> bytes:
        """Encode; by default in the version the INFO announces (1 or 2)."""
        if version is None:
            version = self.protocol_version if self.protocol_version in PROTOCOL_VERSIONS \
                else PROTOCOL_VERSION
        return super().pack(version)


_RUN_V1 = ("experiment_id sample_period_us n_samples block_size limit_duty host_timeout_ms "
           "kind delay level order taps seed clock_period low high")
_RUN_V2 = ("experiment_id sample_period_us n_samples block_size limit_duty host_timeout_ms "
           "mode channels kind repeat delay low high order taps seed clock_period "
           "underrun_duty")


@dataclass(frozen=True)
class Run(_Message):
    """Host → device: run one experiment (``docs/protocol.md``, "RUN").

    ``kind`` selects the excitation (:class:`ExcitationKind`), whose value sequence
    :func:`motorid.protocol.excitation.excitation_values` defines; the fields of other kinds
    are zero. STEP's level is ``high`` (version 1 carries it in its own ``level`` field;
    ``Run(level=...)`` is accepted for a STEP). ``n_samples`` 0 is a continuous experiment
    (version 2). ``mode``, ``channels``, ``repeat`` and ``underrun_duty`` are version 2.
    """

    TYPE: ClassVar[MessageType] = MessageType.RUN
    WIRE: ClassVar[dict[int, tuple[str, str]]] = {
        1: ("<HIHBHHBHhBHHHhh", _RUN_V1),
        2: ("<HIIBHHBBBIHhhBHHHh", _RUN_V2),
    }
    experiment_id: int
    sample_period_us: int
    n_samples: int
    block_size: int
    limit_duty: int
    host_timeout_ms: int
    kind: int = ExcitationKind.STEP
    delay: int = 0
    low: int = 0
    high: int = 0
    order: int = 0
    taps: int = 0
    seed: int = 0
    clock_period: int = 0
    mode: int = Mode.OPEN_LOOP
    channels: int = 0
    repeat: int = 0
    underrun_duty: int = 0
    level: InitVar[int | None] = None

    def __post_init__(self, level: int | None) -> None:
        if level is not None:
            if self.kind != ExcitationKind.STEP:
                return  # version 1: the level of another kind means nothing
            if self.high and self.high != level:
                raise ProtocolError(f"RUN level = {level} and high = {self.high}: a STEP's "
                                    "level is its high")
            object.__setattr__(self, "high", level)

    def pack(self, version: int = LEGACY_VERSION) -> bytes:
        if version != 1:
            return super().pack(version)
        st, names = self._layout(1)
        self._absent_fields_unset(names + ("low", "high"), 1)
        step = self.kind == ExcitationKind.STEP
        if step and self.low:
            raise ProtocolError("a protocol v1 STEP has no low level")
        if self.n_samples == 0:
            raise ProtocolError("RUN n_samples 0 (continuous) does not exist in protocol v1; "
                                "the device needs protocol v2")
        values = [(self.high if step else 0) if n == "level"
                  else (0 if step else self.high) if n == "high"
                  else getattr(self, n) for n in names]
        try:
            return bytes([self.TYPE]) + st.pack(*values)
        except struct.error as err:
            raise ProtocolError(f"RUN does not fit the v1 layout: {err}") from None

    @classmethod
    def _from_values(cls, values: dict[str, Any], version: int) -> Run:
        if version == 1:
            level = values.pop("level")
            if values["kind"] == ExcitationKind.STEP:
                values["high"] = level
        return cls(**values)


@dataclass(frozen=True)
class Stop(_Message):
    """Host → device: zero the output now; DONE(STOPPED) if running, then ACK."""

    TYPE: ClassVar[MessageType] = MessageType.STOP


@dataclass(frozen=True)
class Heartbeat(_Message):
    """Host → device: feed the host-timeout watchdog; the device answers DeviceHeartbeat."""

    TYPE: ClassVar[MessageType] = MessageType.HEARTBEAT


@dataclass(frozen=True)
class DeviceHeartbeat(_Message):
    """Device → host: HEARTBEAT with the device clock and state; version 2 adds the
    setpoints buffered ahead (``stream_level``) and the experiment's underruns so far."""

    TYPE: ClassVar[MessageType] = MessageType.HEARTBEAT
    WIRE: ClassVar[dict[int, tuple[str, str]]] = {
        1: ("<IB", "time_us state"),
        2: ("<IBHH", "time_us state stream_level underruns"),
    }
    time_us: int
    state: int
    _: KW_ONLY
    stream_level: int = 0
    underruns: int = 0


def _alias_init(cls: type, new: str, old: str) -> None:
    """Accept the pre-rename keyword ``old`` for field ``new`` and read it back as ``old``."""
    generated = cls.__init__

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        if old in kwargs:
            if new in kwargs:
                raise TypeError(f"give {new} or {old}, not both")
            kwargs[new] = kwargs.pop(old)
        generated(self, *args, **kwargs)

    __init__.__doc__ = generated.__doc__
    cls.__init__ = __init__  # type: ignore[misc]
    setattr(cls, old, property(lambda self: getattr(self, new),
                               doc=f"The same as :attr:`{new}` (its name before version 2)."))


@dataclass(frozen=True)
class Ack(_Message):
    """Device → host: the command of type ``acked_type`` was accepted."""

    TYPE: ClassVar[MessageType] = MessageType.ACK
    WIRE: ClassVar[dict[int, tuple[str, str]]] = {_ALL: ("<B", "acked_type")}
    acked_type: int


@dataclass(frozen=True)
class Nack(_Message):
    """Device → host: the command of type ``rejected_type`` was refused with ``error``."""

    TYPE: ClassVar[MessageType] = MessageType.NACK
    WIRE: ClassVar[dict[int, tuple[str, str]]] = {_ALL: ("<BB", "rejected_type error")}
    rejected_type: int
    error: int


_alias_init(Ack, "acked_type", "acked")
_alias_init(Nack, "rejected_type", "rejected")


_HEADER = {1: struct.Struct("<HHIHB"), 2: struct.Struct("<HHIIBBH")}
_ROW_WORDS = (2, 3, 3, 4)  # int16 words per row, by channels
_CURRENT, _SETPOINT = 1, 2  # Channel bits as plain ints (IntFlag arithmetic is slow)


def row_bytes(channels: int) -> int:
    """Bytes of one SAMPLES row with these :class:`Channel` bits (4, 6 or 8)."""
    return 2 * _ROW_WORDS[int(channels) & 3]


def max_rows(version: int, channels: int = 0) -> int:
    """Most rows one SAMPLES message can hold in ``version`` with these channels."""
    if version == 1:
        return MAX_SAMPLES_PER_BLOCK
    return (MAX_PAYLOAD - 1 - SAMPLES_HEADER_BYTES[2]) // row_bytes(channels)


_MAX_ROWS = {(v, c): max_rows(v, c) for v in (1, 2) for c in range(4)}


@dataclass(frozen=True, eq=False)
class Samples(_Message):
    """Device → host: one block of samples.

    ``seq`` counts SAMPLES messages of the experiment from 0; ``k0`` is the index of the
    first sample; ``t0_us`` the device time of sample ``k0``'s instant (sample ``k0 + i``
    is at ``t0_us + i · period``). Per sample: applied duty ``u`` and the encoder count
    change ``dcount`` over the period that ends at the sample instant; in version 2
    optionally the ADC reading of the current (``current``, uint16) and the speed loop's
    setpoint (``setpoint``, 1/16 count per period), and ``underruns``, the experiment's
    streamed samples that ran without their setpoint, up to the end of this block.
    """

    TYPE: ClassVar[MessageType] = MessageType.SAMPLES
    experiment_id: int
    seq: int
    t0_us: int
    k0: int
    u: np.ndarray = field(repr=False)
    dcount: np.ndarray = field(repr=False)
    _: KW_ONLY
    current: np.ndarray | None = field(default=None, repr=False)
    setpoint: np.ndarray | None = field(default=None, repr=False)
    underruns: int = 0

    @property
    def channels(self) -> int:
        """The :class:`Channel` bits of the columns this block carries."""
        return ((Channel.CURRENT if self.current is not None else 0)
                | (Channel.SETPOINT if self.setpoint is not None else 0))

    def __len__(self) -> int:
        return len(self.u)

    def pack(self, version: int = LEGACY_VERSION) -> bytes:
        _check_version(version)
        n = len(self.u)
        channels = int(self.channels)
        if version == 1 and (channels or self.underruns):
            raise ProtocolError("SAMPLES with a current or setpoint column or underruns does "
                                "not exist in protocol v1")
        limit = max_rows(version, channels)
        if not 0 < n <= limit:
            raise ProtocolError(f"SAMPLES holds 1..{limit} samples, got {n}")
        cols = [self.u, self.dcount]
        if self.current is not None:
            cols.append(self.current)
        if self.setpoint is not None:
            cols.append(self.setpoint)
        rows = np.empty((n, len(cols)), dtype="<u2")
        for i, col in enumerate(cols):
            if len(col) != n:
                raise ProtocolError(f"SAMPLES columns differ in length ({len(col)} vs {n})")
            rows[:, i] = np.asarray(col).astype(np.int64) & 0xFFFF
        if version == 1:
            head = _HEADER[1].pack(self.experiment_id, self.seq, self.t0_us, self.k0, n)
        else:
            head = _HEADER[2].pack(self.experiment_id, self.seq, self.t0_us, self.k0, n,
                                   channels, self.underruns)
        return bytes([self.TYPE]) + head + rows.tobytes()

    @classmethod
    def unpack_body(cls, body: bytes, version: int = LEGACY_VERSION) -> Samples:
        header = _HEADER.get(version)
        if header is None:
            _check_version(version)
        size = header.size
        if len(body) < size:
            raise ProtocolError(f"SAMPLES body is {len(body)} bytes, shorter than its header")
        if version == 1:
            exp, seq, t0, k0, n = header.unpack_from(body)
            channels, underruns = 0, 0
        else:
            exp, seq, t0, k0, n, channels, underruns = header.unpack_from(body)
            if channels > 3:
                raise ProtocolError(f"SAMPLES channels 0x{channels:02x} has unknown bits")
        words = _ROW_WORDS[channels]
        if not 0 < n <= _MAX_ROWS[version, channels] or len(body) != size + 2 * words * n:
            raise ProtocolError(f"SAMPLES body is {len(body)} bytes for n = {n}")
        # read-only int16 views into the body: decoding copies nothing per sample
        flat = np.frombuffer(body, dtype="<i2", offset=size)
        current = setpoint = None
        if words == 2:
            u, dcount = flat[0::2], flat[1::2]
        else:
            u, dcount = flat[0::words], flat[1::words]
            if channels & _CURRENT:
                current = flat[2::words].view("<u2")
            if channels & _SETPOINT:
                setpoint = flat[words - 1::words]
        msg = cls.__new__(cls)
        msg.__dict__.update(experiment_id=exp, seq=seq, t0_us=t0, k0=k0, u=u, dcount=dcount,
                            current=current, setpoint=setpoint, underruns=underruns)
        return msg

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Samples):
            return NotImplemented

        def same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
            return (a is None) == (b is None) and (a is None or np.array_equal(a, b))

        return ((self.experiment_id, self.seq, self.t0_us, self.k0, self.underruns)
                == (other.experiment_id, other.seq, other.t0_us, other.k0, other.underruns)
                and same(self.u, other.u) and same(self.dcount, other.dcount)
                and same(self.current, other.current) and same(self.setpoint, other.setpoint))

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Done(_Message):
    """Device → host: the experiment ended; counts let the host check nothing was lost.

    Version 2 adds ``rx_overflows`` (UART receive-buffer overflows from RUN to DONE),
    ``quadrature_errors`` (illegal encoder transitions) and ``underruns`` (streamed samples
    that ran without their setpoint), and widens ``n_samples`` and ``n_blocks`` to 32 bits.
    """

    TYPE: ClassVar[MessageType] = MessageType.DONE
    WIRE: ClassVar[dict[int, tuple[str, str]]] = {
        1: ("<HHHHHB", "experiment_id n_samples n_blocks overruns tx_dropped reason"),
        2: ("<HIIHHHHHB", "experiment_id n_samples n_blocks overruns tx_dropped rx_overflows "
                          "quadrature_errors underruns reason"),
    }
    experiment_id: int
    n_samples: int
    n_blocks: int
    overruns: int
    tx_dropped: int
    reason: int
    _: KW_ONLY
    rx_overflows: int = 0
    quadrature_errors: int = 0
    underruns: int = 0


@dataclass(frozen=True)
class Fault(_Message):
    """Device → host: the output was zeroed because of ``code``."""

    TYPE: ClassVar[MessageType] = MessageType.FAULT
    WIRE: ClassVar[dict[int, tuple[str, str]]] = {_ALL: ("<BI", "code time_us")}
    code: int
    time_us: int


_SETPOINTS_HEADER = struct.Struct("<HIB")


@dataclass(frozen=True, eq=False)
class Setpoints(_Message):
    """Host → device (version 2): ``values`` (int16) for samples ``k0 … k0 + n − 1`` of the
    running STREAM experiment ``experiment_id``: duty counts in open loop, setpoints in
    1/16 count per period in closed loop. No reply on success."""

    TYPE: ClassVar[MessageType] = MessageType.SETPOINTS
    SINCE: ClassVar[int] = 2
    experiment_id: int
    k0: int
    values: np.ndarray = field(repr=False)

    def __len__(self) -> int:
        return len(self.values)

    def pack(self, version: int = PROTOCOL_VERSION) -> bytes:
        self._layout(version)
        n = len(self.values)
        if not 0 < n <= MAX_SETPOINTS:
            raise ProtocolError(f"SETPOINTS holds 1..{MAX_SETPOINTS} values, got {n}")
        values = np.asarray(self.values)
        if values.size and (values.min() < -32768 or values.max() > 32767):
            raise ProtocolError("SETPOINTS values must fit int16")
        head = _SETPOINTS_HEADER.pack(self.experiment_id, self.k0, n)
        return bytes([self.TYPE]) + head + values.astype("<i2").tobytes()

    @classmethod
    def unpack_body(cls, body: bytes, version: int = PROTOCOL_VERSION) -> Setpoints:
        cls._layout(version)
        size = _SETPOINTS_HEADER.size
        if len(body) < size:
            raise ProtocolError(f"SETPOINTS body is {len(body)} bytes, shorter than its "
                                "header")
        exp, k0, n = _SETPOINTS_HEADER.unpack_from(body)
        if not 0 < n <= MAX_SETPOINTS or len(body) != size + 2 * n:
            raise ProtocolError(f"SETPOINTS body is {len(body)} bytes for n = {n}")
        return cls(exp, k0, np.frombuffer(body, dtype="<i2", offset=size))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Setpoints):
            return NotImplemented
        return ((self.experiment_id, self.k0) == (other.experiment_id, other.k0)
                and np.array_equal(self.values, other.values))

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Control(_Message):
    """Host → device (version 2): the PI speed loop's integer gains and runaway detection
    (``docs/protocol.md`` §"The speed loop"); kept until the next CONTROL or power-off.
    The device answers ACK(0x15), or NACK(0x15, BAD_PARAMETER | BUSY)."""

    TYPE: ClassVar[MessageType] = MessageType.CONTROL
    SINCE: ClassVar[int] = 2
    WIRE: ClassVar[dict[int, tuple[str, str]]] = {
        2: ("<hhBBHH", "kp ki shift flags runaway_samples runaway_margin")}
    kp: int
    ki: int
    shift: int
    flags: int = 0
    runaway_samples: int = 0
    runaway_margin: int = 0

    def pack(self, version: int = PROTOCOL_VERSION) -> bytes:
        return super().pack(version)

    @classmethod
    def unpack_body(cls, body: bytes, version: int = PROTOCOL_VERSION) -> Control:
        return super().unpack_body(body, version)  # type: ignore[return-value]


@dataclass(frozen=True)
class ForeignInfo:
    """An INFO this host cannot decode, or of a version it does not speak: only its
    ``protocol_version`` (byte 1 of INFO in every version) is known."""

    protocol_version: int

    @classmethod
    def from_payload(cls, payload: bytes) -> ForeignInfo | None:
        """The foreign INFO in ``payload``, or ``None`` if it is not an INFO at all."""
        if len(payload) >= 2 and payload[0] == MessageType.INFO:
            return cls(payload[1])
        return None


Message = (
    Hello | Info | Run | Stop | Heartbeat | DeviceHeartbeat | Ack | Nack | Samples | Done
    | Fault | Setpoints | Control
)

_HOST_TO_DEVICE: dict[int, type[_Message]] = {
    MessageType.HELLO: Hello,
    MessageType.RUN: Run,
    MessageType.STOP: Stop,
    MessageType.HEARTBEAT: Heartbeat,
    MessageType.SETPOINTS: Setpoints,
    MessageType.CONTROL: Control,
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
HOST_TYPES = {1: frozenset(t for t, c in _HOST_TO_DEVICE.items() if c.SINCE <= 1),
              2: frozenset(_HOST_TO_DEVICE)}
"""Host → device message types of each version."""


def _decode(payload: bytes, table: dict[int, type[_Message]], direction: str,
            version: int) -> Message:
    if not payload:
        raise ProtocolError("empty payload")
    cls = table.get(payload[0])
    if cls is None or cls.SINCE > version:
        raise ProtocolError(f"unknown {direction} message type 0x{payload[0]:02x}"
                            + (f" in protocol v{version}" if cls is not None else ""))
    return cls.unpack_body(bytes(payload[1:]), version)  # type: ignore[return-value]


def decode_host_message(payload: bytes, version: int = LEGACY_VERSION) -> Message:
    """Decode a payload sent by the host (what a device receives) in protocol ``version``.

    Raises
    ------
    ProtocolError
        Unknown type byte or a body of the wrong length.
    """
    _check_version(version)
    return _decode(payload, _HOST_TO_DEVICE, "host", version)


def decode_device_message(payload: bytes, version: int = LEGACY_VERSION) -> Message:
    """Decode a payload sent by a device (what the host receives) in protocol ``version``.

    Raises
    ------
    ProtocolError
        Unknown type byte or a body of the wrong length.
    """
    _check_version(version)
    return _decode(payload, _DEVICE_TO_HOST, "device", version)


decode_message = decode_device_message
