"""Report: the paper's rows beside ours, report.md with its plots, MATLAB export."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.io import loadmat

from motorid.config import load_config
from motorid.export import export_mat
from motorid.report import markdown_table, print_results, results_rows, write_report
from motorid.runner import Runner
from motorid.transport.sim import SimTransport


@pytest.fixture(scope="module")
def paper_result():
    cfg = load_config("paper").with_overrides(experiments=5)
    transport = SimTransport(config=cfg)
    with transport:
        runner = Runner(transport, cfg)
        result = runner.run()
    return result, runner.records[0], runner.records


def test_paper_rows_are_converted_from_p(paper_result):
    result = paper_result[0]
    rows = {r["key"]: r for r in results_rows(result)}
    assert rows["paper_mean"]["theta"] == [-0.8616, 0.0967, 0.0476, 0.0462]
    assert rows["paper_single"]["rmse_prediction"] == 3.35e-2
    assert rows["paper_noise_free"]["rmse_prediction"] == 3.9426e-17
    assert rows["true"]["theta"] == result.true["theta"]
    assert rows["oe"]["theta_error"] == result.metrics["oe"]["theta_error"]


def test_console_table_and_markdown(paper_result):
    from rich.console import Console

    result = paper_result[0]
    console = Console(record=True, width=140)
    print_results(result, console=console)
    text = console.export_text()
    assert "paper (16) mean of 200" in text and "mean of 5 LS (paper)" in text
    assert "biased" in text
    md = markdown_table(result)
    lines = md.splitlines()
    assert lines[0].startswith("| estimate | a1 | a2 | b1 | b2 |")
    assert len(lines) == 2 + len(results_rows(result))


def test_report_md_with_plots(paper_result, tmp_path):
    result, first, _ = paper_result
    meta = {"id": "x", "status": "complete", "transport": {"name": "sim", "device": {}},
            "samples": {"received": 160, "planned": 160, "experiments_planned": 5},
            "gaps": {"total": 0}}
    assert result.example is not None  # the analysis keeps the first recorded experiment
    np.testing.assert_array_equal(result.example[1], first.u)
    path = write_report(tmp_path, result, meta)
    text = path.read_text()
    assert "status: **complete**" in text and "| output error (OE) |" in text
    for png in ("step_response.png", "estimates.png", "experiment.png"):
        assert f"]({png})" in text
        assert (tmp_path / png).stat().st_size > 10_000


def test_console_table_has_fit_percent_and_parameter_std(paper_result):
    from rich.console import Console

    result = paper_result[0]
    console = Console(record=True, width=200)
    print_results(result, console=console)
    text = console.export_text()
    assert "fit %" in text
    oe = result.models["oe"]
    row = next(ln for ln in text.splitlines() if "pooled OE" in ln)
    assert f"{oe.theta[0]:.4f} ± {oe.theta_std[0]:.2g}" in row
    assert f"{result.metrics['oe']['fit_percent']:.2f}" in row
    mean = result.models["mean"]
    row = next(ln for ln in text.splitlines() if "LS (paper)" in ln)
    assert f"± {mean.theta_sem[0]:.2g}" in row  # the mean's ±: its standard error


def test_mat_export_is_idpoly_and_iddata_shaped(paper_result, tmp_path):
    result = paper_result[0]
    records = paper_result[2]
    path = export_mat({**result.models, "true": result.true["model"]}, tmp_path / "m.mat",
                      records=records, dt=result.dt)
    mat = loadmat(path)
    for name in ("arx", "iv", "mean", "oe", "sriv", "true"):
        s = mat[name][0, 0]
        m = result.models.get(name) or result.true["model"]
        a = np.r_[1.0, m.theta[:2]]
        if name in ("oe", "sriv", "true"):  # output error: B/F, A = 1
            np.testing.assert_array_equal(s["F"].ravel(), a)
            np.testing.assert_array_equal(s["A"].ravel(), [1.0])
            assert str(s["Structure"][0]) == "oe"
            assert [str(x[0]) for x in s["ParameterNames"].ravel()] == ["f1", "f2", "b1", "b2"]
        else:
            np.testing.assert_array_equal(s["A"].ravel(), a)
            np.testing.assert_array_equal(s["F"].ravel(), [1.0])
        np.testing.assert_array_equal(s["B"].ravel(), np.r_[0.0, m.theta[2:]])
        assert float(s["Ts"].ravel()[0]) == 0.1
        assert str(s["method"].ravel()[0]) == m.method
        assert str(s["InputUnit"][0]) == "V" and str(s["OutputUnit"][0]) == "rad/s"
        if name != "true":
            np.testing.assert_allclose(s["Covariance"], m.covariance, rtol=1e-15)
            nv = float(s["NoiseVariance"].ravel()[0])
            assert nv == pytest.approx(m.noise_variance, nan_ok=True)
    data = mat["data"][0, 0]
    assert data["y"].shape == (1, len(records)) and float(data["Ts"].ravel()[0]) == 0.1
    for i, r in enumerate(records):
        np.testing.assert_array_equal(data["y"][0, i].ravel(), r.y)
        np.testing.assert_array_equal(data["u"][0, i].ravel(), r.u)


def _overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


EXPECTED_SERIES = {
    "step_response.png": ["true model", "pooled OE", "mean of LS (paper)", "continuous model"],
    "estimates.png": ["pooled OE, first n", "pooled IV, first n", "pooled SRIV, first n",
                      "mean of LS (paper), first n", "true ± √CRB", "√trace CRB"],
    "validation.png": ["measured (held out)", "pooled OE: fit", "true model: fit"],
    "residuals.png": ["pooled OE (", "99 % band"],
    "experiment.png": ["measured", "pooled OE, simulated", "true model, simulated"],
    "bode.png": ["true model", "pooled OE", "pooled IV"],
    "poles_zeros.png": ["unit circle", "pooled OE: poles"],
}


def test_every_png_has_its_series_and_a_legend_off_the_data(paper_result, tmp_path):
    from motorid.analysis import study_views
    from motorid.report import figures

    result, _, records = paper_result
    views = study_views(records, result)
    figs = figures(result, views)
    assert set(figs) == set(EXPECTED_SERIES)
    for name, (_caption, fig) in figs.items():
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        legends = fig.legends + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
        assert len(legends) == 1, name
        box = legends[0].get_window_extent(renderer)
        labels = [t.get_text() for t in legends[0].get_texts()]
        for want in EXPECTED_SERIES[name]:
            assert any(want in lab for lab in labels), (name, want, labels)
        for ax in fig.axes:
            assert not _overlaps(box, ax.get_window_extent(renderer)), (name, ax.get_title())
            for line in ax.get_lines():
                # every drawn series is inside the figure, and the true and final pooled
                # values of the estimates are inside their axes
                assert line.get_visible()
        fig.savefig(tmp_path / name, dpi=60)
        import matplotlib.pyplot as plt

        plt.close(fig)
    # estimates.png: the truth and every pooled estimate lie inside each parameter's axes
    fig = figures(result, views)["estimates.png"][1]
    for j, ax in enumerate(fig.axes[:4]):
        lo, hi = ax.get_ylim()
        assert lo < result.true["theta"][j] < hi
        for m in ("arx", "iv", "sriv", "oe", "mean"):
            assert lo < result.models[m].theta[j] < hi, (m, j)


def test_step_error_panel_is_log_and_shows_the_contrast(paper_result):
    from motorid.report import figure_step

    result, _ = paper_result[:2]
    fig = figure_step(result)
    err = fig.axes[1]
    assert err.get_yscale() == "log"
    lines = {ln.get_color(): ln for ln in err.get_lines()}
    from motorid.colors import color

    # the paper's mean of LS is further from the truth than output error, sample by sample
    mean = np.asarray(lines[color("mean")].get_ydata())
    oe = np.asarray(lines[color("oe")].get_ydata())
    assert np.sqrt(np.mean(mean**2)) > 2 * np.sqrt(np.mean(oe**2))
    # discrete responses are drawn at their sample instants, where the continuous one passes
    top = fig.axes[0]
    true_line = next(ln for ln in top.get_lines() if ln.get_label() == "true model")
    t = np.asarray(true_line.get_xdata())
    np.testing.assert_allclose(t, np.arange(len(t)) * result.dt)
    tc, yc = result.continuous_step
    np.testing.assert_allclose(np.interp(t, tc, yc), true_line.get_ydata(), atol=1e-9)


def test_refit_keeps_the_estimates_it_does_not_compute(paper_result, tmp_path):
    import json

    from motorid.report import keep_earlier_estimates
    from motorid.session import write_models

    result, _ = paper_result[:2]
    write_models(tmp_path, result.to_dict())
    only = copy.copy(result)
    only.models = {k: v for k, v in result.models.items() if k not in ("iv", "sriv")}
    only.methods = ["arx", "oe"]
    only.metrics = {k: v for k, v in result.metrics.items() if k not in ("iv", "sriv")}
    note = keep_earlier_estimates(tmp_path, only)
    assert note == "kept the earlier IV, SRIV estimate(s) in models.json"
    np.testing.assert_array_equal(only.models["iv"].theta, result.models["iv"].theta)
    assert only.metrics["sriv"] == json.loads(json.dumps(result.metrics["sriv"]))
    assert only.methods == ["arx", "oe", "iv", "sriv"]
    other = copy.copy(result)
    other.na = 1
    note = keep_earlier_estimates(tmp_path, other)
    kept = list(tmp_path.glob("models-*.json"))
    assert len(kept) == 1 and note.endswith(kept[0].name)
    assert json.loads(kept[0].read_text())["orders"] == {"na": 2, "nb": 2, "nk": 1}


def test_a_narrow_console_splits_the_table_and_squeezes_no_column(paper_result):
    from rich.console import Console

    result = paper_result[0]
    console = Console(record=True, width=80)
    print_results(result, console=console)
    text = console.export_text()
    assert "┃┃" not in text and "││" not in text and "…" not in text
    for head in ("estimate", "a1", "a2", "b1", "b2", "fit %", "RMSE pred", "RMSE sim", "gain"):
        assert f" {head} " in text, head
    assert max(len(ln) for ln in text.splitlines()) <= 80
    oe = result.models["oe"]
    fit_row = [ln for ln in text.splitlines() if "pooled OE" in ln][-1]
    assert f"{result.metrics['oe']['fit_percent']:.2f}" in fit_row
    assert f"{oe.theta[0]:.4f}" in text


def test_the_not_at_rest_warning_speaks_of_the_datas_unit():
    from motorid.report import not_at_rest_line

    rows = [{"experiment": 3, "start_speed": 0.00685, "share_of_peak": 0.05}]
    assert "up to 0.00685 rad/s, 5 % of the peak" in not_at_rest_line(rows)
    line = not_at_rest_line(rows, None)
    assert "up to 0.00685 in the units of y, 5 %" in line and "rad/s" not in line


def test_the_preferred_estimate_says_that_friction_biases_the_linear_gain(paper_result,
                                                                         tmp_path):
    from motorid.ident import Experiment
    from motorid.ident.physical import Structure, fit_physical, simulate_physical

    st = Structure(friction="coulomb")
    truth = {"R": 1.348, "L": 0.5, "K": 0.1, "J": 0.01, "b": 0.178, "Fc": 0.004}
    rng = np.random.default_rng(2)
    u = [np.repeat(rng.choice([-1.0, 0.4, 1.0], 40), 25) for _ in range(2)]
    exps = [Experiment(x, simulate_physical(st, truth, x, 0.01), 0.01) for x in u]
    result = copy.copy(paper_result[0])
    result.physical = fit_physical(exps, st, known={"R": 1.348})
    meta = {"id": "x", "status": "complete"}
    text = write_report(tmp_path, result, meta, plots=False).read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("Preferred estimate"))
    gain = result.physical["gain"]
    assert "The linear models leave out Coulomb friction, which bias their gain" in line
    assert f"G0 = {gain.value:.4f} {gain.unit}" in line
    plain = write_report(tmp_path, paper_result[0], meta, plots=False).read_text()
    assert "leave out" not in plain


def test_a_period_from_a_time_column_prints_rounded():
    from motorid.report import format_period

    assert format_period(1e-3) == "dt = 0.001 s"
    assert format_period(0.000999984) == "dt ≈ 0.001 s"      # the EMPS's median step
    assert format_period(0.1, "h", "") == "h=0.1 s"
