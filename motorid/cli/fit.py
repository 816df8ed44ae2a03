"""``motorid fit``: fit a saved session again, or fit someone else's CSV file."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from motorid.argtypes import nonempty, positive_float
from motorid.cli import physical
from motorid.cli.common import EXIT_OK, EXIT_USAGE, UsageError, err, nothing_fitted, quiet_numerics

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
    f.add_argument("--save", metavar="FILE", type=nonempty("give a file name such as "
                                                           "models.json"),
                   help="--csv: write the models as JSON to FILE")
    f.add_argument("--no-plots", action="store_true", help="report.md without PNG plots")
    physical.add_fit_arguments(f)
    f.set_defaults(func=cmd)


def _check_save(target: str) -> Path:
    """The ``--save`` file, checked before anything is fitted."""
    from motorid.safefile import check_writable

    path = Path(target)
    if target.endswith(("/", "\\")) or path.is_dir():
        raise UsageError(f"--save {target}: {str(path)!r} is a folder; give a file name such "
                         f"as {(path / 'models.json').as_posix()}")
    try:
        return check_writable(path)
    except OSError as e:
        raise UsageError(f"--save {target}: {e}") from None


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
    save = _check_save(args.save) if args.save else None
    with quiet_numerics():
        result = fit_csv(args.csv, args.u, args.y, fit, dt=args.dt, t=args.t,
                         derivative=args.derivative)
    why = nothing_fitted(result)
    if why is not None:
        raise UsageError(f"{args.csv}: {why}")
    n = int(sum(result.n_samples))
    print_results(result, title=f"{Path(args.csv).name}: {n} samples, dt = {result.dt:g} s")
    if save is not None:
        try:
            write_json_atomic(save, result.to_dict())
        except OSError as e:
            raise UsageError(f"--save {args.save}: {e}") from None
        print(f"models written to {args.save}")
    return EXIT_OK


def _set_aside_broken_models(data: Any) -> str | None:
    """A ``models.json`` that cannot be read is renamed ``models.json.bad`` (the re-fit
    writes a new one); one that is not a regular file is refused."""
    import os
    import stat

    if data.models_error is None:
        return None
    path = data.path / "models.json"
    if not stat.S_ISREG(os.lstat(path).st_mode):
        raise UsageError(data.models_error)
    bad = path.with_name("models.json.bad")
    os.replace(path, bad)
    return f"models.json could not be read ({data.models_error}); kept as {bad.name}"


def _refit(args: argparse.Namespace) -> int:
    from motorid.analysis import (
        fit_records,
        refit_session,
        session_config,
        session_records,
        study_views,
        with_orders,
    )
    from motorid.recording import has_footer
    from motorid.report import keep_earlier_estimates, print_results, write_results
    from motorid.session import (
        load_session,
        refuse_links,
        repair_recording_of,
        repair_session,
        update_summary,
    )
    from motorid.viz import update_model_views

    data = load_session(args.session)
    refuse_links(data.path)
    cfg = session_config(data.meta)
    fit = with_orders(cfg.fit, args.orders, args.method)
    notes = [repair_session(data)]
    live = data.status == "running"  # its writer still records: its recording is not ours
    rrd = data.path / "recording.rrd"
    with_rrd = rrd.is_file() and not live
    if with_rrd and not data.crashed and not has_footer(rrd):
        notes.append(repair_recording_of(data.path))
    with quiet_numerics():
        result = refit_session(data, fit, config=cfg)
        why = nothing_fitted(result)
        if why is not None:
            raise UsageError(f"{data.path}: {why}; nothing was rewritten")
        notes.append(_set_aside_broken_models(data))
        kept = keep_earlier_estimates(data.path, result)
        records = session_records(data)
        fit_records(records, fit, data.sample_period)
        views = study_views(records, result)
        write_results(data.path, result, data.meta, plots=not args.no_plots, records=records,
                      views=views)
        update_summary(data.path, data.meta, result.summary())
        if with_rrd:
            update_model_views(rrd, result, records, views)
    for note in notes:
        if note:
            print(note)
    print_results(result)
    if kept:
        print(kept)
    if live:
        print(f"note: {data.path} is still being recorded; its recording was not rewritten")
    print(f"re-fitted {args.session}: models.json, models.mat, report.md"
          f"{' and the recording' if with_rrd else ''} rewritten")
    return EXIT_OK


def cmd(args: argparse.Namespace) -> int:
    """``motorid fit``."""
    from motorid.analysis import DataError
    from motorid.config import ConfigError
    from motorid.session import SessionError

    if physical.handles(args):
        return physical.fit_command(args)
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
    except (UsageError, ConfigError, SessionError, DataError, ValueError, OSError) as e:
        err(str(e))
        return EXIT_USAGE
