"""Protocol test vectors: the files that pin protocol v1 and v2, and their regeneration.

``python -m motorid.protocol.vectors`` rewrites every file of ``tests/vectors/`` from the
definitions below; ``--check`` only compares and exits 1 on a difference. The Python tests
and the firmware's host tests (``make -C firmware test``) read the same files, so a change
here is a change of the wire format: review the diff, bump
:data:`~motorid.protocol.messages.PROTOCOL_VERSION` if old devices would misread it, and
update ``docs/protocol.md``.

=========================  ===========================================================
``frames.txt``             v1: ``name payload_hex frame_hex`` (CRC init 0x0000)
``crc.txt``                v1: ``data_hex crc_hex``, CRC-16/XMODEM
``frames-v2.txt``          v2: ``name payload_hex frame_hex`` (CRC init 0xFFFF)
``crc-v2.txt``             v2: ``data_hex crc_hex``, CRC-16/CCITT-FALSE
``framing-v2-rejects.txt`` ``name frame_hex v1_payload_hex``: frames a v2 receiver rejects
                           at the framing layer, and the payload a v1 receiver takes from
                           the same bytes (``-`` if it rejects them too)
``excitation-v2.txt``      RUN fields → the first values a device applies
``speed-loop-v2.txt``      the PI speed loop, one sample per line
``can-v2.txt``             a v2 message → its CAN frames (see ``docs/protocol-can.md``)
=========================  ===========================================================

Each file's header comment gives its exact line format.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
from cobs import cobs

from motorid.protocol.excitation import excitation_values
from motorid.protocol.frames import encode_frame, frame_crc
from motorid.protocol.messages import (
    Ack,
    Capability,
    Channel,
    Control,
    CurrentSense,
    DeviceHeartbeat,
    Done,
    DoneReason,
    ErrorCode,
    ExcitationKind,
    Fault,
    FaultCode,
    Heartbeat,
    Hello,
    Info,
    Message,
    MessageType,
    Mode,
    Nack,
    Run,
    Samples,
    Setpoints,
    Stop,
)
from motorid.speed_loop import SpeedLoop, SpeedLoopGains

__all__ = ["frame_vectors", "frame_vectors_v2", "CRC_INPUTS", "frames_text", "crc_text",
           "frames_v2_text", "crc_v2_text", "rejects_v2_text", "excitation_cases",
           "excitation_text", "speed_loop_cases", "speed_loop_text", "can_v2_text",
           "FILES", "main"]

VECTORS_DIR = Path(__file__).resolve().parents[2] / "tests" / "vectors"

_REGENERATE = ("# Read by the tests in tests/ and firmware/test (make test). Do not edit by "
               "hand:\n# regenerate with `python -m motorid.protocol.vectors` and review the "
               "diff.\n")
_FRAMES_HEADER = (
    "# motorid protocol v1 test vectors: name payload_hex frame_hex\n"
    "# frame = COBS(payload || CRC-16/XMODEM(payload) little-endian) || 0x00\n"
    "# Read by tests/test_protocol_vectors.py and firmware/test (make test). Do not edit by "
    "hand:\n"
    "# regenerate with `python -m motorid.protocol.vectors` and review the diff.\n"
)
_CRC_HEADER = "# CRC-16/XMODEM check values: data_hex crc_hex\n"
_FRAMES_V2_HEADER = (
    "# motorid protocol v2 test vectors: name payload_hex frame_hex\n"
    "# frame = COBS(payload || CRC-16/CCITT-FALSE(payload) little-endian) || 0x00\n"
    "# (poly 0x1021, init 0xFFFF, no reflection, no final XOR). One line per vector.\n"
    + _REGENERATE
)
_CRC_V2_HEADER = (
    "# motorid protocol v2 CRC: CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection,\n"
    "# no final XOR; check value 29b1 for ASCII 123456789): data_hex crc_hex\n"
    "# ('-' is empty data). " + _REGENERATE[2:]
)
_REJECTS_HEADER = (
    "# Frames a protocol v2 receiver rejects at the framing layer (bad CRC or bad COBS):\n"
    "# name frame_hex v1_payload_hex\n"
    "# frame_hex ends with its 0x00 delimiter. v1_payload_hex is the payload a protocol v1\n"
    "# receiver (CRC init 0) accepts from the same bytes, or '-' if it rejects them too:\n"
    "# zero bytes prepended to a payload keep its CRC-16/XMODEM, not its CCITT-FALSE.\n"
    + _REGENERATE
)
_EXCITATION_HEADER = (
    "# motorid protocol v2 excitations: the values a device applies, from the RUN fields.\n"
    "# name kind k0 n repeat delay low high order taps seed clock_period v[k0] ... "
    "v[k0+n-1]\n"
    "# kind: 1 STEP, 2 PRBS, 3 SQUARE, 4 RAMP. Values are before the clamp to limit_duty\n"
    "# (duty counts in open loop, setpoints in closed loop). A test runs the generator\n"
    "# from sample 0 and compares samples k0 .. k0+n-1. Lines are up to 8 KiB long.\n"
    + _REGENERATE
)
_SPEED_LOOP_HEADER = (
    "# motorid protocol v2 speed loop (docs/protocol.md, 'The speed loop'), one sample per\n"
    "# line:\n"
    "# name k kp ki shift limit_duty underrun_duty runaway_samples runaway_margin r dcount "
    "underrun u integrator tripped\n"
    "# Inputs: the gains and limits (the same on every line of a case), the sample's\n"
    "# setpoint r and encoder change dcount, and underrun (1: the streamed setpoint is\n"
    "# missing; r is then 0). Outputs: the duty u applied at the sample, the integrator I\n"
    "# after it, and tripped (1: this sample detected a runaway; u is 0 and the case ends).\n"
    "# A case starts at k = 0 with I = 0.\n"
    + _REGENERATE
)
_CAN_HEADER = (
    "# motorid protocol v2 on CAN (docs/protocol-can.md): name node payload_hex frames...\n"
    "# payload_hex is the message's serial payload (type byte first, v2 layout); each frame\n"
    "# is ID#DATA (hex, 11-bit id, empty data allowed), in the order they are sent.\n"
    + _REGENERATE
)

CRC_INPUTS: tuple[bytes, ...] = (
    b"123456789",
    b"",
    b"\x00",
    b"\xff\xff\xff\xff",
    bytes(range(256)),
)
"""Inputs of ``crc.txt``: the standard check string, edge cases, every byte value."""

CRC_V2_INPUTS: tuple[bytes, ...] = CRC_INPUTS + (
    b"\x00\x00",
    b"\x01\x02",
    b"\x00\x00\x01\x02",
)
"""Inputs of ``crc-v2.txt``: those of v1, and a payload with and without leading zeros."""


def _info(last_fault: int) -> Info:
    return Info(protocol_version=1, fw_major=0, fw_minor=1, fw_patch=0, clock_hz=16_000_000,
                min_period_us=200, max_period_us=10_000, encoder_cpr=4000, pwm_max=255,
                supply_mv=12_000, max_block=32, last_fault=last_fault)


def frame_vectors() -> list[tuple[str, Message]]:
    """The named messages of ``frames.txt`` (v1): every type, edge values, zero bytes."""
    i16 = np.int16
    return [
        ("hello", Hello(1)),
        ("info", _info(FaultCode.NONE)),
        ("info_fault_latched", _info(FaultCode.HOST_TIMEOUT)),
        ("run_step", Run(experiment_id=3, sample_period_us=1000, n_samples=500, block_size=8,
                         limit_duty=200, host_timeout_ms=500, kind=ExcitationKind.STEP,
                         delay=1, level=128)),
        ("run_prbs", Run(experiment_id=7, sample_period_us=1000, n_samples=1000, block_size=8,
                         limit_duty=255, host_timeout_ms=500, kind=ExcitationKind.PRBS,
                         delay=0, order=7, taps=0x60, seed=1, clock_period=3, low=-100,
                         high=100)),
        ("run_prbs16_zero_bytes", Run(experiment_id=256, sample_period_us=10_000,
                                      n_samples=256, block_size=16, limit_duty=0,
                                      host_timeout_ms=0, kind=ExcitationKind.PRBS, delay=0,
                                      order=16, taps=0xB400, seed=256, clock_period=1,
                                      low=-255, high=0)),
        ("stop", Stop()),
        ("heartbeat_host", Heartbeat()),
        ("heartbeat_device", DeviceHeartbeat(time_us=123_456_789, state=1)),
        ("ack_run", Ack(MessageType.RUN)),
        ("nack_bad_crc", Nack(0, ErrorCode.BAD_CRC)),
        ("nack_unknown", Nack(0x1F, ErrorCode.UNKNOWN_TYPE)),
        ("samples_1", Samples(3, 0, 1000, 0, np.zeros(1, i16), np.zeros(1, i16))),
        ("samples_8", Samples(3, 5, 2**32 - 16, 40, np.full(8, 128, i16),
                              np.array([0, 1, -1, 2, -2, 255, -256, 32767], i16))),
        ("samples_32", Samples(0xFFFF, 0xFFFF, 2**32 - 1, 65504,
                               np.arange(-16000, 16000, 1000, dtype=i16),
                               np.arange(-5, 27, dtype=i16))),
        ("done", Done(3, 500, 63, 0, 0, 0)),
        ("done_stopped", Done(4, 120, 15, 2, 1, 1)),
        ("fault_host_timeout", Fault(FaultCode.HOST_TIMEOUT, 500_000)),
    ]


ALL_CAPABILITIES = int(Capability.CURRENT | Capability.STREAM | Capability.CLOSED_LOOP
                       | Capability.CONTINUOUS)


def _info_v2(last_fault: int = 0, **kw: int) -> Info:
    fields = dict(capabilities=ALL_CAPABILITIES, setpoint_buffer=128, current_ref_mv=5000,
                  current_adc_bits=10, current_mv_per_a=185, current_zero_mv=2500,
                  current_sense=CurrentSense.BIDIRECTIONAL)
    fields.update(kw)
    return Info(2, 0, 2, 0, 16_000_000, 200, 32767, 1200, 256, 12_000, 32, last_fault,
                **fields)


def _run_v2(**kw: int) -> Run:
    fields = dict(experiment_id=3, sample_period_us=1000, n_samples=500, block_size=20,
                  limit_duty=200, host_timeout_ms=500)
    fields.update(kw)
    return Run(**fields)


def frame_vectors_v2() -> list[tuple[str, Message]]:
    """The named messages of ``frames-v2.txt``: every v2 type and layout, edge values,
    zero bytes in fields, the largest block of each row size."""
    i16, u16 = np.int16, np.uint16
    k = np.arange(58)
    return [
        ("hello", Hello(2)),
        ("info", _info_v2()),
        ("info_fault_latched", _info_v2(FaultCode.RUNAWAY)),
        ("info_magnitude_sensor", _info_v2(current_mv_per_a=1000, current_zero_mv=0,
                                           current_sense=CurrentSense.MAGNITUDE,
                                           setpoint_buffer=0,
                                           capabilities=int(Capability.CURRENT))),
        ("info_no_current", _info_v2(capabilities=int(Capability.CONTINUOUS),
                                     setpoint_buffer=0, current_ref_mv=0, current_adc_bits=0,
                                     current_mv_per_a=0, current_zero_mv=0,
                                     current_sense=CurrentSense.NONE)),
        ("info_negative_zero", _info_v2(current_zero_mv=-1650, current_ref_mv=3300,
                                        current_adc_bits=12, current_mv_per_a=66)),
        ("run_step", _run_v2(kind=ExcitationKind.STEP, delay=1, high=128)),
        ("run_prbs", _run_v2(experiment_id=7, n_samples=1000, block_size=8, limit_duty=255,
                             kind=ExcitationKind.PRBS, order=7, taps=0x60, seed=1,
                             clock_period=3, low=-100, high=100)),
        ("run_prbs16_zero_bytes", _run_v2(experiment_id=256, sample_period_us=10_000,
                                          n_samples=256, block_size=16, limit_duty=0,
                                          host_timeout_ms=0, kind=ExcitationKind.PRBS,
                                          order=16, taps=0xB400, seed=256, clock_period=1,
                                          low=-255, high=0)),
        ("run_square_current", _run_v2(kind=ExcitationKind.SQUARE, channels=Channel.CURRENT,
                                       low=-80, high=150, clock_period=50, delay=10,
                                       block_size=38)),
        ("run_ramp_repeat", _run_v2(kind=ExcitationKind.RAMP, low=-200, high=200,
                                    clock_period=400, repeat=1000, n_samples=100_000,
                                    channels=Channel.CURRENT)),
        ("run_continuous_prbs", _run_v2(n_samples=0, kind=ExcitationKind.PRBS, order=9,
                                        taps=0x110, seed=5, clock_period=10, low=30,
                                        high=220, repeat=0, block_size=32)),
        ("run_stream", _run_v2(experiment_id=9, n_samples=0, kind=ExcitationKind.STREAM,
                               delay=50, underrun_duty=0, channels=Channel.CURRENT)),
        ("run_stream_underrun_duty", _run_v2(n_samples=60_000, kind=ExcitationKind.STREAM,
                                             delay=50, underrun_duty=-40)),
        ("run_closed_loop_step", _run_v2(mode=Mode.CLOSED_LOOP,
                                         channels=Channel.CURRENT | Channel.SETPOINT,
                                         kind=ExcitationKind.STEP, delay=20, high=1200,
                                         block_size=29, limit_duty=255)),
        ("run_closed_loop_stream", _run_v2(mode=Mode.CLOSED_LOOP, channels=Channel.SETPOINT,
                                           kind=ExcitationKind.STREAM, n_samples=0, delay=50,
                                           underrun_duty=0, block_size=20)),
        ("stop", Stop()),
        ("heartbeat_host", Heartbeat()),
        ("heartbeat_device", DeviceHeartbeat(time_us=123_456_789, state=1)),
        ("heartbeat_device_stream", DeviceHeartbeat(time_us=2**32 - 1, state=1,
                                                    stream_level=96, underruns=1000)),
        ("ack_run", Ack(MessageType.RUN)),
        ("ack_control", Ack(MessageType.CONTROL)),
        ("nack_bad_crc", Nack(0, ErrorCode.BAD_CRC)),
        ("nack_unknown", Nack(0x1F, ErrorCode.UNKNOWN_TYPE)),
        ("nack_buffer_full", Nack(MessageType.SETPOINTS, ErrorCode.BUFFER_FULL)),
        ("nack_no_controller", Nack(MessageType.RUN, ErrorCode.NO_CONTROLLER)),
        ("samples_1", Samples(3, 0, 1000, 0, np.zeros(1, i16), np.zeros(1, i16))),
        ("samples_8", Samples(3, 5, 2**32 - 16, 40, np.full(8, 128, i16),
                              np.array([0, 1, -1, 2, -2, 255, -256, 32767], i16))),
        ("samples_58", Samples(0xFFFF, 0xFFFF, 2**32 - 1, 2**32 - 58,
                               ((k - 29) * 1000).astype(i16), (k - 5).astype(i16))),
        ("samples_current_38", Samples(7, 1, 1_000_000, 38, (k[:38] * 7 - 100).astype(i16),
                                       (k[:38] % 5).astype(i16),
                                       current=(512 + k[:38] * 13).astype(u16))),
        ("samples_current_extremes", Samples(7, 2, 0, 76, np.array([-32768, 32767], i16),
                                             np.array([32767, -32768], i16),
                                             current=np.array([0, 65535], u16))),
        ("samples_setpoint_4", Samples(2, 3, 5000, 4 * 20, np.array([255, 255, 120, -3], i16),
                                       np.array([0, 4, 9, 12], i16),
                                       setpoint=np.array([160, 160, 160, 160], i16))),
        ("samples_current_setpoint_29", Samples(1, 0x1234, 0x89ABCDEF, 0x10000, (k[:29] - 14)
                                                .astype(i16), (14 - k[:29]).astype(i16),
                                                current=(k[:29] * 1000).astype(u16),
                                                setpoint=(-k[:29] * 1000).astype(i16))),
        ("samples_stream_underruns", Samples(9, 10, 500_000, 2_000_000, np.zeros(3, i16),
                                             np.array([3, 3, 2], i16), underruns=65535)),
        ("done", Done(3, 500, 25, 0, 0, DoneReason.COMPLETE)),
        ("done_stopped", Done(4, 120, 15, 2, 1, DoneReason.STOPPED, rx_overflows=3,
                              quadrature_errors=1, underruns=17)),
        ("done_continuous_hours", Done(9, 2**32 - 1, 2**27, 0xFFFF, 0, DoneReason.STOPPED,
                                       rx_overflows=0, quadrature_errors=0xFFFF,
                                       underruns=256)),
        ("done_runaway", Done(5, 37, 2, 0, 0, DoneReason.FAULT)),
        ("fault_host_timeout", Fault(FaultCode.HOST_TIMEOUT, 500_000)),
        ("fault_runaway", Fault(FaultCode.RUNAWAY, 37_000)),
        ("setpoints_1", Setpoints(9, 50, np.array([0], i16))),
        ("setpoints_32", Setpoints(9, 82, (np.arange(32) * 10 - 160).astype(i16))),
        ("setpoints_100", Setpoints(0x0100, 2**32 - 100, np.array(
            [-32768, 32767] * 50, dtype=i16))),
        ("control", Control(kp=64, ki=8, shift=6, flags=0, runaway_samples=50,
                            runaway_margin=2)),
        ("control_zero_bytes", Control(kp=256, ki=0, shift=0, flags=0, runaway_samples=0,
                                       runaway_margin=256)),
        ("control_largest", Control(kp=32767, ki=32767, shift=15, flags=0,
                                    runaway_samples=65535, runaway_margin=65535)),
    ]


def frames_text() -> str:
    """The exact contents of ``tests/vectors/frames.txt`` (v1)."""
    lines = [_FRAMES_HEADER]
    for name, msg in frame_vectors():
        payload = msg.pack(1)
        lines.append(f"{name} {payload.hex()} {encode_frame(payload, 1).hex()}\n")
    return "".join(lines)


def frames_v2_text() -> str:
    """The exact contents of ``tests/vectors/frames-v2.txt``."""
    lines = [_FRAMES_V2_HEADER]
    for name, msg in frame_vectors_v2():
        payload = msg.pack(2)
        lines.append(f"{name} {payload.hex()} {encode_frame(payload, 2).hex()}\n")
    return "".join(lines)


def _crc_lines(header: str, inputs: tuple[bytes, ...], version: int) -> str:
    lines = [header]
    for data in inputs:
        lines.append(f"{data.hex() or '-'} {frame_crc(data, version):04x}\n")
    return "".join(lines)


def crc_text() -> str:
    """The exact contents of ``tests/vectors/crc.txt`` (``-`` stands for empty data)."""
    return _crc_lines(_CRC_HEADER, CRC_INPUTS, 1)


def crc_v2_text() -> str:
    """The exact contents of ``tests/vectors/crc-v2.txt``."""
    return _crc_lines(_CRC_V2_HEADER, CRC_V2_INPUTS, 2)


def _raw_frame(body: bytes) -> bytes:
    return cobs.encode(body) + b"\x00"


def _with_crc(payload: bytes, version: int) -> bytes:
    crc = frame_crc(payload, version)
    return payload + bytes((crc & 0xFF, crc >> 8))


def reject_vectors() -> list[tuple[str, bytes, bytes | None]]:
    """``(name, frame, v1 payload or None)``: frames v2 framing rejects."""
    hello2, hello1 = Hello(2).pack(2), Hello(1).pack(1)
    samples = Samples(3, 5, 1000, 40, np.full(8, 128, np.int16),
                      np.arange(8, dtype=np.int16)).pack(1)
    stop = Stop().pack(2)
    out: list[tuple[str, bytes, bytes | None]] = []
    # the defect of v1: zero bytes before a payload keep its CRC-16/XMODEM
    for n in (1, 2, 5):
        zeros = b"\x00" * n
        out.append((f"zeros{n}_before_hello_v1_crc", _raw_frame(zeros + _with_crc(hello2, 1)),
                    zeros + hello2))
    out.append(("zeros3_before_samples_v1_crc", _raw_frame(b"\x00" * 3 + _with_crc(samples, 1)),
                b"\x00" * 3 + samples))
    # the same bytes prepended to a v2 frame: the CRC no longer matches in either version
    out.append(("zeros2_before_stop_v2_crc", _raw_frame(b"\x00\x00" + _with_crc(stop, 2)), None))
    # a v1 frame is not a v2 frame (the version negotiation relies on it)
    out.append(("hello_v1_framing", encode_frame(hello1, 1), hello1))
    out.append(("info_v1_framing", encode_frame(_info(0).pack(1), 1), _info(0).pack(1)))
    # corruption: a bit flipped, a CRC byte changed, a COBS code byte that overruns
    info2 = encode_frame(_info_v2().pack(2), 2)
    flipped = bytearray(info2)
    flipped[10] ^= 0x04
    out.append(("info_bit_flipped", bytes(flipped), None))
    crc_changed = bytearray(encode_frame(stop, 2))
    crc_changed[-2] ^= 0xFF
    out.append(("stop_crc_byte_changed", bytes(crc_changed), None))
    out.append(("cobs_code_overruns", bytes([0x09, 0x04, 0x74, 0xA1, 0x00]), None))
    return out


def rejects_v2_text() -> str:
    """The exact contents of ``tests/vectors/framing-v2-rejects.txt``."""
    lines = [_REJECTS_HEADER]
    for name, frame, v1 in reject_vectors():
        lines.append(f"{name} {frame.hex()} {v1.hex() if v1 is not None else '-'}\n")
    return "".join(lines)


# -- excitations --------------------------------------------------------------------------------
def _exc(kind: int, **kw: int) -> Run:
    fields = dict(experiment_id=1, sample_period_us=1000, n_samples=0, block_size=1,
                  limit_duty=32767, host_timeout_ms=0, kind=kind)
    fields.update(kw)
    return Run(**fields)


def excitation_cases() -> list[tuple[str, Run, int, int]]:
    """``(name, run, k0, n)`` of ``excitation-v2.txt``."""
    S, P, Q, R = (ExcitationKind.STEP, ExcitationKind.PRBS, ExcitationKind.SQUARE,
                  ExcitationKind.RAMP)
    return [
        ("step_delay", _exc(S, delay=5, high=100), 0, 40),
        ("step_negative_repeat", _exc(S, delay=2, high=-255, repeat=7), 0, 30),
        ("step_no_delay", _exc(S, high=1), 0, 5),
        ("prbs7_v1", _exc(P, delay=3, order=7, taps=0x60, seed=1, clock_period=3, low=-100,
                          high=120), 0, 400),
        ("prbs2_clock7", _exc(P, delay=1, order=2, taps=0x3, seed=3, clock_period=7, low=0,
                              high=255), 0, 60),
        ("prbs9_repeat_midperiod", _exc(P, delay=11, order=9, taps=0x110, seed=5,
                                        clock_period=2, repeat=700, low=30, high=220),
         0, 2000),
        ("prbs16_far", _exc(P, order=16, taps=0xB400, seed=0xACE1, clock_period=1, low=-1,
                            high=1), 1_000_000, 200),
        ("prbs16_repeat_far", _exc(P, delay=100, order=16, taps=0xB400, seed=1,
                                   clock_period=3, repeat=1000, low=-50, high=50),
         250_000, 300),
        ("prbs_nonmaximal_taps", _exc(P, order=4, taps=0x5, seed=7, clock_period=1, low=-9,
                                      high=9), 0, 40),
        ("square", _exc(Q, delay=4, low=-150, high=200, clock_period=7), 0, 100),
        ("square_repeat_odd", _exc(Q, low=-1, high=1, clock_period=4, repeat=30), 0, 120),
        ("square_clock1", _exc(Q, delay=1, low=10, high=20, clock_period=1), 0, 12),
        ("square_far", _exc(Q, low=-32768, high=32767, clock_period=65535), 3_000_000, 50),
        ("ramp_up", _exc(R, low=-1000, high=1000, clock_period=300), 0, 400),
        ("ramp_down_truncates", _exc(R, delay=2, low=255, high=-255, clock_period=7), 0, 20),
        ("ramp_33bit_product", _exc(R, low=-32768, high=32767, clock_period=65535), 65_000,
         600),
        ("ramp_repeat", _exc(R, delay=3, low=-7, high=100, clock_period=40, repeat=50), 0,
         200),
        ("ramp_clock1", _exc(R, low=5, high=-5, clock_period=1), 0, 4),
    ]


def excitation_text() -> str:
    """The exact contents of ``tests/vectors/excitation-v2.txt``."""
    lines = [_EXCITATION_HEADER]
    for name, run, k0, n in excitation_cases():
        values = excitation_values(run, k0, k0 + n)
        head = (f"{name} {run.kind} {k0} {n} {run.repeat} {run.delay} {run.low} {run.high} "
                f"{run.order} {run.taps} {run.seed} {run.clock_period}")
        lines.append(head + " " + " ".join(str(int(v)) for v in values) + "\n")
    return "".join(lines)


# -- speed loop ----------------------------------------------------------------------------
class _Plant:
    """A deterministic integer motor for the vectors: speed in 1/256 count per period,
    ``s ← s + (gain·u − s) // tau``; ``dcount = sign · (s >> 8)``."""

    def __init__(self, gain: int, tau: int, sign: int = 1) -> None:
        self.gain, self.tau, self.sign, self.s = gain, tau, sign, 0

    def dcount(self) -> int:
        return self.sign * (self.s >> 8)

    def apply(self, u: int) -> None:
        self.s += (self.gain * u - self.s) // self.tau


LoopCase = tuple[str, SpeedLoopGains, int, int, list[tuple[int, int, bool]]]


def _closed(gains: SpeedLoopGains, limit: int, r: list[int], plant: _Plant,
            missing: set[int] | None = None, underrun_duty: int = 0) -> list[tuple]:
    loop = SpeedLoop(gains, limit)
    rows: list[tuple] = []
    held = max(-limit, min(limit, underrun_duty))
    for k, rk in enumerate(r):
        d = plant.dcount()
        miss = missing is not None and k in missing
        if miss:
            loop.underrun()
            u, rk = held, 0
        else:
            u = loop.step(rk, d)
        rows.append((rk, d, miss, u, loop.integrator, loop.tripped))
        plant.apply(u)
        if loop.tripped:
            break
    return rows


def _open(gains: SpeedLoopGains, limit: int, inputs: list[tuple[int, int]]) -> list[tuple]:
    loop = SpeedLoop(gains, limit)
    rows: list[tuple] = []
    for rk, d in inputs:
        u = loop.step(rk, d)
        rows.append((rk, d, False, u, loop.integrator, loop.tripped))
        if loop.tripped:
            break
    return rows


def speed_loop_cases() -> list[tuple[str, SpeedLoopGains, int, int, list[tuple]]]:
    """``(name, gains, limit_duty, underrun_duty, rows)`` of ``speed-loop-v2.txt``; a row
    is ``(r, dcount, underrun, u, integrator, tripped)``."""
    g = SpeedLoopGains
    step = [0] * 5 + [320] * 195
    square = [(240 if (k // 40) % 2 == 0 else -240) for k in range(160)]
    extremes = [(32767, -2048), (32767, -2048), (-32768, 2047), (-32768, 2047), (0, 0),
                (32767, -2048)] * 6
    floors = [(r, 0) for r in (-1, 1, -2, 2, -32768, 32767, -16384, 16383, -16385)]
    return [
        ("step_settles", g(64, 8, 6, 20, 2), 200, 0, _closed(g(64, 8, 6, 20, 2), 200, step,
                                                             _Plant(40, 8))),
        ("swapped_encoder_trips", g(64, 8, 6, 10, 1), 200, 0,
         _closed(g(64, 8, 6, 10, 1), 200, step, _Plant(40, 8, sign=-1))),
        ("reversal_square", g(48, 16, 5, 30, 4), 255, 0,
         _closed(g(48, 16, 5, 30, 4), 255, square, _Plant(60, 12))),
        ("windup_clamp", g(32, 64, 6, 0, 0), 50, 0,
         _closed(g(32, 64, 6, 0, 0), 50, [800] * 60 + [80] * 60, _Plant(40, 8))),
        ("stalled_shaft_no_trip", g(64, 8, 6, 10, 2), 200, 0,
         _closed(g(64, 8, 6, 10, 2), 200, step, _Plant(0, 8))),
        ("underruns_hold_the_integrator", g(64, 8, 6, 10, 1), 200, -50,
         _closed(g(64, 8, 6, 10, 1), 200, [160] * 80, _Plant(40, 8),
                 missing={3, 4, 5, 20, 50, 51, 52, 53, 79}, underrun_duty=-50)),
        ("limit_zero_never_saturated", g(100, 10, 0, 1, 0), 0, 0,
         _closed(g(100, 10, 0, 1, 0), 0, [160] * 10, _Plant(40, 8, sign=-1))),
        ("saturated_arithmetic", g(32767, 32767, 0, 0, 0), 32767, 0,
         _open(g(32767, 32767, 0, 0, 0), 32767, extremes)),
        ("floor_shift15", g(1, 0, 15, 0, 0), 255, 0, _open(g(1, 0, 15, 0, 0), 255, floors)),
        ("floor_shift3", g(1, 1, 3, 0, 0), 255, 0,
         _open(g(1, 1, 3, 0, 0), 255, [(-5, 0), (-3, 0), (-1, 0), (5, 0), (0, 1), (0, -1)])),
    ]


def speed_loop_text() -> str:
    """The exact contents of ``tests/vectors/speed-loop-v2.txt``."""
    lines = [_SPEED_LOOP_HEADER]
    for name, gains, limit, underrun_duty, rows in speed_loop_cases():
        head = (f"{gains.kp} {gains.ki} {gains.shift} {limit} {underrun_duty} "
                f"{gains.runaway_samples} {gains.runaway_margin}")
        for k, (r, d, miss, u, integ, trip) in enumerate(rows):
            lines.append(f"{name} {k} {head} {r} {d} {int(miss)} {u} {integ} {int(trip)}\n")
    return "".join(lines)


def can_v2_text() -> str:
    """The exact contents of ``tests/vectors/can-v2.txt``."""
    from motorid.protocol.can import can_vectors

    lines = [_CAN_HEADER]
    for name, node, msg, frames in can_vectors():
        shown = " ".join(f"{f.arbitration_id:03X}#{f.data.hex().upper()}" for f in frames)
        lines.append(f"{name} {node} {msg.pack(2).hex()} {shown}\n")
    return "".join(lines)


FILES: dict[str, Callable[[], str]] = {
    "frames.txt": frames_text,
    "crc.txt": crc_text,
    "frames-v2.txt": frames_v2_text,
    "crc-v2.txt": crc_v2_text,
    "framing-v2-rejects.txt": rejects_v2_text,
    "excitation-v2.txt": excitation_text,
    "speed-loop-v2.txt": speed_loop_text,
    "can-v2.txt": can_v2_text,
}
"""Every vector file, by name, and the function that writes it."""


def main(argv: list[str] | None = None) -> int:
    """Write (or with ``--check`` compare) the vector files; return an exit status."""
    parser = argparse.ArgumentParser(prog="python -m motorid.protocol.vectors",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, default=VECTORS_DIR,
                        help="folder of the vector files (default: tests/vectors)")
    parser.add_argument("--check", action="store_true",
                        help="compare instead of writing; exit 1 if a file differs")
    args = parser.parse_args(argv)
    status = 0
    for name, make in FILES.items():
        text = make()
        path = args.dir / name
        if args.check:
            if not path.is_file() or path.read_text() != text:
                print(f"{path} differs from `python -m motorid.protocol.vectors`",
                      file=sys.stderr)
                status = 1
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            print(f"wrote {path}")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
