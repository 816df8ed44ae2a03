"""The Uno firmware: build limits, its host unit tests, and the real ELF under simavr.

The protocol-level tests talk to the firmware running in ``firmware/sim``'s uno-sim harness
through its pty, with pyserial and motorid's own codec (protocol v2), and check bytes and
timing a host relies on: NACK for a bad CRC or an unknown type while the experiment carries
on, the host-silence watchdog in open and closed loop (the harness sees the duty drop to 0,
the host gets FAULT then and again on reconnect), a transmit overflow counted in DONE rather
than hidden, DONE's receive-overflow and quadrature-error counters against what the harness
made happen, the duty limit on the pins, and ``make flash`` without avrdude.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from backends import load_harness
from conftest import require, require_tools

from motorid.protocol.messages import (
    Ack,
    Capability,
    Channel,
    Control,
    DeviceHeartbeat,
    Done,
    DoneReason,
    ErrorCode,
    ExcitationKind,
    Fault,
    FaultCode,
    Heartbeat,
    Hello,
    Info,
    Mode,
    Nack,
    Run,
    Samples,
    Setpoints,
    Stop,
)

pytestmark = [pytest.mark.serial, pytest.mark.firmware]

harness = load_harness()


def require_firmware_toolchain() -> None:
    """avr-gcc, simavr and the libsimavr headers, or skip (fail under CI)."""
    require_tools("avr-gcc", "avr-objcopy", "avr-size", "avr-nm", "simavr", "make", "gcc")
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
        elif msg is not None and not isinstance(msg, DeviceHeartbeat):
            others.append(msg)
    raise AssertionError(f"no DONE within {timeout} s ({len(samples)} SAMPLES, {others})")


def step_run(experiment_id: int, n: int, period_us: int, block: int, level: int,
             timeout_ms: int = 0, **kw) -> Run:
    return Run(experiment_id=experiment_id, sample_period_us=period_us, n_samples=n,
               block_size=block, limit_duty=256, host_timeout_ms=timeout_ms,
               kind=ExcitationKind.STEP, delay=0, high=level, **kw)


def rows(samples: list[Samples], column: str = "u") -> np.ndarray:
    return np.concatenate([getattr(s, column) for s in samples]).astype(np.int64)


# -- build ---------------------------------------------------------------------------------

def test_firmware_builds_warning_free_within_uno_limits(build_1m):
    elf, _ = build_1m
    flags = (elf.parent / "config.txt").read_text()
    assert "-Os" in flags and "-Wall -Wextra -Werror" in flags
    assert "-mmcu=atmega328p" in flags and "-DBAUD=1000000UL" in flags
    assert "-DDEVICE_CURRENT_SENSE=1u" in flags  # the harness's board has a current sensor
    assert (elf.parent / "motorid-uno.hex").read_text().startswith(":")
    size = harness.firmware_size(elf.parent)
    assert 0 < size["flash"] <= 8192
    assert 0 < size["ram"] <= 1024


def test_core_host_tests_pass_under_sanitizers(tmp_path):
    require_tools("gcc", "make")
    done = subprocess.run(["make", "-s", "-C", str(harness.FIRMWARE), f"BUILD={tmp_path}", "test"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    out = done.stdout
    # every vector of tests/vectors, both versions' framing
    assert "frame vectors (init 0x0000): 18" in out and "frame vectors (init 0xffff): 46" in out
    assert "crc vectors (init 0x0000): 5" in out and "crc vectors (init 0xffff): 8" in out
    assert "framing rejects: 10" in out and "wire vectors: 46" in out
    assert "excitation vectors: 18" in out
    assert "speed loop vectors: 10 cases, 836 samples" in out
    assert "excitation cases: 19" in out  # PRBS orders 2..16 and steps vs signals.py
    assert ", 0 failed" in out


def test_the_unos_speed_loop_follows_the_vectors_on_a_simulated_atmega(tmp_path):
    # avr/speed_loop.S (the Uno's) and core/speed_loop.c built for the AVR, in simavr; and the
    # Uno's framing assembly against the C
    require_firmware_toolchain()
    done = subprocess.run(["make", "-s", "-C", str(harness.FIRMWARE), f"BUILD={tmp_path}",
                           "test-avr"], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    out = done.stdout
    assert "asm: speed loop vectors on the AVR: 10 cases, 836 samples, 1 trips, 0 failed" in out
    assert "c: speed loop vectors on the AVR: 10 cases, 836 samples, 1 trips, 0 failed" in out
    assert "asm: assembly against C on the AVR: 300 sequences" in out
    # avr/frame_put.S (the Uno's framing) against core/frame.c's C, frame by frame
    assert "frame_put assembly against C on the AVR: 2000 frames, 253882 payload bytes, " \
        "0 failed" in out
    assert out.count(" 0 failed") == 4


def test_make_flash_without_avrdude_names_the_package_in_one_line(tmp_path):
    require_tools("make")
    env = dict(os.environ, PATH=str(tmp_path))  # nothing to run on PATH: no avrdude
    done = subprocess.run(["/usr/bin/make", "-C", str(harness.FIRMWARE), f"BUILD={tmp_path}",
                           "flash", "PORT=/dev/null"], capture_output=True, text=True, env=env)
    assert done.returncode != 0
    errors = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(errors) == 1, done.stderr
    assert "sudo apt-get install avrdude" in errors[0] and "Arduino IDE" in errors[0]
    assert "Error 127" not in done.stdout + done.stderr
    assert not (tmp_path / "motorid-uno.hex").exists()  # nothing was built first


# -- the real ELF in simavr, byte by byte -------------------------------------------------

def test_hello_answers_info_with_the_boards_calibration(rig):
    with harness.DeviceLink(rig.port) as link:
        link.send(Hello())
        info = link.expect(Info)
    stats = rig.stop()
    # the hardware watchdog is armed as the firmware runs: WDE set, 250 ms (WDP2), no WDIE
    assert stats["wdtcsr"] & 0b0110_1111 == 0b0000_1100
    sensor = harness.SENSOR
    assert info == Info(protocol_version=2, fw_major=0, fw_minor=2, fw_patch=0,
                        clock_hz=16_000_000, min_period_us=200, max_period_us=32767,
                        encoder_cpr=harness.ENCODER_CPR, pwm_max=256, supply_mv=12000,
                        max_block=32, last_fault=0,
                        capabilities=Capability.CURRENT | Capability.STREAM
                        | Capability.CLOSED_LOOP | Capability.CONTINUOUS,
                        setpoint_buffer=64, current_ref_mv=sensor.ref_mv, current_adc_bits=10,
                        current_mv_per_a=sensor.mv_per_a, current_zero_mv=sensor.zero_mv,
                        current_sense=sensor.sense)
    # what the firmware's static RAM leaves the stack, and what it used of it
    assert 0 < stats["stack_bytes"] < 2048 - 1024


def test_bad_crc_and_unknown_type_are_nacked_and_the_experiment_carries_on(rig):
    with harness.DeviceLink(rig.port) as link:
        link.send(Hello())
        link.expect(Info)
        link.send(step_run(5, n=400, period_us=1000, block=20, level=100))
        assert link.expect(Ack) == Ack(acked_type=0x03)
        link.send_payload(Heartbeat().pack(2), corrupt_crc=True)
        link.send_payload(bytes([0x1F, 1, 2, 3]))
        samples, done, others = collect_experiment(link, timeout=3.0)
    nacks = [m for m in others if isinstance(m, Nack)]
    assert nacks == [Nack(rejected=0, error=ErrorCode.BAD_CRC),
                     Nack(rejected=0x1F, error=ErrorCode.UNKNOWN_TYPE)]
    assert done == Done(experiment_id=5, n_samples=400, n_blocks=20, overruns=0, tx_dropped=0,
                        reason=DoneReason.COMPLETE, rx_overflows=0, quadrature_errors=0,
                        underruns=0)
    assert [s.seq for s in samples] == list(range(20))
    assert [s.k0 for s in samples] == list(range(0, 400, 20))
    assert np.array_equal(rows(samples), np.full(400, 100))
    # device time: sample k at t0 + k · period, exactly
    t0 = np.array([s.t0_us for s in samples], dtype=np.int64)
    assert np.array_equal(np.diff(t0), np.full(19, 20 * 1000))


def _silence_then_reconnect(rig, run: Run, control: Control | None = None) -> None:
    """Run without heartbeats: the output goes to 0 500..600 ms after the host's last byte,
    FAULT(HOST_TIMEOUT) and DONE(FAULT) follow, and the next HELLO hears of it again."""
    with harness.DeviceLink(rig.port) as link:
        link.send(Hello())
        link.expect(Info)
        if control is not None:
            link.send(control)
            assert link.expect(Ack) == Ack(acked_type=0x15)
        link.send(run)
        link.expect(Ack)
        samples, done, others = collect_experiment(link, timeout=3.0, heartbeat=False)
    assert others[-1:] == [Fault(code=FaultCode.HOST_TIMEOUT, time_us=others[-1].time_us)]
    assert done.reason == DoneReason.FAULT and 450 <= done.n_samples <= 520
    assert sum(len(s) for s in samples) == done.n_samples  # what was measured is delivered

    # the zero after 0.4 s of silence (a closed loop's duty may pass 0 before); the harness
    # measures the duty over 1.024 ms windows: off.sim_us is the window's end
    off = rig.wait_duty(lambda c: c.duty == 0 and c.sim_us - c.last_rx_us > 400_000)
    silence_us = off.sim_us - off.last_rx_us
    assert 500_000 <= silence_us <= 600_000, f"output zeroed {silence_us} us after the host"
    assert not [c for c in rig.duty_changes() if c.sim_us > off.sim_us and c.duty != 0]

    with harness.DeviceLink(rig.port) as link:  # the host comes back
        link.send(Hello())
        info = link.expect(Info)
        fault = link.expect(Fault)
    assert info.last_fault == FaultCode.HOST_TIMEOUT
    assert fault.code == FaultCode.HOST_TIMEOUT


def test_host_silence_zeroes_the_output_within_600_ms_and_faults_on_reconnect(rig):
    _silence_then_reconnect(rig, step_run(9, n=5000, period_us=1000, block=32, level=128))


def test_host_silence_zeroes_the_output_in_closed_loop_too(rig):
    # the loop drives the motor toward 20 counts a period; the watchdog is the same
    run = Run(experiment_id=10, sample_period_us=1000, n_samples=5000, block_size=32,
              limit_duty=200, host_timeout_ms=0, kind=ExcitationKind.STEP, high=16 * 20,
              mode=Mode.CLOSED_LOOP, channels=Channel.SETPOINT)
    _silence_then_reconnect(rig, run, Control(kp=64, ki=8, shift=6))


def test_host_silence_zeroes_the_output_in_a_streamed_run_too(rig):
    # no SETPOINTS come: every sample is an underrun, at an underrun duty that drives the
    # motor, until the watchdog (the same as in any run) zeroes it
    run = Run(experiment_id=11, sample_period_us=1000, n_samples=5000, block_size=32,
              limit_duty=200, host_timeout_ms=0, kind=ExcitationKind.STREAM, underrun_duty=120)
    _silence_then_reconnect(rig, run)


def test_the_limit_applies_to_streamed_values_and_to_the_underrun_duty(rig):
    with harness.DeviceLink(rig.port) as link:
        link.send(Hello())
        link.expect(Info)
        run = Run(experiment_id=12, sample_period_us=1000, n_samples=200, block_size=25,
                  limit_duty=100, host_timeout_ms=0, kind=ExcitationKind.STREAM, delay=20,
                  underrun_duty=-250)
        link.send(run)
        link.expect(Ack)
        # the values of samples 20..59 (the delay's 20 ms are zeros), before they are due and
        # within the 64 samples ahead that the device's ring takes
        link.send(Setpoints(experiment_id=12, k0=20,
                            values=np.r_[np.full(20, 240), np.full(20, -30)].astype(np.int16)))
        samples, done, _ = collect_experiment(link, timeout=3.0)
    assert done.reason == DoneReason.COMPLETE and done.n_samples == 200
    # 240 and the underrun duty -250 beyond the limit of 100: clamped; the last 140 underrun
    assert np.array_equal(rows(samples), np.r_[np.zeros(20), np.full(20, 100), np.full(20, -30),
                                               np.full(140, -100)])
    assert done.underruns == 140 and samples[-1].underruns == 140
    # on the pins (1.024 ms windows): never beyond the limit
    off = rig.wait_duty(lambda c: c.sim_us > 100_000 and c.duty == 0)
    assert all(-101 <= c.duty <= 101 for c in rig.duty_changes() if c.sim_us <= off.sim_us)


def test_transmit_overflow_is_counted_in_done_never_silent(build_115k, tmp_path):
    # 5 kHz in blocks of 32 is 23.4 kB/s; 115,200 baud carries 11.5 kB/s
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
                  high=-200)
        link.send(run)
        link.expect(Ack)
        samples, done, _ = collect_experiment(link, timeout=3.0)
    assert done.reason == DoneReason.COMPLETE and done.n_samples == 200
    assert np.array_equal(rows(samples), np.r_[np.zeros(20), np.full(180, -100)])
    # What the bridge got, measured on the pins by the harness as the mean duty of each
    # 1.024 ms window, logged when it changes. The 180 ms step covers at least 173 whole
    # windows and at most two partial ones (between 0 and -100). A whole window reads -100,
    # or a count off now and then (simavr's compare output moves an edge of the odd PWM
    # period): so every logged duty lies in [-101, 0], and the duty is within a count of
    # -100 for 180 ms less two windows at most, wherever the step falls on the window grid.
    window_us = 1024
    on = rig.wait_duty(lambda c: abs(c.duty + 100) <= 1)
    off = rig.wait_duty(lambda c: c.sim_us > on.sim_us and c.duty == 0)
    changes = [c for c in rig.duty_changes() if c.sim_us <= off.sim_us]
    assert all(-101 <= c.duty <= 0 for c in changes), [c.duty for c in changes]
    # each change's sim_us is the end of its window; its duty holds until the next change
    ends = [c.sim_us for c in changes]
    at_limit_us = sum(ends[i + 1] - ends[i] for i, c in enumerate(changes[:-1])
                      if abs(c.duty + 100) <= 1)
    assert 180_000 - 2 * window_us <= at_limit_us <= 180_000, at_limit_us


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
    assert ack == Ack(acked_type=0x04)
    on = rig.wait_duty(lambda c: c.duty == 200)
    off = rig.wait_duty(lambda c: c.duty == 0 and c.sim_us > on.sim_us)
    # the STOP frame reaches the firmware 5 bytes x 10 us after its first byte entered the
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


# -- DONE's counters against what the harness made happen --------------------------------

def test_done_counts_the_one_illegal_quadrature_transition_the_harness_made(build_1m, tmp_path):
    with harness.UnoSim(*build_1m, tmp_path / "rig", encoder_jump_s=0.5) as rig, \
            harness.DeviceLink(rig.port) as link:
        link.send(Hello())
        link.expect(Info)
        link.send(step_run(6, n=1500, period_us=1000, block=25, level=60))  # 0.2 .. 1.7 s
        link.expect(Ack)
        samples, done, _ = collect_experiment(link, timeout=4.0)
    stats = rig.stats
    assert stats["quadrature_errors"] == stats["encoder_jumps"] == 1
    assert done.quadrature_errors == 1 and done.rx_overflows == 0
    assert done.reason == DoneReason.COMPLETE and done.n_samples == 1500


def test_done_counts_the_receive_overflows_of_a_flood(build_1m, tmp_path):
    # the current and setpoint columns in blocks of 29 rows of 8 bytes: packing a block keeps
    # the main loop over a millisecond from the receive ring, while 20 kB of line noise (no
    # frame delimiter but the last byte) arrive back to back at 1 Mbaud
    with harness.UnoSim(*build_1m, tmp_path / "rig") as rig, \
            harness.DeviceLink(rig.port) as link:
        link.send(Hello())
        link.expect(Info)
        link.send(Control(kp=64, ki=8, shift=6))
        link.expect(Ack)
        link.send(Run(experiment_id=7, sample_period_us=1000, n_samples=1000, block_size=29,
                      limit_duty=128, host_timeout_ms=0, kind=ExcitationKind.SQUARE, low=-160,
                      high=160, clock_period=100, mode=Mode.CLOSED_LOOP,
                      channels=Channel.CURRENT | Channel.SETPOINT))
        link.expect(Ack)
        first = link.expect(Samples)
        link.send_bytes(b"\x55" * 20_000 + b"\x00")
        samples, done, others = collect_experiment(link, timeout=6.0)
        samples.insert(0, first)
    stats = rig.stats
    assert done.reason == DoneReason.COMPLETE and done.n_samples == 1000
    assert done.rx_overflows > 0
    # the firmware's own counter (read from its RAM by the harness) moved only in this run
    assert done.rx_overflows == stats["rx_overflows"]
    assert done.tx_dropped == 0 and done.overruns == 0
    assert sum(len(s) for s in samples) == 1000  # the flood cost no sample
