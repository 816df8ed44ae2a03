"""What every subcommand shares: exit codes, the one-line error, loading a config."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

__all__ = ["EXIT_OK", "EXIT_FAILED", "EXIT_USAGE", "EXIT_INTERRUPTED", "UsageError", "err",
           "unavailable", "load_study_config"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class UsageError(Exception):
    """Bad input: printed as one line, exit code 2."""


def err(msg: str) -> None:
    """Print ``motorid: error: msg`` on stderr."""
    print(f"motorid: error: {msg}", file=sys.stderr)


def unavailable(msg: str) -> Callable[[argparse.Namespace], int]:
    """A command function that says ``msg`` and exits 2 (a part that cannot be loaded)."""
    def run(args: argparse.Namespace) -> int:
        err(msg)
        return EXIT_USAGE
    return run


def load_study_config(name: str | None, args: argparse.Namespace | None = None) -> Any:
    """The config ``name`` (default ``paper``) with ``run``'s command-line overrides."""
    from motorid.config import load_config

    cfg = load_config(name or "paper")
    if args is not None:
        cfg = cfg.with_overrides(experiments=args.experiments, excitation=args.excitation,
                                 seed=args.seed, samples=args.samples)
    return cfg
