"""The Rerun recording of a run with the current: i beside u and y (every sample), and the
physical model's simulated current over it."""

from __future__ import annotations

import argparse

import numpy as np

from motorid.cli.physical import PhysicalSink
from motorid.config import load_config
from motorid.runner import Runner
from motorid.transport.sim import SimTransport
from motorid.viz import RerunSink, default_blueprint


def _rows(reader, entity):
    return sum(c.to_record_batch().num_rows for c in reader.stream().filter(
        content=entity, has_timeline="t", components="Scalars:scalars").to_chunks())


def _values(reader, entity):
    out = []
    for c in reader.stream().filter(content=entity, has_timeline="t",
                                    components="Scalars:scalars").to_chunks():
        col = c.to_record_batch().column("Scalars:scalars")
        out += [v[0] for v in col.to_pylist()]
    return np.array(out)


def test_the_recording_plots_i_and_the_physical_models_current(tmp_path):
    import rerun as rr

    cfg = load_config("uno-physical").with_overrides(experiments=2, samples=600)
    args = argparse.Namespace(model="physical", friction="coulomb", deadzone=True,
                              offset=False, known=None)
    sink = RerunSink(tmp_path / "r.rrd")
    with SimTransport(config=cfg) as transport:
        runner = Runner(transport, cfg, sinks=[PhysicalSink(args), sink])
        result = runner.run()
    assert result.physical is not None
    reader = rr.chunk.RrdReader(tmp_path / "r.rrd")
    paths = set(reader.store().schema().entity_paths())
    assert {"/i/exp0000", "/i/exp0001", "/i/session/exp0000", "/i_physical/exp0000",
            "/i_physical/exp0001"} <= paths
    assert [_rows(reader, f"/i/session/exp{e:04d}") for e in range(2)] == [600, 600]
    measured = _values(reader, "/i/exp0000")
    np.testing.assert_array_equal(measured, runner.records[0].i)  # the samples, as recorded
    simulated = _values(reader, "/i_physical/exp0000")
    assert len(simulated) == 600
    # the model's current follows the measured one to the sensor's noise (σ 20 mA, 26 mA
    # per count)
    assert np.sqrt(np.mean((simulated - measured) ** 2)) < 0.05


def test_without_the_current_there_is_no_current_view(tmp_path):
    import rerun as rr

    cfg = load_config("uno").with_overrides(experiments=1, samples=200)
    cfg = cfg.__class__(**{**cfg.__dict__, "experiment": cfg.experiment.__class__(
        **{**cfg.experiment.__dict__, "current": False})})
    with SimTransport(config=cfg) as transport:
        Runner(transport, cfg, sinks=[RerunSink(tmp_path / "r.rrd")]).run()
    paths = set(rr.chunk.RrdReader(tmp_path / "r.rrd").store().schema().entity_paths())
    assert not any(p.startswith("/i") for p in paths)


def _view_names(bp) -> list[list[str]]:
    return [[str(v.name) for v in tab.contents] for tab in bp.root_container.contents]


def test_the_blueprint_has_a_current_view_only_with_the_current():
    with_i = _view_names(default_blueprint(["a1"], ["arx"], current=True))
    without = _view_names(default_blueprint(["a1"], ["arx"]))
    assert with_i[0][2] == "current i (A) of each experiment"          # experiments tab
    assert with_i[1][1] == "current: physical model (line) vs measurement (dots), A"
    assert with_i[4][2] == "i (A), device time (s)"                     # session tab
    assert [len(t) for t in without] == [len(t) - (k in (0, 1, 4))
                                         for k, t in enumerate(with_i)]
