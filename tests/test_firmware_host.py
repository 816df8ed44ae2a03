"""motorid's protocol-v2 host against the real firmware in simavr, feature by feature.

Each test runs the firmware ELF in ``firmware/sim``'s uno-sim harness and talks to it with
:class:`~motorid.transport.serial.SerialTransport`, as ``motorid run --port`` does, then holds
what the host got against what the harness knows: the current the plant computed and the
code the ADC read for it, the speed loop's arithmetic (:mod:`motorid.speed_loop`) on the
recorded setpoints and encoder counts, the duty on the pins, the plant's drift.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from backends import load_harness
from test_firmware import require_firmware_toolchain

from motorid.motor import DCMotor
from motorid.signals import PRBS, Square, Step, volts_to_duty
from motorid.speed_loop import SpeedLoopGains, run_loop
from motorid.transport.base import DeviceFault, ExperimentRequest
from motorid.transport.serial import SerialTransport
from motorid.transport.stream import stream_delay

pytestmark = [pytest.mark.serial, pytest.mark.firmware]

harness = load_harness()

DT = 0.001
CPR = harness.ENCODER_CPR
GAINS = SpeedLoopGains(kp=64, ki=8, shift=6, runaway_samples=40, runaway_margin=30)
"""A PI loop that settles the harness's motor in about 30 ms without overshooting much."""


@pytest.fixture(scope="session")
def fw_build(tmp_path_factory):
    """The harness's firmware at 1 Mbaud (the folder tests/test_firmware.py builds into)."""
    require_firmware_toolchain()
    return harness.build(tmp_path_factory.getbasetemp() / "firmware-1000000", 1_000_000)


def counts(y: np.ndarray, dt: float = DT) -> np.ndarray:
    """Encoder counts a period from the host's rad/s (exact: the host divided them)."""
    return np.rint(np.asarray(y) * CPR * dt / (2 * math.pi)).astype(np.int64)


def setpoints(r: np.ndarray, dt: float = DT) -> np.ndarray:
    """The loop's setpoints (1/16 count a period) from the host's rad/s."""
    return np.rint(np.asarray(r) * 16 * CPR * dt / (2 * math.pi)).astype(np.int64)


def duties(u: np.ndarray) -> np.ndarray:
    """Duty counts from the host's volts."""
    return np.rint(np.asarray(u) * harness.PWM_MAX / harness.SUPPLY_VOLTAGE).astype(np.int64)


def cat(blocks, column: str) -> np.ndarray:
    return np.concatenate([getattr(b, column) for b in blocks])


def test_the_current_the_host_records_is_the_plants_within_the_adc_code(fw_build, tmp_path):
    sensor = harness.Sensor(noise_mv=2.0)  # the firmware's calibration, with a noisy sensor
    with harness.UnoSim(*fw_build, tmp_path / "rig", sensor=sensor, log_current=True) as rig, \
            SerialTransport(rig.port) as tr:
        info = tr.info
        assert info.supports("current")
        cal = info.current_sensor
        assert (cal.mv_per_a, cal.zero_mv, cal.ref_mv, cal.bits) == (185, 2500, 5000, 10)
        prbs = PRBS(high=6.0, low=-6.0, order=7, clock_period=5, seed=3)
        request = ExperimentRequest(1, DT, 800, prbs, 6.0, current=True)
        blocks = list(tr.run(request))
        stats = tr.last_stats
    assert stats.n_received == 800 and stats.gaps == 0
    i_host = cat(blocks, "i")
    t_us = np.rint(cat(blocks, "t") * 1e6).astype(np.int64)
    conversions = rig.conversions()
    sim_us = np.array([c.sim_us for c in conversions])
    # The device clock and simulated time differ by a constant: the conversion of row k is
    # the one at t_k + offset, give or take the sample interrupt's latency (it waits while a
    # UART interrupt runs: up to 5 us). Of the offsets that put a conversion at every row,
    # the codes the firmware sent pick one.
    code = np.rint((i_host * sensor.mv_per_a + sensor.zero_mv) * 1024 / sensor.ref_mv
                   - 0.5).astype(np.int64)
    best = None
    for first in range(len(conversions)):
        want = t_us - t_us[0] + sim_us[first]
        j = np.clip(np.searchsorted(sim_us, want), 1, len(sim_us) - 1)
        j = np.where(np.abs(sim_us[j - 1] - want) < np.abs(sim_us[j] - want), j - 1, j)
        if np.max(np.abs(sim_us[j] - want)) > 8:
            continue
        rows = [conversions[i] for i in j]
        matched = sum(r.code == k for r, k in zip(rows, code, strict=True))
        if best is None or matched > best[0]:
            best = (matched, rows)
    assert best is not None, "no conversion at every sample instant"
    matched, rows = best
    assert matched == 800, f"{800 - matched} rows carry another code than the ADC read"
    true_i = np.array([r.amperes for r in rows])
    noisy_i = (np.array([r.sensor_mv for r in rows]) - sensor.zero_mv) / sensor.mv_per_a
    lsb = sensor.amperes_per_code
    logged = 0.0005 / sensor.mv_per_a + 5e-7  # the log's precision: 0.001 mV, 1 uA
    # the host's current is the middle of the code the noisy sensor's output fell in
    assert np.max(np.abs(i_host - noisy_i)) <= 0.5 * lsb + logged
    # and the plant's current within half a code and the sensor's noise
    assert np.max(np.abs(i_host - true_i)) <= 0.5 * lsb + 5 * sensor.noise_mv / sensor.mv_per_a
    assert np.max(np.abs(true_i)) > 1.0  # the PRBS drives amperes, both ways
    assert np.min(true_i) < -1.0


def test_closed_loop_on_the_device_is_motorid_speed_loop_sample_for_sample(fw_build, tmp_path):
    with harness.UnoSim(*fw_build, tmp_path / "rig") as rig, SerialTransport(rig.port) as tr:
        omega = 60.0  # rad/s: 11.5 counts a period
        square = Square(high=omega, low=-omega / 2, half_period=300, delay=20)
        request = ExperimentRequest(2, DT, 1500, square, 6.0, mode="closed_loop",
                                    controller=GAINS)
        blocks = list(tr.run(request))
        stats = tr.last_stats
    assert stats.n_received == 1500 and stats.done_reason == "complete"
    r, dcount, u = setpoints(cat(blocks, "r")), counts(cat(blocks, "y")), duties(cat(blocks, "u"))
    limit = int(volts_to_duty(6.0, harness.SUPPLY_VOLTAGE, harness.PWM_MAX))
    trace = run_loop(GAINS, limit, r, dcount)
    assert trace.tripped_at is None
    mismatch = np.flatnonzero(trace.u != u)
    assert mismatch.size == 0, f"the device's u differs from the loop's at samples {mismatch[:10]}"
    # the loop was at its limit and off it, both ways: the anti-windup was exercised
    assert np.any(u == limit) and np.any(u == -limit) and np.any(np.abs(u) < limit)
    # and it tracks: the speed settles at the setpoint within a count by each half period's end
    for end in (319, 619, 919, 1219, 1499):
        assert abs(dcount[end] * 16 - r[end]) <= 16 + 8, (end, dcount[end], r[end])


def test_a_swapped_encoder_trips_runaway_within_50_ms_and_the_output_is_zeroed(fw_build,
                                                                               tmp_path):
    gains = SpeedLoopGains(kp=64, ki=8, shift=6, runaway_samples=10, runaway_margin=2)
    with harness.UnoSim(*fw_build, tmp_path / "rig", swap_encoder=True) as rig, \
            SerialTransport(rig.port) as tr:
        request = ExperimentRequest(3, DT, 2000, Step(amplitude=60.0, delay=50), 6.0,
                                    mode="closed_loop", controller=gains)
        got = []
        with pytest.raises(DeviceFault) as err:
            for block in tr.run(request):
                got.append(block)
        stats = tr.last_stats
        tr.close()
        on = rig.wait_duty(lambda c: c.duty != 0)
        off = rig.wait_duty(lambda c: c.sim_us > on.sim_us and c.duty == 0)
    assert "swapped" in str(err.value) and "\n" not in str(err.value)
    assert stats.gaps == 0  # every row up to the trip arrived
    u = duties(cat(got, "u"))
    dcount = counts(cat(got, "y"))
    # the motor turns, the encoder says the other way, the loop drives harder: its last row
    # is the tripping sample, at u = 0, within 50 samples of the step
    assert len(u) > 50 and u[-1] == 0 and np.all(dcount[55:-1] < 0)
    assert len(u) - 50 <= 50, f"runaway detected {len(u) - 50} samples after the step"
    trace = run_loop(gains, int(volts_to_duty(6.0, harness.SUPPLY_VOLTAGE, harness.PWM_MAX)),
                     setpoints(cat(got, "r")), dcount)
    assert trace.tripped_at == len(u) - 1 and np.array_equal(trace.u, u)
    # on the pins: driven from the step on, zero within 50 ms (+ the harness's window)
    assert off.sim_us - on.sim_us <= 50_000 + 1024, off.sim_us - on.sim_us
    assert not [c for c in rig.duty_changes() if c.sim_us > off.sim_us and c.duty != 0]


def test_streamed_values_are_applied_in_place_and_an_underrun_applies_the_underrun_duty(
        fw_build, tmp_path):
    rng = np.random.default_rng(7)
    values = rng.choice([-3.0, 2.0, 4.5], size=800)  # volts, none of them 0
    with harness.UnoSim(*fw_build, tmp_path / "rig") as rig, SerialTransport(rig.port) as tr:
        assert tr.info.setpoint_buffer == 64
        request = ExperimentRequest(4, DT, 1500, None, 6.0, source=iter(values),
                                    underrun_voltage=-1.5)
        blocks = list(tr.run(request))
        stats = tr.last_stats
    u = duties(cat(blocks, "u"))
    assert stats.n_received == 1500 and stats.gaps == 0 and stats.done_reason == "complete"
    delay = stream_delay(DT)  # the host starts a stream with its lead at 0
    lead_late = u[:delay] == -32
    assert np.array_equal(u[:delay][~lead_late], np.zeros(delay - lead_late.sum()))
    assert u[delay] != 0
    expected = volts_to_duty(values, harness.SUPPLY_VOLTAGE, harness.PWM_MAX)
    assert -32 not in expected  # the underrun duty (−1.5 V) is none of the streamed values
    # each sample is its own streamed value or, where the host fell behind (a loaded
    # machine starves it for more than the buffer's 64 ms), the underrun duty: a late value
    # is dropped, never applied in another sample's place
    streamed = u[delay:delay + 800]
    late = streamed == -32
    assert np.array_equal(streamed[~late], expected[~late]), "a streamed value out of place"
    assert late.sum() < 800
    # the source is exhausted: every later sample is an underrun at the underrun duty
    assert np.array_equal(u[delay + 800:], np.full(1500 - delay - 800, -32))
    assert stats.underruns == 1500 - delay - 800 + int(late.sum()) + int(lead_late.sum())
    assert blocks[-1].underruns == stats.underruns


def test_a_continuous_experiment_streams_until_the_host_stops_it(fw_build, tmp_path):
    with harness.UnoSim(*fw_build, tmp_path / "rig") as rig, SerialTransport(rig.port) as tr:
        assert tr.info.supports("continuous")
        request = ExperimentRequest(5, DT, None, Square(high=3.0, low=-3.0, half_period=50),
                                    6.0)
        got = []
        for block in tr.run(request):
            got.append(block)
            if sum(len(b) for b in got) >= 2000:
                break
        stats = tr.last_stats
        # STOP zeroed the output: the harness logs it at the end of its window, so wait for
        # that line while the rig still runs (a loaded machine runs the simulation slowly)
        rig.wait_duty(lambda c: c.duty == 0 and c.sim_us > 1_000_000, timeout=10.0)
    k = np.concatenate([np.arange(b.k0, b.k0 + len(b)) for b in got])
    assert np.array_equal(k, np.arange(len(k))) and len(k) >= 2000
    u = duties(cat(got, "u"))
    j = np.arange(len(u))
    assert np.array_equal(u, np.where((j // 50) % 2 == 0, 64, -64))
    assert stats.done_reason == "stopped" and stats.gaps == 0


def test_a_drifting_plant_is_the_drifted_motor_after_the_drift(fw_build, tmp_path):
    drift_at = 2.0  # s of simulated time: J +50 %, the mechanical time constant with it
    drifted = DCMotor(**{**harness.PLANT.to_dict(), "J": harness.PLANT.J * 1.5})
    prbs = PRBS(high=4.0, low=-4.0, order=7, clock_period=4, seed=11)
    with harness.UnoSim(*fw_build, tmp_path / "rig",
                        drifts=(harness.Drift("J", 1.5, drift_at),)) as rig, \
            SerialTransport(rig.port) as tr:
        before = list(tr.run(ExperimentRequest(6, DT, 600, prbs, 6.0)))
        while not any(int(line.split()[1]) >= drift_at * 1e6 for line in
                      rig.log_path.read_text().splitlines() if line.startswith("drift ")):
            time.sleep(0.05)  # the harness logs the parameters as the drift takes effect
        after = list(tr.run(ExperimentRequest(7, DT, 600, prbs, 6.0)))
    rms = {}
    for name, blocks in (("before", before), ("after", after)):
        u, d = duties(cat(blocks, "u")), counts(cat(blocks, "y"))
        for label, motor in (("plant", harness.PLANT), ("drifted", drifted)):
            residual = harness.encoder_residual_counts(u, d, DT, motor)[50:]
            rms[name, label] = float(np.sqrt(np.mean(residual**2)))
    # each experiment is its own motor to the encoder's quantisation (RMS 0.41 count)...
    assert rms["before", "plant"] < 0.6 and rms["after", "drifted"] < 0.6, rms
    # ...and not the other one
    assert rms["before", "drifted"] > 2 * rms["before", "plant"], rms
    assert rms["after", "plant"] > 2 * rms["after", "drifted"], rms
    drift_lines = [line for line in rig.log_path.read_text().splitlines()
                   if line.startswith("drift ")]
    assert f"J={drifted.J:.6g}" in drift_lines[-1]


def test_the_harness_sensor_is_what_the_firmware_reports(fw_build, tmp_path):
    with harness.UnoSim(*fw_build, tmp_path / "rig") as rig, SerialTransport(rig.port) as tr:
        cal = tr.info.current_sensor
    s = harness.SENSOR
    assert (cal.mv_per_a, cal.zero_mv, cal.ref_mv, cal.bits) == \
        (s.mv_per_a, s.zero_mv, s.ref_mv, s.adc_bits)
    assert rig.stats["stack_bytes"] > 0

