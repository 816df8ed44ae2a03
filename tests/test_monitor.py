"""``motorid monitor`` and its parts: drift in the plant, the window estimates, the tests'
thresholds, and the command end to end on the simulated motor (virtual time)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from backends import record_uno_drift_baseline
from scipy.signal import lfilter
from scipy.stats import chi2, ncx2

from motorid.config import ConfigError, config_from_dict, load_config
from motorid.monitor.baseline import Baseline
from motorid.monitor.core import Monitor, MonitorSettings
from motorid.monitor.drift import (
    Cusum,
    _siegmund_arl,
    chi2_threshold,
    cusum_threshold,
    parse_rate,
    resolved_distance,
)
from motorid.monitor.regression import RowBuilder, Structure
from motorid.monitor.window import SlidingWindow
from motorid.motor import DCMotor
from motorid.rig import MotorRig, ParameterDrift, RigOptions
from motorid.transport.base import SampleBlock

REPO = Path(__file__).resolve().parent.parent
MOTORID = [sys.executable, "-m", "motorid"]


# -- the drift in the plant ------------------------------------------------------------------
MOTOR = DCMotor(J=2e-4, b=1e-3, R=3.0, L=1.5e-3, K1=0.1, K2=0.1)


def test_a_step_drift_changes_the_rig_at_its_sample_and_nowhere_else():
    dt, at = 1e-3, 0.5
    drifting = MotorRig(MOTOR, dt, RigOptions(drift=(ParameterDrift("b", 0.3, at=at),)))
    plain = MotorRig(MOTOR, dt, RigOptions())
    u = np.full(1000, 6.0)
    y = drifting.measure(u)
    before = plain.measure(u[:500])
    np.testing.assert_array_equal(y[:500], before)
    # from sample 500 on, the motor with 1.3 b from the state the rig had then
    after = MotorRig(dataclasses.replace(MOTOR, b=1.3e-3), dt, RigOptions())
    after.x = plain.x.copy()
    np.testing.assert_allclose(y[500:], after.measure(u[500:]), rtol=0, atol=1e-12)
    assert drifting.motor.b == pytest.approx(1.3e-3)
    assert drifting.clock == pytest.approx(1.0)


def test_a_ramp_is_held_for_each_second_and_k_drifts_both_constants():
    d = ParameterDrift("K", -0.1, at=10.0, ramp=20.0)
    assert d.held(15.5) == pytest.approx(1 - 0.1 * 5 / 20)
    assert d.held(40.0) == pytest.approx(0.9)
    rig = MotorRig(MOTOR, 0.01, RigOptions(drift=(d,)))
    rig.rest(30.5)
    rig.measure(np.zeros(1))
    assert (rig.motor.K1, rig.motor.K2) == (pytest.approx(0.09), pytest.approx(0.09))


def test_the_sim_drift_table_is_read_and_checked():
    cfg = load_config("uno-drift")
    assert cfg.sim.rig.drift == (ParameterDrift("b", 0.3, at=3600.0),)
    assert cfg.to_dict()["sim"]["drift"] == {"b": {"change": 0.3, "at": 3600.0, "ramp": 0.0}}
    again = cfg.to_dict()
    again.pop("name")
    again.pop("source")
    assert config_from_dict(again).sim.rig.drift == cfg.sim.rig.drift
    with pytest.raises(ConfigError, match=r"\[sim.drift\] omega: 'omega' is not a parameter"):
        config_from_dict({"sim": {"drift": {"omega": {"change": 0.1}}}})
    with pytest.raises(ConfigError, match=r"change = -1.0 would make b ≤ 0"):
        config_from_dict({"sim": {"drift": {"b": {"change": -1.0}}}})
    with pytest.raises(ConfigError, match=r"'change' is missing"):
        config_from_dict({"sim": {"drift": {"friction": {"at": 5}}}})


# -- the estimates -------------------------------------------------------------------------
def _exact_data(theta: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """u > 0 with a dither; y of the monitored structure (2, 3, 1) without noise."""
    rng = np.random.default_rng(seed)
    u = 6.0 + 0.3 * np.repeat(rng.choice([-1.0, 1.0], n // 10 + 1), 10)[:n]
    st = Structure(2, 3, 1)
    den, num_u, num_s = st.polynomials(theta)
    y = lfilter(num_u, den, u) + lfilter(num_s, den, np.sign(u))
    return u, y


THETA = np.array([-1.06, 0.08, 0.035, 0.098, 0.02, -0.14])


def test_a_window_recovers_an_exact_model_and_holds_only_its_sub_windows():
    u, y = _exact_data(THETA, 200_000, seed=1)
    builder = RowBuilder(Structure(2, 3, 1), THETA * np.r_[1, 1, 1.1, 0.9, 1, 1])
    window = SlidingWindow(6, window=30_000, hop=5_000)
    t = np.arange(len(u)) * 1e-3
    estimates = []
    for a in range(0, len(u), 4096):  # blocks as a transport yields them
        rows = builder.rows(u[a:a + 4096], y[a:a + 4096])
        estimates += window.update(rows, t[a:a + 4096])
    # the first window ends at 30 000 samples, then one every hop
    assert len(estimates) == (200_000 - 30_000) // 5_000 + 1
    assert len(window._subs) == 6  # bounded: the window's sub-windows, whatever the length
    for est in estimates:
        # to the rounding of normal equations whose weakest direction the dither barely excites
        np.testing.assert_allclose(est.theta, THETA, rtol=0, atol=1e-6)


def test_the_parameter_test_leaves_out_what_the_window_does_not_resolve():
    cov0 = np.diag([1.0, 1.0])
    # the second direction is known 1e6 times worse: left out, χ² with 1 degree of freedom
    d2, q, lam_min = resolved_distance(np.array([3.0, 1e3]), np.diag([1.0, 1e6]),
                                       np.zeros(2), cov0, max_ratio=100.0)
    # the kept direction's variance is the window's 1 plus the baseline's 1: λ = 2
    assert q == 1 and d2 == pytest.approx(9.0 / 2.0) and lam_min == pytest.approx(2.0)
    assert resolved_distance(np.zeros(2), np.diag([1e9, 1e9]), np.zeros(2), cov0, 100.0)[1] == 0


def test_thresholds_come_from_the_false_alarm_rate():
    rate = parse_rate("1/day")
    assert rate == pytest.approx(1 / 86400)
    assert parse_rate("2/week") == pytest.approx(2 / 604800)
    with pytest.raises(ValueError, match="COUNT/UNIT"):
        parse_rate("daily")
    assert chi2_threshold(rate, 5.0, 6) == pytest.approx(chi2.isf(5.0 / 86400, 6))
    assert chi2_threshold(rate, 5.0, 6, 9.0) == pytest.approx(ncx2.isf(5.0 / 86400, 6, 9.0))
    h = cusum_threshold(rate, 1.0)
    assert _siegmund_arl(h, 0.5) == pytest.approx(2 * 86400, rel=1e-9)
    # the chosen rate is the monitor's: each test gets half of it
    monitor = Monitor(_baseline(np.eye(6) * 1e-6), MonitorSettings(false_alarms=rate))
    assert monitor.cusum.h == pytest.approx(cusum_threshold(rate / 2, 1.0))
    assert _siegmund_arl(monitor.cusum.h, 0.5) == pytest.approx(4 * 86400, rel=1e-9)
    # all 6 directions, the best known as well as by the baseline (λ = 2): allowance 3²/2
    assert monitor._threshold(6, 2.0) == pytest.approx(ncx2.isf(2.5 / 86400, 6, 4.5))


def test_the_parameter_threshold_holds_for_one_baseline_whose_error_is_3_sigma():
    # One user's baseline, off by 3 of its σ along the direction a window knows best; every
    # window of the run sees the same error. The central χ² threshold (right on average over
    # baselines) gives this user 13× the chosen rate; the threshold allowing the baseline's
    # error up to 3σ gives less than it.
    rng = np.random.default_rng(11)
    cov0 = np.diag([1.0, 1.0, 1.0])
    cov_w = np.diag([0.25, 4.0, 50.0])  # the window: 4× better, 4× and 50× worse than P₀
    delta0 = np.array([3.0, 0.0, 0.0])
    level = 0.01
    e = rng.multivariate_normal(np.zeros(3), cov_w, size=20_000)
    d2 = np.empty(len(e))
    for i, ew in enumerate(e):
        d2[i], q, lam_min = resolved_distance(ew, cov_w, delta0, cov0, max_ratio=100.0)
    assert q == 3 and lam_min == pytest.approx(1.25)
    central = np.mean(d2 > chi2_threshold(level, 1.0, 3))
    allowed = np.mean(d2 > chi2_threshold(level, 1.0, 3, 9.0 / lam_min))
    assert central > 10 * level
    assert allowed < level

def test_the_cusum_false_alarm_rate_is_what_its_threshold_promises():
    # one false alarm per 2000 increments, counted over 400 000 Gaussian increments
    h = cusum_threshold(1 / 2000, 1.0)
    cusum = Cusum(h, kappa=0.0)
    z = np.random.default_rng(7).standard_normal(400_000)
    alarms = 0
    for x in z.tolist():
        if cusum.update(x, 1.0, 0.0):
            alarms += 1
            cusum.reset()
    # Siegmund's approximation is close: 200 expected
    assert 150 <= alarms <= 250


# -- drift episodes --------------------------------------------------------------------------
def _baseline(cov: np.ndarray, noise: float = 0.05) -> Baseline:
    """THETA as a baseline known to ``cov``, whose simulation residual is white ``noise``."""
    return Baseline(Structure(2, 3, 1), 1e-3, THETA.copy(), cov, noise ** 2, 100_000)


def _blocks(stretches: list[tuple[float, np.ndarray]], noise: float, seed: int):
    """Blocks of 50 samples of the structure's plant, θ changing from stretch to stretch
    (seconds, θ) with its state carried on, plus white output noise."""
    rng = np.random.default_rng(seed)
    n = sum(int(round(s / 1e-3)) for s, _ in stretches)
    u = 6.0 + 0.3 * np.repeat(rng.choice([-1.0, 1.0], n // 10 + 1), 10)[:n]
    x = np.zeros(n)
    start = 0
    for seconds, th in stretches:
        a1, a2, b1, b2, b3, c = th
        end = start + int(round(seconds / 1e-3))
        for k in range(max(start, 3), end):
            x[k] = (-a1 * x[k - 1] - a2 * x[k - 2] + b1 * u[k - 1] + b2 * u[k - 2]
                    + b3 * u[k - 3] + c)
        start = end
    y = x + noise * rng.standard_normal(n)
    for a in range(0, n, 50):
        yield SampleBlock(1, a // 50, a, np.arange(a, a + 50) * 1e-3, u[a:a + 50],
                          y[a:a + 50])


def test_a_drift_is_one_alarm_until_it_clears_and_each_episode_counts_once():
    # the baseline is THETA known from 120 s of the same kind of data
    noise = 0.05
    builder = RowBuilder(Structure(2, 3, 1), THETA)
    window = SlidingWindow(6, window=120_000, hop=120_000)
    for block in _blocks([(120.0, THETA)], noise, seed=3):
        (est, *_) = window.update(builder.rows(block.u, block.y), block.t) or [None]
    monitor = Monitor(_baseline(est.covariance, noise), MonitorSettings())
    drifted = THETA * np.r_[1, 1, 1.1, 1.1, 1.1, 1]  # the gain up 10 %
    events = []
    for block in _blocks([(60.0, THETA), (60.0, drifted), (120.0, THETA), (60.0, drifted)],
                         noise, seed=4):
        events += [e for e in monitor.update(block)[1]
                   if e["event"] in ("alarm", "drift_cleared")]
    kinds = [e["event"] for e in events]
    assert kinds == ["alarm", "drift_cleared", "alarm"]
    first, cleared, second = events
    # the onset: within the CUSUM's first 1 s blocks after the change, by the CUSUM
    assert 60.0 < first["t"] <= 62.0 and first["test"] == "residuals"
    assert (first["episode"], cleared["episode"], second["episode"]) == (1, 1, 2)
    # the drift ends at 120 s; the windows that hold enough of its samples (those ending
    # before 150 s at most) stay above, then a whole window (30 s) of quiet tests clears it
    assert 150.0 <= cleared["t"] <= 180.0 and cleared["began"] == first["t"]
    assert 240.0 < second["t"] <= 242.0
    assert monitor.alarms == 2 and monitor.drift_since == second["t"]


# -- the command on the simulated motor --------------------------------------------------------
def drift_config(tmp_path: Path, drift: str) -> Path:
    """uno-drift.toml with its [sim.drift] line replaced by ``drift``."""
    text = (REPO / "configs" / "uno-drift.toml").read_text()
    line = "b = { change = 0.30, at = 3600.0, ramp = 0.0 }"
    assert line in text
    path = tmp_path / "drift.toml"
    path.write_text(text.replace(line, drift))
    return path


@pytest.fixture(scope="module")
def baseline(tmp_path_factory) -> Path:
    """A baseline session of the uno-drift rig (in its first 30 s: no drift yet)."""
    out = tmp_path_factory.mktemp("baseline")
    return record_uno_drift_baseline(out)


def monitor(*args: str, out: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([*MOTORID, "monitor", *args, "--out", str(out)],
                          capture_output=True, text=True, timeout=timeout)


def only_session(out: Path) -> tuple[Path, dict]:
    (path,) = out.iterdir()
    return path, json.loads((path / "session.json").read_text())


def events_of(path: Path) -> list[dict]:
    return [json.loads(line) for line in (path / "events.jsonl").read_text().splitlines()]


def chunk_rows(path: Path) -> np.ndarray:
    parts = [np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
             for p in sorted((path / "chunks").glob("samples-*.csv"))]
    return np.concatenate(parts)


@pytest.mark.slow
def test_a_step_in_b_raises_one_alarm_everywhere_and_ends_with_status_3(baseline, tmp_path):
    cfg = drift_config(tmp_path, "b = { change = 0.10, at = 60.0, ramp = 0.0 }")
    flag = tmp_path / "on-drift.txt"
    out = tmp_path / "sessions"
    r = monitor("--sim", "--config", str(cfg), "--baseline", str(baseline),
                "--duration", "5min", "--chunk", "20s", "--exit-on-drift",
                "--on-drift", f"echo $MOTORID_DRIFT_TEST $MOTORID_DRIFT_T > {flag}", out=out)
    assert r.returncode == 3, r.stderr
    path, meta = only_session(out)
    alarms = [e for e in events_of(path) if e["event"] == "alarm"]
    assert len(alarms) == 1
    # the step is at 60 s of the rig's running time; the alarm follows within 10 s
    assert 60.0 <= alarms[0]["t"] < 70.0
    assert "DRIFT" in r.stderr and alarms[0]["message"] in r.stderr
    test, t_alarm = flag.read_text().split()
    assert test == alarms[0]["test"] and float(t_alarm) == pytest.approx(alarms[0]["t_run"],
                                                                         abs=1e-3)
    assert meta["status"] == "complete" and meta["monitor"]["alarms"] == 1
    # every sample on disk, in order, in chunks of 20 s
    rows = chunk_rows(path)
    assert len(rows) == meta["samples"]["received"] > 60_000
    np.testing.assert_array_equal(rows[:, 1], np.arange(len(rows)))
    assert len(meta["monitor"]["chunks"]) == math.ceil(len(rows) / 20_000)
    # the recording, one closed part per chunk, holds the trends and the alarm marker
    import rerun as rr

    from motorid.recording import has_footer

    parts = sorted((path / "chunks").glob("recording-*.rrd"))
    assert len(parts) == len(meta["monitor"]["chunks"])
    assert all(has_footer(p) for p in parts)
    assert len({rr.chunk.RrdReader(p).recordings()[0].recording_id for p in parts}) == 1
    paths = {str(e) for p in parts for e in rr.chunk.RrdReader(p).store().schema()
             .entity_paths()}
    assert {"/trend/gain/window", "/trend/gain/upper", "/trend/gain/baseline",
            "/test/d2/value", "/test/cusum/threshold", "/alarms/marker"} <= paths


@pytest.mark.slow
def test_a_lasting_drift_is_one_alarm_and_the_monitor_stays_in_drift(baseline, tmp_path):
    cfg = drift_config(tmp_path, "b = { change = 0.10, at = 60.0, ramp = 0.0 }")
    out = tmp_path / "sessions"
    r = monitor("--sim", "--config", str(cfg), "--baseline", str(baseline),
                "--duration", "4min", out=out)
    assert r.returncode == 0, r.stderr
    path, meta = only_session(out)
    events = events_of(path)
    alarms = [e for e in events if e["event"] == "alarm"]
    # three minutes of drift after the step: one alarm, at its onset, and no clearing
    assert len(alarms) == 1 and 60.0 <= alarms[0]["t"] < 70.0
    assert alarms[0]["episode"] == 1
    assert not [e for e in events if e["event"] == "drift_cleared"]
    assert meta["monitor"]["alarms"] == 1 and meta["summary"]["in_drift"] is True
    assert r.stderr.count("DRIFT at") == 1
    # the live lines after the onset say the monitor is in drift, and since when
    late = [line for line in r.stderr.splitlines() if line.startswith(("00:02", "00:03"))]
    assert late and all("IN DRIFT for 00:0" in line for line in late)


@pytest.mark.slow
def test_no_drift_means_no_alarm_and_fit_reads_a_time_range(baseline, tmp_path):
    out = tmp_path / "sessions"
    r = monitor("--sim", "--config", "uno-drift", "--baseline", str(baseline),
                "--duration", "10min", "--chunk", "2min", out=out)
    assert r.returncode == 0, r.stderr
    path, meta = only_session(out)
    assert meta["monitor"]["alarms"] == 0
    assert not [e for e in events_of(path) if e["event"] == "alarm"]
    # the live line, once a minute without a terminal: gain against the baseline, d², CUSUM
    assert "gain" in r.stderr and "baseline" in r.stderr and "CUSUM" in r.stderr
    from motorid.session import load_session

    part = load_session(path, time_range=(120.0, 300.0))
    t = part.samples[:, 2]
    t0 = meta["monitor"]["chunks"][0]["t0"]
    assert len(part.samples) == 180_001
    assert (t[0] - t0, t[-1] - t0) == (pytest.approx(120.0), pytest.approx(300.0))
    fit = subprocess.run([*MOTORID, "fit", str(path), "--from", "2min", "--to", "5min",
                          "--no-plots", "--method", "arx"], capture_output=True, text=True,
                         timeout=300)
    assert fit.returncode == 0, fit.stderr


def test_an_idle_motor_cannot_tell_and_does_not_alarm(baseline, tmp_path):
    profile = tmp_path / "idle.csv"
    profile.write_text("time,voltage\n0,0\n10,0\n")
    cfg = drift_config(tmp_path, "friction = { change = 1.0, at = 20.0 }")
    out = tmp_path / "sessions"
    r = monitor("--sim", "--config", str(cfg), "--baseline", str(baseline),
                "--profile", str(profile), "--duration", "2min", out=out)
    assert r.returncode == 0, r.stderr
    path, meta = only_session(out)
    assert meta["monitor"]["alarms"] == 0
    kinds = [e["event"] for e in events_of(path)]
    assert "not_exciting" in kinds and "alarm" not in kinds
    assert "cannot tell" in r.stderr


def test_a_baseline_of_another_motor_is_refused_in_one_line(tmp_path):
    other = tmp_path / "paper"
    r = subprocess.run([*MOTORID, "run", "--sim", "--config", "paper", "--out", str(other),
                        "--no-plots", "--quiet", "--no-viewer", "--experiments", "2"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    (session,) = other.iterdir()
    out = tmp_path / "sessions"
    r = monitor("--sim", "--config", "uno-drift", "--baseline", str(session),
                "--duration", "1min", out=out)
    assert r.returncode == 2
    (line,) = r.stderr.strip().splitlines()
    assert "sampled every 0.1 s, this run every 0.001 s: it is another motor" in line
    assert not out.exists()


def test_a_baseline_whose_instrumental_variable_fit_fails_is_refused(tmp_path):
    # the PRBS and noise of seed 106: 20 × 1 s whose IV iteration gives an unstable model
    text = (REPO / "configs" / "uno-drift.toml").read_text()
    assert text.count("seed = 1\n") == 2  # the PRBS's and the rig's noise
    cfg = tmp_path / "seed106.toml"
    cfg.write_text(text.replace("seed = 1\n", "seed = 106\n"))
    base = tmp_path / "base"
    r = subprocess.run([*MOTORID, "run", "--sim", "--config", str(cfg), "--out", str(base),
                        "--no-plots", "--quiet", "--no-viewer"], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    (session,) = base.iterdir()
    out = tmp_path / "sessions"
    r = monitor("--sim", "--config", str(cfg), "--baseline", str(session),
                "--duration", "1min", out=out)
    assert r.returncode == 2
    (line,) = r.stderr.strip().splitlines()
    assert f"baseline {session}: its instrumental-variable fit is unstable" in line
    assert "record a longer or richer baseline" in line
    assert not out.exists()


def test_a_baseline_recorded_on_another_encoder_is_refused(baseline, tmp_path):
    text = (REPO / "configs" / "uno-drift.toml").read_text()
    cfg = tmp_path / "cpr.toml"
    cfg.write_text(text.replace("encoder_cpr = 4000", "encoder_cpr = 2000"))
    r = monitor("--sim", "--config", str(cfg), "--baseline", str(baseline),
                "--duration", "1min", out=tmp_path / "sessions")
    assert r.returncode == 2
    (line,) = r.stderr.strip().splitlines()
    assert "encoder counts per revolution 4000, this one has 2000" in line


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_completes_the_session_with_every_sample(baseline, tmp_path, signum):
    out = tmp_path / "sessions"
    proc = subprocess.Popen([*MOTORID, "monitor", "--sim", "--config", "uno-drift",
                             "--baseline", str(baseline), "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        # wait for the first status line: the monitor is running and samples are on disk
        for line in proc.stderr:
            if line.startswith("00:") and "CUSUM" in line:
                break
        proc.send_signal(signum)
        rest = proc.stderr.read()  # to its end: the monitor has exited
        proc.stderr.close()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, rest
    path, meta = only_session(out)
    assert meta["status"] == "complete"
    rows = chunk_rows(path)
    # the first status line comes with the first window (30 s): at least that many on disk
    assert len(rows) == meta["samples"]["received"] >= 30_000
    np.testing.assert_array_equal(rows[:, 1], np.arange(len(rows)))
    assert events_of(path)[-1]["event"] == "end"
    assert os.path.getsize(path / "estimates.csv") > 0
