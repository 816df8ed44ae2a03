"""``motorid fit``: fit a saved session again, or fit someone else's CSV file."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from motorid.argtypes import nonempty, positive_float
from motorid.cli import physical
from motorid.cli.common import EXIT_OK, EXIT_USAGE, UsageError, err, nothing_fitted, quiet_numerics

__all__ = ["add_parser", "cmd", "JSON_FORMAT", "dump_json", "strict", "ExamplesFormatter"]

JSON_FORMAT = 1
"""Version of the ``--json`` output (the keys are documented in docs/identification.md)."""

CSV_ONLY = ("u", "y", "t", "dt", "save", "experiment_column")


class ExamplesFormatter(argparse.HelpFormatter):
    """Wraps the description like argparse does, keeps the examples' lines as written."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if text.startswith("examples:"):
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``fit`` and its options."""
    f = sub.add_parser(
        "fit", help="re-fit a session, or fit a CSV file",
        description="Re-fit a session from its samples.csv (rewrites models.json, models.mat, "
                    "report.md and the recording's model views; estimates of the same orders "
                    "that this fit does not compute are kept, a models.json of other orders "
                    "is kept as models-<time>.json), or fit someone else's data with --csv. "
                    "With --validate, every model is also scored on data it was not fitted to.",
        epilog="examples:\n"
               "  motorid fit sessions/20240101-120000\n"
               "  motorid fit --csv run.csv --u volts --y speed --t time --method oe\n"
               "  motorid fit --csv train.csv --u 1 --y 2 --dt 0.01 --validate test.csv\n"
               "  motorid fit --csv runs.csv --u u --y y --dt 0.001 --experiment-column run "
               "--json",
        formatter_class=ExamplesFormatter)
    f.add_argument("session", nargs="?", help="session folder (sessions/<id>)")
    f.add_argument("--from", dest="t_from", metavar="DURATION", type=_duration, default=None,
                   help="a monitoring session (motorid monitor): fit from this far into it, "
                        "e.g. 1h (default: its start)")
    f.add_argument("--to", dest="t_to", metavar="DURATION", type=_duration, default=None,
                   help="a monitoring session: fit up to this far into it, e.g. 90min")
    f.add_argument("--method", nargs="+", metavar="M",
                   help="estimators to run: arx iv sriv oe (default: the config's [fit] methods)")
    f.add_argument("--orders", nargs=3, type=int, metavar=("NA", "NB", "NK"),
                   help="model orders (default: the config's [fit] orders)")
    f.add_argument("--csv", metavar="FILE", help="fit the columns of this CSV file")
    f.add_argument("--u", metavar="COL", help="--csv: input column (name or 0-based index)")
    f.add_argument("--y", metavar="COL", help="--csv: output column (name or 0-based index)")
    f.add_argument("--dt", type=positive_float, metavar="S", help="--csv: sample period, s")
    f.add_argument("--t", metavar="COL", help="--csv: time column (s) instead of --dt; where the "
                                              "time jumps, samples are missing and the fits "
                                              "estimate the state the motor had after the gap")
    f.add_argument("--experiment-column", metavar="COL",
                   help="--csv: column whose value names each row's experiment, for a file "
                        "that holds several experiments (each one a record: pooled by the "
                        "estimators, never spliced to the next)")
    f.add_argument("--derivative", action="store_true",
                   help="--csv: fit the time derivative of the --y column (e.g. velocity from a "
                        "position column)")
    f.add_argument("--detrend", action="store_true",
                   help="remove each experiment's mean of u and y before fitting, for data "
                        "recorded around an operating point (an offset on the output); the "
                        "fits then estimate each record's initial state")
    f.add_argument("--validate", metavar="FILE_OR_SESSION",
                   help="also score every model on other data: a session folder, or a CSV "
                        "file with the same columns (--u, --y, --t or --dt, "
                        "--experiment-column): simulation fit %%, RMSE and the residual "
                        "whiteness and independence tests, in the table, report.md and "
                        "models.json")
    f.add_argument("--save", metavar="FILE", type=nonempty("give a file name such as "
                                                           "models.json"),
                   help="--csv: write the models as JSON to FILE")
    f.add_argument("--json", action="store_true",
                   help="print the results as one JSON document on stdout instead of the "
                        "table (the keys of models.json plus 'source'; see "
                        "docs/identification.md)")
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


def _csv_records(args: argparse.Namespace, path: str) -> tuple[list, float]:
    from motorid.analysis import read_csv_records

    if not args.u or not args.y:
        raise UsageError(f"{path}: a CSV file needs --u COL and --y COL (column names or "
                         "0-based indices)")
    if (args.dt is None) == (args.t is None):
        raise UsageError(f"{path}: a CSV file needs exactly one of --dt S (sample period) or "
                         "--t COL (time)")
    return read_csv_records(path, args.u, args.y, dt=args.dt, t=args.t,
                            derivative=args.derivative, experiment=args.experiment_column)


def _validate(args: argparse.Namespace, result: Any) -> None:
    """Score ``result``'s models on ``--validate`` (a session folder or a CSV file)."""
    from motorid.analysis import (
        DataError,
        detrend_records,
        session_records,
        validate_result,
    )
    from motorid.session import load_session

    spec = args.validate
    path = Path(spec)
    if path.is_dir():
        data = load_session(path)
        records, dt = session_records(data), data.sample_period
    elif path.is_file():
        records, dt = _csv_records(args, spec)
    else:
        raise DataError(f"--validate {spec}: no such session folder or CSV file")
    moving = None
    if args.detrend:
        records, _ = detrend_records(records)
        moving = [int(r.experiment_id) for r in records]
    validate_result(result, records, dt, str(spec), moving=moving)


def strict(obj: Any) -> Any:
    """``obj`` as strict JSON data: numpy values as Python ones, NaN and ±inf as null."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): strict(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [strict(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict(obj.tolist())
    if isinstance(obj, np.bool_ | bool):
        return bool(obj)
    if isinstance(obj, np.integer | int):
        return int(obj)
    if isinstance(obj, np.floating | float):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dump_json(doc: dict[str, Any]) -> None:
    """Print ``doc`` on stdout as one strict JSON document (the ``--json`` outputs)."""
    json.dump(strict(doc), sys.stdout, allow_nan=False, indent=1)
    sys.stdout.write("\n")


def _emit_json(result: Any, source: dict[str, Any], written: list[str]) -> None:
    dump_json({**result.to_dict(), "format": JSON_FORMAT, "command": "fit", "source": source,
               "written": written})


def _fit_csv(args: argparse.Namespace) -> int:
    from motorid.analysis import fit_records_of, with_orders
    from motorid.config import FitConfig
    from motorid.report import format_period, print_results
    from motorid.session import write_json_atomic

    fit = with_orders(FitConfig(), args.orders, args.method)
    save = _check_save(args.save) if args.save else None
    records, dt = _csv_records(args, args.csv)
    with quiet_numerics():
        result = fit_records_of(records, fit, dt, detrend=args.detrend)
        result.speed_unit = None       # a CSV file does not declare the unit of y
        why = nothing_fitted(result)
        if why is not None:
            raise UsageError(f"{args.csv}: {why}")
        if args.validate:
            _validate(args, result)
    written = []
    if save is not None:
        try:
            write_json_atomic(save, result.to_dict())
        except OSError as e:
            raise UsageError(f"--save {args.save}: {e}") from None
        written.append(str(args.save))
    if args.json:
        _emit_json(result, {"kind": "csv", "path": str(args.csv)}, written)
        return EXIT_OK
    n = int(sum(result.n_samples))
    experiments = f", {len(records)} experiments" if len(records) > 1 else ""
    print_results(result, title=f"{Path(args.csv).name}: {n} samples{experiments}, "
                                f"{format_period(result.dt)}")
    if save is not None:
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
        detrend_records,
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

    span = getattr(args, "t_from", None), getattr(args, "t_to", None)
    data = load_session(args.session, time_range=span if span != (None, None) else None)
    refuse_links(data.path)
    if span != (None, None) and data.meta.get("kind") != "monitor":
        raise UsageError(f"{data.path}: --from/--to select a time range of a monitoring "
                         "session (motorid monitor); this one holds "
                         f"{(data.meta.get('samples') or {}).get('experiments_complete', '')} "
                         "experiment(s), fitted whole: leave out --from/--to")
    cfg = session_config(data.meta)
    fit = with_orders(cfg.fit, args.orders, args.method)
    notes = [repair_session(data)]
    live = data.status == "running"  # its writer still records: its recording is not ours
    rrd = data.path / "recording.rrd"
    with_rrd = rrd.is_file() and not live
    if with_rrd and not data.crashed and not has_footer(rrd):
        notes.append(repair_recording_of(data.path))
    with quiet_numerics():
        result = refit_session(data, fit, config=cfg, detrend=args.detrend)
        why = nothing_fitted(result)
        if why is not None:
            raise UsageError(f"{data.path}: {why}; nothing was rewritten")
        if args.validate:
            _validate(args, result)
        notes.append(_set_aside_broken_models(data))
        kept = keep_earlier_estimates(data.path, result)
        records = session_records(data)
        if args.detrend:
            records, _ = detrend_records(records)
        fit_records(records, fit, data.sample_period)
        views = study_views(records, result)
        write_results(data.path, result, data.meta, plots=not args.no_plots, records=records,
                      views=views)
        update_summary(data.path, data.meta, result.summary())
        if with_rrd:
            update_model_views(rrd, result, records, views)
    if args.json:
        written = [str(data.path / name) for name in ("models.json", "models.mat", "report.md")]
        _emit_json(result, {"kind": "session", "path": str(data.path)},
                   written + ([str(rrd)] if with_rrd else []))
        return EXIT_OK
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


def _duration(text: str) -> float:
    from motorid.cli.monitor import parse_duration

    return parse_duration(text)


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
        validating_csv = bool(args.validate) and Path(args.validate).is_file()
        for opt in CSV_ONLY:
            allowed = validating_csv and opt in ("u", "y", "t", "dt", "experiment_column")
            if getattr(args, opt) and not allowed:
                raise UsageError(f"--{opt.replace('_', '-')} only applies with --csv (or "
                                 "to describe a CSV file given to --validate)")
        return _refit(args)
    except (UsageError, ConfigError, SessionError, DataError, ValueError, OSError) as e:
        err(str(e))
        return EXIT_USAGE
