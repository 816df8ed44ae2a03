"""The sim transport as a protocol-v2 device: the same definitions, the current through its
sensor, the closed loop on an encoder rig only, and the device counters in session.json."""

from __future__ import annotations

import json

import numpy as np
import pytest

from motorid.config import ConfigError, config_from_dict, load_config
from motorid.emulator.device import EmulatedDevice
from motorid.protocol.excitation import excitation_values
from motorid.rig import CurrentSensor, MotorRig
from motorid.session import SessionWriter
from motorid.signals import PRBS, Chirp, Ramp, Square, Step
from motorid.speed_loop import SpeedLoopGains, run_loop
from motorid.transport import ExperimentRequest, ExperimentStats, UnsupportedRequest
from motorid.transport.calibration import Calibration
from motorid.transport.device import build_run
from motorid.transport.sim import SimTransport

UNO = load_config("uno")


def test_uno_and_can_configs_carry_a_realistic_current_sensor():
    assert UNO.sim.current == CurrentSensor(mv_per_a=185.0, zero_mv=2500.0, ref_mv=5000.0,
                                            bits=10, noise_std=0.02, bidirectional=True)
    can = load_config("can").sim.current
    assert (can.mv_per_a, can.zero_mv, can.ref_mv, can.bits) == (66.0, 1650.0, 3300.0, 12)
    assert load_config("paper").sim.current is None  # the paper's rig: the exact current
    assert UNO.to_dict()["sim"]["current"]["mv_per_a"] == 185.0


@pytest.mark.parametrize(("table", "words"), [
    ({"mv_per_a": 0.0}, ["[sim.current] mv_per_a", "> 0"]),
    ({"bits": 17}, ["[sim.current] bits", "1 to 16"]),
    ({"bidirectional": "yes"}, ["bidirectional must be true or false"]),
    ({"gain": 3}, ["unknown key [sim.current] 'gain'"]),
])
def test_a_bad_current_sensor_is_one_line_naming_the_key(table, words):
    with pytest.raises(ConfigError) as err:
        config_from_dict({"sim": {"current": table}})
    assert all(w in str(err.value) for w in words) and "\n" not in str(err.value)


@pytest.mark.parametrize("excitation", [
    Step(6.0, delay=10), PRBS(high=9.0, low=3.0, order=7, clock_period=10, seed=1),
    Square(9.0, 3.0, 37, delay=3), Ramp(2.0, 9.0, 450, delay=5),
])
def test_on_a_pwm_rig_the_sim_applies_the_devices_integers(excitation):
    with SimTransport(config=UNO) as tr:
        request = ExperimentRequest(1, 0.001, 1000, excitation, 10.0, repeat=600)
        u = np.concatenate([b.u for b in tr.run(request)])
        run = build_run(request, tr.info)
    expected = np.clip(excitation_values(run, 0, 1000), -run.limit_duty, run.limit_duty)
    np.testing.assert_allclose(u, expected * 12.0 / 255, rtol=0, atol=1e-12)


def test_the_sims_current_is_the_rigs_through_the_sensor_and_its_adc():
    sensor = CurrentSensor(185.0, 2500.0, 5000.0, 10)  # noise-free: the comparison is exact
    with SimTransport(config=UNO, current_sensor=sensor) as tr:
        blocks = list(tr.run(ExperimentRequest(1, 0.001, 500, Step(9.0, delay=5), 10.0,
                                               current=True)))
    u = np.concatenate([b.u for b in blocks])
    i = np.concatenate([b.i for b in blocks])
    rig = MotorRig(UNO.sim.motor, 0.001, UNO.sim.rig, seed=UNO.sim.seed)
    rig.start_experiment()
    true = rig.sample(u).i
    np.testing.assert_array_equal(i, sensor.amps(sensor.adc(true)))
    assert np.abs(i - true).max() <= sensor.amps_per_count / 2 + 1e-12
    assert true.max() > 2.0  # a 9 V step into 3 Ω draws amperes


def test_with_the_configs_noisy_sensor_the_current_still_averages_to_the_rigs():
    with SimTransport(config=UNO) as tr:
        blocks = list(tr.run(ExperimentRequest(1, 0.001, 2000, Step(6.0, delay=0), 10.0,
                                               current=True)))
    i = np.concatenate([b.i for b in blocks])
    u = np.concatenate([b.u for b in blocks])
    rig = MotorRig(UNO.sim.motor, 0.001, UNO.sim.rig, seed=UNO.sim.seed)
    rig.start_experiment()
    true = rig.sample(u).i
    residual = i - true
    assert abs(residual.mean()) < 0.005 and 0.01 < residual.std() < 0.04  # σ 20 mA + ADC


def test_a_closed_loop_needs_an_encoder_rig_and_says_so_in_one_line():
    gains = SpeedLoopGains(64, 8, 6)
    request = ExperimentRequest(1, 0.01, 100, Step(5.0), 5.0, mode="closed_loop",
                                controller=gains)
    with SimTransport(config=load_config("paper")) as tr:
        with pytest.raises(UnsupportedRequest) as err:
            list(tr.run(request))
    line = str(err.value)
    assert "closed-loop speed control" in line and "encoder_cpr and pwm_max" in line
    assert "\n" not in line


def test_the_sims_closed_loop_is_the_emulators_sample_for_sample():
    # one integer arithmetic, one plant: the sim and the emulated device agree exactly
    gains = SpeedLoopGains(kp=80, ki=6, shift=6, runaway_samples=50, runaway_margin=4)
    request = ExperimentRequest(1, 0.001, 600, Square(60.0, 20.0, 150, delay=10), 10.0,
                                mode="closed_loop", controller=gains)
    rig = UNO.sim.rig
    with SimTransport(config=UNO, rest=0.0) as tr:
        blocks = list(tr.run(request))
        info = tr.info
    cal = Calibration.of(info, 0.001)
    duty = np.rint(np.concatenate([b.u for b in blocks]) / (12.0 / 255)).astype(int)
    dcount = np.rint(np.concatenate([b.y for b in blocks]) / cal.speed(np.array([1]))[0])
    r = np.rint(np.concatenate([b.r for b in blocks]) / cal.setpoint_speed(np.array([1]))[0])
    limit = build_run(request, info).limit_duty  # 10 V of 12 is 212.5 counts: 212
    np.testing.assert_array_equal(duty, run_loop(gains, limit, r, dcount).u)
    device = EmulatedDevice(UNO.sim.motor, encoder_cpr=rig.encoder_cpr, pwm_max=rig.pwm_max,
                            supply_mv=12000, rig=rig, seed=UNO.sim.seed)
    from motorid.protocol.messages import Control, Heartbeat, Samples

    device.receive(Control(80, 6, 6, 0, 50, 4), 0.0)
    run = build_run(request, info)
    out = device.receive(run, 0.0)
    t = 0.0
    while device.running:
        t = device.next_event_time()
        out += device.receive(Heartbeat(), t)
    emulated = np.concatenate([m.u for m in out if isinstance(m, Samples)])
    np.testing.assert_array_equal(emulated, duty)


def test_a_continuous_chirp_needs_a_repeat():
    with SimTransport() as tr:
        with pytest.raises(UnsupportedRequest, match="continuous one needs repeat"):
            list(tr.run(ExperimentRequest(1, 0.01, None, Chirp(), 5.0)))
        run = tr.run(ExperimentRequest(1, 0.01, None, Chirp(), 5.0, repeat=200))
        first = next(run)
        run.close()
    assert len(first) == 4096 and tr.last_stats.done_reason == "stopped"
    np.testing.assert_allclose(first.u[200:400], first.u[:200])


def test_the_devices_counters_reach_session_json(tmp_path):
    writer = SessionWriter(tmp_path, "serial", UNO.to_dict())
    stats = ExperimentStats(0, 100, 100, 5, overruns=1, tx_dropped=2, rx_overflows=3,
                            quadrature_errors=4, underruns=5, done_reason="complete")
    writer._count(stats)
    v1 = ExperimentStats(1, 100, 100, 5, rx_overflows=None, quadrature_errors=None,
                         underruns=None, done_reason="complete")
    writer._count(v1)  # a v1 device reports none of the three: nothing is added
    writer.end("complete")
    link = json.loads((writer.path / "session.json").read_text())["link"]
    assert {k: link[k] for k in ("overruns", "tx_dropped", "rx_overflows",
                                 "quadrature_errors", "underruns")} == {
        "overruns": 1, "tx_dropped": 2, "rx_overflows": 3, "quadrature_errors": 4,
        "underruns": 5}
