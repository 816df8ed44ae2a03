"""Identification from closed-loop data, not fooled by the feedback.

Under feedback the input ``u`` depends on earlier output noise, so least squares and output
error on ``(u, y)`` are biased (:func:`motorid.ident.metrics.feedback_test` sees it). The
setpoint ``r`` is independent of the noise. This is the two-stage form of the joint
input–output approach, with the setpoint as the instrument: stage one takes the part of
``u`` that the setpoint drives, which for experiments that repeat the same setpoint from
rest is their mean (the noise's part averages out, by 1/N in variance); stage two fits the
output-error model from that noise-free input to the mean speed, an open-loop problem.
The known controller checks stage one: it must reproduce the mean input from the setpoint
and the mean speed.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from motorid.ident import Experiment, Model, fit

__all__ = ["fit_closed_loop", "CLOSED_LOOP_METHOD"]

CLOSED_LOOP_METHOD = ("two-stage joint input–output: the setpoint-driven input (the mean "
                      "over experiments of the same setpoint), then OE to the mean speed")


def fit_closed_loop(plant: Any, gains: Any,
                    experiments: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
                    ) -> tuple[Model, dict[str, Any]]:
    """A model of the plant from closed-loop experiments ``[(r, u, y), …]`` (rad/s, V,
    rad/s, each from rest, the same setpoint), of ``plant.model``'s orders.

    Raises
    ------
    numpy.linalg.LinAlgError
        Fewer than two experiments of the same setpoint (one cannot separate the
        setpoint's part of ``u`` from the noise's), or a fit that fails.
    """
    n = min(len(r) for r, _u, _y in experiments) if experiments else 0
    same = [e for e in experiments if np.array_equal(e[0][:n], experiments[0][0][:n])]
    if len(same) < 2 or n < 10:
        raise np.linalg.LinAlgError(
            "closed-loop identification needs at least two experiments of the same setpoint "
            "(run with --experiments 2 or more)")
    u = np.mean([e[1][:n] for e in same], axis=0)
    y = np.mean([e[2][:n] for e in same], axis=0)
    model = plant.model
    try:
        fitted = fit([Experiment(u, y, model.dt)], na=model.na, nb=model.nb, nk=model.nk,
                     method="oe")
    except (ValueError, RuntimeError) as e:
        raise np.linalg.LinAlgError(str(e)) from None
    return fitted, {"method": CLOSED_LOOP_METHOD, "experiments": len(same), "samples": n,
                    "converged": bool(fitted.converged)}
