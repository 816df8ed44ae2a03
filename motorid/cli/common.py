"""What every subcommand shares: exit codes, the one-line error, the parser that prints
one line, loading a config, quiet numerics."""

from __future__ import annotations

import argparse
import contextlib
import sys
import warnings
from collections.abc import Callable, Iterator
from typing import Any, NoReturn

from motorid.interrupts import EXIT_HANGUP, EXIT_INTERRUPTED, EXIT_TERMINATED

__all__ = ["EXIT_OK", "EXIT_FAILED", "EXIT_USAGE", "EXIT_INTERRUPTED", "EXIT_TERMINATED",
           "EXIT_HANGUP", "UsageError", "ArgumentParser", "err", "unavailable",
           "load_study_config", "quiet_numerics"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


class UsageError(Exception):
    """Bad input: printed as one line, exit code 2."""


class _Commands(argparse._SubParsersAction):
    """Subcommands that remember which parser took the command line (for its errors)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        chosen = self._name_parser_map.get(values[0]) if values else None
        if chosen is not None:
            namespace._command_parser = chosen
        super().__call__(parser, namespace, values, option_string)


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser with one-line errors.

    A bad option prints ``motorid run: error: argument --node: expected a CAN node id in
    0..63, got -1 (see `motorid run --help`)`` and exits 2, instead of the whole usage
    block; ``--help`` still prints everything. Subcommands get the same parser, and an
    unknown option is reported by the subcommand it was given to.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.register("action", "parsers", _Commands)

    def error(self, message: str) -> NoReturn:
        """Print one line and exit 2."""
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")

    def parse_args(self, args: Any = None, namespace: Any = None) -> argparse.Namespace:
        """As argparse's, with unknown options blamed on the subcommand that got them."""
        ns, extras = self.parse_known_args(args, namespace)
        parser = getattr(ns, "_command_parser", self)
        if extras:
            parser.error(f"unrecognized arguments: {' '.join(extras)}")
        if hasattr(ns, "_command_parser"):
            del ns._command_parser
        return ns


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
        if getattr(args, "no_current", False):
            import dataclasses

            cfg = dataclasses.replace(
                cfg, experiment=dataclasses.replace(cfg.experiment, current=False))
    return cfg


@contextlib.contextmanager
def quiet_numerics() -> Iterator[None]:
    """No numpy floating-point warning and no RuntimeWarning of the estimators reaches the
    terminal while a command fits: what failed is in the results (``fit failed …``), and
    the command says it in its own words."""
    import numpy as np

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def nothing_fitted(result: Any) -> str | None:
    """Why no requested estimate of ``result`` succeeded, in one line; ``None`` if one did.

    The requested estimates are the pooled methods (``--method`` or the config's ``[fit]``
    methods).
    """
    from motorid.analysis import min_fit_length
    from motorid.config import FitConfig

    methods = list(result.methods)
    if any(m in result.models for m in methods):
        return None
    n = int(sum(result.n_samples))
    samples = f"{n} sample{'' if n == 1 else 's'}"
    for m in methods:
        if m in result.failures:
            reason = " ".join(str(result.failures[m]).split())
            return f"nothing was fitted ({samples}): {m}: {reason}"
    need = min_fit_length(FitConfig(result.na, result.nb, result.nk, tuple(methods)))
    return (f"nothing was fitted: {samples}, and orders {result.na} {result.nb} {result.nk} "
            f"need more than {need} contiguous samples in an experiment; record longer "
            "experiments or lower the orders (--orders NA NB NK)")


def stop_code(stop: BaseException) -> int:
    """The exit status of a command that Ctrl+C (130), SIGTERM (143) or SIGHUP (129) ended."""
    from motorid.interrupts import Terminated

    return stop.exit_code if isinstance(stop, Terminated) else EXIT_INTERRUPTED


def reach_device(transport: Any) -> int | None:
    """Open ``transport`` before any session folder exists, so that a wrong port or a silent
    node is one line and leaves no empty session; ``None`` when it is open, else the exit
    status (the transport closed again)."""
    from motorid.interrupts import Terminated
    from motorid.transport import TransportError

    try:
        transport.open()
    except TransportError as e:
        transport.close()
        err(f"{e} (nothing was recorded)")
        return EXIT_FAILED
    except (KeyboardInterrupt, Terminated) as stop:
        transport.close()
        return stop_code(stop)
    return None
