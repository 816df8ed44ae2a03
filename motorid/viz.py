"""Rerun recording of a session: a runner sink that logs by columns, and its blueprint.

One :class:`rerun.RecordingStream` per session (a fresh recording id), always writing
``recording.rrd``; optionally also a spawned viewer (``viewer=True``, only where there is a
display) or a running viewer (``connect=URL``). Everything is sent with ``send_columns``:
per block while an experiment runs, the estimates in batches, the model views at the end.

Entities (signal first, then experiment, so one view overlays all experiments)::

    u/exp0003, y/exp0003            input (V) and speed (rad/s) of experiment 3 (the first
                                    OVERLAY_LIMIT experiments)
    i/exp0003                       the motor current (A), when the run records it
    u/session/exp0003, y/session/exp0003   every sample of experiment 3 on the device
                                    clock (one series per experiment: no line across a rest);
                                    i/session/exp0003 the current's
    theta/<p>/{experiment,mean,rls,true}        live: each experiment's LS, the running
                                                mean (the paper), recursive LS, the truth
    theta/<p>/<method>, theta/<p>/<method>_band/{upper,lower}, theta/<p>/crb/{upper,lower}
                                    at the end: every estimator pooled over the first n
                                    experiments, its ± band, the Cramér–Rao band
    y_model/exp0003, residual/exp0003   the featured estimate simulated on experiment 3's
                                    input, and the simulation error (MODEL_VIEW_EXPERIMENTS)
    y_physical/exp0003, i_physical/exp0003   the physical model's speed and current
                                    simulated from the input (a linear model has no current)
    step/{true,continuous,mean,arx,iv,sriv,oe,...}   unit-step responses (paper Fig. 4–5)

Rerun 0.41 plots every view against the one active timeline, so every view is on one:
``t`` (s) is the time since the experiment's start for the experiment views and since
the step for the step responses, and the device clock for the session and the estimates
(an estimate is placed at the end of the last experiment it pools). The estimates are
also on the ``experiment`` sequence. Each view fixes its own x range, so all of them
show their data when the recording opens. Colours are :mod:`motorid.colors`' (the
PNGs' too). :func:`update_model_views` rewrites a recording's model views after a re-fit.
"""

from __future__ import annotations

import os
import socket
import sys
import time
import uuid
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np

from motorid.colors import EXPERIMENT_CYCLE, rgb
from motorid.sink import SinkBase

__all__ = ["RerunSink", "default_blueprint", "log_model_views", "update_model_views",
           "write_characterization_recording",
           "OVERLAY_LIMIT", "MODEL_VIEW_EXPERIMENTS", "TIMELINE", "ViewerUnreachable",
           "has_display", "probe_viewer", "rerun_executable"]

OVERLAY_LIMIT = 50
"""Experiments logged as their own ``u/expNNNN`` series; all samples go to ``*/session``.

More than a few dozen overlaid curves are unreadable, and each series costs one
``send_columns`` call (about 0.15 ms) per block: ``docs/performance.md`` has the numbers."""

_SESSION_BUFFER = 20000
_FLUSH_SECONDS = 1.0


class ViewerUnreachable(RuntimeError):
    """``--connect`` names a viewer that does not answer."""


def rerun_executable() -> list[str]:
    """The command that starts the Rerun viewer/server binary shipped with rerun-sdk."""
    import shutil

    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).with_name("rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return [str(binary)]
    except ImportError:
        pass
    exe = shutil.which("rerun")
    return [exe] if exe else [sys.executable, "-m", "rerun"]


def has_display() -> bool:
    """True when a native viewer window can be opened here."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def probe_viewer(url: str, timeout: float = 1.0) -> None:
    """Raise :class:`ViewerUnreachable` unless something listens at the gRPC ``url``."""
    parsed = urlparse(url)
    host, port = parsed.hostname, parsed.port
    if not host or not port:
        raise ViewerUnreachable(f"--connect {url!r} is not a viewer address; use e.g. "
                                "rerun+http://127.0.0.1:9876/proxy")
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as e:
        raise ViewerUnreachable(f"no Rerun viewer answers at {url} ({e.strerror or e}); start "
                                "one with `rerun` or drop --connect") from None


_SCALARS_DESCRIPTOR: Any = None


def _scalars(values: np.ndarray) -> Any:
    """``Scalars`` column of one value per row (``rr.Scalars.columns`` without its overhead)."""
    import rerun as rr

    global _SCALARS_DESCRIPTOR
    if _SCALARS_DESCRIPTOR is None:
        _SCALARS_DESCRIPTOR = next(iter(rr.Scalars.columns(scalars=np.zeros(1)))).descriptor
    values = np.ascontiguousarray(values, dtype=np.float64)
    return [rr.ComponentColumn(_SCALARS_DESCRIPTOR, rr.components.ScalarBatch(values),
                               lengths=np.ones(len(values), dtype=np.int32))]


def _td(seconds: np.ndarray) -> np.ndarray:
    """Seconds → ``timedelta64[ns]`` (exact to the nanosecond, never truncated)."""
    return np.rint(np.asarray(seconds, dtype=float) * 1e9).astype("int64").astype(
        "timedelta64[ns]")


TIMELINE = "t"
"""The timeline every view plots against (see the module docstring)."""

MODEL_VIEW_EXPERIMENTS = 4
"""Experiments the "model vs measurement" tab pairs with their model output."""


def _range(lo: float, hi: float) -> Any:
    import rerun.blueprint as rrb

    hi = hi if hi > lo else lo + 1.0
    return rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=lo),
                                                 end=rrb.TimeRangeBoundary.absolute(seconds=hi)))


def default_blueprint(param_names: list[str], methods: list[str], *,
                      experiment_seconds: float = 3.2, session: tuple[float, float] = (0.0, 1.0),
                      step_seconds: float | None = None,
                      model_experiments: list[int] | None = None,
                      current: bool = False) -> Any:
    """The views a session opens with (stored inside the ``.rrd``).

    Parameters
    ----------
    param_names, methods : list of str
        The parameters (one estimates view each) and the pooled estimators.
    experiment_seconds : float
        Duration of one experiment: the x range of the experiment views.
    session : (float, float)
        Device-clock span of the session: the x range of the session and estimates views.
    step_seconds : float, optional
        x range of the step responses (default: one experiment).
    model_experiments : list of int, optional
        Experiments the "model vs measurement" tab shows (default: the first few).
    current : bool
        The session records the motor current: a current view beside u and y (and the
        physical model's current over the measured one).
    """
    import rerun.blueprint as rrb

    exp_x = _range(0.0, experiment_seconds)
    ses_x = _range(*session)
    no_legend = rrb.PlotLegend(visible=False)
    corner = rrb.PlotLegend(corner="RightBottom")
    current_views = [rrb.TimeSeriesView(origin="i", name="current i (A) of each experiment",
                                        axis_x=exp_x, plot_legend=no_legend,
                                        contents=["+ /i/**", "- /i/session/**"])
                     ] if current else []
    experiments = rrb.Vertical(
        rrb.TimeSeriesView(origin="u", name="input u (V) of each experiment", axis_x=exp_x,
                           plot_legend=no_legend, contents=["+ /u/**", "- /u/session/**"]),
        rrb.TimeSeriesView(origin="y", name="speed y (rad/s) of each experiment, x: time since "
                           "its start (s)", axis_x=exp_x, plot_legend=no_legend,
                           contents=["+ /y/**", "- /y/session/**"]),
        *current_views,
        name="experiments",
    )
    chosen = model_experiments if model_experiments is not None else list(
        range(MODEL_VIEW_EXPERIMENTS))
    pairs = [f"+ /{what}/exp{e:04d}" for e in chosen
             for what in ("y", "y_model", "y_physical")]
    current_pairs = [f"+ /{what}/exp{e:04d}" for e in chosen for what in ("i", "i_physical")]
    model = rrb.Vertical(
        rrb.TimeSeriesView(name="model (line) vs measurement (dots), rad/s; one colour per "
                           "experiment", contents=pairs or ["+ /y_model/**"], axis_x=exp_x,
                           plot_legend=corner),
        *([rrb.TimeSeriesView(name="current: physical model (line) vs measurement (dots), A",
                              contents=current_pairs or ["+ /i_physical/**"], axis_x=exp_x,
                              plot_legend=corner)] if current else []),
        rrb.TimeSeriesView(name="simulation error y − model (rad/s)", axis_x=exp_x,
                           contents=[f"+ /residual/exp{e:04d}" for e in chosen]
                           or ["+ /residual/**"], plot_legend=no_legend),
        name="model vs measurement",
    )
    estimates = rrb.Vertical(
        rrb.TextDocumentView(origin="estimates_key", name="colours"),
        rrb.Grid(*[rrb.TimeSeriesView(origin=f"theta/{p}", name=f"{p}: estimate after each "
                                      "experiment, x: device time (s)", axis_x=ses_x,
                                      plot_legend=no_legend)
                   for p in param_names]),
        row_shares=[1, 9],
        name="estimates",
    )
    step = rrb.TimeSeriesView(origin="step", name="unit-step response, speed per volt "
                              "((rad/s)/V), x: time since the step (s)",
                              axis_x=_range(0.0, step_seconds or experiment_seconds),
                              plot_legend=corner)
    session_tab = rrb.Vertical(
        rrb.TimeSeriesView(contents=["+ /u/session/**"], name="u (V), device time (s)",
                           axis_x=ses_x, plot_legend=no_legend),
        rrb.TimeSeriesView(contents=["+ /y/session/**"], name="y (rad/s), device time (s)",
                           axis_x=ses_x, plot_legend=no_legend),
        *([rrb.TimeSeriesView(contents=["+ /i/session/**"], name="i (A), device time (s)",
                              axis_x=ses_x, plot_legend=no_legend)] if current else []),
        name="session",
    )
    return rrb.Blueprint(
        rrb.Tabs(experiments, model, estimates, rrb.Vertical(step, name="step response"),
                 session_tab),
        rrb.TimePanel(timeline=TIMELINE, play_state="paused"),
    )


def _lines(rec: Any, entity: str, name: str, rgb_color: list[int], width: float = 1.5,
           step: bool = False) -> None:
    import rerun as rr

    kw = {"interpolation_mode": "StepAfter"} if step else {}
    rec.log(entity, rr.SeriesLines(names=[name], colors=[rgb_color], widths=[width], **kw),
            static=True)


def _points(rec: Any, entity: str, name: str, rgb_color: list[int], size: float = 2.0) -> None:
    import rerun as rr

    rec.log(entity, rr.SeriesPoints(names=[name], colors=[rgb_color], markers=["circle"],
                                    marker_sizes=[size]), static=True)


def _send(rec: Any, entity: str, t: np.ndarray, values: np.ndarray,
          sequence: np.ndarray | None = None) -> None:
    import rerun as rr

    ok = np.isfinite(values)
    if not ok.any():
        return
    idx = [rr.TimeColumn(TIMELINE, duration=_td(np.asarray(t)[ok]))]
    if sequence is not None:
        idx.append(rr.TimeColumn("experiment", sequence=np.asarray(sequence, dtype=np.int64)[ok]))
    rec.send_columns(entity, indexes=idx, columns=_scalars(np.asarray(values)[ok]))


def _session_span(ctx: Any) -> tuple[float, float]:
    ex = ctx.config.experiment
    return 0.0, ex.experiments * (ex.samples * ex.sample_period + ex.rest)


def _experiment_color(e: int) -> list[int]:
    return rgb(EXPERIMENT_CYCLE[e % len(EXPERIMENT_CYCLE)])


ESTIMATES_KEY = (
    "**blue** output error (OE, the default, ± σ thin) · **orange** IV · **pink** SRIV · "
    "**purple** pooled LS · **green** mean of LS (the paper) · **red** true ± √CRB · "
    "**grey dots** one experiment's LS · **olive** recursive LS (live). Estimators pooled "
    "over the first n experiments, placed at the end of the n-th; hover a line for its name."
)
"""The colour key of the estimates tab (the same colours as estimates.png)."""


def log_model_views(rec: Any, result: Any, records: list[Any], views: Any,
                    param_names: list[str]) -> list[int]:
    """Log what the fits show: running estimates, model outputs, step responses.

    Parameters
    ----------
    rec : rerun.RecordingStream
        The recording.
    result : StudyResult
        The fits.
    records : list of ExperimentRecord
        The experiments (their device times place the estimates on ``t``).
    views : StudyViews
        The running estimates (and the held-out validation).
    param_names : list of str
        ``a1 … b_nb``.

    Returns
    -------
    list of int
        The experiments paired with their model output.
    """
    import rerun as rr

    from motorid.report import featured_estimator

    end_time = {int(r.experiment_id): float(r.t[-1]) for r in records if len(r.t)}
    start_time = {int(r.experiment_id): float(r.t[0]) - int(r.k[0]) * result.dt
                  for r in records if len(r.t)}
    featured = featured_estimator(result)
    running = getattr(views, "running", None)
    if running is not None and len(running.n):
        t_end = np.array([end_time.get(int(e), np.nan) for e in running.experiment_ids])
        for j, p in enumerate(param_names):
            for name, est in running.theta.items():
                if name == "mean":
                    continue  # the live running mean is there already, at every experiment
                label = f"{p}, {result.label(name)}, first n"
                _lines(rec, f"theta/{p}/{name}", label, rgb(name),
                       2.5 if name == featured else 1.5)
                _send(rec, f"theta/{p}/{name}", t_end, est[:, j], running.experiment_ids)
                if name == featured:
                    sd = running.std[name][:, j]
                    for side, sign in (("upper", 1), ("lower", -1)):
                        _lines(rec, f"theta/{p}/{name}_band/{side}",
                               f"{p}, {name.upper()} {'+' if sign > 0 else '−'} σ",
                               rgb(name), 0.8)
                        _send(rec, f"theta/{p}/{name}_band/{side}", t_end, est[:, j] + sign * sd,
                              running.experiment_ids)
            if running.truth is not None and running.crb_std is not None:
                for side, sign in (("upper", 1), ("lower", -1)):
                    _lines(rec, f"theta/{p}/crb/{side}",
                           f"{p}, true {'+' if sign > 0 else '−'} √CRB", rgb("true"), 0.8)
                    _send(rec, f"theta/{p}/crb/{side}", t_end,
                          running.truth[j] + sign * running.crb_std[:, j], running.experiment_ids)
    rec.log("estimates_key", rr.TextDocument(ESTIMATES_KEY, media_type="text/markdown"),
            static=True)
    chosen: list[int] = []
    model = result.models.get(featured) if featured else None
    if model is not None:
        for r in records[:MODEL_VIEW_EXPERIMENTS]:
            e = int(r.experiment_id)
            t0 = start_time.get(e)
            if t0 is None:
                continue
            chosen.append(e)
            c = _experiment_color(e)
            _lines(rec, f"y_model/exp{e:04d}", f"model ({featured.upper()}), exp {e}", c, 2.0)
            _lines(rec, f"residual/exp{e:04d}", f"y − model, exp {e}", c, 1.2)
            for _k, tt, u, y in r.pieces_kt:
                ysim = model.simulate(u)
                _send(rec, f"y_model/exp{e:04d}", tt - t0, ysim)
                _send(rec, f"residual/exp{e:04d}", tt - t0, y - ysim)
    steps = result.step_responses()
    tt = steps.pop("t")
    for name, y in steps.items():
        _lines(rec, f"step/{name}", result.label(name), rgb(name),
               3.0 if name == featured else (2.2 if name == "true" else 1.5))
        _send(rec, f"step/{name}", tt, y)
    if result.continuous_step is not None:
        tc, yc = result.continuous_step
        _lines(rec, "step/continuous", result.label("continuous"), rgb("continuous"), 1.0)
        _send(rec, "step/continuous", tc, yc)
    log_physical(rec, result, records)
    return chosen


def log_physical(rec: Any, result: Any, records: list[Any]) -> None:
    """The physical model of a study, when there is one: its datasheet card (Markdown) at
    ``physical/card``, and at ``y_physical/expNNNN`` the speed it simulates from the input
    alone (friction and dead zone included) for the experiments the model views pair, to
    set against ``y/expNNNN``; where the record carries the current, the current it
    simulates at ``i_physical/expNNNN``, over ``i/expNNNN``."""
    import rerun as rr

    model = getattr(result, "physical", None)
    if model is None:
        return
    from motorid.datasheet import card_markdown

    rec.log("physical/card", rr.TextDocument(card_markdown(model), media_type="text/markdown"),
            static=True)
    for r in records[:MODEL_VIEW_EXPERIMENTS]:
        pieces = r.pieces_kt
        if not pieces or int(pieces[0][0][0]) != 0:   # simulated from rest: the first piece
            continue
        e = int(r.experiment_id)
        _k, tt, u, _y = pieces[0]
        _lines(rec, f"y_physical/exp{e:04d}", f"physical model, exp {e}", rgb("true"), 1.5)
        speed, current = model.simulate(np.asarray(u, dtype=float), current=True)
        _send(rec, f"y_physical/exp{e:04d}", tt - tt[0], speed)
        if getattr(r, "i", None) is not None:
            _lines(rec, f"i_physical/exp{e:04d}", f"physical model current, exp {e}",
                   rgb("true"), 1.5)
            _send(rec, f"i_physical/exp{e:04d}", tt - tt[0], current)


def _model_blueprint(result: Any, records: list[Any], chosen: list[int]) -> Any:
    times = [float(x) for r in records if len(r.t) for x in (r.t[0], r.t[-1])]
    session = (min(times), max(times)) if times else (0.0, 1.0)
    longest = max((len(r.t) for r in records), default=2)
    return default_blueprint(result.param_names, list(result.methods),
                             experiment_seconds=longest * result.dt, session=session,
                             step_seconds=(max(result.step_samples, 2) - 1) * result.dt,
                             model_experiments=chosen,
                             current=any(getattr(r, "i", None) is not None for r in records))


class RerunSink(SinkBase):
    """Runner :class:`~motorid.sink.Sink` writing the session's Rerun recording.

    Parameters
    ----------
    path : path
        The ``recording.rrd`` to write.
    viewer : bool
        Also spawn a native viewer (ignored with a note where there is no display).
    connect : str, optional
        Also stream to the viewer at this gRPC URL (probed first).
    overlay_limit : int
        Experiments logged as their own series (the rest only in ``*/session``).

    Attributes
    ----------
    views : StudyViews or None
        After :meth:`finish`: the running estimates and the held-out validation it logged
        (the report plots the same, without computing them again).
    """

    def __init__(self, path: str | Path, *, viewer: bool = False, connect: str | None = None,
                 overlay_limit: int = OVERLAY_LIMIT) -> None:
        self.path = Path(path)
        self.viewer = viewer
        self.connect = connect
        self.overlay_limit = overlay_limit
        self.notes: list[str] = []
        self.rec: Any = None
        self.views: Any = None
        self.records: list[Any] = []
        self._session: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.current = False
        self._session_styled: set[int] = set()
        self._buffered = 0
        self._est_rows: list[tuple[int, float, np.ndarray, np.ndarray, np.ndarray | None]] = []
        self._last_flush = time.monotonic()
        self._t0: dict[int, float] = {}
        self.param_names: list[str] = []
        self.logging_seconds = 0.0

    # -- runner sink API ---------------------------------------------------------------------
    def start(self, ctx: Any) -> None:
        """Open the recording and its sinks; log static styling."""
        import rerun as rr

        t = time.perf_counter()
        self.ctx = ctx
        self.param_names = list(ctx.param_names)
        self.rec = rr.RecordingStream("motorid", recording_id=uuid.uuid4())
        ex = ctx.config.experiment
        self.current = "i" in getattr(ctx, "channels", ())
        bp = default_blueprint(self.param_names, list(ctx.methods),
                               experiment_seconds=ex.samples * ex.sample_period,
                               session=_session_span(ctx), current=self.current)
        from motorid.safefile import claim

        sinks: list[Any] = [rr.FileSink(str(claim(self.path)))]
        if self.connect:
            probe_viewer(self.connect)
            sinks.append(rr.GrpcSink(self.connect))
        if self.viewer:
            if has_display():
                self.rec.spawn(connect=False)
                sinks.append(rr.GrpcSink("rerun+http://127.0.0.1:9876/proxy"))
            else:
                self.notes.append("no display here: the viewer was not opened; open the "
                                  "recording later with `motorid view SESSION`")
        self.rec.set_sinks(*sinks, default_blueprint=bp)
        for p in self.param_names:
            _points(self.rec, f"theta/{p}/experiment", f"{p}, one experiment's LS",
                    rgb("experiment"), 1.5)
            _lines(self.rec, f"theta/{p}/mean", f"{p}, mean of LS (paper)", rgb("mean"), 2.0)
            _lines(self.rec, f"theta/{p}/rls", f"{p}, recursive LS (live)", rgb("rls"), 1.2)
            _lines(self.rec, f"theta/{p}/true", f"{p}, true", rgb("true"), 1.5)
        self.logging_seconds += time.perf_counter() - t

    def block(self, block: Any) -> None:
        """Log one block: its experiment's series and the session series."""
        t = time.perf_counter()
        e = block.experiment_id
        if e not in self._t0:
            self._t0[e] = float(block.t[0]) - block.k0 * self.ctx.sample_period
            if e < self.overlay_limit:
                c = _experiment_color(e)
                _lines(self.rec, f"u/exp{e:04d}", f"u, exp {e}", c, 1.0, step=True)
                _points(self.rec, f"y/exp{e:04d}", f"y, exp {e}", c, 1.5)
                if self.current:
                    _points(self.rec, f"i/exp{e:04d}", f"i, exp {e}", c, 1.5)
        i = block.i if self.current and block.i is not None else np.full(len(block), np.nan)
        if e < self.overlay_limit:
            _send(self.rec, f"u/exp{e:04d}", block.t - self._t0[e], block.u)
            _send(self.rec, f"y/exp{e:04d}", block.t - self._t0[e], block.y)
            if self.current:
                _send(self.rec, f"i/exp{e:04d}", block.t - self._t0[e], i)
        self._session.append((e, block.t, block.u, block.y, i))
        self._buffered += len(block)
        if self._buffered >= _SESSION_BUFFER or self.ctx.realtime:
            self._send_session()
        self.logging_seconds += time.perf_counter() - t

    def experiment_end(self, record: Any, live: Any) -> None:
        """Log the estimates so far; break the session lines at the rest that follows."""
        t = time.perf_counter()
        self.records.append(record)
        theta = record.model.theta if record.model is not None else np.full(
            len(self.param_names), np.nan)
        t_end = float(record.t[-1]) if len(record.t) else np.nan
        self._est_rows.append((record.experiment_id, t_end, theta, live.mean.copy(),
                               None if live.rls is None else live.rls.copy()))
        if self.ctx.realtime:
            # a live viewer and a reader of the file see each experiment as it ends
            self._send_estimates()
            self._send_session()
            self.rec.flush()
        elif time.monotonic() - self._last_flush >= _FLUSH_SECONDS:
            self._send_estimates()
            self._send_session()
            self._last_flush = time.monotonic()
        self.logging_seconds += time.perf_counter() - t

    def finish(self, result: Any) -> None:
        """Log the model views (running estimates, model outputs, step) and close."""
        from motorid.analysis import study_views

        t = time.perf_counter()
        self._send_estimates()
        self._send_session()
        self.views = study_views(self.records, result)
        chosen = log_model_views(self.rec, result, self.records, self.views, self.param_names)
        self.rec.send_blueprint(_model_blueprint(result, self.records, chosen))
        self._close()
        self.logging_seconds += time.perf_counter() - t

    def abort(self, reason: str, partial: Any = None) -> None:
        """Send what is buffered and close the recording (the file stays readable)."""
        if self.rec is None:
            return
        try:
            self._send_estimates()
            self._send_session()
        finally:
            self._close()

    # -- internals ---------------------------------------------------------------------------
    def _close(self) -> None:
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()
            self.rec = None

    def _send_session(self) -> None:
        if not self._buffered:
            return
        by_exp: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]] = {}
        for e, t, u, y, i in self._session:
            by_exp.setdefault(e, []).append((t, u, y, i))
        for e, parts in by_exp.items():
            # one series per experiment: no line is drawn across the rest between two
            if e not in self._session_styled:
                self._session_styled.add(e)
                c = _experiment_color(e)
                _lines(self.rec, f"u/session/exp{e:04d}", f"u, exp {e}", c, 1.0, step=True)
                _lines(self.rec, f"y/session/exp{e:04d}", f"y, exp {e}", c, 1.0)
                if self.current:
                    _lines(self.rec, f"i/session/exp{e:04d}", f"i, exp {e}", c, 1.0)
            t = np.concatenate([x[0] for x in parts])
            _send(self.rec, f"u/session/exp{e:04d}", t, np.concatenate([x[1] for x in parts]))
            _send(self.rec, f"y/session/exp{e:04d}", t, np.concatenate([x[2] for x in parts]))
            if self.current:
                _send(self.rec, f"i/session/exp{e:04d}", t,
                      np.concatenate([x[3] for x in parts]))
        self._session.clear()
        self._buffered = 0

    def _send_estimates(self) -> None:
        if not self._est_rows:
            return
        seq = np.array([r[0] for r in self._est_rows], dtype=np.int64)
        t_end = np.array([r[1] for r in self._est_rows], dtype=float)
        theta = np.array([r[2] for r in self._est_rows], dtype=float)
        mean = np.array([r[3] for r in self._est_rows], dtype=float)
        has_rls = self._est_rows[-1][4] is not None
        rls = (np.array([r[4] if r[4] is not None else np.full(len(self.param_names), np.nan)
                         for r in self._est_rows]) if has_rls else None)
        true = self.ctx.true_theta
        ok_t = np.isfinite(t_end)
        for j, p in enumerate(self.param_names):
            series = {"experiment": theta[:, j], "mean": mean[:, j]}
            if rls is not None:
                series["rls"] = rls[:, j]
            if true is not None and j < len(true):
                series["true"] = np.full(len(seq), true[j])
            for what, values in series.items():
                _send(self.rec, f"theta/{p}/{what}", t_end[ok_t], values[ok_t], seq[ok_t])
        self._est_rows.clear()


def update_model_views(path: str | Path, result: Any, records: list[Any], views: Any) -> Path:
    """Rewrite a session's recording with the model views of a new fit.

    The measured samples (``u/*``, ``y/*``, ``i/*``) are copied from the recording as they are; the
    estimates (per experiment, running mean, recursive LS and every pooled estimator), the
    model outputs and the step responses are logged again from ``result``, and the
    blueprint is replaced. The new file is written beside the old one and renamed over it.
    """
    import rerun as rr

    from motorid import ident
    from motorid.safefile import replacing

    path = Path(path)
    reader = rr.chunk.RrdReader(path)
    with replacing(path) as tmp:
        _rewrite_model_views(rr, ident, reader, tmp, result, records, views)
    return path


def _rewrite_model_views(rr: Any, ident: Any, reader: Any, tmp: Path, result: Any,
                         records: list[Any], views: Any) -> None:
    rec = rr.RecordingStream("motorid", recording_id=uuid.uuid4())
    try:
        rec.save(str(tmp))
        rec.send_chunks(reader.stream().filter(content=["+ /u/**", "+ /y/**", "+ /i/**"]))
        names = result.param_names
        for p in names:
            _points(rec, f"theta/{p}/experiment", f"{p}, one experiment's LS", rgb("experiment"))
            _lines(rec, f"theta/{p}/mean", f"{p}, mean of LS (paper)", rgb("mean"), 2.0)
            _lines(rec, f"theta/{p}/rls", f"{p}, recursive LS", rgb("rls"), 1.2)
            _lines(rec, f"theta/{p}/true", f"{p}, true", rgb("true"), 1.5)
        rows = []
        rls = ident.RecursiveLeastSquares(result.na, result.nb, result.nk)
        ok_thetas = []
        for r, theta, ok in zip(records, result.thetas, result.ok, strict=False):
            if not len(r.t):
                continue
            for _k, _t, u, y in r.pieces_kt:
                rls.new_experiment()
                rls.update(u, y)
            if ok:
                ok_thetas.append(theta)
            mean = np.mean(ok_thetas, axis=0) if ok_thetas else np.full(len(names), np.nan)
            rows.append((int(r.experiment_id), float(r.t[-1]), theta, mean,
                         np.asarray(rls.theta, dtype=float)))
        if rows:
            seq = np.array([x[0] for x in rows])
            t_end = np.array([x[1] for x in rows])
            true = np.asarray(result.true["theta"]) if result.true is not None and len(
                result.true["theta"]) == len(names) else None
            for j, p in enumerate(names):
                series = {"experiment": np.array([x[2][j] for x in rows]),
                          "mean": np.array([x[3][j] for x in rows]),
                          "rls": np.array([x[4][j] for x in rows])}
                if true is not None:
                    series["true"] = np.full(len(rows), true[j])
                for what, values in series.items():
                    _send(rec, f"theta/{p}/{what}", t_end, values, seq)
        chosen = log_model_views(rec, result, records, views, names)
        rec.send_blueprint(_model_blueprint(result, records, chosen))
        rec.flush()
    finally:
        rec.disconnect()


def write_characterization_recording(path: str | Path, records: list[Any], model: Any,
                                     names: list[str]) -> Path:
    """The recording of ``motorid characterize``: for each experiment (``names[e]``) the
    measured u, y and i (``u/expNNNN``, ``y/expNNNN``, ``i/expNNNN``, dots) with the card's
    model simulated from the input (``y_physical/expNNNN``, ``i_physical/expNNNN``, lines),
    and the card at ``physical/card``; one view per signal, time since the experiment's
    start."""
    import rerun as rr
    import rerun.blueprint as rrb

    from motorid.datasheet import card_markdown
    from motorid.safefile import claim

    path = Path(path)
    rec = rr.RecordingStream("motorid", recording_id=uuid.uuid4())
    longest = max((float(r.t[-1] - r.t[0]) for r in records if len(r.t) > 1), default=1.0)
    x = _range(0.0, longest)
    corner = rrb.PlotLegend(corner="RightBottom")
    has_i = any(getattr(r, "i", None) is not None for r in records)
    views = [rrb.TimeSeriesView(origin="u", name="input u (V)", axis_x=x, plot_legend=corner),
             rrb.TimeSeriesView(name="speed (rad/s): measured (dots), the card's model (line)",
                                contents=["+ /y/**", "+ /y_physical/**"], axis_x=x,
                                plot_legend=corner)]
    if has_i:
        views.append(rrb.TimeSeriesView(
            name="current (A): measured (dots), the card's model (line)",
            contents=["+ /i/**", "+ /i_physical/**"], axis_x=x, plot_legend=corner))
    bp = rrb.Blueprint(rrb.Tabs(rrb.Vertical(*views, name="experiments"),
                                rrb.TextDocumentView(origin="physical/card", name="card")),
                       rrb.TimePanel(timeline=TIMELINE, play_state="paused"))
    try:
        rec.set_sinks(rr.FileSink(str(claim(path))), default_blueprint=bp)
        rec.log("physical/card", rr.TextDocument(card_markdown(model),
                                                 media_type="text/markdown"), static=True)
        for r in records:
            pieces = r.pieces_kt
            if not pieces:
                continue
            e = int(r.experiment_id)
            c = _experiment_color(e)
            name = names[e] if e < len(names) else f"exp {e}"
            k, tt, u, y = pieces[0]
            t = tt - tt[0]
            _lines(rec, f"u/exp{e:04d}", f"u, {name}", c, 1.0, step=True)
            _send(rec, f"u/exp{e:04d}", t, u)
            _points(rec, f"y/exp{e:04d}", f"y, {name}", c, 1.5)
            _send(rec, f"y/exp{e:04d}", t, y)
            i = getattr(r, "i", None)
            if i is not None:
                _points(rec, f"i/exp{e:04d}", f"i, {name}", c, 1.5)
                _send(rec, f"i/exp{e:04d}", t, np.asarray(i, dtype=float)[:len(k)])
            if int(k[0]) != 0:   # simulated from rest: only a record that starts there
                continue
            speed, current = model.simulate(np.asarray(u, dtype=float), current=True)
            _lines(rec, f"y_physical/exp{e:04d}", f"model, {name}", c, 1.5)
            _send(rec, f"y_physical/exp{e:04d}", t, speed)
            if i is not None:
                _lines(rec, f"i_physical/exp{e:04d}", f"model current, {name}", c, 1.5)
                _send(rec, f"i_physical/exp{e:04d}", t, current)
        rec.flush()
    finally:
        rec.disconnect()
    return path
