"""The Rerun sink: columns per block, overlay limit, session series, estimates, no display."""

from __future__ import annotations

import time

import numpy as np
import pytest

from motorid.config import load_config
from motorid.runner import Runner
from motorid.transport.sim import SimTransport
from motorid.viz import RerunSink, ViewerUnreachable, default_blueprint, probe_viewer


def _rows(reader, entity, timeline):
    n = 0
    for chunk in reader.stream().filter(content=entity, has_timeline=timeline,
                                        components="Scalars:scalars").to_chunks():
        n += chunk.to_record_batch().num_rows
    return n


def test_sink_overlays_the_first_experiments_and_keeps_every_sample(tmp_path, monkeypatch):
    import rerun as rr

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    cfg = load_config("paper").with_overrides(experiments=3)
    sink = RerunSink(tmp_path / "r.rrd", viewer=True, overlay_limit=2)
    transport = SimTransport(config=cfg)
    with transport:
        Runner(transport, cfg, sinks=[sink]).run()
    assert any("no display" in n for n in sink.notes)
    reader = rr.chunk.RrdReader(tmp_path / "r.rrd")
    paths = set(reader.store().schema().entity_paths())
    assert {"/u/exp0000", "/u/exp0001", "/y/exp0001"} <= paths
    assert "/u/exp0002" not in paths  # beyond the overlay limit: only in the session series
    # every sample on the device clock, one series per experiment (no line across a rest)
    assert [_rows(reader, f"/y/session/exp{e:04d}", "t") for e in range(3)] == [32] * 3
    assert _rows(reader, "/u/exp0001", "t") == 32
    assert _rows(reader, "/residual/exp0000", "t") == 32  # the featured model's sim. error
    for what in ("experiment", "mean", "rls", "true"):
        assert _rows(reader, f"/theta/b1/{what}", "experiment") == 3
        assert _rows(reader, f"/theta/b1/{what}", "t") == 3
    for what in ("oe", "iv", "sriv", "arx", "oe_band/upper", "crb/lower"):
        assert _rows(reader, f"/theta/b1/{what}", "t") == 3, what  # pooled over the first n
    assert _rows(reader, "/step/oe", "t") == 32
    assert sink.logging_seconds > 0
    assert sink.views is not None and sink.views.running.n.tolist() == [1, 2, 3]


def test_blueprint_has_a_view_per_parameter_and_one_timeline():
    import rerun.blueprint as rrb

    from motorid.viz import TIMELINE

    bp = default_blueprint(["a1", "a2", "b1", "b2", "b3"], ["arx", "oe"], session=(0.0, 90.0))
    assert isinstance(bp, rrb.Blueprint)
    tabs = bp.root_container
    names = [str(c.name) for c in tabs.contents]
    assert names == ["experiments", "model vs measurement", "estimates", "step response",
                     "session"]
    estimates = tabs.contents[2].contents[1]
    assert [str(v.name).split(":")[0] for v in estimates.contents] == ["a1", "a2", "b1", "b2",
                                                                     "b3"]
    assert TIMELINE == "t"


def test_connect_to_a_closed_port_fails_fast_with_the_fix():
    t = time.monotonic()
    with pytest.raises(ViewerUnreachable, match="start one with `rerun`"):
        probe_viewer("rerun+http://127.0.0.1:9/proxy")
    assert time.monotonic() - t < 2.0
    with pytest.raises(ViewerUnreachable, match="not a viewer address"):
        probe_viewer("nonsense")


def test_times_are_exact_nanoseconds():
    from motorid.viz import _td

    t = np.arange(5) * 0.1 + 1234.5
    ns = _td(t).astype(np.int64)
    assert ns.tolist() == [1234500000000, 1234600000000, 1234700000000, 1234800000000,
                           1234900000000]


def test_run_streams_to_a_running_grpc_server_and_still_writes_the_file(tmp_path):
    import os
    import signal
    import socket
    import subprocess

    import rerun as rr

    from motorid.cli import main
    from motorid.viz import rerun_executable

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([*rerun_executable(), "--serve-grpc", "--bind", "127.0.0.1",
                               "--port", str(port), "--server-memory-limit", "64MiB"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                probe_viewer(f"rerun+http://127.0.0.1:{port}/proxy", timeout=0.2)
                break
            except ViewerUnreachable:
                assert server.poll() is None and time.monotonic() < deadline
                time.sleep(0.1)
        code = main(["run", "--sim", "--experiments", "3", "--quiet", "--no-plots",
                     "--out", str(tmp_path), "--connect",
                     f"rerun+http://127.0.0.1:{port}/proxy"])
        assert code == 0
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=10)
    rrd = next(tmp_path.glob("*/recording.rrd"))
    reader = rr.chunk.RrdReader(rrd)
    assert sum(_rows(reader, f"/y/session/exp{e:04d}", "t") for e in range(3)) == 3 * 32
