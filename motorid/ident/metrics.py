"""How good a model is: prediction and simulation errors, residual tests, order criteria.

Two errors are always named apart:

- **one-step prediction** (``rmse_prediction``): ``ŷ_k`` uses the measured past outputs;
  it is what ARX least squares minimises and it flatters a model.
- **simulation** (``rmse_simulation``): ``ŷ = B/A u`` from the input alone, from rest (or,
  for a record marked ``at_rest=False``, from its least-squares initial state); what the
  model does when used in place of the motor.

``fit_percent`` is the NRMSE fit ``100·(1 − ‖y − ŷ‖ / ‖y − ȳ‖)``. The residual tests follow
Ljung (System Identification, 2nd ed., §16.6): the residual autocorrelation (whiteness)
and its cross-correlation with past inputs, each against the 99 % band ``±2.58/√N``.
A third test, :func:`feedback_test`, looks the other way: residuals correlated with
*later* inputs mean the input reacted to the output noise — a closed loop.
AIC, BIC and FPE use the model's own loss ``V = RSS/N`` over ``N`` residuals and
``p = na + nb`` parameters: ``N ln V + 2p``, ``N ln V + p ln N``, ``V (1 + p/N)/(1 − p/N)``;
:func:`select_order` fits every candidate on the same rows, so that ``N`` is the same for
all and the ranking does not depend on the units of ``y``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2, norm

from motorid.ident.estimate import DEFAULT_METHOD
from motorid.ident.experiment import Experiment, as_experiments
from motorid.ident.initial_state import fit_transient, transient_basis
from motorid.ident.model import Model

__all__ = [
    "rmse", "fit_percent", "rmse_prediction", "rmse_simulation", "simulation_fit_percent",
    "residuals", "simulation",
    "CorrelationTest", "whiteness_test", "cross_correlation_test", "feedback_test",
    "integrator_test", "aic", "bic", "fpe", "OrderSelection", "select_order",
    "COST_RATIO_WARNING", "FEEDBACK_P_VALUE",
]

CONFIDENCE = 0.99
"""Confidence level of the residual correlation bands."""

COST_RATIO_WARNING = 1.5
"""A fit whose ``cost_ratio`` exceeds this is far from the noise floor (see
:attr:`motorid.ident.Model.cost_ratio`): under white output noise a converged OE or SRIV
fit of the right orders stays at or below 1."""

FEEDBACK_P_VALUE = 1e-6
""":func:`feedback_test` calls the data closed-loop below this p-value. The χ² of the test
assumes the residual is noise; a model that misses a nonlinearity (Coulomb friction, a dead
zone) leaves a deterministic error, and an input repeated in every experiment (the same
PRBS 20 times) correlates it with later inputs coherently, giving p ≈ 1e-4 on open-loop
data. Fed-back data give p below 1e-10 (a P controller at kp = 2: < 1e-16), so 1e-6
separates them."""


def _pair(y: np.ndarray, y_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    y = np.asarray(y, dtype=float)
    y_hat = np.asarray(y_hat, dtype=float)
    if y.shape != y_hat.shape:
        raise ValueError(f"y and y_hat must have the same shape, got {y.shape} and {y_hat.shape}")
    if y.size == 0:
        raise ValueError("y is empty")
    return y, y_hat


def rmse(y: np.ndarray, y_hat: np.ndarray) -> float:
    """Root mean square of ``y − y_hat``."""
    y, y_hat = _pair(y, y_hat)
    return float(np.sqrt(np.mean((y - y_hat) ** 2)))


def fit_percent(y: np.ndarray, y_hat: np.ndarray) -> float:
    """NRMSE fit ``100·(1 − ‖y − ŷ‖ / ‖y − ȳ‖)`` in percent (100 is perfect, may be < 0)."""
    y, y_hat = _pair(y, y_hat)
    spread = np.linalg.norm(y - y.mean())
    if spread == 0:
        raise ValueError("y is constant; fit_percent is undefined (use rmse)")
    return float(100.0 * (1.0 - np.linalg.norm(y - y_hat) / spread))


def _rows(model: Model) -> int:
    return max(model.na, model.nk + model.nb - 1)


def simulation(model: Model, experiment: Experiment) -> np.ndarray:
    """The model's output for the experiment's input: from rest, or from the least-squares
    initial state of a record marked ``at_rest=False`` (same shape as ``experiment.y``)."""
    y_hat = model.simulate(experiment.u)
    if experiment.at_rest or model.na == 0:
        return y_hat
    k0 = _rows(model)
    y2 = np.atleast_2d(experiment.y)
    e = (y2 - np.atleast_2d(y_hat)).T                     # (n, records)
    n, r = e.shape
    basis = transient_basis(np.broadcast_to(model.a, (r, model.na + 1)), np.arange(r), n, k0)
    t = fit_transient(basis, e, k0, model.na)
    return y_hat + (t.T if experiment.is_batch else t[:, 0])


def residuals(model: Model, experiment: Experiment, kind: str = "simulation") -> np.ndarray:
    """Residuals ``y − ŷ`` on the rows a fit uses (``k ≥ max(na, nk + nb − 1)``).

    Parameters
    ----------
    model : Model
    experiment : Experiment
        1-D or 2-D (then one row of residuals per experiment).
    kind : {"simulation", "prediction"}
        ``"simulation"``: :func:`simulation` (from rest, or from the estimated initial state
        of a record not at rest).
    """
    if kind == "simulation":
        y_hat = simulation(model, experiment)
    elif kind == "prediction":
        y_hat = model.predict(experiment.u, experiment.y)
    else:
        raise ValueError(f"kind must be 'simulation' or 'prediction', got {kind!r}")
    k0 = _rows(model)
    return (experiment.y - y_hat)[..., k0:]


def _rmse_over(model: Model, experiments, kind: str) -> float:
    items = as_experiments(experiments)
    total, count = 0.0, 0
    for e in items:
        r = residuals(model, e, kind)
        total += float(np.sum(r * r))
        count += r.size
    return math.sqrt(total / count)


def rmse_prediction(model: Model, experiments: Experiment | Sequence[Experiment]) -> float:
    """RMSE of the one-step-ahead prediction over every experiment (fitted rows)."""
    return _rmse_over(model, experiments, "prediction")


def rmse_simulation(model: Model, experiments: Experiment | Sequence[Experiment]) -> float:
    """RMSE of the simulation from the input alone (fitted rows; see :func:`simulation`)."""
    return _rmse_over(model, experiments, "simulation")


def simulation_fit_percent(model: Model,
                           experiments: Experiment | Sequence[Experiment]) -> float:
    """NRMSE fit (:func:`fit_percent`) of the simulation over every experiment.

    Scored on the rows :func:`rmse_simulation` scores (``k ≥ max(na, nk + nb − 1)``) and
    with the same simulation: from rest, or from the estimated initial state of a record
    marked ``at_rest=False``. The first samples of such a record are that state's own
    past, which the model cannot simulate; counting them would score an extrapolation.

    Raises
    ------
    ValueError
        The output is constant on those rows.
    """
    k0 = _rows(model)
    items = as_experiments(experiments)
    r = np.concatenate([np.ravel(residuals(model, e, "simulation")) for e in items])
    y = np.concatenate([np.ravel(np.asarray(e.y, dtype=float)[..., k0:]) for e in items])
    return fit_percent(y, y - r)


@dataclass(frozen=True)
class CorrelationTest:
    """A residual correlation test.

    Attributes
    ----------
    lags : ndarray of int
    correlation : ndarray
        Normalised correlation at each lag.
    bound : float
        Half-width of the confidence band, ``z / √N``.
    statistic : float
        ``N Σ r(τ)²`` over the lags (χ² with ``len(lags)`` degrees of freedom for white
        residuals).
    p_value : float
    passed : bool
        Every lag inside the band.
    """

    lags: np.ndarray
    correlation: np.ndarray
    bound: float
    statistic: float
    p_value: float
    passed: bool = field(default=False)

    def to_dict(self) -> dict:
        """Plain-JSON form."""
        return {"lags": self.lags.tolist(), "correlation": self.correlation.tolist(),
                "bound": self.bound, "statistic": self.statistic, "p_value": self.p_value,
                "passed": self.passed}


def _z() -> float:
    return float(norm.ppf(0.5 + CONFIDENCE / 2))


def _residual_series(residual: np.ndarray | Iterable[np.ndarray]) -> list[np.ndarray]:
    if isinstance(residual, np.ndarray):
        r = residual.astype(float)
        return [r] if r.ndim == 1 else list(r)
    return [np.asarray(x, dtype=float) for x in residual]


def whiteness_test(residual: np.ndarray | Iterable[np.ndarray], lags: int = 20) -> CorrelationTest:
    """Autocorrelation test of residuals: are they white?

    Parameters
    ----------
    residual : ndarray (1-D or experiments × samples) or list of 1-D arrays
        Lagged products never span two experiments.
    lags : int
        Test lags 1 … ``lags``.
    """
    series = _residual_series(residual)
    if lags < 1:
        raise ValueError(f"lags must be ≥ 1, got {lags}")
    n = sum(len(s) for s in series)
    if any(len(s) <= lags for s in series):
        raise ValueError(f"every residual record needs more than lags={lags} samples")
    r0 = sum(float(s @ s) for s in series) / n
    if r0 == 0:
        raise ValueError("residuals are all zero; the test is undefined")
    rho = np.array([sum(float(s[tau:] @ s[:-tau]) for s in series) / n / r0
                    for tau in range(1, lags + 1)])
    bound = _z() / math.sqrt(n)
    stat = float(n * np.sum(rho**2))
    return CorrelationTest(np.arange(1, lags + 1), rho, bound, stat,
                           float(chi2.sf(stat, lags)), bool(np.all(np.abs(rho) <= bound)))


def cross_correlation_test(residual: np.ndarray | Iterable[np.ndarray],
                           u: np.ndarray | Iterable[np.ndarray], lags: int = 20,
                           min_lag: int = 0) -> CorrelationTest:
    """Cross-correlation of residuals ``e_k`` with past inputs ``u_{k−τ}``, τ = min_lag … lags.

    Correlation left there means dynamics from ``u`` the model has not captured. ``u``
    must be aligned with ``residual`` sample by sample (same shapes).
    """
    es = _residual_series(residual)
    us = _residual_series(u)
    if len(es) != len(us) or any(len(a) != len(b) for a, b in zip(es, us, strict=True)):
        raise ValueError("residual and u must have the same records and lengths")
    if lags < min_lag:
        raise ValueError(f"lags must be ≥ min_lag={min_lag}, got {lags}")
    n = sum(len(s) for s in es)
    if any(len(s) <= lags for s in es):
        raise ValueError(f"every record needs more than lags={lags} samples")
    ree = sum(float(s @ s) for s in es) / n
    ruu = sum(float(s @ s) for s in us) / n
    if ree == 0 or ruu == 0:
        raise ValueError("residuals or input are all zero; the test is undefined")
    taus = np.arange(min_lag, lags + 1)
    rho = np.array([sum(float(e[t:] @ v[: len(v) - t]) for e, v in zip(es, us, strict=True))
                    / n / math.sqrt(ree * ruu) for t in taus])
    bound = _z() / math.sqrt(n)
    stat = float(n * np.sum(rho**2))
    return CorrelationTest(taus, rho, bound, stat, float(chi2.sf(stat, len(taus))),
                           bool(np.all(np.abs(rho) <= bound)))


def _whitening(us: list[np.ndarray], order: int) -> np.ndarray | None:
    """``[1, −c1 … −c_n]``: the least-squares AR(n) whitening filter of the (mean-free) inputs."""
    rows, target = [], []
    for x in us:
        if len(x) <= order:
            continue
        rows.append(np.column_stack([x[order - i - 1: len(x) - i - 1] for i in range(order)]))
        target.append(x[order:])
    if not rows:
        return None
    a = np.vstack(rows)
    b = np.concatenate(target)
    if not np.any(a):
        return None
    coef, _, rank, _ = np.linalg.lstsq(a, b, rcond=None)
    if rank < order:
        return None
    return np.r_[1.0, -coef]


def feedback_test(residual: np.ndarray | Iterable[np.ndarray],
                  u: np.ndarray | Iterable[np.ndarray], lags: int = 20,
                  whitening_order: int = 10) -> CorrelationTest | None:
    """Is ``u`` correlated with *earlier* residuals? (feedback: closed-loop data).

    In open loop the input does not depend on the output noise, so residuals ``e_k`` are
    uncorrelated with later inputs ``u_{k+τ}``, ``τ ≥ 1`` — whatever the model's own error,
    which only reaches ``e_k`` from earlier inputs. A controller that feeds the measured
    output back makes ``u_{k+τ}`` depend on ``e_k``. Both signals are first filtered by the
    least-squares AR(``whitening_order``) whitening filter of ``u`` (after removing each
    record's mean), so that a slowly varying input does not spread the model's error over
    later lags; the test is then Ljung's cross-correlation test on those lags.

    Parameters
    ----------
    residual, u : ndarray or list of ndarray
        Aligned sample by sample, one record per row or list item.
    lags : int
        Test ``τ = 1 … lags`` (fewer when the records are short).
    whitening_order : int

    Returns
    -------
    CorrelationTest or None
        ``lags`` are the ``τ``; ``passed`` is ``p_value ≥`` :data:`FEEDBACK_P_VALUE`.
        None when the input does not vary enough on these samples to tell (a step whose
        rows are all at the final value).
    """
    es = _residual_series(residual)
    us = _residual_series(u)
    if len(es) != len(us) or any(len(a) != len(b) for a, b in zip(es, us, strict=True)):
        raise ValueError("residual and u must have the same records and lengths")
    shortest = min(len(x) for x in es)
    order = max(1, min(whitening_order, shortest // 4))
    lags = max(1, min(lags, (shortest - order) // 2))
    if shortest <= order + lags:
        return None
    us = [x - x.mean() for x in us]
    es = [x - x.mean() for x in es]
    f = _whitening(us, order)
    if f is None:
        return None
    uw = [np.convolve(x, f)[order: len(x)] for x in us]
    ew = [np.convolve(x, f)[order: len(x)] for x in es]
    n = sum(len(x) for x in ew)
    ree = sum(float(x @ x) for x in ew) / n
    ruu = sum(float(x @ x) for x in uw) / n
    scale = sum(float(x @ x) for x in us) / sum(len(x) for x in us)
    if ree == 0 or ruu <= 1e-12 * scale:
        return None
    taus = np.arange(1, lags + 1)
    rho = np.array([sum(float(e[: len(e) - t] @ v[t:]) for e, v in zip(ew, uw, strict=True))
                    / n / math.sqrt(ree * ruu) for t in taus])
    stat = float(n * np.sum(rho**2))
    p = float(chi2.sf(stat, len(taus)))
    return CorrelationTest(taus, rho, _z() / math.sqrt(n), stat, p, p >= FEEDBACK_P_VALUE)


def integrator_test(model: Model) -> tuple[float, float]:
    """``A(1) = 1 + Σ a_i`` and its standard error: zero for a pole at ``z = 1``.

    A model whose ``A(1)`` lies within three standard errors of zero cannot be told from
    one with an integrator: the output is likely a position or angle (the integral of the
    speed), and the data should be differentiated (``motorid fit --derivative``). NaN
    standard error when the model has no covariance.
    """
    a1 = 1.0 + float(np.sum(model.theta[: model.na]))
    if model.covariance is None or model.na == 0:
        return a1, float("nan")
    g = np.r_[np.ones(model.na), np.zeros(model.nb)]
    return a1, float(np.sqrt(max(g @ model.covariance @ g, 0.0)))


def _loss(model: Model) -> tuple[float, int, int]:
    if not (model.n_samples > model.n_params and np.isfinite(model.loss)):
        raise ValueError("the model carries no fit loss (n_samples, loss); criteria need a "
                         "model returned by fit()")
    return model.loss, model.n_samples, model.n_params


def aic(model: Model) -> float:
    """Akaike's criterion ``N ln V + 2p`` (lower is better)."""
    v, n, p = _loss(model)
    return float(n * math.log(max(v, 1e-300)) + 2 * p)


def bic(model: Model) -> float:
    """Bayesian (Schwarz) criterion ``N ln V + p ln N``."""
    v, n, p = _loss(model)
    return float(n * math.log(max(v, 1e-300)) + p * math.log(n))


def fpe(model: Model) -> float:
    """Akaike's final prediction error ``V (1 + p/N) / (1 − p/N)``."""
    v, n, p = _loss(model)
    return float(v * (1 + p / n) / (1 - p / n))


_CRITERIA = {"aic": aic, "bic": bic, "fpe": fpe}


@dataclass(frozen=True)
class OrderSelection:
    """Result of :func:`select_order`: every candidate, best first.

    Attributes
    ----------
    criterion : str
    table : list of dict
        ``{"na", "nb", "nk", "value", "loss", "n_rows"}`` per candidate, sorted by ``value``.
    best : Model
    failures : dict
        ``(na, nb, nk)`` → reason, for candidates that could not be fitted.
    """

    criterion: str
    table: list[dict]
    best: Model
    failures: dict

    @property
    def orders(self) -> tuple[int, int, int]:
        """``(na, nb, nk)`` of the best model."""
        return self.best.na, self.best.nb, self.best.nk


def select_order(experiments: Experiment | Sequence[Experiment],
                 na: Iterable[int] = range(1, 4), nb: Iterable[int] = range(1, 4),
                 nk: Iterable[int] = (1,), method: str = DEFAULT_METHOD,
                 criterion: str = "bic") -> OrderSelection:
    """Fit every ``(na, nb, nk)`` of a grid and rank them by an information criterion.

    Every candidate is fitted on the same rows, so that ``N`` is the same for all: the
    ranking then compares losses only, and does not change when ``y`` is multiplied by a
    constant (``N ln(c² V)`` adds the same ``N ln c²`` to every candidate). Those rows are
    every sample of a record that starts at rest (its ``K = max(na, nk + nb − 1)`` lags
    before the first sample, over the grid, are the rest's zeros, as the estimators
    assume), and the samples from ``K`` on of a record that does not. ``best`` is then
    fitted again on the estimator's own rows, as :func:`~motorid.ident.fit` gives it.

    Parameters
    ----------
    experiments : Experiment or list of Experiment
    na, nb, nk : iterables of int
        The grid.
    method : str
        Estimator for every candidate (see :func:`motorid.ident.fit`); the default is
        :func:`~motorid.ident.fit`'s, output error, which is consistent under output noise
        (least squares is not, and then favours extra lags).
    criterion : {"aic", "bic", "fpe"}

    Returns
    -------
    OrderSelection
        ``table`` rows carry ``n_rows``, the same for every candidate.
    """
    from motorid.ident.estimate import fit

    if criterion not in _CRITERIA:
        raise ValueError(f"criterion must be one of {sorted(_CRITERIA)}, got {criterion!r}")
    score = _CRITERIA[criterion]
    grid = [(int(a), int(b), int(k)) for a in na for b in nb for k in nk]
    if not grid:
        raise ValueError("the order grid is empty; give at least one na, nb and nk")
    first = max(max(a, k + b - 1) for a, b, k in grid)
    data = [_rest_padded(e, first) for e in as_experiments(experiments)]
    rows, failures = [], {}
    for a, b, k in grid:
        try:
            m = fit(data, method=method, na=a, nb=b, nk=k, first_row=first)
        except (ValueError, RuntimeError) as exc:
            failures[(a, b, k)] = str(exc)
            continue
        rows.append({"na": a, "nb": b, "nk": k, "value": score(m), "loss": m.loss,
                     "n_rows": m.n_samples})
    if not rows:
        raise ValueError(f"no candidate order could be fitted: {failures}")
    rows.sort(key=lambda r: r["value"])
    best = fit(experiments, method=method, na=rows[0]["na"], nb=rows[0]["nb"],
               nk=rows[0]["nk"])
    return OrderSelection(criterion, rows, best, failures)


def _rest_padded(e: Experiment, lags: int) -> Experiment:
    """``e`` with ``lags`` zero samples before it when it starts at rest (the rest it assumes)."""
    if not e.at_rest:
        return e
    pad = np.zeros(e.u.shape[:-1] + (lags,))
    return Experiment(np.concatenate([pad, e.u], axis=-1), np.concatenate([pad, e.y], axis=-1),
                      e.dt)
