"""The CAN mapping of protocol v2 (and v1): ids, bytes on the wire, reassembly, the DBC."""

from __future__ import annotations

from pathlib import Path

import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motorid.protocol import can as pcan
from motorid.protocol.can import (
    CanCommand,
    CanFrame,
    DeviceMessageAssembler,
    HostMessageAssembler,
    IncompleteMessage,
    SetpointFrame,
    encode_device_message,
    encode_host_message,
    resolve_setpoints,
    unpack_frame,
)
from motorid.protocol.messages import (
    Ack,
    Channel,
    Control,
    DeviceHeartbeat,
    Done,
    Fault,
    ForeignInfo,
    Heartbeat,
    Hello,
    Info,
    Nack,
    ProtocolError,
    Run,
    Samples,
    Setpoints,
    Stop,
    decode_device_message,
    decode_host_message,
)

pytestmark = pytest.mark.can

DBC_PATH = Path(__file__).resolve().parent.parent / "docs" / "motorid.dbc"
VECTORS = Path(__file__).resolve().parent / "vectors" / "can-v2.txt"

INFO_V1 = Info(1, 0, 1, 0, 16_000_000, 100, 1_000_000, 16384, 255, 12000, 32, 0)
INFO = Info(2, 0, 2, 0, 16_000_000, 100, 1_000_000, 16384, 255, 12000, 32, 0,
            capabilities=15, setpoint_buffer=256, current_ref_mv=5000, current_adc_bits=10,
            current_mv_per_a=185, current_zero_mv=2500, current_sense=1)
RUN = Run(experiment_id=7, sample_period_us=1000, n_samples=100, block_size=32,
          limit_duty=200, host_timeout_ms=500, kind=2, delay=3, order=7, taps=0x60,
          seed=1, clock_period=2, low=-100, high=120)
RUN_CURRENT = Run(7, 1000, 100, 32, 200, 500, kind=2, delay=3, order=7, taps=0x60, seed=1,
                  clock_period=2, low=-100, high=120, repeat=1000, channels=Channel.CURRENT)
RUN_CLOSED = Run(8, 1000, 0, 10, 255, 500, mode=1, kind=1, delay=5, high=160,
                 channels=Channel.CURRENT | Channel.SETPOINT)


def _samples(k0: int, n: int, t0: int = 5_000_000, exp: int = 7, seq: int = 0,
             current: bool = False, setpoint: bool = False, underruns: int = 0) -> Samples:
    k = np.arange(k0, k0 + n)
    return Samples(exp, seq, t0, k0, (k * 3 - 50).astype(np.int16),
                   (k % 17 - 8).astype(np.int16),
                   current=(k % 1024).astype(np.uint16) if current else None,
                   setpoint=(k % 300 - 150).astype(np.int16) if setpoint else None,
                   underruns=underruns)


def _feed_all(asm, frames):
    out = []
    for f in frames:
        out += asm.feed(f)
    return out


# -- ids and bytes on the wire ----------------------------------------------------------------
def test_arbitration_id_is_node_shifted_by_five_or_command():
    assert pcan.arbitration_id(0, CanCommand.HELLO) == 0x001
    assert pcan.arbitration_id(3, CanCommand.SAMPLE) == 3 << 5 | 0x13 == 0x073
    assert pcan.arbitration_id(63, 0x1F) == 0x7FF
    assert pcan.split_id(0x073) == (3, 0x13)
    with pytest.raises(ValueError, match="node id must be in 0..63"):
        pcan.arbitration_id(64, 1)


def test_v2_hello_and_run_bytes_on_the_wire_as_the_document_shows():
    assert encode_host_message(Hello(2), 3) == [CanFrame(0x61, b"\x02")]
    frames = encode_host_message(RUN_CURRENT, 2)
    assert [f.arbitration_id for f in frames] == [0x49, 0x4A, 0x4B, 0x4F, 0x43]
    assert frames[0].data == bytes.fromhex("e8030000" "64000000")
    assert frames[1].data == bytes.fromhex("0700" "20" "c800" "f401" "02")
    assert frames[2].data == bytes.fromhex("07" "6000" "0100" "0200")
    assert frames[3].data == bytes.fromhex("e8030000" "0300" "0000")
    assert frames[4].data == bytes.fromhex("0700" "9cff" "7800" "00" "01")
    doc = (Path(__file__).resolve().parent.parent / "docs" / "protocol-can.md").read_text()
    for f in frames:  # the example in docs/protocol-can.md is these frames
        assert f"{f.arbitration_id:03X}  {f.data.hex(' ')}" in doc
    assert encode_host_message(Heartbeat(), 2) == [CanFrame(0x48, b"")]
    assert encode_host_message(Stop(), 2) == [CanFrame(0x44, b"")]


def test_v1_run_bytes_are_unchanged():
    frames = encode_host_message(RUN, 2, version=1)
    assert [f.arbitration_id for f in frames] == [0x49, 0x4A, 0x4B, 0x43]
    assert frames[0].data == bytes.fromhex("0700" "e8030000" "6400")
    assert frames[1].data == bytes.fromhex("20" "c800" "f401" "02" "0300")
    assert frames[2].data == bytes.fromhex("07" "6000" "0100" "0200")
    assert frames[3].data == bytes.fromhex("0700" "0000" "9cff" "7800")
    with pytest.raises(ProtocolError, match="channels = 1 does not exist in protocol v1"):
        encode_host_message(RUN_CURRENT, 2, version=1)
    with pytest.raises(ProtocolError, match="not a host message of protocol v1"):
        encode_host_message(Control(1, 1, 1), 2, version=1)


def test_v2_samples_are_a_header_and_one_frame_per_sample_with_the_current():
    msg = Samples(7, 4, 0x0001_FFF0, 128, np.array([10, -2], np.int16),
                  np.array([-1, 300], np.int16), current=np.array([512, 1023], np.uint16))
    assert encode_device_message(msg, 5) == [
        CanFrame(0xB0, bytes.fromhex("80000000" "f0ff0100")),
        CanFrame(0xB3, bytes.fromhex("8000" "0a00" "ffff" "0002")),
        CanFrame(0xB3, bytes.fromhex("8100" "feff" "2c01" "ff03")),
    ]


def test_v2_closed_loop_samples_carry_the_setpoint_and_the_underruns():
    msg = _samples(60, 2, setpoint=True, current=True, underruns=2)
    frames = encode_device_message(msg, 5)
    assert [f.command for f in frames] == [0x10, 0x1A, 0x13, 0x1B, 0x13, 0x1B]
    assert frames[1].data == b"\x02\x00"
    assert frames[3].data == bytes.fromhex("3c00") + int(msg.setpoint[0]).to_bytes(2, "little",
                                                                                  signed=True)


def test_v1_samples_carry_the_time_low_bits():
    msg = Samples(7, 4, 0x0001_FFF0, 128, np.array([10, -2], np.int16),
                  np.array([-1, 300], np.int16))
    frames = encode_device_message(msg, 5, sample_period_us=0x20, version=1)
    assert frames == [
        CanFrame(0xB0, bytes.fromhex("0400" "8000" "f0ff0100")),
        CanFrame(0xB3, bytes.fromhex("8000" "0a00" "ffff" "f0ff")),
        CanFrame(0xB3, bytes.fromhex("8100" "feff" "2c01" "1000")),  # time wrapped
    ]


@pytest.mark.parametrize("version", [1, 2])
def test_every_frame_fits_classic_can_and_the_two_directions_never_share_an_id(version):
    lay = pcan.layouts(version)
    host = {c for c, v in lay.items() if v.sender == "host"}
    node = {c for c, v in lay.items() if v.sender == "node"}
    assert host.isdisjoint(node) and all(v.size <= 8 for v in lay.values())
    info = INFO if version == 2 else INFO_V1
    messages = [info, DeviceHeartbeat(123, 1), Ack(3), Nack(3, 4), _samples(0, 32),
                Done(7, 100, 4, 0, 0, 0), Fault(1, 99)]
    for m in messages:
        for f in encode_device_message(m, 63, 1000, version=version):
            assert f.arbitration_id <= 0x7FF and len(f.data) <= 8 and f.command in node


def test_no_message_type_is_an_extra_command_id():
    from motorid.protocol.messages import MessageType
    extra = {c for c in CanCommand if c not in {int(t) for t in MessageType}}
    assert extra == {0x08, 0x09, 0x0A, 0x0B, 0x0C, 0x0D, 0x0E, 0x0F, 0x13, 0x16, 0x17, 0x18,
                     0x19, 0x1A, 0x1B, 0x1C}


# -- reassembly -------------------------------------------------------------------------------
run_strategy = st.builds(
    Run, experiment_id=st.integers(0, 0xFFFF), sample_period_us=st.integers(1, 2**32 - 1),
    n_samples=st.integers(0, 2**32 - 1), block_size=st.integers(1, 58),
    limit_duty=st.integers(0, 0xFFFF), host_timeout_ms=st.integers(0, 0xFFFF),
    kind=st.integers(0, 255), delay=st.integers(0, 0xFFFF),
    order=st.integers(0, 255), taps=st.integers(0, 0xFFFF),
    seed=st.integers(0, 0xFFFF), clock_period=st.integers(0, 0xFFFF),
    low=st.integers(-32768, 32767), high=st.integers(-32768, 32767),
    mode=st.integers(0, 255), channels=st.integers(0, 255), repeat=st.integers(0, 2**32 - 1),
    underrun_duty=st.integers(-32768, 32767))
control_strategy = st.builds(Control, kp=st.integers(0, 32767), ki=st.integers(0, 32767),
                             shift=st.integers(0, 255), flags=st.integers(0, 255),
                             runaway_samples=st.integers(0, 0xFFFF),
                             runaway_margin=st.integers(0, 0xFFFF))


@settings(max_examples=60, deadline=None)
@given(run=run_strategy, control=control_strategy, node=st.integers(0, 63))
def test_v2_host_messages_survive_the_mapping(run, control, node):
    asm = HostMessageAssembler(node)
    for msg in (Hello(2), run, control, Stop(), Heartbeat()):
        got = [m for f in encode_host_message(msg, node) if (m := asm.feed(f)) is not None]
        assert got == [msg]


@settings(max_examples=60, deadline=None)
@given(k0=st.integers(0, 2**32 - 101), n=st.integers(1, 100), k_next=st.integers(-5, 5),
       node=st.integers(0, 63))
def test_setpoints_survive_the_mapping_placed_by_the_nodes_next_sample(k0, n, k_next, node):
    values = (np.arange(n) * 37 - 1000).astype(np.int16)
    msg = Setpoints(9, k0, values)
    asm = HostMessageAssembler(node)
    frames = encode_host_message(msg, node)
    assert len(frames) == -(-n // 2) and all(len(f.data) == 7 for f in frames)
    parts = [asm.feed(f) for f in frames]
    assert all(isinstance(p, SetpointFrame) for p in parts)
    placed = [resolve_setpoints(p, 9, max(k0 + k_next, 0)) for p in parts]
    assert [p.k0 for p in placed] == list(range(k0, k0 + n, 2))
    np.testing.assert_array_equal(np.concatenate([p.values for p in placed]), values)


def test_v1_host_messages_survive_the_mapping():
    asm = HostMessageAssembler(4, version=1)
    step = Run(3, 1000, 500, 8, 200, 500, kind=1, delay=1, high=128)
    for msg in (Hello(1), RUN, step, Stop(), Heartbeat()):
        got = [m for f in encode_host_message(msg, 4, version=1)
               if (m := asm.feed(f)) is not None]
        assert got == [msg]
    with pytest.raises(ProtocolError, match="unknown CAN command 0x14"):
        asm.feed(CanFrame(4 << 5 | 0x14, bytes(7)))  # no SETPOINTS in version 1


@settings(max_examples=80, deadline=None)
@given(n=st.integers(1, 29), block=st.integers(0, 3000), t0=st.integers(0, 2**32 - 1),
       node=st.integers(0, 63), current=st.booleans(), setpoint=st.booleans(),
       underruns=st.integers(0, 0xFFFF))
def test_a_v2_samples_block_survives_the_mapping(n, block, t0, node, current, setpoint,
                                                  underruns):
    channels = (Channel.CURRENT if current else 0) | (Channel.SETPOINT if setpoint else 0)
    run = Run(3, 1000, 0, 29, 255, 0, mode=1 if setpoint else 0, channels=channels)
    k0 = 29 * block  # blocks start at multiples of block_size; k0 passes 65536
    asm = DeviceMessageAssembler(node)
    asm.expect(run)
    msg = _samples(k0, n, t0, exp=3, seq=block & 0xFFFF, current=current, setpoint=setpoint,
                   underruns=underruns)
    out = _feed_all(asm, encode_device_message(msg, node)) + asm.flush()
    assert out == [msg]


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 32), block=st.integers(0, 2000), t0=st.integers(0, 2**32 - 1),
       period=st.integers(1, 70000), node=st.integers(0, 63))
def test_a_v1_samples_block_survives_the_mapping(n, block, t0, period, node):
    run = Run(3, period, 0xFFFF, 32, 255, 0, kind=1, delay=0)
    k0 = 32 * block
    asm = DeviceMessageAssembler(node, version=1)
    asm.expect(run)
    msg = Samples(3, k0 // 32, t0, k0, np.arange(n, dtype=np.int16) - 5,
                  np.arange(n, dtype=np.int16) * -7)
    out = _feed_all(asm, encode_device_message(msg, node, period, version=1)) + asm.flush()
    assert out == [msg]


@pytest.mark.parametrize("version", [1, 2])
def test_device_messages_survive_the_mapping(version):
    asm = DeviceMessageAssembler(9, version)
    v2 = version == 2
    messages = [INFO if v2 else INFO_V1,
                DeviceHeartbeat(2**32 - 1, 2, **({"stream_level": 7, "underruns": 9}
                                                 if v2 else {})),
                Ack(3), Nack(3, 5), Fault(2, 77),
                Done(7, 100, 4, 2, 1, 0, **({"rx_overflows": 5, "quadrature_errors": 6,
                                             "underruns": 65535} if v2 else {}))]
    for m in messages:
        assert _feed_all(asm, encode_device_message(m, 9, version=version)) == [m]
    assert asm.counters["bad_frames"] == 0


def test_a_v1_nodes_info_decodes_before_the_version_is_known():
    asm = DeviceMessageAssembler(9)  # version 2 until told otherwise
    assert _feed_all(asm, encode_device_message(INFO_V1, 9, version=1)) == [INFO_V1]
    foreign = Info(3, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 0)
    assert _feed_all(asm, encode_device_message(foreign, 9, version=1)) == [ForeignInfo(3)]


def test_a_missed_heartbeat_stream_part_reads_as_zeros():
    asm = DeviceMessageAssembler(1)
    frames = encode_device_message(DeviceHeartbeat(5, 1, stream_level=3, underruns=4), 1)
    assert _feed_all(asm, frames[1:]) == [DeviceHeartbeat(5, 1)]
    assert asm.counters["bad_frames"] == 0


def test_a_lost_sample_frame_splits_the_block_and_keeps_the_true_times():
    asm = DeviceMessageAssembler(1)
    asm.expect(RUN)  # 1 ms period, blocks of 32, 100 samples
    frames = encode_device_message(_samples(32, 32, t0=2**32 - 5000, seq=1), 1)
    del frames[1 + 10]  # sample 42 lost
    blocks = _feed_all(asm, frames)
    assert [(b.k0, len(b.u)) for b in blocks] == [(32, 10), (43, 21)]
    assert blocks[1].t0_us == (2**32 - 5000 + 11 * 1000) % 2**32  # across the wrap
    assert blocks[1].seq == 1 and np.array_equal(blocks[1].u, _samples(43, 21).u)


def test_a_lost_setpoint_frame_loses_its_sample_as_a_counted_gap():
    asm = DeviceMessageAssembler(1)
    asm.expect(RUN_CLOSED)  # blocks of 10
    frames = encode_device_message(_samples(10, 10, current=True, setpoint=True, seq=1), 1)
    del frames[1 + 2 * 4 + 1]  # the setpoint of sample 14
    blocks = _feed_all(asm, frames)
    assert [(b.k0, len(b)) for b in blocks] == [(10, 4), (15, 5)]
    whole = _samples(15, 5, current=True, setpoint=True)
    np.testing.assert_array_equal(blocks[1].setpoint, whole.setpoint)
    np.testing.assert_array_equal(blocks[1].current, whole.current)


def test_samples_across_the_16_bit_wrap_of_k_low():
    run = Run(3, 1000, 0, 20, 255, 0)
    asm = DeviceMessageAssembler(1)
    asm.expect(run)
    k0 = 65_520  # this block holds samples 65520..65539
    frames = encode_device_message(_samples(k0, 20, seq=k0 // 20), 1)
    del frames[0]  # even without its header, the samples keep their full index
    first = encode_device_message(_samples(k0 - 20, 20), 1)
    blocks = _feed_all(asm, first + frames) + asm.flush()
    assert [(b.k0, len(b)) for b in blocks] == [(k0 - 20, 20), (k0, 20)]
    assert blocks[1].t0_us == 5_000_000 + 20 * 1000


def test_a_lost_v2_header_places_the_samples_by_the_period():
    asm = DeviceMessageAssembler(1)
    asm.expect(RUN)
    first = encode_device_message(_samples(0, 32, t0=1_000_000), 1)
    second = encode_device_message(_samples(32, 32, t0=1_032_000, seq=1), 1)
    blocks = _feed_all(asm, first + second[1:])  # the second header is lost
    assert [(b.k0, b.seq, b.t0_us) for b in blocks] == [(0, 0, 1_000_000), (32, 1, 1_032_000)]


def test_a_lost_v1_header_places_the_samples_by_their_time_low_bits():
    asm = DeviceMessageAssembler(1, version=1)
    asm.expect(RUN)
    first = encode_device_message(_samples(0, 32, t0=1_000_000), 1, 1000, version=1)
    second = encode_device_message(_samples(32, 32, t0=1_032_000 + 3, seq=1), 1, 1000,
                                   version=1)
    blocks = _feed_all(asm, first + second[1:])
    assert [(b.k0, b.seq, b.t0_us) for b in blocks] == [(0, 0, 1_000_000),
                                                         (32, 1, 1_032_003)]


def test_samples_before_any_header_are_counted_not_guessed():
    asm = DeviceMessageAssembler(1)
    asm.expect(RUN)
    frames = encode_device_message(_samples(0, 4), 1)
    assert _feed_all(asm, frames[1:]) == []
    assert asm.counters["orphan_samples"] == 4


def test_bad_frames_are_ignored_and_counted():
    asm = DeviceMessageAssembler(2)
    asm.expect(RUN)
    bad = [CanFrame(0x40 | 0x13, b"\x00" * 7),   # SAMPLE of 7 bytes
           CanFrame(0x40 | 0x1F, b"\x01"),       # unknown command
           CanFrame(0x40 | 0x05, b"\x00" * 8),   # HEARTBEAT of 8 bytes
           CanFrame(0x20 | 0x05, b"\x00" * 5),   # node 1's heartbeat
           CanFrame(0x40 | 0x01, b"\x01")]       # a HELLO from another host
    assert _feed_all(asm, bad) == []
    c = asm.counters
    assert (c["bad_length"], c["unknown_command"], c["bad_frames"], c["foreign"],
            c["host_frames"]) == (2, 1, 3, 1, 1)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8)), max_size=40))
@pytest.mark.parametrize(("after_run", "version"), [(True, 2), (False, 2), (True, 1)])
def test_random_frames_never_break_the_host_and_bad_ones_are_counted(after_run, version,
                                                                     frames):
    asm = DeviceMessageAssembler(3, version)
    if after_run:
        asm.expect(RUN_CLOSED if version == 2 else RUN)
    for can_id, data in frames:
        for msg in asm.feed(CanFrame(can_id, data)):
            if not isinstance(msg, ForeignInfo):
                msg.pack(2 if isinstance(msg, Info) and msg.protocol_version == 2
                         else version)  # whatever comes out is a well-formed message
    c = asm.counters
    assert c["frames"] == sum(1 for can_id, _ in frames if can_id >> 5 == 3)
    assert c["foreign"] == len(frames) - c["frames"]
    assert c["bad_frames"] == c["bad_length"] + c["unknown_command"] + c["incomplete"]


def test_incomplete_multi_frame_messages_are_refused():
    asm = DeviceMessageAssembler(0)
    done = encode_device_message(Done(7, 100, 4, 0, 0, 0), 0)
    assert _feed_all(asm, done[1:]) == []
    assert asm.counters["incomplete"] == 1
    # parts of two different DONEs do not make one
    other = encode_device_message(Done(8, 100, 4, 0, 0, 0), 0)
    assert _feed_all(asm, [done[0], other[1], other[2]]) == []
    assert asm.counters["incomplete"] == 2
    host = HostMessageAssembler(0)
    run = encode_host_message(RUN, 0)
    host.feed(run[0])
    with pytest.raises(IncompleteMessage,
                       match="RUN arrived without RUN_LIMITS, RUN_PRBS, RUN_REPEAT"):
        host.feed(run[4])
    with pytest.raises(ProtocolError, match="HELLO frame has 2 data bytes, expected 1"):
        host.feed(CanFrame(0x01, b"\x01\x00"))


# -- the vectors ------------------------------------------------------------------------------
def _vector_lines() -> list[list[str]]:
    return [line.split() for line in VECTORS.read_text().splitlines()
            if line and not line.startswith("#")]


@pytest.mark.parametrize("line", _vector_lines(), ids=lambda line: line[0])
def test_can_vector_is_what_the_mapping_sends_and_reassembles(line):
    name, node, payload = line[0], int(line[1]), bytes.fromhex(line[2])
    frames = []
    for spec in line[3:]:
        can_id, _, data = spec.partition("#")
        frames.append(CanFrame(int(can_id, 16), bytes.fromhex(data)))
    host = payload[0] in (0x01, 0x03, 0x04, 0x14, 0x15) or name == "heartbeat_host"
    msg = (decode_host_message if host else decode_device_message)(payload, 2)
    if host:
        assert encode_host_message(msg, node) == frames
        asm = HostMessageAssembler(node)
        got = [m for f in frames if (m := asm.feed(f)) is not None]
        if isinstance(msg, Setpoints):
            got = [resolve_setpoints(p, msg.experiment_id, msg.k0) for p in got]
            assert got[0].k0 == msg.k0
            np.testing.assert_array_equal(np.concatenate([g.values for g in got]), msg.values)
        else:
            assert got == [msg]
    else:
        assert encode_device_message(msg, node) == frames
        asm = DeviceMessageAssembler(node)
        if isinstance(msg, Samples):
            asm.expect(Run(msg.experiment_id, 1000, 0, len(msg), 255, 0,
                           mode=1 if msg.setpoint is not None else 0, channels=msg.channels))
            out = _feed_all(asm, frames) + asm.flush()
            assert len(out) == 1 and out[0].k0 == msg.k0 and out[0].underruns == msg.underruns
            for col in ("u", "dcount", "current", "setpoint"):
                a, b = getattr(out[0], col), getattr(msg, col)
                assert (a is None) == (b is None) and (a is None or np.array_equal(a, b))
        else:
            assert _feed_all(asm, frames) == [msg]


# -- DBC ----------------------------------------------------------------------------------------
def _every_frame(node: int, version: int) -> list[CanFrame]:
    frames = []
    v2 = version == 2
    host = [Hello(version), RUN_CURRENT if v2 else RUN, Stop(), Heartbeat()]
    if v2:
        host += [Setpoints(1, 5, np.array([1, -2, 3], np.int16)), Control(64, 8, 6, 0, 50, 2)]
    for m in host:
        frames += encode_host_message(m, node, version=version)
    for m in (INFO if v2 else INFO_V1, DeviceHeartbeat(3_000_000_000, 1), Ack(3), Nack(3, 5),
              Done(7, 100, 4, 2, 1, 1), Fault(1, 42)):
        frames += encode_device_message(m, node, version=version)
    frames += encode_device_message(
        Samples(7, 9, 4_000_000_000, 288, np.array([-255, 255], np.int16),
                np.array([-32768, 32767], np.int16),
                **({"current": np.array([0, 65535], np.uint16),
                    "setpoint": np.array([-32768, 32767], np.int16), "underruns": 4}
                   if v2 else {})), node, 1000, version=version)
    return frames


def test_the_committed_dbc_is_the_generated_one():
    assert DBC_PATH.read_text() == pcan.dbc(0)
    assert 'VERSION "motorid protocol 2 on CAN"' in DBC_PATH.read_text()
    # one name everywhere: the DBC's signals are the protocol document's fields
    for name in ("acked_type", "rejected_type"):
        assert f" SG_ {name} :" in DBC_PATH.read_text()
    doc = (DBC_PATH.parent / "protocol.md").read_text()
    assert "`u8 acked_type`" in doc and "`u8 rejected_type, u8 error`" in doc


@pytest.mark.parametrize(("node", "version"), [(0, 2), (37, 2), (5, 1)])
def test_cantools_decodes_every_frame_as_motorid_does(node, version):
    db = (cantools.database.load_file(str(DBC_PATH)) if (node, version) == (0, 2)
          else cantools.database.load_string(pcan.dbc(node, version), "dbc"))
    frames = _every_frame(node, version)
    assert {f.command for f in frames} == set(pcan.layouts(version))  # every frame type
    for frame in frames:
        message = db.get_message_by_frame_id(frame.arbitration_id)
        assert message.name == CanCommand(frame.command).name
        _, ours = unpack_frame(frame, version)
        theirs = message.decode(frame.data, decode_choices=False) if frame.data else {}
        assert theirs == ours
        if ours:
            assert message.encode(ours) == frame.data
