"""Value types for the options of the ``motorid`` commands (argparse ``type=``).

Each one turns the text a user typed into a value or raises
``argparse.ArgumentTypeError`` with a message that says what was expected; the commands'
parser (:class:`motorid.cli.common.ArgumentParser`) prints it as one line.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

__all__ = ["positive_int", "count", "positive_float", "can_node", "tcp_port", "nonempty",
           "int_in", "probability"]


def _whole_number(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None


def positive_int(text: str) -> int:
    """A whole number ≥ 1."""
    value = _whole_number(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number ≥ 1, got {value}")
    return value


def count(text: str) -> int:
    """A whole number ≥ 0."""
    value = _whole_number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number ≥ 0, got {value}")
    return value


def int_in(low: int, high: int, what: str = "a number") -> Callable[[str], int]:
    """A whole number in ``low..high``; ``what`` names it in the message."""
    def parse(text: str) -> int:
        value = _whole_number(text)
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected {what} in {low}..{high}, got {value}")
        return value
    parse.__name__ = f"int_{low}_{high}"
    return parse


can_node = int_in(0, 63, "a CAN node id")
"""A CAN node id, 0..63 (six bits of the CAN identifier, docs/protocol-can.md)."""

tcp_port = int_in(1, 65535, "a TCP port")
"""A TCP port number, 1..65535."""


def positive_float(text: str) -> float:
    """A finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return value


def probability(text: str) -> float:
    """A number in 0..1."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in 0..1, got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in 0..1, got {text}")
    return value


def nonempty(hint: str) -> Callable[[str], str]:
    """Text that is not empty (nor only spaces); ``hint`` says what to give instead."""
    def parse(text: str) -> str:
        if not text.strip():
            raise argparse.ArgumentTypeError(f"is empty; {hint}")
        return text
    parse.__name__ = "text"
    return parse
