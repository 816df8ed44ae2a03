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
from motorid.ident.experiment import (
    Blocks,
    Experiment,
    Orders,
    check_orders,
    each_blocks,
    pooled_blocks,
)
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

SCALE_RATIO = 1e3
"""Beyond this ratio between the RMS of ``y`` and of ``u`` the iterative estimators scale
both to unit RMS before they form their equations (within it, the equilibration of the
small systems they solve takes care of the units, and the data are not copied again)."""

MAX_ITERATIONS = {"iv": 30, "sriv": 30, "oe": 100}
"""Default iteration limits (the estimators stop earlier on their own rule): IV and SRIV
iterate to a fixed point, which they reach in a few iterations or not at all; the damped
Gauss–Newton search of OE may need many steps along the curved valleys of slow poles."""


def _options(method: str, max_iterations: int | None,
             tolerance: float | None) -> IterativeOptions:
    if max_iterations is None:
        max_iterations = MAX_ITERATIONS.get(method, 30)
    if isinstance(max_iterations, bool) or int(max_iterations) != max_iterations or \
            max_iterations < 0:
        raise ValueError(f"max_iterations must be an integer ≥ 0, got {max_iterations!r}")
    if tolerance is not None and not (np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a number > 0 (or None), got {tolerance!r}")
    return IterativeOptions(int(max_iterations), tolerance)


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(map(repr, METHODS))}, got {method!r}")


def _fall_back(primary: LinearFit, other: LinearFit) -> LinearFit:
    """``primary`` with its failed groups taken from ``other`` where that one succeeded.

    Used for the start of output error: where SRIV fails (its prefiltered instruments can be
    singular when the orders exceed what the data support), plain IV often still gives a
    stable start from which the OE minimisation converges; where both fail, the least-
    squares start itself (stabilised by the OE search) is used.
    """
    take = ~primary.ok & other.ok
    if not take.any():
        return primary
    theta = primary.theta.copy()
    theta[take] = other.theta[take]
    reason = primary.reason.copy()
    reason[take] = ""
    return LinearFit(theta, primary.ok | take, primary.rss, primary.n_rows, primary.covariance,
                     reason, reference=primary.reference)


def _rest_padded(blocks_y: list[np.ndarray], blocks_u: list[np.ndarray],
                 blocks_free: list[np.ndarray | None] | None,
                 orders: Orders) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The blocks with ``first_row`` zeros before every record that starts at rest.

    Least squares on these rows uses what the simulating estimators assume anyway: ``u``
    and ``y`` zero before the record. A unit step at sample 0 then determines ``b1`` apart
    from ``b2`` (the first rows see the step arrive), so it can start IV, SRIV and OE where
    the plain least-squares rows, on which the input is constant, cannot. Records in
    motion (free) have no such rows: they are left out (zeroed, which adds nothing to the
    normal equations).
    """
    k0 = orders.first_row
    out_y, out_u = [], []
    for i, (y, u) in enumerate(zip(blocks_y, blocks_u, strict=True)):
        free = None if blocks_free is None else blocks_free[i]
        pad = np.zeros(y.shape[:-1] + (k0,))
        py = np.concatenate([pad, y], axis=-1)
        pu = np.concatenate([pad, u], axis=-1)
        if free is not None:
            py[free] = 0.0
            pu[free] = 0.0
        out_y.append(py)
        out_u.append(pu)
    return out_y, out_u


def _start(blocks_y, blocks_u, blocks_free, orders: Orders, pooled: Blocks | None) -> LinearFit:
    """Least squares to start IV/SRIV/OE; rest-padded rows where the plain ones are collinear."""
    if pooled is not None:
        try:
            return least_squares_pooled(pooled, orders, refine=False)
        except PoorExcitation as err:
            py, pu = _rest_padded(blocks_y, blocks_u, blocks_free, orders)
            try:
                fit0 = least_squares_pooled(Blocks(pu, py, pooled.dt, pooled.index), orders,
                                            refine=False)
            except PoorExcitation:
                raise err from None
            fit0.reference[:] = np.nan      # not the one-step error of the data's rows
            return fit0
    fit0 = least_squares_batch(blocks_y, blocks_u, orders)
    bad = np.flatnonzero(~fit0.ok)
    if bad.size:
        py, pu = _rest_padded([y[bad] for y in blocks_y], [u[bad] for u in blocks_u],
                              None if blocks_free is None else
                              [None if f is None else f[bad] for f in blocks_free], orders)
        again = least_squares_batch(py, pu, orders)
        take = bad[again.ok]
        fit0.theta[take] = again.theta[again.ok]
        fit0.ok[take] = True
        fit0.reason[take] = ""
    return fit0


def _run(method: str, orders: Orders, blocks_y, blocks_u, blocks_free, options: IterativeOptions,
         solver: str, pooled: Blocks | None = None) -> LinearFit:
    if method == "arx":
        if pooled is not None:
            return least_squares_pooled(pooled, orders, refine=True)
        return least_squares_batch(blocks_y, blocks_u, orders)
    fit0 = _start(blocks_y, blocks_u, blocks_free, orders, pooled)
    # the iterative estimators work on sample-major blocks (samples, groups, experiments);
    # where y and u are of very different sizes, both are scaled to unit RMS first, so that
    # their instrument matrices and normal equations do not depend on the units
    sy, su = _signal_scales(blocks_y, blocks_u)
    ratio = sy / su
    if np.all((ratio >= 1.0 / SCALE_RATIO) & (ratio <= SCALE_RATIO)):
        blocks_y = [np.ascontiguousarray(np.moveaxis(y, -1, 0)) for y in blocks_y]
        blocks_u = [np.ascontiguousarray(np.moveaxis(u, -1, 0)) for u in blocks_u]
        return _iterative(method, orders, fit0, blocks_y, blocks_u, blocks_free, options,
                          solver)
    blocks_y = [_sample_major(y, 1.0 / sy) for y in blocks_y]
    blocks_u = [_sample_major(u, 1.0 / su) for u in blocks_u]
    fit0 = _rescaled(fit0, orders, su / sy, 1.0 / sy)
    result = _iterative(method, orders, fit0, blocks_y, blocks_u, blocks_free, options, solver)
    return _rescaled(result, orders, sy / su, sy)


def _sample_major(x: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """``x`` (groups, experiments, samples) as contiguous (samples, groups, experiments),
    each group multiplied by its ``factor``, in one pass."""
    g, e, n = x.shape
    out = np.empty((n, g, e))
    np.multiply(np.moveaxis(x, -1, 0), factor[:, None], out=out)
    return out


def _signal_scales(blocks_y: list[np.ndarray], blocks_u: list[np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """RMS of ``y`` and of ``u`` over every record of each group (1 where a signal is 0)."""
    g = blocks_y[0].shape[0]
    syy, suu, count = np.zeros(g), np.zeros(g), 0
    for y, u in zip(blocks_y, blocks_u, strict=True):
        syy += np.einsum("gek,gek->g", y, y)
        suu += np.einsum("gek,gek->g", u, u)
        count += y.shape[1] * y.shape[2]
    sy = np.sqrt(syy / count)
    su = np.sqrt(suu / count)
    sy[~(sy > 0) | ~np.isfinite(sy)] = 1.0
    su[~(su > 0) | ~np.isfinite(su)] = 1.0
    return sy, su


def _rescaled(fit: LinearFit, orders: Orders, b_factor: np.ndarray,
              y_factor: np.ndarray) -> LinearFit:
    """``fit`` for signals rescaled so that ``b`` becomes ``b · b_factor`` and ``y`` becomes
    ``y · y_factor`` (``a`` is unchanged); per group."""
    d = np.concatenate([np.ones((len(b_factor), orders.na)),
                        np.repeat(b_factor[:, None], orders.nb, axis=1)], axis=1)
    cov = fit.covariance
    if callable(cov):                   # computed only if asked for (a start never is)
        def scaled_cov(cov=cov) -> np.ndarray:
            return cov() * d[:, :, None] * d[:, None, :]
    else:
        scaled_cov = cov * d[:, :, None] * d[:, None, :]
    return LinearFit(fit.theta * d, fit.ok, fit.rss * y_factor**2, fit.n_rows, scaled_cov,
                     fit.reason, fit.converged, fit.iterations, fit.nuisance,
                     fit.reference * y_factor**2)


def _iterative(method: str, orders: Orders, fit0: LinearFit, blocks_y, blocks_u, blocks_free,
               options: IterativeOptions, solver: str) -> LinearFit:
    """IV, SRIV or OE from the least-squares start ``fit0`` on sample-major blocks."""
    if method == "oe":
        start_options = IterativeOptions(min(options.max_iterations, SRIV_START_ITERATIONS),
                                         None if options.tolerance is None else
                                         max(options.tolerance, 1e-6))
        fit1 = sriv(fit0, orders, blocks_y, blocks_u, start_options, statistics=False,
                    blocks_free=blocks_free)
        if not fit1.ok.all():
            fit1 = _fall_back(fit1, instrumental_variables(fit0, orders, blocks_y, blocks_u,
                                                           start_options, blocks_free))
        if not fit1.ok.all():
            fit1 = _fall_back(fit1, fit0)
        return output_error(fit1, orders, blocks_y, blocks_u, options, solver, blocks_free)
    if method == "iv":
        return instrumental_variables(fit0, orders, blocks_y, blocks_u, options, blocks_free)
    return sriv(fit0, orders, blocks_y, blocks_u, options, blocks_free=blocks_free)


def _cost_ratio(result: LinearFit) -> np.ndarray:
    """Loss of each group over its noise reference (the least-squares one-step variance)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return result.loss / result.reference


def fit_groups(blocks_y: list[np.ndarray], blocks_u: list[np.ndarray], method: str,
               na: int = 2, nb: int = 2, nk: int = 1, *,
               max_iterations: int | None = None, tolerance: float | None = None,
               solver: str = "lm",
               blocks_free: list[np.ndarray | None] | None = None) -> LinearFit:
    """Fit many independent groups, each pooled over its experiments (the engine).

    Parameters
    ----------
    blocks_y, blocks_u : list of ndarray, shape (groups, experiments_b, samples_b)
        Every block has the same number of groups; group ``g`` pools the experiments of
        ``blocks[b][g]`` for every block ``b``.
    method, na, nb, nk, max_iterations, tolerance, solver
        As in :func:`fit`.
    blocks_free : list, optional
        Per block, ``(groups, experiments_b)`` bool marking records that do not start at
        rest (their initial state is estimated), or None.

    Returns
    -------
    LinearFit
        One row per group (``ok``, ``reason`` mark failures).
    """
    _check_method(method)
    orders = check_orders(na, nb, nk)
    options = _options(method, max_iterations, tolerance)
    return _run(method, orders, blocks_y, blocks_u, blocks_free, options, solver)


def fit(experiments: Experiment | Sequence[Experiment], method: str = DEFAULT_METHOD,
        na: int = 2, nb: int = 2, nk: int = 1, *, max_iterations: int | None = None,
        tolerance: float | None = None, solver: str = "lm",
        first_row: int | None = None) -> Model:
    """Fit one model to the rows of every experiment pooled together.

    Parameters
    ----------
    experiments : Experiment or list of Experiment
        A 2-D :class:`Experiment` counts as its rows. Regressor rows start where every lag
        exists in each experiment and never span two experiments. An experiment with
        ``at_rest=False`` has its initial state estimated by IV, SRIV and OE.
    method : {"arx", "iv", "sriv", "oe"}
        See the module table; default :data:`DEFAULT_METHOD`.
    na, nb, nk : int
        Orders (``na ≥ 0``, ``nb ≥ 1``) and input delay in samples (``nk ≥ 0``).
    max_iterations : int, optional
        Iteration limit of IV, SRIV and OE (default :data:`MAX_ITERATIONS` of the method);
        a fit that reaches it has ``converged`` false.
    tolerance : float, optional
        ``None`` (default): the statistical stopping rule (the last step moves θ by less
        than 1 % of its standard error). A number: iterate until the step is below
        ``tolerance · (1 + max |θ|)`` instead, e.g. ``1e-12`` to reach the optimum to
        rounding.
    solver : {"lm", "least_squares"}
        Output-error solver: the vectorised Levenberg–Marquardt, or
        :func:`scipy.optimize.least_squares`.
    first_row : int, optional
        Fit the rows from this sample index on (the default, and the least allowed, is
        where every lag exists, ``max(na, nk + nb − 1)``); order selection uses it to fit
        every candidate on the same rows.

    Returns
    -------
    Model
        With ``converged``, ``iterations`` and ``cost_ratio``.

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
    orders = check_orders(na, nb, nk, first_row)
    blocks = pooled_blocks(experiments, orders)
    options = _options(method, max_iterations, tolerance)
    result = _run(method, orders, blocks.y, blocks.u, blocks.free, options, solver,
                  pooled=blocks)
    if not result.ok[0]:
        raise PoorExcitation(str(result.reason[0]))
    theta = result.theta[0]
    if method != "arx" and not is_stable(denominators(theta[None], orders.na))[0]:
        raise DegenerateFit(f"{method} ended with an unstable model (poles "
                            f"{np.roots(np.r_[1.0, theta[:orders.na]])}); the data may not fit "
                            "an output-error model of these orders")
    free = 0 if blocks.free is None or method == "arx" else int(
        sum(np.count_nonzero(f) for f in blocks.free if f is not None))
    ratio = 1.0 if method == "arx" else float(_cost_ratio(result)[0])
    return Model(theta, orders.na, orders.nb, orders.nk, blocks.dt, method,
                 result.covariance[0], float(result.noise_variance[0]),
                 int(result.n_rows[0]), float(result.loss[0]), bool(result.converged[0]),
                 int(result.iterations[0]), ratio, free)


def fit_each(experiments: Experiment | Sequence[Experiment], method: str = "arx",
             na: int = 2, nb: int = 2, nk: int = 1, *, max_iterations: int | None = None,
             tolerance: float | None = None, solver: str = "lm") -> ModelBatch:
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
    options = _options(method, max_iterations, tolerance)
    total = sum(len(i) for i in blocks.index)
    p = orders.n_params
    results = []
    frees = blocks.free if blocks.free is not None else [None] * len(blocks.y)
    for y, u, f in zip(blocks.y, blocks.u, frees, strict=True):
        res = _run(method, orders, [y], [u], None if f is None else [f], options, solver)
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
        converged, iterations, ratio = res.converged & ok, res.iterations, _cost_ratio(res)
    else:
        theta = np.full((total, p), np.nan)
        nv = np.full(total, np.nan)
        loss = np.full(total, np.nan)
        n_rows = np.zeros(total, dtype=int)
        ok = np.zeros(total, dtype=bool)
        converged = np.zeros(total, dtype=bool)
        iterations = np.zeros(total, dtype=int)
        ratio = np.full(total, np.nan)
        failures = {}
        for res, index in zip(results, blocks.index, strict=True):
            theta[index] = res.theta
            nv[index] = res.noise_variance
            loss[index] = res.loss
            n_rows[index] = res.n_rows
            ok[index] = res.ok
            converged[index] = res.converged & res.ok
            iterations[index] = res.iterations
            ratio[index] = _cost_ratio(res)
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

    if method == "arx":
        ratio = np.where(ok, 1.0, np.nan)
    return ModelBatch(theta, orders.na, orders.nb, orders.nk, blocks.dt, method,
                      covariance, nv, n_rows, loss, ok, failures, converged, iterations, ratio)
