"""An slcan (Lawicel ASCII) USB-CAN adapter with an emulated motorid node behind it, on a pty.

``motorid emulate --slcan`` (or ``python -m motorid.emulator.slcan``) opens a
pseudo-terminal that behaves like a CANable-style adapter plugged into a bus on which one
emulated node (:class:`~motorid.emulator.can_node.CanNode`) sits; it prints the pty path as
the first line of stdout and serves until SIGINT, SIGTERM or SIGHUP (exit status 130, 143,
129). ``motorid run --can slcan:<pty>`` then drives it through motorid's slcan reader
(:mod:`motorid.transport.slcan`), or python-can's own slcan interface.

Commands understood (each ends with CR; the answer is CR for success, BEL for an error):

===========  =====================================================================
``O`` / ``L``  open the channel (``L``: listen only)            ``C``  close it
``S0``-``S8``  bitrate 10k, 20k, 50k, 100k, 125k, 250k, 500k, 750k, 1M (``S9``: 83.3k)
``sXXYY``    SJA1000 BTR0/BTR1 bit timing at 8 MHz               ``F``  status flags
``V`` ``v`` ``N``  hardware/software version, firmware version, serial number
``Z0``/``Z1``  time stamps off/on (4 hex digits of milliseconds after each frame)
``tIIIL…`` ``TIIIIIIIIL…`` ``rIIIL`` ``RIIIIIIIIL``  transmit (answer ``z``/``Z`` + CR)
===========  =====================================================================

Received frames are sent as ``tIIIL<data>`` lines. Frames pass only while the channel is
open and its bitrate is the node's (as on a real bus, a wrong bitrate lets nothing through;
``F`` then reports bus errors).
"""

from __future__ import annotations

import argparse
import binascii
import os
import select
import sys
import threading
import time
import tty
from collections.abc import Iterable

import numpy as np

from motorid.emulator.can_node import CanNode
from motorid.emulator.clock import EmulatorClock
from motorid.protocol.can import CanFrame

__all__ = ["BITRATE_COMMANDS", "SlcanAdapter", "encode_frame", "encode_frames", "serve", "main",
           "add_can_arguments"]

BITRATE_COMMANDS: dict[str, int] = {
    "S0": 10_000, "S1": 20_000, "S2": 50_000, "S3": 100_000, "S4": 125_000,
    "S5": 250_000, "S6": 500_000, "S7": 750_000, "S8": 1_000_000, "S9": 83_300,
}
"""Lawicel bitrate commands (``S9`` is the 83.3 kbit/s extension python-can sends)."""

TX_BUFFER = 65536
"""Bytes held for a host that does not read (about 3,000 frames, 0.36 s of a saturated
1 Mbit/s bus): what a USB host's tty layer keeps for a process that falls behind (64 KiB on
older Linux kernels, 640 KiB on newer ones) in front of the adapter's own few frames. A pty
keeps far less, so the emulated adapter holds the rest itself."""

TX_STALL = 0.1
"""Seconds without a byte taken by the host before a full transmit buffer drops frames."""

OK = b"\r"
ERROR = b"\a"
_HEX = frozenset("0123456789abcdefABCDEF")
_FLAG_BUS_ERROR = 0x80
_FLAG_ERROR_PASSIVE = 0x20


def encode_frame(frame: CanFrame, timestamp_ms: int | None = None) -> bytes:
    """The slcan line of a received standard data frame: ``tIIIL<data>[TTTT]`` + CR."""
    line = f"t{frame.arbitration_id:03X}{len(frame.data)}{frame.data.hex().upper()}"
    if timestamp_ms is not None:
        line += f"{timestamp_ms % 60000:04X}"
    return line.encode("ascii") + OK


def encode_frames(frames: list[CanFrame], timestamp_ms: int | None = None) -> bytes:
    """The slcan lines of ``frames``, as :func:`encode_frame` writes them, in order.

    Runs of eight-byte frames of one id (a block's SAMPLE frames) are formatted together,
    as one array of lines, so that the adapter keeps up with a saturated bus.
    """
    out: list[bytes] = []
    i, n = 0, len(frames)
    while i < n:
        can_id, data = frames[i]
        j = i + 1
        if len(data) == 8:
            while j < n and frames[j][0] == can_id and len(frames[j][1]) == 8:
                j += 1
        if j - i < 4:
            out += [encode_frame(f, timestamp_ms) for f in frames[i:j]]
        else:
            out.append(_encode_run(can_id, b"".join(f[1] for f in frames[i:j]), j - i,
                                   timestamp_ms))
        i = j
    return b"".join(out)


def _encode_run(can_id: int, data: bytes, count: int, timestamp_ms: int | None) -> bytes:
    """``count`` lines ``tIII8`` + 16 hex digits [+ stamp] + CR, for 8·count bytes of data."""
    head = f"t{can_id:03X}8".encode("ascii")
    tail = (b"" if timestamp_ms is None else f"{timestamp_ms % 60000:04X}".encode("ascii")) + OK
    width = len(head) + 16 + len(tail)
    lines = np.empty((count, width), dtype=np.uint8)
    lines[:, :len(head)] = np.frombuffer(head, dtype=np.uint8)
    lines[:, len(head):len(head) + 16] = np.frombuffer(
        binascii.hexlify(data).upper(), dtype=np.uint8).reshape(count, 16)
    lines[:, len(head) + 16:] = np.frombuffer(tail, dtype=np.uint8)
    return lines.tobytes()


def _is_hex(text: str) -> bool:
    return bool(text) and all(c in _HEX for c in text)


class SlcanAdapter:
    """Lawicel protocol state machine of an adapter on a bus with one emulated node.

    Parameters
    ----------
    node : CanNode
        The node on the bus.
    bus_bitrate : int
        Bitrate of the bus (the node's); the adapter passes frames only at this bitrate.
    """

    def __init__(self, node: CanNode, bus_bitrate: int = 1_000_000) -> None:
        self.node = node
        self.bus_bitrate = int(bus_bitrate)
        self.bitrate: int | None = None
        self.is_open = False
        self.listen_only = False
        self.timestamps = False
        self.counters = {"commands": 0, "errors": 0, "frames_to_host": 0,
                         "frames_from_host": 0, "frames_dropped_closed": 0}
        self._line = bytearray()

    @property
    def on_bus(self) -> bool:
        """Whether frames pass: the channel is open at the bus's bitrate."""
        return self.is_open and self.bitrate == self.bus_bitrate

    def feed(self, data: bytes, now: float) -> bytes:
        """Bytes from the host at device time ``now`` (s); returns the bytes to answer."""
        out = bytearray()
        for byte in data:
            if byte == 0x0D:
                out += self.command(self._line.decode("ascii", "replace"), now)
                self._line.clear()
            elif byte != 0x0A:
                self._line.append(byte)
                if len(self._line) > 64:  # no command is this long
                    self._line.clear()
                    out += ERROR
        return bytes(out)

    def poll(self, now: float) -> bytes:
        """What the node sends by device time ``now``, as slcan lines."""
        return self.to_host(self.node.poll(now), now)

    def to_host(self, frames: Iterable[CanFrame], now: float) -> bytes:
        """Frames seen on the bus, encoded for the host (nothing while off the bus)."""
        frames = list(frames)
        if not self.on_bus:
            self.counters["frames_dropped_closed"] += len(frames)
            return b""
        stamp = int(now * 1000) if self.timestamps else None
        self.counters["frames_to_host"] += len(frames)
        return encode_frames(frames, stamp)

    def command(self, line: str, now: float) -> bytes:
        """Execute one command line (without its CR) and return the answer."""
        self.counters["commands"] += 1
        answer = self._command(line, now)
        if answer == ERROR:
            self.counters["errors"] += 1
        return answer

    def _command(self, line: str, now: float) -> bytes:
        if not line:
            return OK
        head, rest = line[0], line[1:]
        if head in "tTrR":
            return self._transmit(head, rest, now)
        if line in BITRATE_COMMANDS:
            if self.is_open:
                return ERROR
            self.bitrate = BITRATE_COMMANDS[line]
            return OK
        if head == "s" and len(rest) == 4 and _is_hex(rest):
            if self.is_open:
                return ERROR
            btr0, btr1 = int(rest[:2], 16), int(rest[2:], 16)
            brp = (btr0 & 0x3F) + 1
            tseg1, tseg2 = (btr1 & 0x0F) + 1, ((btr1 >> 4) & 0x07) + 1
            self.bitrate = round(8_000_000 / (brp * (1 + tseg1 + tseg2)))
            return OK
        if line in ("O", "L"):
            if self.is_open or self.bitrate is None:
                return ERROR
            self.is_open, self.listen_only = True, line == "L"
            return OK
        if line == "C":
            if not self.is_open:
                return ERROR
            self.is_open = False
            return OK
        if line == "V":
            return b"V1013" + OK
        if line == "v":
            return b"v0107" + OK
        if line == "N":
            return b"NM0ID" + OK
        if line == "F":
            if not self.is_open:
                return ERROR
            flags = 0 if self.on_bus else _FLAG_BUS_ERROR | _FLAG_ERROR_PASSIVE
            return f"F{flags:02X}".encode() + OK
        if line in ("Z0", "Z1"):
            if self.is_open:
                return ERROR
            self.timestamps = line == "Z1"
            return OK
        return ERROR

    def _transmit(self, head: str, rest: str, now: float) -> bytes:
        extended = head in "TR"
        id_len = 8 if extended else 3
        if len(rest) < id_len + 1 or not _is_hex(rest[:id_len]) or not rest[id_len].isdigit():
            return ERROR
        can_id, dlc = int(rest[:id_len], 16), int(rest[id_len])
        data_hex = rest[id_len + 1:]
        remote = head in "rR"
        if can_id > (0x1FFFFFFF if extended else 0x7FF) or dlc > 8:
            return ERROR
        if not remote and (len(data_hex) != 2 * dlc or (dlc and not _is_hex(data_hex))):
            return ERROR
        if not self.is_open or self.listen_only:
            return ERROR
        answer = (b"Z" if extended else b"z") + OK
        if not self.on_bus or extended or remote:
            return answer  # no motorid frame: the node ignores it (or nobody hears it)
        self.counters["frames_from_host"] += 1
        replies = self.node.handle(CanFrame(can_id, bytes.fromhex(data_hex)), now)
        return answer + self.to_host(replies, now)


def serve(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Serve an slcan adapter with an emulated node on a new pty until ``stop`` is set.

    ``args`` are the ``motorid emulate`` options (:mod:`motorid.emulator.cli`: the motor,
    the rig, the device faults) plus, where present, ``node`` (default 0), ``bitrate``
    (default 1,000,000) and ``lose_sample`` (sample indices whose SAMPLE frame is lost).
    Writes one line naming the pty to stderr, then the pty path as the first line of
    stdout (in that order: a program that has read the path has the stderr line too).
    Signals are the caller's (``motorid emulate`` stops on SIGINT, SIGTERM and SIGHUP).
    """
    from motorid.emulator.options import device_from_args

    node_id = getattr(args, "node", None) or 0
    bitrate = getattr(args, "bitrate", None) or 1_000_000
    lose = frozenset(getattr(args, "lose_sample", None) or ())
    node = CanNode(device_from_args(args), node_id, lose_samples=lose)
    adapter = SlcanAdapter(node, bitrate)
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        os.set_blocking(master, False)
        path = os.ttyname(slave)
        print(f"motorid emulator: slcan adapter on {path}, node {node_id} at {bitrate} bit/s",
              file=sys.stderr, flush=True)
        print(path, flush=True)
        _serve_pty(master, adapter, stop or threading.Event())
        c = adapter.counters
        print(f"motorid emulator: slcan adapter: {c['frames_to_host']} frames of the node "
              f"for the host, {c['tx_overflow']} of them dropped (transmit buffer full: the "
              f"host did not read in time); {c['frames_dropped_closed']} more while the "
              "channel was closed", file=sys.stderr, flush=True)
    finally:
        os.close(slave)
        os.close(master)
    return 0


def _serve_pty(fd: int, adapter: SlcanAdapter, stop: threading.Event) -> None:
    """Serve ``adapter`` on the pty master ``fd`` (non-blocking) until ``stop`` is set.

    Host bytes are read before the node is polled, so a busy link never delays the host's
    heartbeat. Frames for the host wait in a transmit buffer of :data:`TX_BUFFER` bytes, as
    in a USB adapter; when it is full and the host has taken no byte for :data:`TX_STALL`
    seconds, frames that do not fit are dropped (``adapter.counters["tx_overflow"]``), and
    the host sees the gap. While the host does take bytes the buffer may hold four times
    as much. Device time leaves out the spans this process was not scheduled
    (:class:`~motorid.emulator.clock.EmulatorClock`). When ``stop`` is set, what the
    buffer holds is still written for up to 0.2 s.
    """
    node, out = adapter.node, bytearray()
    adapter.counters["tx_overflow"] = 0
    clock = EmulatorClock()  # device time, less the spans this process was not scheduled
    taken = time.monotonic()  # when the host last took bytes, or had nothing left to take
    while not stop.is_set():
        wait = min(max(clock.wall_until(node.next_event_time()), 0.0), 0.05)
        readable, writable, _ = clock.wait([fd], [fd] if out else [], wait)
        if readable:
            try:
                data = os.read(fd, 4096)
            except (BlockingIOError, InterruptedError):
                data = b""
            out += adapter.feed(data, clock.now())
        now = time.monotonic()
        lines = adapter.poll(clock.now())
        room = TX_BUFFER if now - taken >= TX_STALL else 4 * TX_BUFFER
        if len(out) + len(lines) <= room:
            out += lines
        else:  # the host lags: keep the lines that fit, drop (and count) the others
            for line in lines.splitlines(keepends=True):
                if len(out) + len(line) > room:
                    adapter.counters["tx_overflow"] += 1
                else:
                    out += line
        if out and (writable or not readable) and _write_some(fd, out):
            taken = now
        if not out:
            taken = now
    flushed = time.monotonic() + 0.2
    while out and time.monotonic() < flushed:
        if select.select([], [fd], [], 0.02)[1]:
            _write_some(fd, out)


def _write_some(fd: int, out: bytearray) -> int:
    """Write what the pty takes of ``out`` now; return the number of bytes taken."""
    try:
        n = os.write(fd, out)
    except (BlockingIOError, InterruptedError):
        return 0
    del out[:n]
    return n


def add_can_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--node``, ``--bitrate`` and ``--lose-sample`` where the parser lacks them."""
    have = parser._option_string_actions  # argparse has no public lookup
    if "--node" not in have:
        parser.add_argument("--node", type=int, default=0, help="CAN node id, 0..63")
    if "--bitrate" not in have:
        parser.add_argument("--bitrate", type=int, default=1_000_000,
                            help="bus bitrate of the node in bit/s (default 1000000)")
    if "--lose-sample" not in have:
        parser.add_argument("--lose-sample", type=int, action="append", default=[],
                            metavar="K", help="lose the SAMPLE frame of sample K (repeatable)")


def main(argv: list[str] | None = None) -> int:
    """``python -m motorid.emulator.slcan [--node N] [--bitrate B] [emulate options]``."""
    from motorid.emulator.options import add_arguments

    parser = argparse.ArgumentParser(
        prog="python -m motorid.emulator.slcan",
        description="slcan adapter on a pty with an emulated motorid CAN node behind it")
    add_arguments(parser)
    add_can_arguments(parser)
    args = parser.parse_args([*(sys.argv[1:] if argv is None else argv), "--slcan"])
    from motorid.emulator.cli import main as emulate

    return emulate(args)


if __name__ == "__main__":
    sys.exit(main())
