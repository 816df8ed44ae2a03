"""A session whose writer died (kill -9, a crash, a power cut of the host) is reported as
``crashed`` with its counts recounted from samples.csv, and ``motorid fit`` repairs it
(issue 12, item 3)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from motorid.cli import main
from motorid.config import load_config
from motorid.session import SessionWriter, list_sessions, load_session
from motorid.sink import RunContext
from motorid.transport.base import DeviceInfo, SampleBlock

ENV = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
INFO = DeviceInfo("serial", "test rig", 1e-5, 10.0, encoder_cpr=4000, pwm_max=255,
                  supply_voltage=12.0)


def _ctx(experiments: int, samples: int) -> RunContext:
    cfg = load_config("uno").with_overrides(experiments=experiments, samples=samples)
    return RunContext(INFO, cfg, 1e-3, ["a1", "b1"], ["arx"], 1, realtime=True)


def _block(e: int, k0: int, n: int, rng) -> SampleBlock:
    t = e * 2.0 + (k0 + np.arange(n)) * 1e-3
    return SampleBlock(e, k0 // n, k0, t, rng.normal(size=n), rng.normal(size=n))


def _rows(csv: Path) -> np.ndarray:
    return np.loadtxt(csv, delimiter=",", skiprows=1, ndmin=2)


def _rrd_verifies(path: Path) -> bool:
    from motorid.viz import rerun_executable

    r = subprocess.run([*rerun_executable(), "rrd", "verify", str(path)], capture_output=True,
                       text=True, timeout=120)
    return r.returncode == 0


def test_the_counts_are_on_disk_with_every_flush(tmp_path):
    rng = np.random.default_rng(5)
    w = SessionWriter(tmp_path, "serial", {"name": "x"})
    w.counts_interval = 0.0  # every flush (the default spaces them by 50 ms at most)
    w.start(_ctx(experiments=2, samples=100))
    received = 0
    for k0 in range(0, 100, 20):
        w.block(_block(0, k0, 20, rng))
        received += 20
        meta = json.loads((w.path / "session.json").read_text())
        assert meta["samples"]["received"] == received == len(_rows(w.path / "samples.csv"))
    assert not [p.name for p in w.path.iterdir() if p.name.startswith(".")]  # no temp files
    w.end("complete")


def write_partial_session(out: str) -> None:
    """In a child process: a session with one whole experiment, one with a lost block and a
    torn last line, left running; prints the folder and waits to be killed."""
    from motorid.transport.base import ExperimentStats
    from tests.test_session import _ended

    rng = np.random.default_rng(1)
    w = SessionWriter(out, "serial", {"name": "x"})
    w.start(_ctx(experiments=3, samples=100))
    for k0 in range(0, 100, 25):
        w.block(_block(0, k0, 25, rng))
    w.experiment_end(*_ended(ExperimentStats(0, 100, n_received=100, n_blocks=4,
                                             done_reason="complete")))
    w.block(_block(1, 0, 25, rng))
    w.block(_block(1, 50, 25, rng))  # the block of k 25..49 was lost
    with open(w.path / "samples.csv", "a") as f:
        f.write("1,75,2.07")  # a torn line, as a kill in mid-write leaves it
    print(w.path, flush=True)
    sys.stdin.readline()


def test_a_live_writer_is_running_and_a_dead_one_crashed(tmp_path):
    """The writer in another process: alive it holds the lock, killed it does not."""
    repo = str(Path(__file__).resolve().parent.parent)
    code = ("import sys; sys.path.insert(0, sys.argv[1]); "
            "from tests.test_crashed_sessions import write_partial_session; "
            "write_partial_session(sys.argv[2])")
    proc = subprocess.Popen([sys.executable, "-c", code, repo, str(tmp_path)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=ENV)
    try:
        folder = Path(proc.stdout.readline().strip())
        assert (folder / "session.json").is_file(), proc.communicate()
        alive = load_session(folder)
        assert alive.status == "running" and not alive.crashed
        assert [r["status"] for r in list_sessions(tmp_path)] == ["running"]
    finally:
        proc.kill()
        proc.wait()
        proc.stdin.close()
        proc.stdout.close()
    dead = load_session(folder)
    assert dead.status == "crashed" and dead.crashed
    s, g = dead.meta["samples"], dead.meta["gaps"]
    assert s["received"] == 150 and s["experiments_complete"] == 1
    assert g["per_experiment"] == [0, 1] and g["missing_samples"] == 25 and g["total"] == 1
    assert "no longer running" in dead.meta["error"]
    (row,) = list_sessions(tmp_path)
    assert row["status"] == "crashed" and row["samples"]["received"] == 150
    # reading wrote nothing
    assert json.loads((folder / "session.json").read_text())["status"] == "running"


def test_a_reused_pid_does_not_keep_a_dead_session_alive(tmp_path):
    """The lock, not the PID, says who writes: a PID that now belongs to another live
    process (here: this one) does not make a dead writer's session look alive."""
    w = SessionWriter(tmp_path, "serial", {"name": "x"})
    w.start(_ctx(experiments=1, samples=10))
    meta = json.loads((w.path / "session.json").read_text())
    assert meta["writer"] == {"pid": os.getpid(), "host": socket.gethostname(), "lock": "flock"}
    w._release()  # the writer's process is gone; its PID is alive (ours)
    assert load_session(w.path).status == "crashed"


def test_a_writer_on_another_host_is_not_declared_dead(tmp_path):
    w = SessionWriter(tmp_path, "serial", {"name": "x"})
    w.start(_ctx(experiments=1, samples=10))
    w.meta["writer"]["host"] = "elsewhere"
    w._write_meta()
    w._release()
    data = load_session(w.path)
    assert data.status == "running" and not data.crashed  # cannot be checked from here


FAST = ("[experiment]\nsample_period = 0.01\nsamples = 50\nexperiments = 100\nrest = 0.05\n"
        "voltage_limit = 5.0\n[fit]\nmethods = [\"arx\", \"oe\"]\n")
"""100 experiments of 50 samples at 10 ms, 50 ms rests: in real time, blocks of 5 samples."""


def test_kill_9_then_sessions_view_and_fit(tmp_path):
    (tmp_path / "fast.toml").write_text(FAST)
    proc = subprocess.Popen([sys.executable, "-m", "motorid", "run", "--sim", "--realtime",
                             "--config", "fast.toml", "--out", "s", "--no-plots"], cwd=tmp_path,
                            env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        line = ""
        while not line.startswith("session "):
            line = proc.stderr.readline()
            assert line, proc.communicate()
        folder = tmp_path / line.split(" ", 1)[1].strip()
        deadline = time.monotonic() + 60
        while (folder / "samples.csv").read_bytes().count(b"\n") < 80:
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
    rows = _rows(folder / "samples.csv")
    on_disk = json.loads((folder / "session.json").read_text())
    assert on_disk["status"] == "running"
    # the counts went to disk with the flushes, not only at the end of experiment 0 (50
    # samples): the first block after the 50 ms rest is always written with its count
    assert 50 < on_disk["samples"]["received"] <= len(rows)
    assert not _rrd_verifies(folder / "recording.rrd")  # killed: no footer

    r = subprocess.run([sys.executable, "-m", "motorid", "sessions", "--out", "s"], cwd=tmp_path,
                       env=ENV, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    row = next(ln for ln in r.stdout.splitlines() if folder.name in ln)
    assert "crashed" in row and row.split("│")[5].strip() == str(len(rows))

    # the viewer says so, and the recording it opens has its footer again
    r = subprocess.run([sys.executable, "-m", "motorid", "view", str(folder)], cwd=tmp_path,
                       env=ENV, capture_output=True, text=True, timeout=120)
    assert "crashed" in r.stderr and f"{len(rows)} samples" in r.stderr
    assert _rrd_verifies(folder / "recording.rrd")
    assert json.loads((folder / "session.json").read_text())["status"] == "running"

    assert main(["fit", str(folder), "--no-plots"]) == 0
    meta = json.loads((folder / "session.json").read_text())
    assert meta["status"] == "crashed" and meta["samples"]["received"] == len(rows)
    assert meta["end"] is not None and "no longer running" in meta["error"]
    assert meta["summary"]["method"] == "oe"
    m = json.loads((folder / "models.json").read_text())
    assert sum(e["n_samples"] for e in m["experiments"]) == len(rows)
    assert _rrd_verifies(folder / "recording.rrd")
    # a second fit finds nothing to repair and changes no count
    assert main(["fit", str(folder), "--no-plots"]) == 0
    assert json.loads((folder / "session.json").read_text())["samples"] == meta["samples"]


def test_fit_repairs_a_crashed_record_without_a_recording(tmp_path, capsys):
    rng = np.random.default_rng(2)
    w = SessionWriter(tmp_path, "serial", {"name": "uno", **load_config("uno").to_dict()})
    w.start(_ctx(experiments=2, samples=400))
    x = np.zeros(400)
    u = np.sign(rng.normal(size=400))
    for k in range(1, 400):
        x[k] = 0.95 * x[k - 1] + 0.2 * u[k - 1]
    w.block(SampleBlock(0, 0, 0, np.arange(400) * 1e-3, u, x + 0.01 * rng.normal(size=400)))
    w._release()  # the writer died
    assert main(["fit", str(w.path), "--no-plots", "--orders", "1", "1", "1",
                 "--method", "arx"]) == 0
    out = capsys.readouterr().out
    assert "marked crashed" in out and "400 samples recounted" in out
    meta = json.loads((w.path / "session.json").read_text())
    assert meta["status"] == "crashed" and meta["samples"]["received"] == 400
