"""``motorid plan``: the error every excitation design allows, before running it."""

from __future__ import annotations

import argparse
import math
from typing import Any

from motorid.argtypes import positive_int
from motorid.cli.common import EXIT_OK, EXIT_USAGE, UsageError, err
from motorid.cli.fit import ExamplesFormatter

__all__ = ["add_parser", "cmd", "percent", "JSON_FORMAT"]

JSON_FORMAT = 1
"""Version of the ``--json`` output (keys documented in docs/identification.md)."""

KINDS = ("step", "prbs", "multisine", "chirp")


def percent(text: str) -> float:
    """A relative error: ``1%``, ``0.5 %`` or ``0.01`` (a fraction), strictly between 0 and 1."""
    t = text.strip()
    try:
        value = float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a percentage such as 1% (or a fraction "
                                         f"such as 0.01), got {text!r}") from None
    if not (math.isfinite(value) and 0 < value < 1):
        raise argparse.ArgumentTypeError(f"expected a relative error between 0 and 100 %, "
                                         f"got {text!r}")
    return value


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``plan`` and its options."""
    p = sub.add_parser(
        "plan", help="predict the errors of excitation designs before running them",
        description="Before running: predict, from the Cramér–Rao bound of the config's "
                    "motor (or of a session's identified model), the standard deviation "
                    "pooled OE will have on every parameter, on the static gain and on the "
                    "time constants, for each excitation kind side by side, and recommend "
                    "the design that meets --target in the fewest samples. The prediction is "
                    "for the linear model with the rig's measurement noise (white noise, or "
                    "an encoder's quantisation).",
        epilog="examples:\n"
               "  motorid plan --config paper\n"
               "  motorid plan --config uno --excitation prbs --experiments 5 --target 0.5%\n"
               "  motorid plan --model sessions/20240101-120000 --json",
        formatter_class=ExamplesFormatter)
    p.add_argument("--config", metavar="NAME",
                   help="study config (shipped name or TOML file): sample period, "
                        "excitations, rest, voltage limit and, without --model, the motor "
                        "and its noise (default: paper, or the session's with --model)")
    p.add_argument("--excitation", nargs="+", metavar="KIND", choices=KINDS,
                   help="kinds to compare: step prbs multisine chirp (default: all four)")
    p.add_argument("--experiments", type=positive_int, metavar="N",
                   help="experiments of the design shown (default: the config's)")
    p.add_argument("--samples", type=positive_int, metavar="N",
                   help="samples per experiment (default: the config's; given, it also fixes "
                        "the length the recommendation may use)")
    p.add_argument("--model", metavar="SESSION",
                   help="plan for this session's identified model (its preferred fit, OE "
                        "first) and the noise variance it measured, instead of the config's "
                        "motor")
    p.add_argument("--target", type=percent, default=0.01, metavar="PCT",
                   help="relative standard deviation the recommendation must reach on the "
                        "static gain and on every time constant of at least one sample "
                        "period (default 1%%)")
    p.add_argument("--json", action="store_true",
                   help="print the plan as one JSON document on stdout (see "
                        "docs/identification.md)")
    p.set_defaults(func=cmd)


def _session_model(path: str) -> tuple[Any, Any, Any, str]:
    """(config, model, noise, source) of a session's preferred identified model."""
    from motorid.analysis import session_config
    from motorid.ident import Model
    from motorid.plan import Noise
    from motorid.session import load_session

    data = load_session(path)
    models = (data.models or {}).get("models") or {}
    name = next((m for m in ("oe", "sriv", "iv", "arx") if m in models), None)
    if name is None:
        raise UsageError(f"session {path} has no identified model in models.json; run "
                         f"`motorid fit {path}` first")
    model = Model.from_dict(models[name])
    if not (model.noise_variance > 0):
        raise UsageError(f"session {path}: the {name} model carries no noise variance")
    return (session_config(data.meta), model, Noise(math.sqrt(model.noise_variance)),
            f"the {name.upper()} model of session {data.path}")


def _pct(rel: float) -> str:
    pct = 100 * rel
    if not math.isfinite(pct):
        return "—"
    if pct >= 100:
        return f"{pct:,.0f} %"
    return f"{pct:.2g} %" if pct >= 0.01 else "<0.01 %"


def _fmt(std: float, value: float) -> str:
    if not math.isfinite(std):
        return "—"
    return f"{std:.3g} ({_pct(abs(std / value) if value else math.inf)})"


def _print(result: Any) -> None:
    import shutil

    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = Console(width=max(100, shutil.get_terminal_size((120, 24)).columns))
    model = result.model
    rows = result.rows
    if rows:
        d = rows[0]
        console.print(f"motorid plan: config {result.config}, h = {d.dt:g} s; "
                      f"{escape(result.source)}")
        table = Table(title=f"expected standard deviation of pooled OE after {d.experiments} "
                            f"experiments × {d.samples} samples")
        table.add_column("", no_wrap=True)
        table.add_column("value", justify="right")
        for r in rows:
            table.add_column(r.kind, justify="right")
        names = ([f"a{i}" for i in range(1, model.na + 1)]
                 + [f"b{j}" for j in range(1, model.nb + 1)])
        for j, name in enumerate(names):
            table.add_row(name, f"{model.theta[j]:.4g}",
                          *[_fmt(r.theta_std[j], r.theta[j]) for r in rows])
        table.add_row("static gain", f"{d.gain:.4g}", *[_fmt(r.gain_std, r.gain) for r in rows])
        for i, tc in enumerate(d.time_constants):
            label = f"time constant {i + 1} (s)" + ("" if d.targeted[i] else " *")
            table.add_row(label, f"{tc:.4g}",
                          *[_fmt(r.time_constants_std[i], r.time_constants[i]) for r in rows])
        table.add_row("noise σ", "", *[f"{r.noise.std:.3g}" for r in rows])
        table.add_row(f"experiments for {100 * result.target:g} %", "",
                      *[f"{r.experiments_for(result.target):,}" for r in rows], style="bold")
        console.print(table)
        if not all(d.targeted):
            console.print("[dim]* shorter than one sample period: shown, not targeted[/dim]")
    for kind, why in result.refused.items():
        console.print(f"[yellow]{kind}:[/yellow] {escape(why)}", soft_wrap=True)
    for note in result.notes:
        console.print(f"[yellow]Note:[/yellow] {escape(note)}", soft_wrap=True)
    best = result.recommendation
    if best is None:
        console.print("[red]No design meets the target[/red]: every kind was refused")
        return
    tcs = ", ".join(f"τ{i + 1} {_pct(sd / tc)}" for i, (tc, sd, on) in enumerate(
        zip(best.time_constants, best.time_constants_std, best.targeted, strict=True)) if on)
    console.print(
        f"[bold]Recommendation:[/bold] {best.kind}, {best.experiments:,} experiment(s) × "
        f"{best.samples:,} samples ({best.total_samples:,} samples, {best.duration:,.1f} s "
        f"with rests): expected error of the gain {_pct(best.gain_std / abs(best.gain))}"
        + (f", {tcs}" if tcs else "") + f" (target {100 * result.target:g} %)", soft_wrap=True)
    console.print(f"  motorid run --config {result.config} --excitation {best.kind} "
                  f"--experiments {best.experiments} --samples {best.samples}", soft_wrap=True,
                  highlight=False)


def cmd(args: argparse.Namespace) -> int:
    """``motorid plan``."""
    from motorid.cli.fit import dump_json
    from motorid.config import ConfigError, load_config
    from motorid.plan import plan
    from motorid.session import SessionError

    try:
        model = noise = None
        source = None
        cfg = None
        if args.model:
            cfg, model, noise, source = _session_model(args.model)
        if args.config or cfg is None:
            cfg = load_config(args.config or "paper")
        result = plan(cfg, model=model, noise=noise, kinds=args.excitation,
                      experiments=args.experiments, samples=args.samples, target=args.target,
                      source=source)
    except (UsageError, ConfigError, SessionError, ValueError) as e:
        err(str(e))
        return EXIT_USAGE
    if args.json:
        dump_json({"format": JSON_FORMAT, "command": "plan", **result.to_dict()})
    else:
        _print(result)
    return EXIT_OK
