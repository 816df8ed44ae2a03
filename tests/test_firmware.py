"""The Uno firmware: build limits, its host unit tests, and the real ELF under simavr.

The protocol-level tests talk to the firmware running in ``firmware/sim``'s uno-sim harness
through its pty, with pyserial and motorid's own codec, and check bytes and timing a host
relies on: NACK for a bad CRC or an unknown type while the experiment carries on, the
host-silence watchdog (the harness sees the duty drop to 0, the host gets FAULT then and
again on reconnect), and a transmit overflow counted in DONE rather than hidden.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, require, require_tools

from motorid.protocol.messages import (
    Ack,
    Done,
    DoneReason,
    ErrorCode,
    ExcitationKind,
    Fault,
    FaultCode,
    Heartbeat,
    Hello,
    Info,
    Nack,
    Run,
    Samples,
    Stop,
)

pytestmark = [pytest.mark.serial, pytest.mark.firmware]

_spec = importlib.util.spec_from_file_location("motorid_firmware_harness",
                                               REPO / "firmware" / "sim" / "harness.py")
harness = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = harness
_spec.loader.exec_module(harness)


def require_firmware_toolchain() -> None:
    """avr-gcc, simavr and the libsimavr headers, or skip (fail under CI)."""
    require_tools("avr-gcc", "avr-objcopy", "avr-size", "simavr", "make", "gcc")
    require(Path("/usr/include/simavr/sim_avr.h").is_file(),
            "missing /usr/include/simavr/sim_avr.h (apt-get install libsimavr-dev)")


@pytest.fixture(scope="session")
def build_1m(tmp_path_factory) -> tuple[Path, Path]:
    require_firmware_toolchain()
    return harness.build(tmp_path_factory.getbasetemp() / "firmware-1000000", 1_000_000)


@pytest.fixture(scope="session")
def build_115k(tmp_path_factory) -> tuple[Path, Path]:
    require_firmware_toolchain()
    return harness.build(tmp_path_factory.getbasetemp() / "firmware-115200", 115_200)


@pytest.fixture
def rig(build_1m, tmp_path):
    with harness.UnoSim(*build_1m, tmp_path / "rig") as sim:
        yield sim


def collect_experiment(link, timeout: float, heartbeat: bool = True):
    """Samples, DONE and everything else until DONE; HEARTBEAT every 100 ms if asked."""
    samples, others = [], []
    deadline = time.monotonic() + timeout
    next_beat = time.monotonic() + 0.1
    while time.monotonic() < deadline:
        if heartbeat and time.monotonic() >= next_beat:
            link.send(Heartbeat())
            next_beat += 0.1
        msg = link.receive(0.02)
        if isinstance(msg, Samples):
            samples.append(msg)
        elif isinstance(msg, Done):
            return samples, msg, others
        elif msg is not None:
            others.append(msg)
    raise AssertionError(f"no DONE within {timeout} s ({len(samples)} SAMPLES, {others})")


def step_run(experiment_id: int, n: int, period_us: int, block: int, level: int,
             timeout_ms: int = 0) -> Run:
    return Run(experiment_id=experiment_id, sample_period_us=period_us, n_samples=n,
               block_size=block, limit_duty=256, host_timeout_ms=timeout_ms,
               kind=ExcitationKind.STEP, delay=0, level=level)


# -- build ---------------------------------------------------------------------------------

def test_firmware_builds_warning_free_within_uno_limits(build_1m):
    elf, _ = build_1m
    flags = (elf.parent / "config.txt").read_text()
    assert "-Os -Wall -Wextra -Werror" in flags
    assert "-mmcu=atmega328p" in flags and "-DBAUD=1000000UL" in flags
    assert (elf.parent / "motorid-uno.hex").read_text().startswith(":")
    size = harness.firmware_size(elf.parent)
    assert 0 < size["flash"] <= 8192
    assert 0 < size["ram"] <= 1024


def test_core_host_tests_pass_under_sanitizers(tmp_path):
    require_tools("gcc", "make")
    done = subprocess.run(["make", "-s", "-C", str(harness.FIRMWARE), f"BUILD={tmp_path}", "test"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "frame vectors: 18" in done.stdout  # every vector of tests/vectors/frames.txt
    assert "crc vectors: 5" in done.stdout
    assert "excitation cases: 19" in done.stdout  # PRBS orders 2..16 and steps vs signals.py
    assert ", 0 failed" in done.stdout


# -- the real ELF in simavr, byte by byte -------------------------------------------------

def test_hello_answers_info_with_the_boards_calibration(rig):
    with harness.DeviceLink(rig.port) as link:
        link.send(Hello())
        info = link.expect(Info)
    stats = rig.stop()
    # the hardware watchdog is armed as the firmware runs: WDE set, 250 ms (WDP2), no WDIE
    assert stats["wdtcsr"] & 0b0110_1111 == 0b0000_1100
    assert info == Info(protocol_version=1, fw_major=0, fw_minor=1, fw_patch=0,
                        clock_hz=16_000_000, min_period_us=200, max_period_us=32767,
                        encoder_cpr=harness.ENCODER_CPR, pwm_max=256, supply_mv=12000,
                        max_block=32, last_fault=0)


def test_bad_crc_and_unknown_type_are_nacked_and_the_experiment_carries_on(rig):
    with harness.DeviceLink(rig.port) as link:
        link.send(Hello())
        link.expect(Info)
        link.send(step_run(5, n=400, period_us=1000, block=20, level=100))
        assert link.expect(Ack) == Ack(acked=0x03)
        link.send_payload(Heartbeat().pack(), corrupt_crc=True)
        link.send_payload(bytes([0x1F, 1, 2, 3]))
        samples, done, others = collect_experiment(link, timeout=3.0)
    nacks = [m for m in others if isinstance(m, Nack)]
    assert nacks == [Nack(rejected=0, error=ErrorCode.BAD_CRC),
                     Nack(rejected=0x1F, error=ErrorCode.UNKNOWN_TYPE)]
    assert done == Done(experiment_id=5, n_samples=400, n_blocks=20, overruns=0, tx_dropped=0,
                        reason=DoneReason.COMPLETE)
    assert [s.seq for s in samples] == list(range(20))
    assert [s.k0 for s in samples] == list(range(0, 400, 20))
    u = np.concatenate([s.u for s in samples])
    assert np.array_equal(u, np.full(400, 100))
    # device time: sample k at t0 + k · period, exactly
    t0 = np.array([s.t0_us for s in samples], dtype=np.int64)
    assert np.array_equal(np.diff(t0), np.full(19, 20 * 1000))


def test_host_silence_zeroes_the_output_within_600_ms_and_faults_on_reconnect(rig):
    with harness.DeviceLink(rig.port) as link:
        link.send(Hello())
        link.expect(Info)
        link.send(step_run(9, n=5000, period_us=1000, block=32, level=128))  # default 500 ms
        link.expect(Ack)
        samples, done, others = collect_experiment(link, timeout=3.0, heartbeat=False)
    assert others[-1:] == [Fault(code=FaultCode.HOST_TIMEOUT, time_us=others[-1].time_us)]
    assert done.reason == DoneReason.FAULT and 450 <= done.n_samples <= 520
    assert sum(len(s.u) for s in samples) == done.n_samples  # what was measured is delivered

    on = rig.wait_duty(lambda c: c.duty == 128)
    off = rig.wait_duty(lambda c: c.sim_us > on.sim_us and c.duty == 0)
    changes = rig.duty_changes()
    # the harness measures the duty over 1.024 ms windows: off.sim_us is the window's end
    silence_us = off.sim_us - off.last_rx_us
    assert 500_000 <= silence_us <= 600_000, f"output zeroed {silence_us} us after the host"
    assert not [c for c in changes if c.sim_us > off.sim_us and c.duty != 0]

    with harness.DeviceLink(rig.port) as link:  # the host comes back
        link.send(Hello())
        info = link.expect(Info)
        fault = link.expect(Fault)
    assert info.last_fault == FaultCode.HOST_TIMEOUT
    assert fault.code == FaultCode.HOST_TIMEOUT


def test_transmit_overflow_is_counted_in_done_never_silent(build_115k, tmp_path):
    # 5 kHz in blocks of 32 is 22.5 kB/s; 115,200 baud carries about 10.7 kB/s in simavr
    with harness.UnoSim(*build_115k, tmp_path / "rig") as rig, \
            harness.DeviceLink(rig.port) as link:
        link.send(Hello())
        link.expect(Info)
        link.send(step_run(3, n=2500, period_us=200, block=32, level=-64))
        link.expect(Ack)
        samples, done, _ = collect_experiment(link, timeout=5.0)
    n_blocks = -(-2500 // 32)
    assert done.n_samples == 2500 and done.n_blocks == n_blocks
    assert done.reason == DoneReason.COMPLETE and done.overruns == 0
    assert 0 < done.tx_dropped < n_blocks
    assert len(samples) + done.tx_dropped == n_blocks
    # what arrives is intact and in place: the gaps are whole, numbered blocks
    assert samples
    assert all(s.k0 == 32 * s.seq for s in samples)
    assert all(np.array_equal(s.u, np.full(len(s.u), -64)) for s in samples)
    assert len({s.seq for s in samples}) == len(samples)


def test_device_clamps_the_duty_to_the_hosts_limit_on_the_pins(rig):
    with harness.DeviceLink(rig.port) as link:
        link.send(Hello())
        link.expect(Info)
        run = Run(experiment_id=2, sample_period_us=1000, n_samples=200, block_size=25,
                  limit_duty=100, host_timeout_ms=0, kind=ExcitationKind.STEP, delay=20,
                  level=-200)
        link.send(run)
        link.expect(Ack)
        samples, done, _ = collect_experiment(link, timeout=3.0)
    assert done.reason == DoneReason.COMPLETE and done.n_samples == 200
    u = np.concatenate([s.u for s in samples])
    assert np.array_equal(u, np.r_[np.zeros(20), np.full(180, -100)])
    # what the bridge got, measured on the pins by the harness over 1.024 ms windows; the
    # first and last windows straddle the switching instants
    last_on = rig.wait_duty(lambda c: c.duty == 0 and c.sim_us > 30_000)  # after the step
    driven = [c.duty for c in rig.duty_changes() if c.duty != 0 and c.sim_us < last_on.sim_us]
    assert len(driven) >= 3, driven
    outside = [(i, d) for i, d in enumerate(driven[1:-1], 1) if not -101 <= d <= -99]
    assert not outside, (outside, len(driven))


def test_stop_zeroes_the_output_within_2_ms_and_ends_with_done_stopped(rig):
    with harness.DeviceLink(rig.port) as link:
        link.send(Hello())
        link.expect(Info)
        link.send(step_run(4, n=5000, period_us=1000, block=10, level=200))
        link.expect(Ack)
        early = []
        first = link.expect(Samples, keep=early)
        while first.k0 < 100:  # let it run 0.1 s
            first = link.expect(Samples, keep=early)
        link.send(Stop())
        others: list = []
        done = link.expect(Done, keep=others)
        ack = link.expect(Ack)
    assert done.reason == DoneReason.STOPPED and 100 <= done.n_samples < 5000
    assert ack == Ack(acked=0x04)
    on = rig.wait_duty(lambda c: c.duty == 200)
    off = rig.wait_duty(lambda c: c.duty == 0 and c.sim_us > on.sim_us)
    # the STOP frame reaches the firmware 5 bytes x 11 us after its first byte entered the
    # UART; the duty reads 0 in the first whole window after that: two windows at most
    assert off.sim_us - off.last_rx_us <= 2 * 1024 + 100


def test_two_harnesses_run_side_by_side_on_their_own_ptys(build_1m, tmp_path):
    with harness.UnoSim(*build_1m, tmp_path / "a") as a, \
            harness.UnoSim(*build_1m, tmp_path / "b") as b:
        assert a.port != b.port and Path(a.port).exists() and Path(b.port).exists()
        with harness.DeviceLink(a.port) as link_a, harness.DeviceLink(b.port) as link_b:
            link_a.send(step_run(11, n=50, period_us=1000, block=10, level=30))
            link_b.send(step_run(22, n=80, period_us=1000, block=10, level=-30))
            _, done_a, _ = collect_experiment(link_a, timeout=3.0)
            _, done_b, _ = collect_experiment(link_b, timeout=3.0)
    assert (done_a.experiment_id, done_a.n_samples) == (11, 50)
    assert (done_b.experiment_id, done_b.n_samples) == (22, 80)
