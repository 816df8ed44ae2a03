"""Serial framing of the motorid protocol: COBS over (payload + CRC-16), 0x00 delimiter.

``frame = COBS(payload || crc16_le(payload, init)) || 0x00``, polynomial 0x1021, no
reflection, no final XOR, and an initial value tied to the protocol version: 0x0000 in
version 1 (CRC-16/XMODEM), 0xFFFF in version 2 and later (CRC-16/CCITT-FALSE). With an
initial value of 0 a frame with zero bytes prepended to its payload keeps a valid CRC; with
0xFFFF every prepended zero changes it, so version-2 framing rejects such a frame by itself.
COBS is the ``cobs`` package's C codec; the CRC is :func:`binascii.crc_hqx`.
:class:`StreamDecoder` turns a byte stream into payloads, a whole chunk at a time, and
counts every frame it discards; until the version is known it accepts either CRC and tells
which one a frame passed.

``version`` defaults to 1 (:data:`~motorid.protocol.messages.LEGACY_VERSION`) for callers
written before version 2; the host passes the version it negotiated.

>>> encode_frame(bytes([0x04])).hex()
'0404844000'
>>> encode_frame(bytes([0x04]), version=2).hex()
'040474a100'
>>> StreamDecoder(versions=(2, 1)).feed_versioned(bytes.fromhex("040474a100"))
[(2, b'\\x04')]
"""

from __future__ import annotations

import binascii
from collections.abc import Iterable
from dataclasses import asdict, dataclass

from cobs import cobs

from motorid.protocol.messages import LEGACY_VERSION, MAX_PAYLOAD, Message

__all__ = [
    "MAX_FRAME",
    "CRC_INIT",
    "FrameError",
    "crc16",
    "crc_init",
    "frame_crc",
    "encode_frame",
    "encode_message",
    "decode_frame",
    "DecoderCounters",
    "StreamDecoder",
]

MAX_FRAME = 256
"""Longest encoded frame (bytes before the delimiter) a receiver accepts."""

CRC_INIT = {1: 0x0000, 2: 0xFFFF}
"""Initial CRC value of each protocol version (0xFFFF for version 2 and later)."""

_MIN_DECODED = 3  # a type byte and the two CRC bytes


class FrameError(ValueError):
    """A frame that fails COBS decoding, its CRC, or the length limits."""


def crc_init(version: int) -> int:
    """The CRC's initial value in protocol ``version``."""
    if version < 1:
        raise ValueError(f"protocol version {version!r} has no framing")
    return CRC_INIT.get(version, 0xFFFF)


def crc16(data: bytes) -> int:
    """CRC-16/XMODEM of ``data`` (poly 0x1021, init 0; ``crc16(b"123456789") == 0x31C3``),
    the CRC of protocol version 1."""
    return binascii.crc_hqx(data, 0)


def frame_crc(data: bytes, version: int = LEGACY_VERSION) -> int:
    """The frame CRC of ``data`` in protocol ``version``: CRC-16/XMODEM in version 1,
    CRC-16/CCITT-FALSE (init 0xFFFF; check value 0x29B1) in version 2."""
    return binascii.crc_hqx(data, crc_init(version))


def encode_frame(payload: bytes, version: int = LEGACY_VERSION) -> bytes:
    """Frame one payload: COBS over payload and little-endian CRC, then the 0x00 delimiter.

    Raises
    ------
    FrameError
        Empty payload or one longer than :data:`~motorid.protocol.messages.MAX_PAYLOAD`.
    """
    if not 0 < len(payload) <= MAX_PAYLOAD:
        raise FrameError(f"payload must be 1..{MAX_PAYLOAD} bytes, got {len(payload)}")
    crc = binascii.crc_hqx(payload, crc_init(version))
    return cobs.encode(bytes(payload) + bytes((crc & 0xFF, crc >> 8))) + b"\x00"


def encode_message(msg: Message, version: int = LEGACY_VERSION) -> bytes:
    """Frame one message in protocol ``version`` (``encode_frame(msg.pack(version))``)."""
    return encode_frame(msg.pack(version), version)


def decode_frame(frame: bytes, version: int = LEGACY_VERSION) -> bytes:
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
    if binascii.crc_hqx(payload, crc_init(version)) != int.from_bytes(body[-2:], "little"):
        raise FrameError(f"CRC mismatch (protocol v{version} framing)")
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
    versions : int or iterable of int
        Protocol versions whose framing (CRC initial value) is accepted. With more than one,
        :meth:`feed_versioned` says which a frame passed (a frame never passes two: the CRCs
        of one payload under 0x0000 and 0xFFFF differ for every length); :meth:`accept`
        then narrows the decoder to the version negotiated.
    """

    def __init__(self, max_frame: int = MAX_FRAME,
                 versions: int | Iterable[int] = LEGACY_VERSION) -> None:
        self.max_frame = int(max_frame)
        self.counters = DecoderCounters()
        self._pending = b""
        self._overflow = 0  # bytes dropped from an over-long pending frame
        self.accept(versions)

    @property
    def versions(self) -> tuple[int, ...]:
        """The protocol versions whose framing this decoder accepts, in order of trial."""
        return self._versions

    def accept(self, versions: int | Iterable[int]) -> None:
        """Accept only the framing of ``versions`` from now on."""
        vs = (versions,) if isinstance(versions, int) else tuple(versions)
        if not vs:
            raise ValueError("a decoder needs at least one protocol version")
        self._inits = tuple(crc_init(v) for v in vs)
        self._versions = vs

    def feed(self, data: bytes) -> list[bytes]:
        """Decode the complete frames in ``pending + data``; keep the unfinished tail."""
        return self._feed(data, None)

    def feed_versioned(self, data: bytes) -> list[tuple[int, bytes]]:
        """Like :meth:`feed`, each payload with the protocol version whose CRC it passed."""
        out: list[tuple[int, bytes]] = []
        self._feed(data, out)
        return out

    def _feed(self, data: bytes, tagged: list[tuple[int, bytes]] | None) -> list[bytes]:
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
            inits = self._inits
            init = inits[0]
            single = len(inits) == 1 and tagged is None
            for part in parts:
                if not part:
                    continue
                if len(part) > max_frame:
                    c.oversize += 1
                elif (body := self._cobs(part, decode)) is None:
                    c.cobs_errors += 1
                elif len(body) < _MIN_DECODED:
                    c.crc_errors += 1
                elif single:
                    if crc(payload := body[:-2], init) == (body[-2] | body[-1] << 8):
                        append(payload)
                        continue
                    c.crc_errors += 1
                else:
                    payload, want = body[:-2], body[-2] | body[-1] << 8
                    for version, value in zip(self._versions, inits, strict=True):
                        if crc(payload, value) == want:
                            append(payload)
                            if tagged is not None:
                                tagged.append((version, payload))
                            break
                    else:
                        c.crc_errors += 1
                        c.resyncs += 1
                        c.garbage_bytes += len(part)
                    continue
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
