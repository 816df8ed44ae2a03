"""The protocol test vectors (tests/vectors/) against the codecs, the excitations and the
speed loop: the files the firmware's C tests read too, read here line by line."""

from __future__ import annotations

import binascii
from pathlib import Path

import numpy as np
import pytest

from motorid.protocol.excitation import excitation_values
from motorid.protocol.frames import (
    FrameError,
    StreamDecoder,
    crc16,
    decode_frame,
    encode_frame,
    frame_crc,
)
from motorid.protocol.messages import (
    HOST_TYPES,
    ExcitationKind,
    MessageType,
    ProtocolError,
    Run,
    decode_device_message,
    decode_host_message,
)
from motorid.protocol.vectors import (
    FILES,
    crc_text,
    frame_vectors,
    frame_vectors_v2,
    frames_text,
    main,
)
from motorid.signals import PRBS, PRBS_TAPS, Ramp, Square, Step, volts_to_duty
from motorid.speed_loop import SpeedLoop, SpeedLoopGains

VECTORS = Path(__file__).parent / "vectors"


def _lines(name: str) -> list[list[str]]:
    text = (VECTORS / name).read_text()
    return [line.split() for line in text.splitlines() if line and not line.startswith("#")]


FRAME_LINES = {1: _lines("frames.txt"), 2: _lines("frames-v2.txt")}
CRC_LINES = {1: _lines("crc.txt"), 2: _lines("crc-v2.txt")}
REJECT_LINES = _lines("framing-v2-rejects.txt")
EXCITATION_LINES = _lines("excitation-v2.txt")
LOOP_LINES = _lines("speed-loop-v2.txt")
FRAME_CASES = [(v, *line) for v in (1, 2) for line in FRAME_LINES[v]]


def _is_host(name: str, payload: bytes, version: int) -> bool:
    """Whether a vector is a host message (HEARTBEAT's type serves both directions)."""
    if payload[0] == MessageType.HEARTBEAT:
        return name == "heartbeat_host"
    return payload[0] in HOST_TYPES[version]


def test_every_vector_file_is_documented_and_generated():
    assert sorted(p.name for p in VECTORS.glob("*.txt")) == sorted(FILES)
    for name in FILES:
        head = (VECTORS / name).read_text().splitlines()[0]
        assert head.startswith("# ") and len(head) > 20, f"{name} has no header comment"


def test_vector_files_cover_every_message_type_of_each_version():
    v1 = {bytes.fromhex(p)[0] for _, p, _ in FRAME_LINES[1]}
    v2 = {bytes.fromhex(p)[0] for _, p, _ in FRAME_LINES[2]}
    assert v1 == {int(t) for t in MessageType} - {MessageType.SETPOINTS, MessageType.CONTROL}
    assert v2 == {int(t) for t in MessageType}
    # the v1 files are the ones the v1 firmware's host tests count
    assert len(FRAME_LINES[1]) == 18 and len(CRC_LINES[1]) == 5


@pytest.mark.parametrize(("version", "name", "payload_hex", "frame_hex"), FRAME_CASES,
                         ids=[f"v{v}-{name}" for v, name, _, _ in FRAME_CASES])
def test_frame_vector(version, name, payload_hex, frame_hex):
    payload, frame = bytes.fromhex(payload_hex), bytes.fromhex(frame_hex)
    assert encode_frame(payload, version) == frame
    assert frame.endswith(b"\x00") and b"\x00" not in frame[:-1]
    assert decode_frame(frame[:-1], version) == payload
    decoder = StreamDecoder(versions=version)
    assert decoder.feed(frame) == [payload]
    assert decoder.counters.frames == 1 and decoder.counters.resyncs == 0
    # a frame is valid in one version's framing only
    other = 3 - version
    with pytest.raises(FrameError, match="CRC mismatch"):
        decode_frame(frame[:-1], other)
    assert StreamDecoder(versions=(2, 1)).feed_versioned(frame) == [(version, payload)]
    # the payload decodes as the message its name says and packs back to the same bytes
    host = _is_host(name, payload, version)
    msg = (decode_host_message if host else decode_device_message)(payload, version)
    assert msg.pack(version) == payload
    assert type(msg).__name__.lower().replace("device", "") in name.replace("_", "")


def test_v2_vectors_decode_with_the_fields_they_name():
    by_name = dict(frame_vectors_v2())
    for name, payload_hex, _ in FRAME_LINES[2]:
        payload = bytes.fromhex(payload_hex)
        host = _is_host(name, payload, 2)
        msg = (decode_host_message if host else decode_device_message)(payload, 2)
        assert msg == by_name[name], name


@pytest.mark.parametrize("version", [1, 2])
def test_crc_vectors(version):
    init = {1: 0x0000, 2: 0xFFFF}[version]
    for data_hex, crc_hex in CRC_LINES[version]:
        data = b"" if data_hex == "-" else bytes.fromhex(data_hex)
        assert frame_crc(data, version) == int(crc_hex, 16) == binascii.crc_hqx(data, init)


def test_crc_check_values_of_the_standards():
    assert crc16(b"123456789") == frame_crc(b"123456789", 1) == 0x31C3   # CRC-16/XMODEM
    assert frame_crc(b"123456789", 2) == 0x29B1                            # CCITT-FALSE
    assert ["313233343536373839", "29b1"] in CRC_LINES[2]


def test_the_two_initial_values_never_agree_so_a_frame_names_its_version():
    rng = np.random.default_rng(12)
    for length in range(1, 251):
        payload = rng.integers(0, 256, length, dtype=np.uint8).tobytes()
        assert frame_crc(payload, 1) != frame_crc(payload, 2), length


def test_leading_zero_bytes_keep_the_v1_crc_and_break_the_v2_crc():
    # the defect of version 1 (issue 12, item 13), shown on the CRC itself
    payload = b"\x11\x03\x00\xf4\x01"
    for n in range(1, 9):
        assert frame_crc(b"\x00" * n + payload, 1) == frame_crc(payload, 1)
        assert frame_crc(b"\x00" * n + payload, 2) != frame_crc(payload, 2)


@pytest.mark.parametrize(("name", "frame_hex", "v1_hex"), REJECT_LINES,
                         ids=[line[0] for line in REJECT_LINES])
def test_v2_framing_rejects_the_frame_that_v1_framing_takes(name, frame_hex, v1_hex):
    frame = bytes.fromhex(frame_hex)
    v2 = StreamDecoder(versions=2)
    assert v2.feed(frame) == []
    assert v2.counters.crc_errors + v2.counters.cobs_errors == 1
    v1 = StreamDecoder(versions=1)
    if v1_hex == "-":
        assert v1.feed(frame) == []
    else:
        payload = bytes.fromhex(v1_hex)
        assert v1.feed(frame) == [payload]
        if payload[0] == 0:
            # v1 framing takes it: only the message layer ("unknown type 0") turns it away
            with pytest.raises(ProtocolError, match="unknown device message type 0x00"):
                decode_device_message(payload, 1)


def test_the_decoder_of_unknown_version_accepts_both_and_then_only_its_own():
    v1, v2 = encode_frame(b"\x04", 1), encode_frame(b"\x04", 2)
    decoder = StreamDecoder(versions=(2, 1))
    assert decoder.feed_versioned(v2 + v1) == [(2, b"\x04"), (1, b"\x04")]
    decoder.accept(2)
    assert decoder.feed(v1 + v2) == [b"\x04"]
    assert decoder.counters.crc_errors == 1


# -- excitations -------------------------------------------------------------------------
def _excitation_case(line: list[str]) -> tuple[str, Run, int, np.ndarray]:
    name = line[0]
    kind, k0, n, repeat, delay, low, high, order, taps, seed, clock = map(int, line[1:12])
    values = np.array(line[12:], dtype=np.int64)
    assert len(values) == n, name
    run = Run(1, 1000, 0, 1, 32767, 0, kind=kind, repeat=repeat, delay=delay, low=low,
              high=high, order=order, taps=taps, seed=seed, clock_period=clock)
    return name, run, k0, values


EXCITATIONS = [_excitation_case(line) for line in EXCITATION_LINES]


def test_excitation_vectors_cover_every_kind_repeats_and_far_samples():
    kinds = {run.kind for _, run, _, _ in EXCITATIONS}
    assert kinds == {ExcitationKind.STEP, ExcitationKind.PRBS, ExcitationKind.SQUARE,
                     ExcitationKind.RAMP}
    assert any(run.repeat for _, run, _, _ in EXCITATIONS)
    assert max(k0 for _, _, k0, _ in EXCITATIONS) >= 1_000_000


@pytest.mark.parametrize(("name", "run", "k0", "values"), EXCITATIONS,
                         ids=[c[0] for c in EXCITATIONS])
def test_excitation_vector_is_the_device_definition(name, run, k0, values):
    np.testing.assert_array_equal(excitation_values(run, k0, k0 + len(values)), values)
    # and the device generator from sample 0, as the firmware runs it, agrees
    whole = excitation_values(run, 0, k0 + len(values))
    np.testing.assert_array_equal(whole[k0:], values)


def _host_signal(run: Run):
    """The motorid.signals excitation a host sends as this RUN (1 duty count per volt)."""
    kind = run.kind
    if kind == ExcitationKind.STEP:
        return Step(amplitude=run.high, delay=run.delay)
    if kind == ExcitationKind.SQUARE:
        return Square(high=run.high, low=run.low, half_period=run.clock_period,
                      delay=run.delay)
    if kind == ExcitationKind.RAMP:
        return Ramp(start=run.low, end=run.high, length=run.clock_period, delay=run.delay)
    if PRBS_TAPS.get(run.order) != run.taps:
        return None  # the host only sends the maximum-length masks
    return PRBS(high=run.high, low=run.low, order=run.order, clock_period=run.clock_period,
                seed=run.seed, delay=run.delay)


HOST_EXCITATIONS = [c for c in EXCITATIONS if _host_signal(c[1]) is not None]


def test_every_vector_but_a_foreign_prbs_mask_is_a_host_signal():
    foreign = {c[0] for c in EXCITATIONS} - {c[0] for c in HOST_EXCITATIONS}
    assert foreign == {"prbs_nonmaximal_taps"}  # the device follows any mask it is sent


@pytest.mark.parametrize(("name", "run", "k0", "values"), HOST_EXCITATIONS,
                         ids=[c[0] for c in HOST_EXCITATIONS])
def test_the_hosts_signals_are_bit_identical_to_the_device(name, run, k0, values):
    signal = _host_signal(run)
    got = signal.device_values(k0, k0 + len(values), int, run.repeat)
    np.testing.assert_array_equal(got, values)
    if max(abs(run.low), abs(run.high)) <= 32767 and k0 == 0:
        duty = signal.duty(len(values), 32767.0, 32767, repeat=run.repeat)
        np.testing.assert_array_equal(duty, values)
        assert volts_to_duty(run.high, 32767.0, 32767) == run.high


# -- the speed loop ------------------------------------------------------------------------
def _loop_cases() -> dict[str, list[list[int]]]:
    cases: dict[str, list[list[int]]] = {}
    for line in LOOP_LINES:
        cases.setdefault(line[0], []).append([int(x) for x in line[1:]])
    return cases


LOOP_CASES = _loop_cases()


def test_speed_loop_vectors_cover_convergence_runaway_windup_underruns_and_saturation():
    assert {"step_settles", "swapped_encoder_trips", "windup_clamp", "stalled_shaft_no_trip",
            "underruns_hold_the_integrator", "saturated_arithmetic",
            "floor_shift15"} <= set(LOOP_CASES)
    tripped = {name for name, rows in LOOP_CASES.items() if rows[-1][-1]}
    assert tripped == {"swapped_encoder_trips"}
    settled = LOOP_CASES["step_settles"][-1]
    assert settled[9] * 16 == settled[8]  # r = 16 · dcount: the speed reached the setpoint


@pytest.mark.parametrize("name", sorted(LOOP_CASES))
def test_speed_loop_vector(name):
    rows = LOOP_CASES[name]
    _, kp, ki, shift, limit, underrun_duty, runaway_samples, runaway_margin = rows[0][:8]
    loop = SpeedLoop(SpeedLoopGains(kp, ki, shift, runaway_samples, runaway_margin), limit)
    for k, row in enumerate(rows):
        assert row[0] == k and row[1:8] == rows[0][1:8]
        r, dcount, missing, u, integrator, tripped = row[8:]
        if missing:
            assert r == 0
            loop.underrun()
            got = max(-limit, min(limit, underrun_duty))
        else:
            got = loop.step(r, dcount)
        assert (got, loop.integrator, int(loop.tripped)) == (u, integrator, tripped), \
            f"{name} sample {k}"
        assert tripped == 0 or k == len(rows) - 1


# -- regeneration ----------------------------------------------------------------------------
def test_generator_reproduces_the_files_byte_for_byte(tmp_path):
    assert frames_text() == (VECTORS / "frames.txt").read_text()
    assert crc_text() == (VECTORS / "crc.txt").read_text()
    assert main(["--dir", str(tmp_path)]) == 0
    for name in FILES:
        assert (tmp_path / name).read_bytes() == (VECTORS / name).read_bytes(), name
    assert main(["--check"]) == 0


def test_check_mode_reports_a_changed_file(tmp_path, capsys):
    main(["--dir", str(tmp_path)])
    path = tmp_path / "speed-loop-v2.txt"
    path.write_text(path.read_text().replace("step_settles 5 ", "step_settles 6 ", 1))
    assert main(["--check", "--dir", str(tmp_path)]) == 1
    assert "speed-loop-v2.txt differs" in capsys.readouterr().err


def test_vector_names_are_unique():
    for vectors in (frame_vectors(), frame_vectors_v2()):
        names = [name for name, _ in vectors]
        assert len(names) == len(set(names))
