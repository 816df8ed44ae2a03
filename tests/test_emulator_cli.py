"""``motorid emulate --serial``: the pty path first on stdout, then served until killed."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from motorid.emulator.cli import add_arguments, device_from_args
from motorid.motor import PAPER_MOTOR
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


def test_emulate_serial_prints_the_pty_path_first_and_serves_until_killed():
    proc = subprocess.Popen([sys.executable, "-m", "motorid.emulator.cli", "--serial",
                             "--encoder-cpr", "1000"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/pts/")
        for _ in range(2):  # two hosts one after the other
            with SerialTransport(path) as tr:
                assert tr.info.encoder_cpr == 1000
        assert proc.poll() is None
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=5)
    assert proc.returncode == 0
    assert out == ""
    assert f"serving on {path}" in err


def test_emulate_slcan_is_dispatched_to_the_can_adapter():
    proc = subprocess.Popen([sys.executable, "-m", "motorid.emulator.cli", "--slcan",
                             "--node", "3"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip().startswith("/dev/pts/")
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=5)
    assert "node 3" in err


def test_node_out_of_range_is_refused():
    with pytest.raises(ValueError, match="--node 64 is outside 0..63"):
        device_from_args(parse("--slcan", "--node", "64"))
