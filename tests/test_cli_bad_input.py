"""Bad options and data give one line and exit 2: transport options, --save, nothing fitted,
non-UTF-8 files, and argparse's errors for every command (issue 12, items 1, 4, 5, 11)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from motorid.cli import main

EXIT_USAGE = 2


def run_main(args: list[str]) -> int:
    """``motorid ARGS`` in this process; argparse's exits give their code."""
    try:
        return main(args)
    except SystemExit as e:
        return int(e.code or 0)


def one_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def sessions_under(root: Path) -> list[Path]:
    return [p.parent for p in root.rglob("session.json")]


# -- item 1: every transport option is checked ----------------------------------------------

QUICK = ["--experiments", "1", "--samples", "8", "--no-plots", "--quiet"]


@pytest.mark.parametrize("args, words", [
    (["--port", ""], ["argument --port: is empty", "/dev/ttyACM0", "motorid ports"]),
    (["--port", "   "], ["argument --port: is empty"]),
    (["--can", ""], ["argument --can: is empty", "can0"]),
    (["--can", " "], ["argument --can: is empty"]),
    (["--can", "virtual:"], ["--can 'virtual:'", "no channel", "virtual:bus0"]),
    (["--can", ":can0"], ["--can ':can0'", "no interface"]),
    (["--config", ""], ["argument --config: is empty", "paper"]),
    (["--out", ""], ["argument --out: is empty", "sessions"]),
    (["--connect", ""], ["argument --connect: is empty", "rerun+http://"]),
    (["--can", "virtual:x", "--node", "-1"], ["--node", "0..63", "-1"]),
    (["--can", "virtual:x", "--node", "64"], ["--node", "0..63", "64"]),
    (["--can", "virtual:x", "--node", "one"], ["--node", "whole number", "'one'"]),
    (["--can", "virtual:x", "--bitrate", "0"], ["--bitrate", "≥ 1", "0"]),
    (["--port", "/dev/null", "--baud", "0"], ["--baud", "≥ 1", "0"]),
    (["--port", "/dev/null", "--baud", "-9600"], ["--baud", "≥ 1"]),
    (["--baud", "115200"], ["--baud", "only with --port"]),
    (["--sim", "--node", "3"], ["--node", "only with --can"]),
    (["--port", "/dev/null", "--bitrate", "500000"], ["--bitrate", "only with --can"]),
    (["--experiments", "0"], ["--experiments", "≥ 1", "0"]),
    (["--samples", "-5"], ["--samples", "≥ 1"]),
    (["--seed", "x"], ["--seed", "whole number", "'x'"]),
    (["--excitation", "sine"], ["--excitation", "'sine'", "'step', 'prbs'"]),
])
def test_run_refuses_a_bad_transport_option_in_one_line(tmp_path, monkeypatch, capsys, args,
                                                         words):
    monkeypatch.chdir(tmp_path)
    assert run_main(["run", *QUICK, *args]) == EXIT_USAGE
    out = capsys.readouterr()
    line = one_line(out.err)
    for w in words:
        assert w in line, (w, line)
    assert out.out == ""
    assert sessions_under(tmp_path) == []  # nothing was recorded, nothing simulated


def test_the_transport_options_that_do_apply_are_still_taken(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    # a CAN node that is not there: the options pass, the device is reached for, one line
    assert run_main(["run", *QUICK, "--can", "virtual:nobody", "--node", "5",
                     "--bitrate", "500000"]) == 1
    assert "no answer from CAN node 5 on virtual:nobody" in one_line(capsys.readouterr().err)
    assert run_main(["run", *QUICK, "--sim"]) == 0
    assert len(sessions_under(tmp_path / "sessions")) == 1


# -- item 4: --save --------------------------------------------------------------------------

@pytest.fixture
def good_csv(tmp_path) -> Path:
    """400 samples of y_k = 0.9 y_(k-1) + 0.5 u_(k-1) + noise, PRBS-like u (seeded)."""
    rng = np.random.default_rng(7)
    n = 400
    u = np.sign(rng.normal(size=n))
    x = np.zeros(n)
    for k in range(1, n):
        x[k] = 0.9 * x[k - 1] + 0.5 * u[k - 1]
    y = x + 0.02 * rng.normal(size=n)
    path = tmp_path / "good.csv"
    np.savetxt(path, np.c_[u, y], delimiter=",", header="u,y", comments="")
    return path


def _fit_csv(csv: Path, *extra: str) -> list[str]:
    return ["fit", "--csv", str(csv), "--u", "u", "--y", "y", "--dt", "0.01",
            "--orders", "1", "1", "1", "--method", "arx", "oe", *extra]


def test_save_writes_the_models(good_csv, tmp_path, capsys):
    import json

    target = tmp_path / "models.json"
    assert run_main(_fit_csv(good_csv, "--save", str(target))) == 0
    m = json.loads(target.read_text())
    assert m["models"]["oe"]["theta"] == pytest.approx([-0.9, 0.5], abs=0.01)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.csv", "models.json"]


@pytest.mark.parametrize("target, words", [
    ("results/", ["--save", "results", "is a folder", "results/models.json"]),
    ("results", ["--save", "results", "is a folder"]),
    ("/proc/x.json", ["--save", "/proc/x.json", "cannot be written"]),
    ("missing/x.json", ["--save", "missing/x.json", "no folder"]),
])
def test_save_to_a_folder_or_an_unwritable_place_is_one_line(good_csv, tmp_path, monkeypatch,
                                                             capsys, target, words):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "results").mkdir()
    before = sorted(os.listdir(tmp_path))
    assert run_main(_fit_csv(good_csv, "--save", target)) == EXIT_USAGE
    out = capsys.readouterr()
    line = one_line(out.err)
    for w in words:
        assert w in line, (w, line)
    assert out.out == ""  # refused before fitting
    assert sorted(os.listdir(tmp_path)) == before  # no temp file left anywhere
    assert os.listdir(tmp_path / "results") == []


def test_save_through_a_symbolic_link_is_refused(good_csv, tmp_path, capsys):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me\n")
    link = tmp_path / "out.json"
    link.symlink_to(victim)
    assert run_main(_fit_csv(good_csv, "--save", str(link))) == EXIT_USAGE
    assert "symbolic link" in one_line(capsys.readouterr().err)
    assert victim.read_text() == "keep me\n" and link.is_symlink()


# -- item 5: nothing fitted is an error -------------------------------------------------------

def _write(path: Path, u: np.ndarray, y: np.ndarray) -> Path:
    np.savetxt(path, np.c_[u, y], delimiter=",", header="u,y", comments="")
    return path


@pytest.mark.parametrize("rows, orders, const, words", [
    (1, None, False, ["nothing was fitted", "1 sample", "more than 6"]),
    (5, None, False, ["nothing was fitted", "5 samples", "more than 6"]),
    (400, None, True, ["nothing was fitted", "arx", "collinear"]),
    (400, ("300", "300", "1"), False, ["nothing was fitted", "400 samples", "more than 900"]),
])
def test_exit_2_and_one_line_when_no_requested_estimate_succeeded(good_csv, tmp_path, capsys,
                                                                  rows, orders, const, words):
    data = np.loadtxt(good_csv, delimiter=",", skiprows=1, ndmin=2)[:rows]
    # (a zero input: a constant one from sample 0 is a step from rest, which OE fits)
    u = np.zeros(rows) if const else data[:, 0]
    csv = _write(tmp_path / "d.csv", u, data[:, 1])
    args = ["fit", "--csv", str(csv), "--u", "u", "--y", "y", "--dt", "0.01",
            "--save", str(tmp_path / "m.json")]
    if orders:
        args += ["--orders", *orders]
    assert run_main(args) == EXIT_USAGE
    out = capsys.readouterr()
    line = one_line(out.err)  # and no RuntimeWarning
    for w in words:
        assert w in line, (w, line)
    assert not (tmp_path / "m.json").exists()


def test_one_requested_estimate_is_enough_and_nothing_else_reaches_stderr(tmp_path, capsys):
    # a first-order system fitted with the wrong delay (nk = 0): IV's model comes out
    # unstable and is refused, least squares still gives one
    rng = np.random.default_rng(0)
    u = rng.normal(size=300)
    x = np.zeros(300)
    for k in range(1, 300):
        x[k] = 0.9 * x[k - 1] + 0.5 * u[k - 1]
    csv = _write(tmp_path / "late.csv", u, x + 0.05 * rng.normal(size=300))
    assert run_main(["fit", "--csv", str(csv), "--u", "u", "--y", "y", "--dt", "0.01",
                     "--orders", "1", "1", "0", "--method", "arx", "iv"]) == 0
    out = capsys.readouterr()
    assert "fit failed iv: iv ended with an unstable model" in " ".join(out.out.split())
    assert out.err == ""  # no RuntimeWarning, no note


def test_a_run_from_which_nothing_could_be_fitted_exits_2_and_keeps_its_session(
        tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "flat.toml").write_text('[excitation]\nkind = "step"\namplitude = 0.0\n'
                                        'delay = 0\n')  # no input (a step at 0 is fitted)
    assert run_main(["run", "--config", "flat.toml", "--experiments", "3", "--no-plots",
                     "--quiet"]) == EXIT_USAGE
    line = one_line(capsys.readouterr().err)
    assert line.startswith("motorid: error: nothing was fitted (96 samples): arx: ")
    assert "collinear" in line and "kept: 96 samples" in line
    (folder,) = sessions_under(tmp_path / "sessions")
    import json

    assert json.loads((folder / "session.json").read_text())["status"] == "complete"
    assert main(["fit", str(folder), "--orders", "300", "300", "1"]) == EXIT_USAGE
    line = one_line(capsys.readouterr().err)
    assert "nothing was fitted: 96 samples" in line and "more than 900" in line
    assert "nothing was rewritten" in line


# -- item 11: wording --------------------------------------------------------------------------

def test_a_non_utf8_csv_names_the_file(tmp_path, capsys):
    path = tmp_path / "latin1.csv"
    path.write_bytes("u,y,temp°C\n1,2,3\n2,3,4\n".encode("latin-1"))
    assert run_main(["fit", "--csv", str(path), "--u", "u", "--y", "y", "--dt", "1"]) == 2
    line = one_line(capsys.readouterr().err)
    assert str(path) in line and "UTF-8" in line and "line 1" in line


@pytest.mark.parametrize("argv, words", [
    (["run", "--node", "-1"], ["motorid run: error:", "--node", "0..63"]),
    (["run", "--baud", "0"], ["motorid run: error:", "--baud"]),
    (["run", "--experiments", "0"], ["motorid run: error:", "--experiments"]),
    (["run", "--bogus"], ["motorid run: error:", "--bogus"]),
    (["fit", "--dt", "0"], ["motorid fit: error:", "--dt", "> 0"]),
    (["fit", "--dt", "nan"], ["motorid fit: error:", "--dt"]),
    (["fit", "--orders", "2", "x", "1"], ["motorid fit: error:", "--orders", "'x'"]),
    (["fit", "--orders", "2"], ["motorid fit: error:", "--orders"]),
    (["view", "S", "--port", "0"], ["motorid view: error:", "--port", "1..65535"]),
    (["view", "S", "--grpc-port", "70000"], ["motorid view: error:", "--grpc-port", "1..65535"]),
    (["view"], ["motorid view: error:", "session"]),
    (["sessions", "--bogus"], ["motorid sessions: error:", "--bogus"]),
    (["emulate", "--serial", "--pwm-max", "0"], ["motorid emulate: error:", "--pwm-max"]),
    (["emulate"], ["motorid emulate: error:", "--serial", "--slcan"]),
    (["emulate", "--serial", "--config", ""], ["motorid emulate: error:", "--config",
                                               "is empty"]),
    (["config", "nosuch"], ["motorid config: error:", "'nosuch'", "'show', 'list'"]),
    ([], ["motorid: error:", "COMMAND"]),
    (["nosuch"], ["motorid: error:", "'nosuch'"]),
])
def test_argparse_errors_are_one_line_for_every_command(capsys, argv, words):
    assert run_main(argv) == EXIT_USAGE
    out = capsys.readouterr()
    line = one_line(out.err)
    for w in words:
        assert w in line, (w, line)
    assert "--help" in line  # where the whole usage is
    assert "usage:" not in out.err


def test_help_still_prints_the_whole_usage(capsys):
    assert run_main(["run", "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: motorid run") and "--node" in out


def test_the_command_line_one_liners_hold_in_a_fresh_process(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = subprocess.run([sys.executable, "-m", "motorid", "run", "--node", "-1"], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    assert one_line(r.stderr).startswith("motorid run: error: argument --node:")
