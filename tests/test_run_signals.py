"""SIGTERM and SIGHUP stop ``motorid run`` as Ctrl+C does (issue 12, item 2): STOP to the
device, the output zeroed, the session marked ``aborted`` with its counts, exit 143 / 129.

The device is the emulator, served on a pty from this process, so the test sees what reached
it: a STOP that ends the experiment (``stopped``), not the host-silence watchdog (a FAULT
0.5 s after the host went quiet). Every wait is on an event: a line of the process's output,
rows in ``samples.csv``, the process's exit.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from motorid.cli import main
from motorid.emulator.device import EmulatedDevice
from motorid.emulator.serial_pty import PtyDeviceServer
from motorid.protocol.messages import DoneReason, Stop

pytestmark = pytest.mark.serial

CODES = {signal.SIGTERM: 143, signal.SIGHUP: 129}


class WatchedDevice(EmulatedDevice):
    """The emulated device, keeping what it was told and how each experiment ended."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.stops: list[float] = []
        self.endings: list[str] = []
        self.lock = threading.Lock()

    def receive(self, msg, now):
        if isinstance(msg, Stop):
            with self.lock:
                self.stops.append(time.monotonic())
        return super().receive(msg, now)

    def _finish(self, exp, reason):
        with self.lock:
            self.endings.append(DoneReason(reason).name.lower())
        return super()._finish(exp, reason)


@pytest.fixture
def device():
    from motorid.config import load_config

    sim = load_config("uno").sim
    dev = WatchedDevice(motor=sim.motor, encoder_cpr=4000, rig=sim.rig, seed=1)
    server = PtyDeviceServer(dev)
    stop = threading.Event()
    thread = threading.Thread(target=server.serve_forever, args=(stop,), daemon=True)
    thread.start()
    yield dev, server.path
    stop.set()
    thread.join(timeout=10)
    server.close()


def _start(args: list[str], cwd: Path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return subprocess.Popen([sys.executable, "-m", "motorid", "run", *args, "--out", "s",
                             "--no-plots"], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def _session_line(proc: subprocess.Popen) -> Path:
    """Read stderr up to ``session <folder>`` (printed once the session exists)."""
    seen = []
    for line in proc.stderr:
        seen.append(line)
        if line.startswith("session "):
            return Path(line.split(" ", 1)[1].strip())
    raise AssertionError(f"no session line; exit {proc.wait()}: {''.join(seen)}")


def _wait_rows(csv: Path, rows: int, proc: subprocess.Popen, timeout: float = 60) -> None:
    """Until samples.csv holds ``rows`` samples (the writer flushes every block)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with open(csv, "rb") as f:
            if f.read().count(b"\n") > rows:
                return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError(f"fewer than {rows} rows in {csv} after {timeout} s")


def _finish(proc: subprocess.Popen) -> tuple[int, str]:
    try:
        _, rest = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    return proc.returncode, rest


def _rows(csv: Path) -> np.ndarray:
    return np.loadtxt(csv, delimiter=",", skiprows=1, ndmin=2)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_stops_the_device_and_keeps_the_session(device, tmp_path, sig):
    dev, port = device
    proc = _start(["--port", port, "--config", "uno", "--experiments", "20", "--yes"],
                  tmp_path)
    folder = tmp_path / _session_line(proc)
    _wait_rows(folder / "samples.csv", 300, proc)
    sent = time.monotonic()
    proc.send_signal(sig)
    code, err = _finish(proc)
    assert code == CODES[sig], err
    assert "Traceback" not in err
    name = signal.Signals(sig).name
    assert f"terminated by {name}: output zeroed" in err
    # the device heard STOP after the signal, and an experiment in progress ended by it,
    # not by its watchdog (which would have ended it with a fault)
    assert [t for t in dev.stops if t >= sent], dev.stops
    rows = _rows(folder / "samples.csv")
    if len(rows) % 1000:  # the signal came during an experiment, not in a rest
        assert dev.endings[-1] == "stopped", dev.endings
    assert "fault" not in dev.endings
    meta = json.loads((folder / "session.json").read_text())
    assert meta["status"] == "aborted" and meta["error"] == f"terminated by {name}"
    assert meta["samples"]["received"] == len(rows) > 300
    running = int(rows[-1, 0])  # the experiment the signal cut short is counted too
    assert len(meta["gaps"]["per_experiment"]) == running + 1
    assert meta["end"] is not None
    assert main(["fit", str(folder), "--no-plots"]) == 0


def test_sigterm_on_the_simulator_keeps_every_sample(tmp_path):
    proc = _start(["--sim", "--realtime", "--experiments", "50"], tmp_path)
    folder = tmp_path / _session_line(proc)
    _wait_rows(folder / "samples.csv", 5, proc)
    proc.send_signal(signal.SIGTERM)
    code, err = _finish(proc)
    assert code == 143 and "Traceback" not in err, err
    meta = json.loads((folder / "session.json").read_text())
    assert meta["status"] == "aborted"
    assert meta["samples"]["received"] == len(_rows(folder / "samples.csv"))


def test_a_second_signal_does_not_cut_the_cleanup_short(device, tmp_path):
    """A closing terminal sends SIGHUP and then SIGTERM: the first one decides."""
    dev, port = device
    proc = _start(["--port", port, "--config", "uno", "--experiments", "20", "--yes"],
                  tmp_path)
    folder = tmp_path / _session_line(proc)
    _wait_rows(folder / "samples.csv", 300, proc)
    proc.send_signal(signal.SIGHUP)
    proc.send_signal(signal.SIGTERM)
    code, err = _finish(proc)
    assert code == 129 and "Traceback" not in err, err
    meta = json.loads((folder / "session.json").read_text())
    assert meta["status"] == "aborted" and meta["error"] == "terminated by SIGHUP"
    rows = _rows(folder / "samples.csv")
    assert meta["samples"]["received"] == len(rows)
    assert "fault" not in dev.endings
    if len(rows) % 1000:
        assert dev.endings[-1] == "stopped"


def test_a_signal_before_the_session_exists_leaves_nothing(tmp_path):
    """SIGTERM while the device is being reached: exit 143 and no session folder."""
    master, slave = os.openpty()  # a port where nothing answers
    try:
        proc = _start(["--port", os.ttyname(slave), "--config", "uno", "--experiments", "1"],
                      tmp_path)
        line = proc.stderr.readline()  # printed just before the device is reached
        assert line.startswith("planned: "), line
        proc.send_signal(signal.SIGTERM)
        code, err = _finish(proc)
    finally:
        os.close(master)
        os.close(slave)
    assert code == 143 and "Traceback" not in err, err
    assert not (tmp_path / "s").exists()
