"""Motor physics and the simulated rig: exact ZOH, encoder, PWM, friction, load, noise."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from motorid.motor import PAPER_MOTOR, DCMotor
from motorid.rig import LoadTorque, MotorRig, RigOptions

PAPER_THETA = np.array([-0.92439, 0.12873, 0.05414, 0.02760])


def _arx_simulate(theta, na, nk, u):
    a = np.r_[1.0, theta[:na]]
    b = np.r_[np.zeros(nk), theta[na:]]
    return lfilter(b, a, u)


def test_paper_motor_gives_eq2_and_eq3():
    num, den = PAPER_MOTOR.tf_coefficients()
    np.testing.assert_allclose(num, [20.0], rtol=1e-12)
    np.testing.assert_allclose(den, [1.0, 20.5, 50.0], rtol=1e-12)
    assert PAPER_MOTOR.static_gain == pytest.approx(0.4, rel=1e-12)
    theta, na, nb, nk = PAPER_MOTOR.discretize(0.1).arx_theta("speed")
    assert (na, nb, nk) == (2, 2, 1)
    np.testing.assert_allclose(theta, PAPER_THETA, atol=5e-6)


def test_noise_free_linear_rig_equals_eq3_to_machine_precision():
    rig = MotorRig(PAPER_MOTOR, 0.1, RigOptions(), seed=0)
    rng = np.random.default_rng(3)
    u = rng.uniform(-1, 1, 200)
    rig.start_experiment()
    y = np.concatenate([rig.measure(u[:70]), rig.measure(u[70:])])  # state kept across blocks
    theta, na, _, nk = rig.true_theta()
    np.testing.assert_allclose(y, _arx_simulate(theta, na, nk, u), rtol=0, atol=1e-14)
    # the paper's Table 1: unit step at k = 1, y[2] = b1, y[31] = 0.4000
    rig2 = MotorRig(PAPER_MOTOR, 0.1)
    rig2.start_experiment()
    step = rig2.measure(np.r_[0.0, np.ones(31)])
    assert step[:2].tolist() == [0.0, 0.0]
    assert step[2] == pytest.approx(0.0541, abs=5e-5)
    assert step[3] == pytest.approx(0.1318, abs=5e-5)
    assert step[31] == pytest.approx(0.4000, abs=2e-4)


def test_fine_encoder_measures_the_mean_speed_model():
    cpr = 1 << 20
    rig = MotorRig(PAPER_MOTOR, 0.1, RigOptions(encoder_cpr=cpr))
    assert rig.options.measurement == "mean_speed"
    theta, na, nb, nk = rig.true_theta()
    assert (na, nb, nk) == (2, 3, 1)
    u = np.random.default_rng(5).uniform(0, 2, 300)
    rig.start_experiment()
    y = rig.measure(u)
    resolution = 2 * math.pi / (cpr * 0.1)
    np.testing.assert_allclose(y, _arx_simulate(theta, na, nk, u), atol=resolution * 1.0001)


def test_uno_encoder_quantises_speed_to_counts_per_period():
    motor = DCMotor(J=2e-5, b=1e-5, R=3.0, L=1.5e-3, K1=0.03, K2=0.03)
    rig = MotorRig(motor, 1e-3, RigOptions(encoder_cpr=4000))
    rig.start_experiment()
    y = rig.measure(np.full(500, 6.0))
    counts = y * 4000 * 1e-3 / (2 * math.pi)
    np.testing.assert_allclose(counts, np.rint(counts), atol=1e-9)
    # no count is lost: the counts add up to the angle at the last sample instant
    theta_last = rig.x[2] - 0.0  # state after the last period; the last sample is one earlier
    assert counts.sum() <= math.floor(theta_last * 4000 / (2 * math.pi))
    assert counts.sum() >= math.floor(theta_last * 4000 / (2 * math.pi)) - y[-1] * 4000e-3 / (
        2 * math.pi) - 1
    assert abs(y[-50:].mean() - 6.0 * motor.static_gain) < 0.01 * 6.0 * motor.static_gain


def test_supply_saturation_and_pwm_steps():
    rig = MotorRig(PAPER_MOTOR, 0.1, RigOptions(supply_voltage=12.0, pwm_max=255))
    u = rig.applied_voltage(np.array([-20.0, -12.0, 0.01, 1.0, 5.0, 13.0]))
    step = 12.0 / 255
    np.testing.assert_allclose(u / step, np.rint(u / step), atol=1e-12)
    assert u[0] == -12.0 and u[-1] == 12.0
    assert u[2] == 0.0  # below half a duty step
    assert u[3] == pytest.approx(21 * step)


def test_coulomb_friction_stiction_and_steady_state():
    motor = DCMotor(J=2e-5, b=1e-5, R=3.0, L=1.5e-3, K1=0.03, K2=0.03)
    tc = 2e-3
    rig = MotorRig(motor, 1e-3, RigOptions(friction=tc, substeps=10))
    rig.start_experiment()
    # stall torque K2 u / R below friction: the shaft never moves
    y = rig.measure(np.full(200, 0.9 * tc * motor.R / motor.K2))
    assert np.all(y == 0.0) and rig.x[2] == 0.0
    y = rig.measure(np.full(1500, 6.0))
    expected = (motor.K2 * 6.0 / motor.R - tc) / (motor.b + motor.K1 * motor.K2 / motor.R)
    assert y[-1] == pytest.approx(expected, rel=2e-3)
    # with zero input the motor stops in finite time and stays stopped
    rig.rest(2.0)
    assert rig.x[1] == 0.0


def test_load_torque_constant_step_and_random():
    m = PAPER_MOTOR
    tl = 0.05
    drop = tl / (m.b + m.K1 * m.K2 / m.R)  # speed lost to a constant load, rad/s
    rig = MotorRig(m, 0.1, RigOptions(load=LoadTorque("constant", tl)))
    rig.start_experiment()
    y = rig.measure(np.ones(80))
    assert y[-1] == pytest.approx(m.static_gain - drop, rel=1e-6)

    rig = MotorRig(m, 0.1, RigOptions(load=LoadTorque("step", tl, at=4.0)))
    free = MotorRig(m, 0.1)
    rig.start_experiment()
    free.start_experiment()
    y, y0 = rig.measure(np.ones(100)), free.measure(np.ones(100))
    np.testing.assert_array_equal(y[:41], y0[:41])  # identical until the step acts at k = 40
    assert y[-1] == pytest.approx(m.static_gain - drop, rel=1e-6)

    def run(seed):
        r = MotorRig(m, 0.1, RigOptions(load=LoadTorque("random", 0.01, correlation_time=0.5)),
                     seed=seed)
        r.start_experiment()
        return r.measure(np.ones(200))

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))


def test_noise_percent_of_steady_state_is_seeded():
    rig = MotorRig(PAPER_MOTOR, 0.1, RigOptions(noise_percent=3.0), seed=11)
    sigma = rig.noise_for_peak(1.0)
    assert sigma == pytest.approx(0.012, rel=1e-12)
    clean = MotorRig(PAPER_MOTOR, 0.1)
    clean.start_experiment()
    rig.start_experiment(sigma)
    u = np.ones(20000)
    e = rig.measure(u) - clean.measure(u)
    assert np.std(e) == pytest.approx(0.012, rel=0.03)
    np.testing.assert_array_equal(_noisy(u[:50], seed=11), _noisy(u[:50], seed=11))
    assert not np.array_equal(_noisy(u[:50], seed=11), _noisy(u[:50], seed=12))


def _noisy(u, seed):
    r = MotorRig(PAPER_MOTOR, 0.1, RigOptions(noise_percent=3.0), seed=seed)
    r.start_experiment(r.noise_for_peak(1.0))
    return r.measure(u)


def test_rest_brings_the_motor_back_to_rest_exactly():
    rig = MotorRig(PAPER_MOTOR, 0.1)
    rig.start_experiment()
    rig.measure(np.ones(32))
    rig.rest(10.0)
    assert np.abs(rig.x[:2]).max() < 1e-9


@pytest.mark.parametrize("bad, message", [
    (dict(noise_std=-1.0), "noise_std"),
    (dict(pwm_max=255), "supply_voltage"),
    (dict(encoder_cpr=1.5), "encoder_cpr"),
])
def test_bad_rig_options_name_the_option(bad, message):
    with pytest.raises(ValueError, match=message):
        RigOptions(**bad)


def test_bad_load_kind_lists_the_kinds():
    with pytest.raises(ValueError, match="constant"):
        LoadTorque("sinusoidal", 1.0)


def test_continuous_step_response_is_eq2_and_meets_the_discrete_model_at_samples():
    t, w = PAPER_MOTOR.step_response(3.0, points=301)
    # Gc = 20 / ((s + p1)(s + p2)): ω(t) = 0.4 (1 − (p2 e^{−p1 t} − p1 e^{−p2 t}) / (p2 − p1))
    p1, p2 = sorted(-np.roots([1.0, 20.5, 50.0]).real)
    exact = 0.4 * (1 - (p2 * np.exp(-p1 * t) - p1 * np.exp(-p2 * t)) / (p2 - p1))
    np.testing.assert_allclose(w, exact, atol=1e-12)
    theta, na, _, nk = PAPER_MOTOR.discretize(0.1).arx_theta("speed")
    discrete = _arx_simulate(theta, na, nk, np.ones(31))
    np.testing.assert_allclose(w[::10], discrete, atol=1e-12)  # ZOH is step-invariant


def test_sample_returns_speed_counts_and_the_current_of_one_state():
    from motorid.rig import CurrentSensor

    motor = DCMotor(J=2e-4, b=1e-5, R=3.0, L=1.5e-3, K1=0.1, K2=0.1)
    u = np.r_[0.0, np.full(199, 6.0)]
    a = MotorRig(motor, 1e-3, RigOptions(encoder_cpr=4000))
    b = MotorRig(motor, 1e-3, RigOptions(encoder_cpr=4000))
    a.start_experiment()
    b.start_experiment()
    got = a.sample(u)
    np.testing.assert_array_equal(got.dcount, b.measure_counts(u))  # the same state advance
    np.testing.assert_allclose(got.y, got.dcount * 2 * math.pi / (4000 * 1e-3), rtol=0)
    x, _ = motor.discretize(1e-3).simulate(u)
    np.testing.assert_allclose(got.i, x[:200, 0], rtol=0, atol=1e-12)  # the state's current
    # u[0] = 0, then 6 V from instant 1: after one period (two electrical τ) the current
    assert got.i[1] == 0.0 and got.i[2] == pytest.approx(6.0 / 3.0 * (1 - math.exp(-2)), rel=0.05)
    # a bidirectional Hall sensor at 185 mV/A: half a count of error after quantisation
    sensor = CurrentSensor(mv_per_a=185.0, zero_mv=2500.0)
    counts = sensor.adc(got.i)
    assert np.abs(sensor.amps(counts) - got.i).max() <= 0.5 * sensor.amps_per_count + 1e-12
