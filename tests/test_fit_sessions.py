"""`motorid fit SESSION --validate OTHER` and `motorid sessions --json` on simulated runs."""

from __future__ import annotations

import json

import pytest

from motorid.cli import main
from motorid.ident.validation import CONSTANT_INPUT


@pytest.fixture(scope="module")
def two_sessions(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "sessions"
    for seed in (1, 2):
        assert main(["run", "--sim", "--experiments", "20", "--seed", str(seed), "--out",
                     str(out), "--quiet", "--no-viewer", "--no-plots"]) == 0
    return out, sorted(p for p in out.iterdir() if (p / "session.json").is_file())


def test_refit_validated_on_another_session_reports_everywhere(two_sessions, capsys):
    _, (train, test) = two_sessions
    capsys.readouterr()
    assert main(["fit", str(train), "--validate", str(test), "--no-plots"]) == 0
    printed = capsys.readouterr().out
    assert "validation on" in printed and test.name in printed
    models = json.loads((train / "models.json").read_text())
    v = models["validation"]
    assert v["source"] == str(test) and v["experiments"] == 20 and v["n_samples"] == 20 * 32
    oe = v["models"]["oe"]
    assert oe["fit_percent"] > 80 and oe["whiteness"]["passed"]    # 3 % noise on steps
    # the true model of the simulated rig is scored too, as the reference
    assert v["models"]["true"]["rmse_simulation"] == pytest.approx(oe["rmse_simulation"],
                                                                   rel=0.05)
    report = (train / "report.md").read_text()
    assert f"## Validation on {test}" in report and "| output error (OE) |" in report
    # a step session's input is constant on the scored rows: the independence test has
    # no degrees of freedom, and the table, models.json and report.md say so
    for name, row in v["models"].items():
        assert row["independence"] is None and row["whiteness_reason"] is None, name
        assert row["independence_reason"] == CONSTANT_INPUT, name
    line = f"independence p — (every estimate): {CONSTANT_INPUT}"
    assert line in printed.splitlines()
    assert f"- {line}" in report.splitlines()


def test_refit_json_replaces_the_table(two_sessions, capsys):
    _, (train, _) = two_sessions
    capsys.readouterr()
    assert main(["fit", str(train), "--json", "--no-plots"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["source"] == {"kind": "session", "path": str(train)}
    assert doc["written"][0].endswith("models.json") and doc["models"]["oe"]["converged"]


def test_sessions_json(two_sessions, capsys):
    out, folders = two_sessions
    capsys.readouterr()
    assert main(["sessions", "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["format"] == 1 and doc["command"] == "sessions"
    rows = doc["sessions"]
    assert [r["path"] for r in rows] == [str(p) for p in folders]
    for r in rows:
        assert set(r) == {"id", "path", "status", "transport", "config", "start", "end",
                          "experiments_complete", "experiments_planned", "samples", "gaps",
                          "method", "static_gain", "time_constants"}
        assert (r["status"], r["transport"], r["config"]) == ("complete", "sim", "paper")
        assert r["experiments_complete"] == 20 and r["samples"] == 640 and r["gaps"] == 0
        assert r["method"] == "oe" and r["static_gain"] == pytest.approx(0.4, rel=0.02)
    assert main(["sessions", "--out", str(out / "none"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["sessions"] == []


def test_a_time_range_of_a_run_session_is_refused_in_one_line(two_sessions, capsys):
    _, (train, _) = two_sessions
    before = (train / "models.json").read_bytes()
    capsys.readouterr()
    assert main(["fit", str(train), "--from", "1s", "--no-plots"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--from/--to select a time range of a monitoring session" in err
    assert "leave out --from/--to" in err
    assert (train / "models.json").read_bytes() == before  # nothing rewritten
