"""The slcan adapter emulator: its Lawicel codec, and the CAN transport end to end against it
in another process (``motorid emulate --slcan``, ``motorid run --can slcan:...``), through
motorid's slcan reader and, on request, python-can's own.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from motorid.config import load_config
from motorid.emulator.can_node import CanNode
from motorid.emulator.device import EmulatedDevice
from motorid.emulator.slcan import SlcanAdapter, encode_frame
from motorid.protocol.can import CanFrame
from motorid.session import load_session
from motorid.signals import PRBS
from motorid.transport import ExperimentRequest, HandshakeTimeout, LinkLost
from motorid.transport.can import CanTransport

pytestmark = pytest.mark.can

NO_SLEEP = {"sleep_after_open": 0}  # the emulated adapter does not reset when opened


def _adapter(node: int = 0) -> SlcanAdapter:
    return SlcanAdapter(CanNode(EmulatedDevice(), node), bus_bitrate=1_000_000)


# -- the Lawicel codec ----------------------------------------------------------------------
def test_adapter_answers_the_commands_python_can_sends():
    a = _adapter()
    assert a.feed(b"C\r", 0.0) == b"\a"          # not open yet
    assert a.feed(b"S8\r\r", 0.0) == b"\r\r"     # bitrate, then python-can's empty command
    assert a.feed(b"O\r", 0.0) == b"\r" and a.on_bus
    assert a.feed(b"S6\r", 0.0) == b"\a"          # no bitrate change while open
    assert a.feed(b"V\rN\rF\r", 0.0) == b"V1013\rNM0ID\rF00\r"
    assert a.feed(b"Q\r", 0.0) == b"\a"
    assert a.feed(b"t0011", 0.0) == b""           # bytes split across reads
    info = a.feed(b"02\r", 0.0)                   # HELLO(2) → a v2 INFO in 5 frames
    assert info.split(b"\r")[:6] == [b"z", b"t00C864000000" b"40420F00",
                                     b"t00D8" b"0040" b"FF00" b"E02E" b"20" b"00",
                                     b"t0173" b"0F" b"0001",
                                     b"t0188" b"8813" b"0A" b"B900" b"C409" b"01",
                                     b"t0028" b"02" b"00" b"02" b"00" b"0024F400"]
    assert a.feed(b"t00120100\r", 0.0) == b"z\rt00720103\r"  # 2-byte HELLO → NACK
    assert a.feed(b"t01F0\r", 0.0) == b"z\rt00721F02\r"  # unknown command → NACK
    assert a.feed(b"T000000010\rr0010\r", 0.0) == b"Z\rz\r"  # not motorid frames
    assert a.feed(b"t0012zz\r", 0.0) == b"\a"     # bad hex
    assert a.feed(b"C\rt0010\r", 0.0) == b"\r\a"  # closed: cannot transmit


def test_received_frames_are_t_lines_with_optional_time_stamps():
    assert encode_frame(CanFrame(0x0B3, bytes([1, 0xAB]))) == b"t0B3201AB\r"
    assert encode_frame(CanFrame(0x7FF, b""), timestamp_ms=61_234) == b"t7FF004D2\r"
    a = _adapter(node=2)
    a.feed(b"Z1\rS8\rO\r", 0.0)
    # the node's heartbeat at 1.5 s (v2: its stream part first, then time_us 1,500,000 and
    # state idle), each with the time stamp
    assert a.poll(1.5) == b"t0594" b"0000" b"0000" b"05DC\r" b"t0455" b"60E31600" b"00" b"05DC\r"


def test_a_wrong_bitrate_lets_nothing_through_and_reports_bus_errors():
    a = _adapter()
    a.feed(b"S6\rO\r", 0.0)  # 500 kbit/s on a 1 Mbit/s bus
    assert not a.on_bus
    assert a.feed(b"t0011" b"01\r", 0.0) == b"z\r"  # sent, but nobody hears it
    assert a.poll(1.0) == b""
    assert a.feed(b"F\r", 0.0) == b"FA0\r"


# -- across processes -----------------------------------------------------------------------
def _start_emulator(*extra: str, cli: bool = False) -> tuple[subprocess.Popen, str]:
    if cli:
        exe = shutil.which("motorid")
        assert exe, "the motorid console script is not installed (pip install -e .)"
        cmd = [exe, "emulate", "--slcan", *extra]
    else:
        cmd = [sys.executable, "-m", "motorid.emulator.slcan", *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline().strip()
    if not line.startswith("/dev/"):
        proc.kill()
        pytest.fail(f"emulator printed {line!r} instead of a pty path: {proc.stderr.read()}")
    return proc, line


@pytest.fixture
def emulator(request):
    procs: list[subprocess.Popen] = []

    def start(*extra: str, cli: bool = False) -> tuple[subprocess.Popen, str]:
        proc, path = _start_emulator(*extra, cli=cli)
        procs.append(proc)
        return proc, path

    yield start
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
        p.wait(timeout=5)
        p.stdout.close()
        p.stderr.close()


def test_python_can_slcan_end_to_end_with_a_lost_frame(emulator):
    _, pty = emulator("--node", "5", "--lose-sample", "123")
    request = ExperimentRequest(0, 0.001, 500, PRBS(high=6.0, low=-6.0, order=7), 10.0, 32)
    with CanTransport(f"slcan:{pty}", node=5, bitrate=1_000_000,
                      bus_options=NO_SLEEP) as tr:
        assert tr.info.name == f"CAN node 5 on slcan:{pty}"
        # the acceptance filter passes node 5's ids 0x0A0..0x0BF only
        assert tr._bus.filters == [{"can_id": 0x0A0, "can_mask": 0x7E0, "extended": False}]
        blocks = list(tr.run(request))
    stats = tr.last_stats
    assert (stats.n_received, stats.gaps, stats.missing_samples) == (499, 1, 1)
    assert stats.done_reason == "complete" and stats.link["bad_frames"] == 0
    u = np.concatenate([b.u for b in blocks])
    expected = PRBS(high=6.0, low=-6.0, order=7).duty(500, 12.0, 255) * 12.0 / 255
    np.testing.assert_allclose(u, np.delete(expected, 123))


def test_python_cans_own_slcan_reader_stays_selectable(emulator):
    _, pty = emulator("--node", "4", "--lose-sample", "40")
    request = ExperimentRequest(0, 0.002, 200, PRBS(high=6.0, low=-6.0, order=7), 10.0, 20)
    with CanTransport(f"slcan:{pty}", node=4, bitrate=1_000_000,
                      bus_options={**NO_SLEEP, "slcan_reader": "python-can"}) as tr:
        assert type(tr._bus).__module__ == "can.interfaces.slcan"
        blocks = list(tr.run(request))
    stats = tr.last_stats
    assert (stats.n_received, stats.gaps, stats.missing_samples) == (199, 1, 1)
    assert [b.k0 for b in blocks][:4] == [0, 20, 41, 60]  # sample 40's frame was lost


def test_wrong_bitrate_is_a_handshake_timeout_that_names_the_bitrate(emulator):
    _, pty = emulator("--node", "1")
    tr = CanTransport(f"slcan:{pty}", node=1, bitrate=500_000, bus_options=NO_SLEEP,
                      handshake_timeout=0.4)
    with pytest.raises(HandshakeTimeout, match="CAN node 1 on slcan:.*bitrate"):
        tr.open()


def test_killing_the_adapter_mid_run_is_link_lost_within_a_second(emulator):
    proc, pty = emulator("--node", "2")
    request = ExperimentRequest(0, 0.001, 3000, PRBS(high=6.0, low=-6.0), 10.0, 32)
    with CanTransport(f"slcan:{pty}", node=2, bitrate=1_000_000, bus_options=NO_SLEEP) as tr:
        received = 0
        with pytest.raises(LinkLost) as err:
            for block in tr.run(request):
                received += len(block)
                if received >= 300 and proc.poll() is None:
                    proc.kill()
                    killed = time.monotonic()
        assert time.monotonic() - killed < 1.0
    assert "\n" not in str(err.value) and "CAN node 2" in str(err.value)
    assert tr.last_stats.n_received == received >= 300


@pytest.mark.slow
def test_motorid_run_over_slcan_from_the_readme(emulator, tmp_path):
    _, pty = emulator("--config", "can", cli=True)
    env = {**os.environ, "CAN_CONFIG": json.dumps(NO_SLEEP)}
    run = subprocess.run(
        [shutil.which("motorid"), "run", "--can", f"slcan:{pty}", "--bitrate", "1000000",
         "--config", "can", "--experiments", "2", "--samples", "600", "--out", str(tmp_path),
         "--quiet", "--no-plots"],
        capture_output=True, text=True, timeout=60, env=env)
    assert run.returncode == 0, run.stderr
    (folder,) = [p for p in Path(tmp_path).iterdir() if p.is_dir()]
    data = load_session(folder)
    assert data.status == "complete"
    assert data.meta["samples"]["received"] == 1200 and data.meta["gaps"]["total"] == 0
    assert data.meta["transport"]["device"]["encoder_cpr"] == 16384
    models = json.loads((folder / "models.json").read_text())["models"]
    motor = load_config("can").sim.motor
    theta_true, *_ = motor.discretize(0.001).arx_theta("mean_speed")
    theta = np.array(models["oe"]["theta"])
    np.testing.assert_allclose(theta, theta_true, atol=0.005)
    gain = theta[2:].sum() / (1 + theta[:2].sum())
    assert gain == pytest.approx(theta_true[2:].sum() / (1 + theta_true[:2].sum()), rel=1e-3)
