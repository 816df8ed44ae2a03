"""The excitations a device generates from a RUN, as the protocol defines them.

:func:`excitation_values` is the normative definition of ``docs/protocol.md`` ("Excitations")
in executable form, computed from the RUN fields alone (independently of the host's
:mod:`motorid.signals`, which must agree with it bit for bit): the value of every sample
``k`` of a STEP, PRBS, SQUARE or RAMP experiment, before the device clamps it to
``±limit_duty``. With ``j = k − delay`` (``j < 0``: value 0) and, when ``repeat = R > 0``,
``j ← j mod R`` (the PRBS restarts from ``seed`` at every ``j = 0``):

- STEP: ``high``;
- PRBS: ``high`` while bit 0 of the LFSR state is 1, else ``low``; the state starts at
  ``seed`` and steps (``lsb = s & 1; s >>= 1; if lsb: s ^= taps``) after every
  ``clock_period`` samples;
- SQUARE: ``high`` if ``(j / clock_period) % 2 == 0`` else ``low`` (integer division);
- RAMP: ``low + ((high − low) · min(j, clock_period)) / clock_period``, the division
  truncating toward zero as C99's does (the product needs 33 bits: ``int64_t`` in C).

Any window of samples costs O(window), whatever ``k`` is (the PRBS through one cycle of its
LFSR), so a continuous experiment that runs for hours costs the same per block as a short one.

>>> from motorid.protocol.messages import Run, ExcitationKind
>>> run = Run(1, 1000, 12, 4, 255, 0, kind=ExcitationKind.RAMP, delay=2, low=-3,
...           high=4, clock_period=5, repeat=8)
>>> excitation_values(run, 0, 12).tolist()
[0, 0, -3, -2, -1, 1, 2, 4, 4, 4, -3, -2]
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from motorid.protocol.messages import ExcitationKind, Run

__all__ = ["excitation_values", "prbs_cycle", "c_div"]


def c_div(a: np.ndarray, b: int) -> np.ndarray:
    """Integer division truncating toward zero (C99's ``/``), element-wise, exactly."""
    a = np.asarray(a, dtype=np.int64)
    q = np.abs(a) // abs(int(b))
    return np.where((a < 0) != (b < 0), -q, q)


@lru_cache(maxsize=64)
def prbs_cycle(taps: int, seed: int) -> tuple[np.ndarray, int]:
    """Bit 0 of the LFSR state after ``c`` steps from ``seed``, for ``c`` through its cycle.

    Returns ``(bits, start)``: ``bits[c]`` for ``c < len(bits)``, and for larger ``c`` the
    sequence repeats ``bits[start:]`` (``start`` is 0 for the maximum-length masks, whose
    cycle contains the seed; another mask may enter a cycle that does not).
    """
    seen = np.full(1 << 16, -1, dtype=np.int64)
    bits = []
    state = int(seed) & 0xFFFF
    c = 0
    while seen[state] < 0:
        seen[state] = c
        bits.append(state & 1)
        lsb = state & 1
        state >>= 1
        if lsb:
            state ^= taps
        state &= 0xFFFF
        c += 1
    return np.array(bits, dtype=np.uint8), int(seen[state])


def _prbs_bits(taps: int, seed: int, clock: np.ndarray) -> np.ndarray:
    bits, start = prbs_cycle(int(taps), int(seed))
    length = len(bits) - start
    index = np.where(clock < len(bits), clock, start + (clock - start) % length)
    return bits[np.minimum(index, len(bits) - 1)]


def excitation_values(run: Run, k0: int, k1: int) -> np.ndarray:
    """The excitation values (int64) of samples ``k0 … k1 − 1`` of ``run``, before clamping.

    They are duty counts in open loop, setpoints (1/16 count per period) in closed loop.

    Raises
    ------
    ValueError
        A kind the device does not generate (STREAM, unknown), or a field out of range
        (``clock_period`` 0 for PRBS/SQUARE/RAMP, ``seed`` 0 for PRBS).
    """
    kind = run.kind
    if kind == ExcitationKind.STREAM:
        raise ValueError("a STREAM experiment's values come from the host's SETPOINTS")
    if kind not in (ExcitationKind.STEP, ExcitationKind.PRBS, ExcitationKind.SQUARE,
                    ExcitationKind.RAMP):
        raise ValueError(f"unknown excitation kind {kind}")
    if kind != ExcitationKind.STEP and run.clock_period < 1:
        raise ValueError(f"{ExcitationKind(kind).name} needs clock_period ≥ 1")
    if kind == ExcitationKind.PRBS and run.seed == 0:
        raise ValueError("PRBS needs a non-zero seed")
    j = np.arange(k0, k1, dtype=np.int64) - run.delay
    active = j >= 0
    j = np.where(active, j, 0)
    if run.repeat:
        j %= run.repeat
    low, high, cp = int(run.low), int(run.high), int(run.clock_period)
    if kind == ExcitationKind.STEP:
        values = np.full(len(j), high, dtype=np.int64)
    elif kind == ExcitationKind.PRBS:
        values = np.where(_prbs_bits(run.taps, run.seed, j // cp) == 1, high, low)
    elif kind == ExcitationKind.SQUARE:
        values = np.where((j // cp) % 2 == 0, high, low)
    else:
        values = low + c_div((high - low) * np.minimum(j, cp), cp)
    return np.where(active, values, 0).astype(np.int64)
