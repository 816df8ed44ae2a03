"""Bad input gets a ValueError that names the argument and what is allowed."""

from __future__ import annotations

import numpy as np
import pytest

from motorid.ident import Experiment, Model, PoorExcitation, RecursiveLeastSquares, fit, fit_each
from motorid.ident.crb import cramer_rao_bound
from motorid.ident.study import paper_step_input, paper_true_model

U = paper_step_input()
Y = paper_true_model().simulate(U)


@pytest.mark.parametrize("kwargs,match", [
    ({"u": np.ones(31), "y": Y}, "u and y must have the same shape"),
    ({"u": np.r_[U[:5], np.nan, U[6:]], "y": Y},
     r"u contains NaN or inf \(first at flat index 5\)"),
    ({"u": U, "y": np.r_[Y[:-1], np.inf]}, "y contains NaN or inf"),
    ({"u": U, "y": Y, "dt": 0.0}, "dt .* must be a finite number > 0"),
    ({"u": U, "y": Y, "dt": -0.1}, "dt .* must be a finite number > 0"),
    ({"u": U, "y": Y, "dt": float("nan")}, "dt .* must be a finite number > 0"),
    ({"u": U, "y": Y, "t": np.arange(3)}, "t must have 32 samples"),
    ({"u": np.ones((2, 2, 2)), "y": np.ones((2, 2, 2))}, "must be 1-D .* or 2-D"),
])
def test_experiment_rejects(kwargs, match):
    kwargs.setdefault("dt", 0.1)
    with pytest.raises(ValueError, match=match):
        Experiment(**kwargs)


@pytest.mark.parametrize("orders,match", [
    ({"na": -1}, "na must be ≥ 0"),
    ({"nb": 0}, "nb must be ≥ 1"),
    ({"nk": -2}, "nk must be ≥ 0"),
    ({"na": 1.5}, "na must be an integer"),
])
def test_bad_orders(orders, match):
    with pytest.raises(ValueError, match=match):
        fit(Experiment(U, Y, 0.1), method="arx", **orders)
    with pytest.raises(ValueError, match=match):
        fit_each(Experiment(U, Y, 0.1), **orders)


def test_too_few_samples():
    with pytest.raises(ValueError, match=r"experiments\[0\] has 2 samples but orders na=2, "
                                         "nb=2, nk=1 need more than 2"):
        fit(Experiment(U[:2], Y[:2], 0.1), method="arx")
    with pytest.raises(ValueError, match="1 regression rows for 4 parameters"):
        fit(Experiment(U[:3], Y[:3], 0.1), method="arx")
    with pytest.raises(ValueError, match=r"experiments\[0\] gives 3 regression rows for 4"):
        fit_each(Experiment(U[:5], Y[:5], 0.1))


def test_unknown_method_and_mixed_dt():
    with pytest.raises(ValueError, match="method must be one of 'arx', 'iv', 'sriv', 'oe'"):
        fit(Experiment(U, Y, 0.1), method="n4sid")
    with pytest.raises(ValueError, match=r"experiments\[1\].dt = 0.2 differs"):
        fit([Experiment(U, Y, 0.1), Experiment(U, Y, 0.2)])
    with pytest.raises(ValueError, match="experiments is empty"):
        fit([])


def test_step_after_steady_state_is_poor_excitation():
    u = np.ones(40)
    y = np.full(40, 0.4)
    with pytest.raises(PoorExcitation, match="poor excitation"):
        fit(Experiment(u, y, 0.1), method="arx")
    with pytest.raises(PoorExcitation, match="poor excitation"):
        fit(Experiment(u, y, 0.1))
    with pytest.warns(RuntimeWarning, match="1 of 1 experiments could not be fitted"):
        batch = fit_each(Experiment(u, y, 0.1))
    assert not batch.ok[0] and len(batch) == 0


def test_model_and_rls_reject_bad_values():
    with pytest.raises(ValueError, match="theta must have na \\+ nb = 4 entries, got 3"):
        Model([1.0, 2.0, 3.0], 2, 2, 1, 0.1)
    with pytest.raises(ValueError, match="dt .* must be > 0"):
        Model([0.1, 0.2], 1, 1, 1, 0.0)
    with pytest.raises(ValueError, match="forgetting must be in \\(0, 1\\]"):
        RecursiveLeastSquares(2, 2, 1, forgetting=1.5)
    rls = RecursiveLeastSquares(2, 2, 1)
    with pytest.raises(ValueError, match="same length"):
        rls.update(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="no estimate yet"):
        RecursiveLeastSquares(2, 2, 1, dt=0.1).model()
    with pytest.raises(ValueError, match="sigma .* must be > 0"):
        cramer_rao_bound(paper_true_model(), U, 0.0)
    with pytest.raises(ValueError, match="singular|zero information"):
        cramer_rao_bound(paper_true_model(), np.zeros(32), 0.01)
