"""The motorid protocol (versions 1 and 2) on classic CAN frames (``docs/protocol-can.md``).

Arbitration id = ``node << 5 | command`` (11-bit standard ids, node 0..63), at most 8 data
bytes, little-endian fields. The command is the message type of ``docs/protocol.md``; the
messages that do not fit one frame are split over extra command ids (INFO, RUN, DONE,
CONTROL, and in version 2 the device HEARTBEAT), and SAMPLES becomes a block header frame
followed by one frame per sample. CAN checks integrity itself (CRC-15, acknowledgement,
retransmission), so there is no COBS and no CRC-16 here. The layouts of some frames differ
between the versions (:data:`LAYOUTS_V1`, :data:`LAYOUTS_V2`); the version is the node's,
known from the INFO that answers HELLO (whose frames are the same in both).

This module is pure: :class:`CanFrame` values in, :class:`CanFrame` values out. The host
transport (:mod:`motorid.transport.can`) and the emulated node
(:mod:`motorid.emulator.can_node`) put them on a python-can bus; :func:`dbc` writes the DBC
database that decodes every frame (``docs/motorid.dbc`` is its output for node 0 in
version 2). ``version`` arguments default to :data:`~motorid.protocol.messages.PROTOCOL_VERSION`.
"""

from __future__ import annotations

import struct
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import IntEnum
from typing import NamedTuple

import numpy as np

from motorid.protocol.messages import (
    PROTOCOL_VERSION,
    PROTOCOL_VERSIONS,
    Ack,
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
    ProtocolError,
    Run,
    Samples,
    Setpoints,
    Stop,
)

__all__ = [
    "MAX_NODE",
    "NODE_MASK",
    "COMMAND_BITS",
    "CanCommand",
    "CanFrame",
    "FrameLayout",
    "LAYOUTS",
    "LAYOUTS_V1",
    "LAYOUTS_V2",
    "layouts",
    "HOST_COMMANDS",
    "DEVICE_COMMANDS",
    "SETPOINTS_PER_FRAME",
    "arbitration_id",
    "split_id",
    "node_filter",
    "pack_frame",
    "unpack_frame",
    "encode_host_message",
    "encode_device_message",
    "SetpointFrame",
    "resolve_setpoints",
    "HostMessageAssembler",
    "DeviceMessageAssembler",
    "IncompleteMessage",
    "can_vectors",
    "dbc",
]

COMMAND_BITS = 5
"""Low bits of the arbitration id that carry the command."""

MAX_NODE = 63
"""Largest node id: 6 bits above the command in an 11-bit id."""

NODE_MASK = 0x7E0
"""Mask of the node bits of an arbitration id (for acceptance filters)."""

SETPOINTS_PER_FRAME = 2
"""Values one SETPOINTS frame carries."""

_U16 = 0xFFFF
_U32 = 1 << 32


class CanCommand(IntEnum):
    """Command field of the arbitration id; protocol message types keep their number."""

    HELLO = 0x01
    INFO = 0x02
    RUN = 0x03
    STOP = 0x04
    HEARTBEAT = 0x05
    ACK = 0x06
    NACK = 0x07
    HOST_HEARTBEAT = 0x08
    RUN_TIMING = 0x09
    RUN_LIMITS = 0x0A
    RUN_PRBS = 0x0B
    INFO_PERIODS = 0x0C
    INFO_CALIBRATION = 0x0D
    DONE_COUNTS = 0x0E
    RUN_REPEAT = 0x0F
    SAMPLES = 0x10
    DONE = 0x11
    FAULT = 0x12
    SAMPLE = 0x13
    SETPOINTS = 0x14
    CONTROL = 0x15
    CONTROL_RUNAWAY = 0x16
    INFO_CAPABILITIES = 0x17
    INFO_CURRENT = 0x18
    HEARTBEAT_STREAM = 0x19
    SAMPLES_UNDERRUNS = 0x1A
    SAMPLE_SETPOINT = 0x1B
    DONE_STATUS = 0x1C


class CanFrame(NamedTuple):
    """One classic CAN data frame: 11-bit ``arbitration_id`` and 0..8 ``data`` bytes."""

    arbitration_id: int
    data: bytes

    @property
    def node(self) -> int:
        """Node id (bits 10..5 of the arbitration id)."""
        return self.arbitration_id >> COMMAND_BITS

    @property
    def command(self) -> int:
        """Command (bits 4..0 of the arbitration id)."""
        return self.arbitration_id & 0x1F


@dataclass(frozen=True)
class FrameLayout:
    """Fields of one frame type: a :mod:`struct` format and the field names in order."""

    command: CanCommand
    sender: str
    format: str
    names: tuple[str, ...]
    comment: str
    struct: struct.Struct = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "struct", struct.Struct(self.format))

    @property
    def size(self) -> int:
        """Data length code of the frame."""
        return self.struct.size


def _layout(command: CanCommand, sender: str, fmt: str, names: str, comment: str
            ) -> FrameLayout:
    return FrameLayout(command, sender, fmt, tuple(names.split()), comment)


C = CanCommand
_COMMON = (
    _layout(C.HELLO, "host", "<B", "protocol_version", "Open a session; the node answers INFO."),
    _layout(C.STOP, "host", "<", "", "Zero the output now."),
    _layout(C.HOST_HEARTBEAT, "host", "<", "",
            "Host HEARTBEAT: feeds the node's host-silence watchdog."),
    _layout(C.RUN_PRBS, "host", "<BHHH", "order taps seed clock_period", "RUN part: the PRBS."),
    _layout(C.INFO_PERIODS, "node", "<II", "min_period_us max_period_us", "INFO part 1."),
    _layout(C.INFO_CALIBRATION, "node", "<HHHBB",
            "encoder_cpr pwm_max supply_mv max_block last_fault", "INFO part 2."),
    _layout(C.INFO, "node", "<BBBBI", "protocol_version fw_major fw_minor fw_patch clock_hz",
            "INFO, last part: completes INFO (its protocol_version names the layouts)."),
    _layout(C.HEARTBEAT, "node", "<IB", "time_us state", "Node heartbeat, every 100 ms."),
    _layout(C.ACK, "node", "<B", "acked_type", "A command was accepted."),
    _layout(C.NACK, "node", "<BB", "rejected_type error", "A command was refused."),
    _layout(C.FAULT, "node", "<BI", "code time_us", "The node zeroed its output."),
)
LAYOUTS_V1: dict[int, FrameLayout] = {lay.command: lay for lay in (
    *_COMMON,
    _layout(C.RUN_TIMING, "host", "<HIH", "experiment_id sample_period_us n_samples",
            "RUN part 1 of 4."),
    _layout(C.RUN_LIMITS, "host", "<BHHBH", "block_size limit_duty host_timeout_ms kind delay",
            "RUN part 2 of 4."),
    _layout(C.RUN, "host", "<Hhhh", "experiment_id level low high",
            "RUN part 4 of 4: completes RUN (experiment_id repeats part 1's)."),
    _layout(C.SAMPLES, "node", "<HHI", "seq k0 t0_us",
            "Header of a SAMPLES block; its samples follow as SAMPLE frames."),
    _layout(C.SAMPLE, "node", "<HhhH", "k u dcount t_us_low",
            "One sample: index, duty, encoder count change, device time low 16 bits."),
    _layout(C.DONE_COUNTS, "node", "<HHH", "experiment_id overruns tx_dropped",
            "DONE part 1 of 2."),
    _layout(C.DONE, "node", "<HHHB", "experiment_id n_samples n_blocks reason",
            "DONE part 2 of 2: completes DONE."),
)}
"""Every frame type of the version-1 mapping, by command."""

LAYOUTS_V2: dict[int, FrameLayout] = {lay.command: lay for lay in (
    *_COMMON,
    _layout(C.RUN_TIMING, "host", "<II", "sample_period_us n_samples", "RUN part: timing."),
    _layout(C.RUN_LIMITS, "host", "<HBHHB",
            "experiment_id block_size limit_duty host_timeout_ms kind", "RUN part: limits."),
    _layout(C.RUN_REPEAT, "host", "<IHh", "repeat delay underrun_duty",
            "RUN part: repeat, delay and the underrun duty."),
    _layout(C.RUN, "host", "<HhhBB", "experiment_id low high mode channels",
            "RUN, last part: completes RUN (experiment_id repeats RUN_LIMITS')."),
    _layout(C.SETPOINTS, "host", "<HBhh", "k_low n v0 v1",
            "Streamed values for samples k and k + 1 (n of them) of the running experiment."),
    _layout(C.CONTROL_RUNAWAY, "host", "<HH", "runaway_samples runaway_margin",
            "CONTROL part: the runaway detection."),
    _layout(C.CONTROL, "host", "<hhBB", "kp ki shift flags",
            "CONTROL, last part: the speed loop's gains; completes CONTROL."),
    _layout(C.INFO_CAPABILITIES, "node", "<BH", "capabilities setpoint_buffer",
            "INFO part 3 (version 2)."),
    _layout(C.INFO_CURRENT, "node", "<HBHhB",
            "current_ref_mv current_adc_bits current_mv_per_a current_zero_mv current_sense",
            "INFO part 4 (version 2): the current sensor's calibration."),
    _layout(C.HEARTBEAT_STREAM, "node", "<HH", "stream_level underruns",
            "Heartbeat part, sent before HEARTBEAT (zeros when it is missed)."),
    _layout(C.SAMPLES, "node", "<II", "k0 t0_us",
            "Header of a SAMPLES block; its samples follow as SAMPLE frames."),
    _layout(C.SAMPLES_UNDERRUNS, "node", "<H", "underruns",
            "After the header when the experiment's underrun count is not 0."),
    _layout(C.SAMPLE, "node", "<HhhH", "k_low u dcount current",
            "One sample: index low 16 bits, duty, encoder count change, ADC current (0 "
            "without the current channel)."),
    _layout(C.SAMPLE_SETPOINT, "node", "<Hh", "k_low setpoint",
            "The setpoint column of the sample just sent (closed loop)."),
    _layout(C.DONE_COUNTS, "node", "<HHHH", "experiment_id overruns tx_dropped rx_overflows",
            "DONE part 1."),
    _layout(C.DONE_STATUS, "node", "<HHHB", "experiment_id quadrature_errors underruns reason",
            "DONE part 2."),
    _layout(C.DONE, "node", "<II", "n_samples n_blocks", "DONE, last part: completes DONE."),
)}
"""Every frame type of the version-2 mapping, by command."""
del C

LAYOUTS = LAYOUTS_V2
"""The layouts of the current version (2)."""

_BY_VERSION = {1: LAYOUTS_V1, 2: LAYOUTS_V2}


def layouts(version: int = PROTOCOL_VERSION) -> dict[int, FrameLayout]:
    """The frame layouts of protocol ``version``."""
    try:
        return _BY_VERSION[version]
    except KeyError:
        raise ProtocolError(f"protocol version {version!r} has no CAN mapping") from None


HOST_COMMANDS = frozenset(c for c, lay in LAYOUTS.items() if lay.sender == "host")
"""Commands the host sends (a node receives), version 2."""

DEVICE_COMMANDS = frozenset(c for c, lay in LAYOUTS.items() if lay.sender == "node")
"""Commands a node sends (the host receives), version 2."""

_PARTS: dict[int, dict[int, tuple[int, ...]]] = {
    1: {
        CanCommand.INFO: (CanCommand.INFO_PERIODS, CanCommand.INFO_CALIBRATION),
        CanCommand.RUN: (CanCommand.RUN_TIMING, CanCommand.RUN_LIMITS, CanCommand.RUN_PRBS),
        CanCommand.DONE: (CanCommand.DONE_COUNTS,),
    },
    2: {
        CanCommand.INFO: (CanCommand.INFO_PERIODS, CanCommand.INFO_CALIBRATION,
                          CanCommand.INFO_CAPABILITIES, CanCommand.INFO_CURRENT),
        CanCommand.RUN: (CanCommand.RUN_TIMING, CanCommand.RUN_LIMITS, CanCommand.RUN_PRBS,
                         CanCommand.RUN_REPEAT),
        CanCommand.DONE: (CanCommand.DONE_COUNTS, CanCommand.DONE_STATUS),
        CanCommand.CONTROL: (CanCommand.CONTROL_RUNAWAY,),
    },
}
"""Multi-frame messages: the frames sent before the one that completes the message."""


class IncompleteMessage(ProtocolError):
    """The completing frame of a multi-frame message arrived without all its parts."""

    def __init__(self, command: int, missing: Iterable[int]) -> None:
        self.command = int(command)
        names = ", ".join(CanCommand(c).name for c in missing)
        super().__init__(f"{CanCommand(command).name} arrived without {names}")


def arbitration_id(node: int, command: int) -> int:
    """``node << 5 | command``.

    Raises
    ------
    ValueError
        ``node`` outside 0..63 or ``command`` outside 0..31.
    """
    if not 0 <= node <= MAX_NODE:
        raise ValueError(f"CAN node id must be in 0..{MAX_NODE}, got {node!r}")
    if not 0 <= command < 32:
        raise ValueError(f"CAN command must be in 0..31, got {command!r}")
    return node << COMMAND_BITS | command


def split_id(can_id: int) -> tuple[int, int]:
    """``(node, command)`` of an 11-bit arbitration id."""
    return can_id >> COMMAND_BITS, can_id & 0x1F


def node_filter(node: int) -> dict[str, int | bool]:
    """A python-can acceptance filter that passes the standard frames of ``node`` only."""
    return {"can_id": arbitration_id(node, 0), "can_mask": NODE_MASK, "extended": False}


def pack_frame(node: int, command: int, *values: int, version: int = PROTOCOL_VERSION
               ) -> CanFrame:
    """Frame of ``command`` for ``node`` with its fields in the layout's order."""
    try:
        data = layouts(version)[command].struct.pack(*values)
    except struct.error as err:
        raise ProtocolError(f"{CanCommand(command).name} does not fit its frame: {err}") \
            from None
    return CanFrame(arbitration_id(node, command), data)


def unpack_frame(frame: CanFrame, version: int = PROTOCOL_VERSION) -> tuple[int, dict[str, int]]:
    """``(command, {field: value})`` of a frame.

    Raises
    ------
    ProtocolError
        Unknown command or a data length that does not match it.
    """
    command = frame.arbitration_id & 0x1F
    layout = layouts(version).get(command)
    if layout is None:
        raise ProtocolError(f"unknown CAN command 0x{command:02x}")
    if len(frame.data) != layout.size:
        raise ProtocolError(f"{layout.command.name} frame has {len(frame.data)} data bytes, "
                            f"expected {layout.size}")
    return command, dict(zip(layout.names, layout.struct.unpack(frame.data), strict=True))


# -- host → node ----------------------------------------------------------------------------
def encode_host_message(msg: Message, node: int, version: int = PROTOCOL_VERSION
                        ) -> list[CanFrame]:
    """Frames that carry a host message to ``node``, in the order they must be sent.

    Raises
    ------
    ProtocolError
        A message (or field) that ``version`` does not have.
    """
    def frame(command: int, *values: int) -> CanFrame:
        return pack_frame(node, command, *values, version=version)

    if isinstance(msg, Hello):
        return [frame(CanCommand.HELLO, msg.protocol_version)]
    if isinstance(msg, Stop):
        return [frame(CanCommand.STOP)]
    if isinstance(msg, Heartbeat):
        return [frame(CanCommand.HOST_HEARTBEAT)]
    if isinstance(msg, Run):
        if version == 1:
            msg.pack(1)  # refuses what version 1 cannot carry, naming the field
            step = msg.kind == ExcitationKind.STEP
            return [
                frame(CanCommand.RUN_TIMING, msg.experiment_id, msg.sample_period_us,
                      msg.n_samples),
                frame(CanCommand.RUN_LIMITS, msg.block_size, msg.limit_duty,
                      msg.host_timeout_ms, msg.kind, msg.delay),
                frame(CanCommand.RUN_PRBS, msg.order, msg.taps, msg.seed, msg.clock_period),
                frame(CanCommand.RUN, msg.experiment_id, msg.high if step else 0, msg.low,
                      0 if step else msg.high),
            ]
        return [
            frame(CanCommand.RUN_TIMING, msg.sample_period_us, msg.n_samples),
            frame(CanCommand.RUN_LIMITS, msg.experiment_id, msg.block_size, msg.limit_duty,
                  msg.host_timeout_ms, msg.kind),
            frame(CanCommand.RUN_PRBS, msg.order, msg.taps, msg.seed, msg.clock_period),
            frame(CanCommand.RUN_REPEAT, msg.repeat, msg.delay, msg.underrun_duty),
            frame(CanCommand.RUN, msg.experiment_id, msg.low, msg.high, msg.mode, msg.channels),
        ]
    if version >= 2 and isinstance(msg, Setpoints):
        values = np.asarray(msg.values, dtype=np.int64)
        out = []
        for i in range(0, len(values), SETPOINTS_PER_FRAME):
            pair = values[i:i + SETPOINTS_PER_FRAME].tolist()
            out.append(frame(CanCommand.SETPOINTS, (msg.k0 + i) & _U16, len(pair),
                             pair[0], pair[1] if len(pair) > 1 else 0))
        return out
    if version >= 2 and isinstance(msg, Control):
        return [frame(CanCommand.CONTROL_RUNAWAY, msg.runaway_samples, msg.runaway_margin),
                frame(CanCommand.CONTROL, msg.kp, msg.ki, msg.shift, msg.flags)]
    raise ProtocolError(f"{type(msg).__name__} is not a host message of protocol v{version}")


# -- node → host ----------------------------------------------------------------------------
def encode_device_message(msg: Message, node: int, sample_period_us: int = 0,
                          version: int = PROTOCOL_VERSION) -> list[CanFrame]:
    """Frames that carry a device message from ``node``, in the order they must be sent.

    ``sample_period_us`` is needed for version-1 SAMPLES: sample ``k0 + i`` is stamped with
    the low 16 bits of ``t0_us + i · sample_period_us``.
    """
    def frame(command: int, *values: int) -> CanFrame:
        return pack_frame(node, command, *values, version=version)

    if isinstance(msg, Samples):
        if version == 1:
            return _encode_samples_v1(msg, node, sample_period_us)
        return _encode_samples_v2(msg, node)
    if isinstance(msg, Info):
        head = [frame(CanCommand.INFO_PERIODS, msg.min_period_us, msg.max_period_us),
                frame(CanCommand.INFO_CALIBRATION, msg.encoder_cpr, msg.pwm_max,
                      msg.supply_mv, msg.max_block, msg.last_fault)]
        if version >= 2:
            head += [frame(CanCommand.INFO_CAPABILITIES, msg.capabilities,
                           msg.setpoint_buffer),
                     frame(CanCommand.INFO_CURRENT, msg.current_ref_mv, msg.current_adc_bits,
                           msg.current_mv_per_a, msg.current_zero_mv, msg.current_sense)]
        else:
            msg.pack(1)  # refuses v2 fields in a v1 INFO
        return [*head, frame(CanCommand.INFO, msg.protocol_version, msg.fw_major, msg.fw_minor,
                             msg.fw_patch, msg.clock_hz)]
    if isinstance(msg, DeviceHeartbeat):
        beat = frame(CanCommand.HEARTBEAT, msg.time_us, msg.state)
        if version == 1:
            msg.pack(1)
            return [beat]
        return [frame(CanCommand.HEARTBEAT_STREAM, msg.stream_level, msg.underruns), beat]
    if isinstance(msg, Ack):
        return [frame(CanCommand.ACK, msg.acked_type)]
    if isinstance(msg, Nack):
        return [frame(CanCommand.NACK, msg.rejected_type, msg.error)]
    if isinstance(msg, Done):
        if version == 1:
            msg.pack(1)
            return [frame(CanCommand.DONE_COUNTS, msg.experiment_id, msg.overruns,
                          msg.tx_dropped),
                    frame(CanCommand.DONE, msg.experiment_id, msg.n_samples, msg.n_blocks,
                          msg.reason)]
        return [frame(CanCommand.DONE_COUNTS, msg.experiment_id, msg.overruns, msg.tx_dropped,
                      msg.rx_overflows),
                frame(CanCommand.DONE_STATUS, msg.experiment_id, msg.quadrature_errors,
                      msg.underruns, msg.reason),
                frame(CanCommand.DONE, msg.n_samples, msg.n_blocks)]
    if isinstance(msg, Fault):
        return [frame(CanCommand.FAULT, msg.code, msg.time_us)]
    raise ProtocolError(f"{type(msg).__name__} is not a device message")


_SAMPLE_V1 = LAYOUTS_V1[CanCommand.SAMPLE].struct
_SAMPLE_REC = np.dtype([("k", "<u2"), ("u", "<i2"), ("dcount", "<i2"), ("x", "<u2")])
_SETPOINT_REC = np.dtype([("k", "<u2"), ("r", "<i2")])


def _encode_samples_v1(msg: Samples, node: int, period_us: int) -> list[CanFrame]:
    msg.pack(1)  # refuses what version 1 cannot carry
    n = len(msg.u)
    header = pack_frame(node, CanCommand.SAMPLES, msg.seq & _U16, msg.k0 & _U16,
                        msg.t0_us % _U32, version=1)
    rec = np.empty(n, dtype=_SAMPLE_REC)
    i = np.arange(n, dtype=np.int64)
    rec["k"] = (msg.k0 + i) & _U16
    rec["u"] = msg.u
    rec["dcount"] = msg.dcount
    rec["x"] = (msg.t0_us + i * period_us) & _U16
    sample_id = arbitration_id(node, CanCommand.SAMPLE)
    raw = rec.tobytes()
    return [header, *(CanFrame(sample_id, raw[8 * j:8 * j + 8]) for j in range(n))]


def _encode_samples_v2(msg: Samples, node: int) -> list[CanFrame]:
    n = len(msg.u)
    out = [pack_frame(node, CanCommand.SAMPLES, msg.k0 % _U32, msg.t0_us % _U32)]
    if msg.underruns:
        out.append(pack_frame(node, CanCommand.SAMPLES_UNDERRUNS, min(msg.underruns, _U16)))
    rec = np.empty(n, dtype=_SAMPLE_REC)
    k = (msg.k0 + np.arange(n, dtype=np.int64)) & _U16
    rec["k"] = k
    rec["u"] = msg.u
    rec["dcount"] = msg.dcount
    rec["x"] = 0 if msg.current is None else msg.current
    sample_id = arbitration_id(node, CanCommand.SAMPLE)
    raw = rec.tobytes()
    if msg.setpoint is None:
        out += [CanFrame(sample_id, raw[8 * j:8 * j + 8]) for j in range(n)]
        return out
    sp = np.empty(n, dtype=_SETPOINT_REC)
    sp["k"] = k
    sp["r"] = msg.setpoint
    sp_raw = sp.tobytes()
    sp_id = arbitration_id(node, CanCommand.SAMPLE_SETPOINT)
    for j in range(n):
        out.append(CanFrame(sample_id, raw[8 * j:8 * j + 8]))
        out.append(CanFrame(sp_id, sp_raw[4 * j:4 * j + 4]))
    return out


# -- reassembly -----------------------------------------------------------------------------
class _PartStore:
    """Parts of multi-frame messages received since each message last completed."""

    def __init__(self) -> None:
        self.parts: dict[int, dict[str, int]] = {}

    def complete(self, version: int, command: int, values: dict[str, int]
                 ) -> dict[str, int]:
        needed = _PARTS[version][command]
        missing = [p for p in needed if p not in self.parts]
        if missing:
            raise IncompleteMessage(command, missing)
        merged: dict[str, int] = {}
        ids = {values["experiment_id"]} if "experiment_id" in values else set()
        for p in needed:
            part = self.parts.pop(p)
            if "experiment_id" in part:
                ids.add(part["experiment_id"])
            merged.update(part)
        if len(ids) > 1:  # parts of two different messages
            raise IncompleteMessage(command, needed)
        merged.update(values)
        return merged

    def clear(self) -> None:
        self.parts.clear()


@dataclass(frozen=True)
class SetpointFrame:
    """One SETPOINTS frame as a node receives it: ``values`` for samples from the one
    whose index ends in ``k_low`` (:func:`resolve_setpoints` places it)."""

    k_low: int
    values: tuple[int, ...]


def resolve_setpoints(frame: SetpointFrame, experiment_id: int, k_next: int) -> Setpoints:
    """The SETPOINTS message a frame stands for, given the running experiment and the next
    sample it applies: the sample index nearest ``k_next`` (within ±32768) that ends in
    ``k_low``."""
    d = ((frame.k_low - k_next) & _U16)
    if d >= 0x8000:
        d -= 0x10000
    return Setpoints(experiment_id, max(k_next + d, 0),
                     np.array(frame.values, dtype=np.int16))


class HostMessageAssembler:
    """Node side: turns the frames addressed to one node back into host messages.

    Frames of other nodes and frames a node sends are ignored; their counts are in
    :attr:`counters` (``foreign``, ``not_for_node``). A frame of unknown command or wrong
    length raises :class:`ProtocolError`; a completing frame without its parts raises
    :class:`IncompleteMessage` (the node answers NACK either way). A SETPOINTS frame comes
    out as a :class:`SetpointFrame`, for the node to place with :func:`resolve_setpoints`.

    Parameters
    ----------
    node : int
    version : int
        The protocol version the node speaks.
    """

    def __init__(self, node: int, version: int = PROTOCOL_VERSION) -> None:
        arbitration_id(node, 0)
        self.node = node
        self.version = version
        self.layouts = layouts(version)
        self.counters = {"foreign": 0, "not_for_node": 0}
        self._store = _PartStore()

    def feed(self, frame: CanFrame) -> Message | SetpointFrame | None:
        """The host message this frame completes, or ``None``."""
        if frame.arbitration_id >> COMMAND_BITS != self.node:
            self.counters["foreign"] += 1
            return None
        command, values = unpack_frame(frame, self.version)
        if self.layouts[command].sender != "host":
            self.counters["not_for_node"] += 1
            return None
        if command == CanCommand.HELLO:
            self._store.clear()
            return Hello(values["protocol_version"])
        if command == CanCommand.STOP:
            return Stop()
        if command == CanCommand.HOST_HEARTBEAT:
            return Heartbeat()
        if command == CanCommand.SETPOINTS:
            n = values["n"]
            if not 1 <= n <= SETPOINTS_PER_FRAME:
                raise ProtocolError(f"SETPOINTS frame with n = {n}")
            return SetpointFrame(values["k_low"], (values["v0"], values["v1"])[:n])
        if command == CanCommand.RUN:
            return Run(**self._store.complete(self.version, command, values))
        if command == CanCommand.CONTROL:
            return Control(**self._store.complete(self.version, command, values))
        self._store.parts[command] = values
        return None


@dataclass
class _OpenBlock:
    seq: int
    k0: int
    t0_us: int
    underruns: int = 0
    u: list[int] = field(default_factory=list)
    dcount: list[int] = field(default_factory=list)
    current: list[int] = field(default_factory=list)
    setpoint: list[int] = field(default_factory=list)
    pending: tuple[int, int, int, int] | None = None
    """Version 2 with the setpoint column: a sample waiting for its setpoint frame."""

    def rows(self) -> int:
        return len(self.u)


class DeviceMessageAssembler:
    """Host side: turns one node's frames back into device messages.

    SAMPLE frames are gathered into :class:`~motorid.protocol.messages.Samples` blocks
    behind their SAMPLES header. A block is complete after ``block_size`` samples (fewer
    for the last one), or when the next header, a DONE, a FAULT, or a sample that does not
    follow on arrives: a lost frame splits a block, and the next block starts at the sample that
    did arrive, so the gap shows as a jump of ``k0``. With the setpoint column a sample
    counts only once its SAMPLE_SETPOINT frame arrived. Call :meth:`expect` with every RUN
    sent, so the assembler knows the period, the block size, the columns and the
    experiment; and :meth:`set_version` once the node's INFO named its version (INFO
    itself decodes in any version: its last frame names the layouts of its parts; an INFO
    of a version this host does not map comes out as
    :class:`~motorid.protocol.messages.ForeignInfo`).

    Frames of unknown command, of wrong length, sent by a host, or incomplete multi-frame
    messages are ignored and counted in :attr:`counters`, beside ``frames`` (every frame of
    the node) and ``sample_frames`` (its SAMPLES and SAMPLE frames).
    """

    def __init__(self, node: int, version: int = PROTOCOL_VERSION) -> None:
        arbitration_id(node, 0)
        self.node = node
        self.counters = {"frames": 0, "sample_frames": 0, "bad_frames": 0,
                         "unknown_command": 0, "bad_length": 0, "incomplete": 0,
                         "foreign": 0, "host_frames": 0, "orphan_samples": 0}
        self._store = _PartStore()
        self._run: Run | None = None
        self._block: _OpenBlock | None = None
        self._ref: tuple[int, int] | None = None  # (k, t_us) of the last header seen
        self._stream: dict[str, int] | None = None
        self.set_version(version)

    def set_version(self, version: int) -> None:
        """Decode the node's frames with the layouts of ``version`` from now on."""
        self.version = version
        self.layouts = layouts(version)
        self._sample = self.layouts[CanCommand.SAMPLE].struct

    def expect(self, run: Run) -> None:
        """A RUN was sent: the samples that follow belong to it."""
        self._run = run
        self._block = None
        self._ref = None
        self._store.clear()

    def reset(self) -> None:
        """Forget partial messages (a HELLO was sent)."""
        self._store.clear()
        self._block = None
        self._stream = None

    def feed(self, frame: CanFrame) -> list[Message | ForeignInfo]:
        """Device messages completed by this frame, in order (often none)."""
        if frame.arbitration_id >> COMMAND_BITS != self.node:
            self.counters["foreign"] += 1
            return []
        self.counters["frames"] += 1
        command = frame.arbitration_id & 0x1F
        if command == CanCommand.SAMPLE:
            self.counters["sample_frames"] += 1
            if len(frame.data) != 8:
                return self._bad("bad_length")
            k, u, dcount, x = self._sample.unpack(frame.data)
            return self._sample_frame(k, u, dcount, x)
        layout = self.layouts.get(command)
        if layout is None:
            return self._bad("unknown_command")
        if layout.sender != "node":
            self.counters["host_frames"] += 1  # another host talks to this node
            return []
        if len(frame.data) != layout.size:
            return self._bad("bad_length")
        values = dict(zip(layout.names, layout.struct.unpack(frame.data), strict=True))
        if command == CanCommand.SAMPLE_SETPOINT:
            self.counters["sample_frames"] += 1
            return self._setpoint_frame(values["k_low"], values["setpoint"])
        if command == CanCommand.SAMPLES:
            self.counters["sample_frames"] += 1
            out = self._close_block()
            if self.version == 1:
                seq, k0 = values["seq"], values["k0"]
            else:
                k0 = values["k0"]
                size = self._run.block_size if self._run is not None and \
                    self._run.block_size else 1
                seq = (k0 // size) & _U16
            self._block = _OpenBlock(seq, k0, values["t0_us"])
            self._ref = (k0, values["t0_us"])
            return out
        if command == CanCommand.SAMPLES_UNDERRUNS:
            if self._block is not None:
                self._block.underruns = values["underruns"]
            return []
        if command == CanCommand.HEARTBEAT_STREAM:
            self._stream = values
            return []
        if command == CanCommand.HEARTBEAT:
            stream, self._stream = self._stream, None
            if self.version == 1:
                return [DeviceHeartbeat(**values)]
            return [DeviceHeartbeat(**values, **(stream or {}))]
        if command == CanCommand.INFO:
            return self._info(values)
        if command == CanCommand.DONE:
            out = self._close_block()
            try:
                merged = self._store.complete(self.version, command, values)
            except IncompleteMessage:
                return out + self._bad("incomplete")
            return [*out, Done(**merged)]
        if command == CanCommand.FAULT:
            # the node ends the experiment: the block it was sending is as far as it gets
            return [*self._close_block(), Fault(**values)]
        if command in (CanCommand.ACK, CanCommand.NACK):
            return [(Ack if command == CanCommand.ACK else Nack)(**values)]
        self._store.parts[command] = values  # a part of INFO or DONE
        return []

    def flush(self) -> list[Message]:
        """The block being gathered, as far as it got."""
        return self._close_block()

    # -- internals -----------------------------------------------------------------------
    def _bad(self, kind: str) -> list[Message]:
        self.counters[kind] += 1
        self.counters["bad_frames"] += 1
        return []

    def _info(self, values: dict[str, int]) -> list[Message | ForeignInfo]:
        version = values["protocol_version"]
        if version not in PROTOCOL_VERSIONS:
            self._store.clear()
            return [ForeignInfo(version)]
        try:
            merged = self._store.complete(version, CanCommand.INFO, values)
        except IncompleteMessage:
            return self._bad("incomplete")
        # the parts of the other version's INFO are not this one's
        for part in (CanCommand.INFO_CAPABILITIES, CanCommand.INFO_CURRENT):
            self._store.parts.pop(part, None)
        return [Info(**merged)]

    def _close_block(self) -> list[Message]:
        block, self._block = self._block, None
        if block is None or not block.u:
            return []
        exp = self._run.experiment_id if self._run is not None else 0
        current = np.array(block.current, dtype=np.uint16) if self._has_current() else None
        setpoint = np.array(block.setpoint, dtype=np.int16) if self._has_setpoint() else None
        return [Samples(exp, block.seq, block.t0_us, block.k0,
                        np.array(block.u, dtype=np.int16), np.array(block.dcount, np.int16),
                        current=current, setpoint=setpoint, underruns=block.underruns)]

    def _has_current(self) -> bool:
        return (self.version >= 2 and self._run is not None
                and bool(self._run.channels & Channel.CURRENT))

    def _has_setpoint(self) -> bool:
        return (self.version >= 2 and self._run is not None
                and bool(self._run.channels & Channel.SETPOINT))

    def _full_k(self, k_low: int, reference: int) -> int:
        """The sample index ending in ``k_low`` nearest after ``reference`` (v1: k itself)."""
        if self.version == 1:
            return k_low
        d = (k_low - reference) & _U16
        if d >= 0x8000:
            d -= 0x10000
        return reference + d

    def _sample_frame(self, k_low: int, u: int, dcount: int, x: int) -> list[Message]:
        out: list[Message] = []
        block = self._block
        if block is not None and block.pending is not None:
            block.pending = None  # its setpoint frame was lost: the sample is lost too
            out = self._close_block()
            block = None
        reference = (block.k0 + block.rows() if block is not None
                     else self._ref[0] if self._ref is not None else 0)
        k = self._full_k(k_low, reference)
        if block is not None and k != block.k0 + block.rows():
            out += self._close_block()  # a frame was lost: split here
            block = None
        if block is None:
            if self._ref is None or self._run is None:
                self.counters["orphan_samples"] += 1
                return out
            k_ref, t_ref = self._ref
            k = self._full_k(k_low, k_ref)
            predicted = t_ref + (k - k_ref) * self._run.sample_period_us
            if self.version == 1:  # corrected by the sample's own time
                offset = (x - predicted) & _U16
                if offset >= 0x8000:
                    offset -= 0x10000
                predicted += offset
            size = self._run.block_size or 1
            block = self._block = _OpenBlock((k // size) & _U16, k, predicted % _U32)
        current = x if self._has_current() else 0
        if self._has_setpoint():
            block.pending = (k, u, dcount, current)
            return out
        self._append(block, u, dcount, current, 0)
        return out + self._maybe_complete(block, k)

    def _setpoint_frame(self, k_low: int, setpoint: int) -> list[Message]:
        block = self._block
        if block is None or block.pending is None or not self._has_setpoint():
            self.counters["orphan_samples"] += 1
            return []
        k, u, dcount, current = block.pending
        block.pending = None
        if k & _U16 != k_low:
            self.counters["orphan_samples"] += 1
            return self._close_block()
        self._append(block, u, dcount, current, setpoint)
        return self._maybe_complete(block, k)

    @staticmethod
    def _append(block: _OpenBlock, u: int, dcount: int, current: int, setpoint: int) -> None:
        block.u.append(u)
        block.dcount.append(dcount)
        block.current.append(current)
        block.setpoint.append(setpoint)

    def _maybe_complete(self, block: _OpenBlock, k: int) -> list[Message]:
        run = self._run
        size = (run.block_size or 1) if run is not None else 32
        end = (block.k0 // size + 1) * size
        if run is not None and run.n_samples:
            end = min(end, run.n_samples)
        if k + 1 >= end:
            return self._close_block()
        return []


# -- vectors ----------------------------------------------------------------------------------
def can_vectors() -> list[tuple[str, int, Message, list[CanFrame]]]:
    """``(name, node, message, frames)`` of ``tests/vectors/can-v2.txt``: every v2 frame
    type, host and node messages, node ids 0, 5 and 63."""
    i16, u16 = np.int16, np.uint16
    info = Info(2, 0, 2, 0, 16_000_000, 100, 1_000_000, 16384, 1000, 24_000, 32, 0,
                capabilities=0x0F, setpoint_buffer=256, current_ref_mv=3300,
                current_adc_bits=12, current_mv_per_a=66, current_zero_mv=1650,
                current_sense=CurrentSense.BIDIRECTIONAL)
    run = Run(7, 1000, 100, 32, 200, 500, kind=ExcitationKind.PRBS, delay=3, order=7,
              taps=0x60, seed=1, clock_period=2, low=-100, high=120, repeat=1000,
              channels=Channel.CURRENT)
    closed = Run(8, 1000, 0, 20, 255, 500, mode=Mode.CLOSED_LOOP, kind=ExcitationKind.STREAM,
                 delay=50, underrun_duty=-20, channels=Channel.CURRENT | Channel.SETPOINT)
    messages: list[tuple[str, int, Message]] = [
        ("hello", 5, Hello(2)),
        ("run_prbs_current", 2, run),
        ("run_closed_loop_stream", 2, closed),
        ("stop", 5, Stop()),
        ("heartbeat_host", 5, Heartbeat()),
        ("setpoints_3", 5, Setpoints(8, 65_535, np.array([100, -100, 7], i16))),
        ("control", 5, Control(64, 8, 6, 0, 50, 2)),
        ("info", 0, info),
        ("heartbeat_node", 5, DeviceHeartbeat(3_000_000_000, 1, stream_level=120,
                                              underruns=3)),
        ("ack_control", 5, Ack(MessageType.CONTROL)),
        ("nack_buffer_full", 5, Nack(MessageType.SETPOINTS, ErrorCode.BUFFER_FULL)),
        ("samples", 5, Samples(7, 4, 0x0001FFF0, 128, np.array([10, -2], i16),
                               np.array([-1, 300], i16))),
        ("samples_current", 63, Samples(7, 0, 5_000_000, 70_000, np.array([10, -2], i16),
                                        np.array([-1, 300], i16),
                                        current=np.array([512, 1023], u16))),
        ("samples_closed_loop", 5, Samples(8, 3, 77, 60, np.array([255, 250], i16),
                                           np.array([3, 4], i16),
                                           current=np.array([900, 880], u16),
                                           setpoint=np.array([160, 160], i16), underruns=2)),
        ("done", 5, Done(7, 100, 4, 1, 0, DoneReason.COMPLETE, rx_overflows=2,
                         quadrature_errors=3, underruns=0)),
        ("fault_runaway", 5, Fault(FaultCode.RUNAWAY, 37_000)),
    ]
    out = []
    for name, node, msg in messages:
        if isinstance(msg, (Hello, Run, Stop, Heartbeat, Setpoints, Control)):
            frames = encode_host_message(msg, node)
        else:
            frames = encode_device_message(msg, node)
        out.append((name, node, msg, frames))
    return out


# -- DBC --------------------------------------------------------------------------------------
_VALUE_TABLES: dict[str, type[IntEnum]] = {
    "state": DeviceState, "reason": DoneReason, "code": FaultCode, "error": ErrorCode,
    "acked_type": MessageType, "rejected_type": MessageType, "kind": ExcitationKind,
    "last_fault": FaultCode, "mode": Mode, "current_sense": CurrentSense,
}
_UNITS = {"_us": "us", "_ms": "ms", "_mv": "mV", "_hz": "Hz", "u": "duty", "level": "duty",
          "low": "duty", "high": "duty", "limit_duty": "duty", "pwm_max": "duty",
          "underrun_duty": "duty", "dcount": "counts", "encoder_cpr": "counts/rev",
          "current": "adc", "setpoint": "1/16 count/period", "v0": "value", "v1": "value",
          "current_mv_per_a": "mV/A", "runaway_margin": "counts/period",
          "runaway_samples": "samples", "stream_level": "samples", "underruns": "samples",
          "setpoint_buffer": "samples", "current_adc_bits": "bits"}


def _unit(name: str) -> str:
    if name in _UNITS:
        return _UNITS[name]
    for suffix in ("_us", "_ms", "_mv", "_hz"):
        if name.endswith(suffix):
            return _UNITS[suffix]
    if name == "t_us_low":
        return "us"
    return ""


def dbc(node: int = 0, version: int = PROTOCOL_VERSION) -> str:
    """DBC database text that decodes every frame type of ``node`` in protocol ``version``.

    Signals are the raw wire integers (duty counts, encoder counts, ADC counts,
    microseconds) under the field names of ``docs/protocol.md``; enumerations carry value
    tables.
    """
    host, dev = "MOTORID_HOST", f"MOTORID_NODE{node}"
    lines = [f'VERSION "motorid protocol {version} on CAN"', "", "NS_ :", "", "BS_:", "",
             f"BU_: {host} {dev}", ""]
    comments = []
    values = []
    for command, layout in sorted(layouts(version).items()):
        can_id = arbitration_id(node, command)
        sender, receiver = (host, dev) if layout.sender == "host" else (dev, host)
        name = layout.command.name
        lines.append(f"BO_ {can_id} {name}: {layout.size} {sender}")
        bit = 0
        for fname, code in zip(layout.names, layout.format[1:], strict=True):
            size = struct.calcsize("<" + code) * 8
            signed = "-" if code in "bhiq" else "+"
            lo, hi = ((-(1 << (size - 1)), (1 << (size - 1)) - 1) if signed == "-"
                      else (0, (1 << size) - 1))
            lines.append(f' SG_ {fname} : {bit}|{size}@1{signed} (1,0) [{lo}|{hi}] '
                         f'"{_unit(fname)}" {receiver}')
            table = _VALUE_TABLES.get(fname)
            if table is not None:
                pairs = " ".join(f'{int(v)} "{v.name}"' for v in table)
                values.append(f"VAL_ {can_id} {fname} {pairs} ;")
            bit += size
        lines.append("")
        comments.append(f'CM_ BO_ {can_id} "{layout.comment}";')
    lines += comments + values
    return "\n".join(lines) + "\n"


def _main(argv: list[str]) -> int:
    """``python -m motorid.protocol.can dbc [NODE] [--version V]``: print a node's DBC."""
    version = PROTOCOL_VERSION
    if "--version" in argv:
        i = argv.index("--version")
        try:
            version = int(argv[i + 1])
        except (IndexError, ValueError):
            version = -1
        argv = argv[:i] + argv[i + 2:]
    if not argv or argv[0] != "dbc" or len(argv) > 2 or version not in PROTOCOL_VERSIONS:
        print("usage: python -m motorid.protocol.can dbc [NODE] [--version 1|2]",
              file=sys.stderr)
        return 2
    sys.stdout.write(dbc(int(argv[1]) if len(argv) == 2 else 0, version))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main(sys.argv[1:]))
