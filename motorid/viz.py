"""Rerun recording of a session: a runner sink that logs by columns, and its blueprint.

One :class:`rerun.RecordingStream` per session (a fresh recording id), always writing
``recording.rrd``; optionally also a spawned viewer (``viewer=True``, only where there is a
display) or a running viewer (``connect=URL``). Everything is sent with ``send_columns``:
per block while an experiment runs, and the parameter estimates in batches.

Entities (signal first, then experiment, so one view overlays all experiments)::

    u/exp0003, y/exp0003            input (V) and speed (rad/s) of experiment 3 (the first
                                    OVERLAY_LIMIT experiments)
    y_model/exp0003                 that experiment's fitted model simulated on its input
    residual/exp0003                one-step prediction error of that model
    u/session, y/session            every sample, one experiment after another
    theta/<name>/{experiment,mean,upper,lower,rls,true}   estimates converging
    step/{true,mean,arx,iv,sriv,oe,...}                    final step responses (paper Fig. 4–5)

Timelines: ``t_exp`` (time since the experiment's first sample: overlays experiments and
the step responses), ``time`` (device clock: the session one experiment after another) and
``experiment`` (the estimates converging).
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

from motorid.sink import SinkBase

__all__ = ["RerunSink", "default_blueprint", "OVERLAY_LIMIT", "ViewerUnreachable",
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


def default_blueprint(param_names: list[str], methods: list[str]) -> Any:
    """The views a session opens with (stored inside the ``.rrd``)."""
    import rerun.blueprint as rrb

    experiments = rrb.Vertical(
        rrb.TimeSeriesView(origin="u", name="input u (V), by experiment"),
        rrb.TimeSeriesView(origin="y", name="speed y (rad/s), by experiment"),
        name="experiments",
    )
    model = rrb.Vertical(
        rrb.TimeSeriesView(name="model vs measurement",
                           contents=["+ /y/**", "+ /y_model/**"]),
        rrb.TimeSeriesView(origin="residual", name="residuals (rad/s)"),
        name="model vs measurement",
    )
    estimates = rrb.Grid(
        *[rrb.TimeSeriesView(origin=f"theta/{p}", name=f"{p} over experiments")
          for p in param_names],
        name="estimates (timeline: experiment)",
    )
    step = rrb.TimeSeriesView(origin="step", name="step response: true vs estimated")
    session = rrb.Vertical(
        rrb.TimeSeriesView(contents=["+ /u/session"], name="u (V), device time"),
        rrb.TimeSeriesView(contents=["+ /y/session"], name="y (rad/s), device time"),
        name="session (timeline: time)",
    )
    return rrb.Blueprint(
        rrb.Tabs(experiments, model, estimates, step, session),
        rrb.TimePanel(timeline="t_exp"),
    )


def log_physical(rec: Any, result: Any) -> None:
    """The physical model of a run, when there is one: its datasheet card (Markdown) at
    ``physical/card`` and, at ``physical/speed`` on the ``t_exp`` timeline, the speed it
    simulates for the example experiment (from the input alone, friction and dead zone
    included), to set against ``y``."""
    import rerun as rr

    model = getattr(result, "physical", None)
    if model is None:
        return
    from motorid.datasheet import card_markdown

    rec.log("physical/card", rr.TextDocument(card_markdown(model),
                                             media_type=rr.MediaType.MARKDOWN), static=True)
    if result.example is not None and len(result.example[0]) > 1:
        t, u, _y = result.example
        rec.log("physical/speed", rr.SeriesLines(names=["physical model, simulated"],
                                                 colors=[[230, 120, 0]], widths=[1.5]),
                static=True)
        rec.send_columns("physical/speed",
                         indexes=[rr.TimeColumn("t_exp", duration=_td(np.asarray(t) - t[0]))],
                         columns=_scalars(model.simulate(np.asarray(u, dtype=float))))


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
    """

    def __init__(self, path: str | Path, *, viewer: bool = False, connect: str | None = None,
                 overlay_limit: int = OVERLAY_LIMIT) -> None:
        self.path = Path(path)
        self.viewer = viewer
        self.connect = connect
        self.overlay_limit = overlay_limit
        self.notes: list[str] = []
        self.rec: Any = None
        self._session_t: list[np.ndarray] = []
        self._session_u: list[np.ndarray] = []
        self._session_y: list[np.ndarray] = []
        self._buffered = 0
        self._est_rows: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]] = []
        self._last_flush = time.monotonic()
        self._t0: dict[int, float] = {}
        self.param_names: list[str] = []
        self.logging_seconds = 0.0

    # -- runner sink API ---------------------------------------------------------------------
    def start(self, ctx: Any) -> None:
        """Open the recording and its sinks; log static styling and the true parameters."""
        import rerun as rr

        t = time.perf_counter()
        self.ctx = ctx
        self.param_names = list(ctx.param_names)
        self.rec = rr.RecordingStream("motorid", recording_id=uuid.uuid4())
        bp = default_blueprint(self.param_names, list(ctx.methods))
        sinks: list[Any] = [rr.FileSink(str(self.path))]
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
            self.rec.log(f"theta/{p}/experiment", rr.SeriesPoints(names=[f"{p}, one experiment"],
                                                                   markers=["circle"],
                                                                   marker_sizes=[1.5]),
                         static=True)
            for what, name, color, width in (
                ("mean", f"{p}, mean of experiments (paper)", [0, 120, 255], 2.0),
                ("upper", f"{p}, mean + std", [150, 180, 255], 1.0),
                ("lower", f"{p}, mean − std", [150, 180, 255], 1.0),
                ("rls", f"{p}, recursive LS (live)", [255, 140, 0], 1.5),
                ("true", f"{p}, true", [0, 170, 0], 1.5),
            ):
                self.rec.log(f"theta/{p}/{what}",
                             rr.SeriesLines(names=[name], colors=[color], widths=[width]),
                             static=True)
        self.logging_seconds += time.perf_counter() - t

    def block(self, block: Any) -> None:
        """Log one block: its experiment's series and the session series."""
        import rerun as rr

        t = time.perf_counter()
        e = block.experiment_id
        if e not in self._t0:
            self._t0[e] = float(block.t[0]) - block.k0 * self.ctx.sample_period
        if e < self.overlay_limit:
            idx = [rr.TimeColumn("t_exp", duration=_td(block.t - self._t0[e])),
                   rr.TimeColumn("time", duration=_td(block.t))]
            self.rec.send_columns(f"u/exp{e:04d}", indexes=idx,
                                  columns=_scalars(block.u))
            self.rec.send_columns(f"y/exp{e:04d}", indexes=idx,
                                  columns=_scalars(block.y))
        self._session_t.append(block.t)
        self._session_u.append(block.u)
        self._session_y.append(block.y)
        self._buffered += len(block)
        if self._buffered >= _SESSION_BUFFER or self.ctx.realtime:
            self._send_session()
        self.logging_seconds += time.perf_counter() - t

    def experiment_end(self, record: Any, live: Any) -> None:
        """Log the experiment's model output and residuals, and the estimates so far."""
        import rerun as rr

        t = time.perf_counter()
        e = record.experiment_id
        if record.model is not None and e < self.overlay_limit and len(record.k):
            t0 = self._t0.get(e, float(record.t[0]))
            for piece in record.pieces_kt:
                k, tt, u, y = piece
                if len(k) <= self.ctx.first_row:
                    continue
                ysim = record.model.simulate(u)
                ypred = record.model.predict(u, y)
                idx = [rr.TimeColumn("t_exp", duration=_td(tt - t0)),
                       rr.TimeColumn("time", duration=_td(tt))]
                self.rec.send_columns(f"y_model/exp{e:04d}", indexes=idx,
                                      columns=_scalars(ysim))
                r = self.ctx.first_row
                idx_r = [rr.TimeColumn("t_exp", duration=_td(tt[r:] - t0)),
                         rr.TimeColumn("time", duration=_td(tt[r:]))]
                self.rec.send_columns(f"residual/exp{e:04d}", indexes=idx_r,
                                      columns=_scalars((y - ypred)[r:]))
        theta = record.model.theta if record.model is not None else np.full(
            len(self.param_names), np.nan)
        self._est_rows.append((e, theta, live.mean.copy(), live.std.copy(),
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
        """Log the final step comparison and close the recording."""
        import rerun as rr

        t = time.perf_counter()
        self._send_estimates()
        self._send_session()
        steps = result.step_responses()
        tt = _td(steps["t"])
        colors = {"true": [0, 170, 0], "continuous": [120, 120, 120], "mean": [0, 120, 255],
                  "first": [0, 0, 0], "arx": [200, 0, 200], "iv": [255, 140, 0],
                  "sriv": [220, 40, 40], "oe": [0, 180, 180]}
        for name, y in steps.items():
            if name == "t":
                continue
            label = result.label(name)
            self.rec.log(f"step/{name}", rr.SeriesLines(names=[label],
                                                         colors=[colors.get(name, [90, 90, 90])],
                                                         widths=[2.0 if name == "true" else 1.5]),
                         static=True)
            self.rec.send_columns(f"step/{name}", indexes=[rr.TimeColumn("t_exp", duration=tt)],
                                  columns=_scalars(y))
        log_physical(self.rec, result)
        if result.continuous_step is not None:
            tc, yc = result.continuous_step
            self.rec.log("step/continuous", rr.SeriesLines(names=[result.label("continuous")],
                                                            colors=[colors["continuous"]],
                                                            widths=[1.0]), static=True)
            self.rec.send_columns("step/continuous",
                                  indexes=[rr.TimeColumn("t_exp", duration=_td(tc))],
                                  columns=_scalars(yc))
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
        import rerun as rr

        if not self._buffered:
            return
        t = np.concatenate(self._session_t)
        idx = [rr.TimeColumn("time", duration=_td(t))]
        self.rec.send_columns("u/session", indexes=idx,
                              columns=_scalars(np.concatenate(self._session_u)))
        self.rec.send_columns("y/session", indexes=idx,
                              columns=_scalars(np.concatenate(self._session_y)))
        self._session_t.clear()
        self._session_u.clear()
        self._session_y.clear()
        self._buffered = 0

    def _send_estimates(self) -> None:
        import rerun as rr

        if not self._est_rows:
            return
        seq = np.array([r[0] for r in self._est_rows], dtype=np.int64)
        theta = np.array([r[1] for r in self._est_rows], dtype=float)
        mean = np.array([r[2] for r in self._est_rows], dtype=float)
        std = np.array([r[3] for r in self._est_rows], dtype=float)
        has_rls = self._est_rows[-1][4] is not None
        rls = (np.array([r[4] if r[4] is not None else np.full(len(self.param_names), np.nan)
                         for r in self._est_rows]) if has_rls else None)
        idx = [rr.TimeColumn("experiment", sequence=seq)]
        true = self.ctx.true_theta
        for j, p in enumerate(self.param_names):
            series = {"experiment": theta[:, j], "mean": mean[:, j],
                      "upper": mean[:, j] + std[:, j], "lower": mean[:, j] - std[:, j]}
            if rls is not None:
                series["rls"] = rls[:, j]
            if true is not None and j < len(true):
                series["true"] = np.full(len(seq), true[j])
            for what, values in series.items():
                ok = np.isfinite(values)
                if not ok.any():
                    continue
                self.rec.send_columns(
                    f"theta/{p}/{what}",
                    indexes=[rr.TimeColumn("experiment", sequence=seq[ok])] if not ok.all()
                    else idx,
                    columns=_scalars(values[ok]))
        self._est_rows.clear()
