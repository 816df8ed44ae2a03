"""The prediction's spread over the model's uncertainty.

Draws of ``θ`` from the model's covariance (a seeded normal), each simulated under the same
integer loop: the spread of the predicted overshoot and settling time, and how many draws
the loop does not hold stable.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from motorid.control.predict import simulate_closed_loop, step_metrics
from motorid.ident import Model

__all__ = ["overshoot_spread", "ROBUSTNESS_DRAWS"]

ROBUSTNESS_DRAWS = 100


def overshoot_spread(plant: Any, gains: Any, setpoint: np.ndarray, window: int,
                     draws: int = ROBUSTNESS_DRAWS, seed: int = 0) -> dict[str, Any]:
    """Predicted overshoot (%) and settling time (s) over ``draws`` parameter draws.

    Returns
    -------
    dict
        ``{"draws", "unstable", "overshoot": {"p5", "median", "p95"},
        "settling_time": {...}}``, or ``{"draws": 0, "reason": ...}`` without a covariance.
    """
    model = plant.model
    cov = model.covariance
    if cov is None or not np.all(np.isfinite(cov)):
        return {"draws": 0, "reason": f"the {model.method} model has no covariance"}
    rng = np.random.default_rng(seed)
    thetas = rng.multivariate_normal(model.theta, cov, size=draws, method="eigh")
    over, settle = [], []
    for theta in thetas:
        m = Model(theta, model.na, model.nb, model.nk, model.dt, model.method)
        resp = simulate_closed_loop(plant.with_model(m), gains, setpoint)
        met = step_metrics(resp.t, resp.r, resp.y, resp.u, window)
        over.append(met.overshoot)
        settle.append(met.settling_time)
    not_settled = int(np.count_nonzero(~np.isfinite(settle)))

    def pct(v: list[float]) -> dict[str, float | None]:
        a = np.asarray(v, dtype=float)
        a = a[np.isfinite(a)]
        if not len(a):
            return {"p5": None, "median": None, "p95": None}
        return {k: float(np.percentile(a, q)) for k, q in (("p5", 5), ("median", 50),
                                                          ("p95", 95))}
    return {"draws": draws, "seed": seed, "not_settled": not_settled,
            "overshoot": pct(over), "settling_time": pct(settle)}
