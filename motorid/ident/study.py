"""The paper's Monte Carlo study, and the estimators that fix its bias.

The paper fits ``y_k + a1 y_{k−1} + a2 y_{k−2} = b1 u_{k−1} + b2 u_{k−2}`` by least squares
to each of 200 unit-step experiments (32 samples, h = 0.1 s) with Gaussian output noise of
3 % of the steady state, and averages the estimates. :func:`paper_study` repeats that whole
procedure ``repetitions`` times (vectorised: all repetitions are fitted at once) and scores
each estimator against the truth and the Cramér–Rao bound of the data it saw.

Example
-------
>>> from motorid.ident.study import paper_study
>>> table = paper_study(repetitions=20, seed=1)
>>> print(table)                                        # doctest: +SKIP
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from motorid.ident.crb import cramer_rao_bound
from motorid.ident.estimate import fit_groups
from motorid.ident.model import Model

__all__ = ["StudyRow", "StudyTable", "paper_study", "paper_true_model", "paper_step_input"]


def paper_true_model() -> Model:
    """Eq. (3) of the paper, exactly: :data:`motorid.motor.PAPER_MOTOR` sampled at 0.1 s."""
    from motorid.motor import PAPER_MOTOR

    theta, na, nb, nk = PAPER_MOTOR.discretize(0.1).arx_theta("speed")
    return Model(theta, na, nb, nk, 0.1, "true")


def paper_step_input(n_samples: int = 32) -> np.ndarray:
    """The paper's input (Table 1): ``u_1 = 0``, then 1 from the second sample on."""
    return np.r_[0.0, np.ones(n_samples - 1)]


@dataclass(frozen=True)
class StudyRow:
    """One estimator's score over the repetitions.

    Attributes
    ----------
    name : str
    relative_error : float
        Mean over repetitions of ``‖θ̂ − θ‖ / ‖θ‖``.
    step_rmse : float
        Mean over repetitions of the RMSE between the estimated and the true step response.
    mse_over_crb : float
        ``mean ‖θ̂ − θ‖² / trace(CRB)``, the CRB of the data the estimator saw
        (1 is the best any unbiased estimator can do).
    bias_over_crb_std : ndarray
        ``(mean θ̂ − θ) / σ_CRB`` per parameter.
    theta_mean : ndarray
        Mean estimate over the repetitions.
    failures : int
        Repetitions where the estimator gave no model.
    """

    name: str
    relative_error: float
    step_rmse: float
    mse_over_crb: float
    bias_over_crb_std: np.ndarray
    theta_mean: np.ndarray
    failures: int = 0

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return {"name": self.name, "relative_error": self.relative_error,
                "step_rmse": self.step_rmse, "mse_over_crb": self.mse_over_crb,
                "bias_over_crb_std": self.bias_over_crb_std.tolist(),
                "theta_mean": self.theta_mean.tolist(), "failures": self.failures}


@dataclass(frozen=True)
class StudyTable:
    """The study's result: one :class:`StudyRow` per estimator, and its settings."""

    rows: list[StudyRow]
    true_theta: np.ndarray
    settings: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str) -> StudyRow:
        for row in self.rows:
            if row.name == name:
                return row
        raise KeyError(f"no row {name!r}; rows are {[r.name for r in self.rows]}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return {"true_theta": self.true_theta.tolist(), "settings": dict(self.settings),
                "rows": [r.to_dict() for r in self.rows]}

    def to_markdown(self) -> str:
        """A markdown table."""
        lines = ["| estimator | mean relative parameter error | step-response RMSE | "
                 "MSE / trace(CRB) |", "|---|---|---|---|"]
        for r in self.rows:
            lines.append(f"| {r.name} | {100 * r.relative_error:.3g} % | {r.step_rmse:.3g} | "
                         f"{r.mse_over_crb:.3g} |")
        return "\n".join(lines)

    def __str__(self) -> str:
        s = self.settings
        head = (f"Monte Carlo: {s.get('repetitions')} repetitions × {s.get('n_experiments')} "
                f"experiments × {s.get('n_samples')} samples, σ = {s.get('sigma')}")
        width = max(len(r.name) for r in self.rows)
        lines = [head, f"{'estimator':<{width}}  rel. error  step RMSE  MSE/CRB",
                 "-" * (width + 33)]
        for r in self.rows:
            lines.append(f"{r.name:<{width}}  {100 * r.relative_error:8.3g} %  "
                         f"{r.step_rmse:9.3g}  {r.mse_over_crb:7.3g}")
        return "\n".join(lines)


def _score(name: str, theta_hat: np.ndarray, truth: Model, u: np.ndarray,
           crb: np.ndarray) -> StudyRow:
    theta_hat = np.atleast_2d(theta_hat)
    good = np.all(np.isfinite(theta_hat), axis=1)
    th = theta_hat[good]
    err = th - truth.theta
    rel = np.linalg.norm(err, axis=1) / np.linalg.norm(truth.theta)
    y_true = truth.simulate(u)
    steps = np.array([Model(t, truth.na, truth.nb, truth.nk, truth.dt).simulate(u) for t in th])
    step_rmse = np.sqrt(np.mean((steps - y_true) ** 2, axis=1))
    mse = float(np.mean(np.sum(err**2, axis=1)))
    std = np.sqrt(np.diag(crb))
    return StudyRow(name, float(rel.mean()), float(step_rmse.mean()), mse / float(np.trace(crb)),
                    (th.mean(axis=0) - truth.theta) / std, th.mean(axis=0),
                    int(np.count_nonzero(~good)))


ESTIMATORS = ("noise-free LS", "LS, one noisy experiment", "LS each → mean (the paper)",
              "LS pooled", "IV pooled", "SRIV pooled", "OE pooled")
"""Row names of :func:`paper_study`, in order."""


def paper_study(n_experiments: int = 200, repetitions: int = 200, sigma: float = 0.012,
                n_samples: int = 32, seed: int = 0, true_model: Model | None = None,
                u: np.ndarray | None = None) -> StudyTable:
    """Run the paper's experiment ``repetitions`` times and score every estimator.

    Parameters
    ----------
    n_experiments : int
        Noisy experiments per repetition (the paper: 200).
    repetitions : int
        Monte Carlo repetitions of the whole procedure.
    sigma : float
        Output noise standard deviation (the paper: 3 % of the 0.4 steady state = 0.012).
    n_samples : int
        Samples per experiment (the paper: 32).
    seed : int
        Seed of ``numpy.random.default_rng``.
    true_model : Model, optional
        Default :func:`paper_true_model`.
    u : ndarray, optional
        Input of every experiment; default :func:`paper_step_input`.

    Returns
    -------
    StudyTable
        Rows named as in :data:`ESTIMATORS`.
    """
    for name, value in (("n_experiments", n_experiments), ("repetitions", repetitions)):
        if int(value) != value or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be > 0, got {sigma!r}")
    truth = true_model or paper_true_model()
    u = paper_step_input(n_samples) if u is None else np.asarray(u, dtype=float)
    rng = np.random.default_rng(seed)
    y0 = truth.simulate(u)
    shape = (repetitions, n_experiments, len(u))
    y = y0 + sigma * rng.standard_normal(shape)
    uu = np.broadcast_to(u, shape)
    orders = {"na": truth.na, "nb": truth.nb, "nk": truth.nk}
    crb_one = cramer_rao_bound(truth, u, sigma)
    crb_all = crb_one / n_experiments
    rows = []
    clean = fit_groups([y0[None, None]], [u[None, None]], "arx", **orders)
    rows.append(_score(ESTIMATORS[0], clean.theta, truth, u, crb_one))
    one = fit_groups([y[:, :1]], [uu[:, :1]], "arx", **orders)
    rows.append(_score(ESTIMATORS[1], one.theta, truth, u, crb_one))
    each = fit_groups([y.reshape(-1, 1, len(u))], [uu.reshape(-1, 1, len(u))], "arx",
                      **orders)
    per = np.where(each.ok[:, None], each.theta, np.nan).reshape(repetitions, n_experiments, -1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(per, axis=1)
    rows.append(_score(ESTIMATORS[2], mean, truth, u, crb_all))
    for name, method in zip(ESTIMATORS[3:], ("arx", "iv", "sriv", "oe"), strict=True):
        res = fit_groups([y], [uu], method, **orders)
        rows.append(_score(name, np.where(res.ok[:, None], res.theta, np.nan), truth, u,
                           crb_all))
    settings = {"n_experiments": n_experiments, "repetitions": repetitions, "sigma": sigma,
                "n_samples": len(u), "seed": seed, "dt": truth.dt}
    return StudyTable(rows, truth.theta.copy(), settings)
