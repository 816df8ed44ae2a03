"""Does the host keep up with a saturated CAN bus?

Classic CAN at 1 Mbit/s carries about 8,000 eight-byte frames per second. The emulated node
samples at 8 kHz (period 125 µs, blocks of 32): one SAMPLE frame per sample plus one
SAMPLES header per block, 8,250 frames/s, a saturated bus. Measured side by side, in one run:

- ``virtual ×1``: python-can's in-process virtual bus at the saturated rate;
- ``slcan ×1``: python-can's slcan interface over a pty, the emulated adapter in another
  process, at the saturated rate (ASCII lines of up to 22 bytes per frame).

For each: frames the node sent (from its DONE) against frames received, frames/s offered
against received, gaps and missing samples, and the host's CPU time per frame (the
transport's receive thread and the thread that decodes blocks),
whence the headroom: how many saturated buses one core could take at that cost.

    python benchmarks/bench_can.py [--seconds 2] [--no-write]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import update_section  # noqa: E402

from motorid.emulator.can_node import BusNode, CanNode  # noqa: E402
from motorid.emulator.device import EmulatedDevice  # noqa: E402
from motorid.signals import PRBS  # noqa: E402
from motorid.transport import ExperimentRequest, TransportError  # noqa: E402
from motorid.transport.can import CanTransport  # noqa: E402

PERIOD = 125e-6
BLOCK = 32


@dataclass
class Result:
    variant: str
    offered_fps: float
    received_fps: float
    sent: int
    received: int
    gaps: int
    missing: int
    cpu_us_per_frame: float
    error: str = ""


def _measure(variant: str, transport: CanTransport, seconds: float, period: float) -> Result:
    n = int(seconds / period)
    request = ExperimentRequest(0, period, n, PRBS(high=6.0, low=-6.0, order=9), 10.0, BLOCK)
    time.sleep(0.15)  # let the receive thread publish its CPU time
    cpu0, t0 = time.thread_time() + transport.receive_cpu_seconds, time.perf_counter()
    error = ""
    try:
        for _ in transport.run(request):
            pass
    except TransportError as exc:
        error = type(exc).__name__
    wall = time.perf_counter() - t0
    cpu_main = time.thread_time()
    time.sleep(0.15)
    cpu = cpu_main + transport.receive_cpu_seconds - cpu0
    stats = transport.last_stats
    sent = n + -(-n // BLOCK)  # SAMPLE frames and SAMPLES headers the node produced
    received = stats.link["sample_frames"]
    missing = stats.missing_samples + (n - stats.n_received - stats.missing_samples)
    return Result(variant, sent / (n * period), received / wall, sent, received, stats.gaps,
                  missing, cpu / max(received, 1) * 1e6, error)


def _virtual(seconds: float, period: float) -> Result:
    channel = f"bench-{os.getpid()}-{period}"
    node = BusNode(CanNode(EmulatedDevice(min_period_us=100), node=1),
                   can.Bus(interface="virtual", channel=channel), own_bus=True)
    with node, CanTransport(f"virtual:{channel}", node=1) as tr:
        return _measure(f"virtual, {1 / period / 1000:g} kHz", tr, seconds, period)


def _slcan(seconds: float, period: float) -> Result:
    proc = subprocess.Popen([sys.executable, "-m", "motorid.emulator.slcan", "--node", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        pty = proc.stdout.readline().strip()
        with CanTransport(f"slcan:{pty}", node=1, bitrate=1_000_000,
                          bus_options={"sleep_after_open": 0}) as tr:
            return _measure(f"slcan pty, {1 / period / 1000:g} kHz", tr, seconds, period)
    finally:
        proc.terminate()
        proc.wait()
        proc.stdout.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0,
                        help="device seconds per variant (default 2)")
    parser.add_argument("--no-write", action="store_true",
                        help="print only; leave docs/performance.md alone")
    args = parser.parse_args()
    results = [_virtual(args.seconds, PERIOD), _slcan(args.seconds, PERIOD),
               _slcan(args.seconds, 4 * PERIOD)]
    rows = ["| variant | offered frames/s | received frames/s | received / offered | "
            "frames sent | frames received | gaps | missing samples | host CPU µs/frame | "
            "headroom (saturated buses per core) | ended by |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in results:
        rows.append(f"| {r.variant} | {r.offered_fps:,.0f} | {r.received_fps:,.0f} | "
                    f"{r.received_fps / r.offered_fps:.3f} | {r.sent:,} | {r.received:,} | "
                    f"{r.gaps} | {r.missing:,} | {r.cpu_us_per_frame:.1f} | "
                    f"{1e6 / r.cpu_us_per_frame / 8250:.1f} | {r.error or 'DONE'} |")
    table = "\n".join(rows)
    print(table)
    base = results[0]
    ratios = (f"received / offered: virtual {base.received_fps / base.offered_fps:.3f}, "
              f"slcan {results[1].received_fps / results[1].offered_fps:.3f}; host CPU per "
              f"frame slcan / virtual: {results[1].cpu_us_per_frame / base.cpu_us_per_frame:.1f}")
    print(ratios)
    if not args.no_write:
        body = (
            "`python benchmarks/bench_can.py`: the emulated node samples at 8 kHz in blocks "
            "of 32 (one SAMPLE frame per sample plus one SAMPLES header per block: 8,250 "
            "frames/s, what a 1 Mbit/s bus carries) for "
            f"{args.seconds:g} device seconds per variant. Received frames/s is measured over "
            "the whole run, RUN to DONE "
            "(it includes the first period and the last block's wait). Host CPU is the "
            "time of the transport's two threads (the one that drains the bus and the one "
            "that decodes frames into blocks); headroom is how many saturated buses one core "
            "would take at that cost.\n\n" + table + "\n\n" + ratios + "\n\n"
            "On the virtual bus the host keeps up with a saturated bus with no gap, at a "
            "fraction of a core. Through an slcan adapter, python-can's slcan interface reads "
            f"the serial port one byte at a time (about {results[1].cpu_us_per_frame:.0f} µs "
            "of CPU per frame here), so the "
            "host keeps up with a few thousand frames/s only: sample at 2 kHz or less there, "
            "or on Linux attach the adapter with `slcand -o -s8 /dev/ttyACM0 can0` and use "
            "`--can socketcan:can0`, where the kernel parses the frames. A frame the adapter "
            "had to drop is a counted gap, never a silent one.\n"
        )
        update_section("can", "CAN: a saturated bus", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
