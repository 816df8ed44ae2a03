"""`motorid plan`: the predicted errors match a Monte Carlo of the same design."""

from __future__ import annotations

import json

import numpy as np
import pytest

from motorid.cli import main
from motorid.config import load_config
from motorid.ident import Model
from motorid.ident.estimate import fit_groups
from motorid.plan import design_input, plan


@pytest.mark.parametrize("kind", ["step", "prbs", "chirp"])
def test_predicted_standard_deviations_match_a_monte_carlo_of_the_design(kind):
    # the paper's config: 200 experiments × 32 samples, 3 % white output noise; 800 seeded
    # repetitions of the whole design, each fitted by pooled OE as `motorid run` does
    cfg = load_config("paper")
    predicted = plan(cfg, kinds=[kind]).rows[0]
    truth = plan(cfg, kinds=[kind]).model
    u = design_input(cfg, kind, predicted.samples)
    reps = 800
    rng = np.random.default_rng(123)
    y = truth.simulate(u) + predicted.noise.white * rng.standard_normal(
        (reps, predicted.experiments, predicted.samples))
    res = fit_groups([y], [np.broadcast_to(u, y.shape)], "oe", truth.na, truth.nb, truth.nk)
    assert res.ok.all()
    th = res.theta
    gains = th[:, 2:].sum(axis=1) / (1 + th[:, :2].sum(axis=1))
    tcs = np.array([np.sort(Model(t, 2, 2, 1, 0.1).time_constants)[::-1] for t in th])
    # 800 repetitions estimate a standard deviation to ±2.5 %: 10 % is four of those
    np.testing.assert_allclose(th.std(axis=0, ddof=1), predicted.theta_std, rtol=0.1)
    assert gains.std(ddof=1) == pytest.approx(predicted.gain_std, rel=0.1)
    np.testing.assert_allclose(tcs.std(axis=0, ddof=1), predicted.time_constants_std,
                               rtol=0.1)
    # and OE has no bias to speak of: the mean is within 3 standard errors of the truth
    assert np.all(np.abs(th.mean(axis=0) - truth.theta)
                  < 3 * predicted.theta_std / np.sqrt(reps))


@pytest.mark.parametrize("kind", ["prbs", "chirp"])
def test_encoder_quantisation_predictions_match_a_monte_carlo(kind):
    # the can rig: a 16,384-count encoder's count difference at 1 kHz is the only noise;
    # each experiment follows the motor's exact trajectory with its own encoder phase
    cfg = load_config("can")
    result = plan(cfg, kinds=[kind], experiments=2, samples=1000)
    predicted, truth = result.rows[0], result.model
    u = design_input(cfg, kind, 1000)
    angle = np.cumsum(truth.simulate(u)) * truth.dt
    q = 2 * np.pi / cfg.sim.rig.encoder_cpr
    phase = np.random.default_rng(7).uniform(0, q, (400, 2, 1))
    counts = np.floor((angle + phase) / q)
    before = np.concatenate([np.floor(phase / q), counts[..., :-1]], axis=-1)
    y = (counts - before) * q / truth.dt
    res = fit_groups([y], [np.broadcast_to(u, y.shape)], "oe", 2, 3, 1)
    assert res.ok.all()
    np.testing.assert_allclose(res.theta.std(axis=0, ddof=1), predicted.theta_std, rtol=0.1)
    gains = res.theta[:, 2:].sum(axis=1) / (1 + res.theta[:, :2].sum(axis=1))
    assert gains.std(ddof=1) == pytest.approx(predicted.gain_std, rel=0.15)


def test_the_recommendation_meets_the_target_in_the_fewest_samples():
    cfg = load_config("paper")
    result = plan(cfg, target=0.02)
    best = result.recommendation
    assert best.relative <= 0.02
    # fewer samples than running any kind at the config's length until it meets 2 %
    for row in result.rows:
        assert best.total_samples <= row.experiments_for(0.02) * row.samples
    # one experiment fewer would miss it
    if best.experiments > 1:
        assert best.scaled(best.experiments - 1).relative > 0.02
    # a fixed length keeps the recommendation at that length
    fixed = plan(cfg, samples=64, target=0.02).recommendation
    assert fixed.samples == 64


def test_plan_prints_every_kind_side_by_side_and_a_runnable_recommendation(capsys):
    assert main(["plan", "--config", "paper"]) == 0
    out = capsys.readouterr().out
    for word in ("step", "prbs", "multisine", "chirp", "static gain", "time constant 1",
                 "experiments for 1 %", "Recommendation:"):
        assert word in out, word
    command = [ln.strip() for ln in out.splitlines() if ln.strip().startswith("motorid run")]
    assert len(command) == 1 and "--excitation" in command[0] and "--samples" in command[0]


def test_plan_json_has_stable_keys(capsys):
    assert main(["plan", "--config", "uno", "--excitation", "prbs", "step",
                 "--experiments", "5", "--samples", "500", "--target", "0.5%", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["format"] == 1 and doc["command"] == "plan" and doc["target"] == 0.005
    assert [d["kind"] for d in doc["designs"]] == ["prbs", "step"]
    d = doc["designs"][0]
    assert (d["experiments"], d["samples"], d["total_samples"]) == (5, 500, 2500)
    assert set(d) >= {"theta_std", "gain", "gain_std", "time_constants", "time_constants_std",
                      "time_constants_targeted", "relative_std", "noise_std", "duration_s"}
    assert doc["param_names"] == ["a1", "a2", "b1", "b2", "b3"]
    assert doc["recommendation"]["relative_std"] <= 0.005 and doc["notes"]


@pytest.mark.parametrize("argv, message", [
    (["--target", "0%"], "between 0 and 100 %"),
    (["--target", "lots"], "expected a percentage"),
    (["--config", "nope"], "config file 'nope' not found"),
    (["--model", "/nonexistent/session"], "session"),
    (["--excitation", "sine"], "invalid choice"),
    (["--samples", "0"], "expected a number ≥ 1"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        code = main(["plan", *argv])
        raise SystemExit(code)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err
    assert len([ln for ln in err.splitlines() if "error" in ln]) == 1


def test_plan_for_a_sessions_identified_model(tmp_path, capsys):
    out = tmp_path / "sessions"
    assert main(["run", "--sim", "--experiments", "20", "--out", str(out), "--quiet",
                 "--no-viewer", "--no-plots"]) == 0
    session = next(p for p in out.iterdir() if (p / "session.json").is_file())
    capsys.readouterr()
    assert main(["plan", "--model", str(session), "--excitation", "step", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    fitted = json.loads((session / "models.json").read_text())["models"]["oe"]
    assert doc["model"]["theta"] == fitted["theta"] and "OE model of session" in \
        doc["model_source"]
    assert doc["designs"][0]["noise_std"] == pytest.approx(np.sqrt(fitted["noise_variance"]))
    # the session's own design (20 unit steps) predicts the standard errors its OE fit had
    assert doc["designs"][0]["experiments"] == 20
    np.testing.assert_allclose(doc["designs"][0]["theta_std"],
                               np.sqrt(np.diag(fitted["covariance"])), rtol=1e-6)


def test_a_longer_recommendation_says_which_pole_rule_made_it_longer(capsys):
    # on the uno rig one 125-sample PRBS meets 0.5 % on the gain and τ1, but leaves the
    # electrical pole's standard deviation at 0.98: the plan must say so, not just
    # recommend 256 times as many samples
    argv = ["plan", "--config", "uno", "--excitation", "prbs", "step", "--experiments", "5",
            "--target", "0.5%"]
    assert main([*argv, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    best = doc["recommendation"]
    why = [n for n in doc["notes"] if n.startswith("the recommendation takes")]
    assert len(why) == 1
    assert why[0].startswith(f"the recommendation takes {best['total_samples']:,} samples, "
                             "not the 125 of prbs, 1 × 125, that meets the 0.5 % target")
    assert "pole at z = 0.1376 (τ2) has a standard deviation of 0.979" in why[0]
    assert "every pole must be determined to 0.05" in why[0]
    assert max(best["pole_std"]) <= 0.05
    assert main(argv) == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if "recommendation takes" in x]
    assert lines == [f"Note: {why[0]}"]


def test_no_reason_is_given_when_the_fewest_samples_already_pin_every_pole(capsys):
    assert main(["plan", "--config", "paper", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert not [n for n in doc["notes"] if n.startswith("the recommendation takes")]
