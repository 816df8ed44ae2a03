"""Serial framing of the motorid protocol: COBS over (payload + CRC-16), 0x00 delimiter.

``frame = COBS(payload || crc16_le(payload)) || 0x00`` with CRC-16/XMODEM (polynomial
0x1021, initial value 0). COBS is the ``cobs`` package's C codec; the CRC is
:func:`binascii.crc_hqx`. :class:`StreamDecoder` turns a byte stream into payloads, a whole
chunk at a time, and counts every frame it discards.

>>> encode_frame(bytes([0x04])).hex()
'0404844000'
>>> StreamDecoder().feed(bytes.fromhex("0404844000"))
[b'\\x04']
"""

from __future__ import annotations

import binascii
from dataclasses import asdict, dataclass

from cobs import cobs

from motorid.protocol.messages import MAX_PAYLOAD, Message

__all__ = [
    "MAX_FRAME",
    "FrameError",
    "crc16",
    "encode_frame",
    "encode_message",
    "decode_frame",
    "DecoderCounters",
    "StreamDecoder",
]

MAX_FRAME = 256
"""Longest encoded frame (bytes before the delimiter) a receiver accepts."""

_MIN_DECODED = 3  # a type byte and the two CRC bytes


class FrameError(ValueError):
    """A frame that fails COBS decoding, its CRC, or the length limits."""


def crc16(data: bytes) -> int:
    """CRC-16/XMODEM of ``data`` (poly 0x1021, init 0; ``crc16(b"123456789") == 0x31C3``)."""
    return binascii.crc_hqx(data, 0)


def encode_frame(payload: bytes) -> bytes:
    """Frame one payload: COBS over payload and little-endian CRC, then the 0x00 delimiter.

    Raises
    ------
    FrameError
        Empty payload or one longer than :data:`~motorid.protocol.messages.MAX_PAYLOAD`.
    """
    if not 0 < len(payload) <= MAX_PAYLOAD:
        raise FrameError(f"payload must be 1..{MAX_PAYLOAD} bytes, got {len(payload)}")
    crc = binascii.crc_hqx(payload, 0)
    return cobs.encode(bytes(payload) + bytes((crc & 0xFF, crc >> 8))) + b"\x00"


def encode_message(msg: Message) -> bytes:
    """Frame one message (``encode_frame(msg.pack())``)."""
    return encode_frame(msg.pack())


def decode_frame(frame: bytes) -> bytes:
    """The payload of one frame, given without its delimiter.

    Raises
    ------
    FrameError
        Oversize, COBS error, shorter than 3 decoded bytes, or CRC mismatch.
    """
    if len(frame) > MAX_FRAME:
        raise FrameError(f"frame of {len(frame)} bytes is longer than {MAX_FRAME}")
    try:
        body = cobs.decode(frame)
    except cobs.DecodeError as err:
        raise FrameError(f"COBS decoding failed: {err}") from None
    if len(body) < _MIN_DECODED:
        raise FrameError(f"frame decodes to {len(body)} bytes, fewer than {_MIN_DECODED}")
    payload = body[:-2]
    if binascii.crc_hqx(payload, 0) != int.from_bytes(body[-2:], "little"):
        raise FrameError("CRC mismatch")
    return payload


@dataclass
class DecoderCounters:
    """What a :class:`StreamDecoder` accepted and discarded, cumulative.

    ``frames`` valid frames; ``crc_errors`` frames whose CRC failed (or too short to hold
    one); ``cobs_errors`` frames that are not valid COBS; ``oversize`` frames longer than
    :data:`MAX_FRAME`; ``resyncs`` times the decoder discarded bytes and restarted at the
    next delimiter (one per discarded frame); ``garbage_bytes`` bytes discarded.
    """

    frames: int = 0
    crc_errors: int = 0
    cobs_errors: int = 0
    oversize: int = 0
    resyncs: int = 0
    garbage_bytes: int = 0

    def to_dict(self) -> dict[str, int]:
        """A JSON-ready dict."""
        return asdict(self)


class StreamDecoder:
    """Bytes in, payloads out: split on 0x00, COBS-decode, check the CRC, count failures.

    Feed it any chunks of the stream; a frame split across chunks is joined. Never raises
    on bad input: a bad frame is counted and the decoder resynchronises at the next 0x00.
    Empty frames (consecutive delimiters) are ignored silently.

    Parameters
    ----------
    max_frame : int
        Longest encoded frame accepted.
    """

    def __init__(self, max_frame: int = MAX_FRAME) -> None:
        self.max_frame = int(max_frame)
        self.counters = DecoderCounters()
        self._pending = b""
        self._overflow = 0  # bytes dropped from an over-long pending frame

    def feed(self, data: bytes) -> list[bytes]:
        """Decode the complete frames in ``pending + data``; keep the unfinished tail."""
        parts = bytes(data).split(b"\x00")
        if self._pending:
            parts[0] = self._pending + parts[0]
        tail = parts.pop()
        out: list[bytes] = []
        if parts:
            c = self.counters
            if self._overflow:
                c.oversize += 1
                c.resyncs += 1
                c.garbage_bytes += self._overflow + len(parts[0])
                self._overflow = 0
                parts[0] = b""
            decode, crc, max_frame = cobs.decode, binascii.crc_hqx, self.max_frame
            append = out.append
            for part in parts:
                if not part:
                    continue
                if len(part) > max_frame:
                    c.oversize += 1
                elif (body := self._cobs(part, decode)) is None:
                    c.cobs_errors += 1
                elif len(body) >= _MIN_DECODED and crc(payload := body[:-2], 0) == (
                        body[-2] | body[-1] << 8):
                    append(payload)
                    continue
                else:
                    c.crc_errors += 1
                c.resyncs += 1
                c.garbage_bytes += len(part)
            c.frames += len(out)
        if len(tail) > self.max_frame:
            self._overflow += len(tail)
            tail = b""
        self._pending = tail
        return out

    @staticmethod
    def _cobs(part: bytes, decode) -> bytes | None:
        try:
            return decode(part)
        except cobs.DecodeError:
            return None

    @property
    def pending(self) -> int:
        """Bytes of an unfinished frame held for the next :meth:`feed`."""
        return len(self._pending) + self._overflow

    def reset(self) -> None:
        """Forget the unfinished frame (after the port's input was flushed)."""
        self._pending = b""
        self._overflow = 0
