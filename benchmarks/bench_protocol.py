"""Stream decoder throughput against a raw ``os.read`` of the same bytes.

``python benchmarks/bench_protocol.py [--frames N] [--repeat R]`` builds a stream of
SAMPLES frames (32 samples each, random values), writes it to a file, and measures side by
side, best of R runs:

- ``os.read`` of the file in 4 KiB chunks (the floor: what reading the bytes costs);
- :class:`StreamDecoder` on the same chunks (frames → CRC-checked payloads);
- the same plus :func:`decode_device_message` (payloads → ``Samples`` with numpy arrays);
- the decoder fed 64-byte chunks (what small pty reads look like);
- a byte-at-a-time Python decoder (the design the chunked one replaces), on a tenth of
  the stream.

It prints samples/s, the ratio to a saturated 1 Mbaud link, and writes the "protocol"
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

BLOCK = 32
FRAME_BYTES = 16 + 4 * BLOCK  # on the wire, delimiter included
LINK_SAMPLES_PER_S = 1_000_000 / 10 / (FRAME_BYTES / BLOCK)  # 1 Mbaud 8N1, saturated
TARGET = 2_000_000


def make_stream(n_frames: int, seed: int = 1) -> bytes:
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n_frames):
        u = rng.integers(-255, 256, BLOCK).astype(np.int16)
        dcount = rng.integers(-2000, 2000, BLOCK).astype(np.int16)
        frames.append(encode_message(Samples(1, i & 0xFFFF, (i * 3200) & 0xFFFFFFFF,
                                             (i * BLOCK) & 0xFFFF, u, dcount)))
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


def decode_file(path: str, chunk: int, messages: bool) -> int:
    fd = os.open(path, os.O_RDONLY)
    decoder = StreamDecoder()
    n = 0
    try:
        while data := os.read(fd, chunk):
            payloads = decoder.feed(data)
            if messages:
                for p in payloads:
                    n += len(decode_device_message(p).u)
            else:
                n += len(payloads) * BLOCK
    finally:
        os.close(fd)
    return n


def decode_bytewise(stream: bytes) -> int:
    """Reference: COBS and CRC in pure Python, one byte at a time."""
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

    stream = make_stream(args.frames)
    n_samples = args.frames * BLOCK
    with tempfile.NamedTemporaryFile(delete=False) as f:
        f.write(stream)
        path = f.name
    try:
        rows = []
        t_raw, got = best_of(args.repeat, read_raw, path, 4096)
        assert got == len(stream)
        rows.append(("os.read, 4 KiB chunks (floor)", t_raw, n_samples))
        for label, chunk, messages in [
            ("StreamDecoder, 4 KiB chunks → payloads", 4096, False),
            ("StreamDecoder + decode_device_message → Samples", 4096, True),
            ("StreamDecoder, 64-byte chunks → payloads", 64, False),
        ]:
            t, got = best_of(args.repeat, decode_file, path, chunk, messages)
            assert got == n_samples, (label, got)
            rows.append((label, t, n_samples))
        tenth = stream[: len(stream) // 10]
        t, got = best_of(1, decode_bytewise, tenth)
        rows.append(("byte-at-a-time Python decoder (reference)", t, got))
    finally:
        os.unlink(path)

    table = ["| variant | samples/s | MB/s | × saturated 1 Mbaud link | time / os.read |",
             "|---|---:|---:|---:|---:|"]
    rate_of = {}
    for label, t, n in rows:
        rate = n / t
        rate_of[label] = rate
        mb = rate * FRAME_BYTES / BLOCK / 1e6
        table.append(f"| {label} | {rate:,.0f} | {mb:,.1f} | {rate / LINK_SAMPLES_PER_S:,.0f} | "
                     f"{(1 / rate) / (1 / (n_samples / t_raw)):.1f} |")
    decoder_rate = rate_of["StreamDecoder, 4 KiB chunks → payloads"]
    full_rate = rate_of["StreamDecoder + decode_device_message → Samples"]
    byte_rate = rate_of["byte-at-a-time Python decoder (reference)"]
    summary = (f"decoder {decoder_rate / 1e6:.2f} M samples/s (target {TARGET / 1e6:.0f} M: "
               f"{'met' if decoder_rate >= TARGET else 'NOT met'}), with message decoding "
               f"{full_rate / 1e6:.2f} M samples/s; chunked / byte-at-a-time: "
               f"{decoder_rate / byte_rate:.0f}×")
    print("\n".join(table))
    print(summary)
    body = (
        f"`python benchmarks/bench_protocol.py`: {args.frames:,} SAMPLES frames of {BLOCK} "
        f"samples ({len(stream) / 1e6:.1f} MB, {FRAME_BYTES} bytes per frame on the wire), "
        f"read from a file in chunks, best of {args.repeat}. A saturated 1 Mbaud link "
        f"carries {LINK_SAMPLES_PER_S:,.0f} samples/s.\n\n" + "\n".join(table) + "\n\n"
        + summary + "\n\nThe decoder splits each chunk on 0x00 and hands every frame to the "
        "`cobs` package's C decoder and `binascii.crc_hqx`, so Python runs a few statements "
        "per frame, not per byte. Decoding SAMPLES into numpy arrays costs more than framing; "
        "both are far above what any serial link delivers."
    )
    if not args.no_write:
        update_section("protocol", "Serial protocol: stream decoder throughput", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
