"""``motorid monitor --port`` over the real chain: the serial protocol against ``motorid
emulate --serial`` (whose rig drifts with its running time), and against the firmware in
simavr (whose plant drifts at a simulated time); an unplugged device ends the session as
aborted with every sample kept."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from backends import load_harness
from conftest import require, require_tools

pytestmark = [pytest.mark.serial, pytest.mark.slow]

REPO = Path(__file__).resolve().parent.parent
MOTORID = [sys.executable, "-m", "motorid"]
TIME_SCALE = 1
"""The emulated device runs in real time, as a board does."""


class Emulator:
    """``motorid emulate --serial`` in a subprocess; ``path`` is its pty."""

    def __init__(self, *options: str) -> None:
        self.proc = subprocess.Popen([*MOTORID, "emulate", "--serial", *options],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.path = self.proc.stdout.readline().strip()
        self.started = time.monotonic()
        assert self.path.startswith("/dev/"), self.proc.stderr.read()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
        self.proc.communicate(timeout=10)


def drift_toml(tmp_path: Path, drift: str) -> Path:
    text = (REPO / "configs" / "uno-drift.toml").read_text()
    line = "b = { change = 0.30, at = 3600.0, ramp = 0.0 }"
    path = tmp_path / "drift.toml"
    path.write_text(text.replace(line, drift))
    return path


def profile_csv(tmp_path: Path) -> Path:
    path = tmp_path / "duty_cycle.csv"
    path.write_text("time,voltage\n0,6\n4,8.5\n7,4.5\n13,7\n16,3.5\n24,8\n26,5.5\n")
    return path


def only_session(out: Path) -> tuple[Path, dict]:
    (path,) = out.iterdir()
    return path, json.loads((path / "session.json").read_text())


def events_of(path: Path) -> list[dict]:
    return [json.loads(line) for line in (path / "events.jsonl").read_text().splitlines()]


def chunk_rows(path: Path) -> np.ndarray:
    parts = [np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
             for p in sorted((path / "chunks").glob("samples-*.csv"))]
    return np.concatenate(parts)


@pytest.fixture(scope="module")
def baseline(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("baseline")
    r = subprocess.run([*MOTORID, "run", "--sim", "--config", "uno-drift", "--out", str(out),
                        "--no-plots", "--quiet", "--no-viewer"], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    (path,) = out.iterdir()
    return path


def test_the_alarm_fires_on_the_emulated_device_when_its_b_steps(baseline, tmp_path):
    # the step comes 75 s of device time after the emulator starts: the monitor has been
    # watching the healthy motor for a window or more by then
    cfg = drift_toml(tmp_path, "b = { change = 0.30, at = 75.0, ramp = 0.0 }")
    emu = Emulator("--config", str(cfg), "--time-scale", str(TIME_SCALE))
    out = tmp_path / "sessions"
    try:
        r = subprocess.run([*MOTORID, "monitor", "--port", emu.path, "--baseline",
                            str(baseline), "--profile", str(profile_csv(tmp_path)),
                            "--dither", "0.3", "--window", "30s", "--duration", "5min",
                            "--exit-on-drift", "--out", str(out)],
                           capture_output=True, text=True, timeout=300)
    finally:
        emu.stop()
    assert r.returncode == 3, r.stderr
    path, meta = only_session(out)
    events = events_of(path)
    alarms = [e for e in events if e["event"] == "alarm"]
    assert len(alarms) == 1 and 75.0 <= alarms[0]["t"] < 85.0
    # it watched the healthy motor first: a window or more before the step
    assert alarms[0]["t_run"] > 30.0
    rows = chunk_rows(path)
    assert meta["status"] == "complete" and len(rows) == meta["samples"]["received"]
    assert meta["transport"]["name"] == "serial"


def test_an_unplugged_device_aborts_the_session_and_keeps_every_sample(baseline, tmp_path):
    emu = Emulator("--config", "uno-drift", "--time-scale", str(TIME_SCALE))
    out = tmp_path / "sessions"
    proc = subprocess.Popen([*MOTORID, "monitor", "--port", emu.path, "--baseline",
                             str(baseline), "--profile", str(profile_csv(tmp_path)),
                             "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:  # the first status line: it is monitoring
            if line.startswith("00:") and "CUSUM" in line:
                break
        emu.proc.kill()  # the cable is pulled
        rest = proc.stderr.read()  # to its end: the monitor has exited
        proc.stderr.close()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        emu.stop()
    assert proc.returncode == 1, rest
    path, meta = only_session(out)
    assert meta["status"] == "aborted" and meta["error"]
    assert "marked aborted" in rest
    rows = chunk_rows(path)
    assert len(rows) == meta["samples"]["received"] >= 30_000  # the first window: 30 s
    np.testing.assert_array_equal(rows[:, 1], np.arange(len(rows)))


@pytest.mark.firmware
def test_the_alarm_fires_on_the_firmware_in_simavr_when_k_drops(tmp_path):
    require_tools("avr-gcc", "avr-objcopy", "avr-size", "avr-nm", "simavr", "make", "gcc")
    require(Path("/usr/include/simavr/sim_avr.h").is_file(),
            "the libsimavr headers (/usr/include/simavr) are missing")
    harness = load_harness()
    Drift, UnoSim = harness.Drift, harness.UnoSim
    elf, uno_sim = harness.build(tmp_path / "fw")
    baseline_out = tmp_path / "baseline"
    with UnoSim(elf, uno_sim, tmp_path / "rig0") as rig:
        r = subprocess.run([*MOTORID, "run", "--port", rig.port, "--config", "uno",
                            "--experiments", "20", "--out", str(baseline_out), "--no-plots",
                            "--quiet", "--no-viewer"], capture_output=True, text=True,
                           timeout=600)
    assert r.returncode == 0, r.stderr
    (base,) = baseline_out.iterdir()
    out = tmp_path / "sessions"
    profile = tmp_path / "duty.csv"
    profile.write_text("time,voltage\n0,4\n3,7\n6,3\n9,6\n")
    drifts = (Drift("K1", 0.9, 60.0), Drift("K2", 0.9, 60.0))
    with UnoSim(elf, uno_sim, tmp_path / "rig1", drifts=drifts) as rig:
        r = subprocess.run([*MOTORID, "monitor", "--port", rig.port, "--baseline", str(base),
                            "--config", "uno", "--profile", str(profile), "--duration",
                            "3min", "--exit-on-drift", "--out", str(out)],
                           capture_output=True, text=True, timeout=900)
    assert r.returncode == 3, r.stderr
    path, _ = only_session(out)
    (alarm,) = [e for e in events_of(path) if e["event"] == "alarm"]
    assert alarm["t_run"] >= 30.0
