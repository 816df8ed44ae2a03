"""motorid's slcan reader (:mod:`motorid.transport.slcan`): the line decoder on its own, and
the bus against an adapter on a pty (the emulated one, a scripted one, a motorid serial
device that is no slcan adapter at all).
"""

from __future__ import annotations

import doctest
import os
import select
import threading
import time
import tty
from collections.abc import Callable
from contextlib import suppress

import can
import numpy as np
import pytest
from can.interfaces.slcan import slcanBus

import motorid.transport.slcan as slcan_module
from motorid.emulator.can_node import CanNode
from motorid.emulator.device import EmulatedDevice
from motorid.emulator.serial_pty import PtyDeviceServer
from motorid.emulator.slcan import SlcanAdapter, encode_frame
from motorid.protocol.can import CanFrame
from motorid.transport import DeviceNotFound, HandshakeTimeout
from motorid.transport.can import CanTransport
from motorid.transport.slcan import (
    SlcanBus,
    SlcanDecoder,
    SlcanError,
    SlcanOptionError,
    create_bus,
)

pytestmark = pytest.mark.can

NO_SLEEP = {"sleep_after_open": 0}


def test_docstring_examples():
    result = doctest.testmod(slcan_module)
    assert result.attempted > 0 and result.failed == 0


# -- the decoder ----------------------------------------------------------------------------
def _key(m: can.Message) -> tuple:
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame,
            m.is_fd, m.bitrate_switch, m.dlc, bytes(m.data))


def _frames(rng: np.random.Generator, stamp: bool) -> list[tuple[bytes, tuple]]:
    """(line, expected message key) for every kind of frame and every DLC, written by hand
    from the Lawicel format (independently of the reader and of the emulated adapter)."""
    out = []
    ts = (lambda: f"{int(rng.integers(0, 60000)):04X}") if stamp else (lambda: "")
    for dlc in range(9):
        data = rng.bytes(dlc)
        sid, eid = int(rng.integers(0, 0x800)), int(rng.integers(0, 0x2000_0000))
        out.append((f"t{sid:03X}{dlc}{data.hex().upper()}{ts()}\r",
                    (sid, False, False, False, False, False, dlc, data)))
        out.append((f"T{eid:08X}{dlc}{data.hex()}{ts()}\r",  # lower-case hex is fine too
                    (eid, True, False, False, False, False, dlc, data)))
        out.append((f"r{sid:03X}{dlc}{ts()}\r", (sid, False, True, False, False, False, dlc, b"")))
        out.append((f"R{eid:08X}{dlc}{ts()}\r", (eid, True, True, False, False, False, dlc, b"")))
    for code, size in ((0, 0), (8, 8), (9, 12), (0xF, 64)):
        data = rng.bytes(size)
        out.append((f"d7FF{code:X}{data.hex().upper()}{ts()}\r",
                    (0x7FF, False, False, False, True, False, size, data)))
        out.append((f"B1FFFFFFF{code:X}{data.hex().upper()}{ts()}\r",
                    (0x1FFFFFFF, True, False, False, True, True, size, data)))
    return [(line.encode(), key) for line, key in out]


@pytest.mark.parametrize("stamp", [False, True], ids=["no-stamps", "stamps"])
def test_every_kind_of_frame_and_every_dlc_is_decoded(stamp):
    frames = _frames(np.random.default_rng(1), stamp)
    d = SlcanDecoder()
    assert d.feed(b"".join(line for line, _ in frames), timestamp=12.5) == len(frames)
    assert [_key(m) for m in d.messages] == [key for _, key in frames]
    assert {m.timestamp for m in d.messages} == {12.5}
    assert d.counters["bad_lines"] == 0 and not d.answers


def test_the_emulated_adapters_lines_read_back_with_and_without_stamps():
    frames = [CanFrame(0x0B3, bytes(range(8))), CanFrame(0x045, b"\x01\x02\x03\x04\x05"),
              CanFrame(0x7FF, b"")]
    for stamp in (None, 59_999):
        d = SlcanDecoder()
        d.feed(b"".join(encode_frame(f, stamp) for f in frames), 0.0)
        assert [(m.arbitration_id, bytes(m.data)) for m in d.messages] == \
            [(f.arbitration_id, f.data) for f in frames]


GARBAGE = [
    b"hello\r", b"t12\r", b"t0B39" + b"00" * 9 + b"\r",  # too short; DLC 9 on a classic frame
    b"t8001AA\r", b"tZZZ0\r", b"t0B3201\r",  # id above 0x7FF; not hex; DLC 2 with 1 byte
    b"t0B3101EA60\r",  # a time stamp of 60000 ms (they wrap at 59999)
    b"T1234567\r", b"T2000000000\r", b"R123456789\r",  # short; id above 29 bits; DLC 9
    b"d1230" + b"00" + b"\r", b"\x00\xff\x13\r",  # data on an empty FD frame; binary noise
    b"x" * 300 + b"\r",  # longer than any line
]
ANSWERS = [b"\r", b"\a", b"z\r", b"Z\r", b"F00\r", b"V1013\r", b"NM0ID\r"]


def _stream(seed: int = 2) -> tuple[bytes, list[tuple], list[bytes]]:
    """Frames with the adapter's answers and garbage between them, shuffled (seeded)."""
    rng = np.random.default_rng(seed)
    frames = _frames(rng, False) + _frames(rng, True)
    items = [(line, key) for line, key in frames] + [(g, None) for g in GARBAGE] \
        + [(a, "answer") for a in ANSWERS]
    order = rng.permutation(len(items))
    items = [items[i] for i in order]
    data = b"".join(line for line, _ in items)
    expected = [key for _, key in items if key not in (None, "answer")]
    answers = [a.rstrip(b"\r") for line, key in items if key == "answer" for a in [line]]
    return data, expected, answers


def _decode(chunks: list[bytes]) -> SlcanDecoder:
    d = SlcanDecoder()
    for c in chunks:
        d.feed(c, 0.0)
    return d


def test_garbage_is_counted_and_skipped_and_answers_are_kept_in_order():
    data, expected, answers = _stream()
    d = _decode([data])
    assert [_key(m) for m in d.messages] == expected
    assert list(d.answers) == answers
    assert d.counters["bad_lines"] == len(GARBAGE)
    assert d.counters["garbage_bytes"] == sum(len(g) - 1 for g in GARBAGE)
    assert d.counters["bel"] == 1


def test_a_bel_right_after_garbage_is_still_an_answer():
    d = _decode([b"t1\aT1\a\r\a"])
    assert list(d.answers) == [b"\a", b"\a", b"", b"\a"]
    assert d.counters["bad_lines"] == 2 and not d.messages


def test_chunk_boundaries_anywhere_give_the_same_frames_and_answers():
    data, expected, answers = _stream(3)
    whole = _decode([data])
    reference = ([_key(m) for m in whole.messages], list(whole.answers), whole.counters)
    assert reference[0] == expected and reference[1] == answers
    for i in range(len(data) + 1):  # every single cut
        d = _decode([data[:i], data[i:]])
        assert ([_key(m) for m in d.messages], list(d.answers), d.counters) == reference, i
    rng = np.random.default_rng(4)
    for _ in range(200):  # and many cuts at once, down to single bytes
        cuts = np.sort(rng.choice(len(data), size=int(rng.integers(2, 200)), replace=False))
        d = _decode([bytes(c) for c in np.split(np.frombuffer(data, np.uint8), cuts)])
        assert ([_key(m) for m in d.messages], list(d.answers), d.counters) == reference
    d = _decode([data[i:i + 1] for i in range(len(data))])
    assert ([_key(m) for m in d.messages], list(d.answers), d.counters) == reference


def test_random_bytes_never_raise_and_a_frame_after_them_is_decoded():
    rng = np.random.default_rng(5)
    d = SlcanDecoder()
    for _ in range(100):
        d.feed(rng.bytes(10_000), 0.0)
    d.messages.clear()
    d.feed(b"\rt0B3201AB\r", 0.0)
    assert [(m.arbitration_id, bytes(m.data)) for m in d.messages] == [(0x0B3, b"\x01\xab")]
    assert d.counters["bad_lines"] > 1000


def test_filters_apply_before_a_message_is_built():
    d = SlcanDecoder()
    d.set_filters([{"can_id": 0x0A0, "can_mask": 0x7E0, "extended": False}])
    d.feed(b"t0A10\rt0BF0\rt0C00\rT000000A10\rt09F0\r", 0.0)
    assert [m.arbitration_id for m in d.messages] == [0x0A1, 0x0BF]
    assert d.counters["filtered"] == 3 and d.counters["frames"] == 2


# -- the bus against an adapter on a pty ----------------------------------------------------
class PtyAdapter:
    """An slcan adapter on a pty served by a thread: ``answer(bytes_in, now)`` gives the
    bytes to send back, ``poll(now)`` what the adapter sends by itself; :attr:`wire` is
    every byte the host wrote."""

    def __init__(self, answer: Callable[[bytes, float], bytes],
                 poll: Callable[[float], bytes] = lambda now: b"") -> None:
        self.answer, self.poll = answer, poll
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        self._slave = slave
        os.set_blocking(self.master, False)
        self.wire = bytearray()
        self._wired = threading.Condition()
        self.unplugged = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)

    def _serve(self) -> None:
        out, t0 = bytearray(), time.monotonic()
        while not self._stop.is_set() and not self.unplugged.is_set():
            readable, _, _ = select.select([self.master], [], [], 0.002)
            if readable:
                with suppress(BlockingIOError):
                    data = os.read(self.master, 4096)
                    with self._wired:
                        self.wire += data
                        self._wired.notify_all()
                    out += self.answer(data, time.monotonic() - t0)
            out += self.poll(time.monotonic() - t0)
            while out:
                with suppress(BlockingIOError):
                    del out[:os.write(self.master, out)]

    def wire_ends_with(self, tail: bytes, timeout: float = 2.0) -> bytes:
        """Every byte the host wrote, once they end with ``tail`` (fails after ``timeout``)."""
        with self._wired:
            assert self._wired.wait_for(lambda: self.wire.endswith(tail), timeout), \
                f"the host wrote {bytes(self.wire)!r}, which does not end with {tail!r}"
            return bytes(self.wire)

    def unplug(self) -> None:
        """Close the adapter's side of the pty at once, as a pulled USB cable does."""
        self.unplugged.set()
        self._thread.join(timeout=5)
        for fd in (self.master, self._slave):
            with suppress(OSError):
                os.close(fd)

    def __enter__(self) -> PtyAdapter:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self.unplug()


def _emulated(node: int = 1, bus_bitrate: int = 1_000_000) -> PtyAdapter:
    adapter = SlcanAdapter(CanNode(EmulatedDevice(), node), bus_bitrate)
    return PtyAdapter(adapter.feed, adapter.poll)


def _scripted(refuse: str) -> PtyAdapter:
    """An adapter that answers CR to every command but ``refuse``, which it answers BEL."""
    line = bytearray()

    def answer(data: bytes, now: float) -> bytes:
        out = b""
        for b in data:
            if b == 0x0D:
                out += b"\a" if line.decode() == refuse else b"\r"
                line.clear()
            else:
                line.append(b)
        return out

    return PtyAdapter(answer)


def test_opening_closes_sets_the_bitrate_and_opens_and_shutting_down_closes():
    with _emulated() as adapter:
        t0 = time.monotonic()
        bus = SlcanBus(adapter.path, bitrate=500_000)  # no sleep: it answers C at once
        assert time.monotonic() - t0 < 1.0
        assert bytes(adapter.wire) == b"C\rS6\rO\r"
        bus.send(can.Message(arbitration_id=0x023, data=b"\x01", is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x1ABCDEF0, data=b"\xff\x00", is_extended_id=True))
        bus.send(can.Message(arbitration_id=0x7FF, is_remote_frame=True, dlc=3,
                             is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x100, data=bytes(12), is_fd=True,
                             bitrate_switch=True, is_extended_id=False))
        bus.shutdown()
        bus.shutdown()  # twice is fine
        assert adapter.wire_ends_with(b"\rC\r") == (
            b"C\rS6\rO\rt02310" b"1\rT1ABCDEF02FF00\rr7FF3\r" b"b1009" + b"00" * 12 + b"\rC\r")


def test_listen_only_and_bit_timing_use_their_commands():
    with _emulated() as adapter:
        timing = can.BitTiming(f_clock=8_000_000, brp=1, tseg1=5, tseg2=2, sjw=1)  # 1 Mbit/s
        with SlcanBus(adapter.path, timing=timing, listen_only=True) as bus:
            assert bus.bitrate == 1_000_000
        assert adapter.wire_ends_with(b"L\rC\r") == b"C\rs0014\rL\rC\r"


def test_a_bitrate_slcan_cannot_set_is_one_line_listing_the_ones_it_can():
    with pytest.raises(SlcanOptionError) as err:
        SlcanBus("/dev/null", bitrate=300_000)
    assert str(err.value) == ("bitrate 300000 bit/s cannot be set on an slcan adapter; use one "
                              "of 10000, 20000, 50000, 83300, 100000, 125000, 250000, 500000, "
                              "750000, 1000000 (--bitrate)")
    assert isinstance(err.value, ValueError)
    with pytest.raises(DeviceNotFound, match=r"^cannot open CAN channel slcan:/dev/null: "
                                             r"bitrate 300000 bit/s cannot be set"):
        CanTransport("slcan:/dev/null", node=0, bitrate=300_000).open()


@pytest.mark.parametrize("refused, words", [
    ("S8", r"refused 'S8' \(bitrate 1000000 bit/s\); unplug and replug the adapter, or "
           r"choose another --bitrate"),
    ("O", r"refused 'O' \(open the CAN channel\); set its bitrate \(--bitrate\), or replug it"),
])
def test_a_refused_command_is_one_line_naming_it(refused, words):
    with _scripted(refused) as adapter:
        with pytest.raises(SlcanError, match=f"^the slcan adapter on {adapter.path} {words}$"):
            SlcanBus(adapter.path, bitrate=1_000_000)


def test_a_port_that_is_not_an_slcan_adapter_says_so_in_one_line():
    with PtyDeviceServer(EmulatedDevice()) as device:  # a motorid serial device
        stop = threading.Event()
        thread = threading.Thread(target=device.serve_forever, args=(stop,), daemon=True)
        thread.start()
        try:
            t0 = time.monotonic()
            with pytest.raises(DeviceNotFound) as err:
                CanTransport(f"slcan:{device.path}", node=0, bitrate=1_000_000,
                             bus_options=NO_SLEEP).open()
            assert time.monotonic() - t0 < 1.5
        finally:
            stop.set()
            thread.join(timeout=5)
    assert str(err.value) == (
        f"cannot open CAN channel slcan:{device.path}: {device.path} does not answer slcan "
        "commands (no CR or BEL to 'C' within 1 s): it is not an slcan adapter, or another "
        "program holds it; check the port (motorid ports), and for a motorid board on a "
        f"serial port use --port {device.path}")


def test_an_adapter_that_resets_when_opened_is_waited_for():
    awake_at = 0.6  # s after opening: the adapter answers nothing before

    line = bytearray()

    def answer(data: bytes, now: float) -> bytes:
        out = b""
        for b in data:
            if b == 0x0D:
                if now >= awake_at:
                    out += b"\r"
                line.clear()
            else:
                line.append(b)
        return out

    with PtyAdapter(answer) as adapter:
        t0 = time.monotonic()
        with SlcanBus(adapter.path, bitrate=1_000_000):  # sleep_after_open=None: probe
            assert awake_at <= time.monotonic() - t0 < awake_at + 1.0
        commands = adapter.wire_ends_with(b"O\rC\r").split(b"\r")
        assert commands[-4:] == [b"S8", b"O", b"C", b""]  # then closed by the shutdown
        assert set(commands[:-4]) == {b"C"} and len(commands) > 5  # C repeated meanwhile


def test_a_wrong_bus_bitrate_shows_as_error_frames_in_the_handshake_error():
    with _emulated(node=1) as adapter:  # the bus runs at 1 Mbit/s, the adapter at 500k
        tr = CanTransport(f"slcan:{adapter.path}", node=1, bitrate=500_000,
                          bus_options=NO_SLEEP, handshake_timeout=0.8)
        with pytest.raises(HandshakeTimeout) as err:
            tr.open()
    text = str(err.value)
    assert "\n" not in text
    assert "error frames (controller problem, bus error): check that every node uses the " \
           "same bitrate" in text, text


def test_an_unplugged_adapter_raises_after_every_frame_read_before_it():
    sent = [CanFrame(0x0B3, i.to_bytes(2, "little") + bytes(6)) for i in range(40)]
    lines = b"".join(encode_frame(f) for f in sent)
    with _emulated() as adapter, SlcanBus(adapter.path, bitrate=1_000_000,
                                          status_interval=None) as bus:
        os.write(adapter.master, lines)
        first = bus.recv(timeout=1.0)  # reads what the port holds: the 40 frames
        assert bus.counters["frames"] == len(sent)
        adapter.unplug()
        unplugged = time.monotonic()
        got = [first]
        with pytest.raises(can.CanOperationError) as err:
            while True:
                got.append(bus.recv(timeout=1.0))
        assert time.monotonic() - unplugged < 1.0
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == \
        [(f.arbitration_id, f.data) for f in sent]
    assert str(err.value) == (f"the slcan adapter on {adapter.path} is gone (end of file); "
                              "check its USB cable")


# -- choosing the reader --------------------------------------------------------------------
def test_can_transport_uses_motorids_reader_and_python_cans_on_request():
    with _emulated(node=2) as adapter:
        with CanTransport(f"slcan:{adapter.path}", node=2, bitrate=1_000_000,
                          bus_options=NO_SLEEP) as tr:
            assert type(tr._bus) is SlcanBus
        stock = {**NO_SLEEP, "slcan_reader": "python-can"}
        with CanTransport(f"slcan:{adapter.path}", node=2, bitrate=1_000_000,
                          bus_options=stock) as tr:
            assert type(tr._bus) is slcanBus
    with pytest.raises(SlcanOptionError, match="slcan_reader must be one of motorid, "
                                               "python-can, got 'fast'"):
        create_bus({"interface": "slcan", "channel": "/dev/null", "slcan_reader": "fast"})


def test_python_can_knows_the_reader_as_motorid_slcan():
    assert can.interfaces.BACKENDS["motorid_slcan"] == ("motorid.transport.slcan", "SlcanBus")
    with _emulated() as adapter, can.Bus(interface="motorid_slcan", channel=adapter.path,
                                         bitrate=1_000_000, sleep_after_open=0) as bus:
        assert type(bus) is SlcanBus
        # the node heartbeats every 100 ms from power-on: HEARTBEAT_STREAM, then the
        # HEARTBEAT that completes it (protocol v2)
        first, second = bus.recv(timeout=1.0), bus.recv(timeout=1.0)
        assert first is not None and second is not None
        assert (first.arbitration_id, second.arbitration_id) == (1 << 5 | 0x19, 1 << 5 | 0x05)

