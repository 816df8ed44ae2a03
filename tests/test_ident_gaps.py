"""A lost sample: the piece after it starts with the motor moving, and is fitted so."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from motorid.analysis import analyse
from motorid.cli import main
from motorid.config import FitConfig
from motorid.ident import Experiment, fit
from motorid.ident.crb import cramer_rao_bound
from motorid.ident.metrics import residuals
from motorid.ident.study import paper_step_input, paper_true_model
from motorid.signals import PRBS
from motorid.sink import ExperimentRecord

TRUTH = paper_true_model()
U = paper_step_input()
SIGMA = 0.012
CRB = cramer_rao_bound(TRUTH, [U] * 200, SIGMA)     # the full design, no sample lost


def _study_with_lost_samples(rng: np.random.Generator, lost: int = 20,
                             ) -> list[ExperimentRecord]:
    """The paper's 200 step experiments; ``lost`` of them lose one sample (k = 1 … 30)."""
    y = TRUTH.simulate(np.tile(U, (200, 1))) + SIGMA * rng.standard_normal((200, 32))
    hit = set(rng.choice(200, lost, replace=False).tolist())
    records = []
    for i in range(200):
        k = np.arange(32)
        if i in hit:
            k = np.delete(k, rng.integers(1, 31))
        records.append(ExperimentRecord(i, None, k, 0.1 * k, U[k], y[i, k]))
    return records


def test_the_runners_pooled_oe_with_lost_samples_reaches_the_bound():
    # 20 of the paper's 200 experiments lose one sample: the pieces after the gaps start
    # with the motor moving; simulated from rest they biased OE by ~20 CRB standard errors
    results = [analyse(_study_with_lost_samples(np.random.default_rng(rep)),
                       FitConfig(methods=("oe",)), 0.1) for rep in range(30)]
    errors = np.array([r.models["oe"].theta - TRUTH.theta for r in results])
    mse_over_crb = np.mean(np.sum(errors**2, axis=1)) / np.trace(CRB)
    bias = errors.mean(axis=0) / np.sqrt(np.diag(CRB))
    assert mse_over_crb <= 1.5, mse_over_crb
    assert np.all(np.abs(bias) < 0.6), bias          # 30 repetitions: ±0.55 is 3 σ
    # every lost sample leaves one piece after it long enough to fit, and it is said so
    assert all(0 < r.initial_states["after_gap"] <= 20 for r in results)


def test_a_piece_in_motion_has_its_initial_state_estimated_by_every_simulating_method():
    rng = np.random.default_rng(7)
    u = PRBS(order=8, clock_period=3).generate(1200)
    y = TRUTH.simulate(u) + 0.01 * rng.standard_normal(1200)
    # cut the record in pieces of 100 samples: all but the first start moving
    pieces = [Experiment(u[s:s + 100], y[s:s + 100], 0.1, at_rest=s == 0)
              for s in range(0, 1200, 100)]
    whole = fit(Experiment(u, y, 0.1), method="oe")
    for method in ("iv", "sriv", "oe"):
        m = fit(pieces, method=method)
        assert m.initial_states == 11
        assert np.all(np.abs(m.theta - TRUTH.theta) < 4 * m.theta_std), method
        # losing 11 × 2 initial-state parameters costs a little precision, never bias
        assert np.all(m.theta_std < 1.3 * whole.theta_std)
    # and the simulation residuals of a moving piece start from its estimated state
    r = residuals(TRUTH, pieces[5])
    assert np.std(r) == pytest.approx(0.01, rel=0.2)
    r_from_rest = residuals(TRUTH, Experiment(pieces[5].u, pieces[5].y, 0.1))
    assert np.abs(r_from_rest[:10]).max() > 5 * 0.01


def test_a_csv_with_one_sample_lost_every_30_is_fitted_without_bias(tmp_path):
    rng = np.random.default_rng(4)
    n = 3000
    u = PRBS(order=8, clock_period=2).generate(n)
    y = TRUTH.simulate(u) + 0.005 * rng.standard_normal(n)
    keep = np.ones(n, dtype=bool)
    keep[29::30] = False                               # one sample lost every 30
    t = 0.1 * np.arange(n)
    path = tmp_path / "lossy.csv"
    np.savetxt(path, np.column_stack([t[keep], u[keep], y[keep]]), delimiter=",",
               header="t,u,y", comments="")
    out = tmp_path / "lossy.json"
    with warnings.catch_warnings():
        warnings.simplefilter("error")                 # and no numpy warning leaks
        code = main(["fit", "--csv", str(path), "--u", "u", "--y", "y", "--t", "t",
                     "--method", "arx", "oe", "--save", str(out)])
    assert code == 0
    m = json.loads(out.read_text())
    oe = m["models"]["oe"]
    assert abs(m["metrics"]["oe"]["static_gain"] / TRUTH.static_gain - 1) < 0.01
    err = np.abs(np.array(oe["theta"]) - TRUTH.theta) / np.sqrt(np.diag(oe["covariance"]))
    assert np.all(err < 4), err
    assert m["initial_states"]["after_gap"] == 99 and oe["initial_states"] == 99
    # fit % is scored like RMSE sim: on the fitted rows, each piece from its estimated
    # state (it read 75.0 % when each piece's first samples got an extrapolated transient)
    assert m["metrics"]["oe"]["fit_percent"] == pytest.approx(97.408, abs=0.01)
    assert m["metrics"]["arx"]["fit_percent"] == pytest.approx(97.269, abs=0.01)


def test_data_that_begin_mid_experiment_are_said_as_such_not_as_lost_samples():
    # a time range of a long run (motorid fit --from): the record's first sample is k = 5
    rng = np.random.default_rng(11)
    u = PRBS(order=8, clock_period=3).generate(400)
    y = TRUTH.simulate(u) + 0.01 * rng.standard_normal(400)
    k = np.arange(5, 400)
    result = analyse([ExperimentRecord(0, None, k, 0.1 * k, u[k], y[k])],
                     FitConfig(methods=("oe",)), 0.1)
    assert result.initial_states == {"after_gap": 0, "not_at_rest": 0, "mid_start": 1,
                                     "dropped": 0}
    from motorid.analysis import warning_lines
    (line,) = [ln for ln in warning_lines(result) if "initial state" in ln]
    assert line.startswith("1 experiment(s) whose data begin after their first sample")
    assert "lost samples" not in line.replace("lost first samples", "")
