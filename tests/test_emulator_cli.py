"""``motorid emulate``: the pty path first on stdout, then served until a signal stops it."""

from __future__ import annotations

import argparse
import os
import select
import signal
import subprocess
import sys
import time

import pytest

from motorid.emulator.cli import add_arguments, device_from_args
from motorid.motor import PAPER_MOTOR
from motorid.signals import PRBS
from motorid.transport import ExperimentRequest, LinkLost
from motorid.transport.serial import SerialTransport


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_serial_and_slcan_are_exclusive_and_one_is_required(capsys):
    for argv in ([], ["--serial", "--slcan"]):
        with pytest.raises(SystemExit):
            parse(*argv)
    assert "--serial" in capsys.readouterr().err


def test_device_options_build_the_device():
    dev = device_from_args(parse("--serial", "--config", "uno", "--J", "3e-5",
                                 "--stall-at", "7", "--drop-block", "2", "--drop-block", "5",
                                 "--protocol-version", "9"))
    assert dev.motor.J == 3e-5 and dev.motor.R == 3.0  # the uno motor with J overridden
    assert (dev.encoder_cpr, dev.pwm_max, dev.supply_mv) == (4000, 255, 12000)
    assert dev.faults.stall_at == 7 and dev.faults.drop_blocks == {2, 5}
    assert dev.info().protocol_version == 9
    paper = device_from_args(parse("--serial"))
    assert paper.motor == PAPER_MOTOR and paper.encoder_cpr == 16384


def test_bad_option_values_are_refused(capsys):
    with pytest.raises(SystemExit):
        parse("--serial", "--corrupt-every", "0")
    assert "expected a number ≥ 1" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--supply 70 V"):
        device_from_args(parse("--serial", "--supply", "70"))


def _emulate(*argv: str) -> tuple[subprocess.Popen, str]:
    """``motorid emulate`` in a process of its own, and the pty path it printed first."""
    proc = subprocess.Popen([sys.executable, "-m", "motorid.emulator.cli", *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, proc.stdout.readline().strip()


def test_emulate_serial_prints_the_pty_path_first_and_serves_until_killed():
    proc, path = _emulate("--serial", "--encoder-cpr", "1000")
    try:
        assert path.startswith("/dev/pts/")
        for _ in range(2):  # two hosts one after the other
            with SerialTransport(path) as tr:
                assert tr.info.encoder_cpr == 1000
        assert proc.poll() is None
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=5)
    assert proc.returncode == 143  # 128 + SIGTERM: stopped by the signal, cleanly
    assert out == ""
    assert f"serving on {path}" in err
    assert err.splitlines()[-1] == "motorid emulator: stopped by SIGTERM"


def test_emulate_slcan_is_dispatched_to_the_can_adapter():
    # the emulator writes its stderr line before the path: once the path is read, the
    # line is in the pipe, however soon the signal follows
    proc, path = _emulate("--slcan", "--node", "3")
    try:
        assert path.startswith("/dev/pts/")
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=5)
    assert proc.returncode == 143
    assert f"slcan adapter on {path}, node 3 at 1000000 bit/s" in err


@pytest.mark.parametrize("mode", ["--serial", "--slcan"])
@pytest.mark.parametrize("sig, status", [(signal.SIGTERM, 143), (signal.SIGHUP, 129),
                                         (signal.SIGINT, 130)])
def test_a_signal_stops_the_emulator_cleanly_with_128_plus_its_number(mode, sig, status):
    proc, path = _emulate(mode)
    host = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)  # a host has it open
    try:
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=5)
        # the emulator closed its side: the host's end hangs up (end of file or EIO)
        assert select.select([host], [], [], 1.0)[0]
        assert _hung_up(host)
    finally:
        os.close(host)
    assert proc.returncode == status
    assert out == ""  # the path was the only line
    lines = err.splitlines()
    assert lines[0].startswith("motorid emulator: s") and path in lines[0]
    assert lines[-1] == f"motorid emulator: stopped by {sig.name}"
    assert "Traceback" not in err and len(lines) == (2 if mode == "--serial" else 3)
    if mode == "--slcan":  # what the adapter passed on and dropped
        assert lines[1].startswith("motorid emulator: slcan adapter: 0 frames of the node")


def _hung_up(fd: int) -> bool:
    """Whether the pty ``fd`` lost its other side: a read gives end of file or EIO."""
    try:
        return os.read(fd, 1) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True


def test_sigterm_mid_run_is_link_lost_at_the_host_within_a_second_with_every_block_before():
    proc, path = _emulate("--serial")
    request = ExperimentRequest(1, 0.001, 5000, PRBS(high=6.0, low=-6.0), 10.0, 20)
    received, signalled = 0, None
    try:
        with SerialTransport(path) as tr, pytest.raises(LinkLost) as lost:
            for block in tr.run(request):
                assert block.k0 == received  # nothing skipped before the signal
                received += len(block)
                if received >= 500 and signalled is None:
                    proc.send_signal(signal.SIGTERM)
                    signalled = time.monotonic()
        assert time.monotonic() - signalled < 1.0
    finally:
        _, err = proc.communicate(timeout=5)
    assert proc.returncode == 143 and "stopped by SIGTERM" in err
    assert "\n" not in str(lost.value)
    assert tr.last_stats.n_received == received >= 500


def test_fault_rate_is_a_probability_and_only_for_the_serial_link(capsys):
    with pytest.raises(SystemExit):
        parse("--serial", "--fault-rate", "1.5")
    assert "--fault-rate: expected a number in 0..1, got 1.5" in capsys.readouterr().err
    assert parse("--serial", "--fault-rate", "1e-4").fault_rate == 1e-4
    proc = subprocess.run([sys.executable, "-m", "motorid.emulator.cli", "--slcan",
                           "--fault-rate", "0.01"], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr == ("motorid emulate: --fault-rate is a fault of the serial link; use "
                           "it with --serial (with --slcan, --lose-sample loses CAN frames)\n")


def test_node_out_of_range_is_refused():
    with pytest.raises(ValueError, match="--node 64 is outside 0..63"):
        device_from_args(parse("--slcan", "--node", "64"))


def test_device_time_leaves_out_the_time_the_emulator_was_not_scheduled(monkeypatch):
    import motorid.emulator.clock as clock_module

    wall = [100.0]
    monkeypatch.setattr(clock_module.time, "monotonic", lambda: wall[0])

    def late_select(rlist, wlist, xlist, timeout):  # woken 0.5 s past the timeout
        wall[0] += timeout + 0.5
        return [], [], []

    monkeypatch.setattr(clock_module.select, "select", late_select)
    clock = clock_module.EmulatorClock(start_time=10.0, time_scale=2.0)
    clock.wait([], [], 0.05)
    assert clock.paused == pytest.approx(0.5 - clock_module.OVERSLEEP_MARGIN)
    assert clock.now() == pytest.approx(10.0 + 2.0 * (0.05 + clock_module.OVERSLEEP_MARGIN))


def test_a_stopped_emulator_process_resumes_without_tripping_its_watchdog():
    """SIGSTOP for 0.8 s mid-run (longer than the device's 0.5 s host-silence watchdog, as a
    loaded machine may do): the host's heartbeats were on time, so the run completes."""
    proc, path = _emulate("--serial")
    request = ExperimentRequest(5, 0.001, 2000, PRBS(high=6.0, low=-6.0), 10.0, 20)
    received = 0
    try:
        with SerialTransport(path, stall_timeout=3.0) as tr:
            for block in tr.run(request):
                received += len(block)
                if received == 600:
                    proc.send_signal(signal.SIGSTOP)
                    time.sleep(0.8)  # the fault itself: how long the process is stopped
                    proc.send_signal(signal.SIGCONT)
            stats = tr.last_stats
    finally:
        proc.terminate()
        proc.communicate(timeout=5)
    assert (stats.n_received, stats.gaps, stats.done_reason) == (2000, 0, "complete")
