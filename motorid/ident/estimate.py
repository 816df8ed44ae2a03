"""``fit`` (one model pooled over experiments) and ``fit_each`` (one model per experiment).

=========  ==============================================================================
method     estimator
=========  ==============================================================================
"arx"      least squares on the ARX regressors (the paper; biased under output noise)
"iv"       instrumental variables, instruments from the simulation of the last estimate
"sriv"     simplified refined IV (prefiltered by 1/Â), iterated from ARX
"oe"       output error by prediction-error minimisation, started from SRIV (default)
=========  ==============================================================================
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from motorid.ident.arx import LinearFit, least_squares_batch, least_squares_pooled
from motorid.ident.errors import DegenerateFit, PoorExcitation
from motorid.ident.experiment import Experiment, check_orders, each_blocks, pooled_blocks
from motorid.ident.filtering import denominators, is_stable
from motorid.ident.iv import IterativeOptions, instrumental_variables, sriv
from motorid.ident.model import Model, ModelBatch
from motorid.ident.oe import output_error

__all__ = ["METHODS", "DEFAULT_METHOD", "fit", "fit_each", "fit_groups"]

SRIV_START_ITERATIONS = 2
"""SRIV iterations that start the output-error search (it converges from there)."""

METHODS = ("arx", "iv", "sriv", "oe")
"""Estimators accepted by :func:`fit` and :func:`fit_each`."""

DEFAULT_METHOD = "oe"
"""The estimator that reaches the Cramér–Rao bound under white output noise."""


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(map(repr, METHODS))}, got {method!r}")


def _fall_back(primary: LinearFit, other: LinearFit) -> LinearFit:
    """``primary`` with its failed groups taken from ``other`` where that one succeeded.

    Used for the start of output error: where SRIV fails (its prefiltered instruments can be
    singular when the orders exceed what the data support), plain IV often still gives a
    stable start from which the OE minimisation converges.
    """
    take = ~primary.ok & other.ok
    if not take.any():
        return primary
    theta = primary.theta.copy()
    theta[take] = other.theta[take]
    reason = primary.reason.copy()
    reason[take] = ""
    return LinearFit(theta, primary.ok | take, primary.rss, primary.n_rows, primary.covariance,
                     reason)


def _run(method, start_fn, orders, blocks_y, blocks_u, options, solver) -> LinearFit:
    fit0 = start_fn()
    if method == "arx":
        return fit0
    # the iterative estimators work on sample-major blocks (samples, groups, experiments)
    blocks_y = [np.ascontiguousarray(np.moveaxis(y, -1, 0)) for y in blocks_y]
    blocks_u = [np.ascontiguousarray(np.moveaxis(u, -1, 0)) for u in blocks_u]
    if method == "oe":
        start_options = IterativeOptions(min(options.max_iterations, SRIV_START_ITERATIONS),
                                         max(options.tolerance, 1e-6))
        fit1 = sriv(fit0, orders, blocks_y, blocks_u, start_options, statistics=False)
        if not fit1.ok.all():
            fit1 = _fall_back(fit1, instrumental_variables(fit0, orders, blocks_y, blocks_u,
                                                           start_options))
        return output_error(fit1, orders, blocks_y, blocks_u, options, solver)
    if method == "iv":
        return instrumental_variables(fit0, orders, blocks_y, blocks_u, options)
    return sriv(fit0, orders, blocks_y, blocks_u, options)


def fit_groups(blocks_y: list[np.ndarray], blocks_u: list[np.ndarray], method: str,
               na: int = 2, nb: int = 2, nk: int = 1, *, max_iterations: int = 30,
               tolerance: float = 1e-9, solver: str = "lm") -> LinearFit:
    """Fit many independent groups, each pooled over its experiments (the engine).

    Parameters
    ----------
    blocks_y, blocks_u : list of ndarray, shape (groups, experiments_b, samples_b)
        Every block has the same number of groups; group ``g`` pools the experiments of
        ``blocks[b][g]`` for every block ``b``.
    method, na, nb, nk, max_iterations, tolerance, solver
        As in :func:`fit`.

    Returns
    -------
    LinearFit
        One row per group (``ok``, ``reason`` mark failures).
    """
    _check_method(method)
    orders = check_orders(na, nb, nk)
    options = IterativeOptions(max_iterations, tolerance)
    return _run(method, lambda: least_squares_batch(blocks_y, blocks_u, orders), orders,
                blocks_y, blocks_u, options, solver)


def fit(experiments: Experiment | Sequence[Experiment], method: str = DEFAULT_METHOD,
        na: int = 2, nb: int = 2, nk: int = 1, *, max_iterations: int = 30,
        tolerance: float = 1e-9, solver: str = "lm") -> Model:
    """Fit one model to the rows of every experiment pooled together.

    Parameters
    ----------
    experiments : Experiment or list of Experiment
        A 2-D :class:`Experiment` counts as its rows. Regressor rows start where every lag
        exists in each experiment and never span two experiments.
    method : {"arx", "iv", "sriv", "oe"}
        See the module table; default :data:`DEFAULT_METHOD`.
    na, nb, nk : int
        Orders (``na ≥ 0``, ``nb ≥ 1``) and input delay in samples (``nk ≥ 0``).
    max_iterations, tolerance : optional
        Stopping rule of the iterative methods.
    solver : {"lm", "least_squares"}
        Output-error solver: the vectorised Levenberg–Marquardt, or
        :func:`scipy.optimize.least_squares`.

    Returns
    -------
    Model

    Raises
    ------
    ValueError
        Bad orders, too few samples, mismatched ``dt``.
    PoorExcitation
        The data does not determine the parameters.

    Examples
    --------
    >>> import numpy as np
    >>> from motorid.ident import Experiment, fit
    >>> u = np.r_[0.0, np.ones(31)]
    >>> y = Model([-0.92439, 0.12873, 0.05414, 0.0276], 2, 2, 1, 0.1).simulate(u)
    >>> np.round(fit(Experiment(u, y, 0.1), method="arx").theta, 5)
    array([-0.92439,  0.12873,  0.05414,  0.0276 ])
    """
    _check_method(method)
    orders = check_orders(na, nb, nk)
    blocks = pooled_blocks(experiments, orders)
    options = IterativeOptions(max_iterations, tolerance)
    result = _run(method, lambda: least_squares_pooled(blocks, orders, refine=method == "arx"),
                  orders, blocks.y,
                  blocks.u, options, solver)
    if not result.ok[0]:
        raise PoorExcitation(str(result.reason[0]))
    theta = result.theta[0]
    if method != "arx" and not is_stable(denominators(theta[None], orders.na))[0]:
        raise DegenerateFit(f"{method} ended with an unstable model (poles "
                            f"{np.roots(np.r_[1.0, theta[:orders.na]])}); the data may not fit "
                            "an output-error model of these orders")
    return Model(theta, orders.na, orders.nb, orders.nk, blocks.dt, method,
                 result.covariance[0], float(result.noise_variance[0]),
                 int(result.n_rows[0]), float(result.loss[0]))


def fit_each(experiments: Experiment | Sequence[Experiment], method: str = "arx",
             na: int = 2, nb: int = 2, nk: int = 1, *, max_iterations: int = 30,
             tolerance: float = 1e-9, solver: str = "lm") -> ModelBatch:
    """Fit one model per experiment, all at once.

    Parameters
    ----------
    experiments : Experiment or list of Experiment
        A 2-D :class:`Experiment` (experiments × samples) or a list; records of equal length
        are solved together with no Python-level work per experiment.
    method, na, nb, nk, max_iterations, tolerance, solver
        As in :func:`fit`; the default method is ``"arx"`` (the paper's per-experiment LS).

    Returns
    -------
    ModelBatch
        ``.theta`` has shape (experiments, na + nb); an experiment whose data does not
        determine the parameters is listed in ``.failures`` (and warned about once) while
        the others are fitted.

    Notes
    -----
    A batch of at least :data:`motorid.ident.arx.PARALLEL_MIN` records of one length is
    shared by :data:`motorid.ident.threads.THREADS` threads (``os.cpu_count()`` by default;
    set it to 1 for a single thread).
    """
    _check_method(method)
    orders = check_orders(na, nb, nk)
    blocks = each_blocks(experiments, orders)
    options = IterativeOptions(max_iterations, tolerance)
    total = sum(len(i) for i in blocks.index)
    p = orders.n_params
    results = []
    for y, u in zip(blocks.y, blocks.u, strict=True):
        by, bu = [y], [u]
        res = _run(method, lambda by=by, bu=bu: least_squares_batch(by, bu, orders), orders,
                   by, bu, options, solver)
        if method != "arx":
            good = res.ok.copy()
            stable = is_stable(denominators(np.where(good[:, None], res.theta, 0.0), orders.na))
            for j in np.flatnonzero(good & ~stable):
                res.reason[j] = f"{method} ended with an unstable model"
            res.ok = good & stable
            res.theta[~res.ok] = np.nan
        results.append(res)
    if len(results) == 1:           # one length: the experiments are in order already
        res = results[0]
        theta, nv, loss, n_rows, ok = res.theta, res.noise_variance, res.loss, res.n_rows, res.ok
        failures = {int(j): str(res.reason[j]) for j in np.flatnonzero(~ok)}
        covariance = res.covariance
    else:
        theta = np.full((total, p), np.nan)
        nv = np.full(total, np.nan)
        loss = np.full(total, np.nan)
        n_rows = np.zeros(total, dtype=int)
        ok = np.zeros(total, dtype=bool)
        failures = {}
        for res, index in zip(results, blocks.index, strict=True):
            theta[index] = res.theta
            nv[index] = res.noise_variance
            loss[index] = res.loss
            n_rows[index] = res.n_rows
            ok[index] = res.ok
            failures.update({int(index[j]): str(res.reason[j]) for j in np.flatnonzero(~res.ok)})

        def covariance() -> np.ndarray:
            out = np.full((total, p, p), np.nan)
            for res, index in zip(results, blocks.index, strict=True):
                c = res.covariance
                out[index] = c() if callable(c) else c
            return out

    if failures:
        first = min(failures)
        warnings.warn(f"{len(failures)} of {total} experiments could not be fitted (first: "
                      f"experiment {first}: {failures[first]})", RuntimeWarning, stacklevel=2)

    return ModelBatch(theta, orders.na, orders.nb, orders.nk, blocks.dt, method,
                      covariance, nv, n_rows, loss, ok, failures)
