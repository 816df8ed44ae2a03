"""The serial path at full rate: the emulator streaming over a pty to SerialTransport.

``python benchmarks/bench_serial.py [--seconds 60] [--other-seconds 15]`` starts
``motorid emulate --serial`` in a subprocess and runs, side by side in one run:

- 10 kHz, blocks of 32, for ``--seconds`` (the target: 0 gaps);
- 10 kHz, blocks of 32 with the current column (protocol v2's 6-byte rows), for
  ``--other-seconds``;
- 10 kHz, blocks of 8 (four times the frames), for ``--other-seconds``;
- 1 kHz, blocks of 32, for ``--other-seconds``.

Each is a series of PRBS experiments of at most 50,000 samples back to back. It counts
gaps and link errors, and measures the host's CPU share (this process: reader thread,
heartbeat thread and the loop consuming blocks) and the emulator's, as a fraction of one
core. It prints the table and writes the "serial" section of ``docs/performance.md``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import update_section  # noqa: E402

from motorid.signals import PRBS  # noqa: E402
from motorid.transport import ExperimentRequest  # noqa: E402
from motorid.transport.serial import SerialTransport  # noqa: E402

EXCITATION = PRBS(high=9.0, low=3.0, order=7, clock_period=10)
_TICKS = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICKS


def run_variant(port: str, emulator_pid: int, rate: float, block: int, seconds: float,
                first_id: int, current: bool = False) -> dict:
    period = 1.0 / rate
    total = round(seconds * rate)
    per_exp = min(50_000, total)
    stats = dict(samples=0, gaps=0, missing=0, blocks=0, link_errors=0, garbage=0,
                 experiments=0, overruns=0, tx_dropped=0)
    with SerialTransport(port) as tr:
        host0, emu0, wall0 = time.process_time(), cpu_seconds(emulator_pid), time.monotonic()
        left, exp_id = total, first_id
        while left > 0:
            n = min(per_exp, left)
            request = ExperimentRequest(exp_id, period, n, EXCITATION, 10.0, block_size=block,
                                        current=current)
            for b in tr.run(request):
                stats["samples"] += len(b)
            s = tr.last_stats
            stats["gaps"] += s.gaps
            stats["missing"] += s.missing_samples
            stats["blocks"] += s.n_blocks
            stats["overruns"] += s.overruns
            stats["tx_dropped"] += s.tx_dropped
            stats["link_errors"] += (s.link.get("crc_errors", 0) + s.link.get("cobs_errors", 0)
                                     + s.link.get("oversize", 0))
            stats["experiments"] += 1
            left -= n
            exp_id += 1
        wall = time.monotonic() - wall0
        stats["host_cpu"] = (time.process_time() - host0) / wall
        stats["emulator_cpu"] = (cpu_seconds(emulator_pid) - emu0) / wall
    stats.update(wall=wall, rate=rate, block=block, planned=total, current=current)
    return stats


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0,
                        help="duration of the 10 kHz / 32 run (default 60)")
    parser.add_argument("--other-seconds", type=float, default=15.0,
                        help="duration of each comparison run (default 15)")
    parser.add_argument("--no-write", action="store_true", help="do not update the docs")
    args = parser.parse_args(argv)

    emulator = subprocess.Popen([sys.executable, "-m", "motorid.emulator.cli", "--serial"],
                                stdout=subprocess.PIPE, text=True)
    try:
        port = emulator.stdout.readline().strip()
        variants = [(10_000, 32, args.seconds, False), (10_000, 32, args.other_seconds, True),
                    (10_000, 8, args.other_seconds, False), (1_000, 32, args.other_seconds,
                                                             False)]
        results = []
        for i, (rate, block, seconds, current) in enumerate(variants):
            r = run_variant(port, emulator.pid, rate, block, seconds, first_id=100 * i,
                            current=current)
            results.append(r)
            print(f"{rate / 1000:g} kHz, block {block}{' + current' if current else ''}: "
                  f"{r['samples']:,} of {r['planned']:,} "
                  f"samples, {r['gaps']} gaps, host CPU {100 * r['host_cpu']:.1f} %, "
                  f"emulator CPU {100 * r['emulator_cpu']:.1f} %", flush=True)
    finally:
        emulator.terminate()
        emulator.wait(timeout=10)

    table = ["| variant | duration s | samples received / planned | gaps | missing samples | "
             "link errors | host CPU (one core) | host CPU µs/sample | emulator CPU |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        us = r["host_cpu"] * r["wall"] / max(r["samples"], 1) * 1e6
        table.append(
            f"| {r['rate'] / 1000:g} kHz, blocks of {r['block']}"
            f"{' with the current' if r['current'] else ''} | {r['wall']:.1f} | "
            f"{r['samples']:,} / {r['planned']:,} | {r['gaps']} | {r['missing']} | "
            f"{r['link_errors']} | {100 * r['host_cpu']:.1f} % | {us:.2f} | "
            f"{100 * r['emulator_cpu']:.1f} % |")
    main_r, with_current, small, slow = results
    ratios = (f"host CPU, 10 kHz with the current / without: "
              f"{with_current['host_cpu'] / main_r['host_cpu']:.2f}; blocks of 8 / blocks of "
              f"32: {small['host_cpu'] / main_r['host_cpu']:.2f}; 10 kHz / 1 kHz (blocks of "
              f"32): {main_r['host_cpu'] / slow['host_cpu']:.2f}")
    print("\n".join(table))
    print(ratios)
    gaps = main_r["gaps"] + with_current["gaps"]
    verdict = ("0 gaps at 10 kHz, with and without the current: target met" if gaps == 0
               else f"{gaps} gaps at 10 kHz: target NOT met")
    body = (
        "`python benchmarks/bench_serial.py`: `motorid emulate --serial` in a subprocess "
        "streams PRBS experiments (≤ 50,000 samples each, back to back) over a pseudo-terminal "
        "to `SerialTransport` in this process, paced to the emulator's clock. Host CPU is this "
        "process's CPU time (reader thread, heartbeats, the loop taking blocks) over wall "
        "time; the emulator's is read from /proc. The machine is shared, so CPU shares are "
        "upper bounds.\n\n" + "\n".join(table) + f"\n\n{verdict}; {ratios}.\n\n"
        "The host cost is per frame more than per sample: 32-sample blocks (the firmware's "
        "largest) keep a 10 kHz stream at a small share of one core."
    )
    if not args.no_write:
        update_section("serial", "Serial: the emulator at 10 kHz over a pty", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
