"""The tuned PI against Ziegler–Nichols on the simulated Uno rig, side by side in one run.

An open-loop identification session of the Uno rig (friction, dead zone, encoder) is
fitted; from its model `motorid tune`'s loop-shaping design (8 Hz, 60°) (8 Hz and
20 Hz crossover, 60°) and Ziegler–Nichols' step-response PI are run in closed loop on the
same rig for the same step, and the measured IAE of each is printed with the ratio of
Ziegler–Nichols' to the 20 Hz design's. The input's chatter (RMS of its sample-to-sample
change over the second half) shows what IAE alone does not: Ziegler–Nichols' loop is
unstable in the linear sense (negative phase margin) and holds a limit cycle between the
voltage rails.

    python benchmarks/bench_tune.py [--step 30] [--experiments 5]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from motorid.cli import main
from motorid.cli.common import load_study_config
from motorid.control import Plant, design_loop_shaping, ziegler_nichols
from motorid.control.margins import loop_margins
from motorid.control.predict import smoothing_window, step_metrics
from motorid.signals import Step
from motorid.transport import create_transport
from motorid.transport.base import ExperimentRequest


def measure(cfg, gains, speed: float, n: int = 1000) -> object:
    with create_transport("sim", config=cfg) as tr:
        tr.open()
        req = ExperimentRequest(0, cfg.experiment.sample_period, n, Step(speed, delay=10),
                                cfg.experiment.voltage_limit, mode="closed_loop",
                                controller=gains)
        blocks = list(tr.run(req))
    t, u, y, r = (np.concatenate([getattr(b, c) for b in blocks]) for c in "tuyr")
    return t - t[0], r, y, u


def main_(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--step", type=float, default=30.0, help="rad/s (default 30)")
    ap.add_argument("--experiments", type=int, default=5)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        assert main(["run", "--sim", "--config", "uno", "--experiments",
                     str(args.experiments), "--quiet", "--no-plots", "--out", tmp]) == 0
        (folder,) = Path(tmp).iterdir()
        plant = Plant.from_session(folder)
    cfg = load_study_config("uno", None)
    window = smoothing_window(plant.speed_resolution, args.step, plant.sample_period)
    rows = []
    for name, design in (("tuned (8 Hz, 60°)", design_loop_shaping(plant, 8.0, 60.0)),
                         ("tuned (20 Hz, 60°)", design_loop_shaping(plant, 20.0, 60.0)),
                         ("Ziegler–Nichols (step)", ziegler_nichols(plant))):
        t, r, y, u = measure(cfg, design.gains, args.step)
        m = step_metrics(t, r, y, u, window)
        mg = loop_margins(plant, design.kp, design.ki)
        rows.append((name, m, mg))
        chatter = float(np.sqrt(np.mean(np.diff(u[len(u) // 2:]) ** 2)))
        print(f"{name:<24} IAE {m.iae:7.3f} rad  overshoot {m.overshoot:5.1f} %  settling "
              f"{m.settling_time:6.3f} s  PM {mg.phase_margin_deg:6.1f}°  Ms {mg.ms:5.2f}  "
              f"chatter {chatter:5.2f} V")
    ratio = rows[2][1].iae / rows[1][1].iae
    print(f"IAE ratio Ziegler–Nichols / tuned (20 Hz): {ratio:.2f}× (step {args.step:g} "
          f"rad/s, measured on the simulated Uno rig; the 8 Hz design's: "
          f"{rows[2][1].iae / rows[0][1].iae:.2f}×)")
    return 0 if ratio > 1 else 1


if __name__ == "__main__":
    sys.exit(main_())
