"""Firmware on a simulated Uno: interrupt cost, CPU load and the sample rate each baud carries.

Runs the real firmware ELF in ``firmware/sim``'s uno-sim harness (simavr, paced to the wall
clock) and drives it over its pty with motorid's codec. For each variant (baud rate, sample
rate, block size) it runs one step experiment and records what simavr measured: cycles of
the Timer1 sample interrupt (entry to reti) and of the encoder interrupts, the fraction of
cycles the CPU was awake, and the SAMPLES blocks the device had to drop (DONE.tx_dropped).
The rates just under and over each baud rate's limit are run side by side, so the table
shows where streaming stops being lossless.

Usage: ``python benchmarks/bench_firmware.py`` (needs gcc-avr, avr-libc, simavr,
libsimavr-dev; takes about half a minute). Rewrites the "firmware" section of
docs/performance.md.
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import update_section  # noqa: E402

from motorid.protocol.messages import (  # noqa: E402
    Ack,
    Done,
    ExcitationKind,
    Heartbeat,
    Hello,
    Info,
    Run,
    Samples,
)

REPO = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("motorid_firmware_harness",
                                               REPO / "firmware" / "sim" / "harness.py")
harness = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = harness
_spec.loader.exec_module(harness)

F_CPU = 16_000_000
SIM_BYTE_BITS = 11  # simavr 1.6 times a byte as 11 bits (start, 8 data, parity, stop)
WIRE_BYTE_BITS = 10  # 8N1 on a real UART


def uart_baud(baud: int) -> float:
    """The baud rate the firmware really sets: U2X, UBRR = round(F_CPU / 8 / baud) - 1."""
    ubrr = (F_CPU + 4 * baud) // (8 * baud) - 1
    return F_CPU / (8 * (ubrr + 1))


def bytes_per_sample(block: int) -> float:
    """Encoded bytes per sample of a SAMPLES frame of ``block`` samples (COBS, CRC, 0x00)."""
    payload = 12 + 4 * block
    return (payload + 2 + 1 + 1) / block  # CRC, one COBS code byte (< 254), delimiter


def run_variant(build, workdir: Path, rate_hz: int, block: int, seconds: float) -> dict:
    period_us = round(1e6 / rate_hz)
    n = round(seconds * rate_hz)
    with harness.UnoSim(*build, workdir) as rig, harness.DeviceLink(rig.port) as link:
        link.send(Hello())
        link.expect(Info)
        link.send(Run(experiment_id=1, sample_period_us=period_us, n_samples=n, block_size=block,
                      limit_duty=256, host_timeout_ms=0, kind=ExcitationKind.STEP, delay=0,
                      level=96))
        link.expect(Ack)
        received, done = 0, None
        next_beat = time.monotonic() + 0.1
        deadline = time.monotonic() + seconds + 5
        while done is None and time.monotonic() < deadline:
            if time.monotonic() >= next_beat:
                link.send(Heartbeat())
                next_beat += 0.1
            msg = link.receive(0.02)
            if isinstance(msg, Samples):
                received += len(msg.u)
            elif isinstance(msg, Done):
                done = msg
    stats = rig.stats
    if done is None:
        raise RuntimeError(f"no DONE at {rate_hz} Hz, block {block}")
    return {"rate": rate_hz, "block": block, "n": n, "received": received, "done": done,
            **stats}


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        builds = {baud: harness.build(tmp / f"build-{baud}", baud)
                  for baud in (1_000_000, 115_200)}
        size = harness.firmware_size(tmp / "build-1000000")
        variants = [
            (1_000_000, 1000, 32), (1_000_000, 5000, 32), (1_000_000, 5000, 8),
            (115_200, 1000, 32), (115_200, 2000, 32), (115_200, 2500, 32), (115_200, 5000, 32),
        ]
        rows = []
        for i, (baud, rate, block) in enumerate(variants):
            r = run_variant(builds[baud], tmp / f"run-{i}", rate, block, seconds=1.0)
            r["baud"] = baud
            rows.append(r)
            d = r["done"]
            print(f"{baud:>9} baud {rate:>5} Hz block {block:>2}: sample ISR "
                  f"{r['isr_sample_mean']:.0f} (max {r['isr_sample_max']}) cycles, encoder ISR "
                  f"{r['isr_encoder_mean']:.0f}, CPU awake {100 * r['cpu_busy']:.1f} %, "
                  f"dropped {d.tx_dropped}/{d.n_blocks} blocks, received {r['received']}/{r['n']}")

    lines = ["| baud | rate | block | sample ISR cycles mean (max) | encoder ISR | UART ISR | "
             "CPU awake: all (ISRs + main loop) | blocks dropped | samples received | "
             "harness host CPU |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        d = r["done"]
        isr = sum(r[f"isr_{k}_count"] * r[f"isr_{k}_mean"] for k in ("sample", "encoder", "uart"))
        isr_share = isr / (r["sim_s"] * F_CPU)
        lines.append(f"| {r['baud']:,} | {r['rate']:,} Hz | {r['block']} | "
                     f"{r['isr_sample_mean']:.0f} ({r['isr_sample_max']}) | "
                     f"{r['isr_encoder_mean']:.0f} | {r['isr_uart_mean']:.0f} | "
                     f"{100 * r['cpu_busy']:.1f} % ({100 * isr_share:.1f} + "
                     f"{100 * (r['cpu_busy'] - isr_share):.1f}) | "
                     f"{d.tx_dropped} / {d.n_blocks} | {r['received']:,} / {r['n']:,} | "
                     f"{100 * r['host_cpu_s'] / r['wall_s']:.0f} % |")
    by = {(r["baud"], r["rate"], r["block"]): r for r in rows}
    busy_5k = by[(1_000_000, 5000, 32)]["cpu_busy"]
    busy_1k = by[(1_000_000, 1000, 32)]["cpu_busy"]
    isr_max = max(r["isr_sample_max"] for r in rows)
    limits = ["| baud | link limit at block 32, simavr (11-bit bytes) | on a real UART (10-bit) |",
              "|---:|---:|---:|"]
    for baud in (1_000_000, 115_200):
        real = uart_baud(baud)
        sim_rate = real / SIM_BYTE_BITS / bytes_per_sample(32)
        wire_rate = real / WIRE_BYTE_BITS / bytes_per_sample(32)
        limits.append(f"| {baud:,} | {sim_rate:,.0f} Hz | {wire_rate:,.0f} Hz |")
    body = "\n".join([
        "`python benchmarks/bench_firmware.py`: the firmware ELF (flash "
        f"{size['flash']:,} B of 32,768, RAM {size['ram']:,} B of 2,048) on a simulated "
        "ATmega328P at 16 MHz in simavr 1.6, driving the harness's motor (a step of "
        "duty 96/256 = 4.5 V, about 90 rad/s, 17,000 encoder counts/s), one 1-second "
        "experiment per variant (the harness runs about 0.3 s more, idle, around it: CPU "
        "awake is over the whole run). Interrupt costs are simavr's cycle counts from vector "
        "to reti; the main loop packs sample blocks (CRC and COBS byte by byte) and sleeps "
        "otherwise. Harness host CPU is uno-sim's own CPU time over its wall time, in % of "
        "one core of this machine.",
        "",
        *lines,
        "",
        f"CPU awake at 5 kHz / CPU awake at 1 kHz (1 Mbaud, block 32): "
        f"{busy_5k / busy_1k:.2f}; longest sample interrupt {isr_max} cycles = "
        f"{isr_max / 16:.1f} µs, {100 * isr_max / (F_CPU / 5000):.1f} % of the 200 µs period at "
        "5 kHz.",
        "",
        "Sample rate the link carries (bytes per sample "
        f"{bytes_per_sample(32):.2f} at block 32, {bytes_per_sample(8):.2f} at block 8):",
        "",
        *limits,
        "",
        "The device's own limit is 5 kHz (min_period_us 200). At 1 Mbaud every rate up to "
        "that streams without a drop; at 115,200 baud the table brackets the limit, and "
        "above it the device drops whole SAMPLES blocks and counts them in DONE.tx_dropped "
        "(the host reports them as gaps); the serial transport refuses such a request up "
        "front.",
    ])
    update_section("firmware", "Firmware on the Uno (simavr)", body)
    print(body)


if __name__ == "__main__":
    main()
