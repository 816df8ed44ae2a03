"""Protocol test vectors: the messages whose bytes pin protocol v1, and their regeneration.

``python -m motorid.protocol.vectors`` rewrites ``tests/vectors/frames.txt`` (name,
payload, frame) and ``tests/vectors/crc.txt`` (data, CRC) from :func:`frame_vectors` and
:data:`CRC_INPUTS`; ``--check`` only compares and exits 1 on a difference. The firmware's
host tests read the same files, so a change here is a change of the wire format: review
the diff, bump :data:`~motorid.protocol.messages.PROTOCOL_VERSION` if old devices would
misread it, and update ``docs/protocol.md``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from motorid.protocol.frames import crc16, encode_frame
from motorid.protocol.messages import (
    Ack,
    DeviceHeartbeat,
    Done,
    ErrorCode,
    ExcitationKind,
    Fault,
    FaultCode,
    Heartbeat,
    Hello,
    Info,
    Message,
    MessageType,
    Nack,
    Run,
    Samples,
    Stop,
)

__all__ = ["frame_vectors", "CRC_INPUTS", "frames_text", "crc_text", "main"]

VECTORS_DIR = Path(__file__).resolve().parents[2] / "tests" / "vectors"

_FRAMES_HEADER = (
    "# motorid protocol v1 test vectors: name payload_hex frame_hex\n"
    "# frame = COBS(payload || CRC-16/XMODEM(payload) little-endian) || 0x00\n"
    "# Read by tests/test_protocol_vectors.py and firmware/test (make test). Do not edit by "
    "hand:\n"
    "# regenerate with `python -m motorid.protocol.vectors` and review the diff.\n"
)
_CRC_HEADER = "# CRC-16/XMODEM check values: data_hex crc_hex\n"

CRC_INPUTS: tuple[bytes, ...] = (
    b"123456789",
    b"",
    b"\x00",
    b"\xff\xff\xff\xff",
    bytes(range(256)),
)
"""Inputs of ``crc.txt``: the standard check string, edge cases, every byte value."""


def _info(last_fault: int) -> Info:
    return Info(protocol_version=1, fw_major=0, fw_minor=1, fw_patch=0, clock_hz=16_000_000,
                min_period_us=200, max_period_us=10_000, encoder_cpr=4000, pwm_max=255,
                supply_mv=12_000, max_block=32, last_fault=last_fault)


def frame_vectors() -> list[tuple[str, Message]]:
    """The named messages of ``frames.txt``: every type, edge values, zero bytes in fields."""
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


def frames_text() -> str:
    """The exact contents of ``tests/vectors/frames.txt``."""
    lines = [_FRAMES_HEADER]
    for name, msg in frame_vectors():
        payload = msg.pack()
        lines.append(f"{name} {payload.hex()} {encode_frame(payload).hex()}\n")
    return "".join(lines)


def crc_text() -> str:
    """The exact contents of ``tests/vectors/crc.txt`` (``-`` stands for empty data)."""
    lines = [_CRC_HEADER]
    for data in CRC_INPUTS:
        lines.append(f"{data.hex() or '-'} {crc16(data):04x}\n")
    return "".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Write (or with ``--check`` compare) the vector files; return an exit status."""
    parser = argparse.ArgumentParser(prog="python -m motorid.protocol.vectors",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, default=VECTORS_DIR,
                        help="folder of frames.txt and crc.txt (default: tests/vectors)")
    parser.add_argument("--check", action="store_true",
                        help="compare instead of writing; exit 1 if a file differs")
    args = parser.parse_args(argv)
    status = 0
    for name, text in (("frames.txt", frames_text()), ("crc.txt", crc_text())):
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
