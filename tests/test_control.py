"""``motorid tune`` and ``motorid run --closed-loop``: the design meets its specification on
the model, the device runs exactly the predicted arithmetic, and on the simulated Uno rig
(friction, dead zone, encoder) and through the serial emulator the measured step response
matches the prediction."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from motorid.cli import main
from motorid.control import (
    Plant,
    design_loop_shaping,
    design_pole_placement,
    load_controller,
    simulate_closed_loop,
)
from motorid.control.closed_loop_fit import fit_closed_loop
from motorid.control.design import realised_gains
from motorid.control.margins import loop_margins
from motorid.control.tuning import step_setpoint
from motorid.speed_loop import run_loop

OVERSHOOT_PP = 3.0
SETTLING_REL = 0.15


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    """An open-loop identification session of the simulated Uno rig (its config's 20
    experiments)."""
    out = tmp_path_factory.mktemp("sessions")
    assert main(["run", "--sim", "--config", "uno", "--quiet", "--no-plots", "--out",
                 str(out)]) == 0
    (folder,) = out.iterdir()
    return folder


@pytest.fixture(scope="module")
def detrended(session, tmp_path_factory) -> Path:
    """The same session fitted with --detrend: the rig's Coulomb friction, a constant torque
    while the PRBS keeps the shaft turning one way, is an offset, not dynamics."""
    import shutil

    folder = tmp_path_factory.mktemp("detrended") / session.name
    shutil.copytree(session, folder)
    assert main(["fit", str(folder), "--detrend", "--no-plots"]) == 0
    return folder


@pytest.fixture(scope="module")
def plant(session) -> Plant:
    return Plant.from_session(session)


def _tune(session: Path, *options: str, out: Path) -> dict:
    assert main(["tune", str(session), *options, "--out", str(out), "--no-plots"]) == 0
    return json.loads(out.read_text())


# -- the design ---------------------------------------------------------------------------------
def test_loop_shaping_crosses_over_at_the_bandwidth_with_the_phase_margin(plant):
    d = design_loop_shaping(plant, 8.0, 60.0)
    m = loop_margins(plant, d.kp, d.ki)
    assert m.crossover_hz == pytest.approx(8.0, rel=1e-4)
    assert m.phase_margin_deg == pytest.approx(60.0, abs=1e-3)
    kp, ki = realised_gains(plant, d.gains)      # the integers stand for the same gains
    assert kp == pytest.approx(d.kp, rel=1e-3) and ki == pytest.approx(d.ki, rel=2e-3)
    assert d.gains.runaway_samples == 25         # 25 ms at 1 kHz: a runaway stops in 50 ms


def test_pole_placement_puts_the_dominant_pair_where_asked(plant):
    import control

    from motorid.control.margins import loop_tf

    d = design_pole_placement(plant, 0.3, 5.0)
    zeta = -math.log(0.05) / math.sqrt(math.pi ** 2 + math.log(0.05) ** 2)
    wn = 4 / (zeta * 0.3)
    target = np.exp(complex(-zeta * wn, wn * math.sqrt(1 - zeta ** 2)) * plant.sample_period)
    cl = control.feedback(loop_tf(plant, d.kp, d.ki), 1)
    assert np.min(np.abs(cl.poles() - target)) < 1e-6


def test_the_prediction_applies_exactly_the_device_loop(plant):
    d = design_loop_shaping(plant, 8.0, 60.0)
    resp = simulate_closed_loop(plant, d.gains, step_setpoint(50.0, 500))
    r = np.rint(resp.r * plant.setpoint_per_speed).astype(np.int64)
    dcount = np.rint(resp.y / plant.speed_resolution).astype(np.int64)
    trace = run_loop(d.gains, plant.limit_duty, r, dcount)
    np.testing.assert_array_equal(np.rint(resp.u / plant.volts_per_duty), trace.u)


# -- motorid tune --------------------------------------------------------------------------------
def test_tune_writes_controller_json_with_integer_gains_limits_prediction_and_model(
        session, tmp_path, capsys):
    assert main(["tune", str(session), "--bandwidth", "4Hz", "--phase-margin", "60",
                 "--step", "30rad/s", "--json", "--out", str(tmp_path / "c.json"),
                 "--no-plots"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads((tmp_path / "c.json").read_text())
    assert set(printed["gains"]) == {"kp", "ki", "shift", "runaway_samples", "runaway_margin"}
    assert all(isinstance(v, int) for v in printed["gains"].values())
    assert printed["device"] == {"sample_period": 0.001, "supply_voltage": 12.0,
                                 "pwm_max": 255, "encoder_cpr": 4000, "voltage_limit": 10.0,
                                 "limit_duty": 212}
    assert printed["model"]["source"] == str(session) and printed["model"]["method"] == "oe"
    assert printed["prediction"]["setpoint"] == 30.0
    assert printed["prediction"]["saturated_samples"] == 0 and not printed["warnings"]
    assert printed["margins"]["ms"] < 1.5
    assert printed["robustness"]["draws"] == 100
    o = printed["robustness"]["overshoot"]
    assert o["p5"] <= printed["prediction"]["metrics"]["overshoot"] <= o["p95"] + 1e-9


def test_an_aggressive_design_is_reported_with_the_achievable_bandwidth(session, tmp_path,
                                                                        capsys):
    c = _tune(session, "--bandwidth", "20Hz", "--step", "60rad/s", out=tmp_path / "c.json")
    (warning,) = c["warnings"]
    assert warning.startswith("saturation:") and c["prediction"]["saturated_samples"] > 0
    achievable = c["prediction"]["achievable_bandwidth_hz"]
    assert 0 < achievable < 20
    assert f"{achievable:.2g} Hz" in capsys.readouterr().out
    # the achievable bandwidth does not saturate, and a little more would
    plant = Plant.from_session(session)
    r = step_setpoint(60.0, 1000)
    ok = design_loop_shaping(plant, achievable * 0.999, 60.0)
    over = design_loop_shaping(plant, achievable * 1.05, 60.0)
    assert simulate_closed_loop(plant, ok.gains, r).saturated == 0
    assert simulate_closed_loop(plant, over.gains, r).saturated > 0


def test_a_step_beyond_the_no_load_speed_is_refused_at_tune_time(session, capsys):
    assert main(["tune", str(session), "--step", "500rad/s", "--no-plots"]) == 2
    line = capsys.readouterr().err
    assert "beyond the no-load speed" in line and line.count("\n") == 1


# -- motorid run --closed-loop, on the simulated Uno rig ------------------------------------------
def _closed_loop_run(out: Path, controller: Path, *extra: str, setpoint: str = "step:50rad/s"
                     ) -> dict:
    assert main(["run", "--sim", "--config", "uno", "--experiments", "2", "--quiet",
                 "--no-plots", "--out", str(out), "--closed-loop", str(controller),
                 "--setpoint", setpoint, *extra]) == 0
    (folder,) = out.iterdir()
    return json.loads((folder / "closed_loop.json").read_text())


@pytest.mark.parametrize("spec", [("--bandwidth", "8Hz", "--phase-margin", "60"),
                                  ("--settling", "0.3s", "--overshoot", "5%")],
                         ids=["loop-shaping", "pole-placement"])
def test_measured_overshoot_and_settling_match_the_prediction_on_the_sim(detrended, tmp_path,
                                                                         spec):
    _tune(detrended, *spec, "--step", "50rad/s", out=tmp_path / "controller.json")
    cl = _closed_loop_run(tmp_path / "run", tmp_path / "controller.json")
    p, m = cl["predicted"], cl["measured"]
    assert len([e for e in cl["experiments"] if "metrics" in e]) == 2
    assert abs(m["overshoot"] - p["overshoot"]) <= OVERSHOOT_PP, (p, m)
    assert abs(m["settling_time"] / p["settling_time"] - 1) <= SETTLING_REL, (p, m)
    assert abs(m["steady_state_error"]) < 0.1            # the integrator holds the speed
    ident = cl["identification"]               # says which approach it used
    assert ident["method"].startswith("two-stage joint input–output")
    assert ident["experiments"] == 2


def test_the_report_and_the_recording_hold_measured_and_predicted(session, tmp_path):
    _tune(session, "--bandwidth", "6Hz", out=tmp_path / "controller.json")
    out = tmp_path / "run"
    assert main(["run", "--sim", "--config", "uno", "--experiments", "1", "--quiet",
                 "--out", str(out), "--closed-loop", str(tmp_path / "controller.json"),
                 "--setpoint", "step:40rad/s"]) == 0
    (folder,) = out.iterdir()
    report = (folder / "report.md").read_text()
    assert "## Closed loop: measured against predicted" in report
    assert "| overshoot (%) |" in report and "(closed_loop.png)" in report
    assert (folder / "closed_loop.png").stat().st_size > 10_000
    import rerun as rr

    from motorid.viz import TIMELINE

    reader = rr.chunk.RrdReader(folder / "recording.rrd")

    def rows(entity: str) -> int:
        return sum(c.to_record_batch().num_rows for c in reader.stream().filter(
            content=entity, has_timeline=TIMELINE, components="Scalars:scalars").to_chunks())

    n = rows("/y/exp0000")
    assert n == 1000 and rows("/y/predicted/exp0000") == n == rows("/y/setpoint/exp0000")


def test_a_controller_for_another_motor_is_refused_in_one_line(session, tmp_path, capsys):
    c = _tune(session, "--bandwidth", "5Hz", out=tmp_path / "controller.json")
    c["device"]["sample_period"] = 0.002
    c["model"]["dt"] = 0.002
    (tmp_path / "other.json").write_text(json.dumps(c))
    out = tmp_path / "run"
    assert main(["run", "--sim", "--config", "uno", "--quiet", "--out", str(out),
                 "--closed-loop", str(tmp_path / "other.json"),
                 "--setpoint", "step:30rad/s"]) == 2
    line = capsys.readouterr().err
    assert "designed for a 2 ms sample period, this run's is 1 ms" in line
    assert line.count("\n") == 1 and not out.exists()      # nothing recorded
    c = _tune(session, "--bandwidth", "5Hz", out=tmp_path / "controller.json")
    c["device"]["encoder_cpr"] = 1024
    (tmp_path / "cpr.json").write_text(json.dumps(c))
    assert main(["run", "--sim", "--config", "uno", "--quiet", "--out", str(out),
                 "--closed-loop", str(tmp_path / "cpr.json"),
                 "--setpoint", "step:30rad/s"]) == 2
    assert "encoder_cpr 1024" in capsys.readouterr().err


def test_a_setpoint_beyond_the_no_load_speed_is_refused_in_one_line(session, tmp_path,
                                                                    capsys):
    _tune(session, "--bandwidth", "5Hz", out=tmp_path / "controller.json")
    no_load = load_controller(tmp_path / "controller.json").plant.no_load_speed
    assert main(["run", "--sim", "--config", "uno", "--quiet", "--out", str(tmp_path / "r"),
                 "--closed-loop", str(tmp_path / "controller.json"),
                 "--setpoint", f"step:{no_load + 1:.0f}rad/s"]) == 2
    line = capsys.readouterr().err
    assert "beyond the motor's no-load speed" in line and line.count("\n") == 1


# -- the known controller as the instrument ------------------------------------------------------
def test_the_closed_loop_fit_is_not_fooled_by_the_feedback(plant):
    """The Uno's motor without friction and with speed noise, under the loop: the fit with
    the setpoint as instrument recovers the true static gain; least squares on (u, y), which
    ignores the feedback, does not."""
    import dataclasses

    from motorid.cli.common import load_study_config
    from motorid.ident import Experiment, Model, fit
    from motorid.signals import Step
    from motorid.transport import create_transport
    from motorid.transport.base import ExperimentRequest

    cfg = load_study_config("uno", None)
    rig = dataclasses.replace(cfg.sim.rig, friction=0.0, deadzone=0.0, noise_std=3.0)
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, rig=rig))
    d = design_loop_shaping(plant, 8.0, 60.0)
    data = []
    with create_transport("sim", config=cfg) as tr:
        tr.open()
        truth = tr.true_model(0.001)
        for e in range(4):
            req = ExperimentRequest(e, 0.001, 1500, Step(40.0, delay=10), 10.0,
                                    mode="closed_loop", controller=d.gains)
            blocks = list(tr.run(req))
            data.append(tuple(np.concatenate([getattr(b, c) for b in blocks])
                              for c in ("r", "u", "y")))
    true_gain = Model(truth.theta, truth.na, truth.nb, truth.nk, 0.001).static_gain
    model, info = fit_closed_loop(plant, d.gains, data)
    assert model.static_gain == pytest.approx(true_gain, rel=0.03)
    ls = fit([Experiment(u, y, 0.001) for _r, u, y in data], method="arx", na=2, nb=3)
    assert abs(ls.static_gain / true_gain - 1) > 3 * abs(model.static_gain / true_gain - 1)
    assert info["experiments"] == 4 and info["samples"] == 1500


# -- through the serial emulator -----------------------------------------------------------------
def _emulator(*argv: str) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "motorid.emulator.cli", "--serial",
                             "--config", "uno", *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, proc.stdout.readline().strip()


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    proc.communicate(timeout=10)


@pytest.mark.serial
@pytest.mark.slow
def test_measured_matches_predicted_through_the_emulator(detrended, tmp_path):
    _tune(detrended, "--bandwidth", "8Hz", "--step", "50rad/s", out=tmp_path / "controller.json")
    proc, port = _emulator()
    try:
        out = tmp_path / "run"
        assert main(["run", "--port", port, "--config", "uno", "--experiments", "2",
                     "--quiet", "--no-plots", "--out", str(out), "--closed-loop",
                     str(tmp_path / "controller.json"), "--setpoint", "step:50rad/s"]) == 0
    finally:
        _stop(proc)
    (folder,) = out.iterdir()
    cl = json.loads((folder / "closed_loop.json").read_text())
    p, m = cl["predicted"], cl["measured"]
    assert abs(m["overshoot"] - p["overshoot"]) <= OVERSHOOT_PP, (p, m)
    assert abs(m["settling_time"] / p["settling_time"] - 1) <= SETTLING_REL, (p, m)


@pytest.mark.serial
def test_a_swapped_encoder_is_stopped_within_50_ms_naming_the_swap(session, tmp_path, capsys):
    _tune(session, "--bandwidth", "8Hz", out=tmp_path / "controller.json")
    proc, port = _emulator("--swap-encoder")
    try:
        out = tmp_path / "run"
        code = main(["run", "--port", port, "--config", "uno", "--experiments", "1",
                     "--quiet", "--no-plots", "--out", str(out), "--closed-loop",
                     str(tmp_path / "controller.json"), "--setpoint", "step:40rad/s"])
    finally:
        _stop(proc)
    line = capsys.readouterr().err
    assert code == 1 and "RUNAWAY" in line and "swapped" in line and line.count("\n") == 1
    (folder,) = out.iterdir()
    rows = (folder / "samples.csv").read_text().splitlines()[1:]
    last = rows[-1].split(",")
    assert int(last[1]) < 10 + 50           # the step at sample 10, stopped within 50 ms
    assert float(last[3]) == 0.0            # the tripping sample applied 0


# -- through the real firmware in simavr ---------------------------------------------------------
@pytest.mark.serial
@pytest.mark.firmware
@pytest.mark.slow
def test_measured_matches_predicted_on_the_firmware_in_simavr(tmp_path):
    """Identify the harness's motor through the firmware, tune, run the tuned loop on the
    firmware (its fixed-point PI), and hold the measured step against the prediction."""
    from test_firmware import harness, require_firmware_toolchain
    from test_firmware_run import write_config

    require_firmware_toolchain()
    build = harness.build(tmp_path / "firmware", 1_000_000)
    config = write_config(tmp_path / "rig.toml", 0.001, 1000, 3, 5)

    def on_harness(*argv: str) -> subprocess.CompletedProcess:
        with harness.UnoSim(*build, tmp_path / "rig") as rig:
            return subprocess.run([sys.executable, "-m", "motorid", "run", "--port", rig.port,
                                   "--config", str(config), "--quiet", "--no-plots", *argv],
                                  capture_output=True, text=True, timeout=120)

    done = on_harness("--out", str(tmp_path / "ident"))
    assert done.returncode == 0, done.stderr
    (ident,) = (tmp_path / "ident").iterdir()
    _tune(ident, "--bandwidth", "8Hz", "--step", "60rad/s", out=tmp_path / "controller.json")
    done = on_harness("--out", str(tmp_path / "loop"), "--experiments", "2",
                      "--closed-loop", str(tmp_path / "controller.json"),
                      "--setpoint", "step:60rad/s")
    assert done.returncode == 0, done.stderr
    (loop,) = (tmp_path / "loop").iterdir()
    cl = json.loads((loop / "closed_loop.json").read_text())
    p, m = cl["predicted"], cl["measured"]
    assert len([e for e in cl["experiments"] if "metrics" in e]) == 2
    assert abs(m["overshoot"] - p["overshoot"]) <= OVERSHOOT_PP, (p, m)
    assert abs(m["settling_time"] / p["settling_time"] - 1) <= SETTLING_REL, (p, m)
