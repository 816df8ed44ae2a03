"""`motorid run|fit --model physical`: the card on the console, in report.md, models.json,
models.mat and the recording; options checked with one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from scipy.io import loadmat

MOTORID = [sys.executable, "-m", "motorid"]


def motorid(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([*MOTORID, *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600, env={**__import__("os").environ,
                                            "OPENBLAS_NUM_THREADS": "1"})


@pytest.fixture(scope="module")
def physical_session(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    cwd = tmp_path_factory.mktemp("run")
    # speed only (the sim has a current channel, which would determine everything)
    r = motorid("run", "--sim", "--config", "uno-physical", "--experiments", "3", "--no-plots",
                "--model", "physical", "--friction", "--deadzone", "--known", "R=3",
                "--no-current", "--out", "out", cwd=cwd)
    assert r.returncode == 0, r.stderr
    (folder,) = (cwd / "out").iterdir()
    return folder, r


def test_run_prints_the_card_and_keeps_the_model_in_every_output(physical_session):
    folder, r = physical_session
    assert "DC motor, measured" in r.stdout and "armature inductance" in r.stdout
    assert "fitting the physical model to 3 experiment(s)" in r.stderr
    models = json.loads((folder / "models.json").read_text())
    phys = models["physical"]
    assert phys["structure"]["measurement"] == "mean_speed"   # the sim's encoder
    p = phys["parameters"]
    assert p["R"]["status"] == "known" and p["R"]["value"] == 3.0
    # the simulated rig's truth is compared: the dead zone within 3σ of its 0.3 V
    assert p["u_dz"]["status"] == "estimated" and p["u_dz"]["true"] == 0.3
    assert abs(p["u_dz"]["value"] - 0.3) < 3 * p["u_dz"]["std"]
    for name in ("K", "J", "b", "Fc"):      # b is 0.3 % of the damping: the split is not seen
        assert p[name]["value"] is None and p[name]["status"] == "not determined"
    report = (folder / "report.md").read_text()
    assert "## Physical model: DC motor, measured" in report
    assert "| dead zone | u_dz |" in report
    mat = loadmat(folder / "models.mat", simplify_cells=True)
    assert mat["physical"]["parameters"]["u_dz"]["status"] == "estimated"
    assert mat["physical"]["Ts"] == pytest.approx(1e-3)
    import rerun as rr

    paths = {str(e) for e in rr.chunk.RrdReader(folder / "recording.rrd").store().schema()
             .entity_paths()}
    assert {"/physical/card", "/y_physical/exp0000"} <= paths


def test_fit_session_again_with_more_knowledge(physical_session, tmp_path):
    folder, _ = physical_session
    r = motorid("fit", str(folder), "--model", "physical", "--friction", "--deadzone",
                "--known", "R=3", "b=1e-5", "--no-plots", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "with the physical model" in r.stdout
    p = json.loads((folder / "models.json").read_text())["physical"]["parameters"]
    # with b given, K, J and Fc follow
    for name, true in (("K", 0.1), ("J", 2e-4), ("Fc", 0.02)):
        assert p[name]["status"] == "estimated"
        assert abs(p[name]["value"] - true) < 4 * p[name]["std"], name


@pytest.mark.parametrize("args, message", [
    (["run", "--sim", "--friction"], "--friction applies with --model physical"),
    (["run", "--sim", "--model", "physical", "--known", "Q=1"], "'Q' is not a parameter"),
    (["fit", "--csv", "emps", "--u", "vir", "--y", "qm", "--t", "t", "--deadzone"],
     "--deadzone applies with --model physical"),
    (["fit", "--csv", "emps", "--u", "vir", "--y", "qm", "--t", "t", "--model", "physical",
      "--motion", "linear"], "--motion applies with --input-gain"),
    (["fit", "--csv", "emps", "--u", "vir", "--y", "qm", "--t", "t", "--model", "physical",
      "--friction", "asymmetric", "--offset"], "offset is not identifiable"),
    (["fit", "--csv", "emps", "--u", "vir", "--y", "qm", "--t", "t", "--model", "physical",
      "--known", "R"], "is not NAME=VALUE"),
])
def test_bad_options_are_one_line_errors(args, message, tmp_path):
    r = motorid(*args, cwd=tmp_path)
    assert r.returncode == 2
    assert message in r.stderr
    assert len([ln for ln in r.stderr.splitlines() if "error" in ln]) == 1
    assert not (tmp_path / "sessions").exists()     # nothing was run


def test_help_explains_the_physical_options(tmp_path):
    fit_help = motorid("fit", "--help", cwd=tmp_path).stdout
    for text in ("--model {linear,physical}", "--known NAME=VALUE", "--input-gain G", "--i COL",
                 "emps, emps-pulses"):
        assert text in fit_help
    run_help = motorid("run", "--help", cwd=tmp_path).stdout
    assert "--friction [{coulomb,asymmetric}]" in run_help and "--deadzone" in run_help


def test_a_linear_refit_keeps_the_physical_model(physical_session, tmp_path):
    folder, _ = physical_session
    r = motorid("fit", str(folder), "--no-plots", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "PHYSICAL" in r.stdout   # said among what was kept
    phys = json.loads((folder / "models.json").read_text())["physical"]
    assert phys["parameters"]["R"]["status"] == "known"
    assert "## Physical model" in (folder / "report.md").read_text()
