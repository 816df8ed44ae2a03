"""``motorid config``: the shipped configs, and the effective config of one as TOML."""

from __future__ import annotations

import argparse
import math
from typing import Any

from motorid.cli.common import EXIT_OK, EXIT_USAGE, err

__all__ = ["add_parser", "cmd", "to_toml"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``config`` and its actions."""
    c = sub.add_parser("config", help="list the shipped configs, or show one as TOML",
                       description="`motorid config show NAME` prints the effective config "
                                   "(every key, defaults filled in) as TOML, ready to copy "
                                   "into a file of your own; `motorid config list` names the "
                                   "shipped configs.")
    c.add_argument("action", choices=("show", "list"), help="show NAME, or list")
    c.add_argument("name", nargs="?", default=None,
                   help="a shipped config's name (paper, uno, can) or a TOML file")
    c.set_defaults(func=cmd)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v) or math.isinf(v):
            raise ValueError(f"{v!r} has no TOML form")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise ValueError(f"{v!r} has no TOML form")


def to_toml(data: dict[str, Any], prefix: str = "") -> str:
    """TOML text of nested dicts of numbers, strings, booleans and lists (``None`` left out)."""
    lines: list[str] = []
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict) and v is not None}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    if prefix and (scalars or not tables):
        lines.append(f"[{prefix}]")
    for k, v in scalars.items():
        lines.append(f"{k} = {_value(v)}")
    for k, v in tables.items():
        if lines:
            lines.append("")
        lines.append(to_toml(v, f"{prefix}.{k}" if prefix else k).rstrip("\n"))
    return "\n".join(lines) + "\n"


def cmd(args: argparse.Namespace) -> int:
    """``motorid config``."""
    from motorid.config import ConfigError, load_config, shipped_configs

    shipped = shipped_configs()
    if args.action == "list":
        for name, path in shipped.items():
            print(f"{name:8s} {path}")
        return EXIT_OK
    if not args.name:
        err(f"config show needs a NAME: one of the shipped configs ({', '.join(shipped)}) or "
            "a TOML file")
        return EXIT_USAGE
    try:
        cfg = load_config(args.name)
    except ConfigError as e:
        err(str(e))
        return EXIT_USAGE
    data = cfg.to_dict()
    name, source = data.pop("name"), data.pop("source")
    print(f"# motorid config {name!r}, effective values ({source or 'built in'})")
    print(f"# shipped configs: {', '.join(shipped)}; `motorid run --config FILE` reads a copy")
    print(to_toml(data), end="")
    return EXIT_OK
