"""``motorid characterize``: run the designed experiments, fit the physical model with the
measured current, print the datasheet card and keep it all as a session.

The work is :func:`motorid.characterize.characterize`; the card is :mod:`motorid.datasheet`.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from motorid.argtypes import can_node, count, nonempty, positive_int
from motorid.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
    err,
    load_study_config,
    quiet_numerics,
    reach_device,
    stop_code,
)
from motorid.interrupts import Terminated

__all__ = ["add_parser", "cmd"]

DESCRIPTION = """\
Measure the motor's datasheet in one command. motorid runs a designed set of experiments
from rest (steps at a third, two thirds and all of the voltage limit in both directions,
for the friction and the dead zone; a slow ramp each way, for the break-away voltage; two
PRBS, for the dynamics, one of them held out), fits the physical model of the motor
(R, L, K, J, b, Coulomb friction, dead zone) to the speed and the measured current, and
prints the card: each value with its ± (one standard deviation), the electrical and
mechanical time constants and the no-load speed at the supply voltage, then the card's
model simulated against the held-out experiment (fit %%). The session folder keeps the
samples (with the current), the card as characterization.json, models.json,
report.md and recording.rrd (`motorid view SESSION`: every experiment measured, the
card's model over it). Without a current channel (or with --no-current) the speed alone does not
separate R, L, K, J and b: the card says what it could determine, and --known R=<ohms>
(an ohmmeter reading across the motor's terminals) with b=0 or Kv=<rpm/V> determines the
rest."""

EPILOG = """\
examples:
  motorid characterize --sim --config uno
  motorid characterize --port /dev/ttyACM0 --config uno
  motorid characterize --can virtual:bus0 --config can --json
  motorid characterize --port /dev/ttyACM0 --config uno --no-current --known R=3.1 b=0
"""


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``characterize`` and its options."""
    from motorid.cli.physical import KNOWN_HELP, known_item

    p = sub.add_parser("characterize", help="measure the motor's datasheet (R, L, K, J, b, "
                                            "friction, dead zone) with its ± in one command",
                       description=DESCRIPTION, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--sim", action="store_true",
                     help="simulated motor from the config's [sim] table (the default)")
    src.add_argument("--port", metavar="URL",
                     type=nonempty("give a device path such as /dev/ttyACM0 (see `motorid "
                                   "ports`) or a URL such as socket://host:port"),
                     help="serial device running motorid's firmware, e.g. /dev/ttyACM0")
    src.add_argument("--can", metavar="SPEC",
                     type=nonempty("give a channel such as can0 or INTERFACE:CHANNEL such as "
                                   "socketcan:can0 or slcan:/dev/ttyACM0"),
                     help="CAN node through python-can, e.g. can0 or virtual:bus0")
    p.add_argument("--baud", type=positive_int, default=None,
                   help="--port: serial baud rate (default 1000000)")
    p.add_argument("--node", type=can_node, default=None, help="--can: the node id (default 0)")
    p.add_argument("--bitrate", type=positive_int, default=None,
                   help="--can: CAN bit rate in bit/s (default: the config's [can] bitrate)")
    p.add_argument("--config", metavar="FILE", default="uno",
                   type=nonempty("give a TOML file or a shipped config: uno, can"),
                   help="the rig: a TOML file or a shipped config (default uno); its sample "
                        "period, voltage limit and rest are used, and on --sim its motor")
    p.add_argument("--samples", type=positive_int, metavar="N", default=None,
                   help="samples per experiment (default: 2 s of samples, at least the "
                        "config's [experiment] samples)")
    p.add_argument("--seed", type=count, metavar="S", default=None,
                   help="--sim: seed of the simulated noise (overrides [sim] seed)")
    p.add_argument("--known", nargs="+", type=known_item, metavar="NAME=VALUE",
                   help=KNOWN_HELP)
    p.add_argument("--no-current", action="store_true",
                   help="do not record the current even when the device measures it (the "
                        "speed-only fit; give --known R=… for R and L)")
    p.add_argument("--out", metavar="DIR", default="sessions",
                   type=nonempty("give a folder, e.g. --out sessions"),
                   help="parent folder of session folders (default ./sessions)")
    p.add_argument("--json", action="store_true",
                   help="print characterization.json on stdout instead of the card")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd, realtime=False, experiments=None, excitation=None)


def cmd(args: argparse.Namespace) -> int:
    """``motorid characterize``."""
    from motorid.characterize import CharacterizeError, characterization_json, characterize
    from motorid.cli.physical import known_parameters
    from motorid.cli.run import make_transport
    from motorid.config import ConfigError
    from motorid.ident.physical import Structure
    from motorid.session import SessionError, SessionWriter
    from motorid.transport import TransportError

    try:
        cfg = load_study_config(args.config, args)
        known = known_parameters(args, Structure(kind="motor", friction="coulomb", deadzone=True))
        scheme, transport = make_transport(args, cfg)
    except (ConfigError, UsageError, ValueError, TypeError) as e:
        err(str(e))
        return EXIT_USAGE
    except ImportError as e:
        err(f"the transport cannot be loaded ({e})")
        return EXIT_USAGE
    say = (lambda line: None) if args.quiet else (
        lambda line: print(line, file=sys.stderr, flush=True))
    code = reach_device(transport)
    if code is not None:
        return code
    with transport:
        try:
            session = SessionWriter(args.out, scheme, cfg.to_dict(), command=sys.argv)
        except SessionError as e:
            err(str(e))
            return EXIT_USAGE
        say(f"session {session.path}")
        try:
            with quiet_numerics():
                c = characterize(transport, cfg, sinks=[session], known=known,
                                 n_samples=args.samples, current=not args.no_current,
                                 progress=say)
        except (KeyboardInterrupt, Terminated) as stop:
            n = session.meta["samples"]["received"]
            what = "interrupted" if isinstance(stop, KeyboardInterrupt) else str(stop)
            print(f"{what}: output zeroed, {n} samples kept in {session.path}", file=sys.stderr)
            return stop_code(stop)
        except TransportError as e:
            err(f"{e} (session {session.path} kept, marked aborted)")
            return EXIT_FAILED
        except (CharacterizeError, SessionError, ValueError, RuntimeError) as e:
            err(f"{e} (session {session.path} kept, marked aborted)")
            return EXIT_USAGE
    card = characterization_json(c)
    _write(session, c, card)
    if c.current.message and c.current.status != "none":
        err(c.current.message)
    if args.json:
        print(json.dumps(card, indent=1, allow_nan=True))
    else:
        _print(c)
    if not args.quiet:
        print(f"session complete: {session.path}", file=sys.stderr)
    return EXIT_OK



def _write(session: Any, c: Any, card: dict[str, Any]) -> None:
    from motorid.datasheet import card_json, card_markdown
    from motorid.session import write_json_atomic, write_models

    model = c.model
    write_json_atomic(session.path / "characterization.json", card)
    write_models(session.path, {"physical": model.to_dict(),
                                "card": card_json(model, no_load_at=c.supply_voltage)})
    lines = ["# Characterization", "", f"Session `{session.path.name}`.", ""]
    lines += [card_markdown(model, no_load_at=c.supply_voltage)]
    if c.check is not None:
        lines += [f"- {c.check.line()}", ""]
    if c.current.message:
        lines += [f"- {c.current.message}", ""]
    (session.path / "report.md").write_text("\n".join(lines), encoding="utf-8")
    from motorid.viz import write_characterization_recording

    write_characterization_recording(session.path / "recording.rrd", c.records, model,
                                     [p.name for p in c.plan])
    g = model["gain"].value if _has(model, "gain") else None
    taus = [model[n].value for n in ("tau_e", "tau_m") if _has(model, n)]
    session.end("complete", summary={"method": "physical", "static_gain": g,
                                     "time_constants": taus})


def _has(model: Any, name: str) -> bool:
    try:
        model[name]
    except KeyError:
        return False
    return True


def _print(c: Any) -> None:
    from motorid.datasheet import card_text

    print(card_text(c.model, no_load_at=c.supply_voltage))
    if c.check is not None:
        print(c.check.line())
    if c.current.status == "none":
        print("no current channel: the speed alone gives the gain, the time constants, the "
              "dead zone and the break-away voltage, not R, L, K, J and b apart; measure R "
              "across the motor's terminals with an ohmmeter and pass --known R=<ohms> with "
              "b=0 (small motors) or Kv=<rpm/V> (the datasheet's)")
    for note in c.notes:
        print(f"note: {note}")
