"""The tune plots: the loop's Bode diagram and the predicted closed-loop step."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_tune", "plot_closed_loop"]


def plot_tune(path: str | Path, controller: Any, response: Any) -> Path:
    """``L(e^{jωT})``'s magnitude and phase with the crossover and margins, and the
    predicted step (speed and voltage), in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from motorid.control.margins import loop_tf
    from motorid.safefile import replacing

    plant, design = controller.plant, controller.design
    T = plant.sample_period
    w = np.logspace(math.log10(0.5), math.log10(math.pi / T), 600)
    L = loop_tf(plant, design.kp, design.ki)(np.exp(1j * w * T))
    fig, ax = plt.subplots(3, 1, figsize=(7.5, 8.5), constrained_layout=True)
    f = w / (2 * math.pi)
    ax[0].semilogx(f, 20 * np.log10(np.abs(L)), color="C0")
    ax[0].axhline(0, color="0.6", lw=0.8)
    ax[0].set_ylabel("|L| (dB)")
    m = controller.margins
    ax[0].set_title(f"loop C·G: crossover {m.get('crossover_hz') or math.nan:.2f} Hz, "
                    f"PM {m.get('phase_margin_deg') or math.nan:.0f}°, "
                    f"GM {m.get('gain_margin_db') or math.inf:.1f} dB, Ms {m.get('ms'):.2f}")
    ax[1].semilogx(f, np.degrees(np.unwrap(np.angle(L))), color="C0")
    ax[1].axhline(-180, color="0.6", lw=0.8)
    ax[1].set_ylabel("∠L (°)")
    ax[1].set_xlabel("frequency (Hz)")
    ax[2].plot(response.t, response.r, color="0.5", lw=1, label="setpoint")
    ax[2].plot(response.t, response.y, color="C1", lw=1, label="predicted speed")
    ax[2].set_ylabel("speed (rad/s)")
    ax[2].set_xlabel("time (s)")
    ax2 = ax[2].twinx()
    ax2.plot(response.t, response.u, color="C2", lw=0.8, alpha=0.6, label="predicted u (V)")
    ax2.set_ylabel("u (V)")
    lines = ax[2].get_lines() + ax2.get_lines()   # one legend for both axes
    ax[2].legend(lines, [ln.get_label() for ln in lines], loc="lower right")
    path = Path(path)
    with replacing(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)
    return path


def plot_closed_loop(path: str | Path, measured: list[tuple[Any, Any, Any, Any]],
                     predicted: Any) -> Path:
    """Measured speed of each experiment over the predicted one, and their inputs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from motorid.safefile import replacing

    fig, ax = plt.subplots(2, 1, figsize=(7.5, 6), sharex=True, constrained_layout=True)
    for i, (t, _r, y, u) in enumerate(measured):
        ax[0].plot(t, y, color="C0", lw=0.8, alpha=0.6, label="measured" if i == 0 else None)
        ax[1].plot(t, u, color="C0", lw=0.8, alpha=0.6, label="measured" if i == 0 else None)
    ax[0].plot(predicted.t, predicted.r, color="0.4", lw=1, label="setpoint")
    ax[0].plot(predicted.t, predicted.y, color="C3", lw=1.2, ls="--", label="predicted")
    ax[1].plot(predicted.t, predicted.u, color="C3", lw=1.2, ls="--", label="predicted")
    ax[0].set_ylabel("speed (rad/s)")
    ax[1].set_ylabel("u (V)")
    ax[1].set_xlabel("time from the experiment's start (s)")
    ax[0].legend(loc="lower right")
    ax[0].set_title("closed loop: measured vs predicted")
    path = Path(path)
    with replacing(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)
    return path
