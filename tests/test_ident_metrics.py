"""Metrics against hand-computed values; order selection; residual tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from motorid.ident import Experiment, Model, fit
from motorid.ident.metrics import (
    aic,
    bic,
    cross_correlation_test,
    fit_percent,
    fpe,
    residuals,
    rmse,
    rmse_prediction,
    rmse_simulation,
    select_order,
    whiteness_test,
)
from motorid.ident.study import paper_true_model

Z99 = 2.5758293035489


def test_rmse_and_fit_percent_by_hand():
    assert rmse([1, 2, 3], [1, 2, 5]) == pytest.approx(math.sqrt(4 / 3), rel=1e-15)
    # ‖y − ŷ‖ = 2, ‖y − ȳ‖ = √2
    assert fit_percent([1, 2, 3], [1, 2, 5]) == pytest.approx(100 * (1 - 2 / math.sqrt(2)))
    assert fit_percent([1, 2, 3], [1, 2, 3]) == 100.0
    with pytest.raises(ValueError, match="y is constant"):
        fit_percent([1, 1, 1], [1, 2, 3])


def test_prediction_and_simulation_errors_are_named_apart():
    # y_k = 0.5 y_{k−1} + u_{k−1}
    m = Model([-0.5, 1.0], 1, 1, 1, 0.1, loss=0.0, n_samples=3)
    e = Experiment([1, 0, 0, 0], [0, 1, 1, 0], 0.1)
    # simulation 0, 1, 0.5, 0.25 → residuals on rows k ≥ 1: 0, 0.5, −0.25
    np.testing.assert_allclose(residuals(m, e, "simulation"), [0, 0.5, -0.25])
    assert rmse_simulation(m, e) == pytest.approx(math.sqrt(0.3125 / 3), rel=1e-15)
    # prediction 0.5 y_{k−1} + u_{k−1} = 1, 0.5, 0.5 → residuals 0, 0.5, −0.5
    np.testing.assert_allclose(residuals(m, e, "prediction"), [0, 0.5, -0.5])
    assert rmse_prediction(m, e) == pytest.approx(math.sqrt(0.5 / 3), rel=1e-15)


def test_whiteness_and_cross_correlation_by_hand():
    w = whiteness_test(np.array([1.0, -1.0, 1.0, -1.0]), lags=1)
    np.testing.assert_allclose(w.correlation, [-0.75])
    assert w.bound == pytest.approx(Z99 / 2, rel=1e-12)
    assert w.statistic == pytest.approx(4 * 0.75**2) and w.passed   # 0.75 < 1.29
    c = cross_correlation_test(np.array([0.0, 1.0, 0.0, -1.0]), np.array([1.0, 0.0, -1.0, 0.0]),
                               lags=1)
    # τ = 0: Σ e u = 0; τ = 1: Σ e_k u_{k−1} = 2 → (2/4)/√(0.5·0.5) = 1
    np.testing.assert_allclose(c.correlation, [0.0, 1.0], atol=1e-15)
    assert c.statistic == pytest.approx(4.0) and c.passed          # 1 < 2.58/√4


def test_residual_tests_on_a_true_and_a_wrong_model():
    rng = np.random.default_rng(30)
    truth = paper_true_model()
    u = rng.standard_normal(4000)
    y = truth.simulate(u) + 0.01 * rng.standard_normal(4000)
    e = Experiment(u, y, 0.1)
    good = residuals(truth, e)
    assert whiteness_test(good).passed and cross_correlation_test(good, u[2:]).passed
    wrong = Model([-0.5, 0.1], 1, 1, 1, 0.1)
    bad = residuals(wrong, e)
    assert not whiteness_test(bad[1:]).passed
    assert not cross_correlation_test(bad, u[1:]).passed


def test_information_criteria_by_hand():
    m = Model([0.1, 0.2, 0.3, 0.4], 2, 2, 1, 0.1, loss=0.01, n_samples=100)
    assert aic(m) == pytest.approx(100 * math.log(0.01) + 8, rel=1e-14)
    assert bic(m) == pytest.approx(100 * math.log(0.01) + 4 * math.log(100), rel=1e-14)
    assert fpe(m) == pytest.approx(0.01 * 1.04 / 0.96, rel=1e-14)
    with pytest.raises(ValueError, match="carries no fit loss"):
        aic(Model([0.1, 0.2], 1, 1, 1, 0.1))


def test_fit_loss_is_rss_over_rows():
    rng = np.random.default_rng(31)
    u = rng.standard_normal(300)
    y = paper_true_model().simulate(u) + 0.05 * rng.standard_normal(300)
    for method in ("arx", "oe"):
        m = fit(Experiment(u, y, 0.1), method=method)
        kind = "prediction" if method == "arx" else "simulation"
        r = residuals(m, Experiment(u, y, 0.1), kind)
        assert m.n_samples == r.size == 298
        assert m.loss == pytest.approx(np.mean(r**2), rel=1e-9)
        assert m.noise_variance == pytest.approx(np.sum(r**2) / (298 - 4), rel=1e-9)


def test_select_order_finds_the_arx_structure():
    rng = np.random.default_rng(32)
    truth = paper_true_model()
    u = rng.standard_normal(3000)
    # equation-error data: A y = B u + e
    y = lfilter(truth.b, truth.a, u) + lfilter([1.0], truth.a, 0.01 * rng.standard_normal(3000))
    sel = select_order(Experiment(u, y, 0.1), na=range(1, 4), nb=range(1, 4), nk=(0, 1, 2),
                       method="arx")       # the estimator whose noise model this is
    assert sel.orders == (2, 2, 1)
    assert len(sel.table) == 27 and sel.table[0]["value"] == min(r["value"] for r in sel.table)
    with pytest.raises(ValueError, match="criterion must be one of"):
        select_order(Experiment(u, y, 0.1), criterion="mdl")
