"""The runner: repeat experiments on a transport, fan the blocks out to sinks, fit as it goes.

:class:`Runner` takes any :class:`~motorid.transport.base.Transport` and uses only its public
API (``open``/``run``/``zero_output``/``last_stats``/``true_model``). For each experiment it
sends an :class:`~motorid.transport.base.ExperimentRequest`, passes every
:class:`~motorid.transport.base.SampleBlock` to its sinks (:class:`~motorid.sink.Sink`: the
session writer, the Rerun recording, the progress bar …) and to the live recursive estimate,
and when the experiment ends fits it once (:func:`motorid.analysis.fit_records`) and updates
the running mean of the estimates (the paper's method). When the transport runs faster than
the wall clock, the experiments that ended within the last 0.2 s are fitted together in one
batched call before the sinks hear of them. At the end :func:`motorid.analysis.analyse` fits
the pooled estimators on the same records, reusing their per-experiment fits.

The motor current is recorded whenever the device has a current channel (its INFO says
so) and ``[experiment] current`` is not ``false``; ``RunContext.channels`` then holds
``"i"`` and every record carries ``i``.

Data flows one way: transport → runner → sinks; nothing a sink does reaches back.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from motorid import ident
from motorid.analysis import StudyResult, analyse, fit_records, param_names
from motorid.config import Config
from motorid.signals import Excitation
from motorid.sink import ExperimentRecord, LiveEstimate, RunContext, Sink
from motorid.speed_loop import SpeedLoopGains
from motorid.transport.base import (
    ExperimentRequest,
    ExperimentStats,
    SampleBlock,
    Transport,
    TransportError,
)

__all__ = ["Runner", "ClosedLoopPlan", "VoltageLimitExceeded", "FIT_BATCH_SECONDS", "FIT_BATCH_MAX"]

FIT_BATCH_SECONDS = 0.2
FIT_BATCH_MAX = 512
"""Faster than real time, per-experiment fits are batched at most this often / this many."""


@dataclass(frozen=True)
class ClosedLoopPlan:
    """A closed-loop study: the setpoint the device generates (rad/s) and the gains of
    its PI speed loop, within ``voltage_limit`` V."""

    setpoint: Excitation
    gains: SpeedLoopGains
    voltage_limit: float


class VoltageLimitExceeded(RuntimeError):
    """A device reported an applied voltage above the configured limit."""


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


class Runner:
    """Run a study: ``config.experiment.experiments`` experiments on ``transport``.

    Parameters
    ----------
    transport : Transport
        Any transport (opened here if it is not yet).
    config : Config
        The study.
    sinks : sequence of Sink
        Every consumer of the run, called in this order (see :mod:`motorid.sink`).
    rls_forgetting : float
        Forgetting factor of the live recursive estimate.
    closed_loop : ClosedLoopPlan, optional
        Run every experiment in closed loop: the device's PI speed loop with these gains,
        following this setpoint (instead of the config's excitation).

    Notes
    -----
    Whether samples arrive at wall-clock pace comes from the device: a transport that runs
    on a virtual clock says so in ``DeviceInfo.extra["virtual_time"]`` (the runner then does
    not wait for the rest between experiments, and sinks batch their output). The true
    model, when the device knows it (a simulated rig), comes from
    :meth:`Transport.true_model`.
    """

    def __init__(self, transport: Transport, config: Config, sinks: Sequence[Sink] = (),
                 rls_forgetting: float = 1.0, closed_loop: ClosedLoopPlan | None = None
                 ) -> None:
        self.transport = transport
        self.closed_loop = closed_loop
        self.config = config
        self.sinks = list(sinks)
        self.rls_forgetting = rls_forgetting
        self.records: list[ExperimentRecord] = []
        self.result: StudyResult | None = None
        self.abort_reason: str | None = None
        self.fit_seconds = 0.0
        self._welford: _Welford | None = None

    def run(self) -> StudyResult:
        """Run every experiment, then fit; return the :class:`~motorid.analysis.StudyResult`.

        On Ctrl+C or a transport error the output is zeroed, the experiments that ended are
        delivered, the sinks are told the run was aborted (the session keeps every sample so
        far), and the exception propagates.
        """
        cfg = self.config
        ex, fit = cfg.experiment, cfg.fit
        info = self.transport.open()
        virtual = bool(info.extra.get("virtual_time"))
        true_model = self.transport.true_model(ex.sample_period)
        current = ex.current and info.supports("current")
        ctx = RunContext(info, cfg, ex.sample_period, param_names(fit.na, fit.nb),
                         list(fit.methods), max(fit.na, fit.nb + fit.nk - 1), true_model,
                         realtime=not virtual,
                         channels=(("i",) if current else ()) + (("r",) if self.closed_loop
                                                                  else ()))
        self._welford = _Welford(fit.na + fit.nb)
        rls = ident.RecursiveLeastSquares(fit.na, fit.nb, fit.nk, forgetting=self.rls_forgetting)
        running: int | None = None  # the experiment in progress, for an abort's counts
        pending: list[tuple[ExperimentRecord, np.ndarray | None]] = []
        last_delivery = time.monotonic()
        try:
            for s in self.sinks:
                s.start(ctx)
            for e in range(ex.experiments):
                if e > 0 and ex.rest > 0 and not virtual:
                    self.transport.zero_output()
                    time.sleep(ex.rest)
                request = self._request(e, current)
                blocks: list[SampleBlock] = []
                rls.new_experiment()
                expected_k = 0
                running = e
                for block in self.transport.run(request):
                    self._check_limit(e, block)
                    for s in self.sinks:
                        s.block(block)
                    if block.k0 != expected_k:
                        rls.new_experiment()  # never regress across a gap
                    rls.update(block.u, block.y)
                    expected_k = block.k0 + len(block)
                    blocks.append(block)
                running = None
                record = ExperimentRecord.from_blocks(e, blocks, self.transport.last_stats)
                if not current:
                    record.i = None  # not asked for ([experiment] current, --no-current)
                self.records.append(record)
                rls_theta = np.array(rls.theta, dtype=float)
                pending.append((record, rls_theta if np.isfinite(rls_theta).all() else None))
                if (ctx.realtime or len(pending) >= FIT_BATCH_MAX
                        or time.monotonic() - last_delivery >= FIT_BATCH_SECONDS):
                    self._deliver(pending)
                    pending = []
                    last_delivery = time.monotonic()
            self._deliver(pending)
            pending = []
            self.transport.zero_output()
        except BaseException as exc:
            stats = self.transport.last_stats
            partial = (stats if running is not None and stats is not None
                       and stats.experiment_id == running else None)
            self._abort(exc, partial, pending)
            raise
        t = time.perf_counter()
        result = analyse(self.records, fit, ex.sample_period, true_model=true_model,
                         paper=cfg.report.paper)
        self.fit_seconds += time.perf_counter() - t
        result.transport = info.transport
        self.result = result
        for s in self.sinks:
            s.finish(result)
        return result

    def _request(self, e: int, current: bool) -> ExperimentRequest:
        ex = self.config.experiment
        plan = self.closed_loop
        if plan is None:
            return ExperimentRequest(e, ex.sample_period, ex.samples, self.config.excitation,
                                     ex.voltage_limit, ex.block_size, current=current)
        # block_size 0: the transport fits the block to the wider rows (setpoint column)
        return ExperimentRequest(e, ex.sample_period, ex.samples, plan.setpoint,
                                 min(plan.voltage_limit, ex.voltage_limit), 0,
                                 current=current, mode="closed_loop", controller=plan.gains)

    def _check_limit(self, e: int, block: SampleBlock) -> None:
        limit = self.config.experiment.voltage_limit
        if len(block) and np.max(np.abs(block.u)) > limit * (1 + 1e-9):
            raise VoltageLimitExceeded(
                f"experiment {e}: the device applied {np.max(np.abs(block.u)):g} V, "
                f"above the voltage limit {limit:g} V; stopping")

    def _abort(self, exc: BaseException, partial: ExperimentStats | None,
               pending: list[tuple[ExperimentRecord, np.ndarray | None]]) -> None:
        try:
            self.transport.zero_output()
        except TransportError:
            pass
        if isinstance(exc, KeyboardInterrupt):
            reason = "interrupted (Ctrl+C)"
        else:
            reason = str(exc) or type(exc).__name__
        try:  # experiments that ended are counted and fitted like any other
            self._deliver(pending)
        except Exception:  # noqa: BLE001 - the abort must still reach every sink
            pass
        for s in self.sinks:
            try:
                s.abort(reason, partial)
            except Exception:  # noqa: BLE001 - an abort must reach every sink
                pass
        self.abort_reason = reason

    def _deliver(self, pending: list[tuple[ExperimentRecord, np.ndarray | None]]) -> None:
        """Fit the experiments that ended since the last delivery, then tell the sinks.

        In real time that is every experiment as it ends; when the transport runs faster
        than the wall clock, experiments are fitted together (one batched call) every
        :data:`FIT_BATCH_SECONDS`, which is what a person watching can see anyway.
        """
        if not pending:
            return
        tfit = time.perf_counter()
        fit_records([r for r, _ in pending], self.config.fit,
                    self.config.experiment.sample_period)
        self.fit_seconds += time.perf_counter() - tfit
        welford = self._welford
        assert welford is not None
        for record, rls_theta in pending:
            if record.model is not None:
                welford.add(record.model.theta)
            live = LiveEstimate(welford.n, welford.mean.copy(), welford.std, rls_theta)
            for s in self.sinks:
                s.experiment_end(record, live)
        pending.clear()
