"""The physical model on real data: the EMPS benchmark (a DC motor on a ball screw), shipped."""

from __future__ import annotations

import json

import numpy as np
import pytest

from motorid import ident
from motorid.cli import main
from motorid.datasets import EMPS_GTAU, read_dataset, resolve_csv
from motorid.ident import Experiment
from motorid.ident.physical import Structure, fit_physical

EMPS = Structure("mechanical", friction="asymmetric", input_gain=EMPS_GTAU, motion="linear")


def _velocity(d: dict) -> np.ndarray:
    return np.gradient(d["qm"], d["t"])


def _relative_error(v: np.ndarray, v_hat: np.ndarray) -> float:
    """‖v − v̂‖ / ‖v‖ (the velocity simulated from vir alone, from rest)."""
    return float(np.linalg.norm(v - v_hat) / np.linalg.norm(v))


@pytest.fixture(scope="module")
def emps():
    est, val = read_dataset("emps"), read_dataset("emps-pulses")
    dt = float(np.median(np.diff(est["t"])))
    return est, val, dt


def test_friction_model_fitted_on_emps_predicts_the_validation_set(emps):
    est, val, dt = emps
    assert len(est["t"]) == len(val["t"]) == 24841
    e = Experiment(est["vir"], _velocity(est), dt)
    model = fit_physical(e, EMPS)
    linear = ident.fit(e, method="oe", na=1, nb=1, nk=1)
    v_val = _velocity(val)
    err_physical = _relative_error(v_val, model.simulate(val["vir"]))
    err_linear = _relative_error(v_val, linear.simulate(val["vir"]))
    assert 0.15 < err_linear < 0.21          # the linear OE model: about 18 %
    assert err_physical <= 0.06              # the friction model
    assert model.undetermined == ()
    # near the benchmark's own inverse-model (IDIM-LS) estimates: M ≈ 95 kg, Fc ≈ 20 N
    assert model["M"].value == pytest.approx(95.0, rel=0.1)
    for name in ("Fc_pos", "Fc_neg"):
        assert model[name].value == pytest.approx(20.4, rel=0.15)
        assert model[name].relative_std < 0.05


def test_fit_csv_model_physical_on_the_shipped_emps(tmp_path, capsys):
    out = tmp_path / "emps.json"
    code = main(["fit", "--csv", "emps", "--u", "vir", "--y", "qm", "--t", "t", "--derivative",
                 "--model", "physical", "--input-gain", str(EMPS_GTAU), "--motion", "linear",
                 "--friction", "asymmetric", "--save", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "mechanical drive, measured" in printed and "mass / inertia" in printed
    assert "Coulomb friction, forward" in printed and "kg" in printed
    saved = json.loads(out.read_text())
    params = saved["physical"]["parameters"]
    assert set(params) == {"M", "Fv_pos", "Fv_neg", "Fc_pos", "Fc_neg"}
    assert all(p["status"] == "estimated" and p["std"] > 0 for p in params.values())
    assert saved["card"]["structure"]["input_gain"] == pytest.approx(EMPS_GTAU)


def test_shipped_data_is_found_by_name_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in ("emps", "DATA_EMPS.csv", "data_emps.csv.gz"):
        assert resolve_csv(name).endswith("DATA_EMPS.csv.gz")
    assert resolve_csv("emps-pulses").endswith("DATA_EMPS_PULSES.csv.gz")
    assert resolve_csv("mine.csv") == "mine.csv"   # not shipped: left to the reader


def test_a_linear_fit_of_the_emps_speaks_of_its_own_units(capsys):
    # m/s data from a CSV file: the not-at-rest warning gives no rad/s, and the median time
    # step (0.000999984 s) prints rounded
    code = main(["fit", "--csv", "emps", "--u", "vir", "--y", "qm", "--t", "t", "--derivative",
                 "--orders", "1", "1", "1"])
    assert code == 0
    out = capsys.readouterr().out
    warning = next(ln for ln in out.splitlines() if "still turning" in ln)
    assert "in the units of y" in warning and "rad/s" not in warning
    assert "dt ≈ 0.001 s" in out and "0.000999984" not in out
