"""The simulated rig's friction, offset and dead zone follow the physical model's equations."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from motorid.config import ConfigError, config_from_dict, load_config
from motorid.ident.physical import Structure, simulate_physical
from motorid.motor import DCMotor
from motorid.rig import MotorRig, RigOptions

UNO = DCMotor(J=2e-4, b=1e-5, R=3.0, L=1.5e-3, K1=0.1, K2=0.1)
DT = 1e-3


def _prbs(n: int, levels=(-4.0, 9.0), hold: int = 20, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.repeat(rng.choice(levels, n // hold + 1), hold)[:n]


def _rig_states(options: RigOptions, u: np.ndarray) -> np.ndarray:
    rig = MotorRig(UNO, DT, options)
    rig.start_experiment()
    return rig._advance(u, np.zeros(len(u)))


CASES = {
    "coulomb + dead zone": (RigOptions(friction=0.02, deadzone=0.3),
                            Structure(friction="coulomb", deadzone=True),
                            {"Fc": 0.02, "u_dz": 0.3}),
    "coulomb + offset": (RigOptions(friction=0.02, torque_offset=0.004),
                         Structure(friction="coulomb", offset=True),
                         {"Fc": 0.02, "tau0": 0.004}),
    "asymmetric": (RigOptions(friction=0.02, friction_negative=0.012, viscous_negative=4e-5,
                              deadzone=0.2),
                   Structure(friction="asymmetric", deadzone=True),
                   {"Fc_pos": 0.02, "Fc_neg": 0.012, "b_pos": 1e-5, "b_neg": 4e-5,
                    "u_dz": 0.2}),
    "linear + dead zone": (RigOptions(deadzone=0.3), Structure(deadzone=True), {"u_dz": 0.3}),
}


@pytest.mark.parametrize("case", list(CASES))
def test_the_model_integrates_the_rigs_equations(case):
    options, structure, extra = CASES[case]
    u = _prbs(1500)
    x = _rig_states(options, u)
    params = {"R": 3.0, "L": 1.5e-3, "K": 0.1, "J": 2e-4, "b": 1e-5, **extra}
    speed, current = simulate_physical(structure, params, u, DT, current=True)
    scale = np.abs(x[:, 1]).max()
    np.testing.assert_allclose(speed, x[:-1, 1], rtol=0, atol=1e-11 * scale)
    np.testing.assert_allclose(current, x[:-1, 0], rtol=0, atol=1e-11 * np.abs(x[:, 0]).max())
    # the encoder's mean speed is the angle's difference: the same in both
    mean = simulate_physical(dataclasses.replace(structure, measurement="mean_speed"), params,
                             u, DT)
    np.testing.assert_allclose(mean[1:], np.diff(x[:-1, 2]) / DT, rtol=0, atol=1e-10 * scale)


def test_the_shaft_breaks_away_at_the_dead_zone_plus_the_friction_voltage():
    # steady break-away: K (u − u_dz) / R = Fc  ⇒  u_b = u_dz + R Fc / K = 0.3 + 0.6 = 0.9 V
    options = RigOptions(friction=0.02, deadzone=0.3)
    below = _rig_states(options, np.full(300, 0.89))
    above = _rig_states(options, np.full(300, 0.91))
    assert np.all(below[:, 1] == 0.0) and np.all(below[:, 2] == 0.0)     # stuck, exactly
    assert below[-1, 0] == pytest.approx((0.89 - 0.3) / 3.0)             # i = u_eff / R
    assert above[-1, 1] > 0.05
    # moving, the steady speed is ω = (K (u − u_dz) − R Fc) / (K² + b R)
    steady = _rig_states(options, np.full(1500, 6.0))[-1, 1]
    assert steady == pytest.approx((0.1 * 5.7 - 3.0 * 0.02) / (0.01 + 3e-5), rel=1e-9)


def test_a_reversing_shaft_passes_through_zero_and_a_stopping_one_sticks():
    options = RigOptions(friction=0.02)
    u = np.r_[np.full(200, 6.0), np.full(200, -6.0), np.zeros(300)]
    x = _rig_states(options, u)
    w = x[:, 1]
    assert w[199] > 0 and w[399] < 0                      # forward, then backward
    assert np.count_nonzero(w[200:400] == 0.0) <= 1      # no dwell at the reversal
    assert np.all(w[-100:] == 0.0)                        # at 0 V it coasts to a stop and sticks
    assert np.ptp(x[-100:, 2]) == 0.0


def test_a_constant_torque_offset_turns_the_shaft_backward_when_it_beats_friction():
    # τ0 = 0.03 N·m > Fc = 0.02 N·m: with no voltage the shaft turns backward
    x = _rig_states(RigOptions(friction=0.02, torque_offset=0.03), np.zeros(2000))
    assert x[-1, 1] == pytest.approx(-(0.03 - 0.02) * 3.0 / (0.01 + 3e-5), rel=1e-6)
    # below the friction it stays
    still = _rig_states(RigOptions(friction=0.02, torque_offset=0.015), np.zeros(500))
    assert np.all(still[:, 1] == 0.0)


def test_without_the_new_terms_the_rig_is_unchanged():
    # no friction: the exact linear motor, in one step per period
    u = _prbs(400)
    x = _rig_states(RigOptions(), u)
    _, omega = UNO.discretize(DT).simulate(u)
    np.testing.assert_allclose(x[:-1, 1], omega, rtol=1e-12, atol=1e-12)
    assert RigOptions().is_linear and not RigOptions(deadzone=0.1).is_linear
    assert RigOptions(torque_offset=0.01).is_linear           # a constant torque is affine


def test_rest_with_friction_ends_stuck_at_zero_current():
    rig = MotorRig(UNO, DT, RigOptions(friction=0.02, deadzone=0.3, encoder_cpr=4000))
    rig.start_experiment()
    rig.measure(rig.applied_voltage(_prbs(500)))
    rig.rest(0.5)
    i, w, _ = rig.state
    assert w == 0.0 and abs(i) < 1e-12


def test_config_keys_of_the_friction_model():
    cfg = load_config("uno")
    assert cfg.sim.rig.friction == 0.02 and cfg.sim.rig.deadzone == 0.3
    data = {"sim": {"friction": 0.01, "friction_negative": 0.015, "viscous_negative": 2e-5,
                    "torque_offset": -0.002, "deadzone": 0.25}}
    rig = config_from_dict(data).sim.rig
    assert (rig.friction_negative, rig.viscous_negative, rig.torque_offset, rig.deadzone) == \
        (0.015, 2e-5, -0.002, 0.25)
    # the session snapshot (JSON: null for the unset ones) reads back
    snap = load_config("uno").to_dict()
    again = config_from_dict({k: v for k, v in snap.items() if k not in ("name", "source")})
    assert again.sim == load_config("uno").sim
    with pytest.raises(ConfigError, match=r"\[sim\] deadzone = -0.1 is out of range"):
        config_from_dict({"sim": {"deadzone": -0.1}})
    with pytest.raises(ConfigError, match=r"\[sim\] friction_negative = -1 is out of range"):
        config_from_dict({"sim": {"friction_negative": -1}})
    with pytest.raises(ConfigError, match="unknown key"):
        config_from_dict({"sim": {"dead_zone": 0.1}})


def test_uno_physical_drives_the_uno_rig_both_ways():
    uno, phys = load_config("uno"), load_config("uno-physical")
    assert phys.sim == uno.sim
    assert phys.excitation.low < 0 < phys.excitation.high
    assert not math.isclose(abs(phys.excitation.low), phys.excitation.high)
