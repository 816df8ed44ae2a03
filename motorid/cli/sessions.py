"""``motorid sessions``: a table of the sessions in a folder."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from motorid.argtypes import nonempty
from motorid.cli.common import EXIT_OK

__all__ = ["add_parser", "cmd"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``sessions`` and its options."""
    s = sub.add_parser("sessions", help="list sessions",
                       description="A table of sessions: status (running, complete, aborted; "
                                   "crashed when the process that recorded one is gone, with "
                                   "its counts recounted from samples.csv; bad when its "
                                   "session.json cannot be read, with the reason below), "
                                   "transport, experiments and the fitted gain and time "
                                   "constants.")
    s.add_argument("--out", metavar="DIR", default="sessions",
                   type=nonempty("give a folder, e.g. --out sessions"),
                   help="parent folder of session folders (default ./sessions)")
    s.set_defaults(func=cmd)


def cmd(args: argparse.Namespace) -> int:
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
    bad = []
    for m in rows:
        name = Path(m["path"]).name  # what `motorid fit` takes, even for a renamed copy
        if m.get("status") == "bad":
            bad.append(f"{name}: {m.get('error')}")
            table.add_row(name, "bad", *["?"] * 4, "—", "—", "—")
            continue
        s = m.get("samples") or {}
        summ = m.get("summary") or {}
        gain = summ.get("static_gain")
        tcs = summ.get("time_constants") or []
        table.add_row(
            name, str(m.get("status")),
            str((m.get("transport") or {}).get("name", "?")),
            f"{_count(s.get('experiments_complete'))}/{_count(s.get('experiments_planned'))}",
            _count(s.get("received")), _count((m.get("gaps") or {}).get("total")),
            str(summ.get("method") or "—"), "—" if gain is None else f"{gain:.4g}",
            ", ".join(f"{x:.3g}" for x in tcs if x is not None) or "—")
    Console(width=max(100, shutil.get_terminal_size((120, 20)).columns)).print(table)
    for line in bad:
        print(f"bad session {line}")
    return EXIT_OK


def _count(value: object) -> str:
    return "?" if value is None else str(value)
