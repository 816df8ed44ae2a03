"""Model: responses, transfer functions, d2c, gains and poles, JSON round trip."""

from __future__ import annotations

import json

import control
import numpy as np
import pytest

from motorid.config import load_config
from motorid.ident import Experiment, Model, ModelBatch, average, fit, fit_each, merge
from motorid.ident.model import d2c
from motorid.ident.study import paper_step_input, paper_true_model
from motorid.motor import PAPER_MOTOR
from motorid.rig import MotorRig


def test_simulate_matches_the_motor_physics():
    rng = np.random.default_rng(20)
    u = rng.standard_normal(200)
    _, omega = PAPER_MOTOR.discretize(0.1).simulate(u)
    np.testing.assert_allclose(paper_true_model().simulate(u), omega, atol=1e-12)


def test_predict_is_the_one_step_recursion():
    m = Model([-0.5, 0.1, 2.0, 1.0], 2, 2, 1, 0.1)
    u = np.array([1.0, 2.0, 0.0, -1.0, 3.0])
    y = np.array([0.5, -1.0, 2.0, 0.0, 1.0])
    # ŷ_k = 0.5 y_{k-1} − 0.1 y_{k-2} + 2 u_{k-1} + u_{k-2}, zeros before the record
    expected = [0.0, 0.25 + 2.0, -0.5 - 0.05 + 4.0 + 1.0, 1.0 + 0.1 + 0.0 + 2.0,
                0.0 - 0.2 - 2.0 + 0.0]
    np.testing.assert_allclose(m.predict(u, y), expected, atol=1e-15)


def test_to_tf_is_eq3_with_dt():
    tf = paper_true_model().to_tf()
    assert tf.dt == 0.1
    num, den = tf.num[0][0], tf.den[0][0]
    np.testing.assert_allclose(num, [0.05414, 0.02760], atol=5e-6)
    np.testing.assert_allclose(den, [1.0, -0.92439, 0.12873], atol=5e-6)
    # a delay nk = 3 appears as powers of z in the denominator
    d = Model([-0.5, 1.0], 1, 1, 3, 0.1).to_tf()
    np.testing.assert_allclose(d.den[0][0], [1.0, -0.5, 0.0, 0.0])


def test_d2c_of_eq3_is_eq2():
    tc = paper_true_model().to_continuous()
    assert tc.dt == 0
    np.testing.assert_allclose(tc.num[0][0], [20.0], rtol=1e-9)
    np.testing.assert_allclose(tc.den[0][0], [1.0, 20.5, 50.0], rtol=1e-9)
    # and back: ZOH of the result is the model
    back = control.sample_system(tc, 0.1, method="zoh")
    np.testing.assert_allclose(back.den[0][0], paper_true_model().a, atol=1e-12)


def test_d2c_refuses_a_pole_at_the_origin():
    with pytest.raises(ValueError, match="no continuous ZOH equivalent .*nb = 3 > na = 2"):
        Model([-0.9, 0.12, 0.05, 0.05, 0.01], 2, 3, 1, 0.1).to_continuous("sample")
    with pytest.raises(ValueError, match="nb = 4 for na = 2: fit with nb ≤ 3"):
        Model([-0.9, 0.12, 0.05, 0.05, 0.01, 0.01], 2, 4, 1, 0.1).to_continuous()


@pytest.mark.parametrize("config", ["uno", "can"])
def test_d2c_of_the_mean_speed_model_is_the_motor(config):
    # an encoder's count difference over the period is the mean speed: (2, 3, 1), whose
    # extra input lag used to put a pole at z = 0 and refuse d2c
    cfg = load_config(config)
    dt = cfg.experiment.sample_period
    theta, na, nb, nk = MotorRig(cfg.sim.motor, dt, cfg.sim.rig).true_theta()
    assert (na, nb, nk) == (2, 3, 1)
    model = Model(theta, na, nb, nk, dt)
    for tc in (model.to_continuous(), d2c(model, "mean")):
        num, den = cfg.sim.motor.tf_coefficients()
        np.testing.assert_allclose(tc.den[0][0], den, rtol=1e-8)
        np.testing.assert_allclose(tc.num[0][0], num, rtol=1e-8)


def test_d2c_of_a_model_fitted_to_an_encoder_gives_the_motors_time_constants():
    cfg = load_config("can")                       # 16,384 counts per turn at 1 kHz
    dt = cfg.experiment.sample_period
    rig = MotorRig(cfg.sim.motor, dt, cfg.sim.rig)
    u = cfg.excitation.generate(2000, dt)
    tc = fit(Experiment(u, rig.measure(u), dt), na=2, nb=3, nk=1).to_continuous()
    fitted = np.sort(-1 / np.roots(tc.den[0][0]).real)
    true = np.sort(-1 / np.roots(cfg.sim.motor.tf_coefficients()[1]).real)
    np.testing.assert_allclose(fitted, true, rtol=1e-2)


def test_gain_poles_and_time_constants_of_eq3():
    m = paper_true_model()
    assert m.static_gain == pytest.approx(20 / 50, rel=1e-12)
    s = np.sort(m.continuous_poles.real)
    np.testing.assert_allclose(s, np.sort(np.roots([1, 20.5, 50])), rtol=1e-9)
    np.testing.assert_allclose(np.sort(m.time_constants), np.sort(-1 / s), rtol=1e-9)
    wn, zeta = m.damping
    np.testing.assert_allclose(zeta, [1.0, 1.0])        # real poles: damping 1
    np.testing.assert_allclose(np.sort(np.abs(m.poles)), np.sort(np.exp(s * 0.1)), rtol=1e-12)
    assert m.step_response(200)[-1] == pytest.approx(0.4, abs=1e-12)


def _roundtrip(model: Model) -> Model:
    text = json.dumps(model.to_dict(), allow_nan=False)
    assert "pickle" not in text
    return Model.from_dict(json.loads(text))


def test_json_roundtrip_is_exact():
    rng = np.random.default_rng(21)
    u = np.tile(paper_step_input(), (10, 1))
    y = paper_true_model().simulate(u) + 0.01 * rng.standard_normal(u.shape)
    fitted = fit(Experiment(u, y, 0.1))
    batch = fit_each(Experiment(u, y, 0.1))
    # the mean of a single model has no spread: NaN, written as JSON null
    models = [fitted, paper_true_model(), average(batch), merge(list(batch)), average([fitted])]
    for m in models:
        back = _roundtrip(m)
        assert type(back) is type(m) and back == m
        np.testing.assert_array_equal(back.theta, m.theta)
        assert back.to_dict() == m.to_dict()
    assert _roundtrip(models[2]).theta_sem.tolist() == models[2].theta_sem.tolist()
    assert _roundtrip(models[3]).p_value == models[3].p_value


def test_model_batch_iterates_models_and_reports_failures():
    rng = np.random.default_rng(22)
    u = np.tile(paper_step_input(40), (6, 1))
    y = paper_true_model().simulate(u) + 0.01 * rng.standard_normal(u.shape)
    u[2] = 1.0                       # a step after steady state: constant input …
    y[2] = 0.4                       # … and constant output
    with pytest.warns(RuntimeWarning, match="1 of 6 experiments"):
        batch = fit_each(Experiment(u, y, 0.1))
    assert isinstance(batch, ModelBatch)
    assert batch.n_experiments == 6 and len(batch) == 5
    assert list(batch.ok) == [True, True, False, True, True, True]
    assert "poor excitation" in batch.failures[2]
    assert np.isnan(batch.theta[2]).all() and np.isfinite(batch.theta[[0, 1, 3, 4, 5]]).all()
    models = list(batch)
    assert len(models) == 5 and all(isinstance(m, Model) for m in models)
    np.testing.assert_array_equal(models[2].theta, batch.theta[3])
    with pytest.raises(ValueError, match="experiment 2 has no model: poor excitation"):
        batch[2]
    # the others are unaffected by the degenerate one
    clean = fit_each(Experiment(np.delete(u, 2, 0), np.delete(y, 2, 0), 0.1))
    np.testing.assert_allclose(clean.theta, batch.theta[batch.ok], atol=1e-12)
    json.dumps(batch.to_dict(), allow_nan=False)
