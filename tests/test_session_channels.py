"""The current (``i``) and the setpoint (``r``) columns of ``samples.csv``: written when the
run records them, with their units, read back exactly by every reader; a five-column
session of an older motorid still loads."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from motorid.analysis import refit_session, session_records
from motorid.config import load_config
from motorid.session import (
    SAMPLES_HEADER,
    SessionError,
    SessionWriter,
    list_sessions,
    load_session,
    read_samples_columns,
    repair_session,
)
from motorid.sink import ExperimentRecord, LiveEstimate, RunContext
from motorid.transport.base import DeviceInfo, ExperimentStats, SampleBlock

INFO = DeviceInfo("sim", "test rig", 1e-5, 10.0, encoder_cpr=4000, pwm_max=255,
                  supply_voltage=12.0, capabilities=frozenset({"current", "closed_loop"}))


def _ctx(experiments: int, samples: int, channels: tuple[str, ...] = ()) -> RunContext:
    cfg = load_config("uno").with_overrides(experiments=experiments, samples=samples)
    return RunContext(INFO, cfg, 1e-3, ["a1", "b1"], ["arx"], 1, channels=channels)


def _block(e: int, k0: int, n: int, rng, i: bool = False, r: bool = False) -> SampleBlock:
    t = 3.0 + e + (k0 + np.arange(n)) * 1e-3
    return SampleBlock(e, k0 // n, k0, t, rng.normal(size=n), rng.normal(size=n) * 1e3,
                       i=rng.normal(size=n) / 7 if i else None,
                       r=rng.normal(size=n) * 50 if r else None)


def _end(w: SessionWriter, e: int, n: int) -> None:
    stats = ExperimentStats(e, n, n_received=n, n_blocks=2, done_reason="complete")
    empty = np.zeros(0)
    w.experiment_end(ExperimentRecord(e, stats, empty, empty, empty, empty),
                     LiveEstimate(0, np.zeros(2), np.zeros(2)))


@pytest.mark.parametrize("channels", [("i",), ("r",), ("i", "r")])
def test_the_channels_round_trip_bit_for_bit_with_their_units(tmp_path, channels):
    rng = np.random.default_rng(3)
    w = SessionWriter(tmp_path, "sim", {"name": "x"})
    w.start(_ctx(2, 64, channels))
    blocks = [_block(e, k0, 32, rng, "i" in channels, "r" in channels)
              for e in range(2) for k0 in (0, 32)]
    for b in blocks:
        w.block(b)
    for e in range(2):
        _end(w, e, 64)
    w.end("complete")
    header = (w.path / "samples.csv").read_text().splitlines()[0]
    assert header == SAMPLES_HEADER + "".join("," + c for c in channels)
    data = load_session(w.path)
    assert data.columns == ("experiment", "k", "t", "u", "y", *channels)
    assert data.channels == channels
    units = {"i": "A", "r": "rad/s"}
    assert data.meta["columns"] == {"experiment": None, "k": None, "t": "s", "u": "V",
                                    "y": "rad/s", **{c: units[c] for c in channels}}
    for c in channels:
        assert data.meta["calibration"][f"{c}_unit"] == units[c]
    records = session_records(data)
    for e, rec in enumerate(records):
        for c in ("u", "y", "i", "r"):
            got = getattr(rec, c)
            if c in ("i", "r") and c not in channels:
                assert got is None
                continue
            want = np.concatenate([getattr(b, c) for b in blocks[2 * e: 2 * e + 2]])
            np.testing.assert_array_equal(got, want)  # repr of floats: exact


def test_a_block_without_a_channel_of_the_session_is_written_nan(tmp_path):
    rng = np.random.default_rng(4)
    w = SessionWriter(tmp_path, "sim", {})
    w.start(_ctx(1, 32, ("i",)))
    w.block(_block(0, 0, 16, rng, i=True))
    w.block(_block(0, 16, 16, rng, i=False))
    w.end("complete")
    ex = next(load_session(w.path).experiments())
    assert np.isfinite(ex.i[:16]).all() and np.isnan(ex.i[16:]).all()


def test_a_five_column_session_of_an_older_motorid_loads_and_fits(tmp_path):
    """The layout before the channels existed: no ``columns`` key, five columns."""
    src = SessionWriter(tmp_path / "new", "sim", {})
    cfg = load_config("uno").with_overrides(experiments=2, samples=200)
    src.start(RunContext(INFO, cfg, 1e-3, ["a1"], ["arx"], 1))
    rng = np.random.default_rng(5)
    u = np.where(rng.random(400) > 0.5, 9.0, 3.0)
    y = np.zeros(400)
    for k in range(1, 400):
        y[k] = 0.9 * y[k - 1] + 0.5 * u[k - 1]
    for e in range(2):
        sl = slice(200 * e, 200 * (e + 1))
        src.block(SampleBlock(e, 0, 0, np.arange(200) * 1e-3, u[sl], y[sl]))
        _end(src, e, 200)
    src.end("complete")
    meta = json.loads((src.path / "session.json").read_text())
    meta.pop("columns")
    for key in [k for k in meta["calibration"] if k.endswith("_unit")]:
        del meta["calibration"][key]
    old = tmp_path / "old" / "20250101-000000-sim"
    old.mkdir(parents=True)
    (old / "session.json").write_text(json.dumps(meta))
    (old / "samples.csv").write_bytes((src.path / "samples.csv").read_bytes())
    assert (old / "samples.csv").read_text().startswith(SAMPLES_HEADER + "\n")
    data = load_session(old)
    assert data.columns == ("experiment", "k", "t", "u", "y") and data.channels == ()
    recs = session_records(data)
    assert [len(r.u) for r in recs] == [200, 200] and all(r.i is None for r in recs)
    assert [m["status"] for m in list_sessions(tmp_path / "old")] == ["complete"]
    result = refit_session(data)
    assert result.n_samples == [200, 200]


def test_a_crashed_session_with_the_current_is_recounted_and_keeps_it(tmp_path):
    rng = np.random.default_rng(6)
    w = SessionWriter(tmp_path, "serial", {})
    w.start(_ctx(2, 64, ("i",)))
    blocks = [_block(0, 0, 32, rng, i=True), _block(0, 32, 32, rng, i=True),
              _block(1, 0, 32, rng, i=True)]
    for b in blocks:
        w.block(b)
    with open(w.path / "samples.csv", "a") as f:
        f.write("1,32,4.032,0.5,12.")  # a torn line, as a kill in mid-write leaves it
    w._release()  # the writer died
    data = load_session(w.path)
    assert data.crashed and data.meta["samples"]["received"] == 96
    line = repair_session(data)
    assert line is not None and "96 samples recounted" in line
    again = load_session(w.path)
    assert again.status == "crashed" and again.channels == ("i",)
    exps = list(again.experiments())
    np.testing.assert_array_equal(exps[1].i, blocks[2].i)


def test_a_wrong_header_names_every_layout_it_accepts(tmp_path):
    path = tmp_path / "samples.csv"
    path.write_text("experiment,k,t,u,y,current\n0,0,0.0,1.0,2.0,3.0\n")
    with pytest.raises(SessionError, match=r"'experiment,k,t,u,y,current', expected "
                                           r"'experiment,k,t,u,y' or .*'experiment,k,t,u,y,i'"):
        read_samples_columns(path)
    path.write_text("experiment,k,t,u,y,i\n0,0,0.0,1.0,2.0\n")
    with pytest.raises(SessionError, match=r"expected 6 columns \(experiment,k,t,u,y,i\), "
                                           r"got 5"):
        read_samples_columns(path)


def test_an_empty_samples_file_left_by_a_crash_has_no_samples(tmp_path):
    path = tmp_path / "samples.csv"
    path.write_bytes(b"")
    columns, arr = read_samples_columns(path)
    assert columns == ("experiment", "k", "t", "u", "y") and arr.shape == (0, 5)


def test_the_record_of_blocks_carries_i_and_r():
    rng = np.random.default_rng(7)
    blocks = [_block(0, 0, 8, rng, i=True, r=True), _block(0, 8, 8, rng, i=True, r=True)]
    rec = ExperimentRecord.from_blocks(0, blocks, None)
    np.testing.assert_array_equal(rec.i, np.concatenate([b.i for b in blocks]))
    np.testing.assert_array_equal(rec.r, np.concatenate([b.r for b in blocks]))
    rec = ExperimentRecord.from_blocks(0, [_block(0, 0, 8, rng)], None)
    assert rec.i is None and rec.r is None


def _run(tmp_path, *extra: str) -> tuple:
    out = tmp_path / "s"
    cmd = [sys.executable, "-m", "motorid", "run", "--sim", "--config", "uno",
           "--experiments", "2", "--samples", "300", "--out", str(out), "--quiet",
           "--no-viewer", "--no-plots", *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    (folder,) = out.iterdir()
    return folder, load_session(folder)


def test_run_records_the_current_the_sim_offers_and_no_current_turns_it_off(tmp_path):
    folder, data = _run(tmp_path / "a")
    assert data.channels == ("i",) and len(data.samples) == 600
    recs = session_records(data)
    # the uno rig: 3 Ω, 1.5 mH, a 0.3 V dead zone. From rest, the 9 V PRBS drives the
    # current towards (u - 0.3) / 3 with τ = L/R = 0.5 ms: 1 - e^-2 of it one period later
    # (the shaft has barely moved), seen through a 26 mA-per-count ADC with 20 mA noise
    u0 = recs[0].u[0]
    assert recs[0].i[0] == pytest.approx(0.0, abs=0.1)
    assert recs[0].i[1] == pytest.approx((u0 - 0.3) / 3.0 * (1 - np.exp(-2.0)), abs=0.1)
    assert np.all(np.abs(recs[0].i) < 4.0)
    folder, data = _run(tmp_path / "b", "--no-current")
    assert data.channels == () and len(data.samples) == 600
    assert (folder / "samples.csv").read_text().startswith(SAMPLES_HEADER + "\n")
