"""The CAN mapping of protocol v1: ids, bytes on the wire, reassembly, and the DBC."""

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
    encode_device_message,
    encode_host_message,
    unpack_frame,
)
from motorid.protocol.messages import (
    Ack,
    DeviceHeartbeat,
    Done,
    Fault,
    Heartbeat,
    Hello,
    Info,
    Nack,
    ProtocolError,
    Run,
    Samples,
    Stop,
)

pytestmark = pytest.mark.can

DBC_PATH = Path(__file__).resolve().parent.parent / "docs" / "motorid.dbc"

INFO = Info(1, 0, 1, 0, 16_000_000, 100, 1_000_000, 16384, 255, 12000, 32, 0)
RUN = Run(experiment_id=7, sample_period_us=1000, n_samples=100, block_size=32,
          limit_duty=200, host_timeout_ms=500, kind=2, delay=3, order=7, taps=0x60,
          seed=1, clock_period=2, low=-100, high=120)


def _samples(k0: int, n: int, t0: int = 5_000_000, exp: int = 7, seq: int = 0) -> Samples:
    k = np.arange(k0, k0 + n)
    return Samples(exp, seq, t0, k0, (k * 3 - 50).astype(np.int16),
                   (k % 17 - 8).astype(np.int16))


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


def test_hello_and_run_bytes_on_the_wire():
    assert encode_host_message(Hello(1), 3) == [CanFrame(0x61, b"\x01")]
    frames = encode_host_message(RUN, 2)
    assert [f.arbitration_id for f in frames] == [0x49, 0x4A, 0x4B, 0x43]
    assert frames[0].data == bytes.fromhex("0700" "e8030000" "6400")
    assert frames[1].data == bytes.fromhex("20" "c800" "f401" "02" "0300")
    assert frames[2].data == bytes.fromhex("07" "6000" "0100" "0200")
    assert frames[3].data == bytes.fromhex("0700" "0000" "9cff" "7800")
    assert encode_host_message(Heartbeat(), 2) == [CanFrame(0x48, b"")]
    assert encode_host_message(Stop(), 2) == [CanFrame(0x44, b"")]


def test_samples_become_a_header_and_one_frame_per_sample_with_time_low_bits():
    msg = Samples(7, 4, 0x0001_FFF0, 128, np.array([10, -2], np.int16),
                  np.array([-1, 300], np.int16))
    frames = encode_device_message(msg, 5, sample_period_us=0x20)
    assert frames == [
        CanFrame(0xB0, bytes.fromhex("0400" "8000" "f0ff0100")),
        CanFrame(0xB3, bytes.fromhex("8000" "0a00" "ffff" "f0ff")),
        CanFrame(0xB3, bytes.fromhex("8100" "feff" "2c01" "1000")),  # time wrapped
    ]


def test_every_frame_fits_classic_can_and_the_two_directions_never_share_an_id():
    assert pcan.HOST_COMMANDS.isdisjoint(pcan.DEVICE_COMMANDS)
    assert pcan.LAYOUTS and all(lay.size <= 8 for lay in pcan.LAYOUTS.values())
    messages = [INFO, DeviceHeartbeat(123, 1), Ack(3), Nack(3, 4), _samples(0, 32),
                Done(7, 100, 4, 0, 0, 0), Fault(1, 99)]
    for m in messages:
        for f in encode_device_message(m, 63, 1000):
            assert f.arbitration_id <= 0x7FF and len(f.data) <= 8
            assert f.command in pcan.DEVICE_COMMANDS


# -- reassembly -------------------------------------------------------------------------------
run_strategy = st.builds(
    Run, experiment_id=st.integers(0, 0xFFFF), sample_period_us=st.integers(1, 2**32 - 1),
    n_samples=st.integers(1, 0xFFFF), block_size=st.integers(1, 32),
    limit_duty=st.integers(0, 0xFFFF), host_timeout_ms=st.integers(0, 0xFFFF),
    kind=st.integers(0, 255), delay=st.integers(0, 0xFFFF),
    order=st.integers(0, 255), taps=st.integers(0, 0xFFFF),
    seed=st.integers(0, 0xFFFF), clock_period=st.integers(0, 0xFFFF),
    low=st.integers(-32768, 32767), high=st.integers(-32768, 32767))


@settings(max_examples=60, deadline=None)
@given(run=run_strategy, node=st.integers(0, 63))
def test_host_messages_survive_the_mapping(run, node):
    asm = HostMessageAssembler(node)
    for msg in (Hello(1), run, Stop(), Heartbeat()):
        got = [m for f in encode_host_message(msg, node) if (m := asm.feed(f)) is not None]
        assert got == [msg]


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 32), block=st.integers(0, 2000), t0=st.integers(0, 2**32 - 1),
       period=st.integers(1, 70000), node=st.integers(0, 63))
def test_a_samples_block_survives_the_mapping(n, block, t0, period, node):
    run = Run(3, period, 0xFFFF, 32, 255, 0, 1, 0)
    k0 = 32 * block  # blocks start at multiples of block_size
    asm = DeviceMessageAssembler(node)
    asm.expect(run)
    msg = Samples(3, k0 // 32, t0, k0, np.arange(n, dtype=np.int16) - 5,
                  np.arange(n, dtype=np.int16) * -7)
    out = _feed_all(asm, encode_device_message(msg, node, period)) + asm.flush()
    assert out == [msg]


def test_device_messages_survive_the_mapping():
    asm = DeviceMessageAssembler(9)
    messages = [INFO, DeviceHeartbeat(2**32 - 1, 2), Ack(3), Nack(3, 5), Fault(2, 77),
                Done(7, 100, 4, 2, 1, 0)]
    for m in messages:
        assert _feed_all(asm, encode_device_message(m, 9)) == [m]
    assert asm.counters["bad_frames"] == 0


def test_a_lost_sample_frame_splits_the_block_and_keeps_the_true_times():
    asm = DeviceMessageAssembler(1)
    asm.expect(RUN)  # 1 ms period, blocks of 32, 100 samples
    frames = encode_device_message(_samples(32, 32, t0=2**32 - 5000, seq=1), 1, 1000)
    del frames[1 + 10]  # sample 42 lost
    blocks = _feed_all(asm, frames)
    assert [(b.k0, len(b.u)) for b in blocks] == [(32, 10), (43, 21)]
    assert blocks[1].t0_us == (2**32 - 5000 + 11 * 1000) % 2**32  # across the wrap
    assert blocks[1].seq == 1 and np.array_equal(blocks[1].u, _samples(43, 21).u)


def test_a_lost_header_places_the_samples_by_their_time_low_bits():
    asm = DeviceMessageAssembler(1)
    asm.expect(RUN)
    first = encode_device_message(_samples(0, 32, t0=1_000_000), 1, 1000)
    second = encode_device_message(_samples(32, 32, t0=1_032_000 + 3, seq=1), 1, 1000)
    blocks = _feed_all(asm, first + second[1:])  # the second header is lost
    assert [(b.k0, b.seq, b.t0_us) for b in blocks] == [(0, 0, 1_000_000),
                                                         (32, 1, 1_032_003)]


def test_without_a_run_blocks_still_hold_at_most_32_samples():
    asm = DeviceMessageAssembler(1)
    frames = encode_device_message(_samples(0, 32), 1, 1000)
    frames += encode_device_message(_samples(32, 8), 1, 1000)[1:]  # no header for 32..39
    blocks = _feed_all(asm, frames) + asm.flush()
    assert [(b.k0, len(b.u)) for b in blocks] == [(0, 32)]
    assert asm.counters["orphan_samples"] == 8  # no RUN: no period to place them in time


def test_samples_before_any_header_are_counted_not_guessed():
    asm = DeviceMessageAssembler(1)
    asm.expect(RUN)
    frames = encode_device_message(_samples(0, 4), 1, 1000)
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
@pytest.mark.parametrize("after_run", [True, False])
def test_random_frames_never_break_the_host_and_bad_ones_are_counted(after_run, frames):
    asm = DeviceMessageAssembler(3)
    if after_run:
        asm.expect(RUN)
    for can_id, data in frames:
        for msg in asm.feed(CanFrame(can_id, data)):
            assert msg.pack()  # whatever comes out is a well-formed message
    c = asm.counters
    assert c["frames"] == sum(1 for can_id, _ in frames if can_id >> 5 == 3)
    assert c["foreign"] == len(frames) - c["frames"]
    assert c["bad_frames"] == c["bad_length"] + c["unknown_command"] + c["incomplete"]


def test_incomplete_multi_frame_messages_are_refused():
    asm = DeviceMessageAssembler(0)
    done = encode_device_message(Done(7, 100, 4, 0, 0, 0), 0)
    assert _feed_all(asm, done[1:]) == []
    assert asm.counters["incomplete"] == 1
    host = HostMessageAssembler(0)
    run = encode_host_message(RUN, 0)
    host.feed(run[0])
    with pytest.raises(IncompleteMessage, match="RUN arrived without RUN_LIMITS, RUN_PRBS"):
        host.feed(run[3])
    with pytest.raises(ProtocolError, match="HELLO frame has 2 data bytes, expected 1"):
        host.feed(CanFrame(0x01, b"\x01\x00"))


# -- DBC ----------------------------------------------------------------------------------------
def _every_frame(node: int) -> list[CanFrame]:
    frames = []
    for m in (Hello(1), RUN, Stop(), Heartbeat()):
        frames += encode_host_message(m, node)
    for m in (INFO, DeviceHeartbeat(3_000_000_000, 1), Ack(3), Nack(3, 5),
              Done(7, 100, 4, 2, 1, 1), Fault(1, 42)):
        frames += encode_device_message(m, node)
    frames += encode_device_message(
        Samples(7, 9, 4_000_000_000, 288, np.array([-255, 255], np.int16),
                np.array([-32768, 32767], np.int16)), node, 1000)
    return frames


def test_the_committed_dbc_is_the_generated_one():
    assert DBC_PATH.read_text() == pcan.dbc(0)


@pytest.mark.parametrize("node", [0, 37])
def test_cantools_decodes_every_frame_as_motorid_does(node):
    db = (cantools.database.load_file(str(DBC_PATH)) if node == 0
          else cantools.database.load_string(pcan.dbc(node), "dbc"))
    frames = _every_frame(node)
    assert {f.command for f in frames} == set(pcan.LAYOUTS)  # every frame type is covered
    for frame in frames:
        message = db.get_message_by_frame_id(frame.arbitration_id)
        assert message.name == CanCommand(frame.command).name
        _, ours = unpack_frame(frame)
        theirs = message.decode(frame.data, decode_choices=False) if frame.data else {}
        assert theirs == ours
        if ours:
            assert message.encode(ours) == frame.data
