"""``motorid emulate``: a simulated device on a pseudo-terminal (``--serial``, ``--slcan``).

The first line of stdout is the pty path to pass to ``motorid run --port`` (or
``--can slcan:PATH``); one line on stderr, written before it, says what is served. The
emulator then serves until it gets SIGINT (Ctrl+C), SIGTERM or SIGHUP, and exits with 130,
143 or 129 after closing its pty (a host that has it open sees the device vanish), or, with
``--disconnect-after``, until it vanishes on purpose (exit 0). The motor comes from
``--config`` (its ``[sim]`` table: the same physics as ``motorid run --sim``) and the
``--J/--b/--R/--L/--K1/--K2`` overrides.

With link faults (``--fault-rate``, ``--corrupt-every``, ``--garbage-every``) every
experiment's damage is one line on stderr (:meth:`ExperimentLinkReport.line
<motorid.emulator.serial_pty.ExperimentLinkReport.line>`), and the totals are the last line.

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
from types import FrameType, TracebackType

from motorid.emulator.device import EmulatedDevice
from motorid.emulator.options import add_arguments, device_from_args

__all__ = ["add_arguments", "main", "device_from_args", "StopSignals"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""The signals that stop the emulator cleanly (Ctrl+C, ``kill``, a closed terminal)."""


class StopSignals:
    """While in use, SIGINT, SIGTERM and SIGHUP set :attr:`event` instead of killing.

    :attr:`exit_status` is then the shell's convention, 128 + the signal number (130, 143,
    129), or 0 when no signal came. The previous handlers come back on exit.
    """

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is None:
            self.signum = signum
        self.event.set()

    def __enter__(self) -> StopSignals:
        for sig in STOP_SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]

    @property
    def exit_status(self) -> int:
        """128 + the signal that stopped the emulator, or 0."""
        return 0 if self.signum is None else 128 + self.signum

    def say_stopped(self) -> None:
        """One line on stderr naming the signal, if one came."""
        if self.signum is not None:
            print(f"motorid emulator: stopped by {signal.Signals(self.signum).name}",
                  file=sys.stderr, flush=True)


def _serve_serial(args: argparse.Namespace, device: EmulatedDevice) -> int:
    from motorid.emulator.serial_pty import ExperimentLinkReport, LinkFaults, PtyDeviceServer

    try:
        link_faults = LinkFaults(args.corrupt_every, args.garbage_every, args.fault_seed,
                                 getattr(args, "fault_rate", 0.0) or 0.0)
    except ValueError as err:
        print(f"motorid emulate: {err}", file=sys.stderr)
        return 2

    def report(r: ExperimentLinkReport) -> None:
        print(f"motorid emulator: {r.line()}", file=sys.stderr, flush=True)

    with StopSignals() as stop, PtyDeviceServer(
            device, link_faults, on_experiment=report if link_faults.active else None) as server:
        print(f"motorid emulator: serving on {server.path}; motor {device.motor}, "
              f"{device.encoder_cpr} counts/rev, {device.supply_mv / 1000:g} V, "
              f"pwm_max {device.pwm_max}", file=sys.stderr, flush=True)
        print(server.path, flush=True)
        server.serve_forever(stop.event)
        if device.disconnected:
            print("motorid emulator: disconnected on purpose (--disconnect-after)",
                  file=sys.stderr, flush=True)
        if link_faults.active:
            b = server.byte_faults
            print(f"motorid emulator: link faults in all: {server.frames_sent} frames sent, "
                  f"{server.frames_damaged} damaged ({server.blocks_damaged} of "
                  f"{server.blocks_sent} sample blocks); bytes {b.dropped} dropped, "
                  f"{b.duplicated} duplicated, {b.corrupted + server.frames_corrupted} "
                  f"corrupted", file=sys.stderr, flush=True)
        stop.say_stopped()
    return stop.exit_status


def _serve_slcan(args: argparse.Namespace) -> int:
    try:
        slcan = import_module("motorid.emulator.slcan")
    except ModuleNotFoundError as err:
        if err.name != "motorid.emulator.slcan":
            raise
        print("motorid emulate: --slcan needs motorid.emulator.slcan, which this install "
              "does not have; use --serial", file=sys.stderr)
        return 2
    if getattr(args, "fault_rate", 0.0):
        print("motorid emulate: --fault-rate is a fault of the serial link; use it with "
              "--serial (with --slcan, --lose-sample loses CAN frames)", file=sys.stderr)
        return 2
    with StopSignals() as stop:
        slcan.serve(args, stop.event)
        stop.say_stopped()
    return stop.exit_status


def main(args: argparse.Namespace) -> int:
    """Run ``motorid emulate`` with parsed ``args``; return the exit status."""
    try:
        device = device_from_args(args)
    except ValueError as err:
        print(f"motorid emulate: {err}", file=sys.stderr)
        return 2
    if args.slcan:
        return _serve_slcan(args)
    return _serve_serial(args, device)


def _standalone(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m motorid.emulator.cli",
                                     description=__doc__.splitlines()[0])
    add_arguments(parser)
    return main(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(_standalone())
