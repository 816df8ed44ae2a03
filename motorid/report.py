"""Presenting a study: the console table, ``report.md`` and its PNG plots (matplotlib).

The table puts, for every estimate, ``theta`` (motorid's convention ``[a1 … a_na, b1 …
b_nb]``), its RMSE of one-step prediction and of simulation and its simulation fit % on
the fitted rows of all the data, the static gain
and, for simulated rigs, the distance to the true parameters. For the paper's config it
also shows the paper's own eq. (14)–(16) (converted from its ``P = [−a1, −a2, b1, b2]``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from motorid.analysis import (
    LABELS,
    PAPER_RESULTS,
    VALIDATION_COLUMNS,
    RunningEstimates,
    StudyResult,
    StudyViews,
    Validation,
    validation_notes,
    validation_rows,
    warning_lines,
)
from motorid.colors import color

__all__ = ["results_rows", "print_results", "not_at_rest_line", "markdown_table",
           "write_report", "write_results", "figures", "figure_step", "figure_estimates",
           "figure_validation", "figure_residuals", "figure_bode", "figure_poles_zeros",
           "figure_experiment", "plot_step", "plot_estimates", "plot_experiment",
           "featured_estimator", "keep_earlier_estimates", "BIAS_NOTE"]

BIAS_NOTE = (
    "Averaging per-experiment least-squares estimates (the paper's method) reduces their "
    "spread but not their bias: with noise on the measured speed, LS is biased and its mean "
    "converges to the biased value, not to the true model. IV, SRIV and OE are consistent "
    "and approach the true model as experiments accumulate."
)

_ORDER = ("true", "noise_free", "first", "mean", "arx", "iv", "sriv", "oe")

SHORT = {"true": "true model", "noise_free": "noise-free, 1 exp., LS", "first": "1 experiment, LS",
         "mean": "mean of LS (paper)", "arx": "pooled LS", "iv": "pooled IV",
         "sriv": "pooled SRIV", "oe": "pooled OE", "paper_noise_free": "paper (14) noise-free",
         "paper_single": "paper (15) 1 exp.", "paper_mean": "paper (16) mean of 200"}


def _paper_theta(P: list[float]) -> list[float]:
    return [-P[0], -P[1], P[2], P[3]]


def results_rows(result: StudyResult) -> list[dict[str, Any]]:
    """One row per estimate (and the paper's rows when the study is the paper's)."""
    rows: list[dict[str, Any]] = []
    if result.paper and (result.na, result.nb) == (2, 2):
        for key in ("noise_free", "single", "mean"):
            pr = PAPER_RESULTS[key]
            rows.append({"key": f"paper_{key}", "label": pr["label"],
                         "theta": _paper_theta(pr["P"]), "theta_std": None,
                         "fit_percent": None, "rmse_prediction": pr["rmse"],
                         "rmse_simulation": None, "static_gain": None, "theta_error": None,
                         "source": "paper"})
    models = dict(result.models)
    names = [n for n in _ORDER if n in models or (n == "true" and result.true)]
    names += [n for n in models if n not in names]
    for name in names:
        std = None
        if name == "true":
            theta = result.true["theta"]
        else:
            model = models[name]
            theta = np.asarray(model.theta).tolist()
            sd = np.asarray(getattr(model, "theta_sem", model.theta_std), dtype=float)
            std = sd.tolist() if np.isfinite(sd).all() and len(sd) == len(theta) else None
        m = result.metrics.get(name, {})
        label = LABELS.get(name, name)
        if name == "mean":
            label = f"{label}, N = {int(np.count_nonzero(result.ok))}"
        rows.append({"key": name, "label": label, "theta": theta, "theta_std": std,
                     "fit_percent": m.get("fit_percent"),
                     "rmse_prediction": m.get("rmse_prediction"),
                     "rmse_simulation": m.get("rmse_simulation"),
                     "static_gain": m.get("static_gain", _gain(theta, result.na)),
                     "theta_error": m.get("theta_error"), "source": "motorid"})
    return rows


def _gain(theta: list[float], na: int) -> float:
    return float(np.sum(theta[na:]) / (1.0 + np.sum(theta[:na])))


def _fmt(x: Any, digits: int = 4) -> str:
    if x is None:
        return "—"
    x = float(x)
    if not np.isfinite(x):
        return "—"
    if x != 0 and (abs(x) < 1e-3 or abs(x) >= 1e4):
        return f"{x:.3e}"
    return f"{x:.{digits}f}"


def _theta_cells(row: dict[str, Any]) -> list[str]:
    """``θ_i ± σ_i`` (σ from the estimate's covariance; the mean's: its standard error)."""
    std = row.get("theta_std")
    if not std:
        return [_fmt(v) for v in row["theta"]]
    return [f"{_fmt(v)} ± {sd:.2g}" for v, sd in zip(row["theta"], std, strict=True)]


def format_period(dt: float, name: str = "dt", sep: str = " ") -> str:
    """A sample period for people: ``"dt = 0.001 s"``; a median of a time column off the grid
    by rounding (0.000999984) prints as ``"dt ≈ 0.001 s"``."""
    short = f"{dt:.4g}"
    return f"{name}{sep}{'=' if float(short) == dt else '≈'}{sep}{short} s"


def console_width() -> int:
    """Width of the printed tables: the terminal's, else ``COLUMNS``, else 120 (output to a
    file or a pipe)."""
    import shutil

    return max(60, shutil.get_terminal_size((120, 24)).columns)


def not_at_rest_line(rows: list[dict[str, Any]], unit: str | None = "rad/s") -> str:
    """One sentence naming the experiments that started with the motor still turning;
    ``unit`` of the speed (``None``: the data's own, as for a CSV file)."""
    worst = max(rows, key=lambda r: r["share_of_peak"])
    ids = ", ".join(str(r["experiment"]) for r in rows[:8]) + (" …" if len(rows) > 8 else "")
    speed = f"{worst['start_speed']:.3g} " + (unit or "in the units of y")
    return (f"{len(rows)} experiment(s) ({ids}) started with the motor still turning (up to "
            f"{speed}, {100 * worst['share_of_peak']:.0f} % of the peak "
            "speed); IV, SRIV and OE estimated their initial state, which costs information: "
            "lengthen [experiment] rest, or start a recorded file where the motor stands still")


def print_results(result: StudyResult, console: Any = None, title: str | None = None) -> None:
    """Print the side-by-side table with rich."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    if console is None:
        console = Console(width=console_width())
    names = result.param_names
    rows = []
    for row in results_rows(result):
        label = SHORT.get(row["key"], row["label"])
        if row["key"] == "mean":
            label = f"mean of {int(np.count_nonzero(result.ok))} LS (paper)"
        cells = [label] + _theta_cells(row)
        cells += [_fmt(row["fit_percent"], 2), _fmt(row["rmse_prediction"]),
                  _fmt(row["rmse_simulation"]), _fmt(row["static_gain"])]
        if result.true is not None:
            cells.append(_fmt(row["theta_error"]))
        style = "dim" if row["source"] == "paper" else ("bold" if row["key"] == "true" else None)
        rows.append((cells, style))
    heads = ["estimate", *names, "fit %", "RMSE pred", "RMSE sim", "gain"]
    if result.true is not None:
        heads.append("‖θ−θ₀‖")
    title = title or (f"identified models (na={result.na}, nb={result.nb}, nk={result.nk}, "
                      f"{format_period(result.dt, 'h', '')})")
    widths = [max([len(head)] + [len(cells[c]) for cells, _ in rows])
              for c, head in enumerate(heads)]
    if sum(widths) + 3 * len(widths) + 1 <= console.width:
        parts = [(title, list(range(len(heads))))]
    else:   # too wide: θ in one table, the figures of merit in another (never squeezed)
        n_theta = len(names)
        parts = [(title + ": θ", list(range(n_theta + 1))),
                 (title + ": fit", [0, *range(n_theta + 1, len(heads))])]
    for caption, columns in parts:
        table = Table(title=caption)
        for c in columns:
            theta = 0 < c <= len(names)
            # θ ± σ may wrap at its space; its value and every other cell keep their width
            tokens = max(len(cells[c].split(" ")[0]) for cells, _ in rows) if rows else 0
            table.add_column(heads[c], justify="left" if c == 0 else "right",
                             no_wrap=not theta, min_width=max(tokens, len(heads[c])) if theta
                             else widths[c])
        for cells, style in rows:
            table.add_row(*[cells[c] for c in columns], style=style)
        console.print(table)
    console.print("[dim]θ ± one standard deviation from each estimate's covariance (the "
                  "mean's: its standard error); fit % is the NRMSE fit of the simulation "
                  "from u (100 % = perfect), scored like RMSE sim: on the fitted rows, a "
                  "record not at rest from its estimated initial state.[/dim]")
    if result.paper:
        console.print("[dim]The paper prints P = [−a1, −a2, b1, b2]; its rows are converted to "
                      "θ. Its RMSE is of prediction; ours (RMSE pred) is of one-step "
                      "prediction, RMSE sim of simulation from u alone, both on the rows "
                      "the fit uses (k ≥ max(na, nk + nb − 1)).[/dim]")
    if "mean" in result.models and any(m in result.models for m in ("iv", "sriv", "oe")):
        console.print(f"[yellow]Note:[/yellow] {BIAS_NOTE}")
    if result.not_at_rest:
        line = not_at_rest_line(result.not_at_rest, result.speed_unit)
        console.print(f"[yellow]Warning:[/yellow] {escape(line)}", soft_wrap=True)
    for what, why in list(result.failures.items())[:5]:
        console.print(f"[red]fit failed[/red] {what}: {why}")
    if result.validation:
        v = result.validation
        vt = Table(title=f"validation on {v['source']} ({v['n_samples']} samples)")
        for col in ("estimate", *VALIDATION_COLUMNS):
            vt.add_column(col, justify="left" if col == "estimate" else "right")
        for name, cells in validation_rows(result):
            vt.add_row(SHORT.get(name, name), *cells)
        console.print(vt)
        for line in validation_notes(result):
            console.print(f"[dim]{escape(line)}[/dim]", soft_wrap=True)
    for line in warning_lines(result):       # one line each, wrapped by the terminal
        console.print(f"[yellow]Warning:[/yellow] {escape(line)}", soft_wrap=True)


def markdown_table(result: StudyResult) -> str:
    """The results table in Markdown."""
    names = result.param_names
    head = ["estimate", *names, "fit %", "RMSE pred", "RMSE sim", "gain"]
    if result.true is not None:
        head.append("‖θ−θ₀‖")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in results_rows(result):
        cells = [row["label"]] + _theta_cells(row)
        cells += [_fmt(row["fit_percent"], 2), _fmt(row["rmse_prediction"]),
                  _fmt(row["rmse_simulation"]), _fmt(row["static_gain"])]
        if result.true is not None:
            cells.append(_fmt(row["theta_error"]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# -- plots ---------------------------------------------------------------------------------

def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


_DASH = {"true": "-.", "first": "--", "noise_free": ":", "continuous": "-"}
"""Line styles that carry a meaning of their own (the paper's Fig. 5: true dash-dotted)."""

PLOT_ORDER = ("true", "noise_free", "first", "mean", "arx", "iv", "sriv", "oe")


def _style(name: str, featured: str | None = None) -> dict[str, Any]:
    """Colour (one per estimator, :mod:`motorid.colors`), line style and width."""
    width = 2.4 if name == featured else (1.8 if name in ("true", "mean") else 1.4)
    return {"color": color(name), "ls": _DASH.get(name, "-"), "lw": width}


def _ordered(names: Any) -> list[str]:
    names = list(names)
    return [n for n in PLOT_ORDER if n in names] + [n for n in names if n not in PLOT_ORDER]


def _short(name: str) -> str:
    return SHORT.get(name, LABELS.get(name, name))


def _figure(rows: int, cols: int, size: tuple[float, float], **kw: Any):
    plt = _pyplot()
    fig, axes = plt.subplots(rows, cols, figsize=size, squeeze=False, layout="constrained", **kw)
    return fig, axes


def _legend_below(fig: Any, axes: Any, ncols: int = 4) -> Any:
    """One legend for the whole figure, below every axes (never on the data)."""
    handles, labels, seen = [], [], set()
    for ax in np.ravel(axes):
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in seen and not lab.startswith("_"):
                seen.add(lab)
                handles.append(h)
                labels.append(lab)
    if not handles:
        return None
    return fig.legend(handles, labels, loc="outside lower center", ncols=min(ncols, len(labels)),
                      fontsize=8, frameon=False)


def _save(fig: Any, path: Path) -> Path:
    from motorid.safefile import replacing

    try:
        with replacing(path) as tmp:
            fig.savefig(tmp, dpi=110, format=path.suffix.lstrip(".") or "png")
    finally:
        _pyplot().close(fig)
    return path


def featured_estimator(result: StudyResult) -> str | None:
    """The estimate the plots draw boldest: the default estimator (OE, else the next
    consistent one), never the paper's biased mean when a consistent one exists."""
    return result.preferred()


def figure_step(result: StudyResult) -> Any:
    """Step responses (the paper's Figs. 4–5) and, below on a log scale, each model's error.

    The discrete responses are drawn at their sample instants (markers joined by thin
    lines), where they coincide with the continuous curve; the error is against the true
    model, or without one against the featured estimate.
    """
    steps = result.step_responses()
    t = steps.pop("t")
    featured = featured_estimator(result)
    fig, axes = _figure(2, 1, (7.5, 6.4), sharex=True, height_ratios=[3, 2])
    ax, err = axes[0][0], axes[1][0]
    if result.continuous_step is not None:
        tc, yc = result.continuous_step
        ax.plot(tc, yc, color=color("continuous"), lw=1.0, label=LABELS["continuous"])
    ref_name = "true" if "true" in steps else featured
    ref = steps.get(ref_name) if ref_name else None
    floor = None
    if ref is not None:
        floor = 1e-6 * max(float(np.max(np.abs(ref))), 1e-300)
    for name in _ordered(steps):
        st = _style(name, featured)
        label = _short(name)
        if ref is not None and name != ref_name:
            rms = float(np.sqrt(np.mean((steps[name] - ref) ** 2)))
            label = f"{label} (RMS error {rms:.2g})"
        ax.plot(t, steps[name], marker="o", ms=3.0, label=label, **st)
        if ref is not None and name != ref_name:
            e = np.abs(steps[name] - ref)
            err.plot(t[1:], np.maximum(e[1:], floor), marker="o", ms=2.5,
                     **{**st, "lw": st["lw"] * 0.8})
    ax.set_ylabel("speed per volt ((rad/s)/V)")
    ax.set_title("unit-step response: true vs estimated models")
    ax.grid(alpha=0.3)
    if ref is not None:
        err.set_yscale("log")
        err.set_ylim(bottom=floor * 0.8)
        what = "the true model" if ref_name == "true" else _short(ref_name)
        err.set_ylabel(f"|error| vs {what}\n((rad/s)/V, log)")
    err.set_xlabel("time since the unit step (s)")
    err.grid(alpha=0.3, which="both")
    _legend_below(fig, axes, ncols=2)
    return fig


def plot_step(result: StudyResult, path: Path) -> Path:
    """``step_response.png``: :func:`figure_step`."""
    return _save(figure_step(result), path)


def _estimate_limits(values: list[np.ndarray]) -> tuple[float, float]:
    parts = [np.ravel(x) for x in values if x is not None and np.size(x)]
    v = np.concatenate(parts) if parts else np.zeros(0)
    v = v[np.isfinite(v)]
    if not len(v):
        return -1.0, 1.0
    lo, hi = float(v.min()), float(v.max())
    pad = 0.12 * (hi - lo) if hi > lo else 0.1 * max(abs(lo), 1e-3)
    return lo - pad, hi + pad


def figure_estimates(result: StudyResult, running: RunningEstimates | None) -> Any:
    """Every estimator's estimate pooled over the first n experiments, with its ± band
    (one standard deviation from its covariance; the paper's mean: its standard error),
    the Cramér–Rao band around the truth, each experiment's own LS estimate, and on a
    log scale the distance ‖θ̂ₙ − θ₀‖ beside the bound's √trace."""
    names = result.param_names
    featured = featured_estimator(result)
    has_error = running is not None and running.truth is not None
    ncol = 2
    nrow = int(np.ceil(len(names) / ncol)) + (1 if has_error else 0)
    fig, axes = _figure(nrow, ncol, (9.5, 2.5 * nrow + 0.9))
    ok = result.ok
    th = result.thetas[ok]
    x_of = running.n if running is not None else np.zeros(0)
    for j, p in enumerate(names):
        ax = axes[j // ncol][j % ncol]
        keep: list[np.ndarray] = []
        if running is not None and len(running.n):
            # the running estimates after their first quarter set the y range: the noisy
            # first experiments leave through the edge instead of squashing the rest
            tail = running.n >= running.n[min(len(running.n) - 1, len(running.n) // 4)]
            if running.truth is not None:
                t0 = running.truth[j]
                keep.append(np.array([t0]))
                if running.crb_std is not None:
                    band = running.crb_std[:, j]
                    ax.fill_between(x_of, t0 - band, t0 + band, color=color("true"), alpha=0.10,
                                    lw=0, label="true ± √CRB (Cramér–Rao band)")
                    keep.append(t0 + band[tail])
                    keep.append(t0 - band[tail])
                ax.axhline(t0, label="true", **_style("true"))
            for name in _ordered(running.theta):
                est, sd = running.theta[name][:, j], running.std[name][:, j]
                st = _style(name, featured)
                label = f"{_short(name)}, first n"
                ax.plot(x_of, est, label=label, **st)
                ax.fill_between(x_of, est - sd, est + sd, color=st["color"], alpha=0.13, lw=0)
                keep.append(est[tail])
        if len(th):
            ax.plot(np.arange(1, len(th) + 1), th[:, j], ".", color=color("experiment"), ms=2.5,
                    label="one experiment's LS", zorder=0)
            if not keep:
                keep.append(th[:, j])
        for name in ("oe", "sriv", "iv", "arx", "mean"):
            if name in result.models:
                keep.append(np.array([result.models[name].theta[j]]))
        ax.set_ylim(*_estimate_limits(keep))
        ax.set_ylabel(p)
        ax.grid(alpha=0.3)
        if running is not None and len(running.n) > 1:
            ax.set_xscale("log")
        ax.set_xlabel("experiments pooled, n")
    for j in range(len(names), (nrow - (1 if has_error else 0)) * ncol):
        axes[j // ncol][j % ncol].axis("off")
    if has_error:
        gs = axes[-1][0].get_gridspec()
        for ax in axes[-1]:
            ax.remove()
        ax = fig.add_subplot(gs[-1, :])
        for name in _ordered(running.theta):
            ax.plot(running.n, running.error(name), **_style(name, featured))
        crb = running.crb_error()
        if crb is not None:
            ax.plot(running.n, crb, color=color("true"), ls="-.", lw=1.6,
                    label="√trace CRB (best possible)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("experiments pooled, n")
        ax.set_ylabel("‖θ̂ₙ − θ₀‖ (log)")
        ax.grid(alpha=0.3, which="both")
        axes = np.r_[np.ravel(axes[:-1]), [ax]]
    fig.suptitle("estimates as experiments accumulate (bands: ± one standard deviation)",
                 fontsize=10)
    _legend_below(fig, axes, ncols=3)
    return fig


def plot_estimates(result: StudyResult, path: Path,
                   running: RunningEstimates | None = None) -> Path:
    """``estimates.png``: :func:`figure_estimates`."""
    return _save(figure_estimates(result, running), path)


def _validation_names(validation: Validation) -> list[str]:
    return _ordered(n for n in validation.models if n != "noise_free")


def figure_validation(result: StudyResult, validation: Validation, limit: int = 3) -> Any:
    """Held-out experiments: the measured speed against each model's simulation (models
    fitted without them), fit % in the legend, and the simulation errors below."""
    featured = featured_estimator(result)
    held = validation.records[:limit]
    fig, axes = _figure(2, 1, (8.5, 6.2), sharex=True, height_ratios=[3, 2])
    ax, res = axes[0][0], axes[1][0]
    offset = 0.0
    for i, h in enumerate(held):
        tt = h.t - h.t[0] + offset
        ax.plot(tt[h.scored_from:], h.y[h.scored_from:], "o", color="k", ms=2.5,
                label="measured (held out)" if i == 0 else "_")
        for name in _validation_names(validation):
            fp = validation.fit_percent.get(name, float("nan"))
            st = _style(name, featured)
            ax.plot(tt, h.y_sim[name], label=f"{_short(name)}: fit {fp:.2f} %" if i == 0 else "_",
                    **st)
            res.plot(tt[h.scored_from:], (h.y - h.y_sim[name])[h.scored_from:],
                     **{**st, "lw": 1.0})
        if i:
            ax.axvline(offset, color="0.5", lw=0.8)
            res.axvline(offset, color="0.5", lw=0.8)
        offset = tt[-1] + result.dt
    ax.set_ylabel("speed y (rad/s)")
    ax.set_title(f"validation: {validation.note}", fontsize=9)
    res.set_ylabel("y − simulated (rad/s)")
    res.set_xlabel("time, held-out experiments one after another (s)")
    for a in (ax, res):
        a.grid(alpha=0.3)
    _legend_below(fig, axes, ncols=3)
    return fig


def figure_residuals(result: StudyResult, validation: Validation) -> Any:
    """Autocorrelation of each model's simulation error on held-out data, and its
    cross-correlation with the input, with the 99 % confidence band of white residuals."""
    featured = featured_estimator(result)
    fig, axes = _figure(2, 1, (8.0, 5.8))
    for ax, tests, what in ((axes[0][0], validation.whiteness, "autocorrelation of ε"),
                            (axes[1][0], validation.cross, "cross-correlation of ε and u")):
        names = [n for n in _validation_names(validation) if n in tests]
        bound = None
        width = 0.8 / max(len(names), 1)
        for i, name in enumerate(names):
            test = tests[name]
            st = _style(name, featured)
            x = test.lags + (i - (len(names) - 1) / 2) * width
            ax.vlines(x, 0, test.correlation, color=st["color"], lw=1.2)
            ax.plot(x, test.correlation, "o", color=st["color"], ms=3,
                    label=f"{_short(name)} ({'white' if test.passed else 'not white'})"
                    if what.startswith("auto") else "_")
            bound = test.bound
        if bound is not None:
            ax.axhspan(-bound, bound, color="0.5", alpha=0.18, lw=0,
                       label="99 % band of white residuals" if what.startswith("auto") else "_")
        ax.axhline(0, color="0.3", lw=0.6)
        ax.set_ylabel(what)
        ax.set_xlabel("lag τ (samples)")
        ax.grid(alpha=0.3)
    fig.suptitle("residual analysis on held-out experiments (ε = y − simulated)", fontsize=10)
    _legend_below(fig, axes, ncols=3)
    return fig


def _bode_models(result: StudyResult) -> dict[str, Any]:
    models = {}
    if result.true is not None:
        models["true"] = result.true["model"]
    models.update({k: v for k, v in result.models.items() if k not in ("noise_free", "first")})
    return models


def figure_bode(result: StudyResult) -> Any:
    """Bode plot of the true and estimated models with the 95 % band their covariance
    implies (parameters drawn from N(θ̂, P), seeded)."""
    from motorid.analysis import frequency_band, frequency_response

    featured = featured_estimator(result)
    nyquist = np.pi / result.dt
    w = np.logspace(np.log10(nyquist) - 2.5, np.log10(nyquist), 300)
    fig, axes = _figure(2, 1, (8.0, 6.2), sharex=True)
    mag_ax, ph_ax = axes[0][0], axes[1][0]
    for name, m in ((n, _bode_models(result)[n]) for n in _ordered(_bode_models(result))):
        g = frequency_response(m, w)
        st = _style(name, featured)
        mag_ax.plot(w, np.abs(g), label=_short(name), **st)
        ph_ax.plot(w, np.unwrap(np.angle(g)) * 180 / np.pi, **st)
        band = frequency_band(m, w) if name != "true" else None
        if band is not None:
            mag_ax.fill_between(w, band[0][0], band[0][1], color=st["color"], alpha=0.15, lw=0)
            ph_ax.fill_between(w, band[1][0], band[1][1], color=st["color"], alpha=0.15, lw=0)
    mag_ax.set_xscale("log")
    mag_ax.set_yscale("log")
    mag_ax.set_ylabel("|G| ((rad/s)/V)")
    mag_ax.set_title("frequency response (bands: 95 % from each estimate's covariance)",
                     fontsize=10)
    ph_ax.set_ylabel("phase (°)")
    ph_ax.set_xlabel(f"ω (rad/s), up to the Nyquist frequency {nyquist:.3g} rad/s")
    for a in (mag_ax, ph_ax):
        a.grid(alpha=0.3, which="both")
    _legend_below(fig, axes, ncols=4)
    return fig


def figure_poles_zeros(result: StudyResult) -> Any:
    """Pole–zero map (z-plane) of the true and estimated models, with the unit circle."""
    from motorid.analysis import poles_zeros

    featured = featured_estimator(result)
    fig, axes = _figure(1, 1, (6.0, 6.4))
    ax = axes[0][0]
    circle = np.exp(1j * np.linspace(0, 2 * np.pi, 400))
    ax.plot(circle.real, circle.imag, color="0.6", lw=0.8, label="unit circle")
    models = _bode_models(result)
    for name in _ordered(models):
        poles, zeros = poles_zeros(models[name])
        c = _style(name, featured)["color"]
        ax.plot(poles.real, poles.imag, "x", color=c, ms=9 if name == "true" else 7, mew=1.8,
                label=f"{_short(name)}: poles ×, zeros ○")
        ax.plot(zeros.real, zeros.imag, "o", mfc="none", color=c, ms=8, mew=1.4)
    ax.set_aspect("equal")
    ax.axhline(0, color="0.3", lw=0.5)
    ax.axvline(0, color="0.3", lw=0.5)
    ax.set_xlabel("Re z")
    ax.set_ylabel("Im z")
    ax.set_title("pole–zero map (z-plane)", fontsize=10)
    ax.grid(alpha=0.3)
    _legend_below(fig, axes, ncols=2)
    return fig


def figure_experiment(result: StudyResult, validation: Validation | None) -> Any:
    """One held-out experiment: its input, its measured speed and the featured model's
    and the true model's simulation (models fitted without it)."""
    fig, axes = _figure(2, 1, (7.5, 5.2), sharex=True, height_ratios=[1, 2])
    a1, a2 = axes[0][0], axes[1][0]
    featured = featured_estimator(result)
    if validation is not None and validation.records:
        h = validation.records[0]
        t, u, y, sims = h.t, h.u, h.y, h.y_sim
        title = f"held-out experiment {h.experiment_id}: model vs measurement"
    else:
        t, u, y = result.example
        sims = {n: result.models[n].simulate(u) for n in (featured,) if n}
        if result.true is not None:
            sims["true"] = result.true["model"].simulate(u)
        title = "experiment 0 (fitted on all data): model vs measurement"
    tt = t - t[0]
    a1.step(tt, u, where="post", color="0.35", lw=1.2, label="input u")
    a2.plot(tt, y, "o", color="k", ms=2.5, label="measured")
    for name in ("true", featured):
        if name in sims:
            a2.plot(tt, sims[name], label=f"{_short(name)}, simulated", **_style(name, featured))
    a1.set_ylabel("u (V)")
    a2.set_ylabel("y (rad/s)")
    a2.set_xlabel("time since the experiment's start (s)")
    a1.set_title(title, fontsize=10)
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
    _legend_below(fig, axes, ncols=4)
    return fig


def plot_experiment(result: StudyResult, path: Path, validation: Validation | None = None) -> Path:
    """``experiment.png``: :func:`figure_experiment`."""
    return _save(figure_experiment(result, validation), path)


def figures(result: StudyResult, views: StudyViews | None = None) -> dict[str, tuple[str, Any]]:
    """Every plot of the report: file name → (caption, matplotlib Figure)."""
    views = views or StudyViews()
    out: dict[str, tuple[str, Any]] = {
        "step_response.png": ("Unit-step responses and their error against the true model",
                              figure_step(result)),
    }
    if np.count_nonzero(result.ok) or views.running is not None:
        out["estimates.png"] = ("Estimates as experiments accumulate",
                                figure_estimates(result, views.running))
    if views.validation is not None and views.validation.records:
        out["validation.png"] = ("Validation on held-out experiments",
                                 figure_validation(result, views.validation))
        if views.validation.whiteness:
            out["residuals.png"] = ("Residual auto- and cross-correlation",
                                    figure_residuals(result, views.validation))
    if (views.validation is not None and views.validation.records) or (
            result.example is not None and len(result.example[0]) > 1):
        out["experiment.png"] = ("A held-out experiment: model vs measurement",
                                 figure_experiment(result, views.validation))
    if _bode_models(result):
        out["bode.png"] = ("Frequency response with the covariance band", figure_bode(result))
        out["poles_zeros.png"] = ("Pole–zero map", figure_poles_zeros(result))
    return out


def write_results(folder: Path, result: StudyResult, meta: dict[str, Any],
                  plots: bool = True, records: Any = None,
                  views: StudyViews | None = None) -> StudyViews:
    """Write a study's results into its session folder: ``models.json``, ``models.mat``
    and ``report.md`` with its plots.

    Parameters
    ----------
    folder : path
        The session folder.
    result : StudyResult
        The fits.
    meta : dict
        ``session.json``'s content (status, counts, the config).
    plots : bool
        Write the PNGs.
    records : sequence of ExperimentRecord, optional
        The experiments: the data in ``models.mat`` and, unless ``views`` is given, the
        running estimates and the held-out validation of the plots.
    views : StudyViews, optional
        Already computed (:func:`motorid.analysis.study_views`).

    Returns
    -------
    StudyViews
        What the plots showed (for the recording's model views).
    """
    from motorid.analysis import study_views
    from motorid.export import export_mat
    from motorid.session import write_models

    if views is None:
        views = study_views(records, result) if (records and plots) else StudyViews()
    write_models(folder, result.to_dict())
    models = dict(result.models)
    if result.true is not None:
        models["true"] = result.true["model"]
    export_mat(models, Path(folder) / "models.mat", records=records, dt=result.dt,
               physical=result.physical)
    write_report(folder, result, meta, plots=plots, views=views)
    return views


def keep_earlier_estimates(folder: Path, result: StudyResult) -> str | None:
    """Before a re-fit overwrites ``models.json``: keep what it would drop.

    Estimates of the same orders and sample period that the re-fit did not compute (a
    ``--method arx oe`` re-fit of a session that also had IV and SRIV) are carried into
    ``result``: fitted on the same samples, they are as valid as before. A file of other
    orders is kept whole beside it, as ``models-<its time>.json``.

    Returns
    -------
    str or None
        One line saying what was kept, or ``None`` when nothing had to be.
    """
    import datetime

    from motorid.ident import Model
    from motorid.session import MAX_MODELS_BYTES, SessionError, read_json

    path = Path(folder) / "models.json"
    try:
        earlier = read_json(path, MAX_MODELS_BYTES)
        orders = earlier["orders"]
        same = ((int(orders["na"]), int(orders["nb"]), int(orders["nk"])) ==
                (result.na, result.nb, result.nk) and float(earlier["dt"]) == result.dt)
        models = earlier["models"]
    except (OSError, ValueError, KeyError, TypeError, SessionError):
        return None  # no earlier estimates, or none that can be read
    if not same:
        stamp = datetime.datetime.fromtimestamp(path.stat().st_mtime).strftime("%Y%m%d-%H%M%S")
        keep = path.with_name(f"models-{stamp}.json")
        path.replace(keep)
        return (f"the earlier estimates (orders {orders['na']} {orders['nb']} {orders['nk']}) "
                f"are kept in {keep.name}")
    kept = []
    if result.physical is None and earlier.get("physical"):   # fitted on the same samples
        from motorid.ident.physical import PhysicalModel

        try:
            result.physical = PhysicalModel.from_dict(earlier["physical"])
            kept.append("physical")
        except (ValueError, TypeError, KeyError):
            pass
    for name in list(earlier.get("methods") or []):
        if name in result.models or name not in models or name in result.failures:
            continue
        try:
            result.models[name] = Model.from_dict(models[name])
        except (ValueError, TypeError, KeyError):
            continue
        metrics = (earlier.get("metrics") or {}).get(name)
        if isinstance(metrics, dict):
            result.metrics[name] = metrics
        kept.append(name)
    if not kept:
        return None
    result.methods = [m for m in result.methods] + [m for m in kept if m not in result.methods]
    return f"kept the earlier {', '.join(n.upper() for n in kept)} estimate(s) in models.json"


def _nonlinear_remark(physical: Any) -> str:
    """After the preferred linear estimate: why its gain differs from the physical model's
    when that one has friction or a dead zone ('' otherwise)."""
    if physical is None:
        return ""
    st = physical.structure
    what = [w for w, on in (("Coulomb friction", st.friction != "none"),
                            ("the dead zone", st.deadzone)) if on]
    if not what:
        return ""
    gain = physical.derived.get("gain")
    g = (f", G0 = {_fmt(gain.value)} {gain.unit}" if gain is not None and
         gain.value is not None else "")
    return (f" The linear models leave out {' and '.join(what)}, which bias their gain; the "
            f"physical model above fits {'them' if len(what) > 1 else 'it'}{g}.")


def write_report(folder: Path, result: StudyResult, meta: dict[str, Any],
                 plots: bool = True, views: StudyViews | None = None) -> Path:
    """Write ``report.md`` (and its PNGs) into a session folder."""
    from motorid.safefile import atomic_write

    folder = Path(folder)
    images = []
    if plots:
        for name, (caption, fig) in figures(result, views).items():
            images.append((caption, _save(fig, folder / name).name))
    dev = (meta.get("transport") or {}).get("device") or {}
    samples = meta.get("samples") or {}
    gaps = meta.get("gaps") or {}
    cfg = meta.get("config") or {}
    lines = [
        f"# motorid session {meta.get('id', folder.name)}",
        "",
        f"- status: **{meta.get('status')}**" + (f" ({meta['error']})" if meta.get("error")
                                                 else ""),
        f"- transport: {(meta.get('transport') or {}).get('name')} — {dev.get('name', '?')}",
        f"- config: {cfg.get('name', '?')} ({cfg.get('source') or 'built in'})",
        f"- experiments: {len(result.experiment_ids)} fitted of "
        f"{samples.get('experiments_planned', '?')} planned; samples received "
        f"{samples.get('received', '?')} of {samples.get('planned', '?')}",
        f"- gaps: {gaps.get('total', 0)} ({gaps.get('missing_samples', 0)} samples missing); "
        "an experiment with a gap is fitted on its contiguous pieces",
        f"- started {meta.get('start')}, ended {meta.get('end')}",
        f"- model: na = {result.na}, nb = {result.nb}, nk = {result.nk}, h = {result.dt:g} s; "
        f"θ = [a1 … a_na, b1 … b_nb] of y_k + a1 y_(k−1) + … = b1 u_(k−nk) + …",
        "",
        "## Estimates",
        "",
        markdown_table(result),
        "",
    ]
    if result.physical is not None:   # the datasheet card of the physical model
        from motorid.datasheet import card_markdown

        lines += [card_markdown(result.physical), ""]
    if result.paper:
        lines += ["The paper's rows are its eq. (14)–(16), converted from its "
                  "P = [−a1, −a2, b1, b2].", ""]
    if "mean" in result.models:
        lines += [BIAS_NOTE, ""]
    summ = result.summary()
    if summ.get("method"):
        tcs = ", ".join(_fmt(x, 3) for x in summ["time_constants"]) or "—"
        lines += [f"Preferred estimate: **{LABELS.get(summ['method'], summ['method'])}** — "
                  f"static gain {_fmt(summ['static_gain'])} (rad/s)/V, time constants {tcs} s."
                  + _nonlinear_remark(result.physical), ""]
    for caption, name in images:
        lines += [f"![{caption}]({name})", ""]
    lines += ["Open the recording with `motorid view " + str(folder) + "`; re-fit with "
              "`motorid fit " + str(folder) + "`.", ""]
    if result.not_at_rest:
        lines += ["## Experiments that did not start from rest", "",
                  not_at_rest_line(result.not_at_rest, result.speed_unit), ""]
    if result.failures:
        lines += ["## Fits that failed", ""]
        lines += [f"- {k}: {v}" for k, v in result.failures.items()]
        lines.append("")
    if result.validation:
        v = result.validation
        lines += [f"## Validation on {v['source']}", "", f"{v['n_samples']} samples not used "
                  "by the fit; simulation fit %, RMSE, and the residual tests (χ² p-values, "
                  "fail below 0.01).", "", "| estimate | " + " | ".join(VALIDATION_COLUMNS)
                  + " |", "|---|" + "---|" * len(VALIDATION_COLUMNS)]
        lines += [f"| {LABELS.get(n, n)} | " + " | ".join(c) + " |"
                  for n, c in validation_rows(result)]
        lines.append("")
        notes = validation_notes(result)
        if notes:
            lines += [f"- {n}" for n in notes] + [""]
    warnings = warning_lines(result)
    if warnings:
        lines += ["## Warnings", ""] + [f"- {w}" for w in warnings] + [""]
    path = folder / "report.md"
    atomic_write(path, "\n".join(lines))
    return path
