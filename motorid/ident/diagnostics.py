"""What to tell a user about a fit: one-line findings with the numbers behind them.

:func:`diagnose` looks at every fitted model and at the data, and returns a
:class:`Finding` for each of

- ``"not_converged"``: an iterative estimator stopped at its iteration limit, or found no
  step that lowers its cost (``Model.converged`` false);
- ``"far_from_noise_floor"``: a fit's mean squared residual is more than
  :data:`~motorid.ident.metrics.COST_RATIO_WARNING` times the noise estimate
  (``Model.cost_ratio``): a local minimum, orders too low, or coloured or fed-back noise;
- ``"integrator"``: the preferred model has a pole at ``z = 1`` within three standard
  errors — the output looks like a position (the integral of the speed);
- ``"closed_loop"``: the input is correlated with *earlier* residuals
  (:func:`~motorid.ident.metrics.feedback_test`) — a controller fed the output back — with
  the estimators that stay consistent named.

Each finding is one line (``message``); ``details`` holds the numbers for ``models.json``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from motorid.ident.experiment import Experiment
from motorid.ident.metrics import (
    COST_RATIO_WARNING,
    FEEDBACK_P_VALUE,
    feedback_test,
    integrator_test,
    residuals,
    whiteness_test,
)
from motorid.ident.model import Model

__all__ = ["Finding", "diagnose", "convergence_findings", "integrator_finding",
           "closed_loop_finding", "ITERATIVE", "PREFERENCE"]

ITERATIVE = ("iv", "sriv", "oe")
"""Estimators that iterate (and so carry a convergence flag worth reporting)."""

PREFERENCE = ("oe", "sriv", "iv", "arx")
"""Whose residuals the data tests use, first present first."""

NAMES = {"arx": "ARX", "iv": "IV", "sriv": "SRIV", "oe": "OE"}


@dataclass(frozen=True)
class Finding:
    """One thing worth telling about a fit or its data."""

    kind: str
    message: str
    method: str | None = None
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return {"kind": self.kind, "method": self.method, "message": self.message,
                "details": self.details}


def _name(method: str) -> str:
    return NAMES.get(method, method)


def convergence_findings(method: str, model: Model) -> list[Finding]:
    """Not converged, or far from the noise floor (iterative estimators only)."""
    if method not in ITERATIVE:
        return []
    out = []
    ratio = model.cost_ratio
    ratio_text = f"; its cost is {ratio:.3g}× the noise estimate" if np.isfinite(ratio) else ""
    if not model.converged:
        out.append(Finding(
            "not_converged",
            f"{_name(method)} did not converge ({model.iterations} iterations{ratio_text}): "
            "its estimate is not the optimum; raise max_iterations, or check the orders and "
            "the excitation", method,
            {"iterations": model.iterations, "cost_ratio": _num(ratio)}))
    elif np.isfinite(ratio) and ratio > COST_RATIO_WARNING:
        out.append(Finding(
            "far_from_noise_floor",
            f"{_name(method)}'s mean squared residual is {ratio:.3g}× the noise estimate "
            "(the one-step error of least squares): a local minimum, orders too low, or "
            "coloured or fed-back noise; compare orders with metrics.select_order and check "
            "the residual tests", method,
            {"cost_ratio": float(ratio), "iterations": model.iterations}))
    return out


def integrator_finding(method: str, model: Model, sigmas: float = 3.0) -> Finding | None:
    """A pole at ``z = 1`` within ``sigmas`` standard errors (``A(1) ≈ 0``), not cancelled by
    a zero there (``B(1)`` clear of zero: the gain is truly unbounded)."""
    a1, std = integrator_test(model)
    if model.na == 0 or not np.isfinite(std):
        return None
    if abs(a1) > sigmas * std:
        return None
    g = np.r_[np.zeros(model.na), np.ones(model.nb)]
    b1 = float(np.sum(model.theta[model.na:]))
    b1_std = float(np.sqrt(max(g @ model.covariance @ g, 0.0)))
    if abs(b1) <= sigmas * b1_std:      # a zero at z = 1 cancels it: over-parametrised
        return None
    return Finding(
        "integrator",
        f"{_name(method)} has a pole at z = 1 within {sigmas:g} standard errors "
        f"(A(1) = {a1:.2g} ± {std:.2g}): y looks like the integral of the input, a position "
        "or angle; fit its derivative (motorid fit --derivative) or record the speed",
        method, {"A1": a1, "A1_std": std, "B1": b1, "B1_std": b1_std})


def closed_loop_finding(models: Mapping[str, Model], experiments: Sequence[Experiment],
                        lags: int = 20) -> Finding | None:
    """The input reacts to earlier residuals of the preferred model: closed-loop data."""
    method = next((m for m in PREFERENCE if m in models), None)
    if method is None:
        return None
    model = models[method]
    k0 = max(model.na, model.nk + model.nb - 1)
    res, us = [], []
    for e in experiments:
        if e.n_samples <= k0 + 4:
            continue
        res += list(np.atleast_2d(residuals(model, e, "simulation")))
        us += list(np.atleast_2d(e.u)[:, k0:])
    if not res:
        return None
    test = feedback_test(res, us, lags)
    if test is None or test.p_value >= FEEDBACK_P_VALUE:
        return None
    oe_note = ""
    oe = models.get("oe")
    # (whether OE's residuals are white says whether OE, at least, stays consistent)
    white_p = None
    if oe is not None:
        r_oe = [r for e in experiments if e.n_samples > k0 + 4
                for r in np.atleast_2d(residuals(oe, e, "simulation"))]
        n_lags = min(lags, min(len(r) for r in r_oe) - 1)
        if n_lags >= 1:
            white_p = whiteness_test(r_oe, n_lags).p_value
            if white_p < 0.01:
                oe_note = " — its residuals here are not"
    return Finding(
        "closed_loop",
        f"the data look closed-loop: u follows earlier residuals of {_name(method)} "
        f"(χ² = {test.statistic:.3g} on {len(test.lags)} lags, {_p(test.p_value)}); of "
        f"motorid's estimators only OE (if the output noise is white{oe_note}) and ARX (if "
        "the noise is equation error) stay consistent, IV and SRIV do not; identify from "
        "the setpoint or open the loop", method,
        {"statistic": test.statistic, "lags": len(test.lags), "p_value": test.p_value,
         "oe_whiteness_p_value": white_p})


def diagnose(models: Mapping[str, Model], experiments: Sequence[Experiment]) -> list[Finding]:
    """Every finding about ``models`` (estimator key → model) fitted to ``experiments``."""
    out: list[Finding] = []
    for method, model in models.items():
        out += convergence_findings(method, model)
    preferred = next((m for m in PREFERENCE if m in models), None)
    if preferred is not None:
        found = integrator_finding(preferred, models[preferred])
        if found is not None:
            out.append(found)
    if experiments:
        found = closed_loop_finding(models, experiments)
        if found is not None:
            out.append(found)
    return out


def _p(p: float) -> str:
    return "p < 1e-16" if p < 1e-16 else f"p = {p:.1e}"


def _num(x: float) -> float | None:
    x = float(x)
    return None if np.isnan(x) else x
