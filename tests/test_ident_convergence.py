"""Every model says whether it converged, in how many iterations and how far from the noise."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.signal import lfilter

from motorid.analysis import analyse, warning_lines
from motorid.config import FitConfig
from motorid.ident import Experiment, Model, fit, fit_each
from motorid.ident.diagnostics import diagnose
from motorid.ident.study import paper_true_model
from motorid.signals import PRBS
from motorid.sink import ExperimentRecord


def _third_order() -> tuple[Model, Experiment]:
    """Poles 0.84, 0.97 and 0.99 at h = 10 ms, unit gain, PRBS input, 2 % output noise."""
    a = np.poly([0.84, 0.97, 0.99])[1:]
    b = np.array([0.01, 0.005, -0.002])
    b = b / (b.sum() / (1 + a.sum()))
    truth = Model(np.r_[a, b], 3, 3, 1, 0.01)
    u = PRBS(order=10, clock_period=10).generate(5000)
    y = truth.simulate(u) + 0.02 * np.random.default_rng(1).standard_normal(5000)
    return truth, Experiment(u, y, 0.01)


def _optimum(e: Experiment, start: np.ndarray, na: int, nb: int, nk: int) -> np.ndarray:
    """The output-error optimum by scipy's least_squares, to rounding."""
    u, y = e.u, e.y
    k0 = max(na, nk + nb - 1)

    def residual(th):
        return (y - lfilter(np.r_[np.zeros(nk), th[na:]], np.r_[1.0, th[:na]], u))[k0:]

    return least_squares(residual, start, method="lm", xtol=1e-15, ftol=1e-15,
                         gtol=1e-15, max_nfev=20000).x


def test_a_slow_third_order_system_converges_to_the_optimum():
    # poles 0.84, 0.97, 0.99: the search used to stop 3.5 CRB standard deviations short
    truth, e = _third_order()
    m = fit(e, method="oe", na=3, nb=3)
    best = _optimum(e, truth.theta, 3, 3, 1)
    # (the Gauss–Newton rule stops when its step is 1 % of a standard error; in this curved
    # valley the step underestimates what is left, which stays within 0.2 of one)
    assert np.all(np.abs(m.theta - best) <= 0.2 * m.theta_std), (m.theta - best) / m.theta_std
    assert m.converged and 0 < m.iterations < 100
    assert m.cost_ratio < 1.0                 # at the noise floor
    # cut short, it says so, and so does the analysis of such a fit
    short = fit(e, method="oe", na=3, nb=3, max_iterations=5)
    assert not short.converged and short.iterations == 5
    found = diagnose({"oe": short}, [e])
    assert [f.kind for f in found if f.method == "oe"][0] == "not_converged"
    assert "OE did not converge (5 iterations" in found[0].message


def test_an_explicit_tolerance_tightens_the_default_stopping_rule():
    truth = paper_true_model()
    u = PRBS(order=9, clock_period=2).generate(3000)
    y = truth.simulate(u) + 0.05 * np.random.default_rng(8).standard_normal(3000)
    e = Experiment(u, y, 0.1)
    default = fit(e)
    tight = fit(e, tolerance=1e-13)
    best = _optimum(e, tight.theta, 2, 2, 1)
    # the statistical rule stops within a few hundredths of a standard error ...
    assert np.all(np.abs(default.theta - best) <= 0.05 * default.theta_std)
    # ... a tolerance of 1e-13 goes on to the optimum itself
    assert np.all(np.abs(tight.theta - best) <= 1e-6 * tight.theta_std), (
        (tight.theta - best) / tight.theta_std)
    assert tight.converged and tight.iterations >= default.iterations


def test_a_pole_at_0999_fits_without_numpy_warnings_and_flags_too_low_orders():
    # h = 1 ms, poles 0.999 and 0.9, low noise: the right orders reach the noise floor, a
    # first-order model cannot and says so; no overflow warning escapes either fit
    a = np.poly([0.999, 0.9])[1:]
    truth = Model(np.r_[a, np.ones(2) * (1 + a.sum()) / 2], 2, 2, 1, 0.001)
    u = PRBS(order=10).generate(5000)
    y = truth.simulate(u) + 1e-4 * np.random.default_rng(0).standard_normal(5000)
    e = Experiment(u, y, 0.001)
    # and a first-order motor (pole 0.999) fitted at second order, whose IV fallback
    # start used to overflow
    slow = PRBS(order=8, clock_period=20).generate(5000)
    first = Experiment(slow, Model([-0.999, 0.001], 1, 1, 1, 0.001).simulate(slow)
                       + 1e-4 * np.random.default_rng(0).standard_normal(5000), 0.001)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        over = fit(first)
        good = fit(e)
        low = fit(e, na=1, nb=1)
    assert good.converged and good.cost_ratio < 1.0
    assert good.loss == pytest.approx(1e-8, rel=0.1)              # the noise variance
    assert low.cost_ratio > 10
    kinds = [(f.kind, f.method) for f in diagnose({"oe": low}, [e])]
    assert ("far_from_noise_floor", "oe") in kinds
    assert np.isfinite(over.theta).all()


def test_flags_round_trip_through_json_and_batches_carry_them():
    truth = paper_true_model()
    rng = np.random.default_rng(2)
    u = np.tile(PRBS(order=6).generate(200), (5, 1))
    y = truth.simulate(u) + 0.01 * rng.standard_normal(u.shape)
    m = fit(Experiment(u, y, 0.1), max_iterations=1)
    back = Model.from_dict(json.loads(json.dumps(m.to_dict(), allow_nan=False)))
    assert (back.converged, back.iterations, back.cost_ratio) == (
        m.converged, m.iterations, m.cost_ratio)
    assert back == m
    arx = fit(Experiment(u, y, 0.1), method="arx")
    assert arx.converged and arx.iterations == 0 and arx.cost_ratio == 1.0
    batch = fit_each(Experiment(u, y, 0.1), method="oe")
    assert batch.converged.all() and (batch.iterations >= 0).all()
    assert batch[3].cost_ratio == batch.cost_ratio[3] < 1.0
    d = batch.to_dict()
    assert d["converged"] == [True] * 5 and len(d["cost_ratio"]) == 5


def test_position_data_is_recognised_as_an_integrator():
    # an angle sensor instead of a speed: y is the integral of the motor's output
    truth = paper_true_model()
    rng = np.random.default_rng(0)
    u = PRBS(order=8, clock_period=3).generate(2000)
    angle = np.cumsum(truth.simulate(u)) * 0.1
    records = [ExperimentRecord(0, None, np.arange(2000), 0.1 * np.arange(2000), u,
                                angle + 0.01 * rng.standard_normal(2000))]
    result = analyse(records, FitConfig(methods=("arx", "oe")), 0.1)
    kinds = {f["kind"]: f for f in result.findings}
    assert "integrator" in kinds and "--derivative" in kinds["integrator"]["message"]
    assert any("--derivative" in line for line in warning_lines(result))
    # the speed itself is no integrator
    speed = [ExperimentRecord(0, None, np.arange(2000), 0.1 * np.arange(2000), u,
                              truth.simulate(u) + 0.01 * rng.standard_normal(2000))]
    result = analyse(speed, FitConfig(methods=("arx", "oe")), 0.1)
    assert not result.findings
