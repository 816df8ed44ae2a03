"""How a model does on data it was not fitted to: simulation fit, RMSE and residual tests.

:func:`validate` simulates the model on every record (from rest, or from the estimated
initial state of a record marked ``at_rest=False``) and reports

- ``fit_percent``: the NRMSE fit ``100·(1 − ‖y − ŷ‖ / ‖y − ȳ‖)`` over every sample used;
- ``rmse_simulation``: the RMSE of the simulation error;
- ``whiteness``: Ljung's autocorrelation test of the simulation residuals (lags 1 … 20);
- ``independence``: their cross-correlation with past inputs (lags 0 … 20) — correlation
  left there is dynamics the model has not captured.

Both tests are χ² tests at the 1 % level (``passed`` when ``p_value ≥ 0.01``) and report
every lag's correlation against its ``2.58/√N`` band.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from motorid.ident.experiment import Experiment, as_experiments
from motorid.ident.metrics import (
    cross_correlation_test,
    fit_percent,
    residuals,
    whiteness_test,
)
from motorid.ident.model import Model

__all__ = ["validate", "TEST_LEVEL", "CONSTANT_INPUT"]

TEST_LEVEL = 0.01
"""A residual test fails below this p-value."""

CONSTANT_INPUT = ("not tested: the input is constant on the scored rows (a step is not rich "
                  "enough: its cross-correlation with past inputs is the residuals' mean at "
                  "every lag, no degrees of freedom); validate on a PRBS, multisine or chirp "
                  "record")
"""Why the independence test is not given on a step record."""


def _test(test: Any) -> dict[str, Any]:
    return {"lags": [int(test.lags[0]), int(test.lags[-1])], "statistic": test.statistic,
            "p_value": test.p_value, "passed": bool(test.p_value >= TEST_LEVEL),
            "max_correlation": float(np.max(np.abs(test.correlation))), "bound": test.bound}


def validate(model: Model, experiments: Experiment | Sequence[Experiment],
             lags: int = 20) -> dict[str, Any]:
    """Score ``model`` on ``experiments`` (held-out data).

    Parameters
    ----------
    model : Model
    experiments : Experiment or list of Experiment
        Same sample period as the model.
    lags : int
        Lags of the residual tests (fewer when the records are short).

    Returns
    -------
    dict
        ``fit_percent``, ``rmse_simulation``, ``n_samples``, and ``whiteness`` and
        ``independence``: ``{"lags": [first, last], "statistic", "p_value", "passed",
        "max_correlation", "bound"}``, or None with the reason in ``whiteness_reason`` and
        ``independence_reason`` (records too short, residuals all zero, or, for
        independence, an input constant on the scored rows: :data:`CONSTANT_INPUT`).

    Raises
    ------
    ValueError
        A sample period unlike the model's, or no samples beyond the model's lags.
    """
    items = as_experiments(experiments)
    if not np.isclose(items[0].dt, model.dt, rtol=1e-3, atol=0.0):
        raise ValueError(f"the validation data are sampled every {items[0].dt:g} s but the "
                         f"model every {model.dt:g} s")
    k0 = max(model.na, model.nk + model.nb - 1)
    records = [e for e in items if e.n_samples > k0 + 1]
    if not records:
        raise ValueError(f"no validation record is longer than the model's {k0} lags")
    res, ys, us = [], [], []
    for e in records:
        r = np.atleast_2d(residuals(model, e, "simulation"))
        y = np.atleast_2d(e.y)[:, k0:]
        u = np.atleast_2d(e.u)[:, k0:]
        res += list(r)
        ys += list(y)
        us += list(u)
    r_all = np.concatenate(res)
    y_all = np.concatenate(ys)
    out: dict[str, Any] = {
        "n_samples": int(r_all.size),
        "rmse_simulation": float(np.sqrt(np.mean(r_all**2))),
        "fit_percent": float(fit_percent(y_all, y_all - r_all)) if np.ptp(y_all) > 0 else None,
        "whiteness": None, "independence": None,
        "whiteness_reason": None, "independence_reason": None,
    }
    n_lags = min(lags, min(len(r) for r in res) - 1)
    if n_lags < 1:
        why = f"the records are too short to test (at most {k0 + 2} samples)"
        out["whiteness_reason"] = out["independence_reason"] = why
    elif not np.any(r_all):
        out["whiteness_reason"] = out["independence_reason"] = "the residuals are all zero"
    else:
        out["whiteness"] = _test(whiteness_test(res, n_lags))
        if any(np.ptp(u) > 0 for u in us):
            out["independence"] = _test(cross_correlation_test(res, us, n_lags))
        else:
            out["independence_reason"] = CONSTANT_INPUT
    return out
