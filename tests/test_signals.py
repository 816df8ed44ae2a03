"""Excitation signals: the PRBS the firmware reproduces, square, ramp, multisine, chirp, step."""

from __future__ import annotations

import numpy as np
import pytest

from motorid.signals import (
    PRBS,
    PRBS_TAPS,
    Chirp,
    Multisine,
    Ramp,
    Square,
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


# -- square, ramp, windows and repeats ---------------------------------------------------------
def test_square_and_its_duty():
    s = Square(high=6.0, low=-3.0, half_period=4, delay=2)
    u = s.generate(14)
    np.testing.assert_array_equal(u, [0, 0, 6, 6, 6, 6, -3, -3, -3, -3, 6, 6, 6, 6])
    np.testing.assert_array_equal(s.duty(14, 12.0, 255), np.where(u > 0, 128, u * 255 / 12)
                                  .round().astype(int))
    assert s.peak == 6.0 and s.kind == "square"


def test_ramp_volts_are_exact_and_its_duty_truncates_like_c():
    r = Ramp(start=-1.0, end=2.0, length=3, delay=1)
    np.testing.assert_allclose(r.generate(6), [0, -1, 0, 1, 2, 2])
    # duty: start −21, end 42 counts (2 V is 42.5: rounded to even); then (63 · j) / 3
    np.testing.assert_array_equal(r.duty(6, 12.0, 255), [0, -21, 0, 21, 42, 42])
    down = Ramp(start=5.0, end=-5.0, length=7, delay=0)
    np.testing.assert_array_equal(down.device_values(0, 4, int), [5, 4, 3, 1])  # -10/7→-1


@pytest.mark.parametrize("signal", [Step(2.0, delay=3), PRBS(order=5, seed=3, delay=2),
                                    Square(1.0, -1.0, 5, delay=1), Ramp(0.0, 1.0, 9, delay=4),
                                    Multisine(period=16, n_tones=4), Chirp()])
def test_a_window_is_the_same_stretch_of_the_whole_signal(signal):
    whole = signal.generate(500, 0.01, repeat=70)
    np.testing.assert_allclose(signal.window(123, 321, 0.01, repeat=70), whole[123:321])
    if isinstance(signal, Multisine):
        np.testing.assert_allclose(whole[:70], signal.generate(70, 0.01))
    elif not isinstance(signal, Chirp):
        # a repeat restarts from the delay: sample delay + 70 is sample delay again
        d = getattr(signal, "delay", 0)
        np.testing.assert_allclose(whole[d + 70:d + 140], whole[d:d + 70])


def test_prbs_windows_far_into_a_continuous_run_cost_the_same_and_agree():
    p = PRBS(order=16, clock_period=1, seed=0xACE1)
    far = p.window(3_000_000, 3_000_100)
    period = 2**16 - 1
    np.testing.assert_array_equal(far, p.window(3_000_000 % period, 3_000_000 % period + 100))


def test_square_and_ramp_refuse_bad_lengths():
    with pytest.raises(ValueError, match="half_period must be an integer ≥ 1"):
        Square(half_period=0)
    with pytest.raises(ValueError, match="ramp length must be an integer ≥ 1"):
        Ramp(length=0)
    with pytest.raises(ValueError, match="continuous experiment needs repeat"):
        Chirp().window(0, 10, 0.01)
    assert excitation_from_dict({"kind": "ramp", "start": 1.0, "end": 3.0}) == Ramp(1.0, 3.0)
