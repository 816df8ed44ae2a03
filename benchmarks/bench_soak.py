"""The soak: a long serial run at 5 kHz over a noisy link, every sample checked.

``python benchmarks/bench_soak.py [--minutes 30] [--fault-rate 1e-4]`` starts
``motorid emulate --serial --fault-rate R`` in a subprocess (its link drops, duplicates and
corrupts each byte it sends with probability R, seeded) and streams PRBS experiments of
50,000 samples at 5 kHz (blocks of 32) back to back for ``--minutes`` to ``SerialTransport``
in this process. It checks, experiment by experiment, against what the emulator says its
faults did (one ``link report`` line per experiment on its stderr):

- **no sample is ever wrong**: a digest of every block received, in device units (duty,
  encoder counts, device µs, sequence number, index), equals the emulator's digest of the
  blocks it delivered intact;
- **every lost block is a gap**: the samples the host counts missing equal the samples of
  the blocks the faults damaged, exactly;
- **every corrupted frame is counted**: the frames the host discarded (CRC, COBS, length),
  beside the frames the emulator damaged;
- **memory and CPU stay flat**: the resident memory and CPU share of both processes over
  the first and the last interval of the run.

An experiment whose ACK of RUN was damaged ends with an error at the host (the transport
cannot know the device started); it is counted as such, with the samples it cost. The
exit status is 1 if any check fails. A short run for CI: ``--minutes 0.5 --no-write``.

``--firmware [--rate HZ]`` runs the same soak through the real firmware ELF in simavr, its
link faulted by the harness (default 5 minutes; see ``_soak_firmware.py`` for its checks).
"""

from __future__ import annotations

import argparse
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import update_section  # noqa: E402

from motorid.emulator.serial_pty import ExperimentLinkReport, SampleDigest  # noqa: E402
from motorid.signals import PRBS  # noqa: E402
from motorid.transport import ExperimentRequest, TransportError  # noqa: E402
from motorid.transport.serial import SerialTransport  # noqa: E402

RATE = 5000.0
BLOCK = 32
PER_EXPERIMENT = 50_000
EXCITATION = PRBS(high=6.0, low=-6.0, order=9, clock_period=4)
_TICKS = os.sysconf("SC_CLK_TCK")
_PAGE = os.sysconf("SC_PAGE_SIZE")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICKS


def rss_mib(pid: int) -> float:
    """Resident memory of process ``pid`` in MiB (Linux /proc)."""
    return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * _PAGE / 2**20


@dataclass
class Interval:
    """Memory and CPU share of the host and the emulator over a stretch of the run."""

    minute: float
    host_rss: float
    emulator_rss: float
    host_cpu: float
    emulator_cpu: float


@dataclass
class Totals:
    experiments: int = 0
    planned: int = 0
    received: int = 0
    missing: int = 0
    gaps: int = 0
    blocks_damaged: int = 0
    samples_damaged: int = 0
    frames_damaged: int = 0
    host_discarded: int = 0
    bytes_faulted: int = 0
    digest_mismatches: int = 0
    unaccounted_gaps: int = 0
    aborted: int = 0
    aborted_samples: int = 0
    unexplained_errors: int = 0
    errors: dict[str, int] = field(default_factory=dict)


class EmulatorReports(threading.Thread):
    """Reads the emulator's stderr: link reports by experiment id, and its other lines."""

    def __init__(self, stream) -> None:
        super().__init__(name="soak-emulator-stderr", daemon=True)
        self.stream = stream
        self.reports: queue.SimpleQueue[ExperimentLinkReport] = queue.SimpleQueue()
        self.other: list[str] = []

    def run(self) -> None:
        for line in self.stream:
            report = ExperimentLinkReport.parse(line)
            if report is not None:
                self.reports.put(report)
            elif len(self.other) < 100:
                self.other.append(line.rstrip())

    def take(self, experiment_id: int, timeout: float = 5.0) -> ExperimentLinkReport:
        """The report of ``experiment_id`` (earlier ones are skipped)."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            try:
                report = self.reports.get(timeout=max(left, 0.0))
            except queue.Empty:
                raise RuntimeError(f"the emulator wrote no link report for experiment "
                                   f"{experiment_id} within {timeout:g} s") from None
            if report.experiment_id == experiment_id:
                return report


def run_experiment(tr: SerialTransport, exp_id: int, n: int, totals: Totals,
                   reports: EmulatorReports) -> None:
    """One experiment, checked against the emulator's report of it."""
    period = 1.0 / RATE
    info = tr.info
    volts = info.supply_voltage / info.pwm_max
    speed = 2 * np.pi / (info.encoder_cpr * period)
    digest = SampleDigest()
    request = ExperimentRequest(exp_id, period, n, EXCITATION, 10.0, BLOCK)
    error = None
    try:
        for b in tr.run(request):
            digest.update(b.seq, b.k0, round(b.t[0] * 1e6),
                          np.rint(b.u / volts).astype(np.int16),
                          np.rint(b.y / speed).astype(np.int16))
    except TransportError as exc:
        error = type(exc).__name__
        totals.errors[error] = totals.errors.get(error, 0) + 1
        print(f"experiment {exp_id}: {error}: {exc}", flush=True)
    stats = tr.last_stats
    report = reports.take(exp_id & 0xFFFF)
    if error is not None:
        print(f"  the emulator's {report.line()}", flush=True)
    totals.experiments += 1
    totals.planned += n
    totals.frames_damaged += report.frames_damaged
    totals.bytes_faulted += report.bytes_dropped + report.bytes_duplicated + report.bytes_corrupted
    totals.host_discarded += sum(stats.link.get(k, 0)
                                 for k in ("crc_errors", "cobs_errors", "oversize"))
    if error is not None and stats.n_blocks == 0 and report.ack_damaged:
        # the ACK of RUN was lost: the transport gave up, the device ran (until STOP)
        totals.aborted += 1
        totals.aborted_samples += n
        return
    if error is not None:
        totals.unexplained_errors += 1
    totals.received += stats.n_received
    totals.missing += stats.missing_samples
    totals.gaps += stats.gaps
    totals.blocks_damaged += report.blocks_damaged
    totals.samples_damaged += report.samples_damaged
    if digest.hexdigest() != report.digest:
        totals.digest_mismatches += 1
    if stats.missing_samples != report.samples_damaged:
        totals.unaccounted_gaps += 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=None,
                        help="length of the run in minutes (default 30; 5 with --firmware)")
    parser.add_argument("--firmware", action="store_true",
                        help="through the real firmware ELF in simavr (uno-sim), its link "
                             "faulted by the harness, instead of the emulator")
    parser.add_argument("--rate", type=float, default=RATE,
                        help="sample rate in Hz with --firmware (default 5000; lower it if "
                             "simavr cannot keep up on a loaded machine)")
    parser.add_argument("--fault-rate", type=float, default=1e-4,
                        help="probability of a fault per byte the emulator sends (default 1e-4)")
    parser.add_argument("--samples", type=int, default=PER_EXPERIMENT,
                        help="samples per experiment (default 50,000)")
    parser.add_argument("--fault-seed", type=int, default=1, help="seed of the faults")
    parser.add_argument("--build-dir", type=Path, default=None,
                        help="with --firmware: build the ELF and uno-sim here (make keeps it "
                             "up to date; default a temporary folder)")
    parser.add_argument("--no-write", action="store_true", help="do not update the docs")
    args = parser.parse_args(argv)
    if args.firmware:
        from _soak_firmware import soak
        return soak(5.0 if args.minutes is None else args.minutes, args.rate, args.fault_rate,
                    args.fault_seed, BLOCK, args.samples, EXCITATION, cpu_seconds, rss_mib,
                    not args.no_write, args.build_dir)
    if args.minutes is None:
        args.minutes = 30.0

    # SIGTERM ends the run through the finally below, so the emulator is stopped too
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    total = round(args.minutes * 60 * RATE)
    interval = min(60.0, max(args.minutes * 60 / 10, 5.0))  # s between progress lines
    emulator = subprocess.Popen(
        [sys.executable, "-m", "motorid", "emulate", "--serial",
         "--fault-rate", repr(args.fault_rate), "--fault-seed", str(args.fault_seed)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    reports = EmulatorReports(emulator.stderr)
    reports.start()
    totals = Totals()
    intervals: list[Interval] = []
    me = os.getpid()
    try:
        port = emulator.stdout.readline().strip()
        with SerialTransport(port) as tr:
            wall0 = mark_wall = time.monotonic()
            mark = (cpu_seconds(me), cpu_seconds(emulator.pid))
            left, exp_id = total, 0
            while left > 0:
                n = min(args.samples, left)
                run_experiment(tr, exp_id, n, totals, reports)
                left -= n
                exp_id += 1
                now = time.monotonic()
                if now - mark_wall >= interval or left <= 0:
                    cpu = (cpu_seconds(me), cpu_seconds(emulator.pid))
                    span = now - mark_wall
                    intervals.append(Interval(
                        (now - wall0) / 60, rss_mib(me), rss_mib(emulator.pid),
                        (cpu[0] - mark[0]) / span, (cpu[1] - mark[1]) / span))
                    mark, mark_wall = cpu, now
                    last = intervals[-1]
                    print(f"{last.minute:5.1f} min: {totals.received:,} samples of "
                          f"{totals.planned:,}, {totals.gaps} gaps ({totals.missing:,} missing; "
                          f"{totals.blocks_damaged} blocks damaged), {totals.digest_mismatches} "
                          f"wrong; RSS host {last.host_rss:.1f} MiB, emulator "
                          f"{last.emulator_rss:.1f} MiB; CPU host {100 * last.host_cpu:.1f} %, "
                          f"emulator {100 * last.emulator_cpu:.1f} %", flush=True)
            wall = time.monotonic() - wall0
    finally:
        emulator.terminate()
        emulator.wait(timeout=10)
        reports.join(timeout=5)
        emulator.stdout.close()
        emulator.stderr.close()

    first, final = intervals[0], intervals[-1]
    emulator_totals = next((line for line in reversed(reports.other)
                            if "link faults in all" in line), "")
    rows = [
        "| | start | end | end / start |", "|---|---:|---:|---:|",
        f"| at minute | {first.minute:.1f} | {final.minute:.1f} | |",
        f"| host RSS MiB | {first.host_rss:.1f} | {final.host_rss:.1f} | "
        f"{final.host_rss / first.host_rss:.3f} |",
        f"| emulator RSS MiB | {first.emulator_rss:.1f} | {final.emulator_rss:.1f} | "
        f"{final.emulator_rss / first.emulator_rss:.3f} |",
        f"| host CPU (one core) | {100 * first.host_cpu:.1f} % | {100 * final.host_cpu:.1f} % | "
        f"{final.host_cpu / first.host_cpu:.2f} |",
        f"| emulator CPU (one core) | {100 * first.emulator_cpu:.1f} % | "
        f"{100 * final.emulator_cpu:.1f} % | {final.emulator_cpu / first.emulator_cpu:.2f} |",
    ]
    t = totals
    counts = [
        "| | count |", "|---|---:|",
        f"| duration | {wall / 60:.1f} min, {t.experiments} experiments |",
        f"| samples planned / received | {t.planned:,} / {t.received:,} |",
        f"| bytes faulted by the link (dropped, duplicated, corrupted) | {t.bytes_faulted:,} |",
        f"| frames damaged (emulator) / discarded as bad (host) | "
        f"{t.frames_damaged:,} / {t.host_discarded:,} |",
        f"| sample blocks damaged (emulator) / gaps (host) | {t.blocks_damaged:,} / {t.gaps:,} |",
        f"| samples in damaged blocks (emulator) / missing (host) | "
        f"{t.samples_damaged:,} / {t.missing:,} |",
        f"| experiments whose gaps the damage does not explain | {t.unaccounted_gaps} |",
        f"| experiments with a wrong or extra sample (digest) | {t.digest_mismatches} |",
        f"| experiments ended by a lost ACK of RUN (their samples) | {t.aborted} "
        f"({t.aborted_samples:,}) |",
        f"| transport errors | {', '.join(f'{k} {v}' for k, v in t.errors.items()) or 'none'} |",
        f"| errors the link damage does not explain | {t.unexplained_errors} |",
    ]
    ok = (t.digest_mismatches == 0 and t.unaccounted_gaps == 0 and t.unexplained_errors == 0
          and t.missing == t.samples_damaged
          and t.received + t.missing + t.aborted_samples == t.planned)
    verdict = ("every sample received was the one sent, and every lost block a counted gap"
               if ok else "CHECK FAILED: samples wrong or gaps not accounted for")
    print("\n".join(counts))
    print("\n".join(rows))
    print(f"emulator: {emulator_totals.removeprefix('motorid emulator: ')}")
    print(verdict)
    if not args.no_write:
        body = (
            f"`python benchmarks/bench_soak.py --minutes {args.minutes:g} --fault-rate "
            f"{args.fault_rate:g}`: `motorid emulate --serial --fault-rate {args.fault_rate:g}` "
            "(each byte it sends dropped, duplicated or corrupted with that probability, "
            "seeded) streams PRBS experiments of 50,000 samples at 5 kHz in blocks of 32 to "
            "`SerialTransport`. Every block received is checked against the emulator's own "
            "account of each experiment (a digest of the blocks it delivered intact, the "
            "samples of the blocks its faults damaged). Memory and CPU of both processes "
            f"over the first and the last interval of {interval:g} s.\n\n"
            + "\n".join(counts) + "\n\n" + "\n".join(rows) + f"\n\n{verdict}.\n\n"
            "Frames the host discarded and frames the link damaged differ a little because a "
            "lost delimiter merges two frames into one bad one (and a byte corrupted into a "
            "delimiter splits one in two); adjacent damaged blocks make one gap. The exact "
            "checks are the samples (missing = damaged) and the digests.\n"
        )
        update_section("soak", "Soak: a noisy serial link at 5 kHz", body)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
