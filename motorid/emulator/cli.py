"""``motorid emulate``: a simulated device on a pseudo-terminal (``--serial``, ``--slcan``).

With ``--serial`` the first line of stdout is the pty path to pass to ``motorid run --port``;
the emulator then serves until it is killed (or, with ``--disconnect-after``, until it
vanishes on purpose). The motor comes from ``--config`` (its ``[sim]`` table: the same
physics as ``motorid run --sim``) and the ``--J/--b/--R/--L/--K1/--K2`` overrides.

:func:`add_arguments` and :func:`main` are what ``motorid.cli`` wires in;
:func:`device_from_args` builds the :class:`~motorid.emulator.device.EmulatedDevice` for any
link (the slcan mode uses it too).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from importlib import import_module

from motorid.emulator.device import EmulatedDevice
from motorid.emulator.options import add_arguments, device_from_args

__all__ = ["add_arguments", "main", "device_from_args"]

def _serve_serial(args: argparse.Namespace, device: EmulatedDevice) -> int:
    from motorid.emulator.serial_pty import LinkFaults, PtyDeviceServer

    link_faults = LinkFaults(args.corrupt_every, args.garbage_every, args.fault_seed)
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    with PtyDeviceServer(device, link_faults) as server:
        print(server.path, flush=True)
        print(f"motorid emulator: serving on {server.path}; motor {device.motor}, "
              f"{device.encoder_cpr} counts/rev, {device.supply_mv / 1000:g} V, "
              f"pwm_max {device.pwm_max}", file=sys.stderr, flush=True)
        server.serve_forever(stop)
        if device.disconnected:
            print("motorid emulator: disconnected on purpose (--disconnect-after)",
                  file=sys.stderr, flush=True)
    return 0


def main(args: argparse.Namespace) -> int:
    """Run ``motorid emulate`` with parsed ``args``; return the exit status."""
    try:
        device = device_from_args(args)
    except ValueError as err:
        print(f"motorid emulate: {err}", file=sys.stderr)
        return 2
    if args.slcan:
        try:
            slcan = import_module("motorid.emulator.slcan")
        except ModuleNotFoundError as err:
            if err.name != "motorid.emulator.slcan":
                raise
            print("motorid emulate: --slcan needs motorid.emulator.slcan, which this install "
                  "does not have; use --serial", file=sys.stderr)
            return 2
        return int(slcan.serve(args) or 0)
    return _serve_serial(args, device)


def _standalone(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m motorid.emulator.cli",
                                     description=__doc__.splitlines()[0])
    add_arguments(parser)
    return main(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(_standalone())
