"""Order selection compares every candidate on the same rows, whatever the units of y."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from motorid.ident import DEFAULT_METHOD, Experiment
from motorid.ident.metrics import select_order
from motorid.ident.study import paper_step_input, paper_true_model
from motorid.signals import PRBS


def test_the_papers_step_design_selects_the_true_orders():
    # 200 unit steps from rest, 3 % output noise: (2, 2, 1) is the motor; candidates with
    # fewer lags used to win on their extra rows (N ln V with N of their own)
    truth = paper_true_model()
    u = np.tile(paper_step_input(), (200, 1))
    picks, rows = [], set()
    for seed in range(10):
        y = truth.simulate(u) + 0.012 * np.random.default_rng(seed).standard_normal(u.shape)
        sel = select_order(Experiment(u, y, 0.1), range(1, 4), range(1, 4), (0, 1, 2),
                           method="oe")
        picks.append(sel.orders)
        rows |= {row.get("n_rows") for row in sel.table}
        if sel.orders != (2, 2, 1):
            # a step hardly tells a fast second pole from an extra input lag: the only
            # rival is (1, 3, 1), as many parameters and within noise of the same loss
            value = {(r["na"], r["nb"], r["nk"]): r["value"] for r in sel.table}
            assert sel.orders == (1, 3, 1) and value[(2, 2, 1)] - value[(1, 3, 1)] < 3.0
    assert picks.count((2, 2, 1)) >= 8, picks
    assert rows == {200 * 32}                   # every candidate: every row of every record


def test_the_choice_does_not_depend_on_the_units_of_y():
    truth = paper_true_model()
    u = PRBS(order=9, clock_period=1).generate(2000)
    y = truth.simulate(u) + 0.01 * np.random.default_rng(0).standard_normal(2000)
    in_rad_s = select_order(Experiment(u, y, 0.1), range(1, 5), range(1, 5), (0, 1, 2))
    in_mrad_s = select_order(Experiment(u, 1000 * y, 0.1), range(1, 5), range(1, 5), (0, 1, 2))
    assert in_rad_s.orders == in_mrad_s.orders == (2, 2, 1)
    # the criterion moves by the same N ln(1000²) for every candidate
    n = in_rad_s.table[0]["n_rows"]
    by_orders = {(r["na"], r["nb"], r["nk"]): r["value"] for r in in_rad_s.table}
    for r in in_mrad_s.table:
        shift = r["value"] - by_orders[(r["na"], r["nb"], r["nk"])]
        assert shift == pytest.approx(n * math.log(1e6), rel=1e-6)


def test_the_default_estimator_is_fits_and_resists_output_noise():
    # least squares is biased under output noise and then favours extra lags
    truth = paper_true_model()
    rng = np.random.default_rng(3)
    u = PRBS(order=9, clock_period=2).generate(3000)
    y = truth.simulate(u) + 0.01 * rng.standard_normal(3000)
    e = Experiment(u, y, 0.1)
    arx = select_order(e, range(1, 4), range(1, 5), (1,), method="arx")
    assert arx.orders != (2, 2, 1)
    sel = select_order(e, range(1, 4), range(1, 5), (1,))
    assert sel.orders == (2, 2, 1) and sel.best.method == DEFAULT_METHOD == "oe"
    # the best model is the plain fit of those orders, on the estimator's own rows
    assert sel.best.n_samples == 3000 - 2


def test_equation_error_data_selects_the_arx_structure_with_arx():
    truth = paper_true_model()
    rng = np.random.default_rng(32)
    u = rng.standard_normal(3000)
    y = lfilter(truth.b, truth.a, u) + lfilter([1.0], truth.a, 0.01 * rng.standard_normal(3000))
    sel = select_order(Experiment(u, y, 0.1), range(1, 4), range(1, 4), (0, 1, 2), method="arx")
    assert sel.orders == (2, 2, 1)
