"""Stream decoder throughput, protocol v1 against v2 with the current column, in one run.

``python benchmarks/bench_protocol.py [--frames N] [--repeat R]`` builds three streams of
SAMPLES frames (32 samples each, random values) — protocol v1 (``u, dcount``), protocol v2
without optional columns, and v2 with the current column (the blocks a current-measuring
device sends) — writes each to a file, and measures side by side, best of R runs:

- ``os.read`` of the file in 4 KiB chunks (the floor: what reading the bytes costs);
- :class:`StreamDecoder` on the same chunks (frames → CRC-checked payloads);
- the same plus :func:`decode_device_message` (payloads → ``Samples`` with numpy arrays);
- for v2 with the current, the same plus the conversion to SI units that the transport does
  (volts, rad/s, amperes, with :class:`~motorid.transport.calibration.Calibration`);
- the decoder of a handshake that does not know the version yet (both CRCs tried);
- the decoder fed 64-byte chunks (what small pty reads look like);
- a byte-at-a-time Python decoder (the design the chunked one replaces), on a tenth of
  the v1 stream.

It prints samples/s, the ratio to a saturated 1 Mbaud link, the ratio of v2 with the
current to v1 measured in this run, and (without ``--no-write``) writes the "protocol"
section of ``docs/performance.md``.
"""

from __future__ import annotations

import argparse
import binascii
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import update_section  # noqa: E402

from motorid.protocol.frames import StreamDecoder, encode_message  # noqa: E402
from motorid.protocol.messages import Samples, decode_device_message  # noqa: E402
from motorid.rig import CurrentSensor  # noqa: E402
from motorid.transport.calibration import Calibration  # noqa: E402

BLOCK = 32
TARGET = 2_000_000
CAL = Calibration(0.001, 12.0, 255, 4000, CurrentSensor(185.0, 2500.0, 5000.0, 10))


def make_stream(n_frames: int, version: int, current: bool, seed: int = 1) -> bytes:
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n_frames):
        u = rng.integers(-255, 256, BLOCK).astype(np.int16)
        dcount = rng.integers(-2000, 2000, BLOCK).astype(np.int16)
        extra = {"current": rng.integers(0, 1024, BLOCK).astype(np.uint16)} if current else {}
        msg = Samples(1, i & 0xFFFF, (i * 3200) & 0xFFFFFFFF,
                      (i * BLOCK) & (0xFFFF if version == 1 else 0xFFFFFFFF), u, dcount,
                      **extra)
        frames.append(encode_message(msg, version))
    return b"".join(frames)


def read_raw(path: str, chunk: int) -> int:
    fd = os.open(path, os.O_RDONLY)
    total = 0
    try:
        while data := os.read(fd, chunk):
            total += len(data)
    finally:
        os.close(fd)
    return total


def decode_file(path: str, chunk: int, version: int, stage: str,
                versions: tuple[int, ...] | None = None) -> int:
    """Samples decoded from the file: ``stage`` is ``frames``, ``messages`` or ``si``."""
    fd = os.open(path, os.O_RDONLY)
    decoder = StreamDecoder(versions=versions or version)
    n = 0
    try:
        while data := os.read(fd, chunk):
            payloads = decoder.feed(data)
            if stage == "frames":
                n += len(payloads) * BLOCK
                continue
            for p in payloads:
                msg = decode_device_message(p, version)
                if stage == "si":
                    CAL.volts(msg.u)
                    CAL.speed(msg.dcount)
                    CAL.amps(msg.current, msg.u)
                n += len(msg.u)
    finally:
        os.close(fd)
    return n


def decode_bytewise(stream: bytes) -> int:
    """Reference: COBS and CRC in pure Python, one byte at a time (v1)."""
    n, buf = 0, bytearray()
    for byte in stream:
        if byte:
            buf.append(byte)
            continue
        out, i = bytearray(), 0
        while i < len(buf):
            code = buf[i]
            out += buf[i + 1:i + code]
            i += code
            if code < 0xFF and i < len(buf):
                out.append(0)
        buf.clear()
        if len(out) >= 3 and binascii.crc_hqx(bytes(out[:-2]), 0) == out[-2] | out[-1] << 8:
            n += BLOCK
    return n


def best_of(repeat: int, fn, *args) -> tuple[float, int]:
    best, result = float("inf"), 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn(*args)
        best = min(best, time.perf_counter() - t0)
    return best, result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20_000, help="SAMPLES frames (32 each)")
    parser.add_argument("--repeat", type=int, default=5, help="runs per variant (best kept)")
    parser.add_argument("--no-write", action="store_true", help="do not update the docs")
    args = parser.parse_args(argv)

    n_samples = args.frames * BLOCK
    streams = {"v1": make_stream(args.frames, 1, False),
               "v2": make_stream(args.frames, 2, False),
               "v2 + current": make_stream(args.frames, 2, True)}
    paths = {}
    for name, stream in streams.items():
        with tempfile.NamedTemporaryFile(delete=False) as f:
            f.write(stream)
            paths[name] = f.name
    rows: list[tuple[str, str, float, int]] = []  # (stream, label, seconds, samples)
    try:
        for name, path in paths.items():
            version = 1 if name == "v1" else 2
            t_raw, got = best_of(args.repeat, read_raw, path, 4096)
            assert got == len(streams[name])
            rows.append((name, "os.read, 4 KiB chunks (floor)", t_raw, n_samples))
            variants = [("StreamDecoder, 4 KiB chunks → payloads", 4096, "frames", None),
                        ("StreamDecoder + decode_device_message → Samples", 4096, "messages",
                         None)]
            if name == "v2 + current":
                variants += [
                    ("… + SI units (V, rad/s, A)", 4096, "si", None),
                    ("handshake decoder (either CRC) → payloads", 4096, "frames", (1, 2)),
                    ("StreamDecoder, 64-byte chunks → payloads", 64, "frames", None)]
            for label, chunk, stage, versions in variants:
                t, got = best_of(args.repeat, decode_file, path, chunk, version, stage,
                                 versions)
                assert got == n_samples, (name, label, got)
                rows.append((name, label, t, n_samples))
        tenth = streams["v1"][: len(streams["v1"]) // 10]
        t, got = best_of(1, decode_bytewise, tenth)
        rows.append(("v1", "byte-at-a-time Python decoder (reference)", t, got))
    finally:
        for path in paths.values():
            os.unlink(path)

    table = ["| stream | variant | samples/s | MB/s | × saturated 1 Mbaud link |",
             "|---|---|---:|---:|---:|"]
    rate_of: dict[tuple[str, str], float] = {}
    for name, label, t, n in rows:
        rate = n / t
        rate_of[(name, label)] = rate
        frame_bytes = len(streams[name]) / args.frames
        link = 1_000_000 / 10 / (frame_bytes / BLOCK)  # 1 Mbaud 8N1, saturated
        mb = rate * frame_bytes / BLOCK / 1e6
        table.append(f"| {name} | {label} | {rate:,.0f} | {mb:,.1f} | {rate / link:,.0f} |")
    full = "StreamDecoder + decode_device_message → Samples"
    frames = "StreamDecoder, 4 KiB chunks → payloads"
    cur = rate_of[("v2 + current", full)]
    v1 = rate_of[("v1", full)]
    si = rate_of[("v2 + current", "… + SI units (V, rad/s, A)")]
    byte_rate = rate_of[("v1", "byte-at-a-time Python decoder (reference)")]
    summary = (f"v2 with the current column: {cur / 1e6:.2f} M samples/s decoded into Samples "
               f"(target {TARGET / 1e6:.0f} M: {'met' if cur >= TARGET else 'NOT met'}), "
               f"{si / 1e6:.2f} M samples/s in SI units; v2 + current / v1, both decoded in "
               f"this run: {cur / v1:.2f}; v1 framing alone "
               f"{rate_of[('v1', frames)] / 1e6:.2f} M, v2 + current "
               f"{rate_of[('v2 + current', frames)] / 1e6:.2f} M samples/s; chunked / "
               f"byte-at-a-time: {rate_of[('v1', frames)] / byte_rate:.0f}×")
    print("\n".join(table))
    print(summary)
    body = (
        f"`python benchmarks/bench_protocol.py`: {args.frames:,} SAMPLES frames of {BLOCK} "
        f"samples per stream, read from a file in chunks, best of {args.repeat}: protocol v1 "
        f"({len(streams['v1']) / args.frames:.0f} bytes a frame on the wire), v2 "
        f"({len(streams['v2']) / args.frames:.0f}) and v2 with the current column "
        f"({len(streams['v2 + current']) / args.frames:.0f}).\n\n" + "\n".join(table)
        + "\n\n" + summary + "\n\nThe decoder splits each chunk on 0x00 and hands every frame "
        "to the `cobs` package's C decoder and `binascii.crc_hqx`, so Python runs a few "
        "statements per frame, not per byte; SAMPLES become numpy views on the frame's rows. "
        "The current column costs bytes, not Python work."
    )
    if not args.no_write:
        update_section("protocol", "Serial protocol: stream decoder throughput", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
