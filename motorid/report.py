"""Presenting a study: the console table, ``report.md`` and its PNG plots (matplotlib).

The table puts, for every estimate, ``theta`` (motorid's convention ``[a1 … a_na, b1 …
b_nb]``), its RMSE of one-step prediction and of simulation on all the data, the static gain
and, for simulated rigs, the distance to the true parameters. For the paper's config it
also shows the paper's own eq. (14)–(16) (converted from its ``P = [−a1, −a2, b1, b2]``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from motorid.analysis import LABELS, PAPER_RESULTS, StudyResult

__all__ = ["results_rows", "print_results", "not_at_rest_line", "markdown_table",
           "write_report", "write_results", "plot_step", "plot_estimates", "plot_experiment",
           "BIAS_NOTE"]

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
                         "theta": _paper_theta(pr["P"]), "rmse_prediction": pr["rmse"],
                         "rmse_simulation": None, "static_gain": None, "theta_error": None,
                         "source": "paper"})
    models = dict(result.models)
    names = [n for n in _ORDER if n in models or (n == "true" and result.true)]
    names += [n for n in models if n not in names]
    for name in names:
        if name == "true":
            theta = result.true["theta"]
        else:
            theta = np.asarray(models[name].theta).tolist()
        m = result.metrics.get(name, {})
        label = LABELS.get(name, name)
        if name == "mean":
            label = f"{label}, N = {int(np.count_nonzero(result.ok))}"
        rows.append({"key": name, "label": label, "theta": theta,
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


def not_at_rest_line(rows: list[dict[str, Any]]) -> str:
    """One sentence naming the experiments that started with the motor still turning."""
    worst = max(rows, key=lambda r: r["share_of_peak"])
    ids = ", ".join(str(r["experiment"]) for r in rows[:8]) + (" …" if len(rows) > 8 else "")
    return (f"{len(rows)} experiment(s) ({ids}) started with the motor still turning (up to "
            f"{worst['start_speed']:.3g} rad/s, {100 * worst['share_of_peak']:.0f} % of the peak "
            "speed); IV, SRIV and OE assume each experiment starts from rest: lengthen "
            "[experiment] rest, or start a recorded file where the motor stands still")


def print_results(result: StudyResult, console: Any = None, title: str | None = None) -> None:
    """Print the side-by-side table with rich."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    if console is None:
        import shutil

        console = Console(width=max(120, shutil.get_terminal_size((120, 24)).columns))
    names = result.param_names
    table = Table(title=title or f"identified models (na={result.na}, nb={result.nb}, "
                                 f"nk={result.nk}, h={result.dt:g} s)")
    table.add_column("estimate", no_wrap=True)
    for p in names:
        table.add_column(p, justify="right")
    table.add_column("RMSE pred", justify="right")
    table.add_column("RMSE sim", justify="right")
    table.add_column("gain", justify="right")
    if result.true is not None:
        table.add_column("‖θ−θ₀‖", justify="right")
    for row in results_rows(result):
        label = SHORT.get(row["key"], row["label"])
        if row["key"] == "mean":
            label = f"mean of {int(np.count_nonzero(result.ok))} LS (paper)"
        cells = [label] + [_fmt(v) for v in row["theta"]]
        cells += [_fmt(row["rmse_prediction"]), _fmt(row["rmse_simulation"]),
                  _fmt(row["static_gain"])]
        if result.true is not None:
            cells.append(_fmt(row["theta_error"]))
        style = "dim" if row["source"] == "paper" else ("bold" if row["key"] == "true" else None)
        table.add_row(*cells, style=style)
    console.print(table)
    if result.paper:
        console.print("[dim]The paper prints P = [−a1, −a2, b1, b2]; its rows are converted to "
                      "θ. Its RMSE is of prediction; ours (RMSE pred) is of one-step "
                      "prediction, RMSE sim of simulation from u alone, both on the rows "
                      "the fit uses (k ≥ max(na, nk + nb − 1)).[/dim]")
    if "mean" in result.models and any(m in result.models for m in ("iv", "sriv", "oe")):
        console.print(f"[yellow]Note:[/yellow] {BIAS_NOTE}")
    if result.not_at_rest:
        console.print(f"[yellow]Warning:[/yellow] {escape(not_at_rest_line(result.not_at_rest))}")
    for what, why in list(result.failures.items())[:5]:
        console.print(f"[red]fit failed[/red] {what}: {why}")


def markdown_table(result: StudyResult) -> str:
    """The results table in Markdown."""
    names = result.param_names
    head = ["estimate", *names, "RMSE pred", "RMSE sim", "gain"]
    if result.true is not None:
        head.append("‖θ−θ₀‖")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in results_rows(result):
        cells = [row["label"]] + [_fmt(v) for v in row["theta"]]
        cells += [_fmt(row["rmse_prediction"]), _fmt(row["rmse_simulation"]),
                  _fmt(row["static_gain"])]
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


_STYLE = {"true": dict(color="tab:red", ls="-.", lw=2.0), "first": dict(color="k", ls="--"),
          "mean": dict(color="tab:green", ls="-", lw=2.0), "arx": dict(color="tab:purple", ls=":"),
          "iv": dict(color="tab:orange", ls="-"), "sriv": dict(color="tab:brown", ls="-"),
          "oe": dict(color="tab:blue", ls="-"), "noise_free": dict(color="tab:gray", ls=":")}


def plot_step(result: StudyResult, path: Path) -> Path:
    """Step responses of the true and estimated models (the paper's Figures 4–5)."""
    plt = _pyplot()
    steps = result.step_responses()
    fig, ax = plt.subplots(figsize=(7, 4))
    t = steps.pop("t")
    for name in [n for n in _ORDER if n in steps] + [n for n in steps if n not in _ORDER]:
        ax.step(t, steps[name], where="post", label=LABELS.get(name, name),
                **_STYLE.get(name, {}))
    if result.continuous_step is not None:
        tc, yc = result.continuous_step
        ax.plot(tc, yc, color="tab:gray", lw=1, label=LABELS["continuous"])
    ax.set_xlabel("time since the unit step (s)")
    ax.set_ylabel("speed (rad/s per V)")
    ax.set_title("unit-step response: true vs estimated models")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_estimates(result: StudyResult, path: Path) -> Path:
    """Per-experiment LS estimates, their running mean ± std, pooled fits and the truth."""
    plt = _pyplot()
    names = result.param_names
    th = result.thetas[result.ok]
    idx = np.asarray(result.experiment_ids)[result.ok]
    ncol = 2
    nrow = int(np.ceil(len(names) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(9, 2.6 * nrow), squeeze=False, sharex=True)
    n = np.arange(1, len(th) + 1)[:, None]
    mean = np.cumsum(th, axis=0) / n if len(th) else th
    sq = np.cumsum(th**2, axis=0) / n if len(th) else th
    with np.errstate(invalid="ignore"):
        std = np.sqrt(np.clip(sq - mean**2, 0, None) * n / np.maximum(n - 1, 1))
    for j, p in enumerate(names):
        ax = axes[j // ncol][j % ncol]
        if len(th):
            ax.plot(idx, th[:, j], ".", color="0.6", ms=3, label="one experiment (LS)")
            ax.plot(idx, mean[:, j], color="tab:green", lw=2, label="running mean (paper)")
            ax.fill_between(idx, mean[:, j] - std[:, j], mean[:, j] + std[:, j],
                            color="tab:green", alpha=0.15, label="mean ± std")
        for name in ("iv", "sriv", "oe"):
            if name in result.models:
                ax.axhline(result.models[name].theta[j], label=f"pooled {name.upper()}",
                           **{k: v for k, v in _STYLE[name].items() if k != "ls"}, ls="--",
                           lw=1)
        if result.true is not None and len(result.true["theta"]) == len(names):
            ax.axhline(result.true["theta"][j], color="tab:red", ls="-.", lw=1.5, label="true")
        ax.set_ylabel(p)
        ax.grid(alpha=0.3)
    for j in range(len(names), nrow * ncol):
        axes[j // ncol][j % ncol].axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("experiment")
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle("estimates converging over experiments")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_experiment(result: StudyResult, t: np.ndarray, u: np.ndarray, y: np.ndarray,
                    path: Path) -> Path:
    """One experiment: input, measured speed and the preferred model's simulated output."""
    plt = _pyplot()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 4.5), sharex=True)
    tt = t - t[0]
    a1.step(tt, u, where="post", color="tab:gray")
    a1.set_ylabel("u (V)")
    a2.plot(tt, y, ".", color="k", ms=3, label="measured")
    name = result.preferred()
    if name is not None:
        a2.plot(tt, result.models[name].simulate(u), color="tab:blue",
                label=f"{LABELS.get(name, name)}, simulated")
    if result.true is not None:
        a2.plot(tt, result.true["model"].simulate(u), color="tab:red", ls="-.", label="true")
    a2.set_ylabel("y (rad/s)")
    a2.set_xlabel("time since the experiment's start (s)")
    a2.legend(fontsize=8)
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
    a1.set_title("first experiment: model vs measurement")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_results(folder: Path, result: StudyResult, meta: dict[str, Any],
                  plots: bool = True) -> None:
    """Write a study's results into its session folder: ``models.json``, ``models.mat``
    and ``report.md`` with its plots."""
    from motorid.export import export_mat
    from motorid.session import write_models

    write_models(folder, result.to_dict())
    models = dict(result.models)
    if result.true is not None:
        models["true"] = result.true["model"]
    export_mat(models, Path(folder) / "models.mat", physical=result.physical)
    write_report(folder, result, meta, plots=plots)


def write_report(folder: Path, result: StudyResult, meta: dict[str, Any],
                 plots: bool = True) -> Path:
    """Write ``report.md`` (and its PNGs) into a session folder."""
    folder = Path(folder)
    first = result.example
    images = []
    if plots:
        images.append(("Unit-step response of the true and estimated models",
                       plot_step(result, folder / "step_response.png").name))
        if np.count_nonzero(result.ok):
            images.append(("Estimates over experiments",
                           plot_estimates(result, folder / "estimates.png").name))
        if first is not None and len(first[0]) > 1:
            images.append(("First experiment",
                           plot_experiment(result, *first, folder / "experiment.png").name))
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
                  f"static gain {_fmt(summ['static_gain'])} (rad/s)/V, time constants {tcs} s.",
                  ""]
    for caption, name in images:
        lines += [f"![{caption}]({name})", ""]
    lines += ["Open the recording with `motorid view " + str(folder) + "`; re-fit with "
              "`motorid fit " + str(folder) + "`.", ""]
    if result.not_at_rest:
        lines += ["## Experiments that did not start from rest", "",
                  not_at_rest_line(result.not_at_rest), ""]
    if result.failures:
        lines += ["## Fits that failed", ""]
        lines += [f"- {k}: {v}" for k, v in result.failures.items()]
        lines.append("")
    path = folder / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
