"""EmulatedDevice: the device side of protocol v2 (and v1) as a state machine, on its own clock."""

from __future__ import annotations

import math

import numpy as np
import pytest

from motorid.emulator.device import DeviceFaults, EmulatedDevice, run_duty
from motorid.motor import PAPER_MOTOR, DCMotor
from motorid.protocol.messages import (
    Ack,
    Capability,
    Channel,
    Control,
    DeviceHeartbeat,
    Done,
    DoneReason,
    ErrorCode,
    ExcitationKind,
    Fault,
    FaultCode,
    Heartbeat,
    Hello,
    Info,
    MessageType,
    Nack,
    Run,
    Samples,
    Setpoints,
    Stop,
)
from motorid.rig import CurrentSensor, MotorRig, RigOptions
from motorid.signals import PRBS, Ramp, Square, Step
from motorid.speed_loop import SpeedLoopGains, run_loop
from motorid.transport.base import DeviceInfo, ExperimentRequest
from motorid.transport.device import build_run

INFO = DeviceInfo("serial", "emulator", 1e-4, 1.0, max_block=32, encoder_cpr=16384,
                  pwm_max=255, supply_voltage=12.0)


def make_run(**kw) -> Run:
    fields = dict(experiment_id=1, sample_period_us=1000, n_samples=100, block_size=10,
                  limit_duty=255, host_timeout_ms=500, kind=ExcitationKind.STEP, delay=1,
                  level=100)
    fields.update(kw)
    return Run(**fields)


def drive(dev: EmulatedDevice, run: Run, t_start: float = 0.0, heartbeat: float = 0.1):
    """Accept ``run`` at ``t_start`` and poll it to the end, heartbeating like a host."""
    out = dev.receive(run, t_start)
    assert out == [Ack(MessageType.RUN)]
    t, next_hb = t_start, t_start + heartbeat
    while dev.running:
        t = dev.next_event_time()
        while next_hb < t:
            out += dev.receive(Heartbeat(), next_hb)
            next_hb += heartbeat
        out += dev.poll(t)
    return out, t


def samples_of(messages) -> tuple[np.ndarray, np.ndarray, list[Samples]]:
    blocks = [m for m in messages if isinstance(m, Samples)]
    return (np.concatenate([b.u for b in blocks]), np.concatenate([b.dcount for b in blocks]),
            blocks)


@pytest.mark.parametrize("excitation", [
    Step(1.0, delay=1), Step(-3.3, delay=0), Step(11.9, delay=57),
    PRBS(), PRBS(high=6.0, low=-2.0, order=5, clock_period=3, seed=9, delay=4),
    PRBS(high=9.0, low=3.0, order=16, clock_period=1, seed=0xACE1, delay=0),
    PRBS(high=1.0, low=0.0, order=2, clock_period=7, seed=3, delay=1),
])
def test_device_generates_the_hosts_duty_sequence_bit_for_bit(excitation):
    request = ExperimentRequest(3, 0.001, 700, excitation, 12.0)
    run = build_run(request, INFO)
    expected = excitation.duty(700, 12.0, 255)
    assert np.array_equal(run_duty(run), expected)
    out, _ = drive(EmulatedDevice(), run)
    u, _, _ = samples_of(out)
    assert np.array_equal(u, expected)


def test_duty_is_clamped_to_the_limit():
    out, _ = drive(EmulatedDevice(), make_run(level=200, limit_duty=120))
    u, _, _ = samples_of(out)
    assert u[0] == 0 and set(u[1:].tolist()) == {120}


def test_encoder_counts_follow_the_exact_zoh_motor():
    cpr, dt = 16384, 0.01
    excitation = PRBS(high=6.0, low=-6.0, order=6, clock_period=4)
    run = build_run(ExperimentRequest(1, dt, 400, excitation, 12.0), INFO)
    out, _ = drive(EmulatedDevice(PAPER_MOTOR, encoder_cpr=cpr), run)
    u, dcount, _ = samples_of(out)
    volts = u * 12.0 / 255
    x, _ = PAPER_MOTOR.discretize(dt).simulate(volts)
    counts = np.floor(x[:400, 2] * cpr / (2 * math.pi))
    expected = np.diff(counts, prepend=0)
    assert np.abs(dcount - expected).max() <= 1  # the same floor, up to rounding at an edge
    assert np.mean(dcount == expected) > 0.99
    assert dcount[0] == 0 and dcount[1] == 0  # at rest, then u[0] = PRBS acts from k = 1


def test_mean_speed_recovers_the_discrete_motor_by_least_squares():
    dt, n, cpr = 0.1, 600, 65535
    excitation = PRBS(high=4.0, low=-4.0, order=7, clock_period=2)
    run = build_run(ExperimentRequest(1, dt, n, excitation, 12.0), INFO)
    out, _ = drive(EmulatedDevice(PAPER_MOTOR, encoder_cpr=cpr), run)
    u, dcount, _ = samples_of(out)
    volts, y = u * 12.0 / 255, dcount * 2 * math.pi / (cpr * dt)
    k = np.arange(3, n)
    phi = np.column_stack([-y[k - 1], -y[k - 2], volts[k - 1], volts[k - 2], volts[k - 3]])
    theta, *_ = np.linalg.lstsq(phi, y[k], rcond=None)
    true, na, nb, nk = PAPER_MOTOR.discretize(dt).arx_theta("mean_speed")
    assert (na, nb, nk) == (2, 3, 1)
    np.testing.assert_allclose(theta, true, atol=2e-3)


def test_blocks_carry_sequence_index_and_device_time():
    out, t_end = drive(EmulatedDevice(), make_run(n_samples=95, block_size=10), t_start=2.5)
    _, _, blocks = samples_of(out)
    assert [b.seq for b in blocks] == list(range(10))
    assert [b.k0 for b in blocks] == list(range(0, 95, 10))
    assert [len(b.u) for b in blocks] == [10] * 9 + [5]
    # sample 0 is one period after RUN was accepted at 2.5 s
    assert [b.t0_us for b in blocks] == [2_501_000 + 10_000 * i for i in range(10)]
    done = out[-1]
    assert done == Done(1, 95, 10, 0, 0, DoneReason.COMPLETE)
    assert t_end == pytest.approx(2.5 + 96e-3)  # output zeroed and DONE at instant 95


def test_timestamps_wrap_at_32_bits():
    dev = EmulatedDevice()
    start = (2**32 - 5_000) / 1e6
    out, _ = drive(dev, make_run(n_samples=20, block_size=4), t_start=start)
    t0 = [b.t0_us for b in samples_of(out)[2]]
    assert t0 == [(2**32 - 4_000 + 4_000 * i) % 2**32 for i in range(5)]


BAD_RUNS = [
    dict(sample_period_us=50), dict(sample_period_us=2_000_000),
    dict(block_size=0), dict(block_size=33), dict(kind=9), dict(kind=3),
    dict(kind=ExcitationKind.PRBS, order=1, seed=1, clock_period=1),
    dict(kind=ExcitationKind.PRBS, order=17, seed=1, clock_period=1),
    dict(kind=ExcitationKind.PRBS, order=7, seed=0, clock_period=1),
    dict(kind=ExcitationKind.PRBS, order=7, seed=1, clock_period=0),
]
BAD_V2_RUNS = [
    dict(kind=ExcitationKind.RAMP, clock_period=0), dict(mode=2), dict(channels=4),
    dict(channels=Channel.SETPOINT), dict(kind=ExcitationKind.STREAM, repeat=10),
    dict(channels=Channel.CURRENT, block_size=32, max_block=58) | {"_rows": 38},
]


@pytest.mark.parametrize("bad", BAD_RUNS + [dict(n_samples=0)])
def test_a_v1_device_refuses_a_run_out_of_range(bad):
    dev = EmulatedDevice(protocol_version=1)
    assert dev.receive(make_run(**bad), 0.0) == [Nack(MessageType.RUN, ErrorCode.BAD_PARAMETER)]
    assert not dev.running


@pytest.mark.parametrize("bad", BAD_RUNS + BAD_V2_RUNS)
def test_a_v2_device_refuses_a_run_out_of_range(bad):
    bad = dict(bad)
    max_block = bad.pop("max_block", 32)
    if bad.pop("_rows", None):
        bad["block_size"] = 39  # 6-byte rows: at most 38 in one message
    dev = EmulatedDevice(max_block=max_block)
    assert dev.receive(make_run(**bad), 0.0) == [Nack(MessageType.RUN, ErrorCode.BAD_PARAMETER)]
    assert not dev.running


def test_a_device_without_a_sensor_refuses_the_current_column():
    dev = EmulatedDevice(current_sensor=None)
    assert dev.info().capabilities & Capability.CURRENT == 0
    assert dev.receive(make_run(channels=Channel.CURRENT), 0.0) == [
        Nack(MessageType.RUN, ErrorCode.BAD_PARAMETER)]


def test_run_while_running_is_busy_and_stop_ends_it():
    dev = EmulatedDevice()
    assert dev.receive(make_run(), 0.0) == [Ack(MessageType.RUN)]
    assert dev.receive(make_run(experiment_id=2), 0.001) == [Nack(MessageType.RUN,
                                                                  ErrorCode.BUSY)]
    out = dev.receive(Stop(), 0.0305)  # 30 samples are due by then: 3 blocks
    assert [type(m) for m in out] == [Samples, Samples, Samples, Done, Ack]
    assert out[-2] == Done(1, 30, 3, 0, 0, DoneReason.STOPPED)
    assert out[-1] == Ack(MessageType.STOP)
    assert not dev.running and dev.next_event_time() is None
    assert dev.receive(Stop(), 0.1) == [Ack(MessageType.STOP)]


def test_hello_while_running_stops_first():
    dev = EmulatedDevice()
    dev.receive(make_run(), 0.0)
    out = dev.receive(Hello(), 0.0005)
    assert out[0] == Done(1, 0, 0, 0, 0, DoneReason.STOPPED)
    assert isinstance(out[1], Info) and len(out) == 2


def test_host_silence_trips_the_watchdog_and_latches_the_fault():
    dev = EmulatedDevice()
    dev.receive(make_run(n_samples=10_000, host_timeout_ms=200), 1.0)
    assert dev.next_event_time() == pytest.approx(1.010)
    out = dev.poll(5.0)
    assert isinstance(out[-2], Fault) and out[-2] == Fault(FaultCode.HOST_TIMEOUT, 1_200_000)
    assert out[-1].reason == DoneReason.FAULT and out[-1].n_samples == 200
    assert not dev.running
    assert dev.receive(Heartbeat(), 5.1) == [DeviceHeartbeat(5_100_000, 2)]
    info, fault = dev.receive(Hello(), 6.0)
    assert info.last_fault == FaultCode.HOST_TIMEOUT
    assert fault == Fault(FaultCode.HOST_TIMEOUT, 6_000_000)
    assert dev.receive(Hello(), 6.1) == [dev.info()] and dev.info().last_fault == 0


def test_heartbeats_keep_a_run_alive_and_report_state():
    dev = EmulatedDevice()
    dev.receive(make_run(n_samples=3000), 0.0)
    assert dev.receive(Heartbeat(), 0.45)[-1] == DeviceHeartbeat(450_000, 1)
    out = dev.poll(0.9)
    assert not any(isinstance(m, Fault) for m in out)
    assert dev.running


def test_dropped_block_leaves_a_sequence_gap_the_device_does_not_know_of():
    dev = EmulatedDevice(faults=DeviceFaults(drop_blocks=frozenset({2})))
    out, _ = drive(dev, make_run(n_samples=50, block_size=10))
    _, _, blocks = samples_of(out)
    assert [b.seq for b in blocks] == [0, 1, 3, 4]
    assert [b.k0 for b in blocks] == [0, 10, 30, 40]
    assert out[-1] == Done(1, 50, 5, 0, 0, DoneReason.COMPLETE)


def test_stall_stops_streaming_but_keeps_answering():
    dev = EmulatedDevice(faults=DeviceFaults(stall_at=25))
    dev.receive(make_run(n_samples=100, block_size=10), 0.0)
    out = dev.poll(0.050)
    assert [m.k0 for m in out if isinstance(m, Samples)] == [0, 10]
    assert dev.running
    assert dev.next_event_time() == pytest.approx(0.5)  # only the watchdog is left
    assert dev.receive(Heartbeat(), 0.3) == [DeviceHeartbeat(300_000, 1)]
    assert dev.receive(Stop(), 0.4) == [Done(1, 20, 2, 0, 0, DoneReason.STOPPED),
                                       Ack(MessageType.STOP)]


def test_disconnect_after_one_experiment_vanishes_halfway_through_the_next():
    dev = EmulatedDevice(faults=DeviceFaults(disconnect_after=1))
    out, t = drive(dev, make_run(n_samples=40, block_size=4))
    assert out[-1].reason == DoneReason.COMPLETE
    dev.receive(make_run(experiment_id=2, n_samples=40, block_size=4), t + 0.01)
    got = dev.poll(t + 1.0)
    assert [m.k0 for m in got if isinstance(m, Samples)] == [0, 4, 8, 12, 16]
    assert dev.disconnected and dev.receive(Hello(), t + 1.1) == []


def test_wrong_protocol_version_is_announced_in_the_devices_own_layout():
    dev = EmulatedDevice(faults=DeviceFaults(protocol_version=3))
    info = dev.receive(Hello(2), 0.0)[0]
    assert info.protocol_version == 3 and len(info.pack(2)) == 36  # a v2 INFO that says 3
    v1 = EmulatedDevice(protocol_version=1, faults=DeviceFaults(protocol_version=0))
    assert v1.receive(Hello(1), 0.0)[0] == Info(0, 0, 1, 0, 16_000_000, 100, 1_000_000, 16384,
                                                255, 12000, 32, 0)


def test_malformed_commands_are_nacked():
    dev = EmulatedDevice()
    assert dev.receive_payload(b"\x1f", 0.0) == [Nack(0x1F, ErrorCode.UNKNOWN_TYPE)]
    assert dev.receive_payload(b"\x03\x01\x02", 0.0) == [Nack(0x03, ErrorCode.BAD_LENGTH)]
    assert dev.receive_payload(b"\x14\x01", 0.0) == [Nack(0x14, ErrorCode.BAD_LENGTH)]
    assert dev.receive_bad_crc(0.0) == [Nack(0, ErrorCode.BAD_CRC)]
    assert dev.receive_payload(Hello().pack(), 0.0) == [dev.info()]
    # a v1 device does not know the v2 messages at all
    v1 = EmulatedDevice(protocol_version=1)
    assert v1.receive_payload(Control(1, 1, 1).pack(2), 0.0) == [
        Nack(0x15, ErrorCode.UNKNOWN_TYPE)]
    assert v1.receive_payload(b"\x03" + bytes(37), 0.0) == [Nack(0x03, ErrorCode.BAD_LENGTH)]


def test_motor_coasts_between_experiments():
    motor = DCMotor(J=2e-5, b=1e-5, R=3.0, L=1.5e-3, K1=0.03, K2=0.03)
    dev = EmulatedDevice(motor, encoder_cpr=4000)
    out, t = drive(dev, make_run(n_samples=200, level=200))
    spinning = dev.motor_state[1]
    assert spinning > 100
    out2, _ = drive(dev, make_run(experiment_id=2, n_samples=5, level=0, delay=0), t + 0.05)
    _, dcount, _ = samples_of(out2)
    assert dcount[0] > 0  # still turning 50 ms after the output went to zero
    assert dev.motor_state[1] < spinning


def test_bad_construction_is_refused():
    with pytest.raises(ValueError, match="encoder_cpr"):
        EmulatedDevice(encoder_cpr=70000)
    with pytest.raises(ValueError, match="max_block must be in 1..32 in protocol v1"):
        EmulatedDevice(max_block=40, protocol_version=1)
    with pytest.raises(ValueError, match="max_block must be in 1..58 in protocol v2"):
        EmulatedDevice(max_block=59)
    with pytest.raises(ValueError, match="mv_per_a = 185.5 must be a whole number of mV"):
        EmulatedDevice(current_sensor=CurrentSensor(185.5, 2500.0))
    with pytest.raises(ValueError, match="protocol_version must be one of 1, 2"):
        EmulatedDevice(protocol_version=3)


# -- protocol v2 ---------------------------------------------------------------------------
UNO_RIG = DCMotor(J=2e-4, b=1e-5, R=3.0, L=1.5e-3, K1=0.1, K2=0.1)
GAINS = SpeedLoopGains(kp=64, ki=8, shift=6, runaway_samples=30, runaway_margin=2)


@pytest.mark.parametrize("excitation", [
    Square(6.0, -3.0, 25, delay=4), Ramp(-2.0, 9.0, 301, delay=7),
    PRBS(high=6.0, low=-2.0, order=5, clock_period=3, seed=9, delay=4),
])
def test_device_generates_square_ramp_and_repeats_bit_for_bit(excitation):
    request = ExperimentRequest(3, 0.001, 700, excitation, 12.0, repeat=230)
    run = build_run(request, INFO)
    out, _ = drive(EmulatedDevice(), run)
    u, _, _ = samples_of(out)
    np.testing.assert_array_equal(u, excitation.duty(700, 12.0, 255, repeat=230))


def test_the_current_column_is_the_rigs_current_through_the_sensor():
    sensor = CurrentSensor(mv_per_a=185.0, zero_mv=2500.0, ref_mv=5000.0, bits=10)
    dev = EmulatedDevice(UNO_RIG, encoder_cpr=4000, current_sensor=sensor)
    run = make_run(n_samples=300, block_size=20, level=200, delay=3, channels=Channel.CURRENT)
    out, _ = drive(dev, run)
    blocks = [m for m in out if isinstance(m, Samples)]
    adc = np.concatenate([b.current for b in blocks])
    u = np.concatenate([b.u for b in blocks])
    # the same duty on the same rig, from the same rest: the current at each instant
    rig = MotorRig(UNO_RIG, 1e-3, RigOptions(encoder_cpr=4000, supply_voltage=12.0,
                                             pwm_max=255))
    rig.rest(1e-3)
    current = rig.sample(u * 12.0 / 255).i
    np.testing.assert_array_equal(adc, sensor.adc(current))
    assert current.max() > 0.5 and adc.max() > 512 + 20  # the motor draws current
    # each block is complete one period after its last instant (the ADC reads then)
    assert dev.next_event_time() is None


def test_with_the_current_column_blocks_go_one_period_later():
    dev = EmulatedDevice()
    dev.receive(make_run(n_samples=40, block_size=10, channels=Channel.CURRENT), 0.0)
    assert dev.next_event_time() == pytest.approx(0.001 + 9e-3 + 1e-3)
    assert dev.poll(0.0105) == []
    assert [m.k0 for m in dev.poll(0.011)] == [0]


def test_a_continuous_run_streams_until_stop_and_counts_what_it_sent():
    dev = EmulatedDevice()
    run = make_run(n_samples=0, kind=ExcitationKind.SQUARE, low=-50, high=80, clock_period=7,
                   block_size=25, delay=0)
    assert dev.receive(run, 0.0) == [Ack(MessageType.RUN)]
    out = []
    for t in np.arange(0.1, 3.01, 0.1):  # 3 s of device time, heartbeats every 100 ms
        out += dev.receive(Heartbeat(), float(t))
    blocks = [m for m in out if isinstance(m, Samples)]
    assert [b.k0 for b in blocks] == list(range(0, 3000, 25))
    stop = dev.receive(Stop(), 3.0105)
    done = [m for m in stop if isinstance(m, Done)][0]
    assert done.reason == DoneReason.STOPPED and done.n_samples == 3010
    assert sum(len(m) for m in stop if isinstance(m, Samples)) == 10
    u = np.concatenate([b.u for b in blocks])
    np.testing.assert_array_equal(u, Square(80, -50, 7, 0).duty(3000, 255.0, 255))


def test_streamed_values_are_applied_late_ones_dropped_and_missing_ones_underrun():
    dev = EmulatedDevice(setpoint_buffer=64)
    run = make_run(experiment_id=9, n_samples=200, block_size=10, kind=ExcitationKind.STREAM,
                   delay=20, underrun_duty=-30, level=None)
    assert dev.receive(run, 0.0) == [Ack(MessageType.RUN)]
    assert dev.receive(Setpoints(9, 20, np.arange(40, dtype=np.int16)), 0.002) == []
    assert dev.heartbeat(0.002).stream_level == 40
    # beyond k_next + 64: refused once for the message, the rest kept
    got = dev.receive(Setpoints(9, 60, np.full(30, 7, np.int16)), 0.003)
    assert got == [Nack(MessageType.SETPOINTS, ErrorCode.BUFFER_FULL)]
    assert dev.receive(Setpoints(8, 60, np.ones(3, np.int16)), 0.003) == [
        Nack(MessageType.SETPOINTS, ErrorCode.BAD_PARAMETER)]
    # at 0.1 s samples 0..99 have passed (instants 1 ms + k ms): values for them are late
    late = dev.receive(Setpoints(9, 95, np.full(10, 100, np.int16)), 0.1)
    assert not any(isinstance(m, Nack) for m in late)
    out, _ = _finish(dev, 0.1)
    blocks = samples_of(late + out)[2]
    u = np.concatenate([b.u for b in blocks])
    assert np.all(u[:20] == 0)                          # the lead: zero, not underruns
    np.testing.assert_array_equal(u[20:60], np.arange(40))
    np.testing.assert_array_equal(u[60:67], 7)          # 60..66 < 3 + 64 fitted the buffer
    assert np.all(u[67:100] == -30)                      # never arrived: underruns
    np.testing.assert_array_equal(u[100:105], 100)       # 95..99 were late
    assert np.all(u[105:] == -30)
    done = next(m for m in out if isinstance(m, Done))
    assert done.underruns == (100 - 67) + (200 - 105)
    assert blocks[-1].underruns == done.underruns and blocks[0].underruns == 0


def _finish(dev, t):
    out = []
    while dev.running:
        t = dev.next_event_time()
        out += dev.receive(Heartbeat(), t)
    return out, t


def test_control_is_kept_and_refused_while_running_or_out_of_range():
    dev = EmulatedDevice()
    closed = make_run(mode=1, kind=ExcitationKind.STEP, level=160)
    assert dev.receive(closed, 0.0) == [Nack(MessageType.RUN, ErrorCode.NO_CONTROLLER)]
    for bad in (Control(-1, 1, 1), Control(1, -5, 1), Control(1, 1, 16), Control(1, 1, 1, 1)):
        assert dev.receive(bad, 0.0) == [Nack(MessageType.CONTROL, ErrorCode.BAD_PARAMETER)]
    assert dev.receive(Control(64, 8, 6, 0, 30, 2), 0.0) == [Ack(MessageType.CONTROL)]
    assert dev.receive(closed, 0.0) == [Ack(MessageType.RUN)]
    assert dev.receive(Control(1, 1, 1), 0.01)[-1] == Nack(MessageType.CONTROL, ErrorCode.BUSY)


def test_the_closed_loop_applies_exactly_the_speed_loops_u():
    dev = EmulatedDevice(UNO_RIG, encoder_cpr=4000)
    dev.receive(Control(GAINS.kp, GAINS.ki, GAINS.shift, 0, GAINS.runaway_samples,
                        GAINS.runaway_margin), 0.0)
    run = make_run(n_samples=400, block_size=20, limit_duty=200, mode=1, delay=10, level=320,
                   channels=Channel.SETPOINT | Channel.CURRENT)
    out, _ = drive(dev, run)
    blocks = samples_of(out)[2]
    u = np.concatenate([b.u for b in blocks])
    dcount = np.concatenate([b.dcount for b in blocks])
    r = np.concatenate([b.setpoint for b in blocks])
    np.testing.assert_array_equal(r, [0] * 10 + [320] * 390)
    trace = run_loop(GAINS, 200, r, dcount)
    np.testing.assert_array_equal(u, trace.u)
    assert trace.tripped_at is None and out[-1].reason == DoneReason.COMPLETE
    assert u[10] == 200 and abs(np.mean(dcount[-100:]) * 16 - 320) < 16  # reached 20 c/T


def test_a_swapped_encoder_trips_runaway_within_its_samples():
    dev = EmulatedDevice(UNO_RIG, encoder_cpr=4000,
                         faults=DeviceFaults(swap_encoder=True))
    dev.receive(Control(GAINS.kp, GAINS.ki, GAINS.shift, 0, GAINS.runaway_samples,
                        GAINS.runaway_margin), 0.0)
    run = make_run(n_samples=2000, block_size=20, limit_duty=200, mode=1, delay=10,
                   level=320, channels=Channel.SETPOINT)
    out, _ = drive(dev, run)
    blocks = samples_of(out)[2]
    u = np.concatenate([b.u for b in blocks])
    faults = [m for m in out if isinstance(m, Fault)]
    assert faults and faults[0].code == FaultCode.RUNAWAY
    assert out[-1].reason == DoneReason.FAULT and dev.latched_fault == FaultCode.RUNAWAY
    trip = len(u) - 1
    assert u[trip] == 0 and np.all(u[10:trip] == 200)
    assert 10 + GAINS.runaway_samples - 1 <= trip <= 10 + 2 * GAINS.runaway_samples
    assert faults[0].time_us == 1000 + trip * 1000
    trace = run_loop(GAINS, 200, np.concatenate([b.setpoint for b in blocks]),
                     np.concatenate([b.dcount for b in blocks]))
    assert trace.tripped_at == trip
    assert dev.receive(Hello(), 5.0)[-1] == Fault(FaultCode.RUNAWAY, 5_000_000)


def test_v2_heartbeat_reports_the_stream_and_v1_heartbeat_does_not():
    dev = EmulatedDevice()
    dev.receive(make_run(experiment_id=2, n_samples=0, kind=ExcitationKind.STREAM, delay=5,
                         level=None), 0.0)
    dev.receive(Setpoints(2, 5, np.ones(10, np.int16)), 0.0)
    beat = dev.receive(Heartbeat(), 0.0085)[-1]  # samples 0..7 passed: 5, 6, 7 applied
    assert (beat.state, beat.stream_level, beat.underruns) == (1, 7, 0)
    beat = dev.receive(Heartbeat(), 0.0305)[-1]
    assert (beat.stream_level, beat.underruns) == (0, 30 - 15)
    v1 = EmulatedDevice(protocol_version=1)
    assert v1.receive(Heartbeat(), 0.5) == [DeviceHeartbeat(500_000, 0)]
    assert v1.info() == Info(1, 0, 1, 0, 16_000_000, 100, 1_000_000, 16384, 255, 12000, 32, 0)
