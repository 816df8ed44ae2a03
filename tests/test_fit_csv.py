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


def test_oe_starts_from_iv_where_sriv_fails_on_too_high_orders(tmp_path, capsys):
    # the EMPS velocity is close to first order: at (2, 2, 1) SRIV's prefiltered instruments
    # are singular, and OE must still be fitted, from the IV estimate
    csv = EMPS
    out = tmp_path / "emps2.json"
    code = main(["fit", "--csv", str(csv), "--u", "vir", "--y", "qm", "--t", "t",
                 "--derivative", "--orders", "2", "2", "1", "--method", "arx", "sriv", "oe",
                 "--save", str(out)])
    assert code == 0
    m = json.loads(out.read_text())
    assert "sriv" in m["failures"] and "singular" in m["failures"]["sriv"]
    assert "oe" in m["models"] and "oe" not in m["failures"]
    poles = np.roots([1.0, *m["models"]["oe"]["theta"][:2]])
    assert np.all(np.abs(poles) < 1)
    assert m["metrics"]["oe"]["rmse_simulation"] <= m["metrics"]["arx"]["rmse_simulation"]
