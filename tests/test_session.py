"""Session folders: exact round trip, crash-safe CSV, clear errors, listing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from motorid.config import load_config
from motorid.session import SessionError, SessionWriter, list_sessions, load_session
from motorid.sink import ExperimentRecord, LiveEstimate, RunContext
from motorid.transport.base import DeviceInfo, ExperimentStats, SampleBlock

INFO = DeviceInfo("sim", "test rig", 1e-5, 10.0, encoder_cpr=4000, pwm_max=255,
                  supply_voltage=12.0)


def _ctx(experiments: int, samples: int, dt: float = 1e-3) -> RunContext:
    cfg = load_config("uno").with_overrides(experiments=experiments, samples=samples)
    return RunContext(INFO, cfg, dt, ["a1", "b1"], ["arx"], 1)


def _ended(stats: ExperimentStats) -> tuple[ExperimentRecord, LiveEstimate]:
    empty = np.zeros(0)
    return (ExperimentRecord(stats.experiment_id, stats, empty, empty, empty, empty),
            LiveEstimate(0, np.zeros(2), np.zeros(2)))


def _block(e, k0, n, rng):
    t = 100.0 + e * 5 + (k0 + np.arange(n)) * 1e-3
    return SampleBlock(e, k0 // n, k0, t, rng.normal(size=n), rng.normal(size=n) * 1e3)


def test_samples_round_trip_bit_for_bit(tmp_path):
    rng = np.random.default_rng(1)
    w = SessionWriter(tmp_path, "sim", {"name": "x"})
    w.start(_ctx(experiments=2, samples=64))
    blocks = [_block(e, k0, 32, rng) for e in range(2) for k0 in (0, 32)]
    for b in blocks:
        w.block(b)
    for e in range(2):
        w.experiment_end(*_ended(ExperimentStats(e, 64, n_received=64, n_blocks=2,
                                                 done_reason="complete")))
    w.end("complete", summary={"static_gain": 1.5})
    w.abort("too late", None)  # the record is final: a later abort changes nothing
    data = load_session(w.path)
    assert data.status == "complete"
    assert data.sample_period == 1e-3
    exps = list(data.experiments())
    assert [e.experiment_id for e in exps] == [0, 1]
    for e, ex in enumerate(exps):
        u = np.concatenate([b.u for b in blocks[2 * e: 2 * e + 2]])
        y = np.concatenate([b.y for b in blocks[2 * e: 2 * e + 2]])
        np.testing.assert_array_equal(ex.u, u)  # repr of floats: exact
        np.testing.assert_array_equal(ex.y, y)
        assert ex.k.tolist() == list(range(64)) and ex.gaps == 0
    meta = data.meta
    assert meta["calibration"]["volts_per_duty"] == 12.0 / 255
    assert meta["calibration"]["rad_s_per_count"] == pytest.approx(2 * np.pi / 4.0)
    assert meta["transport"]["device"]["name"] == "test rig"
    assert meta["samples"] == {"planned": 128, "received": 128, "experiments_planned": 2,
                               "experiments_complete": 2}
    assert {"motorid", "numpy", "rerun-sdk"} <= set(meta["versions"])
    assert meta["summary"] == {"static_gain": 1.5}


def test_running_session_is_readable_and_a_torn_line_is_ignored(tmp_path):
    rng = np.random.default_rng(2)
    w = SessionWriter(tmp_path, "serial", {})
    w.start(_ctx(experiments=1, samples=100))
    w.block(_block(0, 0, 10, rng))
    # samples are on disk before the session ends; a crash can tear the last line
    with open(w.path / "samples.csv", "a") as f:
        f.write("0,10,100.01,0.5")
    data = load_session(w.path)
    assert data.status == "running"
    assert len(data.samples) == 10
    assert json.loads((w.path / "session.json").read_text())["status"] == "running"
    w.abort("test over", None)


def test_unwritable_out_is_one_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(SessionError, match="choose a writable --out"):
        SessionWriter(blocker / "sessions", "sim", {})


def test_not_a_session(tmp_path):
    with pytest.raises(SessionError, match="not a motorid session"):
        load_session(tmp_path)


def test_list_sessions_and_unique_names(tmp_path):
    a = SessionWriter(tmp_path, "sim", {})
    b = SessionWriter(tmp_path, "sim", {})
    assert a.path != b.path and a.path.name.endswith("-sim")
    a.end("complete")
    b.abort("interrupted", None)
    rows = list_sessions(tmp_path)
    assert sorted(r["status"] for r in rows) == ["aborted", "complete"]
    assert list_sessions(tmp_path / "missing") == []
