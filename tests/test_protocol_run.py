"""Messages round trip, and RUN built from an ExperimentRequest and the device's INFO."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motorid.protocol.messages import (
    Channel,
    Done,
    ExcitationKind,
    Fault,
    Info,
    Mode,
    ProtocolError,
    Run,
    Samples,
    decode_device_message,
    decode_host_message,
)
from motorid.rig import CurrentSensor
from motorid.signals import PRBS, Chirp, Ramp, Square, Step
from motorid.speed_loop import SpeedLoopGains
from motorid.transport.base import DeviceInfo, ExperimentRequest, UnsupportedRequest
from motorid.transport.calibration import Calibration
from motorid.transport.device import build_run, default_block_size, device_info_from

UNO = DeviceInfo("serial", "/dev/ttyACM0 at 1000000 baud", 2e-4, 1e-2, max_block=32,
                 encoder_cpr=4000, pwm_max=255, supply_voltage=12.0)

u8, u16, u32 = st.integers(0, 255), st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF)
i16 = st.integers(-32768, 32767)


_RUN_V1 = ("experiment_id sample_period_us n_samples block_size limit_duty host_timeout_ms "
           "kind delay high order taps seed clock_period low").split()


@settings(derandomize=True, max_examples=100, deadline=None)
@given(st.tuples(u16, u32, st.integers(1, 0xFFFF), u8, u16, u16, u8, u16, i16, u8, u16, u16,
                 u16, i16))
def test_run_round_trips_in_v1(values):
    fields = dict(zip(_RUN_V1, values, strict=True))
    if fields["kind"] == 1:
        fields["low"] = 0  # a v1 STEP has only its level
    run = Run(**fields)
    assert len(run.pack(1)) == 30
    assert decode_host_message(run.pack(1), 1) == run


@settings(derandomize=True, max_examples=100, deadline=None)
@given(st.tuples(u16, u32, u32, u8, u16, u16, u8, u8, u8, u32, u16, i16, i16, u8, u16, u16,
                 u16, i16))
def test_run_round_trips_in_v2(values):
    names = ("experiment_id sample_period_us n_samples block_size limit_duty host_timeout_ms "
             "mode channels kind repeat delay low high order taps seed clock_period "
             "underrun_duty").split()
    run = Run(**dict(zip(names, values, strict=True)))
    assert len(run.pack(2)) == 38
    assert decode_host_message(run.pack(2), 2) == run


def test_a_v2_run_is_refused_in_v1_naming_the_field():
    run = Run(1, 1000, 100, 10, 255, 0, kind=1, high=5, channels=1)
    with pytest.raises(ProtocolError, match="field channels = 1 does not exist in protocol v1"):
        run.pack(1)
    with pytest.raises(ProtocolError, match="continuous"):
        Run(1, 1000, 0, 10, 255, 0, kind=1, high=5).pack(1)
    # v1's STEP level is v2's high
    assert Run(1, 1000, 5, 1, 255, 0, kind=1, level=7) == Run(1, 1000, 5, 1, 255, 0, kind=1,
                                                                high=7)


@settings(derandomize=True, max_examples=100, deadline=None)
@given(u16, u16, u32, u16, st.lists(st.tuples(i16, i16), min_size=1, max_size=32))
def test_samples_round_trip(exp, seq, t0, k0, pairs):
    u, d = (np.array(x, dtype=np.int16) for x in zip(*pairs, strict=True))
    msg = Samples(exp, seq, t0, k0, u, d)
    back = decode_device_message(msg.pack())
    assert back == msg and back.u.dtype == np.int16 and len(msg.pack()) == 12 + 4 * len(u)


@pytest.mark.parametrize("msg", [
    Info(1, 0, 1, 0, 16_000_000, 200, 10_000, 4000, 255, 12_000, 32, 0),
    Done(3, 500, 63, 1, 2, 0), Fault(1, 500_000),
])
def test_device_messages_round_trip_and_refuse_a_wrong_length(msg):
    payload = msg.pack()
    assert decode_device_message(payload) == msg
    with pytest.raises(ProtocolError, match=f"{msg.TYPE.name} body is"):
        decode_device_message(payload + b"\x00")
    with pytest.raises(ProtocolError, match="body is"):
        decode_device_message(payload[:-1])


def test_unknown_types_are_refused_by_direction():
    with pytest.raises(ProtocolError, match="unknown host message type 0x10"):
        decode_host_message(bytes([0x10]))
    with pytest.raises(ProtocolError, match="unknown device message type 0x01"):
        decode_device_message(bytes([0x01, 0x01]))
    with pytest.raises(ProtocolError, match="empty payload"):
        decode_device_message(b"")


def test_step_becomes_duty_counts_and_limit_rounded_alike():
    run = build_run(ExperimentRequest(70_000, 0.001, 500, Step(6.0, delay=10), 10.0), UNO)
    assert run == Run(experiment_id=70_000 & 0xFFFF, sample_period_us=1000, n_samples=500,
                      block_size=20, limit_duty=212, host_timeout_ms=500,
                      kind=ExcitationKind.STEP, delay=10, level=128)


def test_prbs_carries_the_lfsr_definition():
    exc = PRBS(high=9.0, low=3.0, order=9, clock_period=10, seed=5, delay=2)
    run = build_run(ExperimentRequest(1, 0.0005, 1000, exc, 9.0, block_size=32), UNO)
    assert (run.kind, run.order, run.taps, run.seed, run.clock_period, run.delay) == (
        ExcitationKind.PRBS, 9, 0x110, 5, 10, 2)
    assert (run.low, run.high, run.limit_duty, run.block_size) == (64, 191, 191, 32)


def test_a_signal_at_the_limit_is_never_clamped():
    for volts in np.linspace(0.01, 12.0, 300):
        run = build_run(ExperimentRequest(1, 0.001, 10, Step(volts), volts), UNO)
        assert abs(run.high) <= run.limit_duty


@pytest.mark.parametrize(("period", "blocks"), [(1e-4, 32), (1e-3, 20), (0.01, 2), (0.1, 1)])
def test_default_block_spans_about_20_ms(period, blocks):
    assert default_block_size(period, 32) == blocks


@pytest.mark.parametrize(("request_", "match", "version"), [
    (ExperimentRequest(1, 0.001, 100, Chirp(), 5.0), "knows step and prbs; chirp", 1),
    (ExperimentRequest(1, 0.001, 100, Chirp(), 5.0), "knows step, prbs, square and ramp; "
                                                     "chirp needs the sim", 2),
    (ExperimentRequest(1, 0.0010005, 100, Step(), 5.0), "not a whole number of microseconds",
     2),
    (ExperimentRequest(1, 0.001, 70_000, Step(), 5.0), "above the protocol's 65535", 1),
    (ExperimentRequest(1, 0.001, 100, Step(), 5.0, block_size=33), r"accepts .*\(1..32\)",
     2),
    (ExperimentRequest(1, 0.001, 100, Step(delay=70_000), 5.0), "delay 70000 is outside", 2),
])
def test_requests_the_protocol_cannot_carry_are_refused(request_, match, version):
    with pytest.raises(UnsupportedRequest, match=match):
        build_run(request_, UNO, version)


def test_info_becomes_si_device_info():
    info = Info(1, 0, 2, 7, 16_000_000, 200, 10_000, 4000, 255, 12_000, 32, 1)
    d = device_info_from(info, "serial", "x")
    assert (d.min_sample_period, d.max_sample_period, d.supply_voltage) == (2e-4, 0.01, 12.0)
    assert d.firmware_version == "0.2.7" and d.extra["last_fault"] == "HOST_TIMEOUT"


# -- v2 requests ---------------------------------------------------------------------------
UNO_V2 = DeviceInfo("serial", "uno", 2e-4, 1e-2, max_block=58, encoder_cpr=1200, pwm_max=256,
                    supply_voltage=12.0, protocol_version=2,
                    capabilities=frozenset({"current", "stream", "closed_loop", "continuous"}),
                    setpoint_buffer=128,
                    current_sensor=CurrentSensor(185.0, 2500.0, 5000.0, 10))
GAINS = SpeedLoopGains(kp=64, ki=8, shift=6, runaway_samples=50, runaway_margin=2)


def test_square_ramp_repeat_and_the_current_column_build_their_run():
    square = build_run(ExperimentRequest(2, 0.001, 1000, Square(6.0, -3.0, 25, delay=4), 10.0,
                                         current=True, repeat=300), UNO_V2)
    assert (square.kind, square.high, square.low, square.clock_period, square.delay) == (
        ExcitationKind.SQUARE, 128, -64, 25, 4)
    assert (square.channels, square.repeat, square.mode) == (Channel.CURRENT, 300, 0)
    assert square.block_size == 20  # 20 ms, within the 38 rows of 6 bytes
    ramp = build_run(ExperimentRequest(3, 0.001, None, Ramp(-2.0, 9.0, 400), 10.0), UNO_V2)
    assert (ramp.kind, ramp.low, ramp.high, ramp.clock_period, ramp.n_samples) == (
        ExcitationKind.RAMP, -43, 192, 400, 0)  # n_samples 0: continuous
    big = ExperimentRequest(1, 2e-4, 100, Step(1.0), 5.0, current=True, block_size=39)
    with pytest.raises(UnsupportedRequest, match=r"with these columns \(1..38\)"):
        build_run(big, UNO_V2)


def test_a_closed_loop_run_carries_setpoints_and_the_setpoint_column():
    request = ExperimentRequest(4, 0.001, 500, Step(50.0, delay=10), 10.0, mode="closed_loop",
                                controller=GAINS)
    run = build_run(request, UNO_V2)
    # 50 rad/s · 1200 counts/rev · 1 ms / 2π · 16 = 152.8 → 153
    assert (run.mode, run.kind, run.high, run.delay) == (Mode.CLOSED_LOOP, 1, 153, 10)
    assert run.channels == Channel.SETPOINT and run.limit_duty == 213
    fast = ExperimentRequest(4, 0.01, 500, Step(20_000.0), 10.0, mode="closed_loop",
                             controller=GAINS)
    with pytest.raises(UnsupportedRequest, match=r"setpoint 20000 rad/s is beyond .*±1072"):
        build_run(fast, UNO_V2)


def test_a_default_block_leaves_room_in_the_frame_for_a_reply():
    # at 5 kHz a 20 ms block would be 100 rows; in closed loop with the current a row is
    # 8 bytes and a frame holds 29: by default a block takes 21 (three quarters), so that
    # an ACK or HEARTBEAT queued beside it does not make the device drop it
    request = ExperimentRequest(4, 2e-4, 5000, Step(50.0, delay=10), 10.0, mode="closed_loop",
                                controller=GAINS, current=True)
    assert build_run(request, UNO_V2).block_size == 21 == 3 * 29 // 4
    open_loop = ExperimentRequest(4, 2e-4, 5000, Step(5.0), 10.0)
    assert build_run(open_loop, UNO_V2).block_size == 43 == 3 * 58 // 4
    explicit = ExperimentRequest(4, 2e-4, 5000, Step(5.0), 10.0, block_size=58)
    assert build_run(explicit, UNO_V2).block_size == 58


def test_a_streamed_run_starts_after_its_lead_and_keeps_blocks_small_for_its_buffer():
    request = ExperimentRequest(5, 0.0005, None, None, 10.0, source=iter([1.0]),
                                underrun_voltage=-1.0)
    run = build_run(request, UNO_V2)
    assert (run.kind, run.delay, run.underrun_duty, run.n_samples) == (
        ExcitationKind.STREAM, 500, -21, 0)  # 250 ms at 0.5 ms
    assert run.block_size == 32 == UNO_V2.setpoint_buffer // 4


@pytest.mark.parametrize(("request_", "what"), [
    (ExperimentRequest(1, 0.001, 100, Step(), 5.0, current=True), "the current channel"),
    (ExperimentRequest(1, 0.001, None, Step(), 5.0), "a continuous experiment"),
    (ExperimentRequest(1, 0.001, 100, None, 5.0, source=[1.0]), "host-streamed setpoints"),
    (ExperimentRequest(1, 0.001, 100, Step(3.0), 5.0, mode="closed_loop", controller=GAINS),
     "closed-loop speed control"),
    (ExperimentRequest(1, 0.001, 100, Square(), 5.0), "the square excitation"),
    (ExperimentRequest(1, 0.001, 100, Step(), 5.0, repeat=10), "a repeated excitation"),
])
def test_a_v1_device_refuses_what_needs_v2_in_one_line_naming_the_firmware_update(request_,
                                                                                  what):
    with pytest.raises(UnsupportedRequest) as err:
        build_run(request_, UNO, 1)
    line = str(err.value)
    assert what in line and "protocol v1" in line and "make -C firmware flash" in line
    assert "\n" not in line


def test_v2_info_becomes_capabilities_and_the_current_calibration():
    info = Info(2, 0, 2, 0, 16_000_000, 200, 32767, 1200, 256, 12_000, 32, 0,
                capabilities=0b1011, setpoint_buffer=64, current_ref_mv=5000,
                current_adc_bits=10, current_mv_per_a=1000, current_zero_mv=0,
                current_sense=2)
    d = device_info_from(info, "serial", "x")
    assert d.capabilities == {"current", "stream", "continuous"} and d.setpoint_buffer == 64
    assert d.current_sensor == CurrentSensor(1000.0, 0.0, 5000.0, 10, bidirectional=False)
    assert d.to_dict()["capabilities"] == ["continuous", "current", "stream"]
    assert d.to_dict()["current_sensor"]["mv_per_a"] == 1000.0
    v1 = device_info_from(Info(1, 0, 1, 0, 16_000_000, 200, 10_000, 4000, 255, 12_000, 32, 0),
                          "serial", "x")
    assert v1.capabilities == frozenset() and v1.current_sensor is None
    # a CURRENT bit without a usable calibration is no current channel
    broken = device_info_from(Info(2, 0, 2, 0, 1, 200, 1000, 1, 1, 1, 1, 0, capabilities=1),
                              "serial", "x")
    assert broken.capabilities == frozenset()


def test_the_calibration_converts_a_magnitude_sensor_by_the_sign_of_the_duty():
    cal = Calibration(0.001, 12.0, 256, 1200, CurrentSensor(1000.0, 0.0, 5000.0, 10,
                                                            bidirectional=False))
    amps = cal.amps(np.array([204, 204, 204]), np.array([10, 0, -10]))
    np.testing.assert_allclose(amps, np.array([1, 1, -1]) * (204.5 * 5000 / 1024 / 1000))
    np.testing.assert_allclose(cal.setpoint_speed(cal.setpoint(np.array([50.0]))), [50.0],
                               atol=cal.setpoint_speed(np.array([1]))[0])


@pytest.mark.parametrize(("kw", "match"), [
    (dict(mode="closed_loop"), "needs a controller"),
    (dict(controller=GAINS), "a controller is for mode='closed_loop'"),
    (dict(mode="sideways"), "mode must be one of open_loop, closed_loop"),
    (dict(source=[1.0]), "either an excitation .* or a source"),
    (dict(repeat=-1), "repeat must be an integer"),
    (dict(underrun_voltage=9.0), "underrun_voltage 9 V is beyond the voltage limit 5 V"),
])
def test_bad_requests_are_refused_in_one_line(kw, match):
    with pytest.raises(ValueError, match=match):
        ExperimentRequest(1, 0.001, 100, Step(), 5.0, **kw)
