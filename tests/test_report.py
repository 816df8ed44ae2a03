"""Report: the paper's rows beside ours, report.md with its plots, MATLAB export."""

from __future__ import annotations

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
    return result, runner.records[0]


def test_paper_rows_are_converted_from_p(paper_result):
    result, _ = paper_result
    rows = {r["key"]: r for r in results_rows(result)}
    assert rows["paper_mean"]["theta"] == [-0.8616, 0.0967, 0.0476, 0.0462]
    assert rows["paper_single"]["rmse_prediction"] == 3.35e-2
    assert rows["paper_noise_free"]["rmse_prediction"] == 3.9426e-17
    assert rows["true"]["theta"] == result.true["theta"]
    assert rows["oe"]["theta_error"] == result.metrics["oe"]["theta_error"]


def test_console_table_and_markdown(paper_result):
    from rich.console import Console

    result, _ = paper_result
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
    result, first = paper_result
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


def test_mat_export_has_a_b_ts_per_method(paper_result, tmp_path):
    result, _ = paper_result
    path = export_mat({**result.models, "true": result.true["model"]}, tmp_path / "m.mat")
    mat = loadmat(path)
    for name in ("arx", "iv", "sriv", "oe", "mean", "true"):
        s = mat[name][0, 0]
        m = result.models.get(name) or result.true["model"]
        np.testing.assert_array_equal(s["A"].ravel(), np.r_[1.0, m.theta[:2]])
        np.testing.assert_array_equal(s["B"].ravel(), np.r_[0.0, m.theta[2:]])
        assert float(s["Ts"].ravel()[0]) == 0.1
        assert str(s["method"].ravel()[0]) == m.method
