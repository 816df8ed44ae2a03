"""fit_physical: recovery, identifiability said plainly, uncertainty, the model's API."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from motorid.config import load_config
from motorid.ident import Experiment
from motorid.ident.physical import (
    PhysicalModel,
    Structure,
    fit_physical,
    simulate_physical,
)
from motorid.ident.physical.simulate import simulate_structure
from motorid.motor import DCMotor
from motorid.rig import CurrentSensor, MotorRig

UNO = load_config("uno-physical")
UNO_TRUTH = {"R": 3.0, "L": 1.5e-3, "K": 0.1, "J": 2e-4, "b": 1e-5, "Fc": 0.02, "u_dz": 0.3}
FRICTION = Structure(friction="coulomb", deadzone=True)


def uno_experiments(seed: int, n_exp: int = 3, n: int = 1000, *, exact: bool = False,
                    current: CurrentSensor | None = None, levels=(-4.0, 9.0)) -> list:
    """Experiments of the uno-physical rig (its PRBS, encoder, PWM), seeded; ``exact``: the
    speed at the instants without encoder or PWM; ``current``: with a current sensor."""
    rig_opts = UNO.sim.rig
    if exact:
        rig_opts = dataclasses.replace(rig_opts, encoder_cpr=0, pwm_max=0)
    rig = MotorRig(UNO.sim.motor, 1e-3, rig_opts, seed=seed)
    exc = dataclasses.replace(UNO.excitation, low=levels[0], high=levels[1], seed=1 + seed % 50)
    rng = np.random.default_rng(seed)
    out = []
    for e in range(n_exp):
        u = rig.applied_voltage(exc.generate(n, 1e-3))
        if e:
            rig.rest(0.5)
        rig.start_experiment()
        s = rig.sample(u)
        i = None
        if current is not None:
            i = current.amps(current.adc(s.i, rng), np.sign(u)) if not exact else s.i
        out.append(Experiment(u, s.y, 1e-3, i=i))
    return out


def _rel(model: PhysicalModel, truth: dict) -> dict[str, float]:
    return {n: abs(model[n].value / truth[n] - 1.0) for n in truth if model[n].value is not None}


# -- noise-free recovery ------------------------------------------------------------------------

def test_noise_free_speed_and_current_give_every_parameter_to_1e_6():
    exps = uno_experiments(0, exact=True, current=CurrentSensor())
    m = fit_physical(exps, FRICTION, true=UNO_TRUTH)
    assert m.undetermined == ()
    assert max(_rel(m, UNO_TRUTH).values()) <= 1e-6
    assert all(q.status == "estimated" for q in m.parameters.values())


def test_noise_free_speed_and_a_known_resistance_when_friction_separates_the_damping():
    # the paper's eq. (2) as an SI motor (K1 = K2; its viscous friction carries 96 % of the
    # damping), with Coulomb friction and a dead zone: from speed and R alone, the friction
    # acting on the shaft tells the damping's split, so everything is determined
    truth = {"R": 1.348, "L": 0.5, "K": 0.1, "J": 0.01, "b": 0.178, "Fc": 0.004, "u_dz": 0.05}
    rng = np.random.default_rng(2)
    u = [np.repeat(rng.choice([-1.0, 0.4, 1.0], 40), 25) for _ in range(3)]
    exps = [Experiment(x, simulate_physical(FRICTION, truth, x, 0.01), 0.01) for x in u]
    m = fit_physical(exps, FRICTION, known={"R": 1.348}, true=truth)
    assert m.undetermined == ()
    assert max(_rel(m, truth).values()) <= 1e-6
    assert m["R"].status == "known" and m["R"].std is None


def test_noise_free_mechanical_structure_with_direction_dependent_friction():
    st = Structure("mechanical", friction="asymmetric", input_gain=35.15, motion="linear")
    truth = {"M": 93.0, "Fv_pos": 160.0, "Fv_neg": 230.0, "Fc_pos": 21.0, "Fc_neg": 21.5}
    rng = np.random.default_rng(3)
    u = [np.repeat(rng.normal(0.0, 1.5, 200), 50) for _ in range(2)]
    exps = [Experiment(x, simulate_physical(st, truth, x, 1e-3), 1e-3) for x in u]
    m = fit_physical(exps, st, true=truth)
    assert max(_rel(m, truth).values()) <= 1e-6
    assert m["M"].unit == "kg" and m["Fc_pos"].unit == "N"


def test_noise_free_motor_with_direction_dependent_friction_gives_every_parameter_to_1e_6():
    # the Uno rig with its friction and viscous damping different backward: speed and current
    rig_opts = dataclasses.replace(UNO.sim.rig, encoder_cpr=0, pwm_max=0, friction=0.02,
                                   friction_negative=0.012, viscous_negative=4e-5)
    rig = MotorRig(UNO.sim.motor, 1e-3, rig_opts, seed=0)
    st = Structure(friction="asymmetric", deadzone=True)
    truth = {"R": 3.0, "L": 1.5e-3, "K": 0.1, "J": 2e-4, "b_pos": 1e-5, "b_neg": 4e-5,
             "Fc_pos": 0.02, "Fc_neg": 0.012, "u_dz": 0.3}
    exc = dataclasses.replace(UNO.excitation, low=-4.0, high=9.0, seed=4)
    exps = []
    for e in range(3):
        u = rig.applied_voltage(exc.generate(1000, 1e-3))
        if e:
            rig.rest(0.5)
        rig.start_experiment()
        smp = rig.sample(u)
        exps.append(Experiment(u, smp.y, 1e-3, i=smp.i))
    m = fit_physical(exps, st, true=truth)
    assert m.undetermined == ()
    assert set(_rel(m, truth)) == set(truth)
    assert max(_rel(m, truth).values()) <= 1e-6


def test_the_start_comes_from_the_linear_output_error_model():
    from motorid import ident
    from motorid.ident.physical import estimate

    rng = np.random.default_rng(7)
    u = [np.repeat(rng.choice([3.0, 9.0], 100), 10) for _ in range(2)]
    clean = [simulate_physical(Structure(), UNO_TRUTH, x, 1e-3) for x in u]
    exps = [Experiment(x, y + 0.05 * rng.standard_normal(len(y)), 1e-3)
            for x, y in zip(u, clean, strict=True)]
    oe = ident.fit(exps, method="oe", na=2, nb=2, nk=1)
    s_oe = np.sort(np.log(np.asarray(oe.poles).real) / 1e-3)      # fast, slow (1/s)
    gain, slow, fast = estimate._linear_starts(exps, Structure())[0]
    assert gain == pytest.approx(float(oe.static_gain), rel=1e-12)
    assert (fast, slow) == pytest.approx(tuple(s_oe), rel=1e-12)
    # and the physical start (R known) has that gain and those poles (to the 1e-2-weighted
    # pull toward the prior that maps them to R, L, K, J, b); SRIV's fast pole is 5e-5 away
    sriv = ident.fit(exps, method="sriv", na=2, nb=2, nk=1)
    s_sriv = np.sort(np.log(np.asarray(sriv.poles).real) / 1e-3)
    assert abs(s_sriv[0] / s_oe[0] - 1) > 2e-5
    items = list(exps)
    p = estimate._start(items, estimate._batches(items), Structure(), {"R": 3.0}, False)
    motor = DCMotor(J=p["J"], b=p["b"], R=p["R"], L=p["L"], K1=p["K"], K2=p["K"])
    s = np.sort(np.linalg.eigvals(motor.state_space()[0][:2, :2]).real)
    assert motor.static_gain == pytest.approx(float(oe.static_gain), rel=1e-5)
    np.testing.assert_allclose(s, s_oe, rtol=1e-5)


# -- identifiability, said plainly ----------------------------------------------------------------

def test_speed_alone_gives_the_gain_and_two_poles_and_no_resistance_or_inductance():
    motor = DCMotor(J=2e-4, b=1e-5, R=3.0, L=1.5e-3, K1=0.1, K2=0.1)
    u = np.repeat(np.random.default_rng(0).choice([3.0, 9.0], 200), 10)
    y = simulate_physical(Structure(), UNO_TRUTH, u, 1e-3)
    y = y + 0.02 * np.random.default_rng(1).standard_normal(len(y))
    m = fit_physical(Experiment(u, y, 1e-3))
    assert m.undetermined == ("R", "L", "K", "J", "b")
    for name in m.undetermined:
        assert m[name].value is None and m[name].std is None
        assert "symmetry" in m[name].note
    determined = [n for n, q in m.derived.items() if q.value is not None]
    assert sorted(determined) == ["gain", "tau_fast", "tau_slow"]
    assert m.identifiability["null_dimension"] == 2
    # they are the linear motor's, within their standard deviations
    s = np.sort(np.linalg.eigvals(motor.state_space()[0][:2, :2]).real)
    assert abs(m["gain"].value - motor.static_gain) < 4 * m["gain"].std
    assert abs(m["tau_fast"].value + 1 / s[0]) < 4 * m["tau_fast"].std
    assert abs(m["tau_slow"].value + 1 / s[1]) < 4 * m["tau_slow"].std
    advice = " ".join(m.identifiability["advice"])
    assert "R" in advice and "current" in advice
    # a structure without Coulomb friction: the advice speaks of no friction torque
    assert "Coulomb" not in advice and "friction torque" not in advice
    assert "R·a, L·a, J/a, b/a (K unchanged)" in advice
    assert "two poles, and nothing else in this structure tells them apart" in advice


def test_one_input_magnitude_leaves_a_dead_zone_indistinguishable_from_a_gain():
    exps = uno_experiments(1, n_exp=2, exact=True, levels=(-9.0, 9.0))
    m = fit_physical(exps, FRICTION, known={"R": 3.0})
    assert m["u_dz"].value is None
    assert any("one magnitude" in a for a in m.identifiability["advice"])


def test_a_one_way_excitation_determines_the_sum_of_dead_zone_and_friction_not_the_split():
    # a shaft that never reverses feels the dead zone and the Coulomb friction as nearly one
    # offset: their sum, the break-away voltage, is determined far better than either
    exps = uno_experiments(2, n_exp=2, levels=(3.0, 9.0))
    m = fit_physical(exps, dataclasses.replace(FRICTION, measurement="mean_speed"),
                     known={"R": 3.0}, true=UNO_TRUTH)
    b = m["u_breakaway_pos"]
    assert abs(b.z) < 3
    split = [q.std for q in (m["u_dz"], m["u_friction"]) if q.std is not None]
    assert all(s > 20 * b.std for s in split) or m["u_dz"].value is None


# -- the Uno rig, speed and a known R -----------------------------------------------------------

def _coverage(seeds: range) -> dict[str, list[float]]:
    z: dict[str, list[float]] = {}
    for seed in seeds:
        m = fit_physical(uno_experiments(seed), dataclasses.replace(
            FRICTION, measurement="mean_speed"), known={"R": 3.0}, true=UNO_TRUTH)
        for q in m.quantities():
            if q.status == "estimated" and q.z is not None:
                z.setdefault(q.name, []).append(q.z)
    return z


def test_uno_rig_speed_and_known_resistance_within_two_standard_deviations():
    z = _coverage(range(5))
    # what is determined: L, the dead zone, and the combinations; what is not: the damping's
    # split (b is 0.3 % of it), hence K, J, b and Fc in N·m
    assert {"L", "u_dz", "gain", "tau_fast", "tau_slow", "u_friction"} <= set(z)
    assert not {"K", "J", "b", "Fc"} & set(z)
    inside = np.mean([abs(v) < 2 for vs in z.values() for v in vs])
    assert inside >= 0.85


@pytest.mark.slow
def test_uno_rig_speed_and_known_resistance_coverage_over_100_seeds():
    z = _coverage(range(100))
    for name, values in z.items():
        assert len(values) >= 90, f"{name} determined in only {len(values)} of 100 runs"
        share = np.mean(np.abs(values) < 2)
        assert share >= 0.9, f"{name}: within 2σ in {100 * share:.0f} % of the runs"


def test_the_current_channel_determines_all_five_and_the_friction():
    # a Hall sensor like an ACS712-5A (185 mV/A around 2.5 V, ±13.5 A) on the Uno's 10-bit ADC:
    # 26 mA per count
    sensor = CurrentSensor(mv_per_a=185.0, zero_mv=2500.0, noise_std=0.01)
    exps = uno_experiments(4, current=sensor)
    m = fit_physical(exps, dataclasses.replace(FRICTION, measurement="mean_speed"),
                     true=UNO_TRUTH)
    assert m.undetermined == ()
    for name in ("R", "L", "K", "J", "Fc", "u_dz"):
        assert abs(m[name].z) < 4, (name, m[name].value, m[name].std)
    assert m["K"].relative_std < 0.01 and m["R"].relative_std < 0.01


def test_the_standard_deviation_matches_the_spread_of_repeated_fits_under_coloured_noise():
    # an encoder's mean speed carries the difference of two quantisation errors: strongly
    # coloured noise; the output-error sandwich with the residuals' AR model gives the spread
    # (white-noise formulas would not), and the CRB for that noise lies below it
    truth = {"R": 1.348, "L": 0.5, "K": 0.1, "J": 0.01, "b": 0.178}
    u = np.repeat(np.random.default_rng(0).choice([-1.0, 1.0], 40), 8)
    clean = simulate_physical(Structure(), truth, u, 0.1)
    est, std, crb = [], [], []
    for seed in range(60):
        q = 0.02 * np.random.default_rng(seed + 1).random(len(u) + 1)
        m = fit_physical(Experiment(u, clean + np.diff(q), 0.1), known={"R": 1.348, "L": 0.5},
                         true=truth)
        est.append([m[n].value for n in ("K", "J", "b")])
        std.append([m[n].std for n in ("K", "J", "b")])
        crb.append([m[n].crb_std for n in ("K", "J", "b")])
    spread, mean_std = np.std(est, axis=0), np.mean(std, axis=0)
    np.testing.assert_allclose(mean_std, spread, rtol=0.25)
    assert np.all(np.mean(crb, axis=0) < 0.8 * mean_std)


# -- the model ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def uno_model() -> PhysicalModel:
    return fit_physical(uno_experiments(5, exact=True), FRICTION, known={"R": 3.0, "b": 1e-5},
                        true=UNO_TRUTH)


def test_derived_quantities_and_the_datasheet_constants(uno_model):
    m = uno_model
    assert m["Kt"].value == m["K"].value and m["Kt"].unit == "N·m/A"
    assert m["Kv"].value == pytest.approx(60 / (2 * math.pi * m["K"].value))
    assert m["tau_e"].value == pytest.approx(m["L"].value / 3.0)
    assert m["tau_m"].value == pytest.approx(3.0 * m["J"].value / m["K"].value ** 2)
    assert m["u_breakaway_pos"].value == pytest.approx(0.9, rel=1e-6)
    w = m.no_load_speed(12.0)
    assert w.value == pytest.approx((0.1 * 11.7 - 3.0 * 0.02) / (0.01 + 3e-5), rel=1e-6)
    assert w.std is not None and w.std < 1e-3


def test_to_tf_and_simulate(uno_model):
    m = uno_model
    lin = m.to_linear()
    motor = DCMotor(J=2e-4, b=1e-5, R=3.0, L=1.5e-3, K1=0.1, K2=0.1)
    theta, na, nb, nk = motor.discretize(1e-3).arx_theta("speed")
    assert (lin.na, lin.nb, lin.nk) == (na, nb, nk)
    np.testing.assert_allclose(lin.theta, theta, rtol=1e-6, atol=1e-9)
    assert m.to_tf().dt == 1e-3
    u = np.repeat([0.0, 9.0, -4.0, 0.0], 100)
    np.testing.assert_allclose(m.simulate(u), simulate_physical(FRICTION, UNO_TRUTH, u, 1e-3),
                               rtol=1e-5, atol=1e-4)
    y, i = m.simulate(u, current=True)
    assert i[150] > 0 and i[250] < 0


def test_round_trip_through_json(uno_model):
    import json

    m = uno_model
    again = PhysicalModel.from_dict(json.loads(json.dumps(m.to_dict())))
    assert again.structure == m.structure
    assert again.determined == m.determined
    assert again.parameters == m.parameters and again.derived == m.derived
    assert again.to_dict() == m.to_dict()
    assert m.to_dict()["linear"]["theta"] == m.to_linear().to_dict()["theta"]


def test_json_holds_no_number_for_an_undetermined_parameter():
    import json

    u = np.repeat(np.random.default_rng(0).choice([3.0, 9.0], 200), 10)
    y = simulate_physical(Structure(), UNO_TRUTH, u, 1e-3)
    y = y + 0.02 * np.random.default_rng(1).standard_normal(len(y))
    m = fit_physical(Experiment(u, y, 1e-3))
    assert m.undetermined == ("R", "L", "K", "J", "b")
    d = json.loads(json.dumps(m.to_dict(), allow_nan=False))   # strict JSON: null, not NaN
    assert d["point"] == {n: None for n in ("R", "L", "K", "J", "b")}
    assert d["free"] == ["R", "L", "K", "J", "b"]
    assert all(v is None for row in d["covariance"] for v in row)
    assert all(v is None for row in d["crb"] or [] for v in row)
    assert all(np.isnan(v) for row in m.to_mat()["covariance"] for v in row)
    again = PhysicalModel.from_dict(d)
    assert again.to_dict() == d                     # the round trip keeps the nulls
    assert again.undetermined == m.undetermined and again.derived == m.derived
    # the linear part (gain and poles: determined) is still there, as fitted
    np.testing.assert_array_equal(again.to_linear().theta, m.to_linear().theta)
    with pytest.raises(ValueError, match="holds no value for R, L, K, J, b"):
        again.simulate(u)


def test_json_keeps_the_determined_rows_of_the_covariance():
    # the Uno's b is 0.3 % of the damping: with R alone, K, J, b and Fc stay undetermined
    m = fit_physical(uno_experiments(5, exact=True), FRICTION, known={"R": 3.0})
    d = m.to_dict()
    gone = set(m.undetermined)
    assert {"K", "J", "b", "Fc"} <= gone and "u_dz" not in gone
    assert {n for n, v in d["point"].items() if v is None} == gone
    assert d["point"]["R"] == 3.0 and d["point"]["u_dz"] == pytest.approx(0.3, rel=1e-4)
    for a, name in enumerate(m.free):
        for b, other in enumerate(m.free):
            if name in gone or other in gone:
                assert d["covariance"][a][b] is None
            else:
                assert d["covariance"][a][b] == pytest.approx(m.covariance[a, b], rel=1e-15)


def test_kv_from_a_datasheet_stands_for_k():
    exps = uno_experiments(6, n_exp=2, exact=True)
    m = fit_physical(exps, FRICTION, known={"R": 3.0, "Kv": 60 / (2 * math.pi * 0.1)})
    assert m["K"].status == "known" and m["K"].value == pytest.approx(0.1)
    assert m["J"].value == pytest.approx(2e-4, rel=1e-4)


# -- bad input ------------------------------------------------------------------------------------

def test_bad_input_is_named():
    e = Experiment(np.ones(50), np.ones(50), 1e-3)
    with pytest.raises(ValueError, match="'Q' is not a parameter of this structure; it has R"):
        fit_physical(e, known={"Q": 1.0})
    with pytest.raises(ValueError, match="known R = -2 must be > 0"):
        fit_physical(e, known={"R": -2.0})
    with pytest.raises(ValueError, match="have no current but others do"):
        fit_physical([e, Experiment(np.ones(50), np.ones(50), 1e-3, i=np.ones(50))])
    with pytest.raises(ValueError, match="needs the input gain g"):
        Structure("mechanical")
    with pytest.raises(ValueError, match="offset is not identifiable"):
        Structure(friction="asymmetric", offset=True)
    with pytest.raises(ValueError, match="i .current. must have the shape of u"):
        Experiment(np.ones(5), np.ones(5), 1e-3, i=np.ones(4))


# -- sensitivities --------------------------------------------------------------------------------

@pytest.mark.parametrize("structure, params", [
    (Structure(friction="coulomb", deadzone=True, offset=True, measurement="mean_speed"),
     {**UNO_TRUTH, "tau0": 0.004}),
    (Structure(friction="asymmetric", deadzone=True),
     {"R": 3.0, "L": 1.5e-3, "K": 0.1, "J": 2e-4, "b_pos": 1e-4, "b_neg": 3e-4,
      "Fc_pos": 0.02, "Fc_neg": 0.012, "u_dz": 0.3}),
    (Structure("mechanical", friction="coulomb", offset=True, input_gain=35.0),
     {"M": 90.0, "Fv": 200.0, "Fc": 20.0, "offset": -3.0}),
])
def test_sensitivities_are_the_derivatives_of_the_simulated_output(structure, params):
    rng = np.random.default_rng(7)
    u = np.repeat(rng.choice([-4.0, 9.0, 0.5], 60), 15)[None].repeat(2, 0)
    u[1] *= 0.7   # (0.5 V · 0.6 would sit on the dead zone's kink)
    free = structure.parameters
    sim = simulate_structure(structure, params, u, 1e-3, free, sensitivities=True)
    S = sim.speed_sensitivity()
    assert sim.switches > 10   # stops, break-aways and reversals are in the data
    for q, name in enumerate(free):
        h = 1e-6 * abs(params[name])
        up, dn = dict(params), dict(params)
        up[name] += h
        dn[name] -= h
        fd = (simulate_structure(structure, up, u, 1e-3).speed()
              - simulate_structure(structure, dn, u, 1e-3).speed()) / (2 * h)
        assert np.linalg.norm(fd - S[..., q]) <= 1e-4 * np.linalg.norm(fd), name
