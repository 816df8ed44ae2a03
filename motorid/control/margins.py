"""Stability margins of the discrete speed loop ``C(z)·G(z)``, with python-control."""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["LoopMargins", "loop_margins", "loop_tf"]


@dataclass(frozen=True)
class LoopMargins:
    """Gain margin (dB), phase margin (°), delay margin (s), peak sensitivity Ms, and the
    crossover frequencies (Hz); inf where the loop never crosses."""

    gain_margin_db: float
    phase_margin_deg: float
    delay_margin: float
    ms: float
    crossover_hz: float
    phase_crossover_hz: float

    def to_dict(self) -> dict[str, float | None]:
        """JSON-ready (inf and NaN as ``None``)."""
        return {k: (float(v) if math.isfinite(v) else None) for k, v in asdict(self).items()}


def loop_tf(plant: Any, kp: float, ki: float) -> Any:
    """``L(z) = (Kp + Ki·z/(z−1))·G(z)`` as a discrete python-control transfer function."""
    import control

    c = control.tf([kp + ki, -kp], [1.0, -1.0], plant.sample_period)
    return c * plant.model.to_tf()


def loop_margins(plant: Any, kp: float, ki: float) -> LoopMargins:
    """The margins of the loop with SI gains ``kp``, ``ki`` (per sample)."""
    import control

    L = loop_tf(plant, kp, ki)
    with warnings.catch_warnings():   # python-control notes when it falls back to 'frd'
        warnings.filterwarnings("ignore", message="stability_margins", category=UserWarning)
        gm, pm, wpc, wgc = control.margin(L)
    T = plant.sample_period
    w = np.linspace(1e-3, math.pi / T, 20000)
    resp = L(np.exp(1j * w * T))
    ms = float(np.max(np.abs(1.0 / (1.0 + resp))))
    gm_db = 20 * math.log10(gm) if gm and math.isfinite(gm) and gm > 0 else math.inf
    dm = math.radians(pm) / wgc if wgc and math.isfinite(wgc) and wgc > 0 else math.inf
    return LoopMargins(gm_db, float(pm), float(dm), ms,
                       float(wgc) / (2 * math.pi) if math.isfinite(wgc) else math.inf,
                       float(wpc) / (2 * math.pi) if math.isfinite(wpc) else math.inf)
