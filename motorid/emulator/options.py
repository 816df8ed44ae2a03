"""The options of ``motorid emulate`` and the emulated device they describe.

Shared by :mod:`motorid.emulator.cli` (the command) and the link modes that serve the device
(:mod:`motorid.emulator.slcan`), so that every mode builds its device the same way.
"""

from __future__ import annotations

import argparse
import dataclasses

from motorid.argtypes import count, nonempty, positive_int, probability
from motorid.emulator.device import (
    DEFAULT_CURRENT_SENSOR,
    DEFAULT_SETPOINT_BUFFER,
    DeviceFaults,
    EmulatedDevice,
)
from motorid.motor import PAPER_MOTOR, DCMotor

__all__ = ["add_arguments", "device_from_args"]

_MOTOR_PARAMS = ("J", "b", "R", "L", "K1", "K2")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``emulate`` options to ``parser``."""
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--serial", action="store_true",
                      help="serve on a pseudo-terminal; its path is the first line of stdout")
    mode.add_argument("--slcan", action="store_true",
                      help="serve as a CAN node behind an slcan adapter on a pseudo-terminal")
    dev = parser.add_argument_group("device")
    dev.add_argument("--config", default=None, metavar="NAME",
                     type=nonempty("give a shipped config (paper, uno, can) or a TOML file"),
                     help="take the motor and rig (encoder, supply, PWM, friction, load, "
                          "noise, seed, and the current sensor of [sim.current]) from this "
                          "config's [sim] table, as `motorid run --sim` does (default: the "
                          "paper's motor, noise-free)")
    for name in _MOTOR_PARAMS:
        dev.add_argument(f"--{name}", type=float, default=None, metavar="VALUE",
                         help=f"motor parameter {name} (SI units), overriding the config")
    dev.add_argument("--encoder-cpr", type=positive_int, default=None,
                     help="encoder counts per revolution after ×4 (default: config or 16384)")
    dev.add_argument("--supply", type=float, default=None, metavar="VOLTS",
                     help="H-bridge supply voltage (default: config or 12)")
    dev.add_argument("--pwm-max", type=positive_int, default=None,
                     help="full-scale PWM duty (default: config or 255)")
    dev.add_argument("--min-period-us", type=positive_int, default=100,
                     help="shortest sample period the device accepts (default 100 µs)")
    dev.add_argument("--max-period-us", type=positive_int, default=1_000_000,
                     help="longest sample period the device accepts (default 1 s)")
    dev.add_argument("--time-scale", type=float, default=1.0, metavar="FACTOR",
                     help="device seconds per wall second (default 1: real time)")
    dev.add_argument("--protocol", type=int, choices=(1, 2), default=2,
                     help="protocol version the device speaks: 2 (current, streamed, "
                          "continuous and closed-loop experiments) or 1, as firmware "
                          "before v2 (default 2)")
    dev.add_argument("--setpoint-buffer", type=positive_int, default=DEFAULT_SETPOINT_BUFFER,
                     metavar="N", help="setpoints the device holds ahead in a streamed "
                                       f"experiment (default {DEFAULT_SETPOINT_BUFFER})")
    dev.add_argument("--no-current", action="store_true",
                     help="a device without a current sensor (the current sensor is the "
                          "config's [sim.current], else an ACS712-05B on a 10-bit ADC)")
    can = parser.add_argument_group("slcan")
    can.add_argument("--node", type=count, default=0,
                     help="--slcan: CAN node id, 0..63 (default 0)")
    can.add_argument("--bitrate", type=positive_int, default=1_000_000,
                     help="--slcan: CAN bit rate in bit/s (default 1000000)")
    can.add_argument("--lose-sample", type=count, action="append", default=[], metavar="K",
                     help="--slcan: lose the CAN frame of sample K (repeatable)")
    faults = parser.add_argument_group("faults (for tests)")
    faults.add_argument("--drop-block", type=count, action="append", default=[], metavar="SEQ",
                        help="lose the SAMPLES block with this sequence number in every "
                             "experiment (repeatable)")
    faults.add_argument("--corrupt-every", type=positive_int, default=None, metavar="N",
                        help="flip a byte in every Nth frame sent")
    faults.add_argument("--garbage-every", type=positive_int, default=None, metavar="N",
                        help="send random bytes and a delimiter before every Nth frame")
    faults.add_argument("--stall-at", type=count, default=None, metavar="K",
                        help="stop streaming at sample K of every experiment (stay running)")
    faults.add_argument("--disconnect-after", type=count, default=None, metavar="N",
                        help="vanish halfway through the experiment after N complete ones")
    faults.add_argument("--protocol-version", type=count, default=None, metavar="V",
                        help="announce this protocol version in INFO (a mismatch for the "
                             "host; the device keeps speaking --protocol)")
    faults.add_argument("--swap-encoder", action="store_true",
                        help="wire the encoder's A and B the wrong way round (the device "
                             "counts backwards: a closed loop trips RUNAWAY)")
    faults.add_argument("--fault-rate", type=probability, default=0.0, metavar="R",
                        help="--serial: drop, duplicate or corrupt each byte sent with "
                             "probability R (a noisy link; each experiment's damage is "
                             "reported on stderr)")
    faults.add_argument("--fault-seed", type=int, default=0,
                        help="seed of the byte-fault generator (default 0)")


def device_from_args(args: argparse.Namespace) -> EmulatedDevice:
    """The emulated device the ``emulate`` options describe.

    Raises
    ------
    ValueError
        A bad option value; the message names it.
    """
    motor, cpr, supply, pwm_max = PAPER_MOTOR, 16384, 12.0, 255
    rig, seed, sensor = None, 0, DEFAULT_CURRENT_SENSOR
    if args.config:
        from motorid.config import load_config

        sim = load_config(args.config).sim
        motor, rig, seed = sim.motor, sim.rig, sim.seed
        sensor = sim.current or sensor
        cpr = sim.rig.encoder_cpr or cpr
        supply = sim.rig.supply_voltage or supply
        pwm_max = sim.rig.pwm_max or pwm_max
    overrides = {n: getattr(args, n) for n in _MOTOR_PARAMS if getattr(args, n) is not None}
    if overrides:
        motor = DCMotor(**{**dataclasses.asdict(motor), **overrides})
    cpr = args.encoder_cpr or cpr
    supply = supply if args.supply is None else args.supply
    pwm_max = args.pwm_max or pwm_max
    if not 0 < supply <= 65.535:
        raise ValueError(f"--supply {supply:g} V is outside 0..65.535 V (INFO carries mV in "
                         "16 bits)")
    node = getattr(args, "node", 0)
    if not 0 <= node <= 63:
        raise ValueError(f"--node {node} is outside 0..63")
    if not args.time_scale > 0:
        raise ValueError(f"--time-scale must be > 0, got {args.time_scale:g}")
    faults = DeviceFaults(
        drop_blocks=frozenset(args.drop_block),
        stall_at=args.stall_at,
        disconnect_after=args.disconnect_after,
        swap_encoder=getattr(args, "swap_encoder", False),
        **({} if args.protocol_version is None
           else {"protocol_version": args.protocol_version}),
    )
    if getattr(args, "no_current", False):
        sensor = None
    return EmulatedDevice(motor, encoder_cpr=cpr, pwm_max=pwm_max,
                          supply_mv=round(supply * 1000), min_period_us=args.min_period_us,
                          max_period_us=args.max_period_us, faults=faults,
                          time_scale=args.time_scale, rig=rig, seed=seed,
                          protocol_version=getattr(args, "protocol", 2),
                          current_sensor=sensor,
                          setpoint_buffer=getattr(args, "setpoint_buffer",
                                                  DEFAULT_SETPOINT_BUFFER))
