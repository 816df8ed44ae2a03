"""``motorid run --port <harness pty>`` against the real firmware ELF in simavr, end to end.

The whole chain in one test: firmware timing (Timer1 sample interrupt, PWM on Timer0),
×4 quadrature decoding of the harness's encoder edges, the serial protocol at 1 Mbaud and
115,200 baud, the serial transport, the session and the fit. The harness's plant is
:data:`harness.PLANT`, so the measured counts must match its exact mean-speed model to within
the encoder's quantisation, and the consistent estimators (OE) must recover it.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_firmware import harness, require_firmware_toolchain

from motorid.signals import PRBS

pytestmark = [pytest.mark.serial, pytest.mark.firmware]

EXCITATION = {"high": 4.0, "low": -4.0, "order": 7, "seed": 1}


@pytest.fixture(scope="session")
def builds(tmp_path_factory) -> dict[int, tuple[Path, Path]]:
    require_firmware_toolchain()
    base = tmp_path_factory.getbasetemp()
    return {baud: harness.build(base / f"firmware-{baud}", baud) for baud in (1_000_000, 115_200)}


def write_config(path: Path, sample_period: float, samples: int, experiments: int,
                 clock_period: int) -> Path:
    path.write_text(f"""
[experiment]
sample_period = {sample_period}
samples = {samples}
experiments = {experiments}
rest = 0.2         # 12 mechanical time constants: each experiment starts at rest
voltage_limit = 6.0
block_size = 32

[excitation]
kind = "prbs"
high = {EXCITATION["high"]}
low = {EXCITATION["low"]}
order = {EXCITATION["order"]}
clock_period = {clock_period}
seed = {EXCITATION["seed"]}

[fit]
na = 2
nb = 3
nk = 1
methods = ["arx", "oe"]
""")
    return path


def run_on_harness(build: tuple[Path, Path], baud: int, config: Path, workdir: Path) -> Path:
    """Run the CLI against a fresh harness; return the session folder."""
    with harness.UnoSim(*build, workdir / "rig") as rig:
        done = subprocess.run(
            [sys.executable, "-m", "motorid", "run", "--port", rig.port, "--baud", str(baud),
             "--config", str(config), "--out", str(workdir / "sessions"), "--quiet",
             "--no-plots"],
            capture_output=True, text=True, timeout=90)
    assert done.returncode == 0, done.stdout + done.stderr
    (session,) = (workdir / "sessions").iterdir()
    return session


def read_samples(session: Path) -> dict[int, dict[str, np.ndarray]]:
    with (session / "samples.csv").open() as f:
        rows = list(csv.DictReader(f))
    out: dict[int, dict[str, np.ndarray]] = {}
    for e in sorted({int(r["experiment"]) for r in rows}):
        mine = [r for r in rows if int(r["experiment"]) == e]
        out[e] = {k: np.array([float(r[k]) for r in mine]) for k in ("k", "t", "u", "y")}
    return out


def check_session(session: Path, dt: float, samples: int, experiments: int,
                  clock_period: int) -> dict:
    """Complete, 0 gaps, device clock exact, u bit for bit, y within encoder quantisation."""
    meta = json.loads((session / "session.json").read_text())
    assert meta["status"] == "complete"
    assert meta["gaps"]["total"] == 0 and meta["gaps"]["missing_samples"] == 0
    assert meta["samples"]["received"] == samples * experiments
    assert meta["link"]["device_blocks"] == experiments * -(-samples // 32)
    assert meta["link"]["crc_errors"] == 0
    cal = meta["calibration"]
    assert (cal["pwm_max"], cal["encoder_cpr"], cal["supply_voltage"]) == (256, 1200, 12.0)

    duty = PRBS(clock_period=clock_period, **EXCITATION).duty(samples, 12.0, 256)
    data = read_samples(session)
    assert sorted(data) == list(range(experiments))
    for e, d in data.items():
        assert np.array_equal(d["k"], np.arange(samples))
        u_counts = d["u"] / cal["volts_per_duty"]
        assert np.allclose(u_counts, np.rint(u_counts), atol=1e-6)
        assert np.array_equal(np.rint(u_counts).astype(int), duty), f"experiment {e}: u differs"
        assert np.allclose(np.diff(d["t"]), dt, atol=1e-9)  # the device's clock, exactly
        dcount = d["y"] / cal["rad_s_per_count"]
        assert np.allclose(dcount, np.rint(dcount), atol=1e-6)
        residual = harness.encoder_residual_counts(duty, np.rint(dcount), dt)
        assert np.max(np.abs(residual)) < 1.1, f"experiment {e}: off the plant by >1 count"
        assert np.sqrt(np.mean(residual**2)) < 0.5  # quantisation alone: 1/sqrt(6) = 0.41
    return json.loads((session / "models.json").read_text())


def static_gain(theta) -> float:
    theta = np.asarray(theta)
    return float(theta[2:].sum() / (1.0 + theta[:2].sum()))


@pytest.mark.slow
@pytest.mark.parametrize("baud", [1_000_000, 115_200])
def test_1khz_prbs_on_the_firmware_identifies_the_harness_plant(builds, tmp_path, baud):
    config = write_config(tmp_path / "fw.toml", 0.001, 1000, 3, clock_period=5)
    session = run_on_harness(builds[baud], baud, config, tmp_path)
    models = check_session(session, 0.001, 1000, 3, clock_period=5)

    true_theta, na, nb, nk = harness.PLANT.discretize(0.001).arx_theta("mean_speed")
    assert (models["orders"]["na"], models["orders"]["nb"], models["orders"]["nk"]) == (2, 3, 1)
    oe = np.asarray(models["models"]["oe"]["theta"])
    # poles: mechanical (0.935) tight, electrical (0.393, hardly visible in the mean speed)
    # looser; the static gain within 2 % (observed: under 1 %)
    mech, elec = np.sort(np.roots(np.r_[1, oe[:2]]).real)[::-1]
    true_mech, true_elec = np.sort(np.roots(np.r_[1, true_theta[:2]]).real)[::-1]
    assert mech == pytest.approx(true_mech, abs=0.005)
    assert elec == pytest.approx(true_elec, abs=0.05)
    assert static_gain(oe) == pytest.approx(static_gain(true_theta), rel=0.02)
    # the fitted model's response to the excitation within 2 % (RMS) of the plant's
    u = PRBS(clock_period=5, **EXCITATION).generate(1000)
    from scipy.signal import lfilter

    def respond(theta):
        return lfilter(np.r_[0, theta[2:]], np.r_[1, theta[:2]], u)

    y_true = respond(true_theta)
    assert np.sqrt(np.mean((respond(oe) - y_true) ** 2)) < 0.02 * np.sqrt(np.mean(y_true**2))


@pytest.mark.slow
def test_5khz_at_1mbaud_streams_without_gaps(builds, tmp_path):
    config = write_config(tmp_path / "fw.toml", 0.0002, 2500, 2, clock_period=25)
    session = run_on_harness(builds[1_000_000], 1_000_000, config, tmp_path)
    check_session(session, 0.0002, 2500, 2, clock_period=25)
