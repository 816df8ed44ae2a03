"""``motorid fit``: fit a saved session again, or fit someone else's CSV file."""

from __future__ import annotations

import argparse
from pathlib import Path

from motorid.argtypes import positive_float
from motorid.cli.common import EXIT_OK, EXIT_USAGE, UsageError, err

__all__ = ["add_parser", "cmd"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``fit`` and its options."""
    f = sub.add_parser(
        "fit", help="re-fit a session, or fit a CSV file",
        description="Re-fit a session from its samples.csv (rewrites models.json, models.mat, "
                    "report.md and the recording's model views; estimates of the same orders "
                    "that this fit does not compute are kept, a models.json of other orders "
                    "is kept as models-<time>.json), or fit someone else's data with --csv.")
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
    f.set_defaults(func=cmd)


def _fit_csv(args: argparse.Namespace) -> int:
    from motorid.analysis import fit_csv, with_orders
    from motorid.config import FitConfig
    from motorid.report import print_results
    from motorid.session import write_json_atomic

    if not args.u or not args.y:
        raise UsageError("--csv needs --u COL and --y COL (column names or 0-based indices)")
    if (args.dt is None) == (args.t is None):
        raise UsageError("--csv needs exactly one of --dt S (sample period) or --t COL (time)")
    fit = with_orders(FitConfig(), args.orders, args.method)
    result = fit_csv(args.csv, args.u, args.y, fit, dt=args.dt, t=args.t,
                     derivative=args.derivative)
    n = int(sum(result.n_samples))
    print_results(result, title=f"{Path(args.csv).name}: {n} samples, dt = {result.dt:g} s")
    if args.save:
        write_json_atomic(Path(args.save), result.to_dict())
        print(f"models written to {args.save}")
    return EXIT_OK


def _refit(args: argparse.Namespace) -> int:
    from motorid.analysis import (
        fit_records,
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
    fit = with_orders(cfg.fit, args.orders, args.method)
    result = refit_session(data, fit, config=cfg)
    kept = keep_earlier_estimates(data.path, result)
    records = session_records(data)
    fit_records(records, fit, data.sample_period)
    views = study_views(records, result)
    write_results(data.path, result, data.meta, plots=not args.no_plots, records=records,
                  views=views)
    update_summary(data.path, data.meta, result.summary())
    rrd = data.path / "recording.rrd"
    if rrd.is_file():
        update_model_views(rrd, result, records, views)
    print_results(result)
    if kept:
        print(kept)
    print(f"re-fitted {args.session}: models.json, models.mat, report.md"
          f"{' and the recording' if rrd.is_file() else ''} rewritten")
    return EXIT_OK


def cmd(args: argparse.Namespace) -> int:
    """``motorid fit``."""
    from motorid.analysis import DataError
    from motorid.config import ConfigError
    from motorid.session import SessionError

    try:
        if args.csv:
            if args.session:
                raise UsageError("give either a SESSION folder or --csv FILE, not both")
            return _fit_csv(args)
        if not args.session:
            raise UsageError("give a SESSION folder to re-fit, or --csv FILE --u COL --y COL")
        for opt in ("u", "y", "t", "dt", "save"):
            if getattr(args, opt):
                raise UsageError(f"--{opt} only applies with --csv")
        return _refit(args)
    except (UsageError, ConfigError, SessionError, DataError, ValueError) as e:
        err(str(e))
        return EXIT_USAGE
