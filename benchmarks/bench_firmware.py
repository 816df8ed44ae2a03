"""Firmware on a simulated Uno: interrupt cost, CPU load, what each baud carries, and a soak.

Runs the real firmware ELF in ``firmware/sim``'s uno-sim harness (simavr, paced to the wall
clock) and drives it over its pty with motorid's host (protocol v2). For each variant (baud
rate, sample rate, block size, columns, open or closed loop, generated or host-streamed
values) it runs one experiment and records what simavr measured: cycles of the Timer1 sample
interrupt (its own: without the UART and encoder interrupts it lets in), of the encoder and
UART interrupts, the fraction of cycles the CPU was awake, the deepest stack, and the SAMPLES
blocks the device had to drop (DONE.tx_dropped). The sample interrupt is measured without and
with the current column, and in closed loop (the PI loop at the sample rate), side by side.

Usage::

    python benchmarks/bench_firmware.py             # the table (about a minute)
    python benchmarks/bench_firmware.py --soak 300  # 5 minutes through the firmware with
                                                    # the harness injecting line faults

The soak runs one continuous closed-loop-free experiment (PRBS, the current column) at 1 kHz
while the harness drops, duplicates and corrupts bytes both ways (seeded); at the end every
received sample is held against the truth (its duty from the excitation's definition, its
encoder count from the harness's tick log, its current code from the harness's conversions),
every lost block must be a counted gap, and memory and CPU are printed at the start and the
end. Needs gcc-avr, avr-libc, simavr, libsimavr-dev. Prints its figures (docs/performance.md
is the lead's to update).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from motorid.signals import PRBS, Square, Step, volts_to_duty
from motorid.speed_loop import SpeedLoopGains
from motorid.transport.base import ExperimentRequest
from motorid.transport.serial import SerialTransport

REPO = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("motorid_firmware_harness",
                                               REPO / "firmware" / "sim" / "harness.py")
harness = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = harness
_spec.loader.exec_module(harness)

F_CPU = 16_000_000
WIRE_BYTE_BITS = 10  # 8N1; the harness times its line (and simavr's UART) the same
GAINS = SpeedLoopGains(kp=64, ki=8, shift=6, runaway_samples=200, runaway_margin=100)


def uart_baud(baud: int) -> float:
    """The baud rate the firmware really sets: U2X, UBRR = round(F_CPU / 8 / baud) - 1."""
    ubrr = (F_CPU + 4 * baud) // (8 * baud) - 1
    return F_CPU / (8 * (ubrr + 1))


def bytes_per_sample(block: int, row: int = 4) -> float:
    """Encoded bytes per sample of a SAMPLES frame of ``block`` rows of ``row`` bytes."""
    payload = 17 + row * block
    return (payload + 2 + 1 + 1) / block  # CRC, one COBS code byte (< 254), delimiter


def run_variant(build, workdir: Path, v: dict, seconds: float) -> dict:
    """One experiment of variant ``v`` on a fresh harness; its figures."""
    dt = 1.0 / v["rate"]
    n = round(seconds * v["rate"])
    closed = v.get("mode") == "closed_loop"
    if v.get("stream"):
        omega = 40.0
        k = np.arange(n)
        source = iter(np.where((k // 250) % 2 == 0, omega, -omega / 2)) if closed else \
            iter(np.where((k // 25) % 2 == 0, 4.0, -3.0))
        excitation = None
    else:
        source = None
        excitation = Square(high=40.0, low=-20.0, half_period=v["rate"] // 4) if closed else \
            Step(amplitude=4.5, delay=0)
    request = ExperimentRequest(1, dt, n, excitation, 6.0, v["block"], current=v["current"],
                                mode=v.get("mode", "open_loop"),
                                controller=GAINS if closed else None, source=source)
    with harness.UnoSim(*build, workdir) as rig, SerialTransport(rig.port, v["baud"]) as tr:
        received = sum(len(b) for b in tr.run(request))
        stats = tr.last_stats
    return {**v, "n": n, "received": received, "stats": stats, **rig.stats}


VARIANTS = [
    dict(baud=1_000_000, rate=1000, block=32, current=False),
    dict(baud=1_000_000, rate=5000, block=32, current=False),
    dict(baud=1_000_000, rate=5000, block=32, current=True),
    dict(baud=1_000_000, rate=5000, block=8, current=True),
    dict(baud=1_000_000, rate=5000, block=21, current=True, mode="closed_loop"),  # host default
    dict(baud=1_000_000, rate=5000, block=16, current=True, mode="closed_loop"),
    dict(baud=1_000_000, rate=5000, block=16, current=True, mode="closed_loop", stream=True),
    dict(baud=1_000_000, rate=5000, block=16, current=True, stream=True),
    dict(baud=115_200, rate=1000, block=32, current=False),
    dict(baud=115_200, rate=2000, block=32, current=False),  # the host refuses above 90 %
]


def describe(v: dict) -> str:
    what = "closed loop" if v.get("mode") == "closed_loop" else "open loop"
    what += ", streamed" if v.get("stream") else ""
    cols = "u dcount" + (" current" if v["current"] else "") + \
        (" setpoint" if v.get("mode") == "closed_loop" else "")
    return f"{what} ({cols})"


def main_loop_cycles_per_byte(r: dict) -> float:
    """The main loop's cycles (awake, outside every interrupt) per byte on the link, both ways."""
    awake = r["cpu_busy"] * r["sim_s"] * F_CPU
    isr = sum(r[f"isr_{k}_count"] * r[f"isr_{k}_mean"] for k in ("sample", "encoder", "uart"))
    return (awake - isr) / (r["tx_bytes"] + r["rx_bytes"])


def framing_comparison(tmp: Path, asm_build) -> None:
    """The link's per-byte cost with the Uno's framing assembly and with core's C, side by side."""
    c_build = harness.build(tmp / "build-c-framing", 1_000_000, c_framing=True)
    print()
    print("| experiment at 1 Mbaud, 5 kHz | framing | main loop cycles per byte | UART "
          "interrupt cycles | CPU awake | blocks dropped |")
    print("|---|---|---:|---:|---:|---:|")
    for i, v in enumerate(VARIANTS[2:5:2]):
        for name, build in (("core/frame.c (C)", c_build), ("avr/frame_put.S", asm_build)):
            r = run_variant(build, tmp / f"framing-{i}-{len(name)}", v, seconds=1.0)
            s = r["stats"]
            print(f"| block {v['block']}, {describe(v)} | {name} | "
                  f"{main_loop_cycles_per_byte(r):.0f} | {r['isr_uart_mean']:.0f} | "
                  f"{100 * r['cpu_busy']:.1f} % | {s.tx_dropped} / {s.n_blocks} |", flush=True)


def table(tmp: Path) -> None:
    builds = {baud: harness.build(tmp / f"build-{baud}", baud) for baud in (1_000_000, 115_200)}
    size = harness.firmware_size(tmp / "build-1000000")
    rows = []
    for i, v in enumerate(VARIANTS):
        r = run_variant(builds[v["baud"]], tmp / f"run-{i}", v, seconds=1.0)
        rows.append(r)
        s = r["stats"]
        print(f"{v['baud']:>9} baud {v['rate']:>5} Hz block {v['block']:>2} {describe(v)}: "
              f"sample ISR {r['isr_sample_mean']:.0f} (max {r['isr_sample_max']}) cycles, CPU "
              f"awake {100 * r['cpu_busy']:.1f} %, dropped {s.tx_dropped}/{s.n_blocks}, "
              f"underruns {s.underruns}, received {r['received']}/{r['n']}", flush=True)
    print()
    print("| baud | rate | block | experiment | sample ISR cycles mean (max) | max, % of the "
          "period (budget 15 %) | encoder ISR | UART ISR | main loop cycles/byte | CPU awake | "
          "stack | blocks dropped | underruns | samples received |")
    print("|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        s = r["stats"]
        period = F_CPU / r["rate"]
        print(f"| {r['baud']:,} | {r['rate']:,} Hz | {r['block']} | {describe(r)} | "
              f"{r['isr_sample_mean']:.0f} ({r['isr_sample_max']}) | "
              f"{100 * r['isr_sample_max'] / period:.1f} % | {r['isr_encoder_mean']:.0f} | "
              f"{r['isr_uart_mean']:.0f} | {main_loop_cycles_per_byte(r):.0f} | "
              f"{100 * r['cpu_busy']:.1f} % | "
              f"{r['stack_bytes']} B | {s.tx_dropped} / {s.n_blocks} | {s.underruns} | "
              f"{r['received']:,} / {r['n']:,} |")
    by = {i: r for i, r in enumerate(rows)}
    plain, current, closed = by[1], by[2], by[4]
    budget = F_CPU / 5000 * 0.15
    print()
    print(f"flash {size['flash']:,} B of 8,192 (32,768 on the chip), static RAM {size['ram']:,} B "
          f"of 1,024 (2,048 on the chip); deepest stack "
          f"{max(r['stack_bytes'] for r in rows)} B")
    print(f"sample interrupt at 5 kHz, worst case: {plain['isr_sample_max']} cycles without the "
          f"current column, {current['isr_sample_max']} with it "
          f"(+{current['isr_sample_max'] - plain['isr_sample_max']}), "
          f"{closed['isr_sample_max']} in closed loop with current and setpoint, "
          f"{max(r['isr_sample_max'] for r in rows)} over every variant; budget 15 % of the "
          f"period = {budget:.0f} cycles")
    for rate in sorted({r["rate"] for r in rows}):
        worst = max(r["isr_sample_max"] for r in rows if r["rate"] == rate)
        period = F_CPU / rate
        print(f"  at {rate:,} Hz: worst sample interrupt {worst} cycles = "
              f"{100 * worst / period:.1f} % of the {period:,.0f}-cycle period, budget 15 % = "
              f"{0.15 * period:,.0f} cycles")
    framing_comparison(tmp, builds[1_000_000])
    print("sample rate a link carries at block 32 (4-byte rows): " + ", ".join(
        f"{baud:,} baud {uart_baud(baud) / WIRE_BYTE_BITS / bytes_per_sample(32):,.0f} Hz"
        for baud in (1_000_000, 115_200)))


# -- the soak -------------------------------------------------------------------------------

def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def soak(tmp: Path, seconds: float, rate: float, seed: int) -> int:
    """``seconds`` of a continuous experiment through line faults; 0 when nothing was wrong."""
    build = harness.build(tmp / "build-1000000", 1_000_000)
    size = harness.firmware_size(tmp / "build-1000000")
    dt = 0.001
    prbs = PRBS(high=4.0, low=-4.0, order=9, clock_period=3, seed=5)
    # faults from 1 s of simulated time (after the handshake and the RUN) to 2 s before the
    # end (the STOP and the DONE that end the run go through clean)
    faults = harness.LinkFaults(rate=rate, direction="both", seed=seed, from_s=1.0,
                                until_s=max(1.0, seconds - 1.0))
    request = ExperimentRequest(1, dt, None, prbs, 6.0, 20, current=True)
    rig = harness.UnoSim(*build, tmp / "soak", faults=faults, trace=True, log_current=True,
                         status_every_s=10.0)
    k_all, u_all, y_all, i_all, t_all = [], [], [], [], []
    cpu0 = time.process_time()
    with rig, SerialTransport(rig.port) as tr:
        info = tr.info
        print(f"soak: {seconds:g} s at {1 / dt:g} Hz, byte faults {rate:g} each way (seed "
              f"{seed}), firmware flash {size['flash']} B, static RAM {size['ram']} B")
        print(f"start: host RSS {_rss_mb():.0f} MB", flush=True)
        start = time.monotonic()
        next_report = start + 60
        for block in tr.run(request):
            k_all.append(np.arange(block.k0, block.k0 + len(block)))
            for lst, col in ((u_all, block.u), (y_all, block.y), (i_all, block.i),
                             (t_all, block.t)):
                lst.append(col)
            now = time.monotonic()
            if now >= next_report:
                st = rig.status()
                last = st[-1] if st else {"cpu": float("nan"), "stack": -1}
                print(f"  {now - start:5.0f} s: {sum(map(len, k_all)):,} samples, device CPU "
                      f"{100 * last['cpu']:.1f} %, stack {last['stack']} B, host RSS "
                      f"{_rss_mb():.0f} MB", flush=True)
                next_report += 60
            if now - start >= seconds:
                break
        stats = tr.last_stats
        status = rig.status()
    wall = time.monotonic() - start
    host_cpu = time.process_time() - cpu0
    hs = rig.stats
    k = np.concatenate(k_all)
    u = np.rint(np.concatenate(u_all) * info.pwm_max / info.supply_voltage).astype(np.int64)
    dcount = np.rint(np.concatenate(y_all) * info.encoder_cpr * dt / (2 * math.pi)).astype(
        np.int64)
    t_us = np.rint(np.concatenate(t_all) * 1e6).astype(np.int64)
    sensor = harness.SENSOR
    code = np.rint((np.concatenate(i_all) * sensor.mv_per_a + sensor.zero_mv) * 1024
                   / sensor.ref_mv - 0.5).astype(np.int64)
    # the truth: the duty by the excitation's definition, the counts at the harness's ticks,
    # the codes of its conversions
    n = int(k[-1]) + 1
    want_u = prbs.device_values(0, n, lambda v: volts_to_duty(v, info.supply_voltage,
                                                              info.pwm_max))[k]
    ticks = rig.ticks()
    conv = rig.conversions()
    conv_us = np.array([c.sim_us for c in conv])
    conv_code = np.array([c.code for c in conv])
    # sim time of the device's sample instants: the tick nearest t + offset, where the offset
    # makes the first received sample's tick and conversion line up (the device clock and
    # simulated time differ by a constant)
    offsets = ticks[:, 0] - t_us[0]
    best = None
    for off in offsets[(offsets > -10_000_000) & (offsets < 10_000_000)]:
        for part in (slice(0, 200), slice(None)):  # a quick look first, then every sample
            j = np.searchsorted(ticks[:, 0], t_us[part] + off - 8)
            if j[-1] >= len(ticks) or np.any(np.abs(ticks[j, 0] - (t_us[part] + off)) > 8):
                break
        else:
            best = (off, j)
            break
    wrong = {}
    if best is None:
        wrong["timing"] = len(k)
    else:
        off, j = best
        count = ticks[:, 1]
        # dcount of sample k: counts between its tick and the one before (the previous tick
        # is the experiment's sample k - 1, or the last idle tick before sample 0)
        want_d = count[j] - count[j - 1]
        c = np.clip(np.searchsorted(conv_us, ticks[j, 0]), 0, len(conv_us) - 1)
        wrong["dcount"] = int(np.count_nonzero(want_d != dcount))
        wrong["current"] = int(np.count_nonzero(conv_code[c] != code))
    wrong["duty"] = int(np.count_nonzero(want_u != u))
    missing = n - len(k)
    print(f"end: {wall:.0f} s, {len(k):,} samples received of {n:,} sent, "
          f"{stats.gaps} gaps ({stats.missing_samples} samples), host RSS {_rss_mb():.0f} MB, "
          f"host CPU {100 * host_cpu / wall:.0f} % of a core, harness CPU "
          f"{100 * hs.get('host_cpu_s', float('nan')) / hs['wall_s']:.0f} %")
    if status:
        print(f"device: CPU awake {100 * status[0]['cpu']:.1f} % (first 10 s) .. "
              f"{100 * status[-1]['cpu']:.1f} % (last 10 s), whole run "
              f"{100 * hs['cpu_busy']:.1f} %; stack {status[0]['stack']} B .. "
              f"{hs['stack_bytes']} B deepest; static RAM {size['ram']} B")
    print(f"faults made: rx drop {hs['rx_drop']}, duplicate {hs['rx_duplicate']}, corrupt "
          f"{hs['rx_corrupt']}; tx drop {hs['tx_drop']}, duplicate {hs['tx_duplicate']}, "
          f"corrupt {hs['tx_corrupt']}")
    print(f"host link counters: {stats.link}; device counters: rx_overflows "
          f"{stats.rx_overflows}, tx_dropped {stats.tx_dropped}, overruns {stats.overruns}")
    print(f"samples wrong: {wrong}")
    tx_faults = hs["tx_drop"] + hs["tx_duplicate"] + hs["tx_corrupt"]
    bad_frames = sum(stats.link.get(name, 0) for name in ("crc_errors", "cobs_errors",
                                                          "oversize", "bad_messages"))
    problems = []
    if any(wrong.values()):
        problems.append(f"wrong samples {wrong}")
    if stats.missing_samples != missing or stats.duplicate_samples:
        problems.append(f"{missing} samples missing but {stats.missing_samples} counted in "
                        f"gaps ({stats.duplicate_samples} duplicates)")
    if tx_faults and not bad_frames:
        problems.append(f"{tx_faults} bytes damaged on the way to the host, no bad frame "
                        "counted")
    if stats.gaps > 2 * tx_faults or (missing and not tx_faults):
        problems.append(f"{stats.gaps} gaps for {tx_faults} damaged bytes")
    print("soak: " + ("every corrupted frame counted, every lost block a gap, no sample wrong"
                      if not problems else "FAILED: " + "; ".join(problems)))
    return 1 if problems else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--soak", type=float, metavar="SECONDS",
                        help="run the soak for this long instead of the table")
    parser.add_argument("--fault-rate", type=float, default=2e-4,
                        help="soak: probability that the harness drops, duplicates or "
                             "corrupts a byte, each way (default 2e-4)")
    parser.add_argument("--seed", type=int, default=1, help="soak: the faults' seed")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.soak:
            return soak(Path(tmp), args.soak, args.fault_rate, args.seed)
        table(Path(tmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
