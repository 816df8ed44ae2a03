"""The motorid protocol v1 mapped onto classic CAN frames (``docs/protocol-can.md``).

Arbitration id = ``node << 5 | command`` (11-bit standard ids, node 0..63), at most 8 data
bytes, little-endian fields. The command is the message type of ``docs/protocol.md``; the
messages that do not fit one frame are split over extra command ids (INFO, RUN, DONE), and
SAMPLES becomes a block header frame followed by one frame per sample, each carrying the
sample index and the low 16 bits of its device time. CAN checks integrity itself (CRC-15,
acknowledgement, retransmission), so there is no COBS and no CRC-16 here.

This module is pure: :class:`CanFrame` values in, :class:`CanFrame` values out. The host
transport (:mod:`motorid.transport.can`) and the emulated node
(:mod:`motorid.emulator.can_node`) put them on a python-can bus; :func:`dbc` writes the DBC
database that decodes every frame (``docs/motorid.dbc`` is its output for node 0).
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
    MAX_SAMPLES_PER_BLOCK,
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
)

__all__ = [
    "MAX_NODE",
    "NODE_MASK",
    "COMMAND_BITS",
    "CanCommand",
    "CanFrame",
    "FrameLayout",
    "LAYOUTS",
    "HOST_COMMANDS",
    "DEVICE_COMMANDS",
    "arbitration_id",
    "split_id",
    "node_filter",
    "pack_frame",
    "unpack_frame",
    "encode_host_message",
    "encode_device_message",
    "HostMessageAssembler",
    "DeviceMessageAssembler",
    "IncompleteMessage",
    "dbc",
]

COMMAND_BITS = 5
"""Low bits of the arbitration id that carry the command."""

MAX_NODE = 63
"""Largest node id: 6 bits above the command in an 11-bit id."""

NODE_MASK = 0x7E0
"""Mask of the node bits of an arbitration id (for acceptance filters)."""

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
    SAMPLES = 0x10
    DONE = 0x11
    FAULT = 0x12
    SAMPLE = 0x13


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
LAYOUTS: dict[int, FrameLayout] = {lay.command: lay for lay in (
    _layout(C.HELLO, "host", "<B", "protocol_version", "Open a session; the node answers INFO."),
    _layout(C.RUN_TIMING, "host", "<HIH", "experiment_id sample_period_us n_samples",
            "RUN part 1 of 4."),
    _layout(C.RUN_LIMITS, "host", "<BHHBH", "block_size limit_duty host_timeout_ms kind delay",
            "RUN part 2 of 4."),
    _layout(C.RUN_PRBS, "host", "<BHHH", "order taps seed clock_period", "RUN part 3 of 4."),
    _layout(C.RUN, "host", "<Hhhh", "experiment_id level low high",
            "RUN part 4 of 4: completes RUN (experiment_id repeats part 1's)."),
    _layout(C.STOP, "host", "<", "", "Zero the output now."),
    _layout(C.HOST_HEARTBEAT, "host", "<", "",
            "Host HEARTBEAT: feeds the node's host-silence watchdog."),
    _layout(C.INFO_PERIODS, "node", "<II", "min_period_us max_period_us", "INFO part 1 of 3."),
    _layout(C.INFO_CALIBRATION, "node", "<HHHBB",
            "encoder_cpr pwm_max supply_mv max_block last_fault", "INFO part 2 of 3."),
    _layout(C.INFO, "node", "<BBBBI", "protocol_version fw_major fw_minor fw_patch clock_hz",
            "INFO part 3 of 3: completes INFO."),
    _layout(C.HEARTBEAT, "node", "<IB", "time_us state", "Node heartbeat, every 100 ms."),
    _layout(C.ACK, "node", "<B", "acked", "A command was accepted."),
    _layout(C.NACK, "node", "<BB", "rejected error", "A command was refused."),
    _layout(C.SAMPLES, "node", "<HHI", "seq k0 t0_us",
            "Header of a SAMPLES block; its samples follow as SAMPLE frames."),
    _layout(C.SAMPLE, "node", "<HhhH", "k u dcount t_us_low",
            "One sample: index, duty, encoder count change, device time low 16 bits."),
    _layout(C.DONE_COUNTS, "node", "<HHH", "experiment_id overruns tx_dropped",
            "DONE part 1 of 2."),
    _layout(C.DONE, "node", "<HHHB", "experiment_id n_samples n_blocks reason",
            "DONE part 2 of 2: completes DONE."),
    _layout(C.FAULT, "node", "<BI", "code time_us", "The node zeroed its output."),
)}
"""Every frame type of the mapping, by command."""
del C

HOST_COMMANDS = frozenset(c for c, lay in LAYOUTS.items() if lay.sender == "host")
"""Commands the host sends (a node receives)."""

DEVICE_COMMANDS = frozenset(c for c, lay in LAYOUTS.items() if lay.sender == "node")
"""Commands a node sends (the host receives)."""

_PARTS: dict[int, tuple[int, ...]] = {
    CanCommand.INFO: (CanCommand.INFO_PERIODS, CanCommand.INFO_CALIBRATION),
    CanCommand.RUN: (CanCommand.RUN_TIMING, CanCommand.RUN_LIMITS, CanCommand.RUN_PRBS),
    CanCommand.DONE: (CanCommand.DONE_COUNTS,),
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


def pack_frame(node: int, command: int, *values: int) -> CanFrame:
    """Frame of ``command`` for ``node`` with its fields in :data:`LAYOUTS` order."""
    return CanFrame(arbitration_id(node, command), LAYOUTS[command].struct.pack(*values))


def unpack_frame(frame: CanFrame) -> tuple[int, dict[str, int]]:
    """``(command, {field: value})`` of a frame.

    Raises
    ------
    ProtocolError
        Unknown command or a data length that does not match it.
    """
    command = frame.arbitration_id & 0x1F
    layout = LAYOUTS.get(command)
    if layout is None:
        raise ProtocolError(f"unknown CAN command 0x{command:02x}")
    if len(frame.data) != layout.size:
        raise ProtocolError(f"{layout.command.name} frame has {len(frame.data)} data bytes, "
                            f"expected {layout.size}")
    return command, dict(zip(layout.names, layout.struct.unpack(frame.data), strict=True))


# -- host → node ----------------------------------------------------------------------------
def encode_host_message(msg: Message, node: int) -> list[CanFrame]:
    """Frames that carry a host message to ``node``, in the order they must be sent."""
    if isinstance(msg, Hello):
        return [pack_frame(node, CanCommand.HELLO, msg.protocol_version)]
    if isinstance(msg, Run):
        return [
            pack_frame(node, CanCommand.RUN_TIMING, msg.experiment_id, msg.sample_period_us,
                       msg.n_samples),
            pack_frame(node, CanCommand.RUN_LIMITS, msg.block_size, msg.limit_duty,
                       msg.host_timeout_ms, msg.kind, msg.delay),
            pack_frame(node, CanCommand.RUN_PRBS, msg.order, msg.taps, msg.seed,
                       msg.clock_period),
            pack_frame(node, CanCommand.RUN, msg.experiment_id,
                       msg.high if msg.kind == ExcitationKind.STEP else 0, msg.low,
                       0 if msg.kind == ExcitationKind.STEP else msg.high),
        ]
    if isinstance(msg, Stop):
        return [pack_frame(node, CanCommand.STOP)]
    if isinstance(msg, Heartbeat):
        return [pack_frame(node, CanCommand.HOST_HEARTBEAT)]
    raise ProtocolError(f"{type(msg).__name__} is not a host message")


# -- node → host ----------------------------------------------------------------------------
def encode_device_message(msg: Message, node: int, sample_period_us: int = 0
                          ) -> list[CanFrame]:
    """Frames that carry a device message from ``node``, in the order they must be sent.

    ``sample_period_us`` is needed for SAMPLES: sample ``k0 + i`` is stamped with the low
    16 bits of ``t0_us + i · sample_period_us``.
    """
    if isinstance(msg, Samples):
        return _encode_samples(msg, node, sample_period_us)
    if isinstance(msg, Info):
        return [
            pack_frame(node, CanCommand.INFO_PERIODS, msg.min_period_us, msg.max_period_us),
            pack_frame(node, CanCommand.INFO_CALIBRATION, msg.encoder_cpr, msg.pwm_max,
                       msg.supply_mv, msg.max_block, msg.last_fault),
            pack_frame(node, CanCommand.INFO, msg.protocol_version, msg.fw_major, msg.fw_minor,
                       msg.fw_patch, msg.clock_hz),
        ]
    if isinstance(msg, DeviceHeartbeat):
        return [pack_frame(node, CanCommand.HEARTBEAT, msg.time_us, msg.state)]
    if isinstance(msg, Ack):
        return [pack_frame(node, CanCommand.ACK, msg.acked)]
    if isinstance(msg, Nack):
        return [pack_frame(node, CanCommand.NACK, msg.rejected, msg.error)]
    if isinstance(msg, Done):
        return [
            pack_frame(node, CanCommand.DONE_COUNTS, msg.experiment_id, msg.overruns,
                       msg.tx_dropped),
            pack_frame(node, CanCommand.DONE, msg.experiment_id, msg.n_samples, msg.n_blocks,
                       msg.reason),
        ]
    if isinstance(msg, Fault):
        return [pack_frame(node, CanCommand.FAULT, msg.code, msg.time_us)]
    raise ProtocolError(f"{type(msg).__name__} is not a device message")


_SAMPLE = LAYOUTS[CanCommand.SAMPLE].struct
_SAMPLE_REC = np.dtype([("k", "<u2"), ("u", "<i2"), ("dcount", "<i2"), ("t", "<u2")])


def _encode_samples(msg: Samples, node: int, period_us: int) -> list[CanFrame]:
    n = len(msg.u)
    header = pack_frame(node, CanCommand.SAMPLES, msg.seq & _U16, msg.k0 & _U16,
                        msg.t0_us % _U32)
    rec = np.empty(n, dtype=_SAMPLE_REC)
    i = np.arange(n, dtype=np.int64)
    rec["k"] = (msg.k0 + i) & _U16
    rec["u"] = msg.u
    rec["dcount"] = msg.dcount
    rec["t"] = (msg.t0_us + i * period_us) & _U16
    sample_id = arbitration_id(node, CanCommand.SAMPLE)
    raw = rec.tobytes()
    return [header, *(CanFrame(sample_id, raw[8 * j:8 * j + 8]) for j in range(n))]


# -- reassembly -----------------------------------------------------------------------------
class _PartStore:
    """Parts of multi-frame messages received since each message last completed."""

    def __init__(self) -> None:
        self.parts: dict[int, dict[str, int]] = {}

    def complete(self, command: int, values: dict[str, int]) -> dict[str, int]:
        needed = _PARTS[command]
        missing = [p for p in needed if p not in self.parts]
        if missing:
            raise IncompleteMessage(command, missing)
        merged: dict[str, int] = {}
        for p in needed:
            merged.update(self.parts.pop(p))
        if "experiment_id" in merged and merged["experiment_id"] != values["experiment_id"]:
            raise IncompleteMessage(command, needed)
        merged.update(values)
        return merged

    def clear(self) -> None:
        self.parts.clear()


class HostMessageAssembler:
    """Node side: turns the frames addressed to one node back into host messages.

    Frames of other nodes and frames a node sends are ignored; their counts are in
    :attr:`counters` (``foreign``, ``not_for_node``). A frame of unknown command or wrong
    length raises :class:`ProtocolError`; RUN's completing frame without its parts raises
    :class:`IncompleteMessage` (the node answers NACK either way).
    """

    def __init__(self, node: int) -> None:
        arbitration_id(node, 0)
        self.node = node
        self.counters = {"foreign": 0, "not_for_node": 0}
        self._store = _PartStore()

    def feed(self, frame: CanFrame) -> Message | None:
        """The host message this frame completes, or ``None``."""
        if frame.arbitration_id >> COMMAND_BITS != self.node:
            self.counters["foreign"] += 1
            return None
        command, values = unpack_frame(frame)
        if command not in HOST_COMMANDS:
            self.counters["not_for_node"] += 1
            return None
        if command == CanCommand.HELLO:
            self._store.clear()
            return Hello(values["protocol_version"])
        if command == CanCommand.STOP:
            return Stop()
        if command == CanCommand.HOST_HEARTBEAT:
            return Heartbeat()
        if command == CanCommand.RUN:
            return Run(**self._store.complete(command, values))
        self._store.parts[command] = values
        return None


@dataclass
class _OpenBlock:
    seq: int
    k0: int
    t0_us: int
    u: list[int] = field(default_factory=list)
    dcount: list[int] = field(default_factory=list)


class DeviceMessageAssembler:
    """Host side: turns one node's frames back into device messages.

    SAMPLE frames are gathered into :class:`~motorid.protocol.messages.Samples` blocks
    behind their SAMPLES header. A block is complete after ``block_size`` samples (fewer
    for the last one), or when the next header, a DONE, or a sample that does not follow
    on arrives: a lost frame splits a block, and the next block starts at the sample that
    did arrive, so the gap shows as a jump of ``k0``. Call :meth:`expect` with every RUN
    sent, so the assembler knows the period, the block size and the experiment.

    Frames of unknown command, of wrong length, sent by a host, or incomplete multi-frame
    messages are ignored and counted in :attr:`counters`, beside ``frames`` (every frame of
    the node) and ``sample_frames`` (its SAMPLES and SAMPLE frames).
    """

    def __init__(self, node: int) -> None:
        arbitration_id(node, 0)
        self.node = node
        self.counters = {"frames": 0, "sample_frames": 0, "bad_frames": 0,
                         "unknown_command": 0, "bad_length": 0, "incomplete": 0,
                         "foreign": 0, "host_frames": 0, "orphan_samples": 0}
        self._store = _PartStore()
        self._run: Run | None = None
        self._block: _OpenBlock | None = None
        self._ref: tuple[int, int] | None = None  # (k, t_us) of the last header seen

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

    def feed(self, frame: CanFrame) -> list[Message]:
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
            return self._sample(*_SAMPLE.unpack(frame.data))
        layout = LAYOUTS.get(command)
        if layout is None:
            return self._bad("unknown_command")
        if layout.sender != "node":
            self.counters["host_frames"] += 1  # another host talks to this node
            return []
        if len(frame.data) != layout.size:
            return self._bad("bad_length")
        values = dict(zip(layout.names, layout.struct.unpack(frame.data), strict=True))
        if command in (CanCommand.INFO_PERIODS, CanCommand.INFO_CALIBRATION,
                       CanCommand.DONE_COUNTS):
            self._store.parts[command] = values
            return []
        if command == CanCommand.SAMPLES:
            self.counters["sample_frames"] += 1
            out = self._close_block()
            self._block = _OpenBlock(values["seq"], values["k0"], values["t0_us"])
            self._ref = (values["k0"], values["t0_us"])
            return out
        if command in (CanCommand.INFO, CanCommand.DONE):
            out = self._close_block() if command == CanCommand.DONE else []
            try:
                merged = self._store.complete(command, values)
            except IncompleteMessage:
                return out + self._bad("incomplete")
            return [*out, Info(**merged) if command == CanCommand.INFO else Done(**merged)]
        if command == CanCommand.HEARTBEAT:
            return [DeviceHeartbeat(**values)]
        if command == CanCommand.ACK:
            return [Ack(**values)]
        if command == CanCommand.NACK:
            return [Nack(**values)]
        return [Fault(**values)]

    def flush(self) -> list[Message]:
        """The block being gathered, as far as it got."""
        return self._close_block()

    # -- internals -----------------------------------------------------------------------
    def _bad(self, kind: str) -> list[Message]:
        self.counters[kind] += 1
        self.counters["bad_frames"] += 1
        return []

    def _close_block(self) -> list[Message]:
        block, self._block = self._block, None
        if block is None or not block.u:
            return []
        exp = self._run.experiment_id if self._run is not None else 0
        return [Samples(exp, block.seq, block.t0_us, block.k0,
                        np.array(block.u, dtype=np.int16), np.array(block.dcount, np.int16))]

    def _sample(self, k: int, u: int, dcount: int, t_low: int) -> list[Message]:
        out: list[Message] = []
        block = self._block
        if block is not None and k != block.k0 + len(block.u):
            out = self._close_block()  # a frame was lost: split here
            block = None
        if block is None:
            if self._ref is None or self._run is None:
                self.counters["orphan_samples"] += 1
                return out
            k_ref, t_ref = self._ref
            predicted = t_ref + (k - k_ref) * self._run.sample_period_us
            offset = (t_low - predicted) & _U16
            if offset >= 0x8000:
                offset -= 0x10000
            size = self._run.block_size or 1
            block = self._block = _OpenBlock((k // size) & _U16, k, (predicted + offset) % _U32)
        block.u.append(u)
        block.dcount.append(dcount)
        run = self._run
        size = (run.block_size or 1) if run is not None else MAX_SAMPLES_PER_BLOCK
        end = (block.k0 // size + 1) * size
        if run is not None:
            end = min(end, run.n_samples)
        if k + 1 >= end:
            out += self._close_block()
        return out


# -- DBC --------------------------------------------------------------------------------------
_VALUE_TABLES: dict[str, type[IntEnum]] = {
    "state": DeviceState, "reason": DoneReason, "code": FaultCode, "error": ErrorCode,
    "acked": MessageType, "rejected": MessageType, "kind": ExcitationKind,
    "last_fault": FaultCode,
}
_UNITS = {"_us": "us", "_ms": "ms", "_mv": "mV", "_hz": "Hz", "u": "duty", "level": "duty",
          "low": "duty", "high": "duty", "limit_duty": "duty", "pwm_max": "duty",
          "dcount": "counts", "encoder_cpr": "counts/rev"}


def _unit(name: str) -> str:
    if name in _UNITS:
        return _UNITS[name]
    for suffix in ("_us", "_ms", "_mv", "_hz"):
        if name.endswith(suffix):
            return _UNITS[suffix]
    if name == "t_us_low":
        return "us"
    return ""


def dbc(node: int = 0) -> str:
    """DBC database text that decodes every frame type of ``node``.

    Signals are the raw wire integers (duty counts, encoder counts, microseconds) under the
    field names of ``docs/protocol.md``; enumerations carry value tables.
    """
    host, dev = "MOTORID_HOST", f"MOTORID_NODE{node}"
    lines = ['VERSION "motorid protocol 1 on CAN"', "", "NS_ :", "", "BS_:", "",
             f"BU_: {host} {dev}", ""]
    comments = []
    values = []
    for command, layout in sorted(LAYOUTS.items()):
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
    """``python -m motorid.protocol.can dbc [NODE]``: print the DBC of a node."""
    if not argv or argv[0] != "dbc" or len(argv) > 2:
        print("usage: python -m motorid.protocol.can dbc [NODE]", file=sys.stderr)
        return 2
    sys.stdout.write(dbc(int(argv[1]) if len(argv) == 2 else 0))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main(sys.argv[1:]))
