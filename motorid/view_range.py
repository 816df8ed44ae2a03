"""What ``motorid view`` opens: the parts of a session's recording, and for a time range
(``--from``/``--to``) only the parts that overlap it, with a blueprint whose time-series
views show that range.

The range is in seconds since the session's first sample, as for ``motorid fit``. A
monitoring session's parts carry the device times of its chunks
(:func:`motorid.recording.session_parts`); a study's session has one ``recording.rrd``, and
there the range applies to the views on the device clock (the session tab, which opens
first, and the estimates); the experiment views stay on the time since each experiment's
start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from motorid.recording import RecordingPart, parts_in_range, session_parts

__all__ = ["ViewPlan", "RangeError", "plan_view", "with_time_range", "session_span"]


class RangeError(ValueError):
    """A time range that does not fit the session; the message names the problem and fix."""


@dataclass
class ViewPlan:
    """What the viewer is given.

    Attributes
    ----------
    parts : list of RecordingPart
        The ``.rrd`` files to open, in time order.
    span : (float, float)
        Device seconds of the session's first and last sample.
    shown : (float, float) or None
        Device seconds of the range the views show (``None``: no range asked).
    blueprint : rerun.blueprint.Blueprint or None
        The views to open with: a monitoring session's always (only its first part holds
        them), a study's for a range (``None``: the recording's own).
    notes : list of str
    """

    parts: list[RecordingPart]
    span: tuple[float, float]
    shown: tuple[float, float] | None = None
    blueprint: Any = None
    notes: list[str] = field(default_factory=list)


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}"


def session_span(folder: str | Path, meta: dict[str, Any]) -> tuple[float, float]:
    """Device seconds of a session's first and last sample (``(0, 0)`` without samples)."""
    folder = Path(folder)
    if meta.get("kind") == "monitor":
        chunks = (meta.get("monitor") or {}).get("chunks") or []
        if not chunks:
            return 0.0, 0.0
        last = chunks[-1]
        return float(chunks[0]["t0"]), float(last["t1"] if last.get("t1") is not None
                                              else last["t0"])
    from motorid.session import read_samples

    t = read_samples(folder / "samples.csv")[:, 2]
    return (float(t.min()), float(t.max())) if len(t) else (0.0, 0.0)


def with_time_range(blueprint: Any, t_from: float, t_to: float) -> Any:
    """``blueprint`` with every time-series view's visible range set to ``[t_from, t_to]``
    (device seconds on the ``t`` timeline); returns the same object."""
    import rerun.blueprint as rrb

    axis = rrb.TimeAxis(view_range=rrb.TimeRange(
        start=rrb.TimeRangeBoundary.absolute(seconds=t_from),
        end=rrb.TimeRangeBoundary.absolute(seconds=t_to)))

    def walk(node: Any) -> None:
        if isinstance(node, rrb.TimeSeriesView):
            node.properties["TimeAxis"] = axis
        for sub in getattr(node, "contents", None) or []:
            if not isinstance(sub, str):
                walk(sub)

    walk(blueprint.root_container)
    return blueprint


def _monitor_blueprint(meta: dict[str, Any]) -> Any:
    """The monitor's views (only the first part of its recording holds them), with the
    physical parameters' column when its baseline had them (it recorded the current)."""
    from motorid.monitor.viz import _blueprint

    baseline = (meta.get("monitor") or {}).get("baseline") or {}
    return _blueprint(bool(baseline.get("physical")))


def _study_blueprint(folder: Path, meta: dict[str, Any], shown: tuple[float, float]) -> Any:
    """A study's views (as ``motorid run`` writes them) with the session and estimates
    views on ``shown``; the session tab opens first."""
    from motorid.session import MAX_MODELS_BYTES, SessionError, read_json
    from motorid.viz import default_blueprint

    ex = (meta.get("config") or {}).get("experiment") or {}
    names: list[str] = []
    methods: list[str] = []
    models_json = folder / "models.json"
    if models_json.is_file():
        try:
            models = read_json(models_json, MAX_MODELS_BYTES)
            names, methods = list(models["param_names"]), list(models["methods"])
        except (OSError, SessionError, KeyError, TypeError):
            pass
    seconds = float(ex.get("samples", 1)) * float(ex.get("sample_period", 1.0))
    bp = default_blueprint(names, methods, experiment_seconds=seconds, session=shown,
                           current="i" in (meta.get("columns") or []))
    tabs = bp.root_container
    tabs.active_tab = [str(c.name) for c in tabs.contents].index("session")
    return bp


def plan_view(folder: str | Path, meta: dict[str, Any], t_from: float | None = None,
              t_to: float | None = None) -> ViewPlan:
    """The parts to open and the views to show for ``[t_from, t_to]`` (seconds since the
    session's first sample; either end open).

    Raises
    ------
    RangeError
        ``t_to`` is not after ``t_from``, or the range starts after the session ends.
    FileNotFoundError
        The session has no recording.
    motorid.session.SessionError
        A study's ``samples.csv`` cannot be read (for a range).
    """
    folder = Path(folder)
    if t_from is not None and t_to is not None and t_to <= t_from:
        raise RangeError(f"--to {_clock(t_to)} is not after --from {_clock(t_from)}; give "
                         "--to later than --from")
    monitor = meta.get("kind") == "monitor"
    ranged = t_from is not None or t_to is not None
    span = session_span(folder, meta) if ranged or monitor else (-math.inf, math.inf)
    parts = session_parts(folder, meta, span)
    if not parts:
        raise FileNotFoundError(f"{folder / 'recording.rrd'} not found; give a session folder "
                                "made by `motorid run` or `motorid monitor`")
    if not ranged:
        return ViewPlan(parts, span, blueprint=_monitor_blueprint(meta) if monitor else None)
    length = span[1] - span[0]
    lo = 0.0 if t_from is None else t_from
    if lo >= length:
        raise RangeError(f"--from {_clock(lo)} is past the end of {folder.name}, which is "
                         f"{_clock(length)} long; give an earlier --from")
    notes = []
    hi = length if t_to is None else t_to
    if hi > length:
        notes.append(f"--to {_clock(hi)} is past the end of the session; showing up to its "
                     f"end at {_clock(length)}")
        hi = length
    shown = (span[0] + lo, span[0] + hi)
    chosen = parts_in_range(parts, *shown)
    if monitor:
        blueprint = with_time_range(_monitor_blueprint(meta), *shown)
    else:
        blueprint = _study_blueprint(folder, meta, shown)
    if len(parts) > 1:
        notes.append(f"{_clock(lo)}–{_clock(hi)}: {len(chosen)} of the {len(parts)} parts "
                     "of the recording")
    return ViewPlan(chosen, span, shown, blueprint, notes)
