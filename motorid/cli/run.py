"""``motorid run``: run a study on a transport and keep it as a session."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from motorid.argtypes import can_node, count, nonempty, positive_int
from motorid.cli import physical
from motorid.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    err,
    load_study_config,
    nothing_fitted,
    quiet_numerics,
    reach_device,
    stop_code,
)
from motorid.control.quantities import setpoint_profile
from motorid.interrupts import Terminated

__all__ = ["add_parser", "cmd", "make_transport", "planned_seconds", "EXCITATIONS",
           "CONFIRM_SECONDS"]

EXCITATIONS = ("step", "prbs", "multisine", "chirp")
STEP_DELAY = 10
"""Samples at setpoint 0 before a closed-loop step (as the tune prediction has them)."""


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``run`` and its options."""
    r = sub.add_parser(
        "run", help="run a study and keep it as a session",
        description="Run the configured experiments, stream samples to the session folder and "
                    "the Rerun recording, fit as it goes, and print the identified models. "
                    "With no transport option the simulated motor is used (--sim).")
    src = r.add_mutually_exclusive_group()
    src.add_argument("--sim", action="store_true",
                     help="simulated motor from the config's [sim] table (the default)")
    src.add_argument("--port", metavar="URL",
                     type=nonempty("give a device path such as /dev/ttyACM0 (see `motorid "
                                   "ports`) or a URL such as socket://host:port"),
                     help="serial device running motorid's firmware, e.g. /dev/ttyACM0, COM3, "
                          "or a pyserial URL such as socket://host:port")
    src.add_argument("--can", metavar="SPEC",
                     type=nonempty("give a channel such as can0 or INTERFACE:CHANNEL such as "
                                   "socketcan:can0 or slcan:/dev/ttyACM0"),
                     help="CAN node through python-can: a channel such as can0, or "
                          "interface:channel such as virtual:bus0 or slcan:/dev/ttyACM0")
    r.add_argument("--baud", type=positive_int, default=None,
                   help="--port: serial baud rate (default 1000000; the firmware also speaks "
                        "115200)")
    r.add_argument("--node", type=can_node, default=None,
                   help="--can: CAN node id, 0..63 (default 0)")
    r.add_argument("--bitrate", type=positive_int, default=None,
                   help="--can: CAN bit rate in bit/s (default: the config's [can] bitrate, e.g. "
                        "1000000 in the can config; else python-can's configuration)")
    r.add_argument("--config", metavar="FILE", default=None,
                   type=nonempty("give a TOML file or a shipped config: paper, uno, can"),
                   help="study config: a TOML file or the name of a shipped config "
                        "(paper, uno, can); default paper (the paper's study)")
    r.add_argument("--experiments", type=positive_int, metavar="N",
                   help="number of experiments (overrides [experiment] experiments)")
    r.add_argument("--samples", type=positive_int, metavar="N",
                   help="samples per experiment (overrides [experiment] samples)")
    r.add_argument("--excitation", choices=EXCITATIONS,
                   help="excitation kind; its parameters come from the config's "
                        "[excitation.<kind>] table, else the kind's defaults")
    r.add_argument("--seed", type=count, metavar="S",
                   help="seed of the simulated noise and load (overrides [sim] seed)")
    r.add_argument("--no-current", action="store_true",
                   help="do not record the motor current even when the device has a current "
                        "channel (by default it is recorded whenever the device's INFO offers "
                        "one; [experiment] current = false does the same)")
    r.add_argument("--out", metavar="DIR", default="sessions",
                   type=nonempty("give a folder, e.g. --out sessions"),
                   help="parent folder of session folders (default ./sessions)")
    r.add_argument("--realtime", action="store_true",
                   help="simulation: pace samples to the wall clock (demos, the live viewer); "
                        "by default it runs as fast as it can")
    view = r.add_mutually_exclusive_group()
    view.add_argument("--viewer", action="store_true",
                      help="also open the Rerun viewer (only where there is a display)")
    view.add_argument("--no-viewer", dest="viewer", action="store_false",
                      help="do not open a viewer (the default; recording.rrd is always written)")
    r.add_argument("--connect", metavar="URL",
                   type=nonempty("give a viewer's URL such as "
                                 "rerun+http://127.0.0.1:9876/proxy"),
                   help="also stream to a running Rerun viewer, e.g. "
                        "rerun+http://127.0.0.1:9876/proxy")
    r.add_argument("--no-plots", action="store_true",
                   help="write report.md without its PNG plots (faster)")
    r.add_argument("--quiet", action="store_true",
                   help="print nothing but errors (no progress bar, no table, no paths)")
    r.add_argument("--yes", "-y", action="store_true",
                   help="start a real-time run longer than 5 minutes without asking")
    loop = r.add_argument_group("closed loop (a controller from `motorid tune`)")
    loop.add_argument("--closed-loop", metavar="CONTROLLER", default=None,
                      type=nonempty("give a controller.json written by `motorid tune`"),
                      help="run the device's PI speed loop with this controller.json (or a "
                           "session folder holding one) instead of the open-loop excitation, "
                           "and report the measured response against its prediction")
    loop.add_argument("--setpoint", metavar="PROFILE", default=None, type=setpoint_profile,
                      help="--closed-loop: the setpoint, e.g. step:50rad/s (a step after "
                           "10 samples at 0; default: the step the controller was tuned for)")
    physical.add_run_arguments(r)
    r.set_defaults(func=cmd)


DEFAULT_BAUD = 1_000_000
DEFAULT_NODE = 0
_TRANSPORT_OPTIONS = (("baud", "--baud", "port", "--port"), ("node", "--node", "can", "--can"),
                      ("bitrate", "--bitrate", "can", "--can"))


def check_transport_options(args: argparse.Namespace) -> None:
    """Refuse an option of one transport given with another (it would be ignored).

    Raises
    ------
    ValueError
        One line naming the option and the transport it belongs to.
    """
    for attr, option, needs, transport in _TRANSPORT_OPTIONS:
        value = getattr(args, attr, None)
        if value is not None and getattr(args, needs, None) is None:
            raise ValueError(f"{option} {value} applies only with {transport}; drop it, or add "
                             f"{transport}")


def _check_can_spec(spec: str) -> None:
    interface, sep, channel = spec.strip().partition(":")
    if sep and not interface:
        raise ValueError(f"--can {spec!r} has no interface before the colon; give "
                         "INTERFACE:CHANNEL such as socketcan:can0, or the channel alone")
    if sep and not channel.strip():
        raise ValueError(f"--can {spec!r} has no channel after the colon; give "
                         f"INTERFACE:CHANNEL such as {interface}:can0 or virtual:bus0, or "
                         f"--can {interface} to take the channel from python-can's "
                         "configuration")


def make_transport(args: argparse.Namespace, cfg: Any) -> tuple[str, Any]:
    """The transport the options name, and its scheme (part of the session's name).

    Raises
    ------
    ValueError
        An option value the transport refuses (an empty port, an unknown CAN interface, an
        option of another transport).
    """
    from motorid.transport import create_transport

    check_transport_options(args)
    if args.port is not None:
        if not args.port.strip():
            raise ValueError("--port is empty; give a device path such as /dev/ttyACM0 (see "
                             "`motorid ports`) or a URL such as socket://host:port")
        baud = DEFAULT_BAUD if args.baud is None else args.baud
        return "serial", create_transport("serial", port=args.port, baud=baud)
    if args.can is not None:
        if not args.can.strip():
            raise ValueError("--can is empty; give a channel such as can0 or INTERFACE:CHANNEL "
                             "such as socketcan:can0 or slcan:/dev/ttyACM0")
        _check_can_spec(args.can)
        bitrate = args.bitrate if args.bitrate is not None else cfg.can.bitrate
        node = DEFAULT_NODE if args.node is None else args.node
        return "can", create_transport("can", channel=args.can, node=node, bitrate=bitrate)
    return "sim", create_transport("sim", config=cfg, realtime=args.realtime)


def cmd(args: argparse.Namespace) -> int:
    """``motorid run``."""
    from motorid.config import ConfigError
    from motorid.progress import ProgressBar
    from motorid.runner import Runner, VoltageLimitExceeded
    from motorid.session import SessionError, SessionWriter
    from motorid.transport import TransportError
    from motorid.viz import RerunSink, ViewerUnreachable, probe_viewer

    try:
        cfg = load_study_config(args.config, args)
        physical_sinks = physical.run_sinks(args, cfg)
    except (ConfigError, physical.UsageError) as e:
        err(str(e))
        return EXIT_USAGE
    try:
        closed = _closed_loop(args, cfg)
    except ValueError as e:
        err(str(e))
        return EXIT_USAGE
    if args.realtime and (args.port is not None or args.can is not None):
        err("--realtime paces the simulation; a device already runs in real time (drop it)")
        return EXIT_USAGE
    try:
        scheme, transport = make_transport(args, cfg)
    except (ValueError, TypeError) as e:
        err(str(e))
        return EXIT_USAGE
    except ImportError as e:
        err(f"the {('serial' if args.port is not None else 'CAN')} transport cannot be loaded "
            f"({e})")
        return EXIT_USAGE
    realtime = args.realtime or args.port is not None or args.can is not None
    seconds = planned_seconds(cfg)
    if realtime and not args.quiet:
        print(planned_line(cfg, seconds, realtime), file=sys.stderr)
    if realtime and seconds > CONFIRM_SECONDS and not args.yes and _interactive():
        if not _confirm(f"this run takes {_duration(seconds)}; start it? [y/N] "):
            transport.close()
            print("not started (pass --yes to skip this question)", file=sys.stderr)
            return EXIT_FAILED
    if args.connect:
        try:
            probe_viewer(args.connect)
        except ViewerUnreachable as e:
            err(str(e))
            return EXIT_USAGE
    # reach the device before a session folder exists: a wrong port or a silent node is one
    # line and no empty session
    code = reach_device(transport)
    if code is not None:
        return code
    if closed is not None:
        from motorid.control import ControllerMismatch

        try:
            closed[0].check_device(transport.info, cfg.experiment.sample_period,
                                   cfg.experiment.voltage_limit)
        except ControllerMismatch as e:
            transport.close()
            err(f"{e} (nothing was recorded)")
            return EXIT_USAGE
    with transport:  # from here on, every way out zeroes the output and releases the device
        try:
            session = SessionWriter(args.out, scheme, cfg.to_dict(), command=sys.argv)
        except SessionError as e:
            err(str(e))
            return EXIT_USAGE
        rerun = RerunSink(session.path / "recording.rrd", viewer=args.viewer,
                          connect=args.connect)
        show = not args.quiet
        loop_sink = None
        plan = None
        if closed is not None:
            from motorid.control.validation import ClosedLoopSink
            from motorid.runner import ClosedLoopPlan
            from motorid.signals import Step

            controller, speed = closed
            loop_sink = ClosedLoopSink(controller, speed, session.path, rerun,
                                       plots=not args.no_plots)
            plan = ClosedLoopPlan(Step(speed, delay=STEP_DELAY), controller.gains,
                                  controller.plant.voltage_limit)
        sinks: list[Any] = [session, *physical_sinks, rerun] + (
            [loop_sink] if loop_sink is not None else []) + ([ProgressBar()] if show else [])
        runner = Runner(transport, cfg, sinks=sinks, closed_loop=plan)
        if show:
            print(f"session {session.path}", file=sys.stderr)
        try:
            with quiet_numerics():
                result = runner.run()
        except (KeyboardInterrupt, Terminated) as stop:
            n = session.meta["samples"]["received"]
            what = "interrupted" if isinstance(stop, KeyboardInterrupt) else str(stop)
            print(f"{what}: output zeroed, {n} samples kept in {session.path}; "
                  f"fit them with `motorid fit {session.path}`", file=sys.stderr)
            return stop_code(stop)
        except (TransportError, VoltageLimitExceeded, SessionError) as e:
            err(f"{e} (session {session.path} kept, marked aborted)")
            return EXIT_FAILED
        except ValueError as e:  # a request the config let through but the runner refused
            err(str(e))
            return EXIT_USAGE
    for note in rerun.notes if show else ():
        print(f"note: {note}", file=sys.stderr)
    code = _write_results(args, session, result, runner, rerun)
    if loop_sink is not None:
        code = _closed_loop_results(loop_sink, show, code)
    return code


def _closed_loop(args: argparse.Namespace, cfg: Any) -> tuple[Any, float] | None:
    """The controller and the setpoint step of ``--closed-loop``, checked against the
    config; ``None`` in open loop.

    Raises
    ------
    ValueError
        One line: a bad controller file, a setpoint beyond the no-load speed, --setpoint
        without --closed-loop.
    """
    if args.closed_loop is None:
        if args.setpoint is not None:
            raise ValueError("--setpoint is for --closed-loop CONTROLLER; add it, or drop "
                             "--setpoint")
        return None
    from motorid.control import load_controller

    controller = load_controller(args.closed_loop)
    speed = args.setpoint[1] if args.setpoint else controller.prediction.get("setpoint")
    if speed is None:
        raise ValueError("give the setpoint, e.g. --setpoint step:50rad/s")
    plant = controller.plant
    if abs(speed) > plant.no_load_speed:
        raise ValueError(f"setpoint {speed:g} rad/s is beyond the motor's no-load speed at "
                         f"the {plant.voltage_limit:g} V limit ({plant.no_load_speed:.1f} rad/s"
                         " by its model): the loop would sit at full drive; ask for less")
    return controller, float(speed)


def _closed_loop_results(sink: Any, show: bool, code: int) -> int:
    from motorid.control.validation import comparison_table

    if sink.error or sink.summary is None:
        err(f"closed loop: {sink.error or 'nothing to compare'}")
        return code
    try:
        sink.write_report()
    except OSError as e:
        err(f"closed loop: report.md not updated ({e})")
    if show:
        print(f"closed loop, step to {sink.setpoint:g} rad/s:")
        print(comparison_table(sink.summary))
        ident = sink.summary.get("identification") or {}
        if "static_gain" in ident:
            print(f"closed-loop identification ({ident['method']}): static gain "
                  f"{ident['static_gain']:.4g} rad/s/V")
        print(f"closed_loop.json: {sink.folder / 'closed_loop.json'}")
    return code



def _write_results(args: argparse.Namespace, session: Any, result: Any, runner: Any,
                   rerun: Any) -> int:
    """The complete session's models.json, models.mat and report; the exit code."""
    from motorid.report import print_results, write_results

    show = not args.quiet
    refit = f"`motorid fit {session.path}` writes them again"
    try:
        with quiet_numerics():
            write_results(session.path, result, session.meta, plots=not args.no_plots,
                          records=runner.records, views=rerun.views)
    except (KeyboardInterrupt, Terminated) as stop:
        what = "interrupted" if isinstance(stop, KeyboardInterrupt) else str(stop)
        print(f"{what} while writing the results; the session {session.path} is complete "
              f"and {refit}", file=sys.stderr)
        return stop_code(stop)
    except OSError as e:
        err(f"{e}; the session {session.path} is complete and {refit}")
        return EXIT_FAILED
    why = nothing_fitted(result)
    if why is not None:
        n = session.meta["samples"]["received"]
        err(f"{why} (session {session.path} kept: {n} samples)")
        return EXIT_USAGE
    if show:
        print_results(result)
    physical.print_run(result, runner.sinks, show)
    if show:
        print(f"session complete: {session.path}")
    return EXIT_OK


CONFIRM_SECONDS = 300.0
"""A real-time run planned longer than this asks before it starts (on a terminal)."""


def planned_seconds(cfg: Any) -> float:
    """Device time a study takes: every experiment's samples and the rests between them."""
    ex = cfg.experiment
    n = ex.experiments
    return n * ex.samples * ex.sample_period + max(n - 1, 0) * ex.rest


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    if h:
        return f"{h} h {m:02d} min"
    if m:
        return f"{m} min {s:02d} s"
    return f"{s} s"


def planned_line(cfg: Any, seconds: float, realtime: bool) -> str:
    """One line: the study's size and how long it runs."""
    ex = cfg.experiment
    what = (f"planned: {ex.experiments} experiments × {ex.samples} samples at "
            f"{ex.sample_period:g} s, {ex.rest:g} s rests: {_duration(seconds)}")
    return what + ("" if realtime else " of simulated time (it runs as fast as it can)")


def _interactive() -> bool:
    return sys.stdin.isatty() and sys.stderr.isatty()


def _confirm(question: str) -> bool:
    print(question, end="", file=sys.stderr, flush=True)
    try:
        answer = sys.stdin.readline()
    except (EOFError, KeyboardInterrupt):
        return False
    return answer.strip().lower() in ("y", "yes")
