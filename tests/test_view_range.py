"""``motorid view`` on the parts of a recording: a monitoring session's recording rotates
with its sample chunks (one ``.rrd`` per chunk, one recording id), ``view`` opens every
part, ``--from``/``--to`` open only the parts of the range with views on that range, and a
killed monitor leaves every finished part readable."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from backends import record_uno_drift_baseline

from motorid.cli import main
from motorid.recording import has_footer
from motorid.session import observed_meta
from motorid.view_range import RangeError, plan_view

MOTORID = [sys.executable, "-m", "motorid"]
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def baseline(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("baseline")
    return record_uno_drift_baseline(out)


@pytest.fixture(scope="module")
def monitored(baseline, tmp_path_factory) -> Path:
    """70 s of monitoring in chunks of 20 s: chunks (and parts) from 0, 20, 40 and 60 s."""
    out = tmp_path_factory.mktemp("monitor")
    r = subprocess.run([*MOTORID, "monitor", "--sim", "--config", "uno-drift", "--baseline",
                        str(baseline), "--duration", "70s", "--chunk", "20s", "--quiet",
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return next(out.iterdir())


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    """A plain run: 3 experiments of 32 samples at 0.1 s with 5 s rests."""
    out = tmp_path_factory.mktemp("run")
    assert main(["run", "--sim", "--experiments", "3", "--quiet", "--no-plots",
                 "--no-viewer", "--out", str(out)]) == 0
    return next(out.iterdir())


def _times(part: Path, entity: str) -> np.ndarray:
    import rerun as rr

    ts = [np.asarray(c.to_record_batch().column("t").cast(pa.int64())) for c in
          rr.chunk.RrdReader(part).stream().filter(content=entity, has_timeline="t",
                                                   components="Scalars:scalars")]
    return np.sort(np.concatenate(ts)) / 1e9 if ts else np.zeros(0)


def _series_views(blueprint):
    import rerun.blueprint as rrb

    found = []

    def walk(node):
        if isinstance(node, rrb.TimeSeriesView):
            found.append(node)
        for sub in getattr(node, "contents", None) or []:
            if not isinstance(sub, str):
                walk(sub)

    walk(blueprint.root_container)
    return found


def _range_ns(view) -> list[int] | None:
    axis = view.properties.get("TimeAxis")
    if axis is None or axis.view_range is None:
        return None
    (r,) = axis.view_range.as_arrow_array().to_pylist()
    return [r["start"], r["end"]]


def test_the_recording_is_one_closed_part_per_chunk_split_at_the_chunks(monitored):
    import rerun as rr

    meta = json.loads((monitored / "session.json").read_text())
    chunks = meta["monitor"]["chunks"]
    assert [c["t0"] for c in chunks] == [0.0, 20.0, 40.0, 60.0]
    parts = sorted((monitored / "chunks").glob("recording-*.rrd"))
    assert [p.name for p in parts] == [f"recording-{i:06d}.rrd" for i in range(4)]
    assert not (monitored / "recording.rrd").exists()
    assert all(has_footer(p) for p in parts)
    assert len({rr.chunk.RrdReader(p).recordings()[0].recording_id for p in parts}) == 1
    # the 10 Hz means of each part lie within its chunk: the split is at the chunk's first
    # sample, and nothing is lost at a boundary (0.1 s apart, or 0.2 s where a block ended
    # inside a mean's 0.1 s)
    ys = [_times(p, "/signal/y") for p in parts]
    for i, t in enumerate(ys):
        assert t[0] == pytest.approx(chunks[i]["t0"])
        if i + 1 < len(chunks):
            assert t[-1] < chunks[i + 1]["t0"]
    joined = np.concatenate(ys)
    assert np.all(np.diff(joined) > 0) and np.diff(joined).max() <= 0.2 + 1e-9
    # every part is styled on its own; each window's trend is in the part of its time
    for p in parts:
        paths = set(rr.chunk.RrdReader(p).store().schema().entity_paths())
        assert {"/signal/u", "/signal/y", "/trend/gain/window", "/test/d2/value"} <= paths
    windows = [_times(p, "/trend/gain/window") for p in parts]
    assert sum(len(w) for w in windows) == len(
        (monitored / "estimates.csv").read_text().splitlines()) - 1


def test_view_opens_every_part_and_a_range_only_the_parts_it_overlaps(monitored):
    meta, _ = observed_meta(monitored)
    every = plan_view(monitored, meta)
    assert [p.path.name[-10:-4] for p in every.parts] == ["000000", "000001", "000002",
                                                          "000003"]
    assert every.shown is None and every.blueprint is not None  # the first part's views
    assert all(_range_ns(v) is None for v in _series_views(every.blueprint))

    def opened(t_from, t_to):
        return [int(p.path.stem[-6:]) for p in plan_view(monitored, meta, t_from, t_to).parts]

    assert opened(25.0, 45.0) == [1, 2]
    assert opened(None, 10.0) == [0]
    assert opened(20.0, 39.0) == [1]          # a part holds [its start, the next's start)
    assert opened(65.0, None) == [3]
    assert opened(5.0, 65.0) == [0, 1, 2, 3]


def test_a_range_gives_every_time_series_view_that_visible_range(monitored):
    meta, _ = observed_meta(monitored)
    plan = plan_view(monitored, meta, 25.0, 45.0)
    assert plan.shown == (25.0, 45.0)
    views = _series_views(plan.blueprint)
    # three trends, the two tests, u and y, and (uno-drift measures the current) the seven
    # physical parameters R, L, K, J, b, Fc, u_dz
    assert meta["monitor"]["baseline"]["physical"]
    assert len(views) == 6 + 7
    assert {tuple(_range_ns(v)) for v in views} == {(25_000_000_000, 45_000_000_000)}
    # a --to past the end shows up to the end, and says so
    end = meta["monitor"]["chunks"][-1]["t1"]
    late = plan_view(monitored, meta, 50.0, 3600.0)
    assert late.shown == (50.0, end)
    assert any("past the end of the session" in n for n in late.notes)


def test_bad_ranges_are_refused_in_one_line(monitored, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    meta, _ = observed_meta(monitored)
    with pytest.raises(RangeError, match=r"--to 0:00:20 is not after --from 0:00:40"):
        plan_view(monitored, meta, 40.0, 20.0)
    with pytest.raises(RangeError, match=r"--from 0:02:00 is past the end of .*, which is "
                                         r"0:01:1\d long; give an earlier --from"):
        plan_view(monitored, meta, 120.0, None)
    for args, words in ((["--from", "40s", "--to", "20s"], "is not after --from"),
                        (["--from", "2min"], "past the end")):
        assert main(["view", str(monitored), *args]) == 2
        lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(lines) == 1 and words in lines[0], lines
    with pytest.raises(SystemExit) as e:
        main(["view", str(monitored), "--to", "5 parsecs"])
    assert e.value.code == 2 and "not a duration" in capsys.readouterr().err


def test_a_plain_run_session_shows_a_range_on_its_device_clock_views(study):
    meta, _ = observed_meta(study)
    t = np.loadtxt(study / "samples.csv", delimiter=",", skiprows=1)[:, 2]
    plan = plan_view(study, meta, 5.0, 12.0)
    assert [p.path.name for p in plan.parts] == ["recording.rrd"]
    lo, hi = t.min() + 5.0, t.min() + 12.0
    assert plan.shown == (pytest.approx(lo), pytest.approx(hi))
    tabs = plan.blueprint.root_container
    assert [str(c.name) for c in tabs.contents][tabs.active_tab] == "session"
    session_tab = [c for c in tabs.contents if str(c.name) == "session"][0]
    want = [round(lo * 1e9), round(hi * 1e9)]
    assert [_range_ns(v) for v in session_tab.contents] == [want] * 3  # u, y and i
    experiments = [c for c in tabs.contents if str(c.name) == "experiments"][0]
    assert {tuple(_range_ns(v)) for v in experiments.contents} == {(0, 3_200_000_000)}
    with pytest.raises(RangeError, match="past the end"):
        plan_view(study, meta, 600.0, None)


def test_a_killed_monitor_leaves_every_finished_part_readable_and_view_repairs_the_last(
        baseline, tmp_path):
    import rerun as rr

    out = tmp_path / "sessions"
    proc = subprocess.Popen([*MOTORID, "monitor", "--sim", "--config", "uno-drift",
                             "--baseline", str(baseline), "--duration", "2h", "--chunk",
                             "10s", "--quiet", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while not list(out.glob("*/chunks/recording-000004.rrd")):
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    (folder,) = out.iterdir()
    parts = sorted((folder / "chunks").glob("recording-*.rrd"))
    assert len(parts) >= 5
    # a part is closed (its footer written) when the next one is set up: all but the last
    # two are closed whatever the moment of the kill, and every part written to reads
    assert all(has_footer(p) for p in parts[:-2])
    written = [p for p in parts if p.stat().st_size > 0]
    assert len(written) >= len(parts) - 1
    unclosed = [p for p in written if not has_footer(p)]  # the one being written, if any
    assert unclosed in ([], written[-1:])
    for p in written[:-1]:
        assert len(_times(p, "/signal/y")) > 0
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = subprocess.run([*MOTORID, "view", str(folder)], capture_output=True, text=True,
                       timeout=300, env=env)
    assert r.returncode == 2 and "no display" in r.stderr
    assert "crashed" in r.stderr
    assert all(f"{p.name} rewritten with its footer" in r.stderr for p in unclosed)
    assert all(has_footer(p) for p in written)
    # (the last may hold nothing yet, killed right after its file header)
    assert {r.application_id for p in written for r in rr.chunk.RrdReader(p).recordings()
            } == {"motorid"}
    assert rr.chunk.RrdReader(written[-2]).recordings()[0].application_id == "motorid"
