"""The study runner: repeat experiments on a transport, fan blocks out, fit as it goes.

:class:`Runner` takes any :class:`~motorid.transport.base.Transport` and uses only its public
API (``open``/``info``/``run``/``zero_output``/``last_stats``). For each experiment it sends
an :class:`~motorid.transport.base.ExperimentRequest`, passes every
:class:`~motorid.transport.base.SampleBlock` to the session writer and the sinks (Rerun, a
progress bar) and to the live recursive estimate, and when the experiment ends fits it
(ARX least squares over its contiguous pieces: samples are never spliced across a gap) and
updates the running mean of the estimates (the paper's method). When the transport runs
faster than the wall clock, the experiments that ended within the last 0.2 s are fitted
together in one batched call before the sinks hear of them. At the end
:func:`analyse` fits the pooled estimators of the config (LS, IV, SRIV, OE) on every piece
of every experiment.

:func:`analyse` is also what ``motorid fit`` runs on a saved session, so re-fitting a session
reproduces its ``models.json``.

Sinks are objects with any of the methods ``start(ctx)``, ``block(block)``,
``experiment_end(record, live)``, ``finish(result)`` and ``abort(reason, partial)``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from motorid import ident
from motorid.config import Config, FitConfig
from motorid.ident import metrics
from motorid.session import contiguous_pieces
from motorid.transport.base import (
    DeviceInfo,
    ExperimentRequest,
    ExperimentStats,
    SampleBlock,
    Transport,
    TransportError,
)

__all__ = [
    "Runner",
    "RunContext",
    "ExperimentRecord",
    "LiveEstimate",
    "StudyResult",
    "VoltageLimitExceeded",
    "analyse",
    "param_names",
    "pieces_to_experiments",
    "PAPER_RESULTS",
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

FIT_BATCH_SECONDS = 0.2
FIT_BATCH_MAX = 512
"""Faster than real time, per-experiment fits are batched at most this often / this many."""
"""Which estimate a summary quotes first, when present."""


class VoltageLimitExceeded(RuntimeError):
    """A device reported an applied voltage above the configured limit."""


def param_names(na: int, nb: int) -> list[str]:
    """``["a1", …, "a_na", "b1", …, "b_nb"]``."""
    return [f"a{i}" for i in range(1, na + 1)] + [f"b{j}" for j in range(1, nb + 1)]


@dataclass
class RunContext:
    """What sinks learn when a study starts."""

    info: DeviceInfo
    config: Config
    sample_period: float
    param_names: list[str]
    methods: list[str]
    first_row: int
    true_theta: np.ndarray | None = None
    realtime: bool = False


@dataclass
class ExperimentRecord:
    """One finished experiment: its samples, counts and fitted model."""

    experiment_id: int
    stats: ExperimentStats
    k: np.ndarray
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    model: Any = None
    error: str | None = None

    @property
    def pieces_kt(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """``(k, t, u, y)`` of each run of consecutive samples."""
        return contiguous_pieces(self.k, self.t, self.u, self.y)


@dataclass
class LiveEstimate:
    """The estimates while the study runs: running mean/std of per-experiment LS, and RLS."""

    n: int
    mean: np.ndarray
    std: np.ndarray
    rls: np.ndarray | None = None


class _Welford:
    def __init__(self, p: int) -> None:
        self.n = 0
        self.mean = np.zeros(p)
        self.m2 = np.zeros(p)

    def add(self, x: np.ndarray) -> None:
        self.n += 1
        d = x - self.mean
        self.mean = self.mean + d / self.n
        self.m2 = self.m2 + d * (x - self.mean)

    @property
    def std(self) -> np.ndarray:
        if self.n < 2:
            return np.zeros_like(self.mean)
        return np.sqrt(self.m2 / (self.n - 1))


def pieces_to_experiments(pieces: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                          dt: float, min_len: int) -> list[ident.Experiment]:
    """``ident.Experiment`` per contiguous piece long enough to fit (``> min_len`` samples)."""
    return [ident.Experiment(u, y, dt, t=t) for _, t, u, y in pieces if len(u) > min_len]


def _call(sink: Any, name: str, *args: Any) -> None:
    method = getattr(sink, name, None)
    if method is not None:
        method(*args)


class Runner:
    """Run a study: ``config.experiment.experiments`` experiments on ``transport``.

    Parameters
    ----------
    transport : Transport
        Any transport (opened here if it is not yet).
    config : Config
        The study.
    session : motorid.session.SessionWriter, optional
        Receives every block (``samples.csv``) and the counts (``session.json``).
    sinks : sequence
        Further sinks (Rerun, progress); see the module doc.
    true_model : tuple, optional
        ``(theta, na, nb, nk)`` of the true model (simulated rigs), for reports.
    realtime : bool
        Tell sinks that samples arrive at wall-clock pace (they log every block).
    rls_forgetting : float
        Forgetting factor of the live recursive estimate.
    motor : DCMotor, optional
        The continuous motor (simulated rigs): its step response joins the comparison.
    """

    def __init__(self, transport: Transport, config: Config, session: Any = None,
                 sinks: Sequence[Any] = (), true_model: tuple | None = None,
                 realtime: bool = False, rls_forgetting: float = 1.0,
                 motor: Any = None) -> None:
        self.transport = transport
        self.motor = motor
        self.config = config
        self.session = session
        self.sinks = list(sinks)
        self.true_model = true_model
        self.realtime = realtime
        self.rls_forgetting = rls_forgetting
        self.records: list[ExperimentRecord] = []
        self.result: StudyResult | None = None
        self.abort_reason: str | None = None
        self.fit_seconds = 0.0

    def run(self) -> StudyResult:
        """Run every experiment, then fit; return the :class:`StudyResult`.

        On Ctrl+C or a transport error the output is zeroed, the sinks are told the study
        was aborted (the session keeps every sample so far), and the exception propagates.
        """
        cfg = self.config
        ex, fit = cfg.experiment, cfg.fit
        info = self.transport.open()
        names = param_names(fit.na, fit.nb)
        first_row = max(fit.na, fit.nb + fit.nk - 1)
        true_theta = None
        if self.true_model is not None and tuple(self.true_model[1:]) == (fit.na, fit.nb, fit.nk):
            true_theta = np.asarray(self.true_model[0], dtype=float)
        ctx = RunContext(info, cfg, ex.sample_period, names, list(fit.methods), first_row,
                         true_theta, self.realtime)
        if self.session is not None:
            self.session.start(info, ex.sample_period, ex.experiments, ex.samples)
        for s in self.sinks:
            _call(s, "start", ctx)
        welford = _Welford(len(names))
        rls = ident.RecursiveLeastSquares(fit.na, fit.nb, fit.nk, forgetting=self.rls_forgetting)
        virtual = bool(info.extra.get("virtual_time"))
        partial: ExperimentStats | None = None
        pending: list[tuple[ExperimentRecord, np.ndarray | None]] = []
        last_delivery = time.monotonic()
        try:
            for e in range(ex.experiments):
                if e > 0 and ex.rest > 0 and not virtual:
                    self.transport.zero_output()
                    time.sleep(ex.rest)
                request = ExperimentRequest(e, ex.sample_period, ex.samples, cfg.excitation,
                                            ex.voltage_limit, ex.block_size)
                blocks: list[SampleBlock] = []
                rls.new_experiment()
                expected_k = 0
                partial = None
                for block in self.transport.run(request):
                    partial = self.transport.last_stats
                    if len(block) and np.max(np.abs(block.u)) > ex.voltage_limit * (1 + 1e-9):
                        raise VoltageLimitExceeded(
                            f"experiment {e}: the device applied {np.max(np.abs(block.u)):g} V, "
                            f"above the voltage limit {ex.voltage_limit:g} V; stopping")
                    if self.session is not None:
                        self.session.append(block)
                    for s in self.sinks:
                        _call(s, "block", block)
                    if block.k0 != expected_k:
                        rls.new_experiment()  # never regress across a gap
                    rls.update(block.u, block.y)
                    expected_k = block.k0 + len(block)
                    blocks.append(block)
                stats = self.transport.last_stats
                partial = None
                record = self._record(e, blocks, stats)
                self.records.append(record)
                if self.session is not None:
                    self.session.experiment_end(stats)
                rls_theta = np.array(rls.theta, dtype=float)
                pending.append((record, rls_theta if np.isfinite(rls_theta).all() else None))
                if (self.realtime or len(pending) >= FIT_BATCH_MAX
                        or time.monotonic() - last_delivery >= FIT_BATCH_SECONDS):
                    self._deliver(pending, welford)
                    pending = []
                    last_delivery = time.monotonic()
            self._deliver(pending, welford)
            self.transport.zero_output()
        except BaseException as exc:
            self._abort(exc, partial)
            raise
        t = time.perf_counter()
        result = analyse(
            [(r.experiment_id, r.pieces_kt, r.stats.gaps) for r in self.records],
            fit, ex.sample_period, true_model=self.true_model, paper=cfg.report.paper,
            motor=self.motor,
        )
        self.fit_seconds += time.perf_counter() - t
        result.transport = info.transport
        self.result = result
        for s in self.sinks:
            _call(s, "finish", result)
        return result

    def _abort(self, exc: BaseException, partial: ExperimentStats | None) -> None:
        try:
            self.transport.zero_output()
        except TransportError:
            pass
        if isinstance(exc, KeyboardInterrupt):
            reason = "interrupted (Ctrl+C)"
        else:
            reason = str(exc) or type(exc).__name__
        if partial is not None and self.session is not None:
            self.session.experiment_end(partial)
        for s in self.sinks:
            try:
                _call(s, "abort", reason, partial)
            except Exception:  # noqa: BLE001 - an abort must reach every sink
                pass
        self.abort_reason = reason

    def _record(self, e: int, blocks: list[SampleBlock],
                stats: ExperimentStats) -> ExperimentRecord:
        if blocks:
            k = np.concatenate([np.arange(b.k0, b.k0 + len(b)) for b in blocks])
            t = np.concatenate([b.t for b in blocks])
            u = np.concatenate([b.u for b in blocks])
            y = np.concatenate([b.y for b in blocks])
        else:
            k = np.zeros(0, dtype=np.int64)
            t = u = y = np.zeros(0)
        return ExperimentRecord(e, stats, k, t, u, y)

    def _deliver(self, pending: list[tuple[ExperimentRecord, np.ndarray | None]],
                 welford: _Welford) -> None:
        """Fit the experiments that ended since the last delivery, then tell the sinks.

        In real time that is every experiment as it ends; when the transport runs faster
        than the wall clock, experiments are fitted together (one batched call) every
        :data:`FIT_BATCH_SECONDS`, which is what a person watching can see anyway.
        """
        if not pending:
            return
        fit = self.config.fit
        dt = self.config.experiment.sample_period
        tfit = time.perf_counter()
        min_len = max(fit.na, fit.nb + fit.nk - 1) + fit.na + fit.nb
        pieces = [pieces_to_experiments(r.pieces_kt, dt, min_len) for r, _ in pending]
        single = [i for i, ps in enumerate(pieces) if len(ps) == 1]
        if single:
            batch = ident.fit_each([pieces[i][0] for i in single], method="arx", na=fit.na,
                                   nb=fit.nb, nk=fit.nk)
            for j, i in enumerate(single):
                if batch.ok[j]:
                    pending[i][0].model = batch[j]
                else:
                    pending[i][0].error = batch.failures.get(j, "fit failed")
        for i, ps in enumerate(pieces):
            record = pending[i][0]
            if not ps:
                record.error = "too few contiguous samples to fit"
            elif len(ps) > 1:
                try:
                    record.model = ident.fit(ps, method="arx", na=fit.na, nb=fit.nb, nk=fit.nk)
                except (ValueError, RuntimeError, np.linalg.LinAlgError) as err:
                    record.error = str(err)
        self.fit_seconds += time.perf_counter() - tfit
        for record, rls_theta in pending:
            if record.model is not None:
                welford.add(record.model.theta)
            live = LiveEstimate(welford.n, welford.mean.copy(), welford.std, rls_theta)
            for s in self.sinks:
                _call(s, "experiment_end", record, live)


# -- analysis ----------------------------------------------------------------------------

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
    not_at_rest: list[dict[str, Any]] = field(default_factory=list)
    """Experiments whose first sample shows the motor still turning (see :data:`REST_TOLERANCE`)."""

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
        }
        if self.true is not None:
            out["true"] = {k: v for k, v in self.true.items() if k != "model"}
        return out


def _num(x: float) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x


REST_TOLERANCE = 0.02
"""An experiment whose first speed sample exceeds this share of its peak speed, and five
times the measurement noise, did not start from rest; IV, SRIV and OE simulate every record
from rest, so such records bias them."""


def _start_speeds(experiments: Sequence[tuple[int, list, int]],
                  noise_std: float) -> list[dict[str, Any]]:
    out = []
    for e, pieces, _ in experiments:
        if not pieces or len(pieces[0][0]) == 0 or pieces[0][0][0] != 0:
            continue
        peak = max(float(np.max(np.abs(p[3]))) for p in pieces if len(p[3]))
        y0 = float(pieces[0][3][0])
        if peak > 0 and abs(y0) > max(REST_TOLERANCE * peak, 5.0 * noise_std):
            out.append({"experiment": int(e), "start_speed": y0, "share_of_peak": abs(y0) / peak})
    return out


def analyse(experiments: Sequence[tuple[int, list, int]], fit: FitConfig, dt: float,
            true_model: tuple | None = None, paper: bool = False,
            motor: Any = None) -> StudyResult:
    """Fit a study from its recorded experiments.

    Parameters
    ----------
    experiments : sequence of (experiment_id, pieces, gaps)
        ``pieces`` are ``(k, t, u, y)`` arrays of consecutive samples.
    fit : FitConfig
        Orders and pooled methods.
    dt : float
        Sample period, s.
    true_model : (theta, na, nb, nk), optional
        The true model (simulated rigs): adds ``true`` and errors against it.
    paper : bool
        Also fit noise-free data of the true model (the paper's eq. 14).
    motor : DCMotor, optional
        The continuous motor, for its step response (the paper's Figure 4).

    Returns
    -------
    StudyResult
    """
    na, nb, nk = fit.na, fit.nb, fit.nk
    min_len = max(na, nb + nk - 1) + na + nb
    ids, per_exp, gaps, n_samples = [], [], [], []
    for e, pieces, g in experiments:
        ids.append(int(e))
        per_exp.append(pieces_to_experiments(pieces, dt, min_len))
        gaps.append(int(g))
        n_samples.append(int(sum(len(p[0]) for p in pieces)))
    p = na + nb
    thetas = np.full((len(ids), p), np.nan)
    ok = np.zeros(len(ids), dtype=bool)
    failures: dict[str, str] = {}
    # contiguous experiments in one batched call; gapped ones pooled over their pieces
    single = [i for i, ps in enumerate(per_exp) if len(ps) == 1]
    if single:
        batch = ident.fit_each([per_exp[i][0] for i in single], method="arx", na=na, nb=nb,
                               nk=nk)
        thetas[single] = batch.theta
        ok[single] = batch.ok
        for j, why in batch.failures.items():
            failures[f"experiment {ids[single[j]]}"] = why
    for i, ps in enumerate(per_exp):
        if len(ps) == 1:
            continue
        if not ps:
            failures[f"experiment {ids[i]}"] = "too few contiguous samples to fit"
            continue
        try:
            thetas[i] = ident.fit(ps, method="arx", na=na, nb=nb, nk=nk).theta
            ok[i] = True
        except (ValueError, RuntimeError, np.linalg.LinAlgError) as err:
            failures[f"experiment {ids[i]}"] = str(err)
    result = StudyResult(dt, na, nb, nk, list(fit.methods), ids, thetas, ok, gaps, n_samples,
                         failures=failures, paper=paper)
    all_pieces = [x for ps in per_exp for x in ps]
    if len(all_pieces):
        result.step_samples = max(len(all_pieces[0].u), 2)
    true = None
    if true_model is not None:
        theta0, tna, tnb, tnk = true_model
        true = ident.Model(np.asarray(theta0, dtype=float), int(tna), int(tnb), int(tnk), dt,
                           method="true")
        result.true = {"theta": np.asarray(theta0, dtype=float).tolist(), "na": int(tna),
                       "nb": int(tnb), "nk": int(tnk), "model": true,
                       "static_gain": _num(true.static_gain),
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
    if motor is not None:
        n = result.step_samples
        result.continuous_step = motor.step_response((n - 1) * dt, points=20 * (n - 1) + 1)
    if all_pieces:
        result.metrics = _metrics(result, all_pieces, true)
        result.crb = _crb(result, all_pieces, true)
    result.not_at_rest = _start_speeds(experiments, _noise_std(result))
    return result


def _noise_std(result: StudyResult) -> float:
    """Measurement noise of the study: the residual spread of its best pooled fit (0 if none)."""
    for name in ("oe", "sriv", "iv", "arx"):
        m = result.models.get(name)
        if m is not None and np.isfinite(m.noise_variance):
            return math.sqrt(max(float(m.noise_variance), 0.0))
    return 0.0


def _by_length(data: list) -> list[tuple[np.ndarray, np.ndarray]]:
    """Pieces grouped by length as 2-D (pieces × samples) ``u`` and ``y``, for batched filters."""
    groups: dict[int, list] = {}
    for e in data:
        groups.setdefault(len(e.u), []).append(e)
    return [(np.array([e.u for e in g]), np.array([e.y for e in g])) for g in groups.values()]


def _metrics(result: StudyResult, data: list, true: Any) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    models = dict(result.models)
    if true is not None:
        models = {"true": true, **models}
    groups = [ident.Experiment(u, y, data[0].dt) for u, y in _by_length(data)]
    y_all = np.concatenate([g.y.ravel() for g in groups])
    n_step = result.step_samples
    y_true_step = true.step_response(n_step) if true is not None else None
    for name, m in models.items():
        if name == "noise_free":
            continue
        row: dict[str, Any] = {}
        try:
            row["rmse_prediction"] = _num(metrics.rmse_prediction(m, groups))
            row["rmse_simulation"] = _num(metrics.rmse_simulation(m, groups))
            y_sim = np.concatenate([m.simulate(g.u).ravel() for g in groups])
            row["fit_percent"] = _num(metrics.fit_percent(y_all, y_sim))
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
