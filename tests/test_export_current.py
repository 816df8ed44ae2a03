"""models.mat carries the measured motor current beside the speed (``data.i``), where the
session has it, and nothing of the kind where it has not."""

from __future__ import annotations

import csv
import subprocess
import sys

import numpy as np
from scipy.io import loadmat

from motorid.export import export_mat
from motorid.sink import ExperimentRecord


def _record(e: int, n: int, i: np.ndarray | None) -> ExperimentRecord:
    k = np.arange(n)
    u = np.where(k >= 5, 6.0, 0.0)
    return ExperimentRecord(e, None, k, k * 1e-3, u, 9.0 * u, i=i)


def test_the_current_is_a_cell_per_experiment_in_amperes(tmp_path):
    rng = np.random.default_rng(14)
    currents = [rng.normal(0.5, 0.1, 40), None, rng.normal(-0.5, 0.1, 30)]
    records = [_record(e, len(c) if c is not None else 25, c) for e, c in enumerate(currents)]
    data = loadmat(export_mat({}, tmp_path / "m.mat", records=records, dt=1e-3))["data"][0, 0]
    assert data["i"].shape == (1, 3)
    np.testing.assert_array_equal(data["i"][0, 0].ravel(), currents[0])
    assert data["i"][0, 1].size == 0            # that experiment has no current
    np.testing.assert_array_equal(data["i"][0, 2].ravel(), currents[2])
    assert str(data["CurrentUnit"][0]) == "A" and str(data["CurrentName"][0]) == "current"
    for k, r in enumerate(records):             # the speed and the input as before
        np.testing.assert_array_equal(data["y"][0, k].ravel(), r.y)
        np.testing.assert_array_equal(data["u"][0, k].ravel(), r.u)


def test_without_a_current_the_data_struct_has_no_current(tmp_path):
    records = [_record(0, 20, None), _record(1, 20, None)]
    data = loadmat(export_mat({}, tmp_path / "m.mat", records=records, dt=1e-3))["data"][0, 0]
    assert "i" not in data.dtype.names and "CurrentUnit" not in data.dtype.names


def test_a_run_with_the_current_exports_the_samples_csv_current(tmp_path):
    r = subprocess.run([sys.executable, "-m", "motorid", "run", "--sim", "--config", "uno",
                        "--experiments", "2", "--samples", "300", "--out", str(tmp_path),
                        "--quiet"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    (session,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    with open(session / "samples.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    data = loadmat(session / "models.mat")["data"][0, 0]
    assert data["i"].shape == (1, 2)
    for e in range(2):
        i = np.array([float(row["i"]) for row in rows if int(row["experiment"]) == e])
        assert len(i) == 300
        np.testing.assert_allclose(data["i"][0, e].ravel(), i, rtol=1e-15)
