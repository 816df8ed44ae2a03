"""The protocol v1 test vectors (tests/vectors/) against the framing and message codecs."""

from __future__ import annotations

import binascii
from pathlib import Path

import pytest

from motorid.protocol.frames import StreamDecoder, crc16, decode_frame, encode_frame
from motorid.protocol.messages import (
    MessageType,
    decode_device_message,
    decode_host_message,
)
from motorid.protocol.vectors import crc_text, frame_vectors, frames_text, main

VECTORS = Path(__file__).parent / "vectors"
HOST_TYPES = {MessageType.HELLO, MessageType.RUN, MessageType.STOP}


def _lines(name: str) -> list[list[str]]:
    text = (VECTORS / name).read_text()
    return [line.split() for line in text.splitlines() if line and not line.startswith("#")]


FRAME_LINES = _lines("frames.txt")
CRC_LINES = _lines("crc.txt")


def test_vector_files_cover_every_message_type():
    types = {bytes.fromhex(p)[0] for _, p, _ in FRAME_LINES}
    assert types == {int(t) for t in MessageType}
    assert len(FRAME_LINES) == 18
    assert len(CRC_LINES) == 5


@pytest.mark.parametrize(("name", "payload_hex", "frame_hex"), FRAME_LINES,
                         ids=[line[0] for line in FRAME_LINES])
def test_frame_vector(name, payload_hex, frame_hex):
    payload, frame = bytes.fromhex(payload_hex), bytes.fromhex(frame_hex)
    assert encode_frame(payload) == frame
    assert frame.endswith(b"\x00") and b"\x00" not in frame[:-1]
    assert decode_frame(frame[:-1]) == payload
    decoder = StreamDecoder()
    assert decoder.feed(frame) == [payload]
    assert decoder.counters.frames == 1 and decoder.counters.resyncs == 0
    # the payload decodes as the message its name says and packs back to the same bytes
    host = payload[0] in HOST_TYPES or name == "heartbeat_host"
    msg = (decode_host_message if host else decode_device_message)(payload)
    assert msg.pack() == payload
    assert type(msg).__name__.lower().replace("device", "") in name.replace("_", "")


@pytest.mark.parametrize(("data_hex", "crc_hex"), CRC_LINES, ids=[c for _, c in CRC_LINES])
def test_crc_vector(data_hex, crc_hex):
    data = b"" if data_hex == "-" else bytes.fromhex(data_hex)
    assert crc16(data) == int(crc_hex, 16) == binascii.crc_hqx(data, 0)


def test_crc_check_value_of_the_standard():
    assert crc16(b"123456789") == 0x31C3


def test_generator_reproduces_the_files_byte_for_byte(tmp_path):
    assert frames_text() == (VECTORS / "frames.txt").read_text()
    assert crc_text() == (VECTORS / "crc.txt").read_text()
    assert main(["--dir", str(tmp_path)]) == 0
    assert (tmp_path / "frames.txt").read_bytes() == (VECTORS / "frames.txt").read_bytes()
    assert (tmp_path / "crc.txt").read_bytes() == (VECTORS / "crc.txt").read_bytes()
    assert main(["--check"]) == 0


def test_check_mode_reports_a_changed_file(tmp_path, capsys):
    main(["--dir", str(tmp_path)])
    path = tmp_path / "frames.txt"
    path.write_text(path.read_text().replace("hello 0101", "hello 0102"))
    assert main(["--check", "--dir", str(tmp_path)]) == 1
    assert "frames.txt differs" in capsys.readouterr().err


def test_vector_names_are_unique():
    names = [name for name, _ in frame_vectors()]
    assert len(names) == len(set(names))
