"""The monitor's Rerun recording: trends with confidence bands, the baseline, the statistics
against their thresholds, alarm markers, and the speed and voltage decimated to 10 Hz.

Entity paths: ``trend/<quantity>/{window,upper,lower,baseline}`` for the static gain, the
slowest time constant and the speed lost to friction (the band is ±2σ of the window's
estimate), ``physical/<R|L|K|J|b|Fc|u_dz>/{window,upper,lower,baseline}`` for the
physical parameters when the device measures the current (:mod:`motorid.monitor.physical`;
the band ±2σ of the window's estimate, the baseline the baseline session's),
``test/d2/{value,threshold}``, ``test/cusum/{value,threshold}``,
``alarms/{marker,log}``, ``signal/{u,y}``. Everything is sent by columns (one call per
window, never per sample), against the device-time timeline ``t``.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import numpy as np

from motorid.monitor.physical import PHYSICAL_NAMES, PHYSICAL_UNITS
from motorid.viz import TIMELINE, ViewerUnreachable, _lines, _points, _send, probe_viewer

__all__ = ["MonitorRecording", "QUANTITIES", "DECIMATE_SECONDS", "ViewerUnreachable"]

QUANTITIES = (("gain", "static gain", "rad/s per V"),
              ("tau", "slowest time constant", "s"),
              ("friction_speed", "speed lost to friction and dead zone", "rad/s"))

FLUSH_WINDOWS = 12
"""The recording is flushed to its file every this many windows (a minute at the defaults)."""

DECIMATE_SECONDS = 0.1
"""u and y are logged as their means over this long (the samples are in the chunks)."""

_BLUE, _GREY, _RED, _ORANGE = [31, 119, 180], [140, 140, 140], [214, 39, 40], [255, 127, 14]


PHYSICAL_TITLES = {"R": "armature resistance R", "L": "armature inductance L",
                   "K": "motor constant K", "J": "inertia J", "b": "viscous friction b",
                   "Fc": "Coulomb friction Fc", "u_dz": "driver dead zone u_dz"}


def _blueprint(physical: bool) -> Any:
    import rerun.blueprint as rrb

    trends = [rrb.TimeSeriesView(origin=f"trend/{q}", name=f"{title} ({unit})")
              for q, title, unit in QUANTITIES]
    tests = [rrb.TimeSeriesView(name="d² (window vs baseline)",
                                contents=["test/d2/**", "alarms/marker"]),
             rrb.TimeSeriesView(name="CUSUM of the baseline's residuals",
                                contents=["test/cusum/**", "alarms/marker"])]
    signals = rrb.TimeSeriesView(origin="signal", name="u (V) and y (rad/s), 10 Hz means")
    columns = [rrb.Vertical(*trends)]
    if physical:
        columns.append(rrb.Vertical(*(
            # seven small views: no legend on the data (the window dark blue, its ±2σ band
            # light blue, the baseline grey, as in the trends beside them)
            rrb.TimeSeriesView(origin=f"physical/{n}", name=f"{PHYSICAL_TITLES[n]} ({u})",
                               plot_legend=rrb.PlotLegend(visible=False))
            for n, u in zip(PHYSICAL_NAMES, PHYSICAL_UNITS, strict=True))))
    columns.append(rrb.Vertical(*tests, signals, rrb.TextLogView(origin="alarms")))
    return rrb.Blueprint(rrb.Horizontal(*columns), rrb.TimePanel(timeline=TIMELINE),
                         collapse_panels=True)


class MonitorRecording:
    """Writes the session's recording as one ``.rrd`` part per sample chunk (and feeds a
    viewer at ``connect``, when given).

    Part ``i`` is ``chunks/recording-<i>.rrd`` and holds what was logged while chunk ``i``
    (``chunks/samples-<i>.csv``) was written; every part is of one recording id, so the
    viewer merges them. A part is closed (its footer written) as the next opens, so memory
    stays bounded and a crash leaves every finished part readable. One stream writes all
    parts, each to a new file sink: a new stream per part, like a blueprint sent again,
    would leave two SDK threads and about 1 MB behind each time (Rerun 0.41).

    Parameters
    ----------
    session : MonitorSession
        The session being written: its folder, and its list of chunks (the part follows
        it: a new part opens at the first sample of each new chunk).
    connect : str, optional
        A viewer's gRPC URL (probed first: :class:`~motorid.viz.ViewerUnreachable`).
    physical : bool
        Lay out the physical parameters' trends (the baseline recorded the current).
    """

    def __init__(self, session: Any, connect: str | None = None,
                 physical: bool = False) -> None:
        import rerun as rr

        from motorid.monitor.record import CHUNKS_FOLDER

        self.folder = Path(session.path) / CHUNKS_FOLDER
        self._chunks: list[dict[str, Any]] = session.meta["monitor"]["chunks"]
        self._connect = connect
        if connect:
            probe_viewer(connect)
        self.physical = physical
        self.rec = rr.RecordingStream("motorid", recording_id=uuid.uuid4())
        self.parts: list[Path] = []
        self._sig: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._sig_n = 0
        self._windows = 0
        self._open_part()

    def _open_part(self) -> None:
        """Close the part being written (the new sink replaces it: its footer is written)
        and open the next, with the series' styles again. Only the first part holds the
        blueprint (``motorid view`` gives the viewer the blueprint for any part): each
        blueprint sent leaves two SDK threads and about 1 MB behind (Rerun 0.41)."""
        import rerun as rr

        from motorid.recording import part_name
        from motorid.safefile import claim

        path = claim(self.folder / part_name(len(self.parts)))
        sinks: list[Any] = [rr.FileSink(str(path))]
        if self._connect:
            sinks.append(rr.GrpcSink(self._connect))
        if self.parts:
            self.rec.flush()
            self.rec.set_sinks(*sinks)
        else:
            self.rec.set_sinks(*sinks, default_blueprint=_blueprint(self.physical))
        self.parts.append(path)
        self._style()

    def _style(self) -> None:
        for q, title, _ in QUANTITIES:
            _lines(self.rec, f"trend/{q}/window", f"{title}, window", _BLUE, 2.0)
            _lines(self.rec, f"trend/{q}/upper", "+2σ", _BLUE, 0.6)
            _lines(self.rec, f"trend/{q}/lower", "−2σ", _BLUE, 0.6)
            _lines(self.rec, f"trend/{q}/baseline", f"{title}, baseline", _GREY, 1.5)
        for n in PHYSICAL_NAMES if self.physical else ():
            _lines(self.rec, f"physical/{n}/window", f"{n}, window", _BLUE, 2.0)
            _lines(self.rec, f"physical/{n}/upper", "+2σ", _BLUE, 0.6)
            _lines(self.rec, f"physical/{n}/lower", "−2σ", _BLUE, 0.6)
            _lines(self.rec, f"physical/{n}/baseline", f"{n}, baseline", _GREY, 1.5)
        _lines(self.rec, "test/d2/value", "d²", _BLUE, 1.5)
        _lines(self.rec, "test/d2/threshold", "d² threshold", _RED, 1.0)
        _lines(self.rec, "test/cusum/value", "CUSUM", _ORANGE, 1.5)
        _lines(self.rec, "test/cusum/threshold", "CUSUM threshold", _RED, 1.0)
        _points(self.rec, "alarms/marker", "alarm", _RED, 6.0)
        _lines(self.rec, "signal/u", "u (V)", _ORANGE, 1.0, step=True)
        _lines(self.rec, "signal/y", "y (rad/s)", _BLUE, 1.0)

    def _follow_chunks(self) -> None:
        """Open a part for each chunk the session opened since (the signal means before a
        new chunk's first sample go to the part before it)."""
        while len(self._chunks) > len(self.parts):
            boundary = float(self._chunks[len(self.parts)]["t0"])
            before = [(t[t < boundary], u[t < boundary], y[t < boundary])
                      for t, u, y in self._sig]
            after = [(t[t >= boundary], u[t >= boundary], y[t >= boundary])
                     for t, u, y in self._sig]
            self._sig = [s for s in before if len(s[0])]
            self._send_signals()
            self._open_part()
            self._sig = [s for s in after if len(s[0])]
            self._sig_n = sum(len(s[0]) for s in self._sig)

    def block(self, block: Any, sample_period: float) -> None:
        """Decimate a block's u and y to :data:`DECIMATE_SECONDS` means (after the session
        wrote the block: a new chunk of it opens a new part)."""
        n = max(1, int(round(DECIMATE_SECONDS / sample_period)))
        k = block.k0 + np.arange(len(block))
        bins = k // n
        cuts = np.flatnonzero(np.diff(bins)) + 1
        starts = np.r_[0, cuts]
        counts = np.diff(np.r_[starts, len(k)])
        keep = counts == n
        if keep.any():
            t = block.t[starts[keep]]
            u = np.add.reduceat(block.u, starts)[keep] / n
            y = np.add.reduceat(block.y, starts)[keep] / n
            self._sig.append((t, u, y))
            self._sig_n += len(t)
        self._follow_chunks()
        if self._sig_n >= 50:
            self._send_signals()

    def _send_signals(self) -> None:
        if not self._sig:
            return
        t = np.concatenate([s[0] for s in self._sig])
        _send(self.rec, "signal/u", t, np.concatenate([s[1] for s in self._sig]))
        _send(self.rec, "signal/y", t, np.concatenate([s[2] for s in self._sig]))
        self._sig.clear()
        self._sig_n = 0

    def window(self, report: Any) -> None:
        """One window's trends and statistics."""
        t = np.array([report.t])
        for j, (q, _, _) in enumerate(QUANTITIES):
            v, s = report.derived[j], report.derived_std[j]
            _send(self.rec, f"trend/{q}/window", t, np.array([v]))
            _send(self.rec, f"trend/{q}/upper", t, np.array([v + 2 * s]))
            _send(self.rec, f"trend/{q}/lower", t, np.array([v - 2 * s]))
            _send(self.rec, f"trend/{q}/baseline", t, np.array([report.baseline_derived[j]]))
        phys, base = getattr(report, "physical", None), getattr(report, "baseline_physical",
                                                                  None)
        if phys is not None and base is not None:
            for j, n in enumerate(PHYSICAL_NAMES):
                v, s = phys.values[j], phys.std[j]
                _send(self.rec, f"physical/{n}/window", t, np.array([v]))
                _send(self.rec, f"physical/{n}/upper", t, np.array([v + 2 * s]))
                _send(self.rec, f"physical/{n}/lower", t, np.array([v - 2 * s]))
                _send(self.rec, f"physical/{n}/baseline", t, np.array([base.values[j]]))
        _send(self.rec, "test/d2/value", t, np.array([report.d2]))
        _send(self.rec, "test/d2/threshold", t, np.array([report.d2_threshold]))
        _send(self.rec, "test/cusum/value", t, np.array([report.cusum]))
        _send(self.rec, "test/cusum/threshold", t, np.array([report.cusum_threshold]))
        self._windows += 1
        if self._windows % FLUSH_WINDOWS == 0:
            self._send_signals()
            self.rec.flush()  # a reader of the file sees the run so far

    def event(self, event: dict[str, Any]) -> None:
        """An alarm (a marker and a log line) or a notice (a log line)."""
        import rerun as rr

        self.rec.set_time(TIMELINE, duration=np.timedelta64(int(round(event["t"] * 1e9)),
                                                            "ns"))
        level = "WARN" if event["event"] == "alarm" else "INFO"
        self.rec.log("alarms/log", rr.TextLog(event["message"], level=level))
        if event["event"] == "alarm":
            self.rec.log("alarms/marker", rr.Scalars(float(event["statistic"])))

    def close(self) -> None:
        """Send what is buffered and close the recording."""
        if self.rec is None:
            return
        self._send_signals()
        self.rec.flush()
        self.rec.disconnect()
        self.rec = None
