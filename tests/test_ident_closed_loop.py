"""Closed-loop data are recognised: the input reacts to earlier output noise."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import lfilter

from motorid.analysis import analyse, warning_lines
from motorid.cli import main
from motorid.config import FitConfig
from motorid.ident import Experiment, fit
from motorid.ident.diagnostics import diagnose
from motorid.ident.metrics import FEEDBACK_P_VALUE, feedback_test, residuals
from motorid.ident.study import paper_step_input, paper_true_model
from motorid.signals import PRBS
from motorid.sink import ExperimentRecord

TRUTH = paper_true_model()


def _p_controlled(n: int, kp: float, rng: np.random.Generator, noise: float = 0.1,
                  pole: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """The paper's motor under ``u = kp (r − y)``, PRBS setpoint, AR(1) output noise."""
    r = PRBS(order=9, clock_period=5).generate(n)
    v = lfilter([1.0], [1.0, -pole], noise * rng.standard_normal(n))
    a, b = TRUTH.a, TRUTH.b
    x, y, u = np.zeros(n), np.zeros(n), np.zeros(n)
    for k in range(n):
        x[k] = (-a[1] * (x[k - 1] if k else 0.0) - a[2] * (x[k - 2] if k > 1 else 0.0)
                + b[1] * (u[k - 1] if k else 0.0) + b[2] * (u[k - 2] if k > 1 else 0.0))
        y[k] = x[k] + v[k]
        u[k] = kp * (r[k] - y[k])
    return u, y


def test_a_p_controller_with_coloured_noise_is_recognised():
    u, y = _p_controlled(4000, 2.0, np.random.default_rng(1))
    e = Experiment(u, y, 0.1)
    oe = fit(e)
    assert abs(oe.static_gain / TRUTH.static_gain - 1) > 0.1        # OE is biased here ...
    found = {f.kind: f for f in diagnose({"arx": fit(e, method="arx"), "oe": oe}, [e])}
    loop = found["closed_loop"]                                    # ... and it is said
    assert loop.details["p_value"] < 1e-6
    assert "only OE (if the output noise is white — its residuals here are not)" in loop.message
    assert "IV and SRIV do not" in loop.message and "\n" not in loop.message


@pytest.mark.parametrize("pole", [0.0, 0.9])
def test_open_loop_data_are_not_taken_for_closed_loop(pole):
    # white or coloured output noise, a PRBS that holds each level for 5 samples: the
    # input is independent of the noise, whatever the model's own error
    rng = np.random.default_rng(2)
    u = PRBS(order=9, clock_period=5).generate(4000)
    y = TRUTH.simulate(u) + lfilter([1.0], [1.0, -pole], 0.05 * rng.standard_normal(4000))
    e = Experiment(u, y, 0.1)
    for method in ("arx", "oe"):       # (least squares is biased: its error is in e)
        test = feedback_test(residuals(fit(e, method=method), e), u[2:])
        assert test.p_value > FEEDBACK_P_VALUE, (method, test.p_value)
    assert not [f for f in diagnose({"oe": fit(e)}, [e]) if f.kind == "closed_loop"]


def test_the_papers_steps_are_not_taken_for_closed_loop():
    rng = np.random.default_rng(3)
    u = np.tile(paper_step_input(), (200, 1))
    y = TRUTH.simulate(u) + 0.012 * rng.standard_normal(u.shape)
    records = [ExperimentRecord(i, None, np.arange(32), 0.1 * np.arange(32), u[i], y[i])
               for i in range(200)]
    result = analyse(records, FitConfig(), 0.1)
    assert result.findings == [] and warning_lines(result) == []


def test_fit_csv_prints_the_one_line_warning(tmp_path, capsys):
    u, y = _p_controlled(3000, 2.0, np.random.default_rng(4))
    path = tmp_path / "loop.csv"
    np.savetxt(path, np.column_stack([u, y]), delimiter=",", header="u,y", comments="")
    assert main(["fit", "--csv", str(path), "--u", "u", "--y", "y", "--dt", "0.1"]) == 0
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if "closed-loop" in ln]
    assert len(lines) == 1 and lines[0].startswith("Warning: the data look closed-loop")


def test_an_open_loop_run_with_unmodelled_friction_is_not_taken_for_closed_loop(tmp_path,
                                                                                 capsys):
    # uno-drift: Coulomb friction and a dead zone the linear model misses, the same PRBS in
    # all 20 experiments; its feedback test gives p ≈ 5e-5 (above the threshold)
    assert main(["run", "--sim", "--config", "uno-drift", "--out", str(tmp_path),
                 "--no-plots"]) == 0
    out = capsys.readouterr()
    assert "closed-loop" not in out.out + out.err
    assert "mean squared residual" in out.out + out.err   # the real mismatch is still said
