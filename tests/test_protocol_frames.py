"""COBS + CRC-16 framing and the stream decoder: round trips, bad input, resynchronisation.

The properties are checked on version 2's framing (CRC init 0xFFFF), the one a v2 link uses;
version 1's weakness (a frame of zeros corrupted into a valid one) is shown as such."""

from __future__ import annotations

import numpy as np
import pytest
from cobs import cobs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from motorid.protocol import frames
from motorid.protocol.frames import MAX_FRAME, FrameError
from motorid.protocol.messages import (
    MAX_PAYLOAD,
    ProtocolError,
    Samples,
    decode_device_message,
)

SETTINGS = settings(derandomize=True, max_examples=300, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])
payloads = st.binary(min_size=1, max_size=MAX_PAYLOAD)
V = 2


def encode_frame(payload: bytes) -> bytes:
    return frames.encode_frame(payload, V)


def decode_frame(frame: bytes) -> bytes:
    return frames.decode_frame(frame, V)


def encode_message(msg) -> bytes:
    return frames.encode_message(msg, V)


def StreamDecoder() -> frames.StreamDecoder:  # noqa: N802 - stands for the class
    return frames.StreamDecoder(versions=V)


@SETTINGS
@given(st.lists(payloads, min_size=1, max_size=8), st.data())
def test_any_chunking_of_a_stream_gives_back_every_payload(items, data):
    stream = b"".join(encode_frame(p) for p in items)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=6)))
    decoder = StreamDecoder()
    out = []
    for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        out += decoder.feed(stream[a:b])
    assert out == items
    assert decoder.counters.frames == len(items)
    assert decoder.counters.resyncs == 0 and decoder.pending == 0


@SETTINGS
@given(st.binary(max_size=2000))
def test_random_bytes_never_raise_and_are_accounted_for(noise):
    decoder = StreamDecoder()
    out = decoder.feed(noise)
    c = decoder.counters
    discarded = c.crc_errors + c.cobs_errors + c.oversize
    assert c.resyncs == discarded
    assert c.frames == len(out)
    # every byte is a delimiter, part of an accepted frame, discarded, or still pending
    accepted = sum(len(encode_frame(p)) - 1 for p in out)
    assert c.garbage_bytes + accepted + decoder.pending + noise.count(0) == len(noise)
    for p in out:  # anything accepted carries a correct CRC (a 1 in 65536 accident)
        assert encode_frame(p)[:-1] in noise


@SETTINGS
@given(payloads, st.binary(max_size=300), payloads)
def test_resync_at_the_next_delimiter_after_garbage(first, garbage, second):
    stream = encode_frame(first) + garbage + b"\x00" + encode_frame(second)
    decoder = StreamDecoder()
    out = decoder.feed(stream)
    assert out[0] == first and out[-1] == second


@SETTINGS
@given(payloads, st.data())
def test_a_mutated_frame_is_never_accepted(payload, data):
    frame = bytearray(encode_frame(payload))
    body = len(frame) - 1
    # flip 1 to 3 bits (CRC-16 catches every error of up to 3 bits in frames this short)
    positions = data.draw(st.lists(st.integers(0, body * 8 - 1), min_size=1, max_size=3,
                                   unique=True))
    for bit in positions:
        frame[bit // 8] ^= 1 << (bit % 8)
    decoder = StreamDecoder()
    out = decoder.feed(bytes(frame) + encode_frame(b"\x42next"))
    assert out[-1] == b"\x42next"
    assert all(p == b"\x42next" for p in out), "a corrupted frame was accepted"
    c = decoder.counters
    assert c.crc_errors + c.cobs_errors + c.oversize >= 1


@SETTINGS
@given(payloads, st.integers(0, 255), st.data())
def test_a_replaced_byte_is_never_accepted(payload, value, data):
    frame = bytearray(encode_frame(payload))
    i = data.draw(st.integers(0, len(frame) - 2))
    if frame[i] == value:
        return
    frame[i] = value
    out = StreamDecoder().feed(bytes(frame) + encode_frame(b"\x10ok"))
    assert all(p == b"\x10ok" for p in out), "a corrupted frame was accepted"
    assert out[-1] == b"\x10ok"


def test_truncated_frame_is_counted_and_the_next_one_decodes():
    good = encode_frame(b"\x04")
    decoder = StreamDecoder()
    out = decoder.feed(good[:-3] + b"\x00" + good)
    assert out == [b"\x04"]
    assert decoder.counters.crc_errors + decoder.counters.cobs_errors == 1
    assert decoder.counters.garbage_bytes == len(good) - 3


def test_oversize_run_without_delimiter_is_dropped_once():
    decoder = StreamDecoder()
    for _ in range(10):  # 1,000 bytes with no 0x00, in chunks
        assert decoder.feed(b"\x7f" * 100) == []
    assert decoder.pending <= 1000
    out = decoder.feed(b"\x00" + encode_frame(b"\x05"))
    assert out == [b"\x05"]
    assert decoder.counters.oversize == 1
    assert decoder.counters.garbage_bytes == 1000
    assert decoder.counters.resyncs == 1


def test_frame_longer_than_the_limit_in_one_chunk_is_oversize():
    decoder = StreamDecoder()
    assert decoder.feed(b"\x01" * (MAX_FRAME + 1) + b"\x00") == []
    assert decoder.counters.oversize == 1


def test_empty_frames_are_ignored_without_counting():
    decoder = StreamDecoder()
    assert decoder.feed(b"\x00\x00" + encode_frame(b"\x04") + b"\x00") == [b"\x04"]
    assert decoder.counters.resyncs == 0 and decoder.counters.garbage_bytes == 0


def test_largest_payload_fits_the_frame_limit():
    frame = encode_frame(bytes(range(1, 251)))
    assert len(frame) - 1 <= MAX_FRAME
    assert decode_frame(frame[:-1]) == bytes(range(1, 251))


@pytest.mark.parametrize("size", [0, MAX_PAYLOAD + 1])
def test_encode_refuses_payloads_of_bad_size(size):
    with pytest.raises(FrameError, match=f"1..{MAX_PAYLOAD} bytes"):
        encode_frame(bytes(size))


def test_decode_frame_names_the_failure():
    frame = bytearray(encode_frame(b"\x04\x01\x02")[:-1])
    frame[2] ^= 0x10
    with pytest.raises(FrameError, match="CRC mismatch"):
        decode_frame(bytes(frame))
    with pytest.raises(FrameError, match=r"CRC mismatch \(protocol v1 framing\)"):
        frames.decode_frame(frames.encode_frame(b"\x04", 2)[:-1], 1)
    with pytest.raises(FrameError, match="fewer than 3"):
        decode_frame(b"\x02\x07")


def test_samples_block_round_trip_through_the_decoder():
    rng = np.random.default_rng(7)
    msg = Samples(9, 4, 123456, 128, rng.integers(-255, 256, 32).astype(np.int16),
                  rng.integers(-32768, 32768, 32).astype(np.int16))
    out = StreamDecoder().feed(encode_message(msg))
    assert decode_device_message(out[0], V) == msg


@SETTINGS
@given(st.binary(min_size=1, max_size=64))
def test_decoding_an_arbitrary_payload_raises_only_protocol_error(payload):
    try:
        decode_device_message(payload)
    except ProtocolError:
        pass


def test_v1_framing_takes_a_frame_of_zeros_with_one_bit_flipped():
    # the defect of CRC-16/XMODEM's zero start (issue 12, item 13), the very case a random
    # search finds: payload 00 00 has CRC 0000, its frame is 01 01 01 01 01 00; one flipped
    # bit turns the first code byte into a delimiter, and what follows is a "valid" frame
    frame = bytearray(frames.encode_frame(b"\x00\x00", 1))
    assert bytes(frame) == bytes.fromhex("010101010100")
    frame[0] ^= 0x01
    assert frames.StreamDecoder(versions=1).feed(bytes(frame)) == [b"\x00"]
    # in version 2 the same corruption is a CRC error
    frame2 = bytearray(frames.encode_frame(b"\x00\x00", 2))
    frame2[0] ^= 0x01
    decoder = frames.StreamDecoder(versions=2)
    assert decoder.feed(bytes(frame2)) == [] and decoder.counters.crc_errors == 1


@SETTINGS
@given(st.binary(min_size=1, max_size=MAX_PAYLOAD - 8), st.integers(1, 8))
def test_v2_framing_rejects_zeros_prepended_to_any_payload(payload, zeros):
    body = b"\x00" * zeros + payload
    crc = frames.frame_crc(payload, 2)
    frame = cobs.encode(body + bytes((crc & 0xFF, crc >> 8))) + b"\x00"
    decoder = frames.StreamDecoder(versions=2)
    assert decoder.feed(frame) == []
    assert decoder.counters.crc_errors == 1
    # where version 1 takes it whenever the payload's own CRC is reused
    crc1 = frames.frame_crc(payload, 1)
    frame1 = cobs.encode(body + bytes((crc1 & 0xFF, crc1 >> 8))) + b"\x00"
    assert frames.StreamDecoder(versions=1).feed(frame1) == [body]
