"""``motorid monitor``: keep the model current while the motor works, and raise an alarm
when it drifts from a baseline session (docs/monitoring.md)."""

from __future__ import annotations

import argparse
import math
import os
import re
import shlex
import subprocess
import sys
import time
from typing import Any

from motorid.argtypes import can_node, nonempty, positive_float, positive_int
from motorid.cli.common import EXIT_FAILED, EXIT_OK, EXIT_USAGE, err, quiet_numerics
from motorid.interrupts import Terminated

__all__ = ["add_parser", "cmd", "parse_duration", "EXIT_DRIFT"]

EXIT_DRIFT = 3
"""Exit status of ``--exit-on-drift`` at the first alarm."""

_DURATION_UNITS = {"": 1.0, "s": 1.0, "ms": 1e-3, "min": 60.0, "m": 60.0, "h": 3600.0,
                   "d": 86400.0, "day": 86400.0}
NON_TTY_STATUS_SECONDS = 60.0
"""Without a terminal the status line is printed once per minute of device time."""


def parse_duration(text: str) -> float:
    """``30s``, ``10min``, ``2h``, ``1.5d`` or plain seconds → seconds.

    Raises
    ------
    argparse.ArgumentTypeError
        Not a positive duration.
    """
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([a-z]*)\s*", text.lower())
    if not m or m.group(2) not in _DURATION_UNITS:
        raise argparse.ArgumentTypeError(f"{text!r} is not a duration such as 30s, 10min, 2h")
    value = float(m.group(1)) * _DURATION_UNITS[m.group(2)]
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be longer than zero")
    return value


def _rate(text: str) -> float:
    from motorid.monitor.drift import parse_rate

    try:
        return parse_rate(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``monitor`` and its options."""
    r = sub.add_parser(
        "monitor", help="monitor a working motor against a baseline session; alarm on drift",
        description="Run the motor continuously on an operating profile with a small dither, "
                    "estimate its model over a sliding window (with its covariance; with "
                    "the motor current, also R, L, K, J, b and Coulomb friction), and "
                    "compare it with a baseline session's: a χ² test on the parameters and a "
                    "CUSUM on the baseline model's residuals, with thresholds from the "
                    "false-alarm rate you choose. Runs until Ctrl+C (the session is then "
                    "complete) or --duration; the session grows as it runs.")
    src = r.add_mutually_exclusive_group()
    src.add_argument("--sim", action="store_true",
                     help="simulated motor from the config's [sim] table, [sim.drift] "
                          "included (the default); it runs on virtual time, as fast as it can")
    src.add_argument("--port", metavar="URL", type=nonempty("give a device path such as "
                                                            "/dev/ttyACM0"),
                     help="serial device running motorid's firmware, e.g. /dev/ttyACM0")
    src.add_argument("--can", metavar="SPEC", type=nonempty("give a channel such as can0"),
                     help="CAN node through python-can, e.g. can0 or slcan:/dev/ttyACM0")
    r.add_argument("--baud", type=positive_int, default=None, help="--port: baud rate")
    r.add_argument("--node", type=can_node, default=None, help="--can: node id, 0..63")
    r.add_argument("--bitrate", type=positive_int, default=None, help="--can: bit rate")
    r.add_argument("--baseline", metavar="SESSION", required=True,
                   help="a session of the healthy motor (motorid run) to compare against")
    r.add_argument("--config", metavar="FILE", default=None,
                   help="config (a TOML file or a shipped name such as uno-drift); default: "
                        "the baseline session's own config")
    r.add_argument("--profile", metavar="CSV", default=None,
                   help="operating profile: CSV of time (s) and voltage (V), looped; default "
                        "with --sim: a 30 s duty cycle between 3.5 and 8.5 V")
    r.add_argument("--dither", metavar="V", type=float, default=0.3,
                   help="PRBS dither on top of the profile, ±V (default 0.3); it keeps the "
                        "model identifiable; 0 for none")
    r.add_argument("--window", metavar="DURATION", type=parse_duration, default=30.0,
                   help="samples in each estimate, e.g. 30s (default), 2min")
    r.add_argument("--hop", metavar="DURATION", type=parse_duration, default=5.0,
                   help="time between estimates (default 5s)")
    r.add_argument("--false-alarms", metavar="RATE", type=_rate, default=1 / 86400,
                   help="false-alarm rate the thresholds are set for, e.g. 1/day (default), "
                        "1/week, 1/h")
    r.add_argument("--duration", metavar="DURATION", type=parse_duration, default=None,
                   help="stop after this much device time (default: run until Ctrl+C)")
    r.add_argument("--on-drift", metavar="CMD", default=None,
                   help="run this command at each alarm (through the shell, not waited for); "
                        "MOTORID_DRIFT_TEST, MOTORID_DRIFT_T, MOTORID_DRIFT_STATISTIC, "
                        "MOTORID_DRIFT_THRESHOLD and MOTORID_SESSION are in its environment")
    r.add_argument("--exit-on-drift", action="store_true",
                   help=f"end the run at the first alarm with exit status {EXIT_DRIFT}")
    r.add_argument("--chunk", metavar="DURATION", type=parse_duration, default=600.0,
                   help="device time per sample file in the session (default 10min)")
    r.add_argument("--seed", type=int, default=0, help="seed of the dither (default 0)")
    r.add_argument("--voltage-limit", metavar="V", type=positive_float, default=None,
                   help="clamp every applied voltage (default: the config's voltage_limit)")
    r.add_argument("--realtime", action="store_true",
                   help="simulation: pace samples to the wall clock")
    r.add_argument("--out", default="sessions", metavar="DIR",
                   help="parent folder of session folders (default ./sessions)")
    r.add_argument("--connect", metavar="URL", default=None,
                   help="also stream to a running Rerun viewer at this gRPC URL")
    r.add_argument("--quiet", action="store_true", help="no status line")
    r.set_defaults(func=cmd, experiments=None, excitation=None, samples=None)


def _config(args: argparse.Namespace, baseline_meta: dict[str, Any]) -> Any:
    from motorid.config import config_from_dict, load_config

    if args.config is not None:
        return load_config(args.config)
    snapshot = dict(baseline_meta.get("config") or {})
    snapshot.pop("name", None)
    snapshot.pop("source", None)
    return config_from_dict(snapshot, name="the baseline's config")


def _hms(seconds: float) -> str:
    s = int(seconds)
    return f"{s // 3600:02d}:{s // 60 % 60:02d}:{s % 60:02d}"


def status_line(report: Any, t_rel: float, alarms: int,
                in_drift_for: float | None = None) -> str:
    """The live line: the parameters against the baseline, the two statistics and their
    thresholds, and, while a drift goes on, for how long it has."""
    drift = "" if in_drift_for is None else f"  IN DRIFT for {_hms(in_drift_for)}"
    if not report.excited:
        return f"{_hms(t_rel)}  cannot tell: {report.why_not}{drift}"
    g, tau, fs = report.derived
    g0, tau0, fs0 = report.baseline_derived
    return (f"{_hms(t_rel)}  gain {g:.4g} (baseline {g0:.4g}) rad/s/V  τ {tau * 1e3:.1f} "
            f"({tau0 * 1e3:.1f}) ms  friction {fs:.3g} ({fs0:.3g}) rad/s  "
            f"{_physical_part(report)}d² {report.d2:.1f}/{report.d2_threshold:.1f}  "
            f"CUSUM {report.cusum:.1f}/{report.cusum_threshold:.1f}  alarms {alarms}{drift}")


def _physical_part(report: Any) -> str:
    """``b +29 % (8.1σ)``: the physical parameter that moved most, when there are any."""
    from motorid.monitor.physical import changes

    phys, base = getattr(report, "physical", None), getattr(report, "baseline_physical", None)
    if phys is None or base is None:
        return ""
    found = changes(phys, base)
    return f"most moved {found[0]}  " if found else ""


def physical_line(estimate: Any) -> str:
    """The baseline's physical parameters in one line."""
    from motorid.monitor.physical import PHYSICAL_NAMES, PHYSICAL_UNITS

    return ", ".join(f"{n} {v:.4g} ± {s:.2g} {u}" for n, v, s, u in zip(
        PHYSICAL_NAMES, estimate.values, estimate.std, PHYSICAL_UNITS, strict=True))


def cmd(args: argparse.Namespace) -> int:
    """``motorid monitor``."""
    from motorid.cli.run import make_transport
    from motorid.config import ConfigError
    from motorid.monitor.baseline import BaselineError, fit_baseline
    from motorid.monitor.core import Monitor, MonitorSettings
    from motorid.monitor.profile import SIM_PROFILE, load_profile, streamed_input
    from motorid.session import SessionError, read_meta
    from motorid.transport import TransportError

    try:
        cfg = _config(args, read_meta(args.baseline))
        with quiet_numerics():
            baseline = fit_baseline(args.baseline, cfg.experiment.sample_period,
                                    (cfg.fit.na, cfg.fit.nb, cfg.fit.nk))
        settings = MonitorSettings(window=args.window, hop=args.hop,
                                   false_alarms=args.false_alarms)
        limit = args.voltage_limit or cfg.experiment.voltage_limit
        if args.profile is not None:
            profile = load_profile(args.profile)
        elif args.port is None and args.can is None:
            profile = SIM_PROFILE
        else:
            raise ValueError("--profile is needed with a device: give the operating profile "
                             "as a CSV of time (s) and voltage (V)")
        if profile.peak + abs(args.dither) > limit + 1e-9:
            raise ValueError(f"the profile's peak {profile.peak:g} V plus the dither "
                             f"{abs(args.dither):g} V is above the voltage limit {limit:g} V; "
                             "lower them or raise --voltage-limit")
    except (BaselineError, SessionError, ConfigError, ValueError) as e:
        err(str(e))
        return EXIT_USAGE
    try:
        scheme, transport = make_transport(args, cfg)
    except (ValueError, TypeError, ImportError) as e:
        err(str(e))
        return EXIT_USAGE
    try:
        info = transport.open()
    except TransportError as e:
        transport.close()
        err(f"{e} (nothing was recorded)")
        return EXIT_FAILED
    except (KeyboardInterrupt, Terminated):
        transport.close()
        return EXIT_OK
    with transport:
        calibration = _calibration(info, baseline.sample_period)
        try:
            baseline.check_matches(baseline.sample_period, None, calibration)
        except BaselineError as e:
            err(str(e))
            return EXIT_USAGE
        monitor = Monitor(baseline, settings)
        return _monitor(args, cfg, scheme, transport, info, calibration, baseline, monitor,
                        streamed_input(profile, baseline.sample_period, args.dither, limit,
                                       seed=args.seed), limit)


def _calibration(info: Any, dt: float) -> dict[str, Any]:
    return {"sample_period": dt, "supply_voltage": info.supply_voltage,
            "pwm_max": info.pwm_max, "encoder_cpr": info.encoder_cpr, "u_unit": "V",
            "y_unit": "rad/s", "t_unit": "s"}


def _monitor(args: argparse.Namespace, cfg: Any, scheme: str, transport: Any, info: Any,
             calibration: dict[str, Any], baseline: Any, monitor: Any, source: Any,
             limit: float) -> int:
    from motorid.monitor.record import MonitorSession
    from motorid.monitor.viz import MonitorRecording, ViewerUnreachable
    from motorid.session import SessionError
    from motorid.transport import TransportError
    from motorid.transport.base import ExperimentRequest

    try:
        session = MonitorSession(args.out, scheme, cfg.to_dict(), list(sys.argv),
                                 chunk_seconds=args.chunk)
    except SessionError as e:
        err(str(e))
        return EXIT_USAGE
    try:
        recording = MonitorRecording(session, connect=args.connect,
                                     physical=baseline.physical is not None)
    except ViewerUnreachable as e:
        session.end("aborted", str(e))
        err(str(e))
        return EXIT_USAGE
    settings = monitor.settings
    session.start(info, calibration, baseline.to_dict(),
                  {"window": monitor.window_seconds, "hop": monitor.hop_seconds,
                   "false_alarms_per_day": settings.false_alarms * 86400,
                   "d2_threshold": monitor.d2_threshold, "cusum_threshold": monitor.cusum.h,
                   "cusum_block": monitor.cusum_n * baseline.sample_period,
                   "clear_after": monitor.clear_after,
                   "dither": args.dither, "profile": args.profile, "seed": args.seed},
                  transport.true_model(baseline.sample_period))
    show = not args.quiet
    tty = sys.stderr.isatty()
    if show:
        print(f"session {session.path}", file=sys.stderr)
        print(f"baseline {baseline.session}: thresholds d² {monitor.d2_threshold:.1f} "
              f"(every {monitor.hop_seconds:g} s over {monitor.window_seconds:g} s, "
              f"{monitor.p} directions; each window its own) and CUSUM "
              f"{monitor.cusum.h:.1f}, for {settings.false_alarms * 86400:g} false alarm(s) "
              "a day in all", file=sys.stderr)
        if baseline.physical is not None and baseline.physical.determined:
            print(f"baseline physical parameters: {physical_line(baseline.physical)}",
                  file=sys.stderr)
    request = ExperimentRequest(1, baseline.sample_period, None, None, limit, source=source)
    names = baseline.structure.names
    t_start: float | None = None
    last_print = -math.inf
    status = ""
    code = EXIT_OK
    reason = "complete"
    error: str | None = None
    blocks = None
    try:
        blocks = transport.run(request)
        with quiet_numerics():
            for block in blocks:
                session.block(block)  # on disk before anything else sees it
                recording.block(block, baseline.sample_period)
                if t_start is None:
                    t_start = float(block.t[0])
                reports, events = monitor.update(block)
                for report in reports:
                    session.estimate(report, names)
                    recording.window(report)
                    status = status_line(report, report.t - t_start, monitor.alarms,
                                         None if monitor.drift_since is None
                                         else report.t - monitor.drift_since)
                for event in events:
                    event = {**event, "t_run": event["t"] - t_start}
                    session.event(event)
                    recording.event(event)
                    if show or event["event"] in ("alarm", "drift_attributed", "drift_cleared"):
                        _say(event["message"], tty and show and bool(status))
                    if event["event"] == "alarm":
                        _on_drift(args.on_drift, event, session.path)
                        if args.exit_on_drift:
                            code = EXIT_DRIFT
                if show and status:
                    now = time.monotonic() if tty else float(block.t[-1])
                    every = 0.5 if tty else NON_TTY_STATUS_SECONDS
                    if now - last_print >= every:
                        last_print = now
                        if tty:
                            print(f"\r\x1b[2K{status[:_width()]}", end="", file=sys.stderr,
                                  flush=True)
                        else:
                            print(status, file=sys.stderr, flush=True)
                if code == EXIT_DRIFT:
                    break
                if args.duration is not None and block.t[-1] - t_start >= args.duration:
                    break
    except (KeyboardInterrupt, Terminated) as stop:
        what = "interrupted" if isinstance(stop, KeyboardInterrupt) else str(stop)
        reason = f"stopped ({what})"
    except TransportError as e:
        reason, error = "aborted", str(e)
    except SessionError as e:
        reason, error = "aborted", str(e)
    finally:
        if blocks is not None:
            try:
                blocks.close()  # the device stops; its counts are collected
            except (TransportError, KeyboardInterrupt, Terminated):
                pass
        if transport.last_stats is not None:
            session.count(transport.last_stats)
        recording.close()
        _reap(wait=10.0)
    if show and tty and status:
        print(file=sys.stderr)
    n = session.meta["samples"]["received"]
    summary = {"alarms": monitor.alarms, "samples": n,
               "seconds": n * baseline.sample_period, "gaps": monitor.gaps,
               "baseline": baseline.session, "kind": "monitor",
               "in_drift": monitor.drift_since is not None}
    session.event({"t": None, "event": "end", "status":
                   "aborted" if error else "complete", "samples": n, "alarms": monitor.alarms,
                   "message": error or reason})
    if error is not None:
        session.end("aborted", error, summary)
        err(f"{error} (session {session.path} kept: {n} samples, marked aborted)")
        return EXIT_FAILED
    session.end("complete", summary=summary)
    if show:
        print(f"{reason}: {n} samples ({_hms(n * baseline.sample_period)}), "
              f"{monitor.alarms} alarm(s); session complete: {session.path}", file=sys.stderr)
    return code


def _width() -> int:
    try:
        return max(40, os.get_terminal_size(sys.stderr.fileno()).columns - 1)
    except OSError:
        return 200


def _say(message: str, over_status: bool) -> None:
    if over_status:
        print("\r\x1b[2K", end="", file=sys.stderr)
    print(message, file=sys.stderr, flush=True)


_CHILDREN: list[subprocess.Popen] = []


def _reap(wait: float = 0.0) -> None:
    """Collect the ``--on-drift`` commands that ended (waiting up to ``wait`` s for each)."""
    for child in list(_CHILDREN):
        try:
            child.wait(timeout=wait) if wait else child.poll()
        except subprocess.TimeoutExpired:
            continue
        if child.returncode is not None:
            _CHILDREN.remove(child)
            if child.returncode:
                err(f"--on-drift exited with status {child.returncode}")


def _on_drift(command: str | None, event: dict[str, Any], path: Any) -> None:
    """Start ``--on-drift``'s command (not waited for; its failure is reported)."""
    if not command:
        return
    _reap()
    env = {**os.environ, "MOTORID_DRIFT_TEST": str(event["test"]),
           "MOTORID_DRIFT_T": f"{event['t_run']:.3f}",
           "MOTORID_DRIFT_STATISTIC": f"{event['statistic']:.6g}",
           "MOTORID_DRIFT_THRESHOLD": f"{event['threshold']:.6g}",
           "MOTORID_SESSION": str(path)}
    try:
        _CHILDREN.append(subprocess.Popen(command, shell=True, env=env,
                                          stdin=subprocess.DEVNULL, start_new_session=True))
    except OSError as e:
        err(f"--on-drift {shlex.quote(command)} could not start: {e}")
