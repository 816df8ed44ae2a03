"""``--model physical`` of ``motorid fit`` and ``motorid run``: the motor's R, L, K, J, b,
friction and dead zone, with their uncertainty, as a datasheet card.

``fit`` and ``run`` call :func:`add_fit_arguments` / :func:`add_run_arguments` from their
``add_parser``; ``fit`` hands the command to :func:`fit_command` when :func:`handles` says so,
and ``run`` adds :func:`run_sinks` to its sinks (before the Rerun sink, which then logs the
model) and prints with :func:`print_run`. The fitting is :func:`motorid.analysis.physical_fit`
and :func:`motorid.ident.physical.fit_physical`; the card is :mod:`motorid.datasheet`.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from motorid.cli.common import EXIT_OK, EXIT_USAGE, UsageError, err
from motorid.sink import SinkBase

__all__ = ["add_fit_arguments", "add_run_arguments", "handles", "fit_command", "run_sinks",
           "print_run", "PhysicalSink", "known_item", "structure_from_args"]

_PHYSICAL_ONLY = ("friction", "deadzone", "offset", "known", "i", "input_gain", "measurement",
                  "motion")

KNOWN_HELP = ("hold a parameter at a value you know, e.g. R=2.1 (an ohmmeter reading), "
              "L=1.5e-3, Kv=950 (rpm/V, from a datasheet; or Kt=0.01), b=0 (no viscous "
              "friction); SI units, repeatable")


def known_item(text: str) -> tuple[str, float]:
    """``NAME=VALUE`` of ``--known``."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=VALUE (e.g. R=2.1)")
    try:
        number = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: {value!r} is not a number") from None
    if not math.isfinite(number):
        raise argparse.ArgumentTypeError(f"{text!r}: the value must be finite")
    return name.strip(), number


def _model_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", choices=("linear", "physical"), default="linear",
                        help="linear: the discrete transfer functions (ARX, IV, SRIV, OE; the "
                             "default); physical: also the motor's R, L, K, J, b, friction and "
                             "dead zone with their ±, as a datasheet card")


def _structure_options(group: argparse._ArgumentGroup) -> None:
    group.add_argument("--friction", nargs="?", const="coulomb", choices=("coulomb",
                                                                           "asymmetric"),
                       default=None,
                       help="Coulomb friction with stiction (coulomb: one level for both "
                            "directions; asymmetric: each direction its own Coulomb and "
                            "viscous terms); default none")
    group.add_argument("--deadzone", action="store_true",
                       help="an input dead zone u_dz: the motor sees sgn(u)·max(|u| − u_dz, 0)")
    group.add_argument("--offset", action="store_true",
                       help="a constant torque (force) offset, e.g. gravity (not with "
                            "--friction asymmetric, which holds it)")
    group.add_argument("--known", nargs="+", type=known_item, metavar="NAME=VALUE",
                       help=KNOWN_HELP)


def add_fit_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--model physical`` options of ``motorid fit`` (and shipped names for ``--csv``)."""
    from motorid.datasets import resolve_csv

    _model_option(parser)
    for action in parser._actions:   # --csv also takes the data shipped with motorid
        if "--csv" in action.option_strings:
            check = action.type

            def csv_path(value: str, check=check) -> str:
                return resolve_csv(check(value) if check else value)

            action.type = csv_path
            action.help = (f"{action.help} (.csv or .csv.gz), or a dataset shipped with motorid: "
                           "emps, emps-pulses (the EMPS benchmark; DATA_EMPS.csv and "
                           "DATA_EMPS_PULSES.csv name them too)")
    g = parser.add_argument_group("physical model (--model physical)")
    _structure_options(g)
    g.add_argument("--i", metavar="COL",
                   help="--csv: the measured current (A), a column name or index: then R, L, K, "
                        "J and b are all determined")
    g.add_argument("--input-gain", type=float, metavar="G",
                   help="--csv: fit the mechanical structure M dv/dt = G·u − Fv v − Fc sgn(v) "
                        "− offset instead of the motor; G is the force (N) or torque (N·m) per "
                        "unit of --u, e.g. 35.15 for the EMPS")
    g.add_argument("--measurement", choices=("speed", "mean_speed"), default=None,
                   help="--csv: the --y samples are the speed at the instant (default; also a "
                        "--derivative of position) or an encoder's mean speed over the period "
                        "ending there")
    g.add_argument("--motion", choices=("rotary", "linear"), default=None,
                   help="--input-gain: units of the parameters (linear: kg, N, m/s); default "
                        "rotary")


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--model physical`` options of ``motorid run``."""
    _model_option(parser)
    _structure_options(parser.add_argument_group("physical model (--model physical)"))


def handles(args: argparse.Namespace) -> bool:
    """True when ``motorid fit`` is to fit the physical model (or got one of its options)."""
    return getattr(args, "model", "linear") == "physical" or any(
        getattr(args, name, None) not in (None, False) for name in _PHYSICAL_ONLY)


def _check_physical_options(args: argparse.Namespace) -> None:
    if getattr(args, "model", "linear") != "physical":
        given = [f"--{name.replace('_', '-')}" for name in _PHYSICAL_ONLY
                 if getattr(args, name, None) not in (None, False)]
        raise UsageError(f"{', '.join(given)} appl{'ies' if len(given) == 1 else 'y'} with "
                         "--model physical")


def structure_from_args(args: argparse.Namespace, measurement: str, substeps: int = 20):
    """The :class:`~motorid.ident.physical.Structure` the options ask for."""
    from motorid.ident.physical import Structure

    gain = getattr(args, "input_gain", None)
    kind = "mechanical" if gain is not None else "motor"
    if kind == "motor" and getattr(args, "motion", None):
        raise UsageError("--motion applies with --input-gain (the mechanical structure)")
    try:
        return Structure(kind=kind, friction=args.friction or "none", deadzone=args.deadzone,
                         offset=args.offset, measurement=measurement, input_gain=gain,
                         motion=getattr(args, "motion", None) or "rotary", substeps=substeps)
    except ValueError as e:
        raise UsageError(str(e)) from None


def known_parameters(args: argparse.Namespace, structure: Any) -> dict[str, float]:
    """``--known NAME=VALUE …`` as the fit's known values for ``structure`` (a
    :class:`UsageError` names a parameter given twice or one the structure lacks)."""
    from motorid.ident.physical import normalise_known

    known = dict(args.known or [])
    if len(known) != len(args.known or []):
        raise UsageError("--known gives a parameter twice")
    try:
        return normalise_known(structure, known)
    except ValueError as e:
        raise UsageError(f"--known: {e}") from None


# -- motorid fit ------------------------------------------------------------------------------

def fit_command(args: argparse.Namespace) -> int:
    """``motorid fit SESSION|--csv FILE --model physical …``."""
    from motorid.analysis import DataError
    from motorid.config import ConfigError
    from motorid.session import SessionError

    try:
        _check_physical_options(args)
        if args.csv:
            if args.session:
                raise UsageError("give either a SESSION folder or --csv FILE, not both")
            return _fit_csv(args)
        if not args.session:
            raise UsageError("give a SESSION folder to fit, or --csv FILE --u COL --y COL")
        for opt in ("u", "y", "t", "dt", "save", "i", "input_gain", "measurement"):
            if getattr(args, opt, None) not in (None, False):
                raise UsageError(f"--{opt.replace('_', '-')} only applies with --csv")
        return _fit_session(args)
    except (UsageError, ConfigError, SessionError, DataError, ValueError) as e:
        err(str(e))
        return EXIT_USAGE


def _fit_session(args: argparse.Namespace) -> int:
    """As ``motorid fit SESSION`` (the linear re-fit, keeping earlier estimates, the views and
    the recording), with the physical model fitted and written with it."""
    from motorid.analysis import (
        fit_records,
        physical_fit,
        physical_measurement,
        physical_truth,
        refit_session,
        session_config,
        session_records,
        study_views,
        with_orders,
    )
    from motorid.report import keep_earlier_estimates, print_results, write_results
    from motorid.session import load_session, update_summary
    from motorid.viz import update_model_views

    data = load_session(args.session)
    cfg = session_config(data.meta)
    transport = data.meta.get("transport") or {}
    simulated = transport.get("name") == "sim"
    device = transport.get("device") or {}
    structure = structure_from_args(args, physical_measurement(device.get("encoder_cpr")),
                                    cfg.sim.rig.substeps if simulated else 20)
    known = known_parameters(args, structure)
    fit = with_orders(cfg.fit, args.orders, args.method)
    result = refit_session(data, fit, config=cfg)
    records = session_records(data)
    truth = physical_truth(cfg, structure) if simulated else None
    print(f"fitting the physical model to {len(result.experiment_ids)} experiment(s) …",
          file=sys.stderr)
    result.physical, notes = physical_fit(records, data.sample_period, structure, known,
                                          truth)
    kept = keep_earlier_estimates(data.path, result)
    fit_records(records, fit, data.sample_period)
    views = study_views(records, result)
    write_results(data.path, result, data.meta, plots=not args.no_plots, records=records,
                  views=views)
    update_summary(data.path, data.meta, result.summary())
    rrd = data.path / "recording.rrd"
    if rrd.is_file():
        update_model_views(rrd, result, records, views)
    print_results(result)
    _print_card(result.physical, notes)
    if kept:
        print(kept)
    print(f"re-fitted {args.session}: models.json, models.mat, report.md"
          f"{' and the recording' if rrd.is_file() else ''} rewritten (with the physical "
          "model)")
    return EXIT_OK


def _fit_csv(args: argparse.Namespace) -> int:
    import numpy as np

    from motorid.analysis import DataError, read_csv_columns
    from motorid.datasheet import card_json
    from motorid.ident import Experiment
    from motorid.ident.physical import fit_physical
    from motorid.report import format_period
    from motorid.session import write_json_atomic

    if not args.u or not args.y:
        raise UsageError("--csv needs --u COL and --y COL (column names or 0-based indices)")
    if (args.dt is None) == (args.t is None):
        raise UsageError("--csv needs exactly one of --dt S (sample period) or --t COL (time)")
    if args.orders or args.method:
        raise UsageError("--orders and --method choose linear models; the physical model has "
                         "its structure (--friction, --deadzone, --offset, --input-gain)")
    cols = [(args.u, "--u"), (args.y, "--y")]
    if args.t:
        cols.append((args.t, "--t"))
    if args.i:
        cols.append((args.i, "--i"))
    _, arr = read_csv_columns(args.csv, cols)
    u, y = arr[:, 0], arr[:, 1]
    if args.t:
        t = arr[:, 2]
        steps = np.diff(t)
        if len(steps) == 0 or not np.all(steps > 0):
            raise DataError(f"{args.csv}: the --t column must increase strictly")
        dt = float(np.median(steps))
    else:
        dt = float(args.dt)
        t = np.arange(len(u)) * dt
    i = arr[:, -1] if args.i else None
    if args.derivative:
        y = np.gradient(y, t)
    k = np.rint((t - t[0]) / dt).astype(np.int64)
    if np.any(np.diff(k) < 1):
        raise DataError(f"{args.csv}: times are not on a grid of dt = {dt:g} s")
    cuts = [0, *(np.flatnonzero(np.diff(k) != 1) + 1).tolist(), len(k)]
    pieces = [Experiment(u[a:b], y[a:b], dt, t=t[a:b], i=None if i is None else i[a:b])
              for a, b in zip(cuts[:-1], cuts[1:], strict=True) if b - a >= 3]
    structure = structure_from_args(args, args.measurement or "speed")
    known = known_parameters(args, structure)
    print(f"fitting the physical model to {Path(args.csv).name}: {len(u)} samples, "
          f"{format_period(dt)} …", file=sys.stderr)
    model = fit_physical(pieces, structure, known)
    notes = [] if len(pieces) == 1 else [f"the time column has {len(pieces) - 1} gap(s): "
                                         f"{len(pieces)} pieces, each simulated from rest"]
    _print_card(model, notes)
    if args.save:
        write_json_atomic(Path(args.save), {"physical": model.to_dict(),
                                            "card": card_json(model)})
        print(f"physical model written to {args.save}")
    return EXIT_OK


def _print_card(model: Any, notes: list[str]) -> None:
    from motorid.datasheet import card_text

    print()
    print(card_text(model))
    for note in notes:
        print(f"note: {note}")


# -- motorid run ------------------------------------------------------------------------------

class PhysicalSink(SinkBase):
    """Keeps a run's records and, at its end, fits the physical model to them.

    Placed before the Rerun sink, it adds the model to the result (``result.physical``), so
    that the recording, ``models.json``, ``models.mat`` and ``report.md`` carry it; it feeds
    nothing back into the runner. A fit that fails is reported, and the run's other results
    are kept.
    """

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.records: list[Any] = []
        self.notes: list[str] = []
        self.error: str | None = None
        self.ctx: Any = None
        # the structure's parameter names do not depend on the measurement: check --known now
        known_parameters(args, structure_from_args(args, "speed"))

    def start(self, ctx: Any) -> None:
        self.ctx = ctx
        self.records = []

    def experiment_end(self, record: Any, live: Any) -> None:
        self.records.append(record)

    def finish(self, result: Any) -> None:
        from motorid.analysis import DataError, physical_fit, physical_measurement, physical_truth

        ctx = self.ctx
        simulated = ctx.info.transport == "sim" and ctx.true_model is not None
        try:
            structure = structure_from_args(
                self.args, physical_measurement(ctx.info.encoder_cpr),
                ctx.config.sim.rig.substeps if simulated else 20)
            known = known_parameters(self.args, structure)
            truth = physical_truth(ctx.config, structure) if simulated else None
            print(f"fitting the physical model to {len(self.records)} experiment(s) …",
                  file=sys.stderr)
            result.physical, self.notes = physical_fit(self.records, ctx.sample_period,
                                                       structure, known, truth)
        except (UsageError, DataError, ValueError, RuntimeError) as e:
            self.error = str(e)


def run_sinks(args: argparse.Namespace, cfg: Any) -> list[PhysicalSink]:
    """``[PhysicalSink]`` for ``motorid run --model physical``, else ``[]``.

    Raises
    ------
    UsageError
        A physical option without ``--model physical``, or a bad ``--known``.
    """
    if getattr(args, "model", "linear") != "physical":
        _check_physical_options_run(args)
        return []
    return [PhysicalSink(args)]


def _check_physical_options_run(args: argparse.Namespace) -> None:
    given = [f"--{n}" for n in ("friction", "deadzone", "offset", "known")
             if getattr(args, n, None) not in (None, False)]
    if given:
        raise UsageError(f"{', '.join(given)} appl{'ies' if len(given) == 1 else 'y'} with "
                         "--model physical")


def print_run(result: Any, sinks: list[Any], show: bool = True) -> None:
    """The card after ``motorid run`` prints its table (or why there is none); ``sinks`` are
    the run's sinks (the physical ones among them are used)."""
    for sink in sinks:
        if not isinstance(sink, PhysicalSink):
            continue
        if sink.error:
            err(f"physical model: {sink.error}")
        elif show and result.physical is not None:
            _print_card(result.physical, sink.notes)
