"""``motorid run --closed-loop``: the run's sink that sets the measured response against the
prediction.

:class:`ClosedLoopSink` keeps each experiment's setpoint, input and speed, measures the step
metrics of every experiment (:func:`~motorid.control.predict.step_metrics`, with the
prediction's smoothing), draws the predicted response over the measured one in the Rerun
recording, and at the end writes ``closed_loop.json`` (predicted and measured side by side,
and the closed-loop identification with the known controller) and the closed-loop section
of ``report.md`` with its plot.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from motorid.control.closed_loop_fit import fit_closed_loop
from motorid.control.predict import (
    METRIC_NAMES,
    simulate_closed_loop,
    smoothing_window,
    step_metrics,
)
from motorid.sink import SinkBase

__all__ = ["ClosedLoopSink", "CLOSED_LOOP_FILE", "comparison_table", "report_section"]

CLOSED_LOOP_FILE = "closed_loop.json"


class ClosedLoopSink(SinkBase):
    """Measured against predicted for a closed-loop run.

    Parameters
    ----------
    controller : motorid.control.Controller
    setpoint : float
        The step, rad/s.
    folder : path
        The session folder (``closed_loop.json``, ``report.md``).
    rerun : motorid.viz.RerunSink, optional
        Its recording gets the predicted speed and the setpoint over each experiment.
    plots : bool
        Write ``closed_loop.png`` for the report.
    """

    def __init__(self, controller: Any, setpoint: float, folder: str | Path,
                 rerun: Any = None, plots: bool = True) -> None:
        self.controller = controller
        self.setpoint = float(setpoint)
        self.folder = Path(folder)
        self.rerun = rerun
        self.plots = plots
        plant = controller.plant
        self.window = smoothing_window(plant.speed_resolution, setpoint, plant.sample_period)
        self._blocks: dict[int, list[Any]] = {}
        self.experiments: list[dict[str, Any]] = []
        self.series: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.predicted: Any = None
        self.summary: dict[str, Any] | None = None
        self.error: str | None = None

    def block(self, block: Any) -> None:
        """Keep the block (its setpoint column too)."""
        self._blocks.setdefault(block.experiment_id, []).append(block)

    def experiment_end(self, record: Any, live: Any) -> None:
        """Measure the experiment; predict for its setpoint; overlay both in Rerun."""
        blocks = self._blocks.pop(record.experiment_id, [])
        if not blocks or any(b.r is None for b in blocks):
            return
        k = np.concatenate([np.arange(b.k0, b.k0 + len(b)) for b in blocks])
        t = np.concatenate([b.t for b in blocks])
        u = np.concatenate([b.u for b in blocks])
        y = np.concatenate([b.y for b in blocks])
        r = np.concatenate([b.r for b in blocks])
        if len(k) < 2 or k[0] != 0 or np.any(np.diff(k) != 1) or not np.any(r):
            self.experiments.append({"experiment": record.experiment_id,
                                     "skipped": "gaps or no step in the record"})
            return
        plant = self.controller.plant
        if self.predicted is None or len(self.predicted.t) != len(r):
            self.predicted = simulate_closed_loop(plant, self.controller.gains, r)
        measured = step_metrics(t - t[0], r, y, u, self.window)
        self.experiments.append({"experiment": record.experiment_id,
                                 "metrics": measured.to_dict()})
        tt = t - t[0]
        self.series.append((tt, r, y, u))
        self._overlay(record.experiment_id, tt, r)

    def _overlay(self, e: int, tt: np.ndarray, r: np.ndarray) -> None:
        rerun = self.rerun
        if rerun is None or getattr(rerun, "rec", None) is None or e >= rerun.overlay_limit:
            return
        from motorid.viz import _lines, _send

        base = tt
        _lines(rerun.rec, f"y/predicted/exp{e:04d}", f"predicted, exp {e}", [220, 60, 60], 2.0)
        _send(rerun.rec, f"y/predicted/exp{e:04d}", base, self.predicted.y)
        _lines(rerun.rec, f"y/setpoint/exp{e:04d}", f"setpoint, exp {e}", [120, 120, 120], 1.0,
               step=True)
        _send(rerun.rec, f"y/setpoint/exp{e:04d}", base, r)
        _lines(rerun.rec, f"u/predicted/exp{e:04d}", f"predicted u, exp {e}", [220, 60, 60],
               1.5, step=True)
        _send(rerun.rec, f"u/predicted/exp{e:04d}", base, self.predicted.u)

    def finish(self, result: Any) -> None:
        """Write ``closed_loop.json``; the report section comes with :meth:`write_report`."""
        try:
            self.summary = self._summary()
            from motorid.safefile import atomic_write

            atomic_write(self.folder / CLOSED_LOOP_FILE,
                         json.dumps(_finite(self.summary), indent=1, allow_nan=False) + "\n")
        except (OSError, ValueError, np.linalg.LinAlgError) as e:
            self.error = str(e)

    def _summary(self) -> dict[str, Any]:
        c = self.controller
        plant = c.plant
        done = [e for e in self.experiments if "metrics" in e]
        if not done or self.predicted is None:
            raise ValueError("no complete closed-loop experiment to measure")
        pred = step_metrics(self.predicted.t, self.predicted.r, self.predicted.y,
                            self.predicted.u, self.window)
        mean = {}
        for name in METRIC_NAMES:
            vals = [e["metrics"][name] for e in done if e["metrics"][name] is not None]
            mean[name] = float(np.mean(vals)) if vals else None
        ident: dict[str, Any]
        try:
            model, info = fit_closed_loop(plant, c.gains, [
                (r, u, y) for _t, r, y, u in self.series])
            ident = {**info, "model": model.to_dict(), "static_gain": model.static_gain,
                     "time_constants": [float(x) for x in model.time_constants
                                        if math.isfinite(x)],
                     "designed_on": {"method": plant.model.method,
                                     "static_gain": plant.model.static_gain}}
        except np.linalg.LinAlgError as e:
            ident = {"error": f"the closed-loop fit failed ({e})"}
        return {"format": 1, "setpoint": self.setpoint, "smoothing_window": self.window,
                "controller": {"gains": c.gains.to_dict(), "design": c.design.to_dict(plant),
                               "source": plant.source},
                "predicted": pred.to_dict(), "measured": mean,
                "experiments": self.experiments,
                "units": {k: u for k, (_n, u) in METRIC_NAMES.items()},
                "identification": ident}

    def write_report(self) -> None:
        """Append the closed-loop section (table and overlaid plot) to ``report.md``."""
        if self.summary is None:
            return
        from motorid.safefile import atomic_write

        plot = None
        if self.plots and self.series:
            from motorid.control.plots import plot_closed_loop

            plot = plot_closed_loop(self.folder / "closed_loop.png", self.series,
                                    self.predicted).name
        path = self.folder / "report.md"
        text = path.read_text(encoding="utf-8") if path.is_file() else ""
        atomic_write(path, text.rstrip("\n") + "\n\n" + report_section(self.summary, plot))


def _finite(x: Any) -> Any:
    """``x`` with every NaN or inf float replaced by ``None`` (strict JSON)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _cell(x: float | None, unit: str) -> str:
    if x is None or not math.isfinite(x):
        return "not settled" if unit == "s" else "—"
    return f"{x:.3g}"


def comparison_table(summary: dict[str, Any], markdown: bool = False) -> str:
    """Predicted against measured, one metric per row (plain text or Markdown)."""
    rows = [("", "predicted", "measured", "")]
    for name, (label, unit) in METRIC_NAMES.items():
        rows.append((f"{label} ({unit})", _cell(summary["predicted"][name], unit),
                     _cell(summary["measured"][name], unit), ""))
    if markdown:
        out = ["| | predicted | measured |", "|---|---:|---:|"]
        out += [f"| {a} | {b} | {c} |" for a, b, c, _ in rows[1:]]
        return "\n".join(out)
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"{a:<{w}}  {b:>11}  {c:>11}" for a, b, c, _ in rows)


def report_section(summary: dict[str, Any], plot: str | None) -> str:
    """The ``report.md`` section of a closed-loop run."""
    c = summary["controller"]
    g = c["gains"]
    lines = ["## Closed loop: measured against predicted", "",
             f"Step to {summary['setpoint']:g} rad/s under the device's PI loop (kp {g['kp']}, "
             f"ki {g['ki']}, shift {g['shift']}; designed by "
             f"{c['design']['method'].replace('_', ' ')} on `{c['source']}`). Measured: the "
             f"mean over {sum('metrics' in e for e in summary['experiments'])} experiments; "
             f"speeds averaged over {summary['smoothing_window']} samples for the step "
             "figures, the same for the prediction.", "",
             comparison_table(summary, markdown=True), ""]
    if plot:
        lines += [f"![closed loop: measured and predicted]({plot})", ""]
    ident = summary.get("identification") or {}
    if "model" in ident:
        lines += [f"Closed-loop identification ({ident['method']}, {ident['experiments']} "
                  f"experiments): static gain "
                  f"{ident['static_gain']:.4g} rad/s/V (the design's model: "
                  f"{ident['designed_on']['static_gain']:.4g}), time constants "
                  + ", ".join(f"{x * 1e3:.3g} ms" for x in ident["time_constants"]) + ".", ""]
    elif ident.get("error"):
        lines += [f"Closed-loop identification: {ident['error']}.", ""]
    return "\n".join(lines)
