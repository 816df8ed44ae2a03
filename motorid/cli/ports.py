"""``motorid ports``: the serial ports of this machine, and which look like an Arduino."""

from __future__ import annotations

import argparse

from motorid.cli.common import EXIT_OK, EXIT_USAGE, err

__all__ = ["add_parser", "cmd"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``ports``."""
    pt = sub.add_parser("ports", help="list serial ports (and which look like an Arduino)",
                        description="List the serial ports this machine has.")
    pt.set_defaults(func=cmd)


def cmd(args: argparse.Namespace) -> int:
    """``motorid ports``."""
    from motorid.transport import ports_table

    try:
        table = ports_table()
    except ImportError as e:
        err(f"serial port listing is unavailable ({e})")
        return EXIT_USAGE
    print(table)
    return EXIT_OK
