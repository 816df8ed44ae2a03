"""The ``motorid`` command: run, characterize, monitor, fit, tune, plan, view, sessions, ports,
config, emulate.

One module per subcommand (:mod:`motorid.cli.run`, :mod:`~motorid.cli.fit`,
:mod:`~motorid.cli.view`, :mod:`~motorid.cli.sessions`, :mod:`~motorid.cli.ports`); each
adds its parser and runs it. The commands only parse arguments, wire the parts together
(transports, runner, sinks, analysis, report) and print; the work is done by those parts.

Exit codes: 0 success; 1 a device or link failed (the session is kept, marked aborted),
or a long run was not confirmed; 2 bad input (config, options, files, an unwritable
folder, data from which nothing could be fitted): one line; 130 interrupted with Ctrl+C,
143 with SIGTERM, 129 with SIGHUP (:mod:`motorid.interrupts`: the output zeroed, the
session marked aborted, every sample so far on disk; ``view`` ends its viewer).
"""

from __future__ import annotations

import argparse
import os
import sys

import motorid
from motorid.cli import (
    characterize,
    common,
    fit,
    monitor,
    plan,
    ports,
    run,
    sessions,
    tune,
    view,
)
from motorid.cli import config as config_cmd
from motorid.cli.common import EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, UsageError, err
from motorid.interrupts import Terminated, stop_signals

__all__ = ["main", "build_parser", "UsageError"]

COMMANDS = (run, characterize, monitor, fit, tune, plan, view, sessions, ports, config_cmd)
"""Subcommand modules, in the order ``--help`` lists them (``emulate`` comes last)."""


def build_parser(emulator: bool = True) -> argparse.ArgumentParser:
    """The argument parser of every subcommand.

    ``emulator=False`` leaves out the options of ``motorid emulate`` (they need its module,
    imported only when that command is asked for).
    """
    p = common.ArgumentParser(
        prog="motorid",
        description="Identify a DC motor's discrete-time model from excitation experiments "
                    "on a simulated motor, an Arduino Uno (serial) or a CAN node.",
    )
    p.add_argument("--version", action="version", version=f"motorid {motorid.__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for command in COMMANDS:
        command.add_parser(sub)
    _add_emulate(sub, emulator)
    return p


def _add_emulate(sub: argparse._SubParsersAction, emulator: bool) -> None:
    emulate_help = ("serve a simulated device on a pseudo-terminal: the serial protocol "
                    "(--serial) or an slcan CAN adapter with a node behind it (--slcan)")
    if not emulator:
        em = sub.add_parser("emulate", help=emulate_help, add_help=False)
        em.set_defaults(func=None)
        return
    try:
        from motorid.emulator.cli import add_arguments as emulate_arguments
    except ImportError as e:
        em = sub.add_parser("emulate", help="(unavailable) run a simulated device",
                            description=f"unavailable: {e}")
        em.set_defaults(func=common.unavailable(f"the device emulator cannot be loaded ({e})"))
        return
    em = sub.add_parser("emulate", help=emulate_help,
                        description="Run a simulated motorid device on a pseudo-terminal: "
                                    "--serial speaks the serial protocol (docs/protocol.md), "
                                    "--slcan presents an slcan USB-CAN adapter with a motorid "
                                    "CAN node behind it (docs/protocol-can.md). Its path is "
                                    "the first line of stdout.")
    emulate_arguments(em)
    em.set_defaults(func=_emulate)


def _emulate(args: argparse.Namespace) -> int:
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
        with stop_signals():  # SIGTERM and SIGHUP stop a command as Ctrl+C does
            return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except Terminated as stop:
        return stop.exit_code
    except BrokenPipeError:
        os._exit(EXIT_OK)
    except UsageError as e:
        err(str(e))
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
