"""Refuse only what the data cannot determine, whatever the units and the conditioning."""

from __future__ import annotations

import numpy as np
import pytest

from motorid.ident import Experiment, Model, PoorExcitation, fit, fit_each
from motorid.ident.crb import cramer_rao_bound, fisher_information
from motorid.ident.study import paper_true_model
from motorid.signals import PRBS


def _slow_third_order() -> Model:
    """Poles 0.999, 0.99 and 0.9 at h = 1 ms, unit gain."""
    a = np.poly([0.999, 0.99, 0.9])[1:]
    return Model(np.r_[a, np.ones(3) * (1 + a.sum()) / 3], 3, 3, 1, 0.001)


def test_least_squares_fits_noise_free_data_of_a_pole_at_0999():
    # the normal equations of these regressors have a condition number near 1e13: their
    # pivot screen refused them, although the data determine θ to rounding
    truth = _slow_third_order()
    u = PRBS(order=10, clock_period=400).generate(5000)
    e = Experiment(u, truth.simulate(u), 0.001)
    m = fit(e, method="arx", na=3, nb=3)
    np.testing.assert_allclose(m.theta, truth.theta, rtol=0, atol=1e-9)
    batch = fit_each(e, method="arx", na=3, nb=3)
    assert batch.ok[0]
    np.testing.assert_allclose(batch.theta[0], truth.theta, rtol=0, atol=1e-9)


def test_truly_collinear_regressors_are_refused_with_the_reason():
    u = np.ones(40)
    y = np.full(40, 0.4)                       # a step after steady state
    with pytest.raises(PoorExcitation, match=r"u\(k−1\) . u\(k−2\) ≈ 0|collinear"):
        fit(Experiment(u, y, 0.1), method="arx")


def test_the_bound_is_given_where_least_squares_fits_and_names_what_is_missing():
    # poles 0.99, 0.95 and 0.8 at h = 10 ms under a slow PRBS: the Fisher information has a
    # reciprocal condition of 3e-13, which the eigenvalue test took for "the input does not
    # excite every parameter", although least squares fits the same data to 1e-13
    a = np.poly([0.99, 0.95, 0.8])[1:]
    truth = Model(np.r_[a, np.ones(3) * (1 + a.sum()) / 3], 3, 3, 1, 0.01)
    u = PRBS(order=10, clock_period=20).generate(5000)
    ls = fit(Experiment(u, truth.simulate(u), 0.01), method="arx", na=3, nb=3)
    np.testing.assert_allclose(ls.theta, truth.theta, rtol=0, atol=1e-12)
    crb = cramer_rao_bound(truth, u, 0.01)
    info = fisher_information(truth, u, 0.01)
    d = np.sqrt(np.diag(info))
    # the bound inverts the information to the precision its condition allows
    np.testing.assert_allclose((crb * np.outer(d, d)) @ (info / np.outer(d, d)), np.eye(6),
                               atol=1e-2)
    assert np.all(np.diag(crb) > 0)
    # and what is truly missing is named
    with pytest.raises(ValueError, match="zero information"):
        cramer_rao_bound(truth, np.zeros(200), 0.01)


@pytest.mark.parametrize("scale", [1e-12, 1e12])
@pytest.mark.parametrize("method", ["iv", "sriv", "oe"])
def test_the_units_of_y_do_not_change_any_estimate(method, scale):
    truth = paper_true_model()
    rng = np.random.default_rng(0)
    u = rng.standard_normal(2000)
    y = truth.simulate(u) + 0.01 * rng.standard_normal(2000)
    ref = fit(Experiment(u, y, 0.1), method=method)
    m = fit(Experiment(u, scale * y, 0.1), method=method)
    np.testing.assert_allclose(m.theta[:2], ref.theta[:2], rtol=1e-6)
    np.testing.assert_allclose(m.theta[2:], scale * ref.theta[2:], rtol=1e-6)
    np.testing.assert_allclose(m.theta_std[2:], scale * ref.theta_std[2:], rtol=1e-5)
    assert m.cost_ratio == pytest.approx(ref.cost_ratio, rel=1e-6)


def test_a_step_at_sample_0_is_fitted_by_sriv_and_oe():
    # Model.step_response: u = 1 from k = 0, the motor at rest before. On the rows k ≥ 2
    # the input is constant, so least squares (and IV, whose equations are those rows)
    # cannot tell b1 from b2; the simulation from rest can, and the bound is finite
    truth = paper_true_model()
    u = np.ones(40)
    e = Experiment(u, truth.step_response(40), 0.1)
    for method in ("sriv", "oe"):
        m = fit(e, method=method)
        np.testing.assert_allclose(m.theta, truth.theta, rtol=0, atol=1e-9)
    noisy = Experiment(np.ones((100, 40)), truth.step_response(40)
                       + 0.005 * np.random.default_rng(1).standard_normal((100, 40)), 0.1)
    m = fit(noisy)
    crb = cramer_rao_bound(truth, [u] * 100, 0.005)
    assert np.all(np.abs(m.theta - truth.theta) < 4 * np.sqrt(np.diag(crb)))
    with pytest.raises(PoorExcitation, match=r"b1, b2 separately"):
        fit(e, method="arx")
