"""`motorid run --sim` end to end in a subprocess: session, models, recording, re-fit, Ctrl+C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from motorid.cli import main

PAPER_THETA = np.array([-0.92439, 0.12873, 0.05414, 0.02760])
N_PAPER = 20


def motorid(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return subprocess.run([sys.executable, "-m", "motorid", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def _only_session(out: Path) -> Path:
    sessions = [p for p in out.iterdir() if (p / "session.json").is_file()]
    assert len(sessions) == 1, sessions
    return sessions[0]


def _csv_rows(path: Path) -> np.ndarray:
    return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


@pytest.fixture(scope="module")
def paper_session(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("paper")
    r = motorid("run", "--sim", "--experiments", str(N_PAPER), cwd=cwd)
    assert r.returncode == 0, r.stderr
    return _only_session(cwd / "sessions"), r


def test_paper_run_completes_with_every_sample(paper_session):
    folder, r = paper_session
    meta = json.loads((folder / "session.json").read_text())
    assert meta["status"] == "complete"
    assert meta["transport"]["name"] == "sim"
    assert meta["transport"]["device"]["extra"]["measurement"] == "speed"
    assert meta["config"]["name"] == "paper"
    assert meta["samples"]["received"] == meta["samples"]["planned"] == N_PAPER * 32
    assert meta["gaps"]["total"] == 0 and meta["gaps"]["per_experiment"] == [0] * N_PAPER
    assert meta["start"] and meta["end"] and meta["versions"]["motorid"]
    rows = _csv_rows(folder / "samples.csv")
    # the sim has a current channel, so the run records the current (column i, in A)
    assert (folder / "samples.csv").read_text().startswith("experiment,k,t,u,y,i\n")
    assert meta["columns"]["i"] == "A"
    assert rows.shape == (N_PAPER * 32, 6)
    assert np.unique(rows[:, 0]).tolist() == list(range(N_PAPER))
    # the unit step at k = 1 of every experiment
    assert set(rows[rows[:, 1] == 0, 3]) == {0.0} and set(rows[rows[:, 1] >= 1, 3]) == {1.0}
    # the side-by-side table: the paper's own numbers next to ours, and the bias note
    assert "paper (16) mean of 200" in r.stdout and "pooled OE" in r.stdout
    assert "biased" in r.stdout


def test_paper_models_json(paper_session):
    folder, _ = paper_session
    m = json.loads((folder / "models.json").read_text())
    assert m["orders"] == {"na": 2, "nb": 2, "nk": 1} and m["dt"] == 0.1
    assert len(m["experiments"]) == N_PAPER and all(e["ok"] for e in m["experiments"])
    assert {"first", "mean", "arx", "iv", "sriv", "oe", "noise_free"} <= set(m["models"])
    np.testing.assert_allclose(m["true"]["theta"], PAPER_THETA, atol=5e-6)
    np.testing.assert_allclose(m["models"]["noise_free"]["theta"], m["true"]["theta"], atol=1e-9)
    thetas = np.array([e["theta"] for e in m["experiments"]])
    np.testing.assert_allclose(m["models"]["mean"]["theta"], thetas.mean(axis=0), rtol=1e-12)
    err = {k: m["metrics"][k]["theta_error"] for k in ("mean", "arx", "sriv", "oe")}
    assert err["oe"] < 0.05 and err["sriv"] < 0.05  # consistent estimators: near the truth
    assert err["mean"] > 0.3  # the paper's mean of LS stays biased by the output noise
    assert m["metrics"]["true"]["rmse_simulation"] == pytest.approx(0.012, rel=0.15)  # σ
    assert m["paper"]["mean"]["P"] == [0.8616, -0.0967, 0.0476, 0.0462]
    assert len(m["crb"]["theta_std"]) == 4
    assert m["summary"]["method"] == "oe"
    assert m["summary"]["static_gain"] == pytest.approx(0.4, rel=0.02)


def test_paper_report_and_exports(paper_session):
    from scipy.io import loadmat

    from motorid.export import load_models, transfer_function

    folder, _ = paper_session
    report = (folder / "report.md").read_text()
    assert "- status: **complete**" in report and "ended None" not in report
    for png in ("step_response.png", "estimates.png", "experiment.png"):
        assert f"]({png})" in report
        assert (folder / png).read_bytes()[:4] == b"\x89PNG"
    assert "output error (OE)" in report and "paper eq. (16)" in report
    mat = loadmat(folder / "models.mat")
    oe = mat["oe"][0, 0]
    models = load_models(folder)
    np.testing.assert_allclose(oe["F"].ravel(), models["oe"].a, rtol=1e-15)  # B/F form
    np.testing.assert_allclose(oe["B"].ravel(), models["oe"].b, rtol=1e-15)
    assert float(oe["Ts"].ravel()[0]) == 0.1
    tf = transfer_function(folder, "oe")
    assert tf.dt == 0.1
    assert float(np.real(tf.dcgain())) == pytest.approx(models["oe"].static_gain, rel=1e-9)


def test_paper_recording_matches_the_csv(paper_session):
    import rerun as rr

    folder, _ = paper_session
    rows = _csv_rows(folder / "samples.csv")
    reader = rr.chunk.RrdReader(folder / "recording.rrd")
    assert reader.recordings()[0].application_id == "motorid"
    paths = set(reader.store().schema().entity_paths())
    for e in range(N_PAPER):
        assert {f"/u/exp{e:04d}", f"/y/exp{e:04d}", f"/y/session/exp{e:04d}"} <= paths
    for e in range(4):  # a few experiments paired with the featured model's output
        assert {f"/y_model/exp{e:04d}", f"/residual/exp{e:04d}"} <= paths
    assert {"/step/true", "/step/oe", "/step/continuous", "/theta/a1/mean",
            "/theta/b2/rls", "/theta/a1/oe", "/theta/a1/iv", "/theta/a1/sriv"} <= paths

    def column(entity, timeline):
        ts, vs = [], []
        for chunk in reader.stream().filter(content=entity, has_timeline=timeline,
                                            components="Scalars:scalars").to_chunks():
            batch = chunk.to_record_batch()
            ts.append(batch.column(timeline).cast("int64").to_numpy())
            vs.append(np.concatenate(batch.column("Scalars:scalars").to_pylist()))
        t, v = np.concatenate(ts), np.concatenate(vs)
        order = np.argsort(t, kind="stable")
        return t[order], v[order]

    parts = [column(f"/y/session/exp{e:04d}", "t") for e in range(N_PAPER)]
    t, y = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    assert len(y) == len(rows)
    np.testing.assert_array_equal(y, rows[:, 4])
    np.testing.assert_array_equal(t, np.rint(rows[:, 2] * 1e9).astype(np.int64))
    for e in (0, N_PAPER - 1):
        t, u = column(f"/u/exp{e:04d}", "t")
        sel = rows[rows[:, 0] == e]
        assert len(u) == len(sel) == 32
        np.testing.assert_array_equal(u, sel[:, 3])
        np.testing.assert_array_equal(t, np.rint(sel[:, 1] * 0.1 * 1e9).astype(np.int64))
    _, mean_a1 = column("/theta/a1/mean", "experiment")
    m = json.loads((folder / "models.json").read_text())
    thetas = np.array([e["theta"] for e in m["experiments"]])
    np.testing.assert_allclose(mean_a1, np.cumsum(thetas[:, 0]) / np.arange(1, N_PAPER + 1),
                               rtol=1e-9)


def test_fit_on_the_session_reproduces_models_json(paper_session, tmp_path):
    import shutil

    folder, _ = paper_session
    copy = tmp_path / folder.name
    shutil.copytree(folder, copy)
    before = json.loads((copy / "models.json").read_text())
    assert main(["fit", str(copy), "--no-plots"]) == 0
    after = json.loads((copy / "models.json").read_text())
    assert after == before
    # other orders and methods re-fit the same samples
    assert main(["fit", str(copy), "--orders", "1", "1", "1", "--method", "arx", "oe",
                 "--no-plots"]) == 0
    other = json.loads((copy / "models.json").read_text())
    assert other["orders"] == {"na": 1, "nb": 1, "nk": 1}
    assert set(other["models"]) == {"first", "mean", "arx", "oe"}
    kept = list(copy.glob("models-*.json"))  # the estimates of orders 2 2 1, kept whole
    assert len(kept) == 1 and json.loads(kept[0].read_text()) == before


def test_sessions_table_lists_the_run(paper_session, capsys):
    folder, _ = paper_session
    assert main(["sessions", "--out", str(folder.parent)]) == 0
    out = capsys.readouterr().out
    assert folder.name in out and "complete" in out and f"{N_PAPER}/{N_PAPER}" in out
    import re

    gain = float(re.search(r"│ oe\s+│\s+([0-9.]+)", out).group(1))
    assert gain == pytest.approx(0.4, rel=0.02)  # the fitted static gain, rad/s per V


@pytest.mark.slow
def test_prbs_run_on_the_uno_rig_fits_the_mean_speed_model(tmp_path):
    # the uno rig with a light Coulomb friction and no dead zone: nearly what a linear model
    # can match (the shipped rig's realistic friction and dead zone are for the physical model)
    from motorid.config import resolve_config_path

    uno = resolve_config_path("uno").read_text(encoding="utf-8").splitlines()
    linear = [("friction = 2.0e-3" if ln.startswith("friction =") else
               "deadzone = 0.0" if ln.startswith("deadzone =") else ln) for ln in uno]
    (tmp_path / "uno_linear.toml").write_text("\n".join(linear) + "\n", encoding="utf-8")
    r = motorid("run", "--sim", "--config", "uno_linear.toml", "--experiments", "2", "--quiet",
                "--no-plots", "--out", "out", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    folder = _only_session(tmp_path / "out")
    rows = _csv_rows(folder / "samples.csv")
    assert rows.shape == (2 * 1000, 6)  # experiment,k,t,u,y,i
    meta = json.loads((folder / "session.json").read_text())
    assert meta["transport"]["device"]["encoder_cpr"] == 4000
    assert meta["calibration"]["volts_per_duty"] == pytest.approx(12 / 255)
    # applied voltages are whole PWM steps between the PRBS levels 3 V and 9 V
    duty = rows[:, 3] / (12 / 255)
    np.testing.assert_allclose(duty, np.rint(duty), atol=1e-9)
    assert set(np.rint(duty).astype(int)) == {64, 191}
    # speeds are whole encoder counts per period
    counts = rows[:, 4] * 4000 * 1e-3 / (2 * np.pi)
    np.testing.assert_allclose(counts, np.rint(counts), atol=1e-6)
    m = json.loads((folder / "models.json").read_text())
    assert (m["true"]["na"], m["true"]["nb"], m["true"]["nk"]) == (2, 3, 1)
    assert m["orders"] == {"na": 2, "nb": 3, "nk": 1}
    # the consistent estimates find the rig's gain (Coulomb friction costs it about 0.8 %)
    # and its mechanical time constant
    from motorid.ident import Model

    tau_true = max(m["true"]["time_constants"])
    for name, tau_tol in (("iv", 0.05), ("oe", 0.02)):
        model = Model.from_dict(m["models"][name])
        assert model.static_gain == pytest.approx(m["true"]["static_gain"], rel=0.02), name
        assert max(model.time_constants) == pytest.approx(tau_true, rel=tau_tol), name


@pytest.mark.slow
def test_prbs_excitation_on_the_paper_motor(tmp_path):
    cfg = tmp_path / "prbs.toml"
    cfg.write_text(
        "[experiment]\nsample_period = 0.1\nsamples = 62\nexperiments = 15\nrest = 5.0\n"
        "voltage_limit = 2.0\n[excitation]\nkind = \"prbs\"\nhigh = 1.0\nlow = -1.0\n"
        "order = 5\n[fit]\nmethods = [\"arx\", \"sriv\", \"oe\"]\n[sim]\nnoise_percent = 3.0\n"
        "seed = 4\n")
    r = motorid("run", "--config", str(cfg), "--quiet", "--no-plots", "--out", "s", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    folder = _only_session(tmp_path / "s")
    assert _csv_rows(folder / "samples.csv").shape == (15 * 62, 6)  # with i
    m = json.loads((folder / "models.json").read_text())
    assert set(m["models"]) == {"first", "mean", "arx", "sriv", "oe"}
    # OE is efficient: within 4 Cramér–Rao standard deviations of the truth, per parameter
    crb_std = np.array(m["crb"]["theta_std"])
    assert np.all(np.abs(np.array(m["models"]["oe"]["theta"]) - PAPER_THETA) < 4 * crb_std)
    assert m["metrics"]["oe"]["theta_error"] < 0.03 < m["metrics"]["mean"]["theta_error"]


@pytest.mark.slow
def test_ctrl_c_during_a_realtime_run(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.Popen([sys.executable, "-m", "motorid", "run", "--sim", "--realtime",
                             "--experiments", "50", "--out", "s", "--no-plots"], cwd=tmp_path,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        csv = None
        while time.monotonic() < deadline:
            found = list((tmp_path / "s").glob("*/samples.csv")) if (tmp_path / "s").exists() \
                else []
            # more than the 6 samples orders 2 2 1 need: the partial session can be fitted
            if found and len(found[0].read_text().splitlines()) > 8:
                csv = found[0]
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        assert csv is not None, "no samples appeared within 60 s"
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    folder = csv.parent
    meta = json.loads((folder / "session.json").read_text())
    assert meta["status"] == "aborted" and meta["error"] == "interrupted (Ctrl+C)"
    rows = _csv_rows(csv)
    assert len(rows) >= 8 and len(rows) == meta["samples"]["received"]
    assert len(rows) < 50 * 32
    assert main(["fit", str(folder), "--no-plots"]) == 0
    m = json.loads((folder / "models.json").read_text())
    assert sum(e["n_samples"] for e in m["experiments"]) == len(rows)


def test_bad_input_is_one_line_and_exit_2_without_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[experiment]\nsampels = 32\n")
    r = motorid("run", "--sim", "--config", str(bad), cwd=tmp_path)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "sampels" in lines[0] and "allowed" in lines[0]
    assert not (tmp_path / "sessions").exists()


@pytest.mark.parametrize("make, args, words", [
    (lambda d: None, ["run", "--config", "nope.toml"], ["nope.toml", "not found", "paper"]),
    (lambda d: (d / "c.toml").write_text("[experiment]\nsamples = 0\n"),
     ["run", "--config", "c.toml"], ["samples = 0", "allowed 1 to 65535"]),
    (lambda d: (d / "c.toml").write_text("[excitation]\nkind = \"step\"\namplitude = 9.0\n"),
     ["run", "--config", "c.toml"], ["peak 9 V", "voltage_limit = 5 V"]),
    (lambda d: (d / "file").write_text(""), ["run", "--out", "file/sessions"],
     ["writable --out"]),
    (lambda d: None, ["run", "--connect", "rerun+http://127.0.0.1:9/proxy"],
     ["no Rerun viewer", "127.0.0.1:9"]),
    (lambda d: None, ["fit", "."], ["not a motorid session"]),
    (lambda d: None, ["fit", "--csv", "missing.csv", "--u", "a", "--y", "b", "--dt", "1"],
     ["missing.csv", "not found"]),
    (lambda d: (d / "d.csv").write_text("a,b\n1,2\n3,4\n5,6\n"),
     ["fit", "--csv", "d.csv", "--u", "a", "--y", "c", "--dt", "1"], ["no column 'c'", "a, b"]),
    (lambda d: None, ["view", "."], ["recording.rrd", "not found"]),
])
def test_each_bad_input_names_the_problem(tmp_path, monkeypatch, capsys, make, args, words):
    monkeypatch.chdir(tmp_path)
    make(tmp_path)
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)


def test_ports_prints_the_table(capsys):
    assert main(["ports"]) == 0
    assert "PORT" in capsys.readouterr().out


def test_version_and_help(capsys):
    import motorid

    for cmd in ([], ["run"], ["fit"], ["view"], ["sessions"], ["ports"], ["config"],
                ["emulate"]):
        with pytest.raises(SystemExit) as info:
            main([*cmd, "--help"])
        assert info.value.code == 0
    out = capsys.readouterr().out
    for option in ("--sim", "--port", "--can", "--experiments", "--excitation", "--seed",
                   "--realtime", "--no-viewer", "--connect", "--orders", "--csv", "--web",
                   "--yes", "--quiet", "--slcan", "config show NAME"):
        assert option in out
    with pytest.raises(SystemExit):
        main(["--version"])
    assert motorid.__version__ in capsys.readouterr().out


def _start_view(folder: Path, *ports: int) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "motorid", "view", "--web", "--port",
                             str(ports[0]), "--grpc-port", str(ports[1]), str(folder)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    line = proc.stdout.readline()  # printed once the server answers
    assert line.startswith("web viewer: http://127.0.0.1:"), (line, proc.stderr.read())
    return proc, line.split(": ", 1)[1].strip()


def _stop(proc: subprocess.Popen, sig: int) -> int:
    proc.send_signal(sig)
    try:
        return proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def _free_ports(n: int) -> list[int]:
    import socket

    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _bindable(port: int) -> bool:
    import socket

    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129),
                                       (signal.SIGINT, 130)])
def test_view_web_prints_the_recordings_url_and_ends_its_server_on_every_signal(
        paper_session, sig, code):
    import urllib.request
    from urllib.parse import quote

    folder, _ = paper_session
    web, grpc = _free_ports(2)
    proc, url = _start_view(folder, web, grpc)
    assert url == (f"http://127.0.0.1:{web}/?url=" +
                   quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe=""))
    with urllib.request.urlopen(url, timeout=5) as r:
        assert r.status == 200
    assert _stop(proc, sig) == code
    assert _bindable(web) and _bindable(grpc)  # the rerun child is gone with both ports
    # and the same ports serve again at once
    proc, again = _start_view(folder, web, grpc)
    assert again == url
    assert _stop(proc, signal.SIGTERM) == 143


def test_view_web_takes_a_free_port_when_the_asked_one_is_taken(paper_session):
    import socket

    folder, _ = paper_session
    web, grpc = _free_ports(2)
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", web))
        holder.listen()
        proc, url = _start_view(folder, web, grpc)
        try:
            assert f":{web}/" not in url and f"%3A{grpc}%2F" in url
        finally:
            assert _stop(proc, signal.SIGTERM) == 143


def test_config_show_prints_the_effective_config_as_toml(tmp_path, capsys):
    import tomllib

    from motorid.config import config_from_dict, load_config

    assert main(["config", "show", "can"]) == 0
    out = capsys.readouterr().out
    assert "shipped configs: can, paper, uno" in out
    data = tomllib.loads(out)
    assert data["can"] == {"bitrate": 1_000_000}
    again = config_from_dict(data, name="can")
    assert again.to_dict() == {**load_config("can").to_dict(), "source": None}
    assert main(["config", "show", "nope"]) == 2
    assert "not found" in capsys.readouterr().err


def test_quiet_prints_nothing_but_errors(tmp_path):
    r = motorid("run", "--sim", "--experiments", "2", "--quiet", "--no-plots", cwd=tmp_path)
    assert r.returncode == 0 and r.stdout == "" and r.stderr == ""
    (tmp_path / "bad.toml").write_text("[can]\nbitrate = 123\n")
    r = motorid("run", "--sim", "--config", "bad.toml", "--quiet", cwd=tmp_path)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.startswith("motorid: error: config") and "[can] bitrate = 123" in r.stderr


def test_a_long_realtime_run_asks_first_on_a_terminal(tmp_path):
    import pty

    from motorid.cli.run import planned_seconds
    from motorid.config import load_config

    assert planned_seconds(load_config("paper")) == 200 * 3.2 + 199 * 5.0
    # not a terminal: a real-time run prints its duration and starts without asking
    r = motorid("run", "--sim", "--realtime", "--experiments", "1", "--samples", "8",
                "--no-plots", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stderr.startswith("planned: 1 experiments × 8 samples at 0.1 s, 5 s rests: 1 s\n")
    # on a terminal a real-time run over 5 minutes waits for an answer; "n" leaves it
    pid, fd = pty.fork()
    if pid == 0:  # pragma: no cover - the child
        os.chdir(tmp_path)
        os.execv(sys.executable, [sys.executable, "-m", "motorid", "run", "--sim", "--realtime",
                                  "--experiments", "60", "--out", "s"])
    seen = b""
    deadline = time.monotonic() + 60
    while b"[y/N]" not in seen and time.monotonic() < deadline:
        try:
            seen += os.read(fd, 1024)
        except OSError:
            break
    assert b"this run takes 8 min 07 s; start it? [y/N]" in seen, seen
    os.write(fd, b"n\n")
    rest = b""
    while True:
        try:
            chunk = os.read(fd, 1024)
        except OSError:
            break
        if not chunk:
            break
        rest += chunk
    _, status = os.waitpid(pid, 0)
    os.close(fd)
    assert os.waitstatus_to_exitcode(status) == 1 and b"not started" in rest
    assert not (tmp_path / "s").exists()


def test_fit_with_fewer_methods_keeps_the_others_and_updates_the_recording(paper_session,
                                                                          tmp_path):
    import shutil

    import rerun as rr

    folder, _ = paper_session
    copy = tmp_path / folder.name
    shutil.copytree(folder, copy)
    before = json.loads((copy / "models.json").read_text())
    r = motorid("fit", str(copy), "--method", "arx", "oe", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "kept the earlier IV, SRIV estimate(s)" in r.stdout
    after = json.loads((copy / "models.json").read_text())
    assert set(after["models"]) == set(before["models"])
    for name in ("iv", "sriv"):
        assert after["models"][name] == before["models"][name]
    # the recording now holds the re-fit's model views over the same measured samples
    reader = rr.chunk.RrdReader(copy / "recording.rrd")
    paths = set(reader.store().schema().entity_paths())
    assert {"/theta/a1/iv", "/theta/a1/oe", "/step/sriv", "/y/session/exp0000"} <= paths
    r = motorid("fit", str(copy), "--orders", "1", "2", "1", "--method", "oe", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    reader = rr.chunk.RrdReader(copy / "recording.rrd")
    paths = set(reader.store().schema().entity_paths())
    assert "/theta/b2/oe" in paths and "/theta/a2/oe" not in paths
