"""The monitor's physical parameters (motorid.monitor.physical): the equations' weights, the
windows' R, L, K, J, b, Fc on the uno-drift sim with and without the current's noise, the
b +30 % step and the alarm that names it, the run without a current channel, and what the
session and its Rerun recording hold."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from backends import record_uno_drift_baseline

from motorid.config import load_config
from motorid.monitor.baseline import fit_baseline
from motorid.monitor.core import Monitor, MonitorSettings
from motorid.monitor.physical import (
    NEEDS_CURRENT,
    PHYSICAL_NAMES,
    hat_weights,
    physical_parameters,
)
from motorid.monitor.profile import SIM_PROFILE, streamed_input
from motorid.rig import ParameterDrift
from motorid.transport import create_transport
from motorid.transport.base import ExperimentRequest

MOTORID = [sys.executable, "-m", "motorid"]
DT = 1e-3
TRUE = {"R": 3.0, "L": 1.5e-3, "K": 0.1, "J": 2.0e-4, "b": 1.0e-3, "Fc": 0.02, "u_dz": 0.3}
"""configs/uno-drift.toml's [sim] (K1 = K2 = 0.1)."""
STEP_AT = 60.0


# -- the equations ---------------------------------------------------------------------------
def test_the_hat_weighted_current_is_exact_for_the_current_inside_each_period():
    """c[k] = ∫Λ i / T from i[k−1], i[k], i[k+1] alone, for the exponential current of a
    voltage held over each period (ω constant): checked against a fine integration."""
    R, L, T = 3.0, 1.5e-3, 1e-3
    alpha = math.exp(-R * T / L)
    w = hat_weights(alpha)
    assert w.sum() == pytest.approx(1.0, abs=1e-12)
    fine = 20_000
    s = (np.arange(fine) + 0.5) / fine  # midpoints of [0, 1) in periods
    ends = [0.4]                      # i[k−1], then i[k] and i[k+1]
    parts = []
    for u in (7.0, 2.0):              # two periods at two voltages (back-EMF 1.5 V)
        i_ss = (u - 1.5) / R
        parts.append(i_ss + (ends[-1] - i_ss) * np.exp(-R * T / L * s))
        ends.append(i_ss + (ends[-1] - i_ss) * alpha)
    exact = float(np.mean(s * parts[0]) + np.mean((1 - s) * parts[1]))
    assert float(w @ np.array(ends)) == pytest.approx(exact, rel=1e-7)
    # a slow current (L → 0 relative to T is fast; α → 1 is slow): Simpson's 1/6, 2/3, 1/6
    np.testing.assert_allclose(hat_weights(1 - 1e-9), [1 / 6, 2 / 3, 1 / 6], atol=1e-8)


def test_the_coefficients_give_the_motor_back():
    alpha = math.exp(-TRUE["R"] * DT / TRUE["L"])
    beta = (1 - alpha) / TRUE["R"]
    coef = np.array([alpha, beta, -beta * TRUE["K"], -beta * TRUE["u_dz"],
                     TRUE["J"] / TRUE["K"], TRUE["b"] / TRUE["K"], TRUE["Fc"] / TRUE["K"]])
    np.testing.assert_allclose(physical_parameters(coef, DT), [TRUE[n] for n in PHYSICAL_NAMES],
                               rtol=1e-12)
    assert np.isnan(physical_parameters(np.r_[1.2, coef[1:]], DT)).all()


# -- on the uno-drift sim ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def baseline_session(tmp_path_factory) -> Path:
    """``motorid run --sim --config uno-drift``: 20 s of PRBS with the ACS712's current."""
    out = tmp_path_factory.mktemp("baseline")
    return record_uno_drift_baseline(out)


@pytest.fixture(scope="module")
def baseline(baseline_session):
    return fit_baseline(baseline_session)


def _run(baseline, sensor: bool, seconds: float, strip_current: bool = False):
    """Monitor the uno-drift rig (b +30 % at 60 s, seeded) for ``seconds``: the reports and
    events. ``sensor``: the current through the ACS712 and its ADC (σ 20 mA, 26 mA counts);
    otherwise the exact current."""
    cfg = load_config("uno-drift")
    rig = dataclasses.replace(cfg.sim.rig, drift=(ParameterDrift("b", 0.30, at=STEP_AT),))
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(
        cfg.sim, rig=rig, seed=2, current=cfg.sim.current if sensor else None))
    monitor = Monitor(baseline, MonitorSettings())
    reports, events = [], []
    with create_transport("sim", config=cfg) as tr:
        blocks = tr.run(ExperimentRequest(1, DT, None, None, 10.0, source=streamed_input(
            SIM_PROFILE, DT, 0.3, 10.0, seed=2)))
        try:
            for block in blocks:
                if strip_current:
                    block = dataclasses.replace(block, i=None)
                r, e = monitor.update(block)
                reports += r
                events += e
                if block.t[-1] >= seconds:
                    break
        finally:
            blocks.close()
    return reports, events


@pytest.fixture(scope="module")
def runs(baseline):
    return {sensor: _run(baseline, sensor, 100.0) for sensor in (False, True)}


def test_the_baseline_session_has_the_current_and_gives_the_motor(baseline_session, baseline):
    header = (baseline_session / "samples.csv").read_text().split("\n", 1)[0]
    assert header == "experiment,k,t,u,y,i"
    p = baseline.physical
    assert p is not None and p.determined and p.n_rows > 15_000
    for j, name in enumerate(PHYSICAL_NAMES):
        # 20 s of PRBS: every parameter within 4σ of the configured value, and within 2 %
        assert abs(p.values[j] - TRUE[name]) < 4 * p.std[j] + 1e-3 * TRUE[name], name
        assert p.values[j] == pytest.approx(TRUE[name], rel=0.02), name


# How near each window (30 s, before the step) comes, and why:
# - noise-free (the exact current; the encoder's quantisation is the only measurement error,
#   and the instruments, the baseline's simulated speed, are uncorrelated with it): what is
#   left is the speed's shape inside a period, O(T²): R, K, u_dz to 0.05 %, b to 0.5 %,
#   Fc to 1 %, L to 3 % (its information is the 1 ms electrical transients after each PRBS
#   step), J to 4 % (the acceleration is the second difference of mean speeds, 1.6 rad/s a
#   count: its σ is 1.2 %).
# - with the sensor (σ 20 mA, 26 mA counts): the current's noise enters the electrical
#   equation on both sides, but its instrument i[k−1] is uncorrelated with it, so there is no
#   equation-error bias, only a larger σ: R within 0.5 %, K 0.2 %, the rest as above; every
#   parameter within 4σ.
NEAR = {"R": 5e-4, "L": 0.03, "K": 5e-4, "J": 0.04, "b": 5e-3, "Fc": 0.01, "u_dz": 5e-4}
NEAR_NOISY = {**NEAR, "R": 5e-3, "K": 2e-3, "u_dz": 0.01}


@pytest.mark.parametrize("sensor", [False, True], ids=["noise-free", "current-noise"])
def test_each_window_gives_the_configured_motor(runs, sensor):
    reports, _ = runs[sensor]
    before = [r for r in reports if r.t <= STEP_AT]
    assert len(before) == 7  # windows ending at 30, 35, …, 60 s
    near = NEAR_NOISY if sensor else NEAR
    for r in before:
        p = r.physical
        assert p is not None and p.determined
        assert p.n_rows > 25_000  # of the window's 30,000 samples
        for j, name in enumerate(PHYSICAL_NAMES):
            assert p.values[j] == pytest.approx(TRUE[name], rel=near[name]), (r.t, name)
            if sensor:
                assert abs(p.values[j] - TRUE[name]) < 4 * p.std[j], (r.t, name)


@pytest.mark.parametrize("sensor", [False, True], ids=["noise-free", "current-noise"])
def test_after_the_b_step_the_window_has_b_30_percent_up_and_the_drift_is_put_on_b(runs, baseline,
                                                                                 sensor):
    reports, events = runs[sensor]
    after = [r for r in reports if r.t > STEP_AT + 30.0 - 2 * DT]  # whole windows after it
    assert len(after) == 3
    b0 = baseline.physical.values[PHYSICAL_NAMES.index("b")]
    jb = PHYSICAL_NAMES.index("b")
    for r in after:
        b, sb = r.physical.values[jb], r.physical.std[jb]
        assert abs(b - 1.3 * TRUE["b"]) < 2 * sb
        assert abs(b / b0 - 1.3) < 2 * math.hypot(sb, baseline.physical.std[jb]) / b0 + 0.005
        # the others have not moved (R, K, J, Fc, u_dz within their noise-free bounds ×2)
        for j, name in enumerate(PHYSICAL_NAMES):
            if name != "b":
                near = (NEAR_NOISY if sensor else NEAR)[name]
                assert r.physical.values[j] == pytest.approx(TRUE[name], rel=2 * near), name
    alarms = [e for e in events if e["event"] == "alarm"]
    # one drift episode, one alarm: its onset, by the CUSUM (the windows that hold the change
    # show b moved, above, but raise no second alarm while the monitor is in drift)
    assert len(alarms) == 1 and alarms[0]["t"] >= STEP_AT
    # the CUSUM's alarm comes before any window holds the change, and says so
    first = alarms[0]
    if first["test"] == "residuals" and first["t"] < STEP_AT + 5:
        assert first["moved_most"] is None
        assert "no physical parameter has moved by 3σ" in first["message"]
    # ... and the first window wholly after the alarm names b, once for the episode
    said = [e for e in events if e["event"] == "drift_attributed"]
    assert len(said) == 1 and said[0]["episode"] == 1 and said[0]["moved_most"] == "b"
    first_after = min(r.t for r in reports if r.t - 30.0 >= first["t"] - 1e-9)
    assert said[0]["t"] == first_after
    assert said[0]["physical"]["b"]["relative"] == pytest.approx(0.30, abs=0.02)
    assert said[0]["message"].startswith(f"drift 1 (from t = {first['t']:.1f} s), in the "
                                         "first window wholly after it: b +3")
    json.dumps(alarms + said, allow_nan=False)  # what events.jsonl holds


def test_without_a_current_channel_it_says_so_once_and_monitors_theta(baseline):
    reports, events = _run(baseline, True, 40.0, strip_current=True)
    notices = [e for e in events if e["event"] == "no_current"]
    assert len(notices) == 1 and "\n" not in notices[0]["message"]
    assert notices[0]["message"] == NEEDS_CURRENT.format(what="this device does not report")
    assert len(reports) == 3 and all(r.physical is None for r in reports)
    assert all(r.excited and np.isfinite(r.estimate.theta).all() for r in reports)


# -- the command: the session's columns and the Rerun recording --------------------------------
def test_the_session_and_recording_hold_the_physical_trends(baseline_session, tmp_path):
    out = tmp_path / "sessions"
    r = subprocess.run([*MOTORID, "monitor", "--sim", "--config", "uno-drift", "--baseline",
                        str(baseline_session), "--duration", "40s", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "baseline physical parameters: R 3" in r.stderr
    (path,) = out.iterdir()
    with open(path / "estimates.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3
    for name in PHYSICAL_NAMES:
        for row in rows:
            assert float(row[name]) == pytest.approx(TRUE[name], rel=0.05)
            assert 0 < float(row[f"std_{name}"]) < 0.05 * TRUE[name]
    meta = json.loads((path / "session.json").read_text())
    assert meta["monitor"]["baseline"]["physical"]["names"] == list(PHYSICAL_NAMES)
    # the chunks keep the current beside u and y: every sample, in the ACS712's 26 mA steps
    (chunk,) = sorted((path / "chunks").glob("samples-*.csv"))
    assert chunk.read_text().split("\n", 1)[0] == "experiment,k,t,u,y,i"
    data = np.loadtxt(chunk, delimiter=",", skiprows=1, ndmin=2)
    assert len(data) == meta["samples"]["received"] and np.isfinite(data[:, 5]).all()
    steps = np.diff(np.unique(data[:, 5]))
    assert steps.min() == pytest.approx(5000 / 1024 / 185, rel=1e-6)
    assert 0.2 < data[:, 5].mean() < 2.0  # A: friction and viscous torque over K
    import rerun as rr

    parts = sorted((path / "chunks").glob("recording-*.rrd"))  # the recording's parts
    assert len(parts) == len(meta["monitor"]["chunks"])
    paths = {str(e) for p in parts for e in rr.chunk.RrdReader(p).store().schema()
             .entity_paths()}
    for name in PHYSICAL_NAMES:
        assert {f"/physical/{name}/{part}" for part in ("window", "upper", "lower",
                                                         "baseline")} <= paths


def test_a_baseline_without_the_current_is_said_once_and_theta_is_monitored(baseline):
    bare = dataclasses.replace(baseline, physical=None)
    reports, events = _run(bare, True, 33.0)
    notices = [e for e in events if e["event"] == "no_current"]
    assert [n["message"] for n in notices] == [NEEDS_CURRENT.format(
        what=f"baseline {baseline.session} did not record (no i column)")]
    assert reports and all(r.physical is None and r.excited for r in reports)
