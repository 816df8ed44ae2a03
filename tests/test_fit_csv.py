"""`motorid fit --csv` on data motorid did not record: the EMPS benchmark (real Maxon motor)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from motorid.cli import main
from motorid.datasets import shipped_datasets

EMPS = shipped_datasets()["emps"]
"""The EMPS estimation set shipped with motorid (DATA_EMPS.csv.gz)."""


def test_emps_velocity_from_position_gives_a_first_order_model(tmp_path, capsys):
    csv = EMPS
    out = tmp_path / "emps.json"
    code = main(["fit", "--csv", str(csv), "--u", "vir", "--y", "qm", "--t", "t",
                 "--derivative", "--orders", "1", "1", "1", "--method", "arx", "oe",
                 "--save", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "24841 samples" in printed and "pooled OE" in printed
    m = json.loads(out.read_text())
    assert m["dt"] == pytest.approx(1e-3, rel=1e-4)
    assert set(m["models"]) == {"arx", "oe"}
    assert m["experiments"][0]["n_samples"] == 24841
    for name in ("arx", "oe"):
        a1 = m["models"][name]["theta"][0]
        assert -1 < a1 < 0  # one stable real pole
        tau = -m["dt"] / np.log(-a1)
        gain = m["metrics"][name]["static_gain"]
        # the benchmark's rigid model: M / Fv ≈ 0.47 s and gτ / Fv ≈ 0.17 (m/s)/V; with
        # Coulomb friction and the closed loop, the linear fit lands below both
        assert 0.1 < tau < 1.0 and 0.04 < gain < 0.2
    # the model explains the measured velocity: simulation error well below its spread
    qm = np.loadtxt(csv, delimiter=",", skiprows=2, usecols=2)
    v = np.gradient(qm, 1e-3)
    assert m["metrics"]["oe"]["rmse_simulation"] < 0.3 * np.std(v)


def test_csv_needs_exactly_one_time_base(capsys):
    csv = EMPS
    assert main(["fit", "--csv", str(csv), "--u", "vir", "--y", "qm"]) == 2
    assert "exactly one of --dt" in capsys.readouterr().err


def test_dcmotor_generator_by_column_index_and_dt(datasets_dir, tmp_path, capsys):
    csv = datasets_dir / "dcmotor-generator" / "decimated500.csv"
    out = tmp_path / "gen.json"
    code = main(["fit", "--csv", str(csv), "--u", "1", "--y", "2", "--dt", "1",
                 "--orders", "1", "1", "1", "--method", "arx", "--save", str(out)])
    assert code == 0
    assert "1000 samples" in capsys.readouterr().out
    m = json.loads(out.read_text())
    assert m["experiments"][0]["n_samples"] == 1000
    assert abs(m["models"]["arx"]["theta"][0]) < 1  # a stable first-order fit


def test_oe_is_fitted_where_sriv_fails_on_too_high_orders(tmp_path, capsys):
    # the EMPS velocity is close to first order: at (2, 2, 1) SRIV ends with a pole outside
    # the unit circle, and OE must still be fitted (from the IV or least-squares start)
    csv = EMPS
    out = tmp_path / "emps2.json"
    code = main(["fit", "--csv", str(csv), "--u", "vir", "--y", "qm", "--t", "t",
                 "--derivative", "--orders", "2", "2", "1", "--method", "arx", "sriv", "oe",
                 "--save", str(out)])
    assert code == 0
    m = json.loads(out.read_text())
    assert "sriv" in m["failures"] and "unstable" in m["failures"]["sriv"]
    assert "oe" in m["models"] and "oe" not in m["failures"]
    poles = np.roots([1.0, *m["models"]["oe"]["theta"][:2]])
    assert np.all(np.abs(poles) < 1)
    assert m["metrics"]["oe"]["rmse_simulation"] <= m["metrics"]["arx"]["rmse_simulation"]


def test_emps_is_recognised_as_closed_loop_data_that_starts_moving(datasets_dir, tmp_path,
                                                                   capsys):
    # the benchmark was measured under a cascaded P/PD position controller, and its file
    # starts with the motor already moving at 7 mm/s under 2.5 V
    csv = EMPS
    out = tmp_path / "emps.json"
    assert main(["fit", "--csv", str(csv), "--u", "vir", "--y", "qm", "--t", "t",
                 "--derivative", "--orders", "1", "1", "1", "--method", "arx", "oe",
                 "--save", str(out)]) == 0
    printed = capsys.readouterr().out
    m = json.loads(out.read_text())
    kinds = {f["kind"]: f for f in m["findings"]}
    assert kinds["closed_loop"]["details"]["p_value"] < 1e-10
    assert "closed-loop" in printed and "only OE" in printed
    assert m["initial_states"]["not_at_rest"] == 1
    assert m["not_at_rest"][0]["start_speed"] > 0.005
    assert "integrator" not in kinds        # velocity: no pole at z = 1


# -- files motorid did not record, made in the test ------------------------------------------

def _write_csv(path, columns: dict[str, np.ndarray]) -> None:
    np.savetxt(path, np.column_stack(list(columns.values())), delimiter=",",
               header=",".join(columns), comments="")


def _paper_prbs(n: int, seed: int, sigma: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    from motorid.ident.study import paper_true_model
    from motorid.signals import PRBS

    u = PRBS(order=8, clock_period=2, seed=1 + seed).generate(n)
    y = paper_true_model().simulate(u) + sigma * np.random.default_rng(seed).standard_normal(n)
    return u, y


def test_validate_scores_every_model_on_a_held_out_file(tmp_path, capsys):
    u, y = _paper_prbs(2000, 0)
    uv, yv = _paper_prbs(1500, 1)
    _write_csv(tmp_path / "train.csv", {"u": u, "y": y})
    _write_csv(tmp_path / "test.csv", {"u": uv, "y": yv})
    out = tmp_path / "m.json"
    assert main(["fit", "--csv", str(tmp_path / "train.csv"), "--u", "u", "--y", "y",
                 "--dt", "0.1", "--validate", str(tmp_path / "test.csv"), "--save",
                 str(out)]) == 0
    printed = capsys.readouterr().out
    assert "validation on" in printed and "1500 samples" in printed
    v = json.loads(out.read_text())["validation"]
    assert v["n_samples"] == 1500 and set(v["models"]) >= {"arx", "iv", "sriv", "oe"}
    oe, arx = v["models"]["oe"], v["models"]["arx"]
    assert oe["n_samples"] == 1500 - 2          # the rows after the lags
    # OE simulates the held-out speed to the noise: fit > 90 %, RMSE ≈ σ, white residuals
    assert oe["fit_percent"] > 90 and oe["rmse_simulation"] == pytest.approx(0.01, rel=0.1)
    assert oe["whiteness"]["passed"] and oe["independence"]["passed"]
    # least squares, biased by the output noise, leaves dynamics in its residuals
    assert arx["rmse_simulation"] > oe["rmse_simulation"]
    assert not arx["independence"]["passed"]


def test_a_file_of_several_experiments_is_fitted_as_several_records(tmp_path):
    from motorid.ident import Experiment, fit

    parts = [_paper_prbs(n, s) for s, n in enumerate((400, 300, 500))]
    run = np.concatenate([np.full(len(p[0]), 7 + i) for i, p in enumerate(parts)])
    t = np.concatenate([0.1 * np.arange(len(p[0])) for p in parts])   # restarts each time
    _write_csv(tmp_path / "runs.csv", {"run": run, "t": t,
                                      "u": np.concatenate([p[0] for p in parts]),
                                      "y": np.concatenate([p[1] for p in parts])})
    out = tmp_path / "runs.json"
    assert main(["fit", "--csv", str(tmp_path / "runs.csv"), "--u", "u", "--y", "y", "--t", "t",
                 "--experiment-column", "run", "--method", "arx", "oe", "--save",
                 str(out)]) == 0
    m = json.loads(out.read_text())
    assert [(e["experiment"], e["n_samples"]) for e in m["experiments"]] == [
        (7, 400), (8, 300), (9, 500)]
    pooled = fit([Experiment(u, y, 0.1) for u, y in parts])
    np.testing.assert_allclose(m["models"]["oe"]["theta"], pooled.theta, atol=1e-10)
    # never spliced: the concatenated record would add rows across the boundaries
    assert m["models"]["oe"]["n_samples"] == 1200 - 3 * 2


def test_detrend_removes_an_offset(tmp_path, capsys):
    # a speed sensor with a +50 rad/s offset and a drive with a 0.5 V bias: the data do not
    # start at rest, and the offsets are not part of the motor
    from motorid.ident.study import paper_true_model

    u, y = _paper_prbs(3000, 2)
    _write_csv(tmp_path / "offset.csv", {"u": u + 0.5, "y": y + 50.0 + 0.4 * 0.5})
    args = ["fit", "--csv", str(tmp_path / "offset.csv"), "--u", "u", "--y", "y", "--dt", "0.1",
            "--method", "oe", "--json"]
    assert main(args) == 0
    raw = json.loads(capsys.readouterr().out)
    assert main([*args, "--detrend"]) == 0
    doc = json.loads(capsys.readouterr().out)
    gain = paper_true_model().static_gain
    assert abs(raw["metrics"]["oe"]["static_gain"] / gain - 1) > 0.2
    assert abs(doc["metrics"]["oe"]["static_gain"] / gain - 1) < 0.01
    assert doc["detrended"]["y_mean"][0] == pytest.approx(50.2 + np.mean(y), abs=1e-9)
    assert doc["initial_states"]["not_at_rest"] == 1


def test_detrend_on_the_dc_motor_generator_file(datasets_dir, tmp_path, capsys):
    # its output sits at −144 with the input at 0 V: fitted as is, the offset is taken for
    # dynamics; detrended, the model simulates the held-out half better
    rows = np.loadtxt(datasets_dir / "dcmotor-generator" / "decimated500.csv", delimiter=",",
                      skiprows=2)
    for name, part in (("train", rows[:500]), ("valid", rows[500:])):
        _write_csv(tmp_path / f"{name}.csv", {"u": part[:, 1], "y": part[:, 2]})
    base = ["fit", "--csv", str(tmp_path / "train.csv"), "--u", "u", "--y", "y", "--dt", "1",
            "--orders", "1", "1", "1", "--method", "oe", "--validate",
            str(tmp_path / "valid.csv"), "--json"]
    assert main(base) == 0
    raw = json.loads(capsys.readouterr().out)
    assert main([*base, "--detrend"]) == 0
    det = json.loads(capsys.readouterr().out)
    assert det["detrended"]["y_mean"][0] > 4000
    assert det["validation"]["models"]["oe"]["fit_percent"] > \
        raw["validation"]["models"]["oe"]["fit_percent"] + 10


def test_the_fit_percent_of_a_detrended_file_is_scored_from_its_estimated_state(
        datasets_dir, tmp_path, capsys):
    # detrended, the record does not start at rest: its first samples are the initial
    # state's own past, and scoring an extrapolation there gave OE −96.7 %
    path = datasets_dir / "dcmotor-generator" / "decimated500.csv"
    assert main(["fit", "--csv", str(path), "--u", "x_input", "--y", "y_output", "--dt", "1",
                 "--detrend", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    fits = {name: row["fit_percent"] for name, row in doc["metrics"].items()}
    assert fits == pytest.approx({"arx": 54.282, "iv": 54.654, "sriv": 54.588, "oe": 54.862},
                                 abs=0.01)
    rmse = doc["metrics"]["oe"]["rmse_simulation"]
    y = np.loadtxt(path, delimiter=",", skiprows=2)[2:, 2]      # OE (2, 2, 1): rows k ≥ 2
    assert fits["oe"] == pytest.approx(100 * (1 - rmse / np.std(y)), abs=1e-6)


def test_fit_json_is_strict_and_documented_keys_are_there(tmp_path, capsys):
    u, y = _paper_prbs(1000, 3)
    _write_csv(tmp_path / "d.csv", {"u": u, "y": y})
    assert main(["fit", "--csv", str(tmp_path / "d.csv"), "--u", "0", "--y", "1", "--dt",
                 "0.1", "--json"]) == 0
    text = capsys.readouterr().out
    assert "NaN" not in text and "Infinity" not in text
    doc = json.loads(text)
    assert doc["format"] == 1 and doc["command"] == "fit"
    assert doc["source"] == {"kind": "csv", "path": str(tmp_path / "d.csv")}
    for key in ("orders", "dt", "param_names", "models", "metrics", "findings",
                "initial_states", "validation", "experiments", "failures", "crb"):
        assert key in doc, key
    oe = doc["models"]["oe"]
    assert oe["converged"] is True and oe["iterations"] >= 0 and oe["cost_ratio"] < 1


@pytest.mark.parametrize("extra, message", [
    (["--experiment-column", "run"], "no column 'run' for --experiment-column"),
    (["--validate", "missing.csv"], "no such session folder or CSV file"),
    (["--t", "u"], "must increase strictly"),
])
def test_bad_fit_input_is_one_line_and_exit_2(tmp_path, capsys, extra, message):
    u, y = _paper_prbs(300, 4)
    _write_csv(tmp_path / "d.csv", {"u": u, "y": y})
    argv = ["fit", "--csv", str(tmp_path / "d.csv"), "--u", "u", "--y", "y"]
    argv += extra if "--t" in extra else ["--dt", "0.1", *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_validating_on_another_sample_period_is_refused(tmp_path, capsys):
    u, y = _paper_prbs(300, 5)
    _write_csv(tmp_path / "a.csv", {"t": 0.1 * np.arange(300), "u": u, "y": y})
    _write_csv(tmp_path / "b.csv", {"t": 0.2 * np.arange(300), "u": u, "y": y})
    assert main(["fit", "--csv", str(tmp_path / "a.csv"), "--u", "u", "--y", "y", "--t", "t",
                 "--validate", str(tmp_path / "b.csv")]) == 2
    assert "sampled every 0.2 s, the fit every 0.1 s" in capsys.readouterr().err
