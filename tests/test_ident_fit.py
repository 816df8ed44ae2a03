"""ARX/IV/SRIV/OE fitting: exact recovery, the paper's Table 1, batching, pooling, RLS."""

from __future__ import annotations

import numpy as np
import pytest

from motorid.ident import (
    DEFAULT_METHOD,
    METHODS,
    Experiment,
    Model,
    RecursiveLeastSquares,
    average,
    fit,
    fit_each,
    merge,
)
from motorid.ident.crb import cramer_rao_bound
from motorid.ident.experiment import check_orders
from motorid.ident.metrics import rmse_simulation
from motorid.ident.regressors import regressor_matrix
from motorid.ident.study import paper_step_input, paper_true_model

# The paper's Table 1 (k = 1 … 32): unit step from the second sample, 4 decimals.
TABLE1_Y = np.array([
    0, 0, 0.0541, 0.1318, 0.1966, 0.2465, 0.2843, 0.3128, 0.3343, 0.3505, 0.3627, 0.3719,
    0.3789, 0.3841, 0.3880, 0.3910, 0.3933, 0.3949, 0.3962, 0.3972, 0.3979, 0.3984, 0.3988,
    0.3992, 0.3994, 0.3996, 0.3997, 0.3998, 0.3999, 0.3999, 0.4000, 0.4000])
EQ3 = np.array([-0.92439, 0.12873, 0.05414, 0.02760])


def stable_system(na: int, nb: int, nk: int, rng: np.random.Generator) -> Model:
    """A random stable system with real poles in (−0.9, 0.9) and b of order 1."""
    poles = rng.uniform(-0.9, 0.9, na)
    a = np.poly(poles)[1:] if na else np.zeros(0)
    b = rng.uniform(0.2, 1.0, nb) * rng.choice([-1, 1], nb)
    return Model(np.r_[a, b], na, nb, nk, 0.1)


def test_truth_is_eq3():
    np.testing.assert_allclose(paper_true_model().theta, EQ3, atol=5e-6)


@pytest.mark.parametrize("na,nb,nk", [(1, 1, 1), (2, 2, 1), (2, 3, 1), (3, 2, 0), (3, 3, 2),
                                      (4, 2, 1), (0, 3, 1), (1, 4, 3)])
@pytest.mark.parametrize("method", ["arx", "oe"])
def test_noise_free_recovery(na, nb, nk, method):
    rng = np.random.default_rng(100 * na + 10 * nb + nk)
    truth = stable_system(na, nb, nk, rng)
    u = rng.standard_normal(400)
    y = truth.simulate(u)
    model = fit(Experiment(u, y, 0.1), method=method, na=na, nb=nb, nk=nk)
    np.testing.assert_allclose(model.theta, truth.theta, rtol=0, atol=1e-10)
    assert model.n_samples == 400 - max(na, nk + nb - 1)


def test_fit_each_recovers_every_experiment_noise_free():
    rng = np.random.default_rng(7)
    truth = stable_system(3, 2, 1, rng)
    u = rng.standard_normal((50, 120))
    batch = fit_each(Experiment(u, truth.simulate(u), 0.1), na=3, nb=2, nk=1)
    assert batch.theta.shape == (50, 5) and batch.ok.all() and len(batch) == 50
    np.testing.assert_allclose(batch.theta, np.tile(truth.theta, (50, 1)), atol=1e-9)


def test_table1_gives_eq3_within_the_rounding_of_the_table():
    e = Experiment(paper_step_input(), TABLE1_Y, 0.1)
    # 4 decimals: rounding error of variance (1e-4)²/12 acts as output noise
    sigma_table = 1e-4 / np.sqrt(12)
    bound = 3 * np.sqrt(np.diag(cramer_rao_bound(paper_true_model(), e.u, sigma_table)))
    for method in ("arx", "oe"):
        model = fit(e, method=method)
        assert model.n_samples == 30                  # rows k = 3 … 32, as in the paper
        assert np.all(np.abs(model.theta - paper_true_model().theta) <= bound), method
        assert rmse_simulation(model, e) < 1e-4


def test_paper_regression_uses_rows_3_to_32():
    phi, target = regressor_matrix(TABLE1_Y, paper_step_input(), check_orders(2, 2, 1))
    assert phi.shape == (30, 4)
    np.testing.assert_array_equal(target, TABLE1_Y[2:])
    np.testing.assert_array_equal(phi[:, 0], -TABLE1_Y[1:31])
    np.testing.assert_array_equal(phi[:, 1], -TABLE1_Y[0:30])
    np.testing.assert_array_equal(phi[:, 2], paper_step_input()[1:31])


@pytest.mark.parametrize("method", METHODS)
def test_batched_equals_loop(method):
    rng = np.random.default_rng(3)
    truth = paper_true_model()
    u = np.tile(paper_step_input(), (40, 1)) + 0.5 * rng.standard_normal((40, 32))
    y = truth.simulate(u) + 0.01 * rng.standard_normal(u.shape)
    batch = fit_each(Experiment(u, y, 0.1), method=method)
    loop = [fit(Experiment(u[i], y[i], 0.1), method=method) for i in range(40)]
    assert batch.ok.all()
    np.testing.assert_allclose(batch.theta, [m.theta for m in loop], rtol=0, atol=1e-7)
    np.testing.assert_allclose(batch.noise_variance, [m.noise_variance for m in loop],
                               rtol=1e-5)
    np.testing.assert_allclose(batch.covariance, [m.covariance for m in loop], rtol=1e-4,
                               atol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3, 5, 17, 19, 40])
def test_a_records_fit_does_not_depend_on_the_rest_of_its_batch(n):
    # the runner fits experiments in batches of whatever ended in the last 0.2 s; a re-fit
    # of the saved session fits them all at once: both must give the same bits
    rng = np.random.default_rng(11)
    u = np.tile(paper_step_input(), (41, 1))
    y = paper_true_model().simulate(u) + 0.012 * rng.standard_normal(u.shape)
    everything = fit_each(Experiment(u, y, 0.1)).theta
    np.testing.assert_array_equal(fit_each(Experiment(u[:n], y[:n], 0.1)).theta,
                                  everything[:n])
    np.testing.assert_array_equal(fit_each(Experiment(u[-n:], y[-n:], 0.1)).theta,
                                  everything[-n:])


def test_fit_each_list_of_mixed_lengths_keeps_order():
    rng = np.random.default_rng(4)
    truth = paper_true_model()
    exps = []
    for n in (60, 40, 60, 80, 40):
        u = rng.standard_normal(n)
        exps.append(Experiment(u, truth.simulate(u) + 0.01 * rng.standard_normal(n), 0.1))
    batch = fit_each(exps)
    for i, e in enumerate(exps):
        np.testing.assert_allclose(batch.theta[i], fit(e, method="arx").theta, atol=1e-9)
    assert list(batch.n_samples) == [58, 38, 58, 78, 38]


def test_pooled_rows_never_span_experiments():
    rng = np.random.default_rng(5)
    truth = paper_true_model()
    parts = []
    for n in (50, 70):
        u = rng.standard_normal(n)
        parts.append((u, truth.simulate(u) + 0.02 * rng.standard_normal(n)))
    orders = check_orders(2, 2, 1)
    phis, ts = zip(*(regressor_matrix(y, u, orders) for u, y in parts), strict=True)
    expected = np.linalg.lstsq(np.vstack(phis), np.concatenate(ts), rcond=None)[0]
    pooled = fit([Experiment(u, y, 0.1) for u, y in parts], method="arx")
    np.testing.assert_allclose(pooled.theta, expected, atol=1e-12)
    assert pooled.n_samples == 48 + 68
    # concatenating the records instead would add rows that span the boundary
    cat = fit(Experiment(np.r_[parts[0][0], parts[1][0]], np.r_[parts[0][1], parts[1][1]], 0.1),
              method="arx")
    assert cat.n_samples == 118 and not np.allclose(cat.theta, expected, atol=1e-6)


def test_2d_experiment_pools_like_a_list():
    rng = np.random.default_rng(6)
    u = rng.standard_normal((5, 30))
    y = paper_true_model().simulate(u) + 0.01 * rng.standard_normal(u.shape)
    for method in ("arx", "oe"):
        a = fit(Experiment(u, y, 0.1), method=method)
        b = fit([Experiment(u[i], y[i], 0.1) for i in range(5)], method=method)
        np.testing.assert_allclose(a.theta, b.theta, atol=1e-12)


def test_oe_solvers_agree_and_covariance_is_the_crb_form():
    rng = np.random.default_rng(8)
    truth = paper_true_model()
    u = rng.standard_normal(3000)
    y = truth.simulate(u) + 0.05 * rng.standard_normal(3000)
    e = Experiment(u, y, 0.1)
    lm = fit(e, method="oe")
    ls = fit(e, method="oe", solver="least_squares")
    # both stop far inside the statistical precision: 1e-3 standard errors
    assert np.all(np.abs(lm.theta - ls.theta) <= 1e-3 * lm.theta_std)
    crb = cramer_rao_bound(lm, u, np.sqrt(lm.noise_variance))
    np.testing.assert_allclose(lm.covariance, crb, rtol=1e-6)
    assert DEFAULT_METHOD == "oe"


def test_rls_with_unit_forgetting_equals_batch_ls():
    rng = np.random.default_rng(9)
    truth = paper_true_model()
    records = []
    for n in (150, 90):
        u = rng.standard_normal(n)
        records.append((u, truth.simulate(u) + 0.02 * rng.standard_normal(n)))
    rls = RecursiveLeastSquares(2, 2, 1, dt=0.1)
    for i, (u, y) in enumerate(records):
        if i:
            rls.new_experiment()
        for start in range(0, len(u), 17):              # blocks of 17 samples
            rls.update(u[start:start + 17], y[start:start + 17])
    batch = fit([Experiment(u, y, 0.1) for u, y in records], method="arx")
    np.testing.assert_allclose(rls.theta, batch.theta, atol=1e-10)
    assert rls.n_samples == batch.n_samples == 148 + 88
    np.testing.assert_allclose(rls.model().covariance, batch.covariance, rtol=1e-8)


def test_rls_forgetting_tracks_a_change():
    rng = np.random.default_rng(10)
    before = paper_true_model()
    after = Model(before.theta * [1, 1, 1.5, 1.5], 2, 2, 1, 0.1)
    u = rng.standard_normal(4000)
    y = np.r_[before.simulate(u)[:2000], after.simulate(u)[2000:]]
    y = y + 0.002 * rng.standard_normal(4000)
    rls = RecursiveLeastSquares(2, 2, 1, forgetting=0.98)
    for start in range(0, 4000, 100):
        rls.update(u[start:start + 100], y[start:start + 100])
    np.testing.assert_allclose(rls.theta, after.theta, atol=0.01)


def test_average_is_the_paper_mean_and_merge_weights_by_covariance():
    rng = np.random.default_rng(11)
    truth = paper_true_model()
    u = np.tile(paper_step_input(), (30, 1))
    y = truth.simulate(u) + 0.012 * rng.standard_normal(u.shape)
    batch = fit_each(Experiment(u, y, 0.1))
    avg = average(batch)
    np.testing.assert_allclose(avg.theta, batch.theta.mean(axis=0), atol=1e-15)
    np.testing.assert_allclose(avg.theta_std, batch.theta.std(axis=0, ddof=1), atol=1e-15)
    np.testing.assert_allclose(avg.theta_sem, avg.theta_std / np.sqrt(30), atol=1e-15)
    assert avg.n == 30 and avg.method == "mean"
    assert np.allclose(average(list(batch)).theta, avg.theta)
    # merge of independent OE fits of one system is consistent and near the pooled fit
    u2 = rng.standard_normal((4, 500))
    y2 = truth.simulate(u2) + 0.02 * rng.standard_normal(u2.shape)
    models = [fit(Experiment(u2[i], y2[i], 0.1)) for i in range(4)]
    m = merge(models)
    info = sum(np.linalg.inv(x.covariance) for x in models)
    np.testing.assert_allclose(m.covariance, np.linalg.inv(info), rtol=1e-10)
    assert m.dof == 12 and m.consistent
    pooled = fit(Experiment(u2, y2, 0.1))
    assert np.all(np.abs(m.theta - pooled.theta) < 0.5 * pooled.theta_std)
    # an estimate of another system fails the χ² test
    other = Model(truth.theta * [1, 1, 2, 2], 2, 2, 1, 0.1, "oe", models[0].covariance)
    assert not merge([*models, other]).consistent
