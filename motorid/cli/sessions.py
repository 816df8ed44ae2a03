"""``motorid sessions``: a table of the sessions in a folder."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path
from typing import Any

from motorid.argtypes import nonempty
from motorid.cli.common import EXIT_OK

__all__ = ["add_parser", "cmd", "session_row", "JSON_FORMAT"]

JSON_FORMAT = 1
"""Version of the ``--json`` output (keys documented in docs/identification.md)."""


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
    s.add_argument("--json", action="store_true",
                   help="print the sessions as one JSON document on stdout (the table's "
                        "columns with stable keys; see docs/identification.md)")
    s.set_defaults(func=cmd)


def session_row(meta: dict[str, Any]) -> dict[str, Any]:
    """The table's columns of one session, with stable keys (the ``--json`` rows)."""
    s = meta.get("samples") or {}
    summ = meta.get("summary") or {}
    return {
        "id": meta.get("id", Path(meta["path"]).name),
        "path": meta["path"],
        "status": meta.get("status"),
        "transport": (meta.get("transport") or {}).get("name"),
        "config": (meta.get("config") or {}).get("name"),
        "start": meta.get("start"),
        "end": meta.get("end"),
        "experiments_complete": s.get("experiments_complete"),
        "experiments_planned": s.get("experiments_planned"),
        "samples": s.get("received"),
        "gaps": (meta.get("gaps") or {}).get("total"),
        "method": summ.get("method"),
        "static_gain": summ.get("static_gain"),
        "time_constants": summ.get("time_constants") or [],
    }


def cmd(args: argparse.Namespace) -> int:
    """``motorid sessions``."""
    from rich.console import Console
    from rich.table import Table

    from motorid.session import list_sessions

    rows = list_sessions(args.out)
    if args.json:
        from motorid.cli.fit import dump_json

        dump_json({"format": JSON_FORMAT, "command": "sessions", "folder": str(args.out),
                   "sessions": [session_row(m) for m in rows]})
        return EXIT_OK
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
