"""Serve an :class:`~motorid.emulator.device.EmulatedDevice` on a pseudo-terminal.

The server owns the master side of an ``os.openpty()`` pair and hands out the slave path
(:attr:`PtyDeviceServer.path`), which the host opens like a USB serial port. Host bytes go
through a :class:`~motorid.protocol.frames.StreamDecoder` into the device; the device's
messages are framed and written back, paced to the device clock (wall clock × ``time_scale``).
Framing and layouts are those of the device's protocol version: a version-2 device answers a
frame framed as version 1 (a HELLO(1) from a host still looking for its version) with
``NACK(0, BAD_CRC)``, as a real one does.

Byte-level faults of what the device sends live here (:class:`LinkFaults`): corrupting a
byte of every Nth block, inserting garbage (ended by a delimiter) before every Nth frame,
and a noisy link that drops, duplicates and corrupts bytes at random at a set rate.
With faults on, the server tells what they did to each experiment
(:class:`ExperimentLinkReport`: the blocks that cannot have arrived intact, and a digest of
the ones that did, which a host recomputes from what it received).
"""

from __future__ import annotations

import hashlib
import os
import re
import select
import struct
import threading
import tty
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from motorid.emulator.clock import EmulatorClock
from motorid.emulator.device import EmulatedDevice
from motorid.protocol.frames import StreamDecoder, encode_message
from motorid.protocol.messages import Ack, Done, DoneReason, Message, MessageType, Samples

__all__ = ["LinkFaults", "PtyDeviceServer", "ByteFaults", "ExperimentLinkReport",
           "SampleDigest"]

_MAX_WAIT = 0.05

@dataclass(frozen=True)
class LinkFaults:
    """Byte-level faults of the emulated serial link (what the device sends).

    Parameters
    ----------
    corrupt_every : int, optional
        Flip one byte (never into 0x00) in every Nth SAMPLES frame the device sends (the
        block is lost; the other messages pass, so the run goes on).
    garbage_every : int, optional
        Before every Nth frame, send 1..20 random bytes followed by a 0x00 delimiter.
    seed : int
        Seed of the fault generator.
    fault_rate : float
        Probability, for each byte the device sends, that the link drops it, duplicates
        it or corrupts it (one in three each; a corrupted byte is XORed with a random
        non-zero value, so it may become a delimiter, or a delimiter stop being one).
        0 (the default) is a clean link.
    """

    corrupt_every: int | None = None
    garbage_every: int | None = None
    seed: int = 0
    fault_rate: float = 0.0

    def __post_init__(self) -> None:
        for name in ("corrupt_every", "garbage_every"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be ≥ 1, got {value}")
        if not 0.0 <= self.fault_rate <= 1.0:
            raise ValueError(f"fault_rate must be in 0..1 (a probability per byte), got "
                             f"{self.fault_rate:g}")

    @property
    def active(self) -> bool:
        """Whether any fault is set."""
        return bool(self.corrupt_every or self.garbage_every or self.fault_rate)


class ByteFaults:
    """Drops, duplicates and corrupts bytes of a stream at ``rate`` per byte, seeded.

    The gaps between faulted bytes are geometric, so the faults fall as independent
    per-byte events whatever the chunks the stream is cut into.

    Parameters
    ----------
    rate : float
        Probability that a byte is faulted, 0..1.
    rng : numpy.random.Generator
        The generator of the faults and of the values they write.

    Attributes
    ----------
    dropped, duplicated, corrupted : int
        Bytes faulted so far, by kind.
    """

    def __init__(self, rate: float, rng: np.random.Generator) -> None:
        self.rate = float(rate)
        self.rng = rng
        self.dropped = self.duplicated = self.corrupted = 0
        self._clean = self._draw()  # bytes that pass before the next faulted one

    def _draw(self) -> int:
        if self.rate <= 0.0:
            return 1 << 62
        return int(self.rng.geometric(self.rate)) - 1

    def apply(self, frame: bytes) -> tuple[bytes, bool, bool]:
        """Fault one frame (its bytes, the delimiter last).

        Returns the bytes to send, whether a fault hit the frame before its delimiter, and
        whether its delimiter was lost (dropped or corrupted; a duplicated delimiter only
        adds an empty frame, which a receiver skips).
        """
        n = len(frame)
        if self._clean >= n:
            self._clean -= n
            return frame, False, False
        out = bytearray()
        pos, body_hit, delimiter_lost = 0, False, False
        rng = self.rng
        while self._clean < n - pos:
            i = pos + self._clean
            out += frame[pos:i]
            kind = int(rng.integers(3))
            if kind == 0:
                self.dropped += 1
            elif kind == 1:
                out += frame[i:i + 1] * 2
                self.duplicated += 1
            else:
                out.append(frame[i] ^ int(rng.integers(1, 256)))
                self.corrupted += 1
            if i == n - 1:
                delimiter_lost = kind != 1
            else:
                body_hit = True
            pos = i + 1
            self._clean = self._draw()
        self._clean -= n - pos
        out += frame[pos:]
        return bytes(out), body_hit, delimiter_lost


class SampleDigest:
    """A digest of sample blocks: header fields and every sample, in the order fed.

    The emulator feeds it the blocks it delivered intact; a host feeds it the blocks it
    received, converted back to device units. Equal digests mean every sample arrived as
    sent and nothing else did.
    """

    def __init__(self) -> None:
        self._hash = hashlib.blake2b(digest_size=8)
        self.blocks = 0

    def update(self, seq: int, k0: int, t0_us: int, u: np.ndarray, dcount: np.ndarray) -> None:
        """Add one block: its sequence number, first index, device time (µs) and samples."""
        u = np.asarray(u)
        self._hash.update(struct.pack("<HIIH", seq & 0xFFFF, k0, t0_us % (1 << 32), len(u)))
        self._hash.update(u.astype("<i2").tobytes())
        self._hash.update(np.asarray(dcount).astype("<i2").tobytes())
        self.blocks += 1

    def hexdigest(self) -> str:
        """The digest as 16 hex digits."""
        return self._hash.hexdigest()


_REPORT_LINE = re.compile(r"link report experiment (\d+): (.*)$")


@dataclass
class ExperimentLinkReport:
    """What the link faults did to one experiment (from its ACK of RUN to its DONE).

    ``blocks_damaged`` are the SAMPLES frames that a fault hit, or whose delimiter or the
    one before them was lost: none of them can arrive intact (short of a CRC collision),
    so each must be a gap at the host. ``digest`` covers the blocks delivered intact.
    """

    experiment_id: int = 0
    reason: str = ""
    frames_sent: int = 0
    frames_damaged: int = 0
    blocks_sent: int = 0
    blocks_damaged: int = 0
    samples_sent: int = 0
    samples_damaged: int = 0
    bytes_dropped: int = 0
    bytes_duplicated: int = 0
    bytes_corrupted: int = 0
    bytes_unsent: int = 0
    ack_damaged: int = 0
    done_damaged: int = 0
    digest: str = ""

    def line(self) -> str:
        """One line of ``key=value`` pairs (what ``motorid emulate`` writes to stderr)."""
        pairs = " ".join(f"{f.name}={getattr(self, f.name)}" for f in fields(self)
                         if f.name != "experiment_id")
        return f"link report experiment {self.experiment_id}: {pairs}"

    @classmethod
    def parse(cls, text: str) -> ExperimentLinkReport | None:
        """The report in a line written by :meth:`line` (anywhere in it), else ``None``."""
        match = _REPORT_LINE.search(text.strip())
        if match is None:
            return None
        values: dict[str, object] = {"experiment_id": int(match.group(1))}
        kinds = {f.name: f.type for f in fields(cls)}
        for pair in match.group(2).split():
            key, _, value = pair.partition("=")
            if key in kinds:
                values[key] = value if kinds[key] == "str" else int(value)
        return cls(**values)  # type: ignore[arg-type]


class PtyDeviceServer:
    """An emulated device on a pseudo-terminal, paced to its own clock.

    Parameters
    ----------
    device : EmulatedDevice
        The device state machine to serve.
    faults : LinkFaults, optional
        Byte-level faults to inject.
    time_scale : float
        Device seconds per wall-clock second (default: ``device.time_scale``).
    start_time : float
        Device time (s) when the server starts; its microseconds wrap at 2³² on the wire.
        Device time leaves out the spans this process was not scheduled
        (:class:`~motorid.emulator.clock.EmulatorClock`).
    on_experiment : callable, optional
        With faults on, called with each experiment's :class:`ExperimentLinkReport` once
        its DONE has been written.

    Attributes
    ----------
    path : str
        The slave side to open with pyserial (``/dev/pts/N``).
    """

    def __init__(self, device: EmulatedDevice, faults: LinkFaults | None = None,
                 time_scale: float | None = None, start_time: float = 0.0,
                 on_experiment: Callable[[ExperimentLinkReport], None] | None = None) -> None:
        self.device = device
        self.faults = faults or LinkFaults()
        self.on_experiment = on_experiment
        """Called with each experiment's :class:`ExperimentLinkReport` as its DONE is sent."""
        self.time_scale = float(device.time_scale if time_scale is None else time_scale)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        tty.setraw(self._master)
        self.path = os.ttyname(self._slave)
        self.version = device.protocol_version
        self.decoder = StreamDecoder(versions=self.version)
        self.frames_sent = 0
        self.blocks_sent = 0
        self.frames_corrupted = 0
        self.garbage_sent = 0
        self.bytes_dropped = 0
        self.corrupted: list[str] = []
        """Message class names of the frames corrupted so far, in order."""
        self._rng = np.random.default_rng(self.faults.seed)
        self.byte_faults = ByteFaults(self.faults.fault_rate,
                                      np.random.default_rng((self.faults.seed, 1)))
        """The random byte faults (``fault_rate``) and their counts."""
        self.frames_damaged = 0
        """Frames that a fault hit, or whose delimiter or the one before them was lost."""
        self.blocks_damaged = 0
        self._report: ExperimentLinkReport | None = None
        self._digest = SampleDigest()
        self._faults_at_start = (0, 0, 0)
        self._delimiter_lost = False  # the last delimiter sent was dropped or corrupted
        self.clock = EmulatorClock(start_time, self.time_scale)
        """The device clock (it leaves out the time this process was not scheduled)."""
        self._closed = False

    def now(self) -> float:
        """Device time in seconds."""
        return self.clock.now()

    def _send(self, messages: list[Message]) -> None:
        if not messages:
            return
        chunks: list[bytes] = []
        faults = self.faults
        for msg in messages:
            frame = encode_message(msg, self.version)
            self.frames_sent += 1
            if faults.garbage_every and self.frames_sent % faults.garbage_every == 0:
                junk = self._rng.integers(1, 256, int(self._rng.integers(1, 21)), dtype=np.uint8)
                chunks.append(self._fault(junk.tobytes() + b"\x00", corrupted=False)[0])
                self.garbage_sent += len(junk)
            corrupted = False
            if isinstance(msg, Samples):
                self.blocks_sent += 1
            if (faults.corrupt_every and isinstance(msg, Samples)
                    and self.blocks_sent % faults.corrupt_every == 0):
                buf = bytearray(frame)
                i = len(buf) // 2
                flipped = buf[i] ^ 0x5A
                buf[i] = flipped if flipped else buf[i] ^ 0xA5
                frame = bytes(buf)
                corrupted = True
                self.frames_corrupted += 1
                self.corrupted.append(type(msg).__name__)
            frame, damaged = self._fault(frame, corrupted)
            self.frames_damaged += damaged
            if faults.active:
                self._account(msg, damaged)
            chunks.append(frame)
        data = memoryview(b"".join(chunks))
        while data:
            _, ready, _ = select.select([], [self._master], [], 1.0)
            if not ready:  # nobody has read for a second: drop, as a full TX buffer would
                self.bytes_dropped += len(data)
                if self._report is not None:
                    self._report.bytes_unsent += len(data)
                break
            written = os.write(self._master, data)
            data = data[written:]
        report = self._report
        if report is not None and report.reason:
            self._report = None
            if self.on_experiment is not None:
                self.on_experiment(report)

    def _fault(self, frame: bytes, corrupted: bool) -> tuple[bytes, bool]:
        """Apply the random byte faults to one frame; whether it cannot arrive intact."""
        before = self._delimiter_lost
        frame, body_hit, self._delimiter_lost = self.byte_faults.apply(frame)
        return frame, corrupted or body_hit or self._delimiter_lost or before

    def _account(self, msg: Message, damaged: bool) -> None:
        """Count what the faults did to ``msg`` in the experiment's report."""
        if isinstance(msg, Ack) and msg.acked == MessageType.RUN:
            self._report = ExperimentLinkReport(ack_damaged=int(damaged))
            self._digest = SampleDigest()
            self._faults_at_start = self._fault_counts()
        report = self._report
        if report is None:
            return
        report.frames_sent += 1
        report.frames_damaged += int(damaged)
        if isinstance(msg, Samples):
            n = len(msg.u)
            report.experiment_id = msg.experiment_id
            report.blocks_sent += 1
            report.samples_sent += n
            if damaged:
                self.blocks_damaged += 1
                report.blocks_damaged += 1
                report.samples_damaged += n
            else:
                self._digest.update(msg.seq, msg.k0, msg.t0_us, msg.u, msg.dcount)
        elif isinstance(msg, Done):
            report.experiment_id = msg.experiment_id
            report.done_damaged = int(damaged)
            try:
                report.reason = DoneReason(msg.reason).name.lower()
            except ValueError:
                report.reason = f"reason-{msg.reason}"
            now = self._fault_counts()
            report.bytes_dropped, report.bytes_duplicated, report.bytes_corrupted = (
                a - b for a, b in zip(now, self._faults_at_start, strict=True))
            report.digest = self._digest.hexdigest()

    def _fault_counts(self) -> tuple[int, int, int]:
        b = self.byte_faults
        return b.dropped, b.duplicated, b.corrupted + self.frames_corrupted

    def serve_forever(self, stop: threading.Event | None = None) -> None:
        """Serve until ``stop`` is set, the process is killed, or the device disconnects."""
        device, clock = self.device, self.clock
        try:
            while not (stop is not None and stop.is_set()) and not device.disconnected:
                nxt = device.next_event_time()
                wait = _MAX_WAIT if nxt is None else min(max(clock.wall_until(nxt), 0.0),
                                                         _MAX_WAIT)
                readable, _, _ = clock.wait([self._master], [], wait)
                if readable:
                    try:
                        data = os.read(self._master, 4096)
                    except OSError:  # no host has the slave open right now
                        data = b""
                    if data:
                        before = self.decoder.counters.crc_errors
                        payloads = self.decoder.feed(data)
                        for _ in range(self.decoder.counters.crc_errors - before):
                            self._send(device.receive_bad_crc(self.now()))
                        for payload in payloads:
                            self._send(device.receive_payload(payload, self.now()))
                self._send(device.poll(self.now()))
        finally:
            if device.disconnected:
                self.close()

    def close(self) -> None:
        """Close both sides of the pty: a host that has it open sees the device vanish."""
        if self._closed:
            return
        self._closed = True
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> PtyDeviceServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
