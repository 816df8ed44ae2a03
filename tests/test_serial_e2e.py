"""End to end: ``motorid run --port <pty>`` against ``motorid emulate --serial``, as processes.

The emulated device measures mean speed with an encoder, so its exact discrete model has
na = 2, nb = 3, nk = 1 (``DiscreteMotor.arx_theta("mean_speed")``). Encoder quantisation is
the measurement noise; the check on the fitted models is one that holds for every
estimator and for the paper's nb = 2 too: each model's response to the experiment's input
within 3 % of the exact motor's, and the static gain within 1 %.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import lfilter

from motorid.config import load_config

pytestmark = pytest.mark.serial

REPO = Path(__file__).resolve().parent.parent
MOTORID = [sys.executable, "-m", "motorid"]


def study_config(tmp_path: Path, name: str, **changes: str) -> Path:
    """A copy of a shipped config with some ``key = value`` lines replaced."""
    text = (REPO / "configs" / f"{name}.toml").read_text()
    lines = []
    for line in text.splitlines():
        key = line.split("=")[0].strip()
        lines.append(f"{key} = {changes.pop(key)}" if key in changes else line)
    assert not changes, f"keys not found in {name}.toml: {changes}"
    path = tmp_path / f"{name}_serial.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


class Emulator:
    """``motorid emulate --serial ...`` in a subprocess; ``path`` is its pty."""

    def __init__(self, *options: str) -> None:
        self.proc = subprocess.Popen([*MOTORID, "emulate", "--serial", *options],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.path = self.proc.stdout.readline().strip()
        assert self.path.startswith("/dev/"), self.proc.stderr.read()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
        self.proc.communicate(timeout=10)


@pytest.fixture
def emulator():
    started: list[Emulator] = []

    def start(*options: str) -> Emulator:
        emu = Emulator(*options)
        started.append(emu)
        return emu

    yield start
    for emu in started:
        emu.stop()


def motorid_run(*args: str, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([*MOTORID, "run", *args, "--out", str(out), "--no-plots", "--quiet"],
                          capture_output=True, text=True, timeout=120)


def session_of(out: Path) -> tuple[Path, dict]:
    (path,) = out.iterdir()
    return path, json.loads((path / "session.json").read_text())


def csv_rows(path: Path) -> list[dict]:
    with open(path / "samples.csv", newline="") as f:
        return list(csv.DictReader(f))


def assert_models_match(path: Path, session: dict, motor, dt: float, n: int) -> None:
    """Every fitted model reproduces the emulator motor's response to experiment 0's input.

    The reference is the exact ZOH motor's mean speed over each period (noise-free, no
    encoder quantisation); each model in models.json is simulated on the same input and
    must stay within 3 % of the response's range; the summary's static gain within 1 %.
    """
    rows = csv_rows(path)[:n]
    u = np.array([float(r["u"]) for r in rows])
    x, _ = motor.discretize(dt).simulate(u)
    true = np.diff(x[:, 2], prepend=0.0)[:n] / dt
    models = json.loads((path / "models.json").read_text())["models"]
    assert {"arx", "mean"} <= set(models)
    for name, model in models.items():
        na, nb, nk = model["na"], model["nb"], model["nk"]
        a, b = model["theta"][:na], model["theta"][na:na + nb]
        fitted = lfilter(np.r_[np.zeros(nk), b], np.r_[1.0, a], u)
        error = np.abs(fitted - true).max() / np.ptp(true)
        assert error < 0.03, f"{name}: step response off by {100 * error:.1f} %"
    assert session["summary"]["static_gain"] == pytest.approx(motor.static_gain, rel=0.01)


@pytest.fixture(scope="module")
def paper_toml(tmp_path_factory) -> Path:
    # the paper's study (step of 1 V at k = 1, h = 0.1 s, 32 samples), 4 experiments; the
    # emulator runs 8× faster than real time, so a 0.5 s rest is 4 s of device time (> 10 τ)
    return study_config(tmp_path_factory.mktemp("cfg"), "paper", experiments="4", rest="0.5")


@pytest.fixture(scope="module")
def uno_toml(tmp_path_factory) -> Path:
    # PRBS 3..9 V at 1 kHz, 1,000 samples per experiment, 32 per block; a rest of about
    # 7 mechanical time constants, so the second experiment also starts from rest; the rig
    # with a light Coulomb friction and no dead zone, so that the linear models can match it
    return study_config(tmp_path_factory.mktemp("cfg"), "uno", experiments="2", rest="0.4",
                        friction="2.0e-3", deadzone="0.0")


@pytest.fixture(scope="module")
def uno_once(tmp_path_factory) -> Path:
    # one experiment of the same (fault tests)
    return study_config(tmp_path_factory.mktemp("cfg"), "uno", experiments="1", rest="0.1")


@pytest.mark.slow
def test_paper_study_over_the_emulator_matches_a_sim_session(tmp_path, emulator, paper_toml):
    emu = emulator("--time-scale", "8")
    done = motorid_run("--port", emu.path, "--config", str(paper_toml), out=tmp_path / "serial")
    assert done.returncode == 0, done.stderr
    path, session = session_of(tmp_path / "serial")
    assert session["status"] == "complete"
    assert session["samples"]["received"] == session["samples"]["planned"] == 4 * 32
    assert session["gaps"]["total"] == 0 and session["gaps"]["per_experiment"] == [0] * 4
    device = session["transport"]["device"]
    assert device["name"] == f"{emu.path} at 1000000 baud"
    assert device["protocol_version"] == 2 and device["encoder_cpr"] == 16384
    assert session["calibration"]["volts_per_duty"] == pytest.approx(12.0 / 255)
    rows = csv_rows(path)
    assert len(rows) == 128
    u = np.array([float(r["u"]) for r in rows[:32]])
    np.testing.assert_array_equal(u, [0.0] + [21 * 12.0 / 255] * 31)  # 1 V as duty 21 of 255
    t = np.array([float(r["t"]) for r in rows[:32]])
    np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-9)
    # the paper's structure (nb = 2) is one input lag short of the mean speed's exact model
    assert_models_match(path, session, load_config("paper").sim.motor, 0.1, 32)

    # the same study on --sim leaves a session of the same structure
    sim = motorid_run("--sim", "--config", str(paper_toml), "--experiments", "1",
                      out=tmp_path / "sim")
    assert sim.returncode == 0, sim.stderr
    sim_path, sim_session = session_of(tmp_path / "sim")
    assert set(sim_session) == set(session)
    assert set(sim_session["samples"]) == set(session["samples"])
    assert set(sim_session["gaps"]) == set(session["gaps"])
    assert sorted(p.name for p in sim_path.iterdir()) == sorted(p.name for p in path.iterdir())
    # both devices have a current channel: both sessions carry it
    assert list(csv_rows(sim_path)[0]) == list(rows[0]) == ["experiment", "k", "t", "u", "y",
                                                            "i"]


@pytest.mark.slow
def test_prbs_at_1khz_has_no_gaps_and_finds_the_motor(tmp_path, emulator, uno_toml):
    emu = emulator("--config", str(uno_toml))
    done = motorid_run("--port", emu.path, "--config", str(uno_toml), out=tmp_path)
    assert done.returncode == 0, done.stderr
    path, session = session_of(tmp_path)
    assert session["status"] == "complete"
    assert session["samples"]["received"] == 2000 and session["gaps"]["total"] == 0
    assert session["link"]["crc_errors"] == session["link"]["cobs_errors"] == 0
    rows = csv_rows(path)
    assert [int(r["k"]) for r in rows[:1000]] == list(range(1000))
    duty = load_config("uno").excitation.duty(1000, 12.0, 255)
    np.testing.assert_allclose([float(r["u"]) for r in rows[1000:]], duty * 12.0 / 255)
    assert_models_match(path, session, load_config("uno").sim.motor, 0.001, 1000)


@pytest.mark.slow
def test_lost_corrupted_and_garbage_frames_are_counted_and_the_run_goes_on(
        tmp_path, emulator, uno_once):
    # device side: block seq 2 lost; link: every 10th block sent corrupted (seq 10, 20, 30),
    # random bytes and a delimiter before every 4th frame
    emu = emulator("--config", "uno", "--drop-block", "2", "--corrupt-every", "10",
                   "--garbage-every", "4", "--fault-seed", "3")
    done = motorid_run("--port", emu.path, "--config", str(uno_once), out=tmp_path)
    assert done.returncode == 0, done.stderr
    path, session = session_of(tmp_path)
    assert session["status"] == "complete"
    assert session["gaps"]["per_experiment"] == [4]
    assert session["gaps"]["missing_samples"] == 4 * 32
    assert session["samples"]["received"] == 1000 - 4 * 32
    ks = [int(r["k"]) for r in csv_rows(path)]
    assert len(ks) == 1000 - 4 * 32
    assert not {*range(64, 96), *range(320, 352), *range(640, 672), *range(960, 992)} & set(ks)
    link = session["link"]
    assert link["crc_errors"] + link["cobs_errors"] >= 3 and link["garbage_bytes"] > 0
    report = (path / "report.md").read_text()
    assert "gaps: 4 (128 samples missing)" in report


@pytest.mark.slow
def test_device_that_vanishes_aborts_with_every_sample_on_disk(tmp_path, emulator, uno_once):
    emu = emulator("--config", "uno", "--disconnect-after", "0")
    done = motorid_run("--port", emu.path, "--config", str(uno_once), out=tmp_path)
    assert done.returncode == 1
    assert f"lost the device on {emu.path}" in done.stderr and "check the cable" in done.stderr
    path, session = session_of(tmp_path)
    assert session["status"] == "aborted"
    assert "lost the device" in session["error"]
    # every block sent before the midpoint of the experiment (15 blocks of 32) is on disk
    assert [int(r["k"]) for r in csv_rows(path)] == list(range(480))


@pytest.mark.slow
def test_stalled_device_times_out_naming_experiment_and_sample(tmp_path, emulator, uno_once):
    emu = emulator("--config", "uno", "--stall-at", "100")
    done = motorid_run("--port", emu.path, "--config", str(uno_once), out=tmp_path)
    assert done.returncode == 1
    assert "experiment 0: no samples from" in done.stderr
    assert "waiting for sample 96 of 1000" in done.stderr
    path, session = session_of(tmp_path)
    assert session["status"] == "aborted" and len(csv_rows(path)) == 96


@pytest.mark.slow
def test_wrong_protocol_version_is_refused_naming_both(tmp_path, emulator, uno_once):
    emu = emulator("--protocol-version", "3")
    done = motorid_run("--port", emu.path, "--config", str(uno_once), out=tmp_path)
    assert done.returncode != 0
    line = done.stderr.strip().splitlines()[-1]
    assert "speaks protocol version 3" in line and "speaks versions 1 and 2" in line


def test_ports_lists_without_error():
    done = subprocess.run([*MOTORID, "ports"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0
    assert done.stdout.startswith(("PORT", "no serial ports found"))


def test_missing_port_is_one_line_and_leaves_no_empty_session(tmp_path):
    done = motorid_run("--port", str(tmp_path / "ttyACM9"), out=tmp_path / "sessions")
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "does not exist" in lines[0] and "motorid ports" in lines[0]
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "sessions").exists() or not any((tmp_path / "sessions").iterdir())
