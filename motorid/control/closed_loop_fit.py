"""Identification from closed-loop data with the known controller.

Under feedback the input ``u`` depends on earlier output noise, so least squares and output
error on ``(u, y)`` are biased (:func:`motorid.ident.metrics.feedback_test` sees it). The
setpoint ``r`` is independent of the noise, and the controller is known exactly (the
device's integer loop). This is the joint input–output approach with ``r`` as the
instrument: the noise-free closed loop is simulated from the measured ``r`` with the known
controller and the current model, and its input and output, ``û`` and ``ŷ`` (functions of
``r`` alone), are the instruments of an IV estimate of the ARX parameters from the measured
``(u, y)``; the simulation is repeated with the new model until the estimate settles.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from motorid.control.predict import simulate_closed_loop
from motorid.ident import Model

__all__ = ["fit_closed_loop", "CLOSED_LOOP_METHOD"]

CLOSED_LOOP_METHOD = ("joint input–output: IV with instruments simulated from the setpoint "
                      "through the known controller")


def _lagged(x: np.ndarray, lags: range) -> np.ndarray:
    n = len(x)
    cols = [np.concatenate([np.zeros(j), x[:n - j]]) for j in lags]
    return np.column_stack(cols)


def _regressors(u: np.ndarray, y: np.ndarray, na: int, nb: int, nk: int) -> np.ndarray:
    return np.hstack([-_lagged(y, range(1, na + 1)), _lagged(u, range(nk, nk + nb))])


def fit_closed_loop(plant: Any, gains: Any, experiments: list[tuple[np.ndarray, np.ndarray,
                                                                       np.ndarray]],
                    iterations: int = 4) -> tuple[Model, dict[str, Any]]:
    """A model of the plant from closed-loop experiments ``[(r, u, y), …]`` (rad/s, V,
    rad/s, each from rest), starting from ``plant.model``'s orders and values.

    Returns
    -------
    model : motorid.ident.Model
        ``method="iv"``, with the IV covariance.
    info : dict
        ``{"method", "iterations", "experiments", "samples", "condition"}``.
    """
    model = plant.model
    na, nb, nk = model.na, model.nb, model.nk
    p = na + nb
    theta = model.theta.copy()
    cond = float("nan")
    for _ in range(iterations):
        current = Model(theta, na, nb, nk, model.dt, "iv")
        zz, zp, zy, rows = np.zeros((p, p)), np.zeros((p, p)), np.zeros(p), []
        for r, u, y in experiments:
            sim = simulate_closed_loop(plant.with_model(current), gains, r)
            Z = _regressors(sim.u, sim.y_model, na, nb, nk)
            Phi = _regressors(u, y, na, nb, nk)
            zp += Z.T @ Phi
            zy += Z.T @ y
            zz += Z.T @ Z
            rows.append((Z, Phi, y))
        cond = float(np.linalg.cond(zp))
        new = np.linalg.solve(zp, zy)
        if np.allclose(new, theta, rtol=1e-6, atol=1e-12):
            theta = new
            break
        theta = new
    res = np.concatenate([y - Phi @ theta for _, Phi, y in rows])
    n = len(res)
    sigma2 = float(res @ res) / max(n - p, 1)
    inv = np.linalg.inv(zp)
    cov = sigma2 * inv @ zz @ inv.T
    fitted = Model(theta, na, nb, nk, model.dt, "iv", covariance=cov, noise_variance=sigma2,
                   n_samples=n, loss=float(res @ res) / n)
    return fitted, {"method": CLOSED_LOOP_METHOD, "experiments": len(experiments),
                    "samples": n, "condition": cond}
