"""``motorid tune``: design a PI speed controller from a session's model and predict it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from motorid.argtypes import count, positive_int
from motorid.cli.common import EXIT_OK, EXIT_USAGE, err, quiet_numerics
from motorid.control.quantities import duration, frequency, percent, speed

__all__ = ["add_parser", "cmd", "format_tune"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``tune`` and its options."""
    t = sub.add_parser(
        "tune", help="design a PI speed controller from a session's model",
        description="Design a PI speed controller for the device's integer loop from a "
                    "session's identified model: loop shaping to a bandwidth (the loop's "
                    "crossover) and phase margin, or pole placement to a settling time and "
                    "overshoot. It is designed on the discrete model with the device's "
                    "one-sample delay, then predicted by simulating the model under the "
                    "device's own integer loop (duty limit, anti-windup, encoder). Writes "
                    "controller.json and tune.png into the session; run it with `motorid run "
                    "--closed-loop SESSION/controller.json --setpoint step:50rad/s`.",
        epilog="examples:  motorid tune sessions/ID --bandwidth 8Hz --phase-margin 60\n"
               "           motorid tune sessions/ID --settling 0.3s --overshoot 5%",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    t.add_argument("session", help="session folder with models.json")
    t.add_argument("--bandwidth", type=frequency, metavar="HZ",
                   help="loop crossover frequency, e.g. 8Hz (loop shaping; default 5Hz when "
                        "no --settling)")
    t.add_argument("--phase-margin", type=float, default=60.0, metavar="DEG",
                   help="phase margin at the crossover, degrees (default 60)")
    t.add_argument("--settling", type=duration, metavar="TIME",
                   help="2 %% settling time, e.g. 0.3s (pole placement, with --overshoot)")
    t.add_argument("--overshoot", type=percent, default=None, metavar="PCT",
                   help="step overshoot with --settling, e.g. 5%% (default 5%%)")
    t.add_argument("--method", default=None, metavar="NAME",
                   help="which of the session's models to design on (default: the one its "
                        "summary names, e.g. oe)")
    t.add_argument("--step", type=speed, default=None, metavar="SPEED",
                   help="the setpoint step the prediction is made for, e.g. 50rad/s "
                        "(default: half the no-load speed)")
    t.add_argument("--samples", type=positive_int, default=None, metavar="N",
                   help="samples of the predicted step (default: the session's experiment)")
    t.add_argument("--draws", type=count, default=100, metavar="N",
                   help="parameter draws from the model's covariance for the robustness "
                        "check (default 100; 0 skips it)")
    t.add_argument("--seed", type=count, default=0, help="seed of the draws (default 0)")
    t.add_argument("--out", metavar="FILE", default=None,
                   help="where to write the controller (default SESSION/controller.json)")
    t.add_argument("--json", action="store_true", help="print controller.json to stdout")
    t.add_argument("--no-plots", action="store_true", help="do not write tune.png")
    t.set_defaults(func=cmd)


def _fmt(x: float | None, unit: str = "", digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}g}{unit}"


def format_tune(c: object) -> str:
    """The lines ``motorid tune`` prints."""
    from motorid.control.controller import Controller

    assert isinstance(c, Controller)
    d, p, m = c.design.to_dict(c.plant), c.prediction, c.margins
    g = c.gains
    met = p["metrics"]
    lines = [f"PI speed controller ({d['method'].replace('_', ' ')}: "
             + ", ".join(f"{k} {v:g}" for k, v in d["targets"].items()) + ")",
             f"  Kp = {d['kp']:.4g} V/(rad/s)   Ki = {d['ki']:.4g} V/rad   "
             f"Ti = {_fmt(d['integral_time'], ' s')}",
             f"  device: kp {g.kp}  ki {g.ki}  shift {g.shift}  limit ±{c.plant.limit_duty} "
             f"duty (±{c.plant.voltage_limit:g} V), clamping anti-windup, runaway check after "
             f"{g.runaway_samples} saturated samples",
             f"  margins: gain {_fmt(m.get('gain_margin_db'), ' dB')}, phase "
             f"{_fmt(m.get('phase_margin_deg'), '°')}, delay "
             f"{_fmt(m.get('delay_margin') and m['delay_margin'] * 1e3, ' ms')}, "
             f"Ms {_fmt(m.get('ms'))}, crossover {_fmt(m.get('crossover_hz'), ' Hz')}",
             f"  predicted step to {p['setpoint']:g} rad/s: rise {_fmt(met['rise_time'], ' s')},"
             f" overshoot {_fmt(met['overshoot'], ' %')}, settling "
             f"{_fmt(met['settling_time'], ' s')}, steady-state error "
             f"{_fmt(met['steady_state_error'], ' rad/s')}, IAE {_fmt(met['iae'], ' rad')}, "
             f"peak u {_fmt(met['peak_u'], ' V')}"]
    rb = c.robustness
    if rb.get("draws"):
        o = rb["overshoot"]
        lines.append(f"  robustness ({rb['draws']} draws from the covariance): overshoot "
                     f"{_fmt(o['p5'])}–{_fmt(o['p95'])} % (5–95 %), "
                     f"{rb['not_settled']} not settled")
    elif rb.get("reason"):
        lines.append(f"  robustness: not checked ({rb['reason']})")
    lines += [f"warning: {w}" for w in c.warnings]
    return "\n".join(lines)


def cmd(args: argparse.Namespace) -> int:
    """``motorid tune``."""
    from motorid.control.controller import CONTROLLER_FILE
    from motorid.control.design import DesignError
    from motorid.control.plant import Plant, PlantError
    from motorid.control.predict import simulate_closed_loop
    from motorid.control.tuning import Specification, step_setpoint, tune
    from motorid.safefile import FileRefusedError

    if args.settling is not None and args.bandwidth is not None:
        err("give --bandwidth (loop shaping) or --settling (pole placement), not both")
        return EXIT_USAGE
    if args.overshoot is not None and args.settling is None:
        err("--overshoot goes with --settling (pole placement); with --bandwidth give "
            "--phase-margin")
        return EXIT_USAGE
    folder = Path(args.session)
    try:
        plant = Plant.from_session(folder, args.method)
    except (PlantError, ValueError) as e:
        err(str(e))
        return EXIT_USAGE
    spec = Specification(bandwidth_hz=args.bandwidth if args.settling is None and
                         args.bandwidth is not None else (None if args.settling else 5.0),
                         phase_margin_deg=args.phase_margin, settling_time=args.settling,
                         overshoot_percent=args.overshoot or 5.0)
    step = args.step if args.step is not None else round(plant.no_load_speed / 2)
    samples = args.samples or _session_samples(folder) or 1000
    try:
        with quiet_numerics():
            controller = tune(plant, spec, step, samples, args.draws, args.seed)
    except DesignError as e:
        err(str(e))
        return EXIT_USAGE
    out = Path(args.out) if args.out else folder / CONTROLLER_FILE
    try:
        controller.save(out)
        if not args.no_plots:
            from motorid.control.plots import plot_tune

            resp = simulate_closed_loop(plant, controller.gains, step_setpoint(step, samples))
            plot_tune(out.with_name("tune.png"), controller, resp)
    except (FileRefusedError, OSError) as e:
        err(f"cannot write {out}: {e}")
        return EXIT_USAGE
    if args.json:
        sys.stdout.write(controller.to_json())
    else:
        print(format_tune(controller))
        print(f"controller: {out}")
    return EXIT_OK


def _session_samples(folder: Path) -> int | None:
    from motorid.session import MAX_META_BYTES, SessionError, read_json

    try:
        meta = read_json(folder / "session.json", MAX_META_BYTES)
        return int(meta["config"]["experiment"]["samples"])
    except (SessionError, OSError, KeyError, TypeError, ValueError):
        return None
