"""Serve an :class:`~motorid.emulator.device.EmulatedDevice` on a pseudo-terminal.

The server owns the master side of an ``os.openpty()`` pair and hands out the slave path
(:attr:`PtyDeviceServer.path`), which the host opens like a USB serial port. Host bytes go
through a :class:`~motorid.protocol.frames.StreamDecoder` into the device; the device's
messages are framed and written back, paced to the device clock (wall clock × ``time_scale``).
Framing and layouts are those of the device's protocol version: a version-2 device answers a
frame framed as version 1 (a HELLO(1) from a host still looking for its version) with
``NACK(0, BAD_CRC)``, as a real one does.

Byte-level faults live here (:class:`LinkFaults`): corrupting a byte of every Nth block,
inserting garbage (ended by a delimiter) before every Nth frame.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from dataclasses import dataclass

import numpy as np

from motorid.emulator.device import EmulatedDevice
from motorid.protocol.frames import StreamDecoder, encode_message
from motorid.protocol.messages import Message, Samples

__all__ = ["LinkFaults", "PtyDeviceServer"]

_MAX_WAIT = 0.05


@dataclass(frozen=True)
class LinkFaults:
    """Byte-level faults of the emulated serial link.

    Parameters
    ----------
    corrupt_every : int, optional
        Flip one byte (never into 0x00) in every Nth SAMPLES frame the device sends (the
        block is lost; the other messages pass, so the run goes on).
    garbage_every : int, optional
        Before every Nth frame, send 1..20 random bytes followed by a 0x00 delimiter.
    seed : int
        Seed of the fault generator.
    """

    corrupt_every: int | None = None
    garbage_every: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("corrupt_every", "garbage_every"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be ≥ 1, got {value}")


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

    Attributes
    ----------
    path : str
        The slave side to open with pyserial (``/dev/pts/N``).
    """

    def __init__(self, device: EmulatedDevice, faults: LinkFaults | None = None,
                 time_scale: float | None = None, start_time: float = 0.0) -> None:
        self.device = device
        self.faults = faults or LinkFaults()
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
        self._t0 = time.monotonic()
        self._start_time = float(start_time)
        self._closed = False

    def now(self) -> float:
        """Device time in seconds."""
        return self._start_time + (time.monotonic() - self._t0) * self.time_scale

    def _wall_until(self, device_time: float) -> float:
        return (device_time - self.now()) / self.time_scale

    def _send(self, messages: list[Message]) -> None:
        if not messages:
            return
        chunks = []
        faults = self.faults
        for msg in messages:
            frame = encode_message(msg, self.version)
            self.frames_sent += 1
            if faults.garbage_every and self.frames_sent % faults.garbage_every == 0:
                junk = self._rng.integers(1, 256, int(self._rng.integers(1, 21)), dtype=np.uint8)
                chunks.append(junk.tobytes() + b"\x00")
                self.garbage_sent += len(junk)
            if isinstance(msg, Samples):
                self.blocks_sent += 1
            if (faults.corrupt_every and isinstance(msg, Samples)
                    and self.blocks_sent % faults.corrupt_every == 0):
                buf = bytearray(frame)
                i = len(buf) // 2
                flipped = buf[i] ^ 0x5A
                buf[i] = flipped if flipped else buf[i] ^ 0xA5
                frame = bytes(buf)
                self.frames_corrupted += 1
                self.corrupted.append(type(msg).__name__)
            chunks.append(frame)
        data = memoryview(b"".join(chunks))
        while data:
            _, ready, _ = select.select([], [self._master], [], 1.0)
            if not ready:  # nobody has read for a second: drop, as a full TX buffer would
                self.bytes_dropped += len(data)
                return
            written = os.write(self._master, data)
            data = data[written:]

    def serve_forever(self, stop: threading.Event | None = None) -> None:
        """Serve until ``stop`` is set, the process is killed, or the device disconnects."""
        device = self.device
        try:
            while not (stop is not None and stop.is_set()) and not device.disconnected:
                nxt = device.next_event_time()
                wait = _MAX_WAIT if nxt is None else min(max(self._wall_until(nxt), 0.0),
                                                         _MAX_WAIT)
                readable, _, _ = select.select([self._master], [], [], wait)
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
