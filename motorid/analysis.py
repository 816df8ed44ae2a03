"""After the run: per-experiment and pooled fits, metrics, the Cramér–Rao bound, re-fits.

:func:`fit_records` is the one per-experiment fit path (least squares per experiment,
batched; pooled over the contiguous pieces when a gap split an experiment). The runner
calls it as experiments end, and :func:`analyse` calls it only for records that have no
fit yet, so nothing is fitted twice. :func:`analyse` then fits the pooled estimators of
the config (LS, IV, SRIV, OE) on every piece of every experiment, with metrics against the
data (and against the true model of a simulated rig) and the Cramér–Rao bound. A piece
after a gap, and an experiment whose first sample shows the motor turning, is fitted with
its initial state estimated (``initial_states`` counts them); :func:`warning_lines` gives
the one-line findings (unconverged fits, fits far from the noise floor, an integrator,
closed-loop data) and :func:`validate_result` scores the models on held-out data.

The same functions re-fit a saved session (:func:`refit_session`, what ``motorid fit
SESSION`` runs: re-fitting reproduces the session's ``models.json``) and fit someone
else's data from a CSV file (:func:`read_csv_records`, :func:`fit_csv`; several
experiments per file, ``detrend``). Nothing here prints or writes files;
:mod:`motorid.report` presents and writes the results.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from motorid import ident
from motorid.config import Config, FitConfig, config_from_dict
from motorid.ident import metrics
from motorid.ident.diagnostics import diagnose
from motorid.session import SessionData, load_session
from motorid.sink import ExperimentRecord
from motorid.transport.base import TrueModel

__all__ = [
    "StudyResult",
    "DataError",
    "analyse",
    "fit_records",
    "refit_session",
    "session_config",
    "session_records",
    "with_orders",
    "read_csv_columns",
    "read_csv_records",
    "detrend_records",
    "fit_csv",
    "fit_records_of",
    "param_names",
    "pieces_to_experiments",
    "min_fit_length",
    "warning_lines",
    "validation_rows",
    "validate_result",
    "VALIDATION_COLUMNS",
    "validation_notes",
    "PAPER_RESULTS",
    "LABELS",
    "RunningEstimates",
    "running_estimates",
    "Validation",
    "HeldOutExperiment",
    "holdout_validation",
    "frequency_response",
    "frequency_band",
    "poles_zeros",
    "StudyViews",
    "study_views",
    "physical_experiments",
    "physical_fit",
    "physical_truth",
    "physical_measurement",
]

PAPER_RESULTS: dict[str, dict[str, Any]] = {
    "noise_free": {"P": [0.9199, -0.1287, 0.05400, 0.0276], "rmse": 3.9426e-17,
                   "label": "paper eq. (14): noise-free, one experiment"},
    "single": {"P": [0.8569, -0.0771, 0.0347, 0.0504], "rmse": 3.35e-2,
               "label": "paper eq. (15): noisy, one experiment"},
    "mean": {"P": [0.8616, -0.0967, 0.0476, 0.0462], "rmse": 3.15e-2,
             "label": "paper eq. (16): mean of 200 experiments"},
}
"""The paper's printed estimates ``P = [−a1, −a2, b1, b2]`` and RMSE of prediction."""

LABELS = {
    "true": "true model",
    "continuous": "continuous model (eq. 2)",
    "noise_free": "noise-free data, one experiment (LS)",
    "first": "one noisy experiment (LS)",
    "mean": "mean of per-experiment LS (the paper)",
    "arx": "pooled least squares (ARX)",
    "iv": "instrumental variables (IV)",
    "sriv": "simplified refined IV (SRIV)",
    "oe": "output error (OE)",
    "rls": "recursive least squares (live)",
}

PREFERENCE = ("oe", "sriv", "iv", "arx", "mean")
"""Which estimate a summary quotes first, when present."""


class DataError(ValueError):
    """Data that cannot be fitted or read (a file, its columns, its times); one line."""


def param_names(na: int, nb: int) -> list[str]:
    """``["a1", …, "a_na", "b1", …, "b_nb"]``."""
    return [f"a{i}" for i in range(1, na + 1)] + [f"b{j}" for j in range(1, nb + 1)]


def min_fit_length(fit: FitConfig) -> int:
    """Samples a contiguous piece needs beyond which it is fitted (``> min_fit_length``)."""
    return max(fit.na, fit.nb + fit.nk - 1) + fit.na + fit.nb


def pieces_to_experiments(pieces: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                          dt: float, min_len: int,
                          first_at_rest: bool = True) -> list[ident.Experiment]:
    """``ident.Experiment`` per contiguous piece long enough to fit (``> min_len`` samples).

    Only a first piece that starts at the experiment's sample 0 (and ``first_at_rest``) is
    marked at rest; every piece after a gap starts with the motor moving, so IV, SRIV and
    OE estimate its initial state (``at_rest=False``).
    """
    out = []
    for i, (k, t, u, y) in enumerate(pieces):
        if len(u) > min_len:
            at_rest = i == 0 and first_at_rest and len(k) > 0 and int(k[0]) == 0
            out.append(ident.Experiment(u, y, dt, t=t, at_rest=at_rest))
    return out


def fit_records(records: Sequence[ExperimentRecord], fit: FitConfig, dt: float) -> None:
    """Fit each record's own least-squares model, in place (``record.model`` / ``.error``).

    Records with one contiguous piece are fitted together in one batched call; a record
    that a gap split is pooled over its pieces (samples are never spliced across a gap).
    Records that already hold a model or an error are left as they are.
    """
    todo = [r for r in records if r.model is None and r.error is None]
    if not todo:
        return
    min_len = min_fit_length(fit)
    pieces = [pieces_to_experiments(r.pieces_kt, dt, min_len) for r in todo]
    single = [i for i, ps in enumerate(pieces) if len(ps) == 1]
    if single:
        with warnings.catch_warnings():   # the records' own errors say which failed, and why
            warnings.simplefilter("ignore", RuntimeWarning)
            batch = ident.fit_each([pieces[i][0] for i in single], method="arx", na=fit.na,
                                   nb=fit.nb, nk=fit.nk)
        for j, i in enumerate(single):
            if batch.ok[j]:
                todo[i].model = batch[j]
            else:
                todo[i].error = batch.failures.get(j, "fit failed")
    for record, ps in zip(todo, pieces, strict=True):
        if not ps:
            record.error = "too few contiguous samples to fit"
        elif len(ps) > 1:
            try:
                record.model = ident.fit(ps, method="arx", na=fit.na, nb=fit.nb, nk=fit.nk)
            except (ValueError, RuntimeError, np.linalg.LinAlgError) as err:
                record.error = str(err)



@dataclass
class StudyResult:
    """Every fit of a study, ready for ``models.json``, the report and the viewer."""

    dt: float
    na: int
    nb: int
    nk: int
    methods: list[str]
    experiment_ids: list[int]
    thetas: np.ndarray
    ok: np.ndarray
    gaps: list[int]
    n_samples: list[int]
    models: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)
    failures: dict[str, str] = field(default_factory=dict)
    true: dict[str, Any] | None = None
    crb: dict[str, Any] | None = None
    paper: bool = False
    transport: str | None = None
    step_samples: int = 32
    continuous_step: tuple[np.ndarray, np.ndarray] | None = None
    """Step response of the continuous motor (eq. 1) when the motor is known: (t, ω)."""
    example: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    """``(t, u, y)`` of one recorded experiment, for the report's plot of one experiment."""
    not_at_rest: list[dict[str, Any]] = field(default_factory=list)
    """Experiments whose first sample shows the motor still turning (see :data:`REST_TOLERANCE`)."""
    speed_unit: str | None = "rad/s"
    """Unit of the measured speed y (``None``: a CSV file's own, not declared)."""
    initial_states: dict[str, int] = field(default_factory=dict)
    """Pieces fitted with their initial state estimated: ``after_gap`` (a piece after lost
    samples), ``not_at_rest`` (an experiment's first piece with the motor still turning,
    or data detrended or cut from a longer run), ``mid_start`` (an experiment whose data
    begin after its first sample: lost first samples, or the start of a time range),
    ``dropped`` (pieces too short to fit)."""
    findings: list[dict[str, Any]] = field(default_factory=list)
    """Warnings about the fits and the data (:func:`motorid.ident.diagnostics.diagnose`):
    ``{"kind", "method", "message", "details"}``; ``message`` is one line."""
    validation: dict[str, Any] | None = None
    """Scores of every model on held-out data (:func:`validate_result`)."""
    detrended: dict[str, Any] | None = None
    """The offsets removed by ``--detrend``: ``{"u_mean", "y_mean"}`` per experiment."""
    physical: Any = None
    """The physical model (:class:`motorid.ident.physical.PhysicalModel`), when one was fitted."""

    @property
    def param_names(self) -> list[str]:
        """Names of the parameters, ``a1 … b_nb``."""
        return param_names(self.na, self.nb)

    def label(self, name: str) -> str:
        """Human name of a model key."""
        return LABELS.get(name, name)

    def preferred(self) -> str | None:
        """The key of the estimate a summary quotes (OE, else SRIV, IV, LS, mean)."""
        for name in PREFERENCE:
            if name in self.models:
                return name
        return None

    def summary(self) -> dict[str, Any]:
        """Headline numbers for ``session.json``: gain and time constants of the preferred fit."""
        name = self.preferred()
        if name is None:
            return {"method": None, "experiments": len(self.experiment_ids)}
        m = self.models[name]
        tc = np.asarray(m.time_constants, dtype=float)
        return {"method": name, "experiments": len(self.experiment_ids),
                "static_gain": _num(m.static_gain),
                "time_constants": [_num(x) for x in np.sort(tc[np.isfinite(tc)])[::-1]],
                "theta": np.asarray(m.theta).tolist()}

    def step_responses(self, n: int | None = None) -> dict[str, np.ndarray]:
        """Unit-step responses (step at t = 0) of the true model and every estimate."""
        n = int(n or max(self.step_samples, 2))
        out: dict[str, np.ndarray] = {"t": np.arange(n) * self.dt}
        if self.true is not None:
            out["true"] = self.true["model"].step_response(n)
        for name, m in self.models.items():
            out[name] = m.step_response(n)
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON ``models.json`` content."""
        per = []
        for i, e in enumerate(self.experiment_ids):
            per.append({"experiment": e, "ok": bool(self.ok[i]),
                        "theta": self.thetas[i].tolist() if self.ok[i] else None,
                        "n_samples": self.n_samples[i], "gaps": self.gaps[i]})
        models = {}
        for name, m in self.models.items():
            d = m.to_dict()
            d["label"] = self.label(name)
            models[name] = d
        out: dict[str, Any] = {
            "format": 1,
            "orders": {"na": self.na, "nb": self.nb, "nk": self.nk},
            "dt": self.dt,
            "param_names": self.param_names,
            "methods": list(self.methods),
            "experiments": per,
            "models": models,
            "metrics": self.metrics,
            "failures": self.failures,
            "true": None,
            "crb": self.crb,
            "summary": self.summary(),
            "paper": PAPER_RESULTS if self.paper else None,
            "not_at_rest": self.not_at_rest,
            "initial_states": dict(self.initial_states),
            "findings": list(self.findings),
            "validation": self.validation,
            "detrended": self.detrended,
        }
        if self.true is not None:
            out["true"] = {k: v for k, v in self.true.items() if k != "model"}
        if self.physical is not None:
            out["physical"] = self.physical.to_dict()
        return out


def _num(x: float) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x


REST_TOLERANCE = 0.02
"""An experiment whose first speed sample exceeds this share of its peak speed, and five
times the measurement noise, did not start from rest; IV, SRIV and OE simulate every record
from rest, so such records bias them."""


def _record_noise_std(records: Sequence[ExperimentRecord]) -> float:
    """Measurement noise before the pooled fits: the median residual spread of the records'
    own least-squares fits (an upper bound of white output noise), 0 if none."""
    nv = [float(r.model.noise_variance) for r in records
          if r.model is not None and np.isfinite(r.model.noise_variance)]
    return math.sqrt(max(float(np.median(nv)), 0.0)) if nv else 0.0


def _start_speeds(records: Sequence[ExperimentRecord],
                  noise_std: float) -> list[dict[str, Any]]:
    out = []
    for rec in records:
        e, pieces = rec.experiment_id, rec.pieces_kt
        if not pieces or len(pieces[0][0]) == 0 or pieces[0][0][0] != 0:
            continue
        peak = max(float(np.max(np.abs(p[3]))) for p in pieces if len(p[3]))
        y0 = float(pieces[0][3][0])
        if peak > 0 and abs(y0) > max(REST_TOLERANCE * peak, 5.0 * noise_std):
            out.append({"experiment": int(e), "start_speed": y0, "share_of_peak": abs(y0) / peak})
    return out


def analyse(records: Sequence[ExperimentRecord], fit: FitConfig, dt: float,
            true_model: TrueModel | None = None, paper: bool = False,
            moving: Iterable[int] | None = None) -> StudyResult:
    """Fit a study from its recorded experiments.

    Parameters
    ----------
    records : sequence of ExperimentRecord
        The experiments; those without a per-experiment fit are fitted here
        (:func:`fit_records`), the others keep theirs.
    fit : FitConfig
        Orders and pooled methods.
    dt : float
        Sample period, s.
    true_model : TrueModel, optional
        The true model (simulated rigs): adds ``true`` and errors against it, and with its
        ``motor`` the continuous step response (the paper's Figure 4).
    paper : bool
        Also fit noise-free data of the true model (the paper's eq. 14).
    moving : iterable of int, optional
        Experiments known not to start at rest (detrended data, a file cut from a longer
        run); by default those whose first sample shows the motor still turning
        (:data:`REST_TOLERANCE`). Their first piece, and every piece after a gap, is fitted
        with its initial state estimated.

    Returns
    -------
    StudyResult
    """
    na, nb, nk = fit.na, fit.nb, fit.nk
    fit_records(records, fit, dt)
    min_len = min_fit_length(fit)
    ids = [int(r.experiment_id) for r in records]
    not_at_rest = [] if moving is not None else _start_speeds(records, _record_noise_std(records))
    turning = set(moving) if moving is not None else {r["experiment"] for r in not_at_rest}
    per_exp = [pieces_to_experiments(r.pieces_kt, dt, min_len,
                                     first_at_rest=int(r.experiment_id) not in turning)
               for r in records]
    gaps = [int(r.n_gaps) for r in records]
    n_samples = [len(r.k) for r in records]
    thetas = np.full((len(records), na + nb), np.nan)
    ok = np.zeros(len(records), dtype=bool)
    failures: dict[str, str] = {}
    for i, r in enumerate(records):
        if r.model is not None:
            thetas[i] = r.model.theta
            ok[i] = True
        else:
            failures[f"experiment {ids[i]}"] = r.error or "fit failed"
    result = StudyResult(dt, na, nb, nk, list(fit.methods), ids, thetas, ok, gaps, n_samples,
                         failures=failures, paper=paper)
    result.example = next(((r.t, r.u, r.y) for r in records if len(r.k) > 1), None)
    all_pieces = [x for ps in per_exp for x in ps]
    result.initial_states = _initial_states(records, per_exp, min_len)
    if len(all_pieces):
        result.step_samples = max(len(all_pieces[0].u), 2)
    true = None
    if true_model is not None:
        theta0 = np.asarray(true_model.theta, dtype=float)
        tna, tnb, tnk = true_model.orders
        true = ident.Model(theta0, tna, tnb, tnk, dt, method="true")
        result.true = {"theta": theta0.tolist(), "na": tna, "nb": tnb, "nk": tnk,
                       "model": true, "static_gain": _num(true.static_gain),
                       "time_constants": [_num(x) for x in np.asarray(true.time_constants)]}
        if paper and all_pieces and (tna, tnb, tnk) == (na, nb, nk):
            u0 = np.asarray(all_pieces[0].u)
            clean = ident.Experiment(u0, true.simulate(u0), dt)
            try:
                result.models["noise_free"] = ident.fit([clean], method="arx", na=na, nb=nb,
                                                        nk=nk)
            except (ValueError, np.linalg.LinAlgError) as err:
                failures["noise_free"] = str(err)
    if ok.any() and len(ids) > 1:  # one record: "first" and "mean" are just pooled LS
        first = int(np.flatnonzero(ok)[0])
        result.models["first"] = ident.Model(thetas[first], na, nb, nk, dt, method="arx")
        result.models["mean"] = ident.average([ident.Model(th, na, nb, nk, dt, method="arx")
                                               for th in thetas[ok]])
    for method in fit.methods:
        if not all_pieces:
            break
        try:
            result.models[method] = ident.fit(all_pieces, method=method, na=na, nb=nb, nk=nk)
        except (ValueError, np.linalg.LinAlgError, RuntimeError) as err:
            failures[method] = str(err)
    if true_model is not None and true_model.motor is not None:
        n = result.step_samples
        result.continuous_step = true_model.motor.step_response((n - 1) * dt,
                                                                points=20 * (n - 1) + 1)
    if all_pieces:
        result.metrics = _metrics(result, all_pieces, true)
        result.crb = _crb(result, all_pieces, true)
        pooled = {m: result.models[m] for m in fit.methods if m in result.models}
        result.findings = [f.to_dict() for f in diagnose(pooled, all_pieces)]
    result.not_at_rest = not_at_rest
    return result


def _initial_states(records: Sequence[ExperimentRecord],
                    per_exp: list[list[ident.Experiment]], min_len: int) -> dict[str, int]:
    """Counts of the pieces whose initial state the fits estimate, and of those dropped."""
    after_gap = not_at_rest = mid_start = dropped = 0
    for rec, pieces in zip(records, per_exp, strict=True):
        dropped += sum(1 for p in rec.pieces_kt if len(p[2]) <= min_len)
        for j, e in enumerate(pieces):
            if e.at_rest:
                continue
            first = j == 0 and bool(rec.pieces_kt) and len(rec.pieces_kt[0][2]) > min_len
            if first and int(rec.pieces_kt[0][0][0]) == 0:
                not_at_rest += 1
            elif first:   # its first samples are not in the data: lost, or before a --from
                mid_start += 1
            else:
                after_gap += 1
    return {"after_gap": after_gap, "not_at_rest": not_at_rest, "mid_start": mid_start,
            "dropped": dropped}


def warning_lines(result: StudyResult) -> list[str]:
    """One line per thing the user must know about the fits: unconverged fits, fits far from
    the noise floor, an integrator, closed-loop data, and the pieces whose initial state
    was estimated (or that were too short to fit)."""
    lines = [str(f["message"]) for f in result.findings]
    st = result.initial_states or {}
    parts = []
    if st.get("after_gap"):
        parts.append(f"{st['after_gap']} piece(s) after lost samples")
    if st.get("mid_start"):
        parts.append(f"{st['mid_start']} experiment(s) whose data begin after their first "
                     "sample (lost first samples, or a time range's start)")
    if st.get("not_at_rest") and not result.not_at_rest:   # else named in their own line
        parts.append(f"{st['not_at_rest']} experiment(s) that did not start at rest")
    if parts:
        lines.append(" and ".join(parts) + " were fitted with their initial state estimated "
                     "(IV, SRIV and OE; least squares needs none)")
    if st.get("dropped"):
        lines.append(f"{st['dropped']} contiguous piece(s) too short to fit were left out")
    return lines


VALIDATION_COLUMNS = ("fit %", "RMSE sim", "whiteness p", "independence p")
"""Columns of :func:`validation_rows`."""


def validation_rows(result: StudyResult) -> list[tuple[str, list[str]]]:
    """``(model key, cells)`` of the validation table (empty without validation data)."""
    if not result.validation:
        return []

    def fmt_p(test: dict[str, Any] | None) -> str:
        if not test:
            return "—"
        return f"{test['p_value']:.2g} {'pass' if test['passed'] else 'FAIL'}"

    out = []
    for name, v in result.validation["models"].items():
        if "error" in v:
            out.append((name, [v["error"], "", "", ""]))
            continue
        fit_pct = "—" if v["fit_percent"] is None else f"{v['fit_percent']:.1f}"
        out.append((name, [fit_pct, f"{v['rmse_simulation']:.4g}", fmt_p(v["whiteness"]),
                           fmt_p(v["independence"])]))
    return out


def validation_notes(result: StudyResult) -> list[str]:
    """One line per reason a validation test is not given (the "—" cells of
    :func:`validation_rows`), each naming the estimates it applies to (their keys, or
    "every estimate")."""
    if not result.validation:
        return []
    reasons: dict[tuple[str, str], list[str]] = {}
    for name, v in result.validation["models"].items():
        for test in ("whiteness", "independence"):
            why = v.get(f"{test}_reason")
            if v.get(test) is None and why:
                reasons.setdefault((test, why), []).append(name)
    every = len(result.validation["models"])
    return [f"{test} p — ({'every estimate' if len(names) == every else ', '.join(names)}): "
            f"{why}" for (test, why), names in reasons.items()]


def validate_result(result: StudyResult, records: Sequence[ExperimentRecord], dt: float,
                    source: str, moving: Iterable[int] | None = None) -> dict[str, Any]:
    """Score every model of ``result`` on held-out records (written to ``result.validation``).

    Parameters
    ----------
    result : StudyResult
        The fitted study.
    records : sequence of ExperimentRecord
        The validation data (another session, another file); pieces after gaps and
        experiments that did not start at rest are simulated from their estimated initial
        state, the others from rest.
    dt : float
        Their sample period (must be the study's).
    source : str
        Where they came from (shown in the report).
    moving : iterable of int, optional
        Experiments known not to start at rest (see :func:`analyse`).

    Raises
    ------
    DataError
        Another sample period, or no record long enough.
    """
    from motorid.ident.validation import validate

    if not np.isclose(dt, result.dt, rtol=1e-3, atol=0.0):
        raise DataError(f"validation data {source} are sampled every {dt:g} s, the fit every "
                        f"{result.dt:g} s; validate on data of the same sample period")
    fit = FitConfig(result.na, result.nb, result.nk, tuple(result.methods))
    min_len = min_fit_length(fit)
    turning = set(moving) if moving is not None else {
        r["experiment"] for r in _start_speeds(records, _record_noise_std(records))}
    data = [e for r in records for e in pieces_to_experiments(
        r.pieces_kt, dt, min_len, first_at_rest=int(r.experiment_id) not in turning)]
    if not data:
        raise DataError(f"validation data {source} have no contiguous piece longer than "
                        f"{min_len} samples")
    scores: dict[str, Any] = {}
    names = (["true"] if result.true else []) + [n for n in result.models if n != "noise_free"]
    for name in names:
        model = result.true["model"] if name == "true" else result.models[name]
        try:
            scores[name] = validate(model, data)
        except ValueError as err:
            scores[name] = {"error": str(err)}
    result.validation = {"source": source, "experiments": len(records),
                         "pieces": len(data), "n_samples": int(sum(e.n_samples for e in data)),
                         "models": scores}
    return result.validation


# -- saved sessions and files -------------------------------------------------------------

def session_config(meta: dict[str, Any]) -> Config:
    """The study config of a saved session, rebuilt from its snapshot in ``session.json``.

    Raises
    ------
    ConfigError
        The snapshot is missing or does not check.
    """
    from motorid.config import ConfigError

    snap = meta.get("config")
    if not isinstance(snap, dict):
        raise ConfigError("session.json has no config snapshot (key 'config')")
    data = {k: v for k, v in snap.items() if k not in ("name", "source")}
    return config_from_dict(data, name=str(snap.get("name", "session")))


def session_records(data: SessionData) -> list[ExperimentRecord]:
    """The experiments of a loaded session as records, with the gaps the run counted."""
    gaps_meta = (data.meta.get("gaps") or {}).get("per_experiment") or []
    records = []
    for i, ex in enumerate(data.experiments()):
        g = gaps_meta[i] if i < len(gaps_meta) else ex.gaps
        records.append(ExperimentRecord(ex.experiment_id, None, ex.k, ex.t, ex.u, ex.y,
                                        gaps=int(g), i=ex.i, r=ex.r))
    return records


def refit_session(session: str | Path | SessionData, fit: FitConfig | None = None,
                  config: Config | None = None, detrend: bool = False) -> StudyResult:
    """Fit a saved session again from its ``samples.csv`` (nothing is written).

    Parameters
    ----------
    session : path or SessionData
        The session folder, or the session already loaded with
        :func:`motorid.session.load_session`.
    fit : FitConfig, optional
        Orders and methods; default the session's own ``[fit]``.
    config : Config, optional
        The session's config when the caller already rebuilt it (:func:`session_config`).
    detrend : bool
        Remove each experiment's mean of ``u`` and ``y`` first (:func:`detrend_records`).

    Raises
    ------
    DataError
        The session has no samples.
    """
    data = session if isinstance(session, SessionData) else load_session(session)
    cfg = config if config is not None else session_config(data.meta)
    records = session_records(data)
    if not records:
        raise DataError(f"session {data.path} has no samples to fit")
    true_model = None
    if data.meta.get("true_model"):
        true_model = TrueModel.from_dict(data.meta["true_model"])
    result = fit_records_of(records, fit or cfg.fit, data.sample_period, detrend=detrend,
                            true_model=true_model, paper=cfg.report.paper)
    result.transport = (data.meta.get("transport") or {}).get("name")
    return result


def _column(header: list[str], spec: str, what: str, path: str) -> int:
    if spec in header:
        return header.index(spec)
    try:
        i = int(spec)
    except ValueError:
        raise DataError(f"{path}: no column {spec!r} for {what}; columns are "
                        f"{', '.join(header)}") from None
    if not 0 <= i < len(header):
        raise DataError(f"{path}: column index {i} for {what} is out of range "
                        f"0..{len(header) - 1}")
    return i


MAX_CSV_LINE = 1 << 20
"""Longest line of a ``--csv`` file read, in bytes."""


def read_csv_columns(path: str | Path, cols: list[tuple[str, str]]) -> tuple[list[str], np.ndarray]:
    """Read chosen columns of a numeric CSV (``#`` comment lines allowed).

    Parameters
    ----------
    path : path
        The file.
    cols : list of (column, what)
        Column names or 0-based indices, with how the error lines name them (``"--u"``).

    Returns
    -------
    header, values
        The header line's names and a float array (rows × chosen columns).

    Raises
    ------
    DataError
        Missing file, not a regular file, a line longer than :data:`MAX_CSV_LINE` bytes or
        not UTF-8, no data rows, an unknown column, non-numeric values.
    """
    from motorid.safefile import read_text_lines

    path = str(path)
    try:
        if path.endswith(".gz"):   # compressed (the datasets shipped with motorid)
            from motorid.datasets import read_gzip_lines

            raw = read_gzip_lines(path, MAX_CSV_LINE)
        else:
            raw = read_text_lines(path, MAX_CSV_LINE)
        lines = [ln for ln in raw if ln.strip() and not ln.lstrip().startswith("#")]
    except FileNotFoundError:
        raise DataError(f"CSV file {path!r} not found (a path, or a dataset shipped with "
                        "motorid: emps, emps-pulses)") from None
    except OSError as e:
        raise DataError(str(e) if e.strerror is None else f"cannot read {path!r}: "
                        f"{e.strerror}") from None
    except (EOFError, UnicodeDecodeError) as e:
        raise DataError(f"cannot read {path!r}: not a complete gzip-compressed UTF-8 file "
                        f"({e})") from None
    if len(lines) < 2:
        raise DataError(f"{path}: needs a header line and data rows")
    header = [h.strip() for h in next(csv.reader([lines[0]]))]
    idx = [_column(header, c, what, path) for c, what in cols]
    try:
        arr = np.loadtxt(lines[1:], delimiter=",", usecols=idx, ndmin=2)
    except ValueError as e:
        raise DataError(f"{path}: not numeric CSV in the chosen columns ({e})") from None
    return header, arr


def read_csv_records(path: str | Path, u: str, y: str, *, dt: float | None = None,
                     t: str | None = None, derivative: bool = False,
                     experiment: str | None = None) -> tuple[list[ExperimentRecord], float]:
    """The experiments of someone else's CSV file, as records with their sample indices.

    Parameters
    ----------
    path : path
        The file.
    u, y : str
        Input and output columns (names or 0-based indices).
    dt : float, optional
        Sample period, s (give exactly one of ``dt`` and ``t``).
    t : str, optional
        Time column, s; the sample period is its median step, and where the time jumps
        (samples missing) an experiment is split into contiguous pieces.
    derivative : bool
        Fit the time derivative of ``y`` (for example velocity from a position column),
        taken within each experiment.
    experiment : str, optional
        Column whose value names the experiment of each row: the file holds several
        experiments, each fitted as its own record (pooled by the estimators, never
        spliced). Rows of one experiment need not be adjacent; their order is kept.

    Returns
    -------
    records, dt

    Raises
    ------
    DataError
        Bad columns, times that do not increase within an experiment or are off the grid.
    """
    if (dt is None) == (t is None):
        raise DataError("give exactly one of a sample period (dt) or a time column (t)")
    cols = [(u, "--u"), (y, "--y")] + ([(t, "--t")] if t else []) + (
        [(experiment, "--experiment-column")] if experiment else [])
    _, arr = read_csv_columns(path, cols)
    ids = arr[:, -1] if experiment else np.zeros(len(arr))
    values, first = np.unique(ids, return_index=True)
    order = values[np.argsort(first)]                    # experiments in order of appearance
    groups = [np.flatnonzero(ids == v) for v in order]
    if t:
        steps = np.concatenate([np.diff(arr[g, 2]) for g in groups])
        if len(steps) == 0 or not np.all(steps > 0):
            where = f" within an experiment (column {experiment!r})" if experiment else ""
            raise DataError(f"{path}: the --t column must increase strictly{where}")
        dt = float(np.median(steps))
    else:
        dt = float(dt)
    records = []
    for n, (value, g) in enumerate(zip(order, groups, strict=True)):
        uu, yy = arr[g, 0], arr[g, 1]
        tt = arr[g, 2] if t else np.arange(len(g)) * dt
        if derivative:
            if len(g) < 2:
                raise DataError(f"{path}: experiment {value:g} has one row; --derivative needs "
                                "two or more")
            yy = np.gradient(yy, tt)
        k = np.rint((tt - tt[0]) / dt).astype(np.int64)
        if np.any(np.diff(k) < 1):
            raise DataError(f"{path}: times are not on a grid of dt = {dt:g} s")
        eid = int(value) if float(value).is_integer() else n
        records.append(ExperimentRecord(eid, None, k, tt, uu, yy))
    return records, dt


def detrend_records(records: Sequence[ExperimentRecord]
                    ) -> tuple[list[ExperimentRecord], dict[str, Any]]:
    """Records with the mean of ``u`` and of ``y`` of each experiment removed.

    For data recorded around an operating point (an offset on the output, a bias on the
    input). The records then do not start at rest: fit them with ``moving`` set to every
    experiment (see :func:`analyse`), which estimates their initial state.

    Returns
    -------
    records, offsets
        ``offsets = {"experiments": [...], "u_mean": [...], "y_mean": [...]}``.
    """
    out, mu, my = [], [], []
    for r in records:
        du, dy = float(np.mean(r.u)) if len(r.u) else 0.0, float(np.mean(r.y)) if len(r.y) \
            else 0.0
        out.append(ExperimentRecord(r.experiment_id, r.stats, r.k, r.t, r.u - du, r.y - dy,
                                    gaps=r.gaps))
        mu.append(du)
        my.append(dy)
    return out, {"experiments": [int(r.experiment_id) for r in records], "u_mean": mu,
                 "y_mean": my}


def fit_csv(path: str | Path, u: str, y: str, fit: FitConfig, *, dt: float | None = None,
            t: str | None = None, derivative: bool = False, experiment: str | None = None,
            detrend: bool = False) -> StudyResult:
    """Fit the columns of someone else's CSV file.

    Parameters
    ----------
    path, u, y, dt, t, derivative, experiment
        As in :func:`read_csv_records`.
    fit : FitConfig
        Orders and methods.
    detrend : bool
        Remove each experiment's mean of ``u`` and ``y`` (:func:`detrend_records`) and
        estimate every record's initial state.

    Raises
    ------
    DataError
        Bad columns or times.
    """
    records, dt = read_csv_records(path, u, y, dt=dt, t=t, derivative=derivative,
                                   experiment=experiment)
    result = fit_records_of(records, fit, dt, detrend=detrend)
    result.speed_unit = None       # a CSV file does not declare the unit of y
    return result


def fit_records_of(records: Sequence[ExperimentRecord], fit: FitConfig, dt: float, *,
                   detrend: bool = False, true_model: TrueModel | None = None,
                   paper: bool = False) -> StudyResult:
    """:func:`analyse` of ``records``, detrended first when asked (offsets kept)."""
    offsets = None
    moving = None
    if detrend:
        records, offsets = detrend_records(records)
        moving = [int(r.experiment_id) for r in records]
    result = analyse(records, fit, dt, true_model=true_model, paper=paper, moving=moving)
    result.detrended = offsets
    return result


def with_orders(fit: FitConfig, orders: Sequence[int] | None = None,
                methods: Sequence[str] | None = None) -> FitConfig:
    """``fit`` with other orders and/or methods, checked.

    Raises
    ------
    ConfigError
        Orders out of range or an unknown method; one line naming it.
    """
    from motorid.config import ConfigError

    if orders:
        na, nb, nk = orders
        if na < 0 or nb < 1 or nk < 0:
            raise ConfigError(f"--orders {na} {nb} {nk}: need NA ≥ 0, NB ≥ 1, NK ≥ 0")
        fit = dataclasses.replace(fit, na=na, nb=nb, nk=nk)
    if methods:
        for m in methods:
            if m not in ident.METHODS:
                raise ConfigError(f"--method {m!r} is not one of {', '.join(ident.METHODS)}")
        fit = dataclasses.replace(fit, methods=tuple(dict.fromkeys(methods)))
    return fit


def _noise_std(result: StudyResult) -> float:
    """Measurement noise of the study: the residual spread of its best pooled fit (0 if none)."""
    for name in ("oe", "sriv", "iv", "arx"):
        m = result.models.get(name)
        if m is not None and np.isfinite(m.noise_variance):
            return math.sqrt(max(float(m.noise_variance), 0.0))
    return 0.0


def _by_length(data: list) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    """Pieces grouped by length and start (at rest or not) as 2-D (pieces × samples) ``u``
    and ``y``, for batched filters."""
    groups: dict[tuple[int, bool], list] = {}
    for e in data:
        groups.setdefault((len(e.u), e.at_rest), []).append(e)
    return [(np.array([e.u for e in g]), np.array([e.y for e in g]), key[1])
            for key, g in groups.items()]


def _metrics(result: StudyResult, data: list, true: Any) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    models = dict(result.models)
    if true is not None:
        models = {"true": true, **models}
    groups = [ident.Experiment(u, y, data[0].dt, at_rest=rest) for u, y, rest in _by_length(data)]
    n_step = result.step_samples
    y_true_step = true.step_response(n_step) if true is not None else None
    for name, m in models.items():
        if name == "noise_free":
            continue
        row: dict[str, Any] = {}
        try:
            row["rmse_prediction"] = _num(metrics.rmse_prediction(m, groups))
            row["rmse_simulation"] = _num(metrics.rmse_simulation(m, groups))
            row["fit_percent"] = _num(metrics.simulation_fit_percent(m, groups))
        except (ValueError, np.linalg.LinAlgError) as err:
            row["error"] = str(err)
        row["static_gain"] = _num(m.static_gain)
        if true is not None and name != "true":
            if (m.na, m.nb, m.nk) == (true.na, true.nb, true.nk):
                row["theta_error"] = _num(np.linalg.norm(np.asarray(m.theta) - true.theta))
            step = m.step_response(n_step)
            row["rmse_step_vs_true"] = _num(np.sqrt(np.mean((step - y_true_step) ** 2)))
        out[name] = row
    return out


def _crb(result: StudyResult, data: list, true: Any) -> dict[str, Any] | None:
    """Cramér–Rao bound of the OE parameters at the true model (or the OE fit)."""
    try:
        from motorid.ident import crb
    except ImportError:
        return None
    ref = true if true is not None and (true.na, true.nb, true.nk) == (
        result.na, result.nb, result.nk) else result.models.get("oe")
    if ref is None:
        return None
    oe = result.models.get("oe")
    if oe is None or not np.isfinite(oe.noise_variance):
        return None
    sigma2 = float(oe.noise_variance)  # output-error residuals: the measurement noise
    try:
        cov = crb.cramer_rao_bound(ref, [np.asarray(e.u) for e in data], math.sqrt(sigma2))
    except (ValueError, np.linalg.LinAlgError) as err:
        return {"error": str(err)}
    cov = np.asarray(cov, dtype=float)
    return {"at": "true" if ref is true else "oe", "noise_variance": sigma2,
            "theta_std": np.sqrt(np.clip(np.diag(cov), 0, None)).tolist(),
            "covariance": cov.tolist(), "n_experiments": len(result.experiment_ids),
            "note": "bound on the covariance of the pooled OE estimate; the OE row's "
                    "covariance should be close to it"}


# -- what the plots and the viewer show ----------------------------------------------------

RUNNING_POINTS = 30
"""Experiment counts at which :func:`running_estimates` fits the pooled estimators."""

HOLDOUT_SHARE = 0.2
"""Share of the experiments :func:`holdout_validation` keeps out of the fit (at least one)."""


@dataclass
class RunningEstimates:
    """Every estimator's estimate pooled over the first ``n`` experiments.

    Attributes
    ----------
    n : ndarray of int, shape (m,)
        Experiments pooled, at each checkpoint.
    experiment_ids : ndarray of int, shape (m,)
        Id of the last experiment pooled at each checkpoint.
    theta, std : dict of str → ndarray, shape (m, p)
        Estimate and its standard deviation (from the estimator's covariance; for
        ``"mean"`` the standard error of the mean). NaN where a fit failed.
    truth : ndarray, shape (p,), optional
        The true parameters (simulated rigs).
    crb_std : ndarray, shape (m, p), optional
        √diag of the Cramér–Rao bound of the first ``n`` experiments at the truth.
    """

    n: np.ndarray
    experiment_ids: np.ndarray
    theta: dict[str, np.ndarray]
    std: dict[str, np.ndarray]
    truth: np.ndarray | None = None
    crb_std: np.ndarray | None = None

    def error(self, name: str) -> np.ndarray:
        """‖θ̂_n − θ₀‖ of one estimator at each checkpoint (needs the truth)."""
        if self.truth is None:
            raise ValueError("no true parameters: the error is defined for simulated rigs")
        return np.linalg.norm(self.theta[name] - self.truth, axis=1)

    def crb_error(self) -> np.ndarray | None:
        """√trace of the Cramér–Rao bound: the smallest RMS error ‖θ̂ − θ₀‖ of an
        unbiased estimator, at each checkpoint."""
        if self.crb_std is None:
            return None
        return np.sqrt(np.sum(self.crb_std**2, axis=1))


def _checkpoints(n_total: int, points: int) -> np.ndarray:
    if n_total <= points:
        return np.arange(1, n_total + 1)
    small = np.arange(1, min(10, points // 3) + 1)
    rest = np.geomspace(small[-1] + 1, n_total, points - len(small))
    return np.unique(np.r_[small, np.rint(rest).astype(int), n_total])


def _true_reference(result: StudyResult) -> ident.Model | None:
    if result.true is None:
        return None
    m = result.true["model"]
    return m if (m.na, m.nb, m.nk) == (result.na, result.nb, result.nk) else None


def running_estimates(records: Sequence[ExperimentRecord], result: StudyResult,
                      points: int = RUNNING_POINTS) -> RunningEstimates:
    """Each estimator of ``result`` re-fitted on the first n experiments, for growing n.

    Parameters
    ----------
    records : sequence of ExperimentRecord
        The study's experiments, in order, with their per-experiment fits (as after
        :func:`analyse`).
    result : StudyResult
        Gives the orders, the pooled methods, the truth and the noise variance.
    points : int
        At most this many checkpoints (every n up to 10, then geometrically spaced).

    Returns
    -------
    RunningEstimates
    """
    na, nb, nk, dt = result.na, result.nb, result.nk, result.dt
    p = na + nb
    fitcfg = FitConfig(na, nb, nk, tuple(result.methods))
    min_len = min_fit_length(fitcfg)
    per_exp = [pieces_to_experiments(r.pieces_kt, dt, min_len) for r in records]
    usable = [i for i, ps in enumerate(per_exp) if ps]
    ns = _checkpoints(len(usable), points) if usable else np.zeros(0, dtype=int)
    ids = np.array([int(records[usable[n - 1]].experiment_id) for n in ns], dtype=int)
    theta: dict[str, np.ndarray] = {}
    std: dict[str, np.ndarray] = {}
    if len(result.experiment_ids) > 1 and result.ok.any():
        th = result.thetas
        mean = np.full((len(ns), p), np.nan)
        sem = np.full((len(ns), p), np.nan)
        pos = {int(e): i for i, e in enumerate(result.experiment_ids)}
        for j, n in enumerate(ns):
            rows = [pos[int(records[i].experiment_id)] for i in usable[:n]]
            sel = th[rows][result.ok[rows]]
            if len(sel):
                mean[j] = sel.mean(axis=0)
            if len(sel) > 1:
                sem[j] = sel.std(axis=0, ddof=1) / math.sqrt(len(sel))
        theta["mean"], std["mean"] = mean, sem
    for method in result.methods:
        if method not in result.models:
            continue
        est = np.full((len(ns), p), np.nan)
        sd = np.full((len(ns), p), np.nan)
        for j, n in enumerate(ns):
            data = [x for i in usable[:n] for x in per_exp[i]]
            try:
                with np.errstate(all="ignore"):
                    m = ident.fit(data, method=method, na=na, nb=nb, nk=nk)
            except (ValueError, RuntimeError, np.linalg.LinAlgError):
                continue
            est[j], sd[j] = m.theta, m.theta_std
        theta[method], std[method] = est, sd
    out = RunningEstimates(ns, ids, theta, std)
    ref = _true_reference(result)
    if ref is not None:
        out.truth = np.asarray(ref.theta, dtype=float)
        sigma2 = (result.crb or {}).get("noise_variance")
        if sigma2 and sigma2 > 0 and len(ns):
            out.crb_std = _running_crb(ref, [per_exp[i] for i in usable], ns, math.sqrt(sigma2))
    return out


def _running_crb(model: ident.Model, per_exp: list[list[ident.Experiment]], ns: np.ndarray,
                 sigma: float) -> np.ndarray | None:
    from motorid.ident import crb

    infos = [crb.fisher_information(model, [np.asarray(e.u) for e in ps], sigma)
             for ps in per_exp]
    cum = np.cumsum(np.array(infos), axis=0)
    out = np.full((len(ns), model.n_params), np.nan)
    for j, n in enumerate(ns):
        info = cum[n - 1]
        scale = np.sqrt(np.diag(info))
        if np.any(scale == 0):
            continue
        s = info / np.outer(scale, scale)
        if np.linalg.cond(s) > 1e12:
            continue
        cov = np.linalg.inv(s) / np.outer(scale, scale)
        out[j] = np.sqrt(np.clip(np.diag(cov), 0, None))
    return out


@dataclass
class HeldOutExperiment:
    """One validation record: its samples and every model's simulation of it."""

    experiment_id: int
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    y_sim: dict[str, np.ndarray]
    scored_from: int = 0
    """First sample the fit % counts (0, or the start of a held-out tail of one record)."""


@dataclass
class Validation:
    """Models fitted without the held-out experiments, scored on them.

    Attributes
    ----------
    training_ids, held_out_ids : list of int
        The experiments of each part (one record is split in time: ``held_out_ids`` is
        then that record, scored on its tail).
    models : dict of str → Model
        The estimators re-fitted on the training part (``"mean"``: of its experiments).
    records : list of HeldOutExperiment
    fit_percent : dict of str → float
        NRMSE fit (100 % = perfect) of each model's simulation on the held-out samples.
    whiteness, cross : dict of str → CorrelationTest
        Autocorrelation of each model's simulation error on the held-out data, and its
        cross-correlation with u, with their confidence bands.
    """

    training_ids: list[int]
    held_out_ids: list[int]
    models: dict[str, Any]
    records: list[HeldOutExperiment]
    fit_percent: dict[str, float]
    whiteness: dict[str, Any] = field(default_factory=dict)
    cross: dict[str, Any] = field(default_factory=dict)
    note: str = ""


def holdout_validation(records: Sequence[ExperimentRecord], result: StudyResult,
                       share: float = HOLDOUT_SHARE, lags: int = 20) -> Validation | None:
    """Fit every estimator without the last ``share`` of the experiments and score it there.

    With one record, its first two thirds are fitted and the whole record is simulated,
    scored on its last third. Returns ``None`` when there is too little data to hold any
    out.
    """
    na, nb, nk, dt = result.na, result.nb, result.nk, result.dt
    fitcfg = FitConfig(na, nb, nk, tuple(result.methods))
    min_len = min_fit_length(fitcfg)
    usable = [r for r in records if pieces_to_experiments(r.pieces_kt, dt, min_len)]
    if not usable:
        return None
    if len(usable) >= 2:
        n_out = max(1, int(round(share * len(usable))))
        train, test = usable[:-n_out], usable[-n_out:]
        train_data = [x for r in train for x in pieces_to_experiments(r.pieces_kt, dt, min_len)]
        test_pieces = [(r.experiment_id, piece) for r in test for piece in r.pieces_kt
                       if len(piece[0]) > min_len]
        scored_from = 0
        note = (f"fitted on experiments {train[0].experiment_id}–{train[-1].experiment_id}, "
                f"validated on {len(test)} held-out experiment(s)")
    else:
        rec = usable[0]
        piece = max(rec.pieces_kt, key=lambda p: len(p[0]))
        cut = (2 * len(piece[0])) // 3
        if cut <= min_len or len(piece[0]) - cut < 2:
            return None
        k, t, u, y = piece
        train_data = [ident.Experiment(u[:cut], y[:cut], dt)]
        test_pieces = [(rec.experiment_id, piece)]
        train, test = [rec], [rec]
        scored_from = cut
        note = f"fitted on the first {cut} samples, validated on the last {len(k) - cut}"
    models: dict[str, Any] = {}
    if len(train) > 1:
        thetas = [r.model.theta for r in train if r.model is not None]
        if thetas:
            models["mean"] = ident.average([ident.Model(th, na, nb, nk, dt, method="arx")
                                            for th in thetas])
    for method in result.methods:
        try:
            with np.errstate(all="ignore"):
                models[method] = ident.fit(train_data, method=method, na=na, nb=nb, nk=nk)
        except (ValueError, RuntimeError, np.linalg.LinAlgError):
            continue
    ref = result.true["model"] if result.true is not None else None
    if ref is not None:
        models = {"true": ref, **models}
    held = []
    for e, (_k, t, u, y) in test_pieces:
        sims = {name: np.asarray(m.simulate(u), dtype=float) for name, m in models.items()}
        held.append(HeldOutExperiment(int(e), t, u, y, sims, scored_from))
    fits: dict[str, float] = {}
    white: dict[str, Any] = {}
    cross: dict[str, Any] = {}
    first = max(na, nb + nk - 1)
    for name in models:
        ys = np.concatenate([h.y[h.scored_from:] for h in held])
        yh = np.concatenate([h.y_sim[name][h.scored_from:] for h in held])
        try:
            fits[name] = float(metrics.fit_percent(ys, yh))
        except ValueError:  # a constant held-out output: no fit % to give
            fits[name] = float("nan")
        start = max(first, 0)
        res = [(h.y - h.y_sim[name])[max(start, h.scored_from):] for h in held]
        us = [h.u[max(start, h.scored_from):] for h in held]
        n_lags = min(lags, min(len(x) for x in res) - 1)
        if n_lags >= 1:
            try:
                white[name] = metrics.whiteness_test(res, lags=n_lags)
                cross[name] = metrics.cross_correlation_test(res, us, lags=n_lags)
            except ValueError:
                pass
    return Validation([int(r.experiment_id) for r in train], [int(r.experiment_id) for r in test],
                      models, held, fits, white, cross, note)


def frequency_response(model: Any, omega: np.ndarray) -> np.ndarray:
    """Complex ``G(e^{jωh})`` of a model at angular frequencies ``omega`` (rad/s)."""
    z1 = np.exp(-1j * np.asarray(omega, dtype=float) * model.dt)  # z^-1
    num = np.polyval(np.asarray(model.b, dtype=float)[::-1], z1)
    den = np.polyval(np.asarray(model.a, dtype=float)[::-1], z1)
    return num / den


def frequency_band(model: Any, omega: np.ndarray, draws: int = 300, seed: int = 0,
                   level: float = 0.95) -> tuple[np.ndarray, np.ndarray] | None:
    """Band of ``|G|`` (and of the phase, deg) that the parameter covariance implies.

    Draws ``θ ~ N(θ̂, P)`` (seeded) and returns, per frequency, the ``level`` interval of
    the magnitude and of the phase: ``(mag_lo_hi, phase_lo_hi)`` with shape (2, len(ω))
    each. ``None`` without a covariance.
    """
    cov = getattr(model, "covariance", None)
    if cov is None or not np.all(np.isfinite(cov)):
        return None
    rng = np.random.default_rng(seed)
    try:
        thetas = rng.multivariate_normal(np.asarray(model.theta), np.asarray(cov), size=draws,
                                         check_valid="ignore", method="eigh")
    except np.linalg.LinAlgError:
        return None
    z1 = np.exp(-1j * np.asarray(omega, dtype=float) * model.dt)
    na, nk = model.na, model.nk
    powers = z1[None, :] ** np.arange(1, na + 1)[:, None]
    den = 1.0 + thetas[:, :na] @ powers
    bpow = z1[None, :] ** (nk + np.arange(model.nb))[:, None]
    num = thetas[:, na:] @ bpow
    g = num / den
    q = [(1 - level) / 2 * 100, (1 + level) / 2 * 100]
    mag = np.percentile(np.abs(g), q, axis=0)
    phase = np.percentile(np.unwrap(np.angle(g), axis=1) * 180 / np.pi, q, axis=0)
    return mag, phase


def poles_zeros(model: Any) -> tuple[np.ndarray, np.ndarray]:
    """Discrete poles and zeros (z-plane) of a model's ``B(z)/A(z)``."""
    num, den = model._z_polynomials()
    nz = np.flatnonzero(np.abs(num) > 0)
    num = num[nz[0]:] if len(nz) else np.zeros(1)
    zeros = np.roots(num) if len(num) > 1 else np.zeros(0, dtype=complex)
    return np.roots(den) if len(den) > 1 else np.zeros(0, dtype=complex), zeros


@dataclass
class StudyViews:
    """What the report's plots and the recording's model views show beyond the fits."""

    running: RunningEstimates | None = None
    validation: Validation | None = None


def study_views(records: Sequence[ExperimentRecord], result: StudyResult) -> StudyViews:
    """:func:`running_estimates` and :func:`holdout_validation` of a study, computed once."""
    if not records:
        return StudyViews()
    running = running_estimates(records, result) if len(records) > 1 else None
    return StudyViews(running, holdout_validation(records, result))


# -- the physical model ----------------------------------------------------------------------

def physical_experiments(records: Sequence[ExperimentRecord], dt: float
                         ) -> tuple[list[ident.Experiment], list[str]]:
    """The records as experiments for :func:`motorid.ident.physical.fit_physical`, and notes.

    The physical model is simulated from rest, so each record gives its first contiguous
    piece only, and only when that piece starts at sample 0 (after a gap the motor's state is
    unknown). A record that carries the current (``record.i``) passes it on.
    """
    out: list[ident.Experiment] = []
    notes: list[str] = []
    for rec in records:
        pieces = rec.pieces_kt
        if not pieces or len(pieces[0][0]) < 3 or int(pieces[0][0][0]) != 0:
            notes.append(f"experiment {rec.experiment_id}: no samples from rest (its first "
                         "samples were lost); left out of the physical fit")
            continue
        k, t, u, y = pieces[0]
        i = getattr(rec, "i", None)
        if i is not None:
            i = np.asarray(i)[: len(k)]
        out.append(ident.Experiment(u, y, dt, t=t, i=i))
        if len(pieces) > 1:
            notes.append(f"experiment {rec.experiment_id}: fitted up to its first gap "
                         f"({len(k)} of {len(rec.k)} samples)")
    return out, notes


def physical_measurement(encoder_cpr: int | None) -> str:
    """What a device's speed samples are: the encoder's mean speed, or ω at the instant."""
    return "mean_speed" if encoder_cpr else "speed"


def physical_truth(config: Config, structure: Any) -> dict[str, float] | None:
    """The true parameters of a simulated rig in ``structure``'s names (``None`` when the
    configured motor has K1 ≠ K2: no SI motor has, so nothing can be compared)."""
    if structure.kind != "motor":
        return None
    m, rig = config.sim.motor, config.sim.rig
    if not math.isclose(m.K1, m.K2, rel_tol=1e-12):
        return None
    load = rig.load.torque if rig.load.kind == "constant" else 0.0
    fn = rig.friction if rig.friction_negative is None else rig.friction_negative
    b_neg = m.b if rig.viscous_negative is None else rig.viscous_negative
    truth = {"R": m.R, "L": m.L, "K": m.K1, "J": m.J, "b": m.b, "b_pos": m.b, "b_neg": b_neg,
             "Fc": rig.friction, "Fc_pos": rig.friction, "Fc_neg": fn,
             "tau0": rig.torque_offset + load, "u_dz": rig.deadzone}
    return {n: float(truth[n]) for n in structure.parameters}


def physical_fit(records: Sequence[ExperimentRecord], dt: float, structure: Any,
                 known: dict[str, float] | None = None,
                 true: dict[str, float] | None = None) -> tuple[Any, list[str]]:
    """Fit the physical model to a run's records; returns the model and notes on the data.

    Raises
    ------
    DataError
        No record starts at rest.
    """
    from motorid.ident.physical import fit_physical

    experiments, notes = physical_experiments(records, dt)
    if not experiments:
        raise DataError("no experiment has samples from rest to fit the physical model to")
    return fit_physical(experiments, structure, known, true=true), notes
