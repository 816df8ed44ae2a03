"""The soak through the firmware: ``bench_soak.py --firmware``.

The real firmware ELF runs in ``firmware/sim``'s uno-sim harness (simavr), whose link drops,
duplicates and corrupts each byte the device sends with probability R (seeded, every fault
logged with its simulated time). PRBS experiments stream back to back to ``SerialTransport``
in this process, and every sample received is checked against what the firmware must have
sent:

- **u, bit for bit**: the duty of sample k is the excitation's (``PRBS.duty``), which the
  firmware generates itself from the request;
- **the device clock, exactly**: sample k of a block is at ``t0 + k * period``;
- **y, against the harness's encoder**: the harness logs its encoder count at every entry
  of the sample interrupt (``--trace``); y[k] is the count between two entries, up to one
  count where an edge falls between the entry and the firmware's read of its counter;
- **every lost block is a gap, and every gap has a cause**: each SAMPLES block the host
  misses has a logged byte fault while it (or the frame just before it, whose delimiter it
  may have lost) was on the wire; the samples missing are the samples of those blocks;
- **every corrupted frame is counted**: the frames the host discarded beside the faults the
  harness made.

The harness runs simavr paced to the wall clock; on a loaded machine it falls behind and
skips the lag (its ``time`` line: simulated and wall seconds), which the run reports.
"""

from __future__ import annotations

import importlib.util
import os
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from motorid.transport import ExperimentRequest, TransportError
from motorid.transport.serial import SerialTransport

REPO = Path(__file__).resolve().parents[1]
_SPEC = importlib.util.spec_from_file_location("motorid_firmware_harness",
                                               REPO / "firmware" / "sim" / "harness.py")
harness = importlib.util.module_from_spec(_SPEC)
sys.modules[_SPEC.name] = harness
_SPEC.loader.exec_module(harness)

JITTER_US = 40  # interrupt latency (nested UART and encoder interrupts): a sample-interrupt
# entry is within this of its period, a fifth of the shortest (200 µs): the match is unique


@dataclass
class FirmwareTotals:
    experiments: int = 0
    planned: int = 0
    received: int = 0
    missing: int = 0
    gaps: int = 0
    blocks_lost: int = 0
    blocks_explained: int = 0
    blocks_faulted: int = 0
    host_discarded: int = 0
    tx_faults: int = 0
    u_wrong: int = 0
    t_wrong: int = 0
    y_wrong: int = 0
    y_exact: int = 0
    unaligned: int = 0
    unaccounted: int = 0
    unexplained_errors: int = 0
    aborted: int = 0
    aborted_samples: int = 0
    errors: dict[str, int] = field(default_factory=dict)


class HarnessLog:
    """Reads the harness log as it grows: sample-interrupt ticks and TX byte faults."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0
        self.tail = b""
        self.ticks: list[tuple[int, int]] = []
        self.faults: list[int] = []

    def read(self) -> None:
        """Take in the lines written since the last call."""
        with open(self.path, "rb") as f:
            f.seek(self.offset)
            data = self.tail + f.read()
        self.offset += len(data) - len(self.tail)
        lines = data.split(b"\n")
        self.tail = lines.pop()
        for line in lines:
            if line.startswith(b"tick "):
                _, us, count = line.split()
                self.ticks.append((int(us), int(count)))
            elif line.startswith(b"fault ") and line.split()[2] == b"tx":
                self.faults.append(int(line.split()[1]))

    def take(self) -> tuple[np.ndarray, np.ndarray]:
        """The ticks ``(sim_us, count)`` and TX fault times read so far, then forgets them
        (the last tick stays: the next sample's count starts from it)."""
        ticks = np.array(self.ticks, dtype=np.int64).reshape(-1, 2)
        faults = np.array(self.faults, dtype=np.int64)
        self.ticks, self.faults = self.ticks[-1:], []
        return ticks, faults


def _align(ticks: np.ndarray, k: np.ndarray, t_us: np.ndarray, period_us: int) -> int | None:
    """Index j0 of the tick of sample 0: the tick of sample k is j0 + k (ticks are one per
    sample while the experiment runs), each within JITTER_US of the device clock plus one
    offset."""
    if len(k) == 0:
        return None
    near = np.nonzero(np.abs(ticks[:, 0] - t_us[0]) < 20_000)[0]
    for j in near:
        j0 = j - k[0]
        if j0 < 1 or j0 + k[-1] >= len(ticks):
            continue
        off = ticks[j0 + k[0], 0] - t_us[0]
        if np.all(np.abs(ticks[j0 + k, 0] - t_us - off) <= JITTER_US) and \
                abs(ticks[j0, 0] - ticks[j0 - 1, 0]) > period_us + JITTER_US:
            return int(j0)
    # the idle ticks before the run may be as close as the run's: take the first fit
    for j in near:
        j0 = j - k[0]
        if j0 < 1 or j0 + k[-1] >= len(ticks):
            continue
        off = ticks[j0 + k[0], 0] - t_us[0]
        if np.all(np.abs(ticks[j0 + k, 0] - t_us - off) <= JITTER_US):
            return int(j0)
    return None


def run_experiment(tr: SerialTransport, log: HarnessLog, exp_id: int, n: int, rate: float,
                   block: int, excitation, totals: FirmwareTotals) -> None:
    """One experiment, every sample checked against the excitation and the harness log."""
    period = 1.0 / rate
    period_us = round(period * 1e6)
    info = tr.info
    volts = info.supply_voltage / info.pwm_max
    speed = 2 * np.pi / (info.encoder_cpr * period)
    duty = excitation.duty(n, info.supply_voltage, info.pwm_max)
    ks, ts, us, ys, seqs = [], [], [], [], []
    error = None
    try:
        for b in tr.run(ExperimentRequest(exp_id, period, n, excitation, 10.0, block)):
            kk = b.k0 + np.arange(len(b.t))
            ks.append(kk)
            ts.append(b.t)
            us.append(np.rint(b.u / volts).astype(np.int64))
            ys.append(np.rint(b.y / speed).astype(np.int64))
            seqs.append(b.seq)
            if not np.allclose(b.t, b.t[0] + (kk - b.k0) * period, rtol=0, atol=1e-9):
                totals.t_wrong += 1
    except TransportError as exc:
        error = type(exc).__name__
        totals.errors[error] = totals.errors.get(error, 0) + 1
        print(f"experiment {exp_id}: {error}: {exc}", flush=True)
    stats = tr.last_stats
    k = np.concatenate(ks) if ks else np.zeros(0, np.int64)
    t_us = np.rint(np.concatenate(ts) * 1e6).astype(np.int64) if ts else k
    # the harness writes a line as it happens: wait for the tick of the last sample planned
    deadline = time.monotonic() + 10.0
    while True:
        log.read()
        ticks = np.array(log.ticks, dtype=np.int64).reshape(-1, 2)
        j0 = _align(ticks, k, t_us, period_us) if len(ticks) else None
        if (j0 is not None and j0 + n < len(ticks)) or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    ticks, faults = log.take()
    totals.experiments += 1
    totals.planned += n
    totals.tx_faults += len(faults)
    totals.host_discarded += sum(stats.link.get(k, 0)
                                 for k in ("crc_errors", "cobs_errors", "oversize"))
    if error is not None and stats.n_blocks == 0:
        totals.aborted += 1
        totals.aborted_samples += n
        if len(faults) == 0:
            totals.unexplained_errors += 1
        return
    if error is not None:
        totals.unexplained_errors += 1
    totals.received += stats.n_received
    totals.missing += stats.missing_samples
    totals.gaps += stats.gaps
    u = np.concatenate(us) if us else k
    y = np.concatenate(ys) if ys else k
    totals.u_wrong += int(np.count_nonzero(u != duty[k]))
    if j0 is None:
        totals.unaligned += 1
        return
    counts = ticks[j0 + k, 1] - ticks[j0 + k - 1, 1]
    miss = np.abs(y - counts)
    totals.y_wrong += int(np.count_nonzero(miss > 1))
    totals.y_exact += int(np.count_nonzero(miss == 0))
    # the blocks lost, each with a byte fault while it or the frame before it was sent: a
    # block is sent after the tick of its last sample, before the next block's last sample
    n_blocks = -(-n // block)
    got = np.zeros(n_blocks, bool)
    got[np.unique(k // block)] = True
    lost = np.nonzero(~got)[0]
    sent = ticks[np.minimum(j0 + np.minimum((np.arange(n_blocks) + 1) * block, n) - 1,
                            len(ticks) - 1), 0]
    window_end = np.r_[sent[1:], sent[-1] + 10 * block * period_us]
    window_start = np.r_[sent[0] - block * period_us, sent[:-1]]  # the frame before too
    faulted = np.zeros(n_blocks, bool)
    for f in faults:
        faulted |= (sent <= f) & (f < window_end)
    explained = sum(bool(np.any((faults >= window_start[b]) & (faults < window_end[b])))
                    for b in lost)
    totals.blocks_lost += len(lost)
    totals.blocks_explained += explained
    totals.blocks_faulted += int(np.count_nonzero(faulted))
    lost_samples = sum(min(block, n - b * block) for b in lost)
    if explained != len(lost) or lost_samples != stats.missing_samples:
        totals.unaccounted += 1


def soak(minutes: float, rate: float, fault_rate: float, fault_seed: int, block: int,
         per_experiment: int, excitation, cpu_seconds, rss_mib, write: bool,
         build_dir: Path | None = None) -> int:
    """Run the firmware soak for ``minutes`` of wall time; print and (``write``) record it."""
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    interval = min(60.0, max(minutes * 60 / 10, 5.0))
    me = os.getpid()
    totals = FirmwareTotals()
    intervals: list[tuple[float, float, float, float, float]] = []
    with tempfile.TemporaryDirectory(prefix="motorid-soak-") as tmp:
        build = harness.build(build_dir or Path(tmp) / "build", 1_000_000)
        rig = harness.UnoSim(*build, Path(tmp) / "rig", trace=True,
                             faults=harness.LinkFaults(rate=fault_rate, direction="tx",
                                                       seed=fault_seed))
        with rig, SerialTransport(rig.port) as tr:
            pid = rig._proc.pid
            log = HarnessLog(rig.log_path)
            wall0 = mark_wall = time.monotonic()
            mark = (cpu_seconds(me), cpu_seconds(pid))
            intervals.append((0.0, rss_mib(me), rss_mib(pid), float("nan"), float("nan")))
            exp_id = 0
            while time.monotonic() - wall0 < minutes * 60:
                run_experiment(tr, log, exp_id, per_experiment, rate, block, excitation,
                               totals)
                exp_id += 1
                now = time.monotonic()
                done = now - wall0 >= minutes * 60
                if now - mark_wall >= interval or done:
                    cpu = (cpu_seconds(me), cpu_seconds(pid))
                    span = now - mark_wall
                    intervals.append(((now - wall0) / 60, rss_mib(me), rss_mib(pid),
                                      (cpu[0] - mark[0]) / span, (cpu[1] - mark[1]) / span))
                    mark, mark_wall = cpu, now
                    last = intervals[-1]
                    t = totals
                    print(f"{last[0]:5.1f} min: {t.received:,} samples of {t.planned:,}, "
                          f"{t.gaps} gaps ({t.missing:,} missing; {t.blocks_lost} blocks lost, "
                          f"{t.blocks_explained} by a fault), u wrong {t.u_wrong}, y wrong "
                          f"{t.y_wrong}; RSS host {last[1]:.1f} MiB, uno-sim {last[2]:.1f} MiB;"
                          f" CPU host {100 * last[3]:.1f} %, uno-sim {100 * last[4]:.1f} %",
                          flush=True)
            wall = time.monotonic() - wall0
        stats = rig.stats
    t = totals
    sim_s, wall_s = stats.get("sim_s", float("nan")), stats.get("wall_s", float("nan"))
    first, middle, final = intervals[0], intervals[1], intervals[-1]
    rows = [
        "| | start | end | end / start |", "|---|---:|---:|---:|",
        f"| host RSS MiB (at minute {middle[0]:.1f} and {final[0]:.1f}; {first[1]:.1f} before "
        f"the first experiment) | {middle[1]:.1f} | {final[1]:.1f} | {final[1] / middle[1]:.3f} |",
        f"| uno-sim RSS MiB ({first[2]:.1f} before) | {middle[2]:.1f} | {final[2]:.1f} | "
        f"{final[2] / middle[2]:.3f} |",
        f"| host CPU (one core; first and last interval) | {100 * middle[3]:.1f} % | "
        f"{100 * final[3]:.1f} % | {final[3] / middle[3]:.2f} |",
        f"| uno-sim CPU (one core) | {100 * middle[4]:.1f} % | {100 * final[4]:.1f} % | "
        f"{final[4] / middle[4]:.2f} |",
    ]
    received_checked = t.received
    counts = [
        "| | count |", "|---|---:|",
        f"| duration | {wall / 60:.1f} min wall, {sim_s:.1f} s simulated "
        f"({100 * sim_s / wall_s:.0f} % of real time), {t.experiments} experiments |",
        f"| samples planned / received | {t.planned:,} / {t.received:,} |",
        f"| bytes faulted by the harness (TX: dropped, duplicated, corrupted) | "
        f"{stats.get('tx_drop', 0)}, {stats.get('tx_duplicate', 0)}, "
        f"{stats.get('tx_corrupt', 0)} |",
        f"| frames discarded as bad (host) | {t.host_discarded:,} |",
        f"| sample blocks lost (host gaps) / with a fault on the wire | "
        f"{t.blocks_lost:,} / {t.blocks_explained:,} |",
        f"| sample blocks a fault hit / lost | {t.blocks_faulted:,} / {t.blocks_lost:,} |",
        f"| samples missing (host) in {t.gaps:,} gaps | {t.missing:,} |",
        f"| experiments whose gaps the faults do not explain | {t.unaccounted} |",
        f"| samples with u not the excitation's duty | {t.u_wrong} of {received_checked:,} |",
        f"| blocks off the device clock | {t.t_wrong} |",
        f"| samples with y off the harness encoder by > 1 count (exact) | {t.y_wrong} "
        f"({t.y_exact:,} exact) |",
        f"| experiments not aligned with the harness log | {t.unaligned} |",
        f"| experiments ended before a block (their samples) | {t.aborted} "
        f"({t.aborted_samples:,}) |",
        f"| transport errors | {', '.join(f'{k} {v}' for k, v in t.errors.items()) or 'none'} |",
        f"| errors the faults do not explain | {t.unexplained_errors} |",
        f"| pty bytes dropped by the harness / receiver overruns | "
        f"{stats.get('pty_dropped', 0)} / {stats.get('receiver_overruns', 0)} |",
    ]
    ok = (t.u_wrong == 0 and t.y_wrong == 0 and t.t_wrong == 0 and t.unaligned == 0
          and t.unaccounted == 0 and t.unexplained_errors == 0
          and t.received + t.missing + t.aborted_samples == t.planned
          and stats.get("pty_dropped", 0) == 0)
    failed = [name for name, bad in (
        ("samples wrong", t.u_wrong or t.y_wrong or t.t_wrong or t.unaligned),
        ("gaps the faults do not explain", t.unaccounted),
        ("transport errors the faults do not explain (a stall: simavr starved of CPU?)",
         t.unexplained_errors),
        ("samples neither received nor counted missing",
         t.received + t.missing + t.aborted_samples != t.planned),
        ("device bytes the host never read", stats.get("pty_dropped", 0))) if bad]
    verdict = ("every sample received was the one the firmware sent, and every lost block a "
               "counted gap with a fault behind it" if ok else
               "CHECK FAILED: " + "; ".join(failed))
    pace = (f"simavr ran at {100 * sim_s / wall_s:.0f} % of real time "
            f"({stats.get('lag_dropped_s', 0):.1f} s of lag skipped)")
    print("\n".join(counts))
    print("\n".join(rows))
    print(pace)
    print(verdict)
    if write:
        body = (
            f"`python benchmarks/bench_soak.py --firmware --minutes {minutes:g} --rate "
            f"{rate:g} --fault-rate {fault_rate:g}`: the firmware ELF in simavr (uno-sim at "
            f"1 Mbaud, each byte the device sends dropped, duplicated or corrupted with "
            f"probability {fault_rate:g}, seeded) streams PRBS experiments of "
            f"{per_experiment:,} samples at {rate:g} Hz in blocks of {block} to "
            "`SerialTransport`. Every sample received is checked: u bit for bit against the "
            "excitation the firmware generates, t against the device clock, y against the "
            "encoder count the harness logs at every sample interrupt (`--trace`); every lost "
            "block against the byte faults the harness logged while it was on the wire. "
            f"Memory and CPU of both processes over the first and the last interval of "
            f"{interval:g} s.\n\n"
            + "\n".join(counts) + "\n\n" + "\n".join(rows) + f"\n\n{pace}; {verdict}.\n\n"
            "A fault on a frame's delimiter loses the next frame too, and a fault can hit a "
            "frame other than a SAMPLES block, so the blocks a fault hit and the blocks lost "
            "differ a little; the exact checks are the samples missing (= those of the lost "
            "blocks) and the values of every sample received.\n"
        )
        from _report import update_section
        update_section("soak-firmware", "Soak through the firmware (simavr, noisy link)", body)
    return 0 if ok else 1
