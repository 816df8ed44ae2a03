"""``motorid characterize``: the designed set, the measured datasheet with the current, the
held-out check, the speed-only fallback, a sensor that is not wired or wired backwards, and
the command end to end on the sim, through ``motorid emulate --serial`` and on the virtual
CAN bus."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from dataclasses import replace

import can
import numpy as np
import pytest

from motorid.characterize import (
    CharacterizeError,
    characterization_json,
    characterize,
    check_current,
    design,
    fit_percent,
)
from motorid.cli import main
from motorid.config import config_from_dict, load_config
from motorid.emulator.can_node import BusNode, CanNode
from motorid.emulator.options import device_from_args
from motorid.session import load_session
from motorid.signals import PRBS, Ramp, Step
from motorid.sink import ExperimentRecord
from motorid.transport.sim import SimTransport

PARAMS = ("R", "L", "K", "J", "b", "Fc", "u_dz")
"""What the card must recover (issue 14)."""
UNO_TRUTH = {"R": 3.0, "L": 1.5e-3, "K": 0.1, "J": 2.0e-4, "b": 1.0e-5, "Fc": 0.02,
             "u_dz": 0.3}
"""configs/uno.toml's [sim]."""


def _uno(**sim) -> object:
    data = load_config("uno").to_dict()
    data["sim"] = {**data["sim"], **sim}
    return config_from_dict({k: v for k, v in data.items() if k not in ("name", "source")},
                            name="uno")


def test_the_designed_set_has_steps_both_ways_ramps_and_a_held_out_prbs():
    plan = design(load_config("uno"), 2000)
    steps = [p.excitation.amplitude for p in plan if isinstance(p.excitation, Step)]
    assert steps == pytest.approx([10 / 3, -10 / 3, 20 / 3, -20 / 3, 10.0, -10.0])
    ramps = [p.excitation for p in plan if isinstance(p.excitation, Ramp)]
    assert [(r.start, r.end, r.length) for r in ramps] == [(0.0, 5.0, 1999), (0.0, -5.0, 1999)]
    prbs = [p for p in plan if isinstance(p.excitation, PRBS)]
    assert [p.held_out for p in prbs] == [False, True]
    assert {p.excitation.seed for p in prbs} == {1, 5}   # the held-out one is another signal
    assert [p.held_out for p in plan].count(True) == 1
    assert all(p.excitation.peak <= 10.0 for p in plan)   # within the voltage limit


def _records(i_of) -> list[ExperimentRecord]:
    """Steps of a known motor from rest with the current ``i_of(i)`` as the sensor reads it."""
    from motorid.ident.physical import Structure, simulate_physical

    truth = {"R": 3.0, "L": 1.5e-3, "K": 0.1, "J": 2e-4, "b": 1e-5}
    out = []
    for e, a in enumerate((4.0, -4.0, 8.0, -8.0)):
        u = np.r_[0.0, np.full(499, a)]
        y, i = simulate_physical(Structure(), truth, u, 1e-3, current=True)
        out.append(ExperimentRecord(e, None, np.arange(500), np.arange(500) * 1e-3, u, y,
                                    i=i_of(i)))
    return out


def test_check_current_tells_a_measured_a_constant_and_a_swapped_current():
    good = check_current(_records(lambda i: i), 0.026)
    assert good.status == "measured" and good.message is None
    assert good.resistance == pytest.approx(3.0, rel=0.3)   # u = R i + K ω on the steps
    # an ACS712 whose output is not wired to A0: the pin floats at one count or two
    rng = np.random.default_rng(0)
    flat = check_current(_records(lambda i: 0.013 + 0.026 * rng.integers(0, 2, len(i))),
                         0.026)
    assert flat.status == "constant" and not flat.usable
    assert "\n" not in flat.message
    assert "reads a constant" in flat.message and "not wired" in flat.message
    assert "A0" in flat.message and "speed alone" in flat.message
    swapped = check_current(_records(lambda i: -i), 0.026)
    assert swapped.status == "swapped" and swapped.usable
    assert swapped.resistance == pytest.approx(-3.0, rel=0.3)
    assert "\n" not in swapped.message
    assert "opposite in sign to the voltage" in swapped.message and "swapped" in swapped.message
    none = check_current(_records(lambda i: None))
    assert none.status == "none" and not none.usable


def test_fit_percent():
    y = np.array([0.0, 1.0, 2.0, 3.0])
    assert fit_percent(y, y) == 100.0
    assert fit_percent(y, np.full(4, 1.5)) == pytest.approx(0.0)


def _characterize(cfg, **kw):
    with SimTransport(config=cfg) as tr:
        return characterize(tr, cfg, **kw)


def test_noise_free_the_card_is_the_configured_motor_to_1e_6():
    """No encoder, no sensor: the sim's speed and current exactly as the model gives them."""
    cfg = _uno(encoder_cpr=0, noise_std=0.0)
    cfg = replace(cfg, sim=replace(cfg.sim, current=None))
    c = _characterize(cfg)
    assert c.current.status == "measured"
    for name in PARAMS:
        assert c.model[name].value == pytest.approx(UNO_TRUTH[name], rel=1e-6), name
    assert c.check.speed_fit_percent > 99.999 and c.check.current_fit_percent > 99.999
    assert c.no_load_speed.value == pytest.approx(
        (0.1 * (12.0 - 0.3) - 3.0 * 0.02) / (0.1 ** 2 + 1e-5 * 3.0), rel=1e-6)


@pytest.fixture(scope="module")
def fifty_seeds():
    """The Uno rig with its encoder and its ACS712 on the 10-bit ADC, 50 noise seeds."""
    cards = []
    for seed in range(50):
        cfg = load_config("uno").with_overrides(seed=seed)
        c = _characterize(cfg)
        cards.append({n: (c.model[n].value, c.model[n].std) for n in PARAMS})
    return cards


@pytest.mark.slow
@pytest.mark.parametrize("name", PARAMS)
def test_every_parameter_is_within_two_std_in_90_percent_of_50_seeds(fifty_seeds, name):
    within = [abs(v - UNO_TRUTH[name]) <= 2 * s for v, s in (c[name] for c in fifty_seeds)]
    assert sum(within) >= 45, (name, sum(within))
    # and the ± is a real spread, not a number that hides it: within a factor 2 of the
    # scatter of the 50 estimates
    values = np.array([c[name][0] for c in fifty_seeds])
    stds = np.array([c[name][1] for c in fifty_seeds])
    assert 0.5 < np.std(values) / np.median(stds) < 2.0, (name, np.std(values),
                                                          np.median(stds))


class _Wiring:
    """The sim's transport with the current sensor wired as a bench can get it wrong: not
    connected (the ADC reads its floating pin, one count either way), or the wires through
    the sensor swapped (the current reads backwards)."""

    def __init__(self, inner: SimTransport, fault: str) -> None:
        self.inner, self.fault = inner, fault
        self.rng = np.random.default_rng(1)

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def run(self, request):
        for block in self.inner.run(request):
            if block.i is not None:
                if self.fault == "unwired":
                    i = 0.013 + 0.026 * self.rng.integers(-1, 2, len(block))
                else:
                    i = -block.i
                block = replace(block, i=i)
            yield block



@pytest.mark.slow
def test_a_friction_free_motor_holds_friction_and_dead_zone_at_zero_and_converges():
    """The simavr harness's motor (b = 14 % of the damping, no Coulomb friction, no dead zone;
    a 1,200-count encoder and a noise-free ACS712, as firmware/sim has): the least-squares
    Coulomb friction and dead zone would be below 0, so the fit ends with both on their bound.
    The search must hold them there and converge in the other directions; it once stopped
    short, with J or b (or all five) "not determined" though each was within 1 %."""
    cfg = _uno(J=2e-5, b=2e-4, R=2.0, L=2e-3, K1=0.05, K2=0.05, encoder_cpr=1200, pwm_max=256,
               friction=0.0, deadzone=0.0)
    cfg = replace(cfg, sim=replace(cfg.sim, current=replace(cfg.sim.current, noise_std=0.0)))
    c = _characterize(cfg)
    model = c.model
    assert model.fit["converged"] and not model.fit["stopped_at_limit"]
    held = model.fit["optimizer"].rsplit("(", 1)[-1]       # "(Fc, u_dz held at their bound)"
    assert "Fc" in held and "held at" in held, model.fit["optimizer"]
    assert model.identifiability["unconverged"] == []
    truth = {"R": 2.0, "L": 2e-3, "K": 0.05, "J": 2e-5, "b": 2e-4}
    for name, value in truth.items():
        assert model[name].status == "estimated", (name, model[name].note)
        assert model[name].value == pytest.approx(value, rel=0.05), name
    stall_torque = 0.05 * 12.0 / 2.0
    assert model["Fc"].value is None or model["Fc"].value < 0.05 * stall_torque

@pytest.mark.parametrize("fault", ["unwired", "swapped"])
def test_a_miswired_sensor_is_named_and_the_fit_does_what_it_can(fault):
    cfg = load_config("uno")
    with SimTransport(config=cfg) as inner:
        c = characterize(_Wiring(inner, fault), cfg,
                         known={"R": 3.0, "b": 0.0} if fault == "unwired" else None)
    assert "\n" not in c.current.message
    if fault == "unwired":
        assert c.current.status == "constant"
        # speed only, with R and b = 0 given: K, J, friction and dead zone from the speed
        assert c.model["R"].status == "known" and c.model.fit["channels"].keys() == {"speed"}
        for name in ("K", "J", "Fc", "u_dz"):
            assert c.model[name].value == pytest.approx(UNO_TRUTH[name], rel=0.05), name
    else:
        assert c.current.status == "swapped"
        for name in PARAMS:
            assert abs(c.model[name].z) < 4, name  # fitted with the current turned round
        assert c.check.current_fit_percent > 90


def test_without_a_current_channel_the_card_says_what_it_cannot_determine():
    cfg = load_config("uno")
    c = _characterize(cfg, current=False)
    assert c.current.status == "none"
    assert {"R", "L"} <= set(c.model.undetermined)
    assert c.check is not None and c.check.current_fit_percent is None


def _cli(*argv: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "motorid", "characterize", *argv],
                          capture_output=True, text=True, timeout=600, cwd=cwd)


def _check_card(card: dict, tolerance: float) -> dict:
    rows = {r["name"]: r for r in card["card"]}
    assert list(rows)[:5] == ["R", "L", "K", "Kt", "Kv"]
    assert {"J", "b", "Fc", "u_dz", "tau_e", "tau_m", "no_load_speed"} <= set(rows)
    for name in PARAMS:
        assert rows[name]["std"] > 0, name
        assert rows[name]["value"] == pytest.approx(UNO_TRUTH[name], rel=tolerance), name
    assert rows["tau_e"]["value"] == pytest.approx(5e-4, rel=tolerance)
    assert rows["tau_m"]["value"] == pytest.approx(0.06, rel=tolerance)
    assert card["held_out"]["speed_fit_percent"] > 90
    assert card["held_out"]["current_fit_percent"] > 90
    return rows


def test_characterize_sim_end_to_end(tmp_path):
    r = _cli("--sim", "--config", "uno", "--out", "s", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "armature resistance" in r.stdout and "no-load speed at 12 V" in r.stdout
    assert "check against the held-out PRBS" in r.stdout
    assert "experiment 10/10" in r.stderr and "fitting the physical model" in r.stderr
    (folder,) = (tmp_path / "s").iterdir()
    data = load_session(folder)
    assert data.status == "complete" and data.channels == ("i",)
    assert len(data.samples) == 10 * 2000
    card = json.loads((folder / "characterization.json").read_text())
    _check_card(card, 0.05)
    assert {"models.json", "report.md", "recording.rrd"} <= {p.name for p in folder.iterdir()}
    import rerun as rr

    paths = set(rr.chunk.RrdReader(folder / "recording.rrd").store().schema().entity_paths())
    assert {f"/{w}/exp{e:04d}" for w in ("u", "y", "i", "y_physical", "i_physical")
            for e in range(10)} | {"/physical/card"} <= paths
    r = _cli("--sim", "--config", "uno", "--out", "s", "--json", "--quiet", cwd=tmp_path)
    assert r.returncode == 0 and r.stderr == ""
    assert json.loads(r.stdout)["card"] == card["card"]   # seeded: the same run


def test_characterize_speed_only_says_how_to_give_r(tmp_path):
    r = _cli("--sim", "--config", "uno", "--no-current", "--out", "s", "--quiet",
             cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "pass --known R=<ohms> with b=0" in " ".join(r.stdout.split())
    r = _cli("--sim", "--config", "uno", "--no-current", "--known", "R=3", "b=0", "--out", "s",
             "--json", "--quiet", cwd=tmp_path)
    rows = {q["name"]: q for q in json.loads(r.stdout)["card"]}
    assert rows["R"]["status"] == "known"
    assert rows["K"]["value"] == pytest.approx(0.1, rel=0.02)


def test_characterize_help_explains():
    r = subprocess.run([sys.executable, "-m", "motorid", "characterize", "--help"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    for words in ("designed set", "held out", "--known R=", "characterization.json",
                  "motorid characterize --port /dev/ttyACM0 --config uno"):
        assert words in " ".join(r.stdout.split()), words


@pytest.mark.serial
@pytest.mark.slow
def test_characterize_through_motorid_emulate_serial(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "motorid", "emulate", "--serial",
                             "--config", "uno", "--time-scale", "20"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/"), proc.stderr.read() if proc.poll() else port
        r = _cli("--port", port, "--config", "uno", "--out", "s", "--json", "--quiet",
                 cwd=tmp_path)
    finally:
        proc.terminate()
        proc.communicate(timeout=10)
    assert r.returncode == 0, r.stderr
    card = json.loads(r.stdout)
    assert card["current"]["status"] == "measured"
    _check_card(card, 0.05)
    (folder,) = (tmp_path / "s").iterdir()
    assert load_session(folder).channels == ("i",)


@pytest.mark.can
@pytest.mark.slow
def test_characterize_on_the_virtual_can_bus(tmp_path, monkeypatch):
    import argparse

    from motorid.emulator.options import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    device = device_from_args(parser.parse_args(["--serial", "--config", "uno",
                                                 "--time-scale", "20"]))
    channel = "motorid-characterize"
    monkeypatch.chdir(tmp_path)
    out = io.StringIO()
    with BusNode(CanNode(device, 3), can.Bus(interface="virtual", channel=channel),
                 own_bus=True) as node, contextlib.redirect_stdout(out):
        code = main(["characterize", "--can", f"virtual:{channel}", "--node", "3",
                     "--config", "uno", "--out", "s", "--json", "--quiet"])
    assert node.error is None
    assert code == 0
    card = json.loads(out.getvalue())
    assert card["current"]["status"] == "measured"
    _check_card(card, 0.05)


def test_characterization_json_is_plain_json():
    cfg = load_config("uno")
    c = _characterize(cfg, n_samples=600)
    card = characterization_json(c)
    text = json.dumps(card, allow_nan=False)
    assert json.loads(text)["supply_voltage"] == 12.0
    assert [e["samples"] for e in card["experiments"]] == [600] * 10


def test_no_experiment_from_rest_is_one_line():
    from motorid.characterize import fit_characterization

    plan = design(load_config("uno"), 100)
    rec = ExperimentRecord(0, None, np.arange(5, 100), np.arange(5, 100) * 1e-3,
                           np.ones(95), np.ones(95))
    with pytest.raises(CharacterizeError, match="no experiment has samples from rest"):
        fit_characterization([rec], plan, 1e-3, "motor", current=check_current([rec]))


def test_a_fit_stopped_at_its_evaluation_limit_says_so_on_the_card():
    from motorid.characterize import fit_characterization

    c = _characterize(load_config("uno"), n_samples=600)
    model, _check, notes = fit_characterization(c.records, c.plan, 1e-3, c.model.structure,
                                                current=c.current, max_evaluations=3)
    assert model.fit["stopped_at_limit"] and model.fit["evaluation_limit"] == 3
    assert model.fit["optimizer"].startswith("stopped at its limit of 3 evaluations")
    along = model.identifiability["unconverged"]
    assert along   # three simulations are not enough to converge along every direction
    for name in along:
        assert model[name].value is None
        assert model[name].note.startswith("the search stopped at its limit of 3 evaluations "
                                           "before converging along it")
    (line,) = [n for n in notes if "limit" in n]
    assert line.startswith("the fit stopped at its limit of 3 evaluations before it converged "
                           f"along {', '.join(along)} (left not determined)")
    # the full fit of the same records converged: nothing said about a limit
    assert not c.model.fit["stopped_at_limit"] and not [n for n in c.notes if "limit" in n]
