"""SerialTransport against the emulated device on a real pseudo-terminal (in a thread)."""

from __future__ import annotations

import errno
import math
import os
import threading
import time
import tty
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
import serial

from motorid.emulator.device import DeviceFaults, EmulatedDevice
from motorid.emulator.serial_pty import LinkFaults, PtyDeviceServer
from motorid.motor import DCMotor
from motorid.protocol.frames import StreamDecoder, encode_frame
from motorid.protocol.messages import FaultCode
from motorid.rig import CurrentSensor
from motorid.signals import PRBS, Multisine, Step
from motorid.speed_loop import SpeedLoopGains
from motorid.transport import (
    DeviceFault,
    DeviceNotFound,
    ExperimentRequest,
    HandshakeTimeout,
    LinkLost,
    ProtocolMismatch,
    StallTimeout,
    UnsupportedRequest,
    create_transport,
)
from motorid.transport.serial import SerialTransport, open_error_line
from motorid.transport.stream import stream_delay

pytestmark = pytest.mark.serial

UNO_MOTOR = DCMotor(J=2e-5, b=1e-5, R=3.0, L=1.5e-3, K1=0.03, K2=0.03)
PRBS_1K = PRBS(high=9.0, low=3.0, order=7, clock_period=10, seed=1)


@contextmanager
def served(device: EmulatedDevice | None = None, faults: LinkFaults | None = None,
           **kw) -> Iterator[PtyDeviceServer]:
    server = PtyDeviceServer(device or EmulatedDevice(UNO_MOTOR, encoder_cpr=4000), faults,
                             **kw)
    stop = threading.Event()
    thread = threading.Thread(target=server.serve_forever, args=(stop,), daemon=True)
    thread.start()
    try:
        yield server
    finally:
        stop.set()
        thread.join(timeout=2)
        server.close()


def wait_for(condition, timeout: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


def collect(transport, request):
    blocks = list(transport.run(request))
    cat = {k: np.concatenate([getattr(b, k) for b in blocks]) for k in ("t", "u", "y")}
    return blocks, cat, transport.last_stats


def test_handshake_reports_the_device_calibration():
    with served() as server, create_transport("serial", port=server.path) as tr:
        info = tr.info
    assert info.transport == "serial"
    assert info.name == f"{server.path} at 1000000 baud"
    assert (info.protocol_version, info.firmware_version) == (2, "0.2.0")
    assert (info.encoder_cpr, info.pwm_max, info.supply_voltage) == (4000, 255, 12.0)
    assert (info.min_sample_period, info.max_sample_period, info.max_block) == (1e-4, 1.0, 32)
    assert info.clock_hz == 16_000_000 and info.extra["last_fault"] == "NONE"


def test_prbs_at_1khz_arrives_complete_in_si_units_on_the_device_clock():
    n = 800  # 0.8 s: longer than the 500 ms watchdog, so host heartbeats must flow
    request = ExperimentRequest(5, 0.001, n, PRBS_1K, 10.0, block_size=32)
    with served() as server, SerialTransport(server.path) as tr:
        blocks, s, stats = collect(tr, request)
    assert (stats.n_received, stats.gaps, stats.missing_samples) == (n, 0, 0)
    assert stats.done_reason == "complete" and stats.n_blocks == 25
    assert [b.seq for b in blocks] == list(range(25))
    assert stats.link["crc_errors"] == stats.link["cobs_errors"] == 0
    duty = PRBS_1K.duty(n, 12.0, 255)
    np.testing.assert_array_equal(s["u"], duty * (12.0 / 255))
    np.testing.assert_allclose(np.diff(s["t"]), 0.001, atol=1e-12)
    # the speed is the encoder count difference of the exact ZOH motor
    x, _ = UNO_MOTOR.discretize(0.001).simulate(duty * (12.0 / 255))
    counts = np.floor(x[:n, 2] * 4000 / (2 * math.pi))
    expected = np.diff(counts, prepend=0) * 2 * math.pi / (4000 * 0.001)
    assert np.abs(s["y"] - expected).max() <= 2 * math.pi / 4 + 1e-9  # within one count


def test_two_experiments_in_a_row_share_the_device_clock():
    step = Step(6.0, delay=5)
    with served() as server, SerialTransport(server.path) as tr:
        _, a, sa = collect(tr, ExperimentRequest(1, 0.001, 100, step, 10.0))
        _, b, sb = collect(tr, ExperimentRequest(2, 0.0005, 100, step, 10.0))
    assert sa.gaps == sb.gaps == 0
    assert b["t"][0] > a["t"][-1]
    np.testing.assert_allclose(np.diff(b["t"]), 0.0005, atol=1e-12)
    assert a["u"][4] == 0 and a["u"][5] == pytest.approx(round(6 / 12 * 255) * 12 / 255)


def test_device_clock_wrap_is_unwrapped():
    start = (2**32 - 500_000) / 1e6  # 0.5 s before the 32-bit microsecond counter wraps
    with served(start_time=start) as server, SerialTransport(server.path) as tr:
        _, s, stats = collect(tr, ExperimentRequest(1, 0.001, 1000, Step(3.0), 10.0,
                                                    block_size=8))
    assert stats.gaps == 0
    np.testing.assert_allclose(np.diff(s["t"]), 0.001, atol=1e-9)
    assert s["t"][-1] > 2**32 / 1e6


def test_dropped_block_is_a_counted_gap_and_the_run_goes_on():
    device = EmulatedDevice(UNO_MOTOR, encoder_cpr=4000,
                            faults=DeviceFaults(drop_blocks=frozenset({3})))
    with served(device) as server, SerialTransport(server.path) as tr:
        blocks, _, stats = collect(tr, ExperimentRequest(1, 0.001, 200, PRBS_1K, 10.0,
                                                         block_size=20))
    assert (stats.gaps, stats.missing_samples, stats.n_received) == (1, 20, 180)
    assert stats.done_reason == "complete"
    assert [b.k0 for b in blocks][:4] == [0, 20, 40, 80]


def test_garbage_between_frames_is_counted_and_loses_nothing():
    with served(faults=LinkFaults(garbage_every=3, seed=4)) as server, \
            SerialTransport(server.path) as tr:
        _, _, stats = collect(tr, ExperimentRequest(1, 0.001, 300, PRBS_1K, 10.0,
                                                    block_size=10))
        sent = server.garbage_sent
    assert (stats.gaps, stats.n_received) == (0, 300)
    link = stats.link
    assert link["garbage_bytes"] > 0
    assert link["resyncs"] == link["crc_errors"] + link["cobs_errors"] + link["oversize"] > 5
    assert link["garbage_bytes"] <= sent


def test_corrupted_frames_are_dropped_and_their_samples_counted_missing():
    with served(faults=LinkFaults(corrupt_every=5)) as server, \
            SerialTransport(server.path) as tr:
        blocks, _, stats = collect(tr, ExperimentRequest(1, 0.001, 400, PRBS_1K, 10.0,
                                                         block_size=20))
    # blocks 5, 10, 15, 20 (seq 4, 9, 14, 19: the last one too) never arrive
    assert [b.seq for b in blocks] == [q for q in range(20) if q % 5 != 4]
    assert (stats.gaps, stats.missing_samples, stats.n_received) == (4, 80, 320)
    assert stats.link["crc_errors"] + stats.link["cobs_errors"] == 4
    assert stats.done_reason == "complete"


def test_stall_raises_a_timeout_naming_experiment_and_sample():
    device = EmulatedDevice(UNO_MOTOR, encoder_cpr=4000, faults=DeviceFaults(stall_at=45))
    with served(device) as server, SerialTransport(server.path, stall_timeout=0.2) as tr:
        got = []
        t0 = time.monotonic()
        with pytest.raises(StallTimeout) as err:
            for block in tr.run(ExperimentRequest(7, 0.001, 500, PRBS_1K, 10.0,
                                                  block_size=10)):
                got.append(block)
        waited = time.monotonic() - t0
        assert wait_for(lambda: not device.running), "STOP did not reach the device"
    message = str(err.value)
    assert "experiment 7" in message and "sample 40 of 500" in message
    assert sum(len(b) for b in got) == 40
    assert waited < 1.5
    assert tr.last_stats.n_received == 40


def test_device_that_vanishes_mid_experiment_is_a_clear_error_within_a_second():
    device = EmulatedDevice(UNO_MOTOR, encoder_cpr=4000, faults=DeviceFaults(disconnect_after=0))
    with served(device) as server:
        tr = SerialTransport(server.path)
        tr.open()
        got, last = [], None
        with pytest.raises(LinkLost) as err:
            for block in tr.run(ExperimentRequest(1, 0.001, 400, PRBS_1K, 10.0,
                                                  block_size=20)):
                got.append(block)
                last = time.monotonic()
        lost_after = time.monotonic() - last
        tr.close()
    assert server.path in str(err.value) and "check the cable" in str(err.value)
    assert sum(len(b) for b in got) == 200  # every sample sent before the device vanished
    assert lost_after < 1.0


def test_wrong_protocol_version_is_refused_naming_both():
    device = EmulatedDevice(faults=DeviceFaults(protocol_version=3))
    with served(device) as server, pytest.raises(ProtocolMismatch) as err:
        SerialTransport(server.path).open()
    assert "protocol version 3" in str(err.value) and "versions 1 and 2" in str(err.value)
    assert "make -C firmware flash" in str(err.value)


def test_device_of_a_later_protocol_with_another_info_layout_is_refused():
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)

    def future_device() -> None:  # answers anything with a 40-byte INFO of version 3
        decoder = StreamDecoder()
        while not decoder.feed(os.read(master, 256)):
            pass
        os.write(master, encode_frame(bytes([0x02, 3]) + bytes(range(1, 39))))

    thread = threading.Thread(target=future_device, daemon=True)
    thread.start()
    try:
        with pytest.raises(ProtocolMismatch, match="protocol version 3, this motorid speaks "
                                                   "versions 1 and 2"):
            SerialTransport(path, handshake_timeout=2.0).open()
    finally:
        thread.join(timeout=2)
        os.close(master)
        os.close(slave)


def test_no_answer_names_port_baud_and_what_to_check():
    master, slave = os.openpty()  # a port with nothing behind it
    path = os.ttyname(slave)
    try:
        t0 = time.monotonic()
        with pytest.raises(HandshakeTimeout) as err:
            SerialTransport(path, baud=115200, handshake_timeout=0.3).open()
        assert time.monotonic() - t0 < 1.0
    finally:
        os.close(master)
        os.close(slave)
    message = str(err.value)
    assert f"no answer from {path} at 115200 baud" in message
    assert "cable" in message and "make -C firmware flash" in message
    assert "\n" not in message


def test_missing_port_is_one_line():
    with pytest.raises(DeviceNotFound, match=r"serial port /dev/ttyMOTORID9 does not exist; "
                                             r".*motorid ports"):
        SerialTransport("/dev/ttyMOTORID9").open()


def test_busy_port_is_one_line():
    with served() as server, SerialTransport(server.path):
        with pytest.raises(DeviceNotFound, match=r"is busy: another program"):
            SerialTransport(server.path).open()


def test_permission_denied_points_at_the_dialout_group():
    # the error pyserial raises for EACCES (tests run as root cannot provoke it)
    err = serial.SerialException(errno.EACCES, "could not open port /dev/ttyACM0: "
                                 "[Errno 13] Permission denied: '/dev/ttyACM0'")
    line = open_error_line("/dev/ttyACM0", err)
    assert line.startswith("permission denied opening /dev/ttyACM0")
    assert "dialout" in line


def test_socket_url_with_nothing_listening_is_one_line():
    with pytest.raises(DeviceNotFound, match="cannot open serial port socket://127.0.0.1:9"):
        SerialTransport("socket://127.0.0.1:9").open()


def test_latched_fault_is_reported_as_a_warning_and_cleared():
    device = EmulatedDevice(UNO_MOTOR, encoder_cpr=4000)
    device.latched_fault = FaultCode.HOST_TIMEOUT
    with served(device) as server:
        with pytest.warns(RuntimeWarning, match="HOST_TIMEOUT"), \
                SerialTransport(server.path) as tr:
            assert tr.info.extra["last_fault"] == "HOST_TIMEOUT"
        assert device.latched_fault == FaultCode.NONE


def test_excitation_the_device_cannot_generate_is_refused():
    with served() as server, SerialTransport(server.path) as tr:
        with pytest.raises(UnsupportedRequest,
                           match="knows step, prbs, square and ramp; multisine"):
            list(tr.run(ExperimentRequest(1, 0.001, 100, Multisine(1.0), 10.0)))


def test_stream_faster_than_the_baud_rate_is_refused():
    with served() as server, SerialTransport(server.path, baud=115200) as tr:
        with pytest.raises(UnsupportedRequest, match="kbit/s, more than .* 115200 baud"):
            list(tr.run(ExperimentRequest(1, 0.0001, 1000, PRBS_1K, 10.0)))


def test_leaving_an_experiment_early_stops_the_device():
    device = EmulatedDevice(UNO_MOTOR, encoder_cpr=4000)
    with served(device) as server, SerialTransport(server.path) as tr:
        for block in tr.run(ExperimentRequest(1, 0.001, 5000, PRBS_1K, 10.0)):
            assert device.running
            assert block.k0 == 0
            break
        assert wait_for(lambda: not device.running)


@pytest.mark.parametrize(("kw", "match"), [
    (dict(port=""), "port is empty"), (dict(port="/dev/ttyACM0", baud=0), "baud must be"),
])
def test_bad_arguments_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        SerialTransport(**kw)


# -- both protocol versions ----------------------------------------------------------------
class _Tap:
    """A pty between the host and the emulated device that records what each side sent
    (decoded, with the framing it passed) and can inject bytes towards the host."""

    def __init__(self, device: EmulatedDevice) -> None:
        self.server = PtyDeviceServer(device)
        self.from_host = StreamDecoder(versions=(2, 1))
        self.seen: list[tuple[int, bytes]] = []
        original = self.server.decoder.feed

        def feed(data: bytes) -> list[bytes]:
            self.seen += self.from_host.feed_versioned(data)
            return original(data)

        self.server.decoder.feed = feed  # type: ignore[method-assign]

    def inject(self, data: bytes) -> None:
        os.write(self.server._master, data)


@contextmanager
def tapped(device: EmulatedDevice) -> Iterator[_Tap]:
    tap = _Tap(device)
    stop = threading.Event()
    thread = threading.Thread(target=tap.server.serve_forever, args=(stop,), daemon=True)
    thread.start()
    try:
        yield tap
    finally:
        stop.set()
        thread.join(timeout=2)
        tap.server.close()


@pytest.mark.parametrize("version", [2, 1])
def test_the_host_negotiates_the_devices_version_and_then_speaks_only_it(version):
    device = EmulatedDevice(UNO_MOTOR, encoder_cpr=4000, protocol_version=version)
    with tapped(device) as tap, SerialTransport(tap.server.path) as tr:
        assert tr.info.protocol_version == version == tr.protocol_version
        blocks = list(tr.run(ExperimentRequest(1, 0.001, 100, Step(3.0), 10.0,
                                               block_size=10)))
        assert sum(len(b) for b in blocks) == 100 and tr.last_stats.done_reason == "complete"
    hellos = [(v, p[1]) for v, p in tap.seen if p[0] == 0x01]
    assert hellos[0] == (2, 2)  # HELLO(2) framed as v2 first
    if version == 1:
        assert hellos[:2] == [(2, 2), (1, 1)]  # then HELLO(1) framed as v1, 250 ms later
    after = [v for v, p in tap.seen if p[0] != 0x01]
    assert after and set(after) == {version}  # RUN, HEARTBEAT, STOP: the device's framing
    # a v1 device answered the v2 HELLO it could not check with NACK(0, BAD_CRC) in v1
    # framing, which the host ignored (counted nowhere as a message: it is a valid NACK)
    assert tr.last_stats.link["crc_errors"] == 0


def test_after_the_handshake_a_frame_of_the_other_version_is_a_crc_error():
    device = EmulatedDevice(UNO_MOTOR, encoder_cpr=4000)
    with tapped(device) as tap, SerialTransport(tap.server.path) as tr:
        before = tr.decoder.counters.crc_errors
        # a valid v1 frame (a FAULT) and the v1 defect: zero bytes before a v1-valid payload
        tap.inject(encode_frame(bytes([0x12, 1, 0, 0, 0, 0]), 1))
        zeros = bytes(3) + bytes([0x12, 1, 0, 0, 0, 0])
        tap.inject(encode_frame(zeros, 1))
        blocks = list(tr.run(ExperimentRequest(1, 0.001, 50, Step(3.0), 10.0, block_size=10)))
        assert sum(len(b) for b in blocks) == 50  # neither frame was taken as a FAULT
        assert tr.decoder.counters.crc_errors - before == 2
        assert tr.bad_messages == 0  # rejected by the framing, not by the message layer


def test_an_info_in_the_other_versions_framing_is_not_taken():
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    info1 = EmulatedDevice(protocol_version=1).info().pack(1)

    def confused_device() -> None:  # answers every frame with a v1 INFO framed as v2
        decoder = StreamDecoder(versions=(1, 2))
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline:
            try:
                data = os.read(master, 256)
            except OSError as e:  # EIO: the test closed the host's end, the link is gone
                if e.errno == errno.EIO:
                    return
                raise
            if decoder.feed(data):
                os.write(master, encode_frame(info1, 2))

    thread = threading.Thread(target=confused_device, daemon=True)
    thread.start()
    try:
        tr = SerialTransport(path, handshake_timeout=0.6)
        with pytest.raises(HandshakeTimeout):
            tr.open()
        assert tr.bad_messages >= 1
    finally:
        os.close(slave)
        thread.join(timeout=5)
        os.close(master)


def test_a_v2_request_to_a_v1_device_is_refused_before_anything_is_sent():
    device = EmulatedDevice(UNO_MOTOR, encoder_cpr=4000, protocol_version=1)
    with tapped(device) as tap, SerialTransport(tap.server.path) as tr:
        sent = len(tap.seen)
        with pytest.raises(UnsupportedRequest) as err:
            list(tr.run(ExperimentRequest(1, 0.001, None, Step(3.0), 10.0)))
        line = str(err.value)
        assert "a continuous experiment" in line and "make -C firmware flash" in line
        # the next experiment's RUN is the first RUN the device ever got
        blocks = list(tr.run(ExperimentRequest(2, 0.001, 20, Step(3.0), 10.0, block_size=10)))
        assert sum(len(b) for b in blocks) == 20
        runs = [p for _, p in tap.seen[sent:] if p[0] == 0x03]
        assert len(runs) == 1 and runs[0][1] == 2  # experiment_id 2


def test_the_current_calibration_and_capabilities_reach_the_device_info():
    device = EmulatedDevice(UNO_MOTOR, encoder_cpr=4000,
                            current_sensor=CurrentSensor(1000.0, 0.0, 5000.0, 10,
                                                         bidirectional=False),
                            setpoint_buffer=100)
    with served(device) as server, SerialTransport(server.path) as tr:
        info = tr.info
    assert info.capabilities == {"current", "stream", "closed_loop", "continuous"}
    assert info.setpoint_buffer == 100
    assert info.current_sensor == CurrentSensor(1000.0, 0.0, 5000.0, 10, bidirectional=False)
    assert info.to_dict()["current_sensor"]["bidirectional"] is False


def test_a_runaway_is_one_line_naming_the_swap_and_the_output_is_zero():
    device = EmulatedDevice(UNO_MOTOR, encoder_cpr=4000, faults=DeviceFaults(swap_encoder=True))
    gains = SpeedLoopGains(kp=200, ki=4, shift=6, runaway_samples=20, runaway_margin=1)
    request = ExperimentRequest(1, 0.001, 2000, Step(50.0, delay=3), 10.0, mode="closed_loop",
                                controller=gains)
    with served(device) as server, SerialTransport(server.path) as tr:
        with pytest.raises(DeviceFault) as err:
            list(tr.run(request))
        stats = tr.last_stats
    assert "RUNAWAY" in str(err.value) and "encoder's A and B" in str(err.value)
    assert stats.done_reason == "fault" and not device.running
    assert stats.n_received < 100


def test_a_busy_consumer_does_not_starve_a_streamed_experiment():
    # the sender is paced by what the link's reader sees, not by the consumer: a consumer
    # that sits on its first block for 1.2 s (longer than the device's 256-setpoint buffer)
    # still finds every value applied
    device = EmulatedDevice(UNO_MOTOR, encoder_cpr=4000)
    values = np.tile(np.linspace(-3.0, 3.0, 50), 30)  # 1500 values
    lead = stream_delay(0.001)
    request = ExperimentRequest(1, 0.001, lead + 1500, None, 10.0,
                                source=iter(values.tolist()))
    with served(device) as server, SerialTransport(server.path) as tr:
        blocks = []
        for block in tr.run(request):
            if not blocks:
                deadline = time.monotonic() + 1.2
                while time.monotonic() < deadline:  # busy, holding no lock of the transport
                    pass
            blocks.append(block)
        stats = tr.last_stats
    assert stats.underruns == 0 and stats.done_reason == "complete"
    u = np.concatenate([b.u for b in blocks])
    np.testing.assert_allclose(u[lead:], np.rint(values / 12.0 * 255) * 12.0 / 255)
    assert np.all(u[:lead] == 0)
