"""The ``motorid`` command: run, fit, view, sessions, ports, emulate.

Exit codes: 0 success; 1 a device or link failed (the session is kept, marked aborted);
2 bad input (config, options, files, an unwritable folder); 130 interrupted with Ctrl+C
(output zeroed, session marked aborted, every sample so far on disk).
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import motorid
from motorid.argtypes import count, positive_float, positive_int

__all__ = ["main", "build_parser", "UsageError"]

EXCITATIONS = ("step", "prbs", "multisine", "chirp")
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class UsageError(Exception):
    """Bad input: printed as one line, exit code 2."""


def _err(msg: str) -> None:
    print(f"motorid: error: {msg}", file=sys.stderr)


# -- parser --------------------------------------------------------------------------------

def build_parser(emulator: bool = True) -> argparse.ArgumentParser:
    """The argument parser of every subcommand.

    ``emulator=False`` leaves out the options of ``motorid emulate`` (they need its module,
    imported only when that command is asked for).
    """
    p = argparse.ArgumentParser(
        prog="motorid",
        description="Identify a DC motor's discrete-time model from excitation experiments "
                    "on a simulated motor, an Arduino Uno (serial) or a CAN node.",
    )
    p.add_argument("--version", action="version", version=f"motorid {motorid.__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    r = sub.add_parser(
        "run", help="run a study and keep it as a session",
        description="Run the configured experiments, stream samples to the session folder and "
                    "the Rerun recording, fit as it goes, and print the identified models. "
                    "With no transport option the simulated motor is used (--sim).")
    src = r.add_mutually_exclusive_group()
    src.add_argument("--sim", action="store_true",
                     help="simulated motor from the config's [sim] table (the default)")
    src.add_argument("--port", metavar="URL",
                     help="serial device running motorid's firmware, e.g. /dev/ttyACM0, COM3, "
                          "or a pyserial URL such as socket://host:port")
    src.add_argument("--can", metavar="SPEC",
                     help="CAN node through python-can: a channel such as can0, or "
                          "interface:channel such as virtual:bus0 or slcan:/dev/ttyACM0")
    r.add_argument("--baud", type=positive_int, default=1_000_000,
                   help="serial baud rate (default 1000000; the firmware also speaks 115200)")
    r.add_argument("--node", type=count, default=0, help="CAN node id, 0..63 (default 0)")
    r.add_argument("--bitrate", type=positive_int, default=None,
                   help="CAN bit rate in bit/s (default: the interface's own)")
    r.add_argument("--config", metavar="FILE", default=None,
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
    r.add_argument("--out", metavar="DIR", default="sessions",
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
                   help="also stream to a running Rerun viewer, e.g. "
                        "rerun+http://127.0.0.1:9876/proxy")
    r.add_argument("--no-plots", action="store_true",
                   help="write report.md without its PNG plots (faster)")
    r.add_argument("--quiet", action="store_true", help="no progress bar and no table")
    r.set_defaults(func=cmd_run)

    f = sub.add_parser(
        "fit", help="re-fit a session, or fit a CSV file",
        description="Re-fit a session from its samples.csv (rewrites models.json, models.mat "
                    "and report.md), or fit someone else's data with --csv.")
    f.add_argument("session", nargs="?", help="session folder (sessions/<id>)")
    f.add_argument("--method", nargs="+", metavar="M",
                   help="estimators to run: arx iv sriv oe (default: the config's [fit] methods)")
    f.add_argument("--orders", nargs=3, type=int, metavar=("NA", "NB", "NK"),
                   help="model orders (default: the config's [fit] orders)")
    f.add_argument("--csv", metavar="FILE", help="fit the columns of this CSV file")
    f.add_argument("--u", metavar="COL", help="--csv: input column (name or 0-based index)")
    f.add_argument("--y", metavar="COL", help="--csv: output column (name or 0-based index)")
    f.add_argument("--dt", type=positive_float, metavar="S", help="--csv: sample period, s")
    f.add_argument("--t", metavar="COL", help="--csv: time column (s) instead of --dt")
    f.add_argument("--derivative", action="store_true",
                   help="--csv: fit the time derivative of the --y column (e.g. velocity from a "
                        "position column)")
    f.add_argument("--save", metavar="FILE", help="--csv: write the models as JSON to FILE")
    f.add_argument("--no-plots", action="store_true", help="report.md without PNG plots")
    f.set_defaults(func=cmd_fit)

    v = sub.add_parser("view", help="open a session's recording in the Rerun viewer",
                       description="Open recording.rrd of a session in the Rerun viewer.")
    v.add_argument("session", help="session folder")
    v.add_argument("--web", action="store_true",
                   help="serve the web viewer on 127.0.0.1 instead of opening a window")
    v.add_argument("--port", type=positive_int, default=9090,
                   help="--web: HTTP port of the web viewer (default 9090)")
    v.add_argument("--grpc-port", type=positive_int, default=9876,
                   help="--web: port of the gRPC server the web viewer reads (default 9876)")
    v.set_defaults(func=cmd_view)

    s = sub.add_parser("sessions", help="list sessions",
                       description="A table of sessions: status, transport, experiments and the "
                                   "fitted gain and time constants.")
    s.add_argument("--out", metavar="DIR", default="sessions",
                   help="parent folder of session folders (default ./sessions)")
    s.set_defaults(func=cmd_sessions)

    pt = sub.add_parser("ports", help="list serial ports (and which look like an Arduino)",
                        description="List the serial ports this machine has.")
    pt.set_defaults(func=cmd_ports)

    emulate_help = "run a simulated device on a pty or a CAN bus"
    if not emulator:
        em = sub.add_parser("emulate", help=emulate_help, add_help=False)
        em.set_defaults(func=None)
        return p
    try:
        from motorid.emulator.cli import add_arguments as emulate_arguments
    except ImportError as e:
        em = sub.add_parser("emulate", help="(unavailable) run a simulated device",
                            description=f"unavailable: {e}")
        em.set_defaults(func=_unavailable(f"the device emulator cannot be loaded ({e})"))
    else:
        em = sub.add_parser("emulate", help=emulate_help,
                            description="Run a simulated motorid device that speaks the wire "
                                        "protocol (see docs/protocol.md).")
        emulate_arguments(em)
        em.set_defaults(func=cmd_emulate)
    return p


def _unavailable(msg: str):
    def run(args: argparse.Namespace) -> int:
        _err(msg)
        return EXIT_USAGE
    return run


# -- run -----------------------------------------------------------------------------------

def _load_config(name: str | None, args: argparse.Namespace | None = None) -> Any:
    from motorid.config import load_config

    cfg = load_config(name or "paper")
    if args is not None:
        cfg = cfg.with_overrides(experiments=args.experiments, excitation=args.excitation,
                                 seed=args.seed, samples=args.samples)
    return cfg


class _Progress:
    """Runner sink: a rich progress bar over experiments, on stderr."""

    def __init__(self, total: int, param_names: list[str]) -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        self.names = param_names
        self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                                 MofNCompleteColumn(), TimeRemainingColumn(),
                                 TextColumn("{task.fields[est]}"),
                                 console=Console(stderr=True), transient=False)
        self.task = self.progress.add_task("experiments", total=total, est="")

    def start(self, ctx: Any) -> None:
        self.progress.start()

    def experiment_end(self, record: Any, live: Any) -> None:
        est = ", ".join(f"{v:.3g}" for v in live.mean)
        self.progress.update(self.task, advance=1, est=f"mean θ [{est}]" if live.n else "")

    def finish(self, result: Any) -> None:
        self.progress.stop()

    def abort(self, reason: str, partial: Any = None) -> None:
        self.progress.stop()


def _make_transport(args: argparse.Namespace, cfg: Any) -> tuple[str, Any]:
    from motorid.transport import create_transport

    if args.port:
        return "serial", create_transport("serial", port=args.port, baud=args.baud)
    if args.can:
        return "can", create_transport("can", channel=args.can, node=args.node,
                                       bitrate=args.bitrate)
    return "sim", create_transport("sim", config=cfg, realtime=args.realtime)


def cmd_run(args: argparse.Namespace) -> int:
    """``motorid run``."""
    from motorid.config import ConfigError
    from motorid.experiment import Runner, VoltageLimitExceeded, param_names
    from motorid.session import SessionError, SessionWriter
    from motorid.transport import TransportError
    from motorid.viz import RerunSink, ViewerUnreachable, probe_viewer

    try:
        cfg = _load_config(args.config, args)
    except ConfigError as e:
        _err(str(e))
        return EXIT_USAGE
    if args.realtime and (args.port or args.can):
        _err("--realtime paces the simulation; a device already runs in real time (drop it)")
        return EXIT_USAGE
    try:
        scheme, transport = _make_transport(args, cfg)
    except (ValueError, TypeError) as e:
        _err(str(e))
        return EXIT_USAGE
    except ImportError as e:
        _err(f"the {('serial' if args.port else 'CAN')} transport cannot be loaded ({e})")
        return EXIT_USAGE
    if args.connect:
        try:
            probe_viewer(args.connect)
        except ViewerUnreachable as e:
            _err(str(e))
            return EXIT_USAGE
    # reach the device before a session folder exists: a wrong port or a silent node is one
    # line and no empty session
    try:
        transport.open()
    except TransportError as e:
        transport.close()
        _err(f"{e} (nothing was recorded)")
        return EXIT_FAILED
    except KeyboardInterrupt:
        transport.close()
        return EXIT_INTERRUPTED
    try:
        session = SessionWriter(args.out, scheme, cfg.to_dict(), command=sys.argv)
    except SessionError as e:
        transport.close()
        _err(str(e))
        return EXIT_USAGE
    true_model = None
    if scheme == "sim":
        true_model = transport.true_model(cfg.experiment.sample_period)
    rerun = RerunSink(session.path / "recording.rrd", viewer=args.viewer, connect=args.connect)
    sinks: list[Any] = [rerun]
    show = not args.quiet
    if show:
        sinks.append(_Progress(cfg.experiment.experiments, param_names(cfg.fit.na, cfg.fit.nb)))
    runner = Runner(transport, cfg, session=session, sinks=sinks, true_model=true_model,
                    realtime=args.realtime or scheme != "sim",
                    motor=cfg.sim.motor if scheme == "sim" else None)
    print(f"session {session.path}", file=sys.stderr)
    try:
        with transport:
            result = runner.run()
    except KeyboardInterrupt:
        session.finish("aborted", "interrupted (Ctrl+C)")
        n = session.meta["samples"]["received"]
        print(f"interrupted: output zeroed, {n} samples kept in {session.path}; "
              f"fit them with `motorid fit {session.path}`", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (TransportError, VoltageLimitExceeded, SessionError) as e:
        session.finish("aborted", str(e))
        _err(f"{e} (session {session.path} kept, marked aborted)")
        return EXIT_FAILED
    except ValueError as e:  # a request the config let through but the runner refused
        session.finish("aborted", str(e))
        _err(str(e))
        return EXIT_USAGE
    for note in rerun.notes:
        print(f"note: {note}", file=sys.stderr)
    session.finish("complete", summary=result.summary())
    _write_results(session.path, result, session.meta, first=_first(runner.records),
                   plots=not args.no_plots)
    if show:
        from motorid.report import print_results

        print_results(result)
    print(f"session complete: {session.path}")
    return EXIT_OK


def _first(records: list[Any]) -> tuple | None:
    for r in records:
        if len(r.k) > 1:
            return (r.t, r.u, r.y)
    return None


def _write_results(folder: Path, result: Any, meta: dict[str, Any], first: tuple | None,
                   plots: bool) -> None:
    from motorid.export import export_mat
    from motorid.report import write_report
    from motorid.session import write_models

    write_models(folder, result.to_dict())
    models = dict(result.models)
    if result.true is not None:
        models["true"] = result.true["model"]
    export_mat(models, folder / "models.mat")
    write_report(folder, result, meta, first=first, plots=plots)


# -- fit -----------------------------------------------------------------------------------

def _fit_config(base: Any, args: argparse.Namespace) -> Any:
    import dataclasses

    from motorid.config import ConfigError, FitConfig

    fit = base if base is not None else FitConfig()
    if args.orders:
        na, nb, nk = args.orders
        if na < 0 or nb < 1 or nk < 0:
            raise ConfigError(f"--orders {na} {nb} {nk}: need NA ≥ 0, NB ≥ 1, NK ≥ 0")
        fit = dataclasses.replace(fit, na=na, nb=nb, nk=nk)
    if args.method:
        from motorid.ident import METHODS

        for m in args.method:
            if m not in METHODS:
                raise ConfigError(f"--method {m!r} is not one of {', '.join(METHODS)}")
        fit = dataclasses.replace(fit, methods=tuple(dict.fromkeys(args.method)))
    return fit


def refit_session(folder: str | Path, fit: Any = None, plots: bool = True) -> Any:
    """Re-fit a session from ``samples.csv`` and rewrite its results; return the result."""
    from motorid.config import config_from_dict
    from motorid.experiment import analyse
    from motorid.session import load_session, write_json_atomic
    from motorid.transport.sim import SimTransport

    data = load_session(folder)
    snap = {k: v for k, v in data.meta["config"].items() if k not in ("name", "source")}
    cfg = config_from_dict(snap, name=data.meta["config"].get("name", "session"))
    fit = fit or cfg.fit
    dt = data.sample_period
    true_model = motor = None
    if (data.meta.get("transport") or {}).get("name") == "sim":
        true_model = SimTransport(config=cfg).true_model(dt)
        motor = cfg.sim.motor
    gaps_meta = (data.meta.get("gaps") or {}).get("per_experiment") or []
    exps = []
    first = None
    for i, ex in enumerate(data.experiments()):
        g = gaps_meta[i] if i < len(gaps_meta) else ex.gaps
        exps.append((ex.experiment_id, ex.pieces(), g))
        if first is None and len(ex.k) > 1:
            first = (ex.t, ex.u, ex.y)
    if not exps:
        raise ValueError(f"session {folder} has no samples to fit")
    result = analyse(exps, fit, dt, true_model=true_model, paper=cfg.report.paper, motor=motor)
    result.transport = (data.meta.get("transport") or {}).get("name")
    _write_results(Path(folder), result, data.meta, first=first, plots=plots)
    data.meta["summary"] = result.summary()
    write_json_atomic(Path(folder) / "session.json", data.meta)
    return result


def _column(header: list[str], spec: str, what: str, path: str) -> int:
    if spec in header:
        return header.index(spec)
    try:
        i = int(spec)
    except ValueError:
        raise UsageError(f"{path}: no column {spec!r} for {what}; columns are "
                         f"{', '.join(header)}") from None
    if not 0 <= i < len(header):
        raise UsageError(f"{path}: column index {i} for {what} is out of range 0..{len(header)-1}")
    return i


def read_csv_columns(path: str, cols: list[str]) -> tuple[list[str], Any]:
    """Read a numeric CSV (``#`` comment lines allowed) and return (header, float array)."""
    import numpy as np

    try:
        with open(path, encoding="utf-8", newline="") as fh:
            lines = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    except FileNotFoundError:
        raise UsageError(f"CSV file {path!r} not found") from None
    except OSError as e:
        raise UsageError(f"cannot read {path!r}: {e.strerror or e}") from None
    if len(lines) < 2:
        raise UsageError(f"{path}: needs a header line and data rows")
    header = [h.strip() for h in next(csv.reader([lines[0]]))]
    idx = [_column(header, c, what, path) for c, what in cols]
    try:
        arr = np.loadtxt(lines[1:], delimiter=",", usecols=idx, ndmin=2)
    except ValueError as e:
        raise UsageError(f"{path}: not numeric CSV in the chosen columns ({e})") from None
    return header, arr


def fit_csv(args: argparse.Namespace) -> int:
    """``motorid fit --csv``."""
    import numpy as np

    from motorid.experiment import analyse
    from motorid.report import print_results
    from motorid.session import write_json_atomic

    if not args.u or not args.y:
        raise UsageError("--csv needs --u COL and --y COL (column names or 0-based indices)")
    if (args.dt is None) == (args.t is None):
        raise UsageError("--csv needs exactly one of --dt S (sample period) or --t COL (time)")
    cols = [(args.u, "--u"), (args.y, "--y")] + ([(args.t, "--t")] if args.t else [])
    _, arr = read_csv_columns(args.csv, cols)
    u, y = arr[:, 0], arr[:, 1]
    if args.t:
        t = arr[:, 2]
        steps = np.diff(t)
        if len(steps) == 0 or not np.all(steps > 0):
            raise UsageError(f"{args.csv}: the --t column must increase strictly")
        dt = float(np.median(steps))
    else:
        dt = float(args.dt)
        t = np.arange(len(u)) * dt
    if args.derivative:
        y = np.gradient(y, t)
    fit = _fit_config(None, args)
    # split where the time jumps by more than half a period beyond dt
    k = np.rint((t - t[0]) / dt).astype(np.int64)
    if np.any(np.diff(k) < 1):
        raise UsageError(f"{args.csv}: times are not on a grid of dt = {dt:g} s")
    cuts = np.flatnonzero(np.diff(k) != 1) + 1
    b = [0, *cuts.tolist(), len(k)]
    pieces = [(k[i:j], t[i:j], u[i:j], y[i:j]) for i, j in zip(b[:-1], b[1:], strict=True)]
    result = analyse([(0, pieces, len(cuts))], fit, dt)
    print_results(result, title=f"{Path(args.csv).name}: {len(u)} samples, dt = {dt:g} s")
    if args.save:
        write_json_atomic(Path(args.save), result.to_dict())
        print(f"models written to {args.save}")
    return EXIT_OK


def cmd_fit(args: argparse.Namespace) -> int:
    """``motorid fit``."""
    from motorid.config import ConfigError
    from motorid.session import SessionError

    try:
        if args.csv:
            if args.session:
                raise UsageError("give either a SESSION folder or --csv FILE, not both")
            return fit_csv(args)
        if not args.session:
            raise UsageError("give a SESSION folder to re-fit, or --csv FILE --u COL --y COL")
        for opt in ("u", "y", "t", "dt", "save"):
            if getattr(args, opt):
                raise UsageError(f"--{opt} only applies with --csv")
        from motorid.config import config_from_dict
        from motorid.report import print_results
        from motorid.session import load_session

        meta = load_session(args.session).meta
        snap = {k: v for k, v in meta["config"].items() if k not in ("name", "source")}
        fit = _fit_config(config_from_dict(snap).fit, args)
        result = refit_session(args.session, fit, plots=not args.no_plots)
    except (UsageError, ConfigError, SessionError) as e:
        _err(str(e))
        return EXIT_USAGE
    except ValueError as e:
        _err(str(e))
        return EXIT_USAGE
    print_results(result)
    print(f"re-fitted {args.session}: models.json, models.mat and report.md rewritten")
    return EXIT_OK


# -- view, sessions, ports, emulate --------------------------------------------------------

def cmd_view(args: argparse.Namespace) -> int:
    """``motorid view``."""
    from motorid.viz import has_display, rerun_executable

    rrd = Path(args.session) / "recording.rrd"
    if not rrd.is_file():
        _err(f"{rrd} not found; give a session folder made by `motorid run`")
        return EXIT_USAGE
    cmd = rerun_executable()
    if args.web:
        cmd += ["--serve-web", "--bind", "127.0.0.1", "--port", str(args.grpc_port),
                "--web-viewer-port", str(args.port), str(rrd)]
        print(f"serving the web viewer on http://127.0.0.1:{args.port} (Ctrl+C to stop)")
    else:
        if not has_display():
            _err("no display here to open the viewer; use `motorid view --web SESSION` and "
                 "open the printed address in a browser")
            return EXIT_USAGE
        cmd.append(str(rrd))
    proc = subprocess.Popen(cmd)
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGINT)  # the viewer may not share our terminal
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        return EXIT_INTERRUPTED


def cmd_sessions(args: argparse.Namespace) -> int:
    """``motorid sessions``."""
    from rich.console import Console
    from rich.table import Table

    from motorid.session import list_sessions

    rows = list_sessions(args.out)
    if not rows:
        print(f"no sessions in {args.out}")
        return EXIT_OK
    table = Table(title=f"sessions in {args.out}")
    for col in ("session", "status", "transport", "experiments", "samples", "gaps", "method",
                "gain", "time constants (s)"):
        table.add_column(col, justify="right" if col in ("experiments", "samples", "gaps",
                                                         "gain") else "left")
    for m in rows:
        s = m.get("samples") or {}
        summ = m.get("summary") or {}
        gain = summ.get("static_gain")
        tcs = summ.get("time_constants") or []
        table.add_row(
            m.get("id", Path(m["path"]).name), str(m.get("status")),
            str((m.get("transport") or {}).get("name", "?")),
            f"{s.get('experiments_complete', '?')}/{s.get('experiments_planned', '?')}",
            str(s.get("received", "?")), str((m.get("gaps") or {}).get("total", "?")),
            str(summ.get("method") or "—"), "—" if gain is None else f"{gain:.4g}",
            ", ".join(f"{x:.3g}" for x in tcs if x is not None) or "—")
    Console(width=max(100, shutil.get_terminal_size((120, 20)).columns)).print(table)
    return EXIT_OK


def cmd_ports(args: argparse.Namespace) -> int:
    """``motorid ports``."""
    try:
        from motorid.transport.serial_ports import format_ports_table
    except ImportError as e:
        _err(f"serial port listing is unavailable ({e})")
        return EXIT_USAGE
    print(format_ports_table())
    return EXIT_OK


def cmd_emulate(args: argparse.Namespace) -> int:
    """``motorid emulate``: delegated to :mod:`motorid.emulator.cli`."""
    from motorid.emulator.cli import main as emulate_main

    return int(emulate_main(args) or 0)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``motorid`` command; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(emulator=command == "emulate")
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        os._exit(EXIT_OK)
    except UsageError as e:
        _err(str(e))
        return EXIT_USAGE


def _console_main() -> None:  # pragma: no cover
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
