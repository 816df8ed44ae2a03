"""The monitored input: an operating profile, looped, with a small PRBS dither on top.

A profile is a CSV of time (s) and voltage (V), with or without a header row, held from each
time to the next (zero-order hold) and repeated from its start after its last time plus one
step. The dither is a random binary sequence of ±``dither`` V whose bits last ``bit`` s: it
keeps the model identifiable while the profile itself may dwell on one voltage for a long
time. :func:`streamed_input` yields the sum, clipped to the voltage limit, as the host
streams it (``ExperimentRequest(source=...)``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from motorid import safefile

__all__ = ["Profile", "load_profile", "SIM_PROFILE", "streamed_input", "DITHER_BIT"]

DITHER_BIT = 0.01
"""s per dither bit (a tenth of a small motor's mechanical time constant or less)."""

MAX_PROFILE_BYTES = 64 << 20


class Profile:
    """Times (s, increasing from 0) and the voltage held from each (V)."""

    def __init__(self, t: np.ndarray, v: np.ndarray, name: str = "profile") -> None:
        t = np.asarray(t, dtype=float)
        v = np.asarray(v, dtype=float)
        if t.ndim != 1 or t.shape != v.shape or len(t) < 1:
            raise ValueError(f"{name}: needs rows of time and voltage")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
            raise ValueError(f"{name}: a time or voltage is not a number")
        if np.any(np.diff(t) <= 0):
            k = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
            raise ValueError(f"{name}: times must increase; row {k + 1} ({t[k]:g} s) does not")
        self.t = t - t[0]
        self.v = v
        self.name = name
        step = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
        self.period = float(self.t[-1] + step)

    @property
    def peak(self) -> float:
        """Largest |V|."""
        return float(np.max(np.abs(self.v)))

    def values(self, sample_period: float, k0: int, n: int) -> np.ndarray:
        """Voltages of samples ``k0 … k0 + n − 1`` (looped)."""
        tk = np.fmod((k0 + np.arange(n)) * sample_period, self.period)
        idx = np.searchsorted(self.t, tk + 1e-12, side="right") - 1
        return self.v[np.clip(idx, 0, len(self.v) - 1)]


SIM_PROFILE = Profile(np.array([0.0, 4.0, 7.0, 13.0, 16.0, 24.0, 26.0]),
                      np.array([6.0, 8.5, 4.5, 7.0, 3.5, 8.0, 5.5]), "simulated duty cycle")
"""The operating profile of ``motorid monitor --sim``: a 30 s duty cycle of a conveyor
between 3.5 V and 8.5 V, the shaft always turning one way."""


def load_profile(path: str | Path) -> Profile:
    """Read a profile CSV (time, voltage).

    Raises
    ------
    ValueError
        Unreadable, fewer than two columns, a value that is not a number, times that do not
        increase (one line naming the file and the row).
    """
    path = Path(path)
    try:
        text = safefile.read_regular(path, MAX_PROFILE_BYTES).decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"--profile {path}: cannot read it: {e}") from None
    t, v = [], []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cells = [c.strip() for c in line.replace(";", ",").split(",")]
        if len(cells) < 2:
            raise ValueError(f"--profile {path}: row {number} has {len(cells)} column; give "
                             "time (s) and voltage (V)")
        try:
            t.append(float(cells[0]))
            v.append(float(cells[1]))
        except ValueError:
            if not t:  # a header
                continue
            raise ValueError(f"--profile {path}: row {number} is not two numbers: "
                             f"{line[:60]!r}") from None
    if not t:
        raise ValueError(f"--profile {path}: no rows of time and voltage")
    return Profile(np.array(t), np.array(v), f"--profile {path}")


def streamed_input(profile: Profile, sample_period: float, dither: float, limit: float,
                   seed: int = 0, chunk: int = 1000) -> Iterator[np.ndarray]:
    """The profile plus the dither, clipped to ±``limit`` V, forever, ``chunk`` at a time."""
    rng = np.random.default_rng(seed)
    per_bit = max(1, int(round(DITHER_BIT / sample_period)))
    k = 0
    carry = np.zeros(0)
    while True:
        need = chunk - len(carry)
        bits = rng.integers(0, 2, math.ceil(need / per_bit) + 1) * 2.0 - 1.0
        d = np.repeat(bits, per_bit)
        d = np.r_[carry, d]
        carry = d[chunk:]
        u = profile.values(sample_period, k, chunk) + dither * d[:chunk]
        k += chunk
        yield np.clip(u, -limit, limit)
