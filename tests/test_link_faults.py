"""The noisy serial link of the emulator (``LinkFaults.fault_rate``) and its reports.

The emulator says, per experiment, which sample blocks its faults made undeliverable and
gives a digest of the ones it delivered intact; these tests hold it to that against the
host's own decoder and transport.
"""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from motorid.emulator.device import EmulatedDevice
from motorid.emulator.serial_pty import (
    ByteFaults,
    ExperimentLinkReport,
    LinkFaults,
    PtyDeviceServer,
    SampleDigest,
)
from motorid.protocol.frames import StreamDecoder, encode_frame
from motorid.protocol.messages import Done, Samples
from motorid.signals import PRBS
from motorid.transport import ExperimentRequest, SampleBlock
from motorid.transport.serial import SerialTransport

pytestmark = pytest.mark.serial


def test_a_zero_rate_leaves_every_byte_alone():
    faults = ByteFaults(0.0, np.random.default_rng(0))
    frame = encode_frame(bytes(range(1, 100)))
    assert faults.apply(frame) == (frame, False, False)
    assert (faults.dropped, faults.duplicated, faults.corrupted) == (0, 0, 0)


def test_faults_fall_at_the_rate_asked_one_kind_in_three_and_the_same_for_a_seed():
    def run(seed: int) -> tuple[int, int, int, int]:
        faults = ByteFaults(1e-3, np.random.default_rng(seed))
        out = 0
        for _ in range(10_000):
            sent, _, _ = faults.apply(bytes(99) + b"\x00")
            out += len(sent)
        return faults.dropped, faults.duplicated, faults.corrupted, out

    dropped, duplicated, corrupted, out = run(7)
    total = dropped + duplicated + corrupted
    # 10^6 bytes at 10^-3: 1000 faults expected, sd 32
    assert 850 <= total <= 1150
    for kind in (dropped, duplicated, corrupted):  # 333 each, sd 15
        assert 250 <= kind <= 420
    assert out == 1_000_000 - dropped + duplicated
    assert run(7) == (dropped, duplicated, corrupted, out)
    assert run(8) != (dropped, duplicated, corrupted, out)


def test_the_frames_called_intact_are_exactly_the_ones_a_decoder_gets_back():
    """Property over 20,000 frames at a high rate: the link's own bookkeeping (a fault in
    the frame, its delimiter or the delimiter before it) predicts the decoder's output."""
    rng = np.random.default_rng(3)
    faults = ByteFaults(2e-3, np.random.default_rng(4))
    decoder = StreamDecoder()
    sent, intact, received = [], [], []
    before = False
    for i in range(20_000):
        payload = bytes([0x83]) + i.to_bytes(4, "little") + rng.bytes(int(rng.integers(1, 140)))
        frame, body_hit, delimiter_lost = faults.apply(encode_frame(payload))
        if not (body_hit or delimiter_lost or before):
            intact.append(payload)
        before = delimiter_lost
        sent.append(payload)
        received += decoder.feed(frame)
    damaged = len(sent) - len(intact)
    assert 2_000 < damaged < 8_000  # the test exercises many faults of every kind
    assert received == intact


@contextmanager
def _served(faults: LinkFaults) -> Iterator[tuple[PtyDeviceServer, list[ExperimentLinkReport]]]:
    reports: list[ExperimentLinkReport] = []
    server = PtyDeviceServer(EmulatedDevice(), faults, on_experiment=reports.append)
    stop = threading.Event()
    thread = threading.Thread(target=server.serve_forever, args=(stop,), daemon=True)
    thread.start()
    try:
        yield server, reports
    finally:
        stop.set()
        thread.join(timeout=5)
        server.close()


def host_digest(blocks: list[SampleBlock], transport: SerialTransport,
                sample_period: float) -> SampleDigest:
    """The digest of what the host received, in the device's units (duty, counts, µs)."""
    info = transport.info
    volts = info.supply_voltage / info.pwm_max
    speed = 2 * np.pi / (info.encoder_cpr * sample_period)
    digest = SampleDigest()
    for b in blocks:
        digest.update(b.seq, b.k0, round(b.t[0] * 1e6), np.rint(b.u / volts).astype(np.int16),
                      np.rint(b.y / speed).astype(np.int16))
    return digest


def test_every_damaged_block_is_a_gap_and_every_other_sample_arrives_as_sent():
    request = ExperimentRequest(3, 0.0005, 6000, PRBS(high=6.0, low=-6.0), 10.0, 32)
    with _served(LinkFaults(fault_rate=3e-4, seed=11)) as (server, reports), \
            SerialTransport(server.path) as tr:
        blocks = list(tr.run(request))
        stats = tr.last_stats
    (report,) = reports
    assert report.experiment_id == 3 and report.reason == "complete"
    assert (report.blocks_sent, report.samples_sent) == (188, 6000)
    assert report.blocks_damaged > 0 and report.ack_damaged == 0
    # every block the link damaged is missing at the host, as a counted gap; nothing else is
    assert stats.missing_samples == report.samples_damaged == request.n_samples - stats.n_received
    assert 1 <= stats.gaps <= report.blocks_damaged
    assert stats.link["crc_errors"] + stats.link["cobs_errors"] >= report.frames_damaged - (
        report.done_damaged)
    # and what arrived is what the device sent, sample for sample
    assert host_digest(blocks, tr, request.sample_period).hexdigest() == report.digest
    assert report.bytes_dropped + report.bytes_duplicated + report.bytes_corrupted > 0


class _LosesTheEnd(PtyDeviceServer):
    """A link that loses an experiment's last block and its DONE (one fault can: the block's
    delimiter), so only the device's later heartbeat answers say that it has finished."""

    n_samples = 0

    def _send(self, messages):
        super()._send([m for m in messages if not isinstance(m, Done) and not (
            isinstance(m, Samples) and m.k0 + len(m.u) >= self.n_samples)])


def test_a_lost_last_block_and_done_are_a_counted_gap_not_a_stall():
    request = ExperimentRequest(2, 0.001, 300, PRBS(high=6.0, low=-6.0), 10.0, 32)
    server = _LosesTheEnd(EmulatedDevice())
    server.n_samples = request.n_samples
    stop = threading.Event()
    thread = threading.Thread(target=server.serve_forever, args=(stop,), daemon=True)
    thread.start()
    try:
        with SerialTransport(server.path) as tr:
            blocks = list(tr.run(request))  # no StallTimeout: the device says it is idle
            stats = tr.last_stats
    finally:
        stop.set()
        thread.join(timeout=5)
        server.close()
    assert blocks[-1].k0 + len(blocks[-1]) == 288
    assert (stats.n_received, stats.gaps, stats.missing_samples) == (288, 1, 12)
    assert stats.link["done_lost"] == 1 and stats.done_reason is None


def test_the_report_line_reads_back():
    report = ExperimentLinkReport(experiment_id=9, reason="stopped", blocks_sent=4,
                                  blocks_damaged=1, samples_damaged=32, digest="00ff")
    line = f"motorid emulator: {report.line()}"
    assert ExperimentLinkReport.parse(line) == report
    assert ExperimentLinkReport.parse("motorid emulator: serving on /dev/pts/3") is None


def test_emulate_reports_each_experiment_on_stderr():
    proc = subprocess.Popen([sys.executable, "-m", "motorid.emulator.cli", "--serial",
                             "--fault-rate", "2e-3", "--fault-seed", "5"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        request = ExperimentRequest(4, 0.001, 640, PRBS(high=6.0, low=-6.0), 10.0, 32)
        with SerialTransport(path) as tr:
            try:
                blocks = list(tr.run(request))
            except Exception as exc:  # a damaged ACK of RUN ends the run: say it
                pytest.fail(f"run failed on the noisy link: {exc}")
            stats = tr.last_stats
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=5)
    reports = [r for r in map(ExperimentLinkReport.parse, err.splitlines()) if r is not None]
    assert len(reports) == 1 and reports[0].experiment_id == 4
    assert reports[0].samples_damaged == request.n_samples - stats.n_received
    assert host_digest(blocks, tr, request.sample_period).hexdigest() == reports[0].digest
    totals = err.splitlines()[-2]
    assert totals.startswith("motorid emulator: link faults in all: ")
    assert f"({reports[0].blocks_damaged} of 20 sample blocks)" in totals
