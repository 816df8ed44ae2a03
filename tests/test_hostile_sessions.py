"""Hostile session folders: malformed session.json, links planted in the folder, a corrupted
models.json, and files that are not files (issue 12, items 6, 7, 8, 10)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from motorid.cli import main

EXIT_USAGE = 2


def run_main(args: list[str]) -> int:
    try:
        return main(args)
    except SystemExit as e:
        return int(e.code or 0)


def one_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def motorid(*args: str, cwd: Path, timeout: float = 60) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return subprocess.run([sys.executable, "-m", "motorid", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """A complete simulated session of 3 paper experiments (96 samples)."""
    out = tmp_path_factory.mktemp("recorded")
    assert run_main(["run", "--sim", "--experiments", "3", "--no-plots", "--quiet",
                     "--out", str(out)]) == 0
    (folder,) = out.iterdir()
    return folder


@pytest.fixture
def session(recorded, tmp_path) -> Path:
    """A fresh copy of the recorded session, in a parent folder of its own."""
    dst = tmp_path / "sessions" / recorded.name
    shutil.copytree(recorded, dst)
    return dst


def _meta(folder: Path) -> dict:
    return json.loads((folder / "session.json").read_text())


# -- item 6: malformed session.json ------------------------------------------------------------

def _set(key_path: str, value):
    def change(m: dict) -> str:
        *parents, last = key_path.split(".")
        d = m
        for p in parents:
            d = d[p]
        d[last] = value
        return json.dumps(m)
    return change


def _delete(key_path: str, calibration=True):
    def change(m: dict) -> str:
        *parents, last = key_path.split(".")
        d = m
        for p in parents:
            d = d[p]
        del d[last]
        if not calibration:
            m["calibration"] = None
        return json.dumps(m)
    return change


MALFORMED = {
    "a list": (lambda m: "[]", ["session.json", "not a JSON object", "a list"]),
    "transport is a string": (_set("transport", "sim"), ["session.json", "'transport'",
                                                           "an object", "'sim'"]),
    "samples is a string": (_set("samples", "x"), ["'samples'", "an object", "'x'"]),
    "no config": (_delete("config"), ["'config'", "missing"]),
    "no experiment table": (_delete("config.experiment", calibration=False),
                            ["'config.experiment'", "missing"]),
    "nested 10^5 deep": (lambda m: "[" * 100_000 + "]" * 100_000,
                         ["session.json", "nested"]),
    "static gain is text": (_set("summary", {"static_gain": "abc"}),
                            ["'summary.static_gain'", "a number", "'abc'"]),
    "sample period is text": (_set("calibration.sample_period", "x"),
                              ["'calibration.sample_period'", "'x'"]),
    "a negative count": (_set("samples.received", -3), ["'samples.received'", "-3"]),
    "an unknown status": (_set("status", "weird"), ["'status'", "'weird'", "complete"]),
    "gaps per experiment is text": (_set("gaps.per_experiment", "x"),
                                    ["'gaps.per_experiment'", "a list"]),
    "a broken true model": (_set("true_model", {"theta": "x"}), ["'true_model'"]),
    "not JSON": (lambda m: "{x", ["session.json", "not valid JSON", "line 1"]),
    "not UTF-8": (lambda m: b"\xff\xfe{}", ["session.json", "UTF-8"]),
}


def _spoil(folder: Path, case: str) -> list[str]:
    change, words = MALFORMED[case]
    text = change(_meta(folder))
    path = folder / "session.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return words


@pytest.mark.parametrize("case", list(MALFORMED))
def test_fit_names_what_is_wrong_with_session_json(session, capsys, case):
    words = _spoil(session, case)
    before = (session / "models.json").read_bytes()
    assert run_main(["fit", str(session), "--no-plots"]) == EXIT_USAGE
    line = one_line(capsys.readouterr().err)
    for w in words:
        assert w in line, (w, line)
    assert str(session) in line
    assert (session / "models.json").read_bytes() == before  # nothing was rewritten


@pytest.mark.parametrize("case", [c for c in MALFORMED if c != "no experiment table"])
def test_sessions_lists_the_rest_and_reports_the_bad_one(session, recorded, capsys, case):
    good = session.parent / "20000101-000000-sim"
    shutil.copytree(recorded, good)
    _spoil(session, case)
    assert run_main(["sessions", "--out", str(session.parent)]) == 0
    out = capsys.readouterr()
    rows = [ln for ln in out.out.splitlines() if "│" in ln]
    good_row = next(ln for ln in rows if good.name in ln)
    assert "complete" in good_row and "3/3" in good_row
    bad_row = next(ln for ln in rows if session.name in ln)
    assert "bad" in bad_row
    assert f"bad session {session.name}: " in out.out  # the reason, below the table
    assert out.err == ""


def test_sessions_lists_a_session_whose_sample_period_only_a_fit_needs(session, capsys):
    _spoil(session, "no experiment table")
    assert run_main(["sessions", "--out", str(session.parent)]) == 0
    row = next(ln for ln in capsys.readouterr().out.splitlines() if session.name in ln)
    assert "complete" in row and "3/3" in row


def test_a_session_json_that_is_a_fifo_does_not_hang(session, tmp_path):
    path = session / "session.json"
    path.unlink()
    os.mkfifo(path)
    r = motorid("fit", str(session), "--no-plots", cwd=tmp_path)
    assert r.returncode == EXIT_USAGE
    assert "not a regular file" in one_line(r.stderr)
    r = motorid("sessions", "--out", str(session.parent), cwd=tmp_path)
    assert r.returncode == 0 and "bad" in r.stdout


# -- item 7: no writing through links ------------------------------------------------------------

@pytest.mark.parametrize("name", ["report.md", "models.mat", "step_response.png", "models.json",
                                  "session.json", "recording.rrd"])
def test_fit_never_writes_through_a_planted_link(session, tmp_path, capsys, name):
    link = session / name
    # the link's target holds what the file held (a session.json still reads as one)
    victim = tmp_path / "victim"
    victim.write_bytes(link.read_bytes() if link.exists() else b"precious\n")
    before = victim.read_bytes()
    link.unlink(missing_ok=True)
    link.symlink_to(victim)
    code = run_main(["fit", str(session), "--method", "arx"])  # with plots: the PNGs too
    assert code == EXIT_USAGE
    line = one_line(capsys.readouterr().err)
    assert f"{link}" in line and "symbolic link" in line
    assert victim.read_bytes() == before
    assert link.is_symlink()
    assert not [p for p in session.iterdir() if p.name.endswith(".tmp")]


def test_every_file_a_run_and_a_fit_write_goes_through_the_safe_write(session, monkeypatch):
    """Each file lands by rename from a temporary file in the same folder."""
    import motorid.safefile as safefile

    landed = []
    real = os.replace

    def spy(src, dst, *a, **kw):
        landed.append((Path(src).parent, Path(dst)))
        return real(src, dst, *a, **kw)

    monkeypatch.setattr(safefile.os, "replace", spy)
    assert run_main(["fit", str(session), "--method", "arx", "oe"]) == 0
    names = {dst.name for _, dst in landed}
    assert {"models.json", "models.mat", "report.md", "step_response.png",
            "session.json", "recording.rrd"} <= names
    assert all(src == dst.parent == session for src, dst in landed)


# -- item 8: a corrupted models.json -----------------------------------------------------------

def test_a_corrupted_models_json_is_kept_aside_and_the_fit_goes_on(session, recorded, capsys):
    (session / "models.json").write_text("{x\n")
    assert run_main(["fit", str(session), "--no-plots"]) == 0
    out = capsys.readouterr()
    assert "models.json.bad" in out.out and out.err == ""
    assert (session / "models.json.bad").read_text() == "{x\n"
    # the re-fit reproduces the run's models exactly
    assert json.loads((session / "models.json").read_text()) == json.loads(
        (recorded / "models.json").read_text())


def test_a_models_json_that_is_not_a_regular_file_is_refused(session, capsys):
    (session / "models.json").unlink()
    os.mkfifo(session / "models.json")
    assert run_main(["fit", str(session), "--no-plots"]) == EXIT_USAGE
    assert "not a regular file" in one_line(capsys.readouterr().err)


# -- item 10: readers read regular files, line by bounded line ---------------------------------

def test_a_fifo_samples_csv_is_one_line_not_a_hang(session, tmp_path):
    (session / "samples.csv").unlink()
    os.mkfifo(session / "samples.csv")
    r = motorid("fit", str(session), "--no-plots", cwd=tmp_path)
    assert r.returncode == EXIT_USAGE
    line = one_line(r.stderr)
    assert "samples.csv" in line and "not a regular file" in line and "FIFO" in line


def test_a_samples_csv_linked_to_dev_zero_is_one_line_not_a_memory_error(session, tmp_path):
    (session / "samples.csv").unlink()
    (session / "samples.csv").symlink_to("/dev/zero")
    r = motorid("fit", str(session), "--no-plots", cwd=tmp_path)
    assert r.returncode == EXIT_USAGE
    assert "not a regular file" in one_line(r.stderr)


def test_an_endless_line_in_samples_csv_is_refused_in_one_line(session, tmp_path):
    with open(session / "samples.csv", "a") as f:
        f.write("0,96,9.6," + "1" * 5_000_000 + ",0.5\n")
    r = motorid("fit", str(session), "--no-plots", cwd=tmp_path)
    assert r.returncode == EXIT_USAGE
    line = one_line(r.stderr)
    assert "samples.csv" in line and "line 98" in line and "longer than" in line


@pytest.mark.parametrize("make", ["fifo", "dev_zero", "long_line"])
def test_csv_files_are_read_the_same_way(tmp_path, make):
    path = tmp_path / "data.csv"
    if make == "fifo":
        os.mkfifo(path)
    elif make == "dev_zero":
        path.symlink_to("/dev/zero")
    else:
        rows = "\n".join(f"{k},{np.sin(k):.6f}" for k in range(50))
        path.write_text("u,y\n" + rows + "\n1," + "2" * 5_000_000 + "\n")
    r = motorid("fit", "--csv", str(path), "--u", "u", "--y", "y", "--dt", "1", cwd=tmp_path)
    assert r.returncode == EXIT_USAGE
    line = one_line(r.stderr)
    assert str(path) in line
    assert ("line 52" in line and "longer than" in line) if make == "long_line" else (
        "not a regular file" in line)
