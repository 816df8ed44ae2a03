"""Does the host keep up with a saturated CAN bus, through an slcan adapter too?

Classic CAN at 1 Mbit/s carries about 8,000 eight-byte frames per second. The emulated node
samples at 8 kHz (period 125 µs, blocks of 32): one SAMPLE frame per sample plus one
SAMPLES header per block, 8,250 frames/s, a saturated bus. Measured side by side, in one run:

- ``virtual``: python-can's in-process virtual bus (no serial link at all: the reference);
- ``slcan, motorid reader``: ``motorid emulate --slcan`` in another process, an emulated
  slcan adapter on a pty (ASCII lines of 22 bytes per frame), read by
  :class:`motorid.transport.slcan.SlcanBus`, what ``--can slcan:PORT`` uses;
- ``slcan, python-can reader``: the same adapter read by python-can's stock slcan
  interface (``slcan_reader: python-can``), at the saturated rate and at a quarter of it.

For each: frames the node sent against frames received, frames/s offered against received
(RUN to DONE), gaps and missing samples, and CPU per frame received: the transport's
receive thread (the one that reads the adapter and parses its lines, the target is ≤ 30 µs),
the host in all (that thread and the one that rebuilds blocks), and the emulated adapter's
process. Headroom: how many saturated buses one core could read at the receive thread's cost.

    python benchmarks/bench_can.py [--seconds 5] [--no-write]
"""

from __future__ import annotations

import argparse
import os
import re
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
SATURATED = 8250
_TICKS = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICKS


@dataclass
class Result:
    variant: str
    offered_fps: float
    received_fps: float
    sent: int
    received: int
    gaps: int
    missing: int
    rx_us: float
    host_us: float
    emulator_us: float | None
    error: str = ""
    adapter_dropped: int | None = None


def _measure(variant: str, transport: CanTransport, seconds: float, period: float,
             emulator_pid: int | None = None) -> Result:
    n = int(seconds / period)
    request = ExperimentRequest(0, period, n, PRBS(high=6.0, low=-6.0, order=9), 10.0, BLOCK)
    time.sleep(0.15)  # let the receive thread publish its CPU time
    rx0, main0 = transport.receive_cpu_seconds, time.thread_time()
    emu0 = cpu_seconds(emulator_pid) if emulator_pid else 0.0
    t0 = time.perf_counter()
    error = ""
    try:
        for _ in transport.run(request):
            pass
    except TransportError as exc:
        error = type(exc).__name__
    wall = time.perf_counter() - t0
    main = time.thread_time() - main0
    time.sleep(0.15)
    rx = transport.receive_cpu_seconds - rx0
    emu = cpu_seconds(emulator_pid) - emu0 if emulator_pid else None
    stats = transport.last_stats
    sent = n + -(-n // BLOCK)  # SAMPLE frames and SAMPLES headers the node produced
    received = max(stats.link["sample_frames"], 1)
    missing = stats.missing_samples + (n - stats.n_received - stats.missing_samples)
    return Result(variant, sent / (n * period), stats.link["sample_frames"] / wall, sent,
                  stats.link["sample_frames"], stats.gaps, missing, rx / received * 1e6,
                  (rx + main) / received * 1e6,
                  None if emu is None else emu / received * 1e6, error)


def _virtual(seconds: float, period: float) -> Result:
    channel = f"bench-{os.getpid()}-{period}"
    node = BusNode(CanNode(EmulatedDevice(min_period_us=100), node=1),
                   can.Bus(interface="virtual", channel=channel), own_bus=True)
    with node, CanTransport(f"virtual:{channel}", node=1) as tr:
        return _measure(f"virtual, {1 / period / 1000:g} kHz", tr, seconds, period)


def _slcan(seconds: float, period: float, reader: str) -> Result:
    proc = subprocess.Popen([sys.executable, "-m", "motorid", "emulate", "--slcan",
                             "--node", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        pty = proc.stdout.readline().strip()
        with CanTransport(f"slcan:{pty}", node=1, bitrate=1_000_000,
                          bus_options={"sleep_after_open": 0, "slcan_reader": reader}) as tr:
            result = _measure(f"slcan, {reader} reader, {1 / period / 1000:g} kHz", tr,
                              seconds, period, proc.pid)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
    # the emulated adapter's own count of the frames it dropped for want of a reader
    dropped = re.search(r"(\d+) of them dropped", err)
    result.adapter_dropped = int(dropped.group(1)) if dropped else None
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0,
                        help="device seconds per variant (default 5, at most 8)")
    parser.add_argument("--no-write", action="store_true",
                        help="print only; leave docs/performance.md alone")
    args = parser.parse_args()
    seconds = min(args.seconds, 65535 * PERIOD)
    results = [_virtual(seconds, PERIOD), _slcan(seconds, PERIOD, "motorid"),
               _slcan(seconds, PERIOD, "python-can"), _slcan(seconds, 4 * PERIOD, "python-can")]
    rows = ["| variant | offered frames/s | received frames/s | received / offered | "
            "frames sent | frames received | gaps | missing samples | receive thread CPU "
            "µs/frame | host CPU µs/frame | emulator CPU µs/frame | frames the adapter "
            "dropped (host too slow) | headroom (saturated buses per core) | ended by |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in results:
        emu = "" if r.emulator_us is None else f"{r.emulator_us:.1f}"
        dropped = "" if r.adapter_dropped is None else f"{r.adapter_dropped:,}"
        rows.append(f"| {r.variant} | {r.offered_fps:,.0f} | {r.received_fps:,.0f} | "
                    f"{r.received_fps / r.offered_fps:.3f} | {r.sent:,} | {r.received:,} | "
                    f"{r.gaps} | {r.missing:,} | {r.rx_us:.1f} | {r.host_us:.1f} | {emu} | "
                    f"{dropped} | {1e6 / r.rx_us / SATURATED:.1f} | {r.error or 'DONE'} |")
    table = "\n".join(rows)
    print(table)
    virtual, ours, stock, stock_slow = results
    ratios = (f"frames received / sent at 8 kHz: motorid reader {ours.received / ours.sent:.3f}, "
              f"python-can reader {stock.received / stock.sent:.3f}; receive thread CPU per "
              f"frame, python-can / motorid: {stock.rx_us / ours.rx_us:.1f} "
              f"(motorid / virtual bus: {ours.rx_us / virtual.rx_us:.2f})")
    print(ratios)
    met = ours.received_fps >= 8000 and ours.gaps == 0 and ours.rx_us <= 30
    verdict = (f"target {'met' if met else 'NOT met'}: through motorid emulate --slcan, "
               f"{ours.received_fps:,.0f} frames/s received (≥ 8,000), {ours.gaps} gaps (0), "
               f"{ours.rx_us:.1f} µs of receive-thread CPU per frame (≤ 30)")
    print(verdict)
    if not args.no_write:
        body = (
            "`python benchmarks/bench_can.py`: the emulated node samples at 8 kHz in blocks "
            "of 32 (one SAMPLE frame per sample plus one SAMPLES header per block: 8,250 "
            f"frames/s, what a 1 Mbit/s bus carries) for {seconds:g} device seconds per "
            "variant. On slcan, `motorid emulate --slcan` runs in another process and serves "
            "an emulated adapter on a pty (22 bytes per frame); the host reads it with "
            "motorid's slcan reader (`--can slcan:PORT`) or, for comparison, python-can's "
            "own (`CAN_CONFIG='{\"slcan_reader\": \"python-can\"}'`). Received frames/s is "
            "measured RUN to DONE (it includes the first period and the last block's wait). "
            "CPU per frame received: the transport's receive thread (reads the interface, "
            "parses its lines), the host in all (that thread and the one that rebuilds "
            "blocks), and the emulator's process; headroom is how many saturated buses one "
            "core would read at the receive thread's cost.\n\n" + table + "\n\n" + ratios
            + "\n\n" + verdict + ".\n\n"
            "python-can's slcan interface reads the port one byte at a time, so it keeps up "
            "with a couple of thousand frames/s only; motorid's reader takes what the port "
            "holds in one read and parses every line of it at once, and keeps up with a "
            "saturated bus at a cost close to the virtual bus's. A frame an adapter has to "
            "drop (its transmit buffer full) is a counted gap, never a silent one.\n"
        )
        update_section("can", "CAN: a saturated bus", body)
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
