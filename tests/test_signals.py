"""Excitation signals: the PRBS the firmware reproduces, multisine, chirp, step."""

from __future__ import annotations

import numpy as np
import pytest

from motorid.signals import (
    PRBS,
    PRBS_TAPS,
    Chirp,
    Multisine,
    Step,
    duty_to_volts,
    excitation_from_dict,
    prbs_bits,
    volts_to_duty,
)


@pytest.mark.parametrize("order", sorted(PRBS_TAPS))
def test_prbs_is_maximum_length(order):
    period = 2**order - 1
    bits = prbs_bits(2 * period, order=order, seed=1)
    np.testing.assert_array_equal(bits[:period], bits[period:])
    assert int(bits[:period].sum()) == 2 ** (order - 1)  # balanced: one more 1 than 0s
    # no shorter period
    for d in range(1, period):
        if period % d == 0:
            assert not np.array_equal(bits[:period - d], bits[d:period])


def test_prbs_follows_the_galois_definition_step_by_step():
    # order 4, mask 0xC, seed 1: states 1, 0xC, 6, 3, 0xD, 0xA (lsb out, xor mask if it was 1)
    bits = prbs_bits(6, order=4, seed=1)
    np.testing.assert_array_equal(bits, [1, 0, 0, 1, 1, 0])
    held = prbs_bits(12, order=4, seed=1, clock_period=2)
    np.testing.assert_array_equal(held, np.repeat(bits, 2))


def test_prbs_levels_delay_and_duty():
    p = PRBS(high=2.0, low=-1.0, order=5, delay=3, seed=7)
    u = p.generate(40)
    assert u[:3].tolist() == [0.0, 0.0, 0.0]
    assert set(np.unique(u[3:])) == {-1.0, 2.0}
    d = p.duty(40, supply_voltage=12.0, pwm_max=255)
    np.testing.assert_allclose(duty_to_volts(d, 12.0, 255), np.where(
        u == 0, 0.0, np.where(u > 0, 42 * 12 / 255, -21 * 12 / 255)))
    assert p.peak == 2.0


def test_step_and_duty():
    s = Step(amplitude=6.0, delay=10)
    u = s.generate(20)
    assert u[:10].sum() == 0 and np.all(u[10:] == 6.0)
    assert s.duty(20, 12.0, 255)[10] == volts_to_duty(6.0, 12.0, 255) == 128


def test_multisine_schroeder_peak_and_spectrum():
    m = Multisine(amplitude=1.5, period=64, n_tones=10)
    u = m.generate(128)
    assert np.max(np.abs(u)) == pytest.approx(1.5)
    np.testing.assert_allclose(u[:64], u[64:])
    spec = np.abs(np.fft.rfft(u[:64]))
    assert np.all(spec[1:11] > 1e-6 * spec.max())
    assert np.all(spec[11:] < 1e-9 * spec.max())
    rms = np.sqrt(np.mean(u[:64] ** 2))
    assert 1.5 / rms < 2.0  # Schroeder phases keep the crest factor low


def test_chirp_sweeps_from_f0_to_f1():
    c = Chirp(amplitude=1.0, f0=0.5, f1=5.0)
    dt = 0.001
    u = c.generate(10000, dt)
    assert np.max(np.abs(u)) <= 1.0
    t_cross = np.flatnonzero(np.diff(np.signbit(u))) * dt
    mid = (t_cross[1:] + t_cross[:-1]) / 2
    measured = 1 / (2 * np.diff(t_cross))  # half a period between zero crossings
    expected = 0.5 + (5.0 - 0.5) * mid / 10.0
    np.testing.assert_allclose(measured, expected, rtol=0.05)
    assert expected[-1] > 4.5
    with pytest.raises(ValueError, match="dt"):
        c.generate(10)


def test_excitation_from_dict_names_the_allowed_parameters():
    assert excitation_from_dict({"kind": "step", "amplitude": 2.0}) == Step(amplitude=2.0)
    with pytest.raises(ValueError, match="allowed"):
        excitation_from_dict({"kind": "step", "amplitude": 1.0, "width": 3})
    with pytest.raises(ValueError, match="chirp"):
        excitation_from_dict({"kind": "sawtooth"})
