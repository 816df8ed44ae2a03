"""Config files: the shipped studies, and one clear error per kind of bad input."""

from __future__ import annotations

import numpy as np
import pytest

from motorid.config import ConfigError, config_from_dict, load_config, shipped_configs
from motorid.motor import PAPER_MOTOR
from motorid.signals import PRBS, Step


def test_paper_config_is_the_papers_study():
    cfg = load_config("paper")
    assert cfg.experiment.sample_period == 0.1
    assert cfg.experiment.samples == 32
    assert cfg.experiment.experiments == 200
    assert cfg.excitation == Step(amplitude=1.0, delay=1)
    assert cfg.sim.motor == PAPER_MOTOR
    assert cfg.sim.rig.noise_percent == 3.0
    assert (cfg.fit.na, cfg.fit.nb, cfg.fit.nk) == (2, 2, 1)
    assert cfg.report.paper is True


def test_shipped_configs_are_found_by_name_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert {"paper", "uno"} <= set(shipped_configs())
    assert load_config("uno").name == "uno"
    assert load_config("paper.toml").name == "paper"


def test_uno_fit_orders_match_what_its_encoder_measures():
    cfg = load_config("uno")
    rig = cfg.sim.rig
    assert rig.encoder_cpr == 4000 and rig.pwm_max == 255 and rig.supply_voltage == 12.0
    assert cfg.experiment.sample_period == 0.001
    assert rig.measurement == "mean_speed"
    _, na, nb, nk = cfg.sim.motor.discretize(cfg.experiment.sample_period).arx_theta(
        rig.measurement)
    assert (cfg.fit.na, cfg.fit.nb, cfg.fit.nk) == (na, nb, nk) == (2, 3, 1)
    assert cfg.experiment.block_size <= 32  # the firmware's largest block
    assert cfg.excitation.peak <= cfg.experiment.voltage_limit < rig.supply_voltage


def test_snapshot_round_trips():
    cfg = load_config("uno")
    snap = cfg.to_dict()
    again = config_from_dict({k: v for k, v in snap.items() if k not in ("name", "source")})
    assert again.experiment == cfg.experiment and again.fit == cfg.fit
    assert again.sim == cfg.sim and again.excitation == cfg.excitation


def test_excitation_override_uses_the_kinds_table_and_checks_the_limit():
    cfg = load_config("paper").with_overrides(excitation="prbs", experiments=3, seed=9)
    assert cfg.excitation == PRBS(high=1.0, low=-1.0, order=5, clock_period=1, seed=1)
    assert cfg.experiment.experiments == 3 and cfg.sim.seed == 9
    u = cfg.excitation.generate(31)
    assert np.count_nonzero(u > 0) == 16  # one maximum-length period: 16 ones, 15 zeros


def _write(tmp_path, text):
    p = tmp_path / "study.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, words", [
    ("[experiment]\nsampels = 3\n", ["sampels", "allowed", "samples"]),
    ("[experimnt]\n", ["experimnt", "allowed"]),
    ("[experiment]\nsample_period = -0.1\n", ["sample_period", "-0.1", "allowed"]),
    ("[experiment]\nsamples = 70000\n", ["samples", "70000", "1 to 65535"]),
    ("[experiment]\nexperiments = 2.5\n", ["experiments", "2.5", "whole number"]),
    ("[experiment]\nvoltage_limit = 0.5\n", ["peak 1 V", "voltage_limit = 0.5"]),
    ("[excitation]\nkind = \"sawtooth\"\n", ["sawtooth", "chirp", "prbs"]),
    ("[excitation]\nkind = \"prbs\"\nordr = 7\n", ["ordr", "allowed"]),
    ("[excitation]\nkind = \"prbs\"\norder = 40\n", ["order", "40"]),
    ("[fit]\nmethods = [\"magic\"]\n", ["magic", "oe"]),
    ("[fit]\nna = -1\n", ["na", "-1"]),
    ("[sim]\nR = 0\n", ["R", "0", "> 0"]),
    ("[sim]\nnoise_std = 0.1\nnoise_percent = 3\n", ["noise_std", "noise_percent"]),
    ("[sim]\npwm_max = 255\n", ["pwm_max", "supply_voltage"]),
    ("[sim]\nsupply_voltage = 3.0\n", ["voltage_limit = 5 V", "supply_voltage = 3 V"]),
    ("[sim.load]\nkind = \"wind\"\n", ["wind", "constant"]),
    ("[experiment\n", ["not valid TOML"]),
])
def test_bad_config_gives_one_line_naming_key_value_and_allowed(tmp_path, text, words):
    with pytest.raises(ConfigError) as info:
        load_config(_write(tmp_path, text))
    msg = str(info.value)
    assert "\n" not in msg
    assert "study.toml" in msg
    for w in words:
        assert w in msg, (w, msg)


def test_missing_config_file_lists_the_shipped_ones(tmp_path):
    with pytest.raises(ConfigError, match="not found.*paper.*uno"):
        load_config(tmp_path / "nope.toml")


def test_bad_override_is_a_config_error():
    with pytest.raises(ConfigError, match="--experiments = 0"):
        load_config("paper").with_overrides(experiments=0)


def test_too_few_samples_for_the_orders_is_refused():
    with pytest.raises(ConfigError, match="--samples = 5 is too few for orders na=2 nb=2"):
        load_config("paper").with_overrides(samples=5)
    with pytest.raises(ConfigError, match=r"\[experiment\] samples = 6 is too few"):
        config_from_dict({"experiment": {"samples": 6}})
