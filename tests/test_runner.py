"""The runner on the simulated transport: fits as it goes, gaps never spliced, clean aborts."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from motorid import ident
from motorid.analysis import analyse
from motorid.config import load_config
from motorid.runner import Runner, VoltageLimitExceeded
from motorid.session import SessionWriter, load_session
from motorid.sink import SinkBase
from motorid.transport.base import LinkLost
from motorid.transport.sim import SimTransport

PAPER_THETA = np.array([-0.92439, 0.12873, 0.05414, 0.02760])


class LossySim(SimTransport):
    """The simulated rig behind a link that loses the blocks starting at given samples."""

    def __init__(self, *args, lose: dict[int, set[int]], fail_at: tuple | None = None, **kw):
        super().__init__(*args, **kw)
        self.lose = lose
        self.fail_at = fail_at

    def _run(self, request, stats):
        for block in super()._run(request, stats):
            e = request.experiment_id
            if self.fail_at == (e, block.k0):
                raise LinkLost(f"device vanished in experiment {e} at sample {block.k0}")
            if block.k0 in self.lose.get(e, set()):
                continue
            yield block


class Recorder(SinkBase):
    def __init__(self, interrupt_after: int | None = None):
        self.events: list[str] = []
        self.blocks = 0
        self.interrupt_after = interrupt_after

    def start(self, ctx):
        self.events.append("start")

    def block(self, block):
        self.blocks += 1
        if self.interrupt_after is not None and self.blocks == self.interrupt_after:
            raise KeyboardInterrupt

    def experiment_end(self, record, live):
        self.events.append(f"end{record.experiment_id}")
        self.live = live

    def finish(self, result):
        self.events.append("finish")

    def abort(self, reason, partial):
        self.events.append(f"abort:{reason}")


def _cfg(experiments=4, **over):
    return load_config("paper").with_overrides(experiments=experiments, **over)


def test_runner_fits_each_experiment_and_keeps_the_running_mean(tmp_path):
    cfg = _cfg(6)
    transport = SimTransport(config=cfg)
    rec = Recorder()
    session = SessionWriter(tmp_path, "sim", cfg.to_dict())
    with transport:
        runner = Runner(transport, cfg, sinks=[session, rec])
        result = runner.run()
    assert rec.events == ["start", *[f"end{i}" for i in range(6)], "finish"]
    assert [len(r.k) for r in runner.records] == [32] * 6
    thetas = np.array([r.model.theta for r in runner.records])
    np.testing.assert_allclose(rec.live.mean, thetas.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(rec.live.std, thetas.std(axis=0, ddof=1), rtol=1e-9)
    np.testing.assert_allclose(result.thetas, thetas, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(result.models["mean"].theta, thetas.mean(axis=0), rtol=1e-9)
    assert set(result.models) >= {"first", "mean", "arx", "iv", "sriv", "oe", "noise_free"}
    np.testing.assert_allclose(result.true["theta"], PAPER_THETA, atol=5e-6)
    # noise-free data of the true model: LS recovers eq. (3) exactly (the paper's eq. 14)
    np.testing.assert_allclose(result.models["noise_free"].theta, result.true["theta"],
                               atol=1e-9)
    assert transport.output_zeroed


def test_a_lost_block_is_counted_and_never_spliced(tmp_path):
    cfg = load_config("paper")
    cfg = cfg.with_overrides(experiments=3)
    cfg = dataclasses.replace(cfg, experiment=dataclasses.replace(cfg.experiment, block_size=5))
    transport = LossySim(config=cfg, lose={1: {10}})  # samples 10..14 of experiment 1 lost
    session = SessionWriter(tmp_path, "sim", cfg.to_dict())
    with transport:
        runner = Runner(transport, cfg, sinks=[session])
        result = runner.run()
    rec = runner.records[1]
    assert rec.stats.gaps == 1 and rec.stats.missing_samples == 5
    assert rec.k.tolist() == [*range(10), *range(15, 32)]
    pieces = [ident.Experiment(rec.u[:10], rec.y[:10], 0.1),
              ident.Experiment(rec.u[10:], rec.y[10:], 0.1)]
    np.testing.assert_allclose(rec.model.theta, ident.fit(pieces, method="arx").theta,
                               rtol=1e-12)
    spliced = ident.fit([ident.Experiment(rec.u, rec.y, 0.1)], method="arx").theta
    assert np.max(np.abs(spliced - rec.model.theta)) > 1e-3
    meta = json.loads((session.path / "session.json").read_text())
    assert meta["gaps"]["per_experiment"] == [0, 1, 0]
    assert meta["gaps"]["total"] == 1 and meta["gaps"]["missing_samples"] == 5
    assert meta["samples"]["received"] == 3 * 32 - 5
    assert meta["samples"]["experiments_complete"] == 2
    assert result.gaps == [0, 1, 0]
    assert result.to_dict()["experiments"][1]["gaps"] == 1
    # the saved session splits experiment 1 at the same place
    data = load_session(session.path)
    ex1 = list(data.experiments())[1]
    assert [len(p[0]) for p in ex1.pieces()] == [10, 17]


def test_ctrl_c_zeroes_output_and_keeps_every_sample(tmp_path):
    cfg = _cfg(5)
    cfg = dataclasses.replace(cfg, experiment=dataclasses.replace(cfg.experiment, block_size=8))
    transport = SimTransport(config=cfg)
    rec = Recorder(interrupt_after=10)  # block 10: experiment 2, samples 8..15
    session = SessionWriter(tmp_path, "sim", cfg.to_dict())
    with pytest.raises(KeyboardInterrupt), transport:
        Runner(transport, cfg, sinks=[session, rec]).run()
    assert transport.output_zeroed
    assert rec.events[-1] == "abort:interrupted (Ctrl+C)"
    data = load_session(session.path)  # the session sink marked it aborted itself
    assert data.status == "aborted"
    assert data.meta["error"] == "interrupted (Ctrl+C)"
    assert len(data.samples) == 2 * 32 + 16  # the interrupted block was written first
    assert data.meta["samples"]["received"] == 80


def test_transport_error_aborts_with_the_samples_so_far(tmp_path):
    cfg = _cfg(3)
    transport = LossySim(config=cfg, lose={}, fail_at=(1, 0))
    rec = Recorder()
    session = SessionWriter(tmp_path, "sim", cfg.to_dict())
    with pytest.raises(LinkLost, match="experiment 1"), transport:
        Runner(transport, cfg, sinks=[session, rec]).run()
    assert rec.events[-1].startswith("abort:device vanished")
    assert session.meta["samples"]["received"] == 32
    assert session.meta["status"] == "aborted"
    assert session.meta["error"] == "device vanished in experiment 1 at sample 0"
    # experiment 0 ended before the loss: it is counted and fitted
    assert session.meta["gaps"]["per_experiment"] == [0, 0]
    assert rec.events[:2] == ["start", "end0"]


def test_analyse_pools_pieces_and_oe_beats_the_mean_of_ls():
    cfg = _cfg(40, excitation="prbs")
    transport = SimTransport(config=cfg)
    with transport:
        runner = Runner(transport, cfg)
        result = runner.run()
    err = {k: result.metrics[k]["theta_error"] for k in ("mean", "arx", "iv", "sriv", "oe")}
    assert err["oe"] < 0.01 and err["sriv"] < 0.01 and err["iv"] < 0.01
    assert err["mean"] > 10 * err["oe"]  # the paper's mean of LS stays biased
    # analysing the same records again reuses their per-experiment fits and gives the
    # same result; so does a fresh analysis that fits every experiment itself
    models = [r.model for r in runner.records]
    again = analyse(runner.records, cfg.fit, 0.1, true_model=transport.true_model(0.1),
                    paper=True)
    assert [r.model for r in runner.records] == models  # the very same objects
    fresh = [dataclasses.replace(r, model=None) for r in runner.records]
    anew = analyse(fresh, cfg.fit, 0.1, true_model=transport.true_model(0.1), paper=True)
    for other in (again, anew):
        assert json.dumps(other.to_dict(), sort_keys=True) == json.dumps(result.to_dict(),
                                                                         sort_keys=True)


class OverdrivingSim(SimTransport):
    """A device that applies more than it was asked (a broken clamp)."""

    def _run(self, request, stats):
        for block in super()._run(request, stats):
            yield type(block)(block.experiment_id, block.seq, block.k0, block.t,
                              block.u * 2.0, block.y)


def test_a_device_above_the_voltage_limit_stops_the_study(tmp_path):
    cfg = load_config("paper").with_overrides(experiments=3)
    cfg = dataclasses.replace(cfg, experiment=dataclasses.replace(cfg.experiment,
                                                                 voltage_limit=1.5))
    transport = OverdrivingSim(config=cfg)
    with pytest.raises(VoltageLimitExceeded, match="applied 2 V, above the voltage limit 1.5 V"):
        with transport:
            Runner(transport, cfg).run()
    assert transport.output_zeroed


@pytest.mark.parametrize("kind", ["step", "prbs", "multisine", "chirp"])
def test_every_excitation_drives_the_rig_and_oe_beats_the_mean_of_ls(kind):
    cfg = _cfg(10, excitation=kind)
    transport = SimTransport(config=cfg)
    with transport:
        runner = Runner(transport, cfg)
        result = runner.run()
    expected_u = cfg.excitation.generate(32, 0.1)
    for record in runner.records:
        np.testing.assert_array_equal(record.u, expected_u)  # applied exactly: no PWM here
    err = {k: result.metrics[k]["theta_error"] for k in ("mean", "oe")}
    assert err["oe"] < 0.1 and err["oe"] < 0.5 * err["mean"]


@pytest.mark.parametrize("rest, flagged", [(0.05, [1, 2]), (0.5, [])])
def test_experiments_that_start_before_the_motor_stopped_are_named(rest, flagged):
    # the uno rig's mechanical time constant is about 60 ms: a 50 ms rest leaves it turning
    cfg = load_config("uno").with_overrides(experiments=3)
    cfg = dataclasses.replace(cfg, experiment=dataclasses.replace(cfg.experiment, rest=rest))
    transport = SimTransport(config=cfg)
    with transport:
        result = Runner(transport, cfg).run()
    assert [r["experiment"] for r in result.not_at_rest] == flagged
    for r in result.not_at_rest:
        assert r["share_of_peak"] > 0.1 and r["start_speed"] > 0
    assert result.to_dict()["not_at_rest"] == result.not_at_rest


def test_measurement_noise_at_the_first_sample_is_not_taken_for_motion():
    # the paper's study: 3 % noise on a motor at rest at k = 0; 200 experiments give first
    # samples up to about 3 σ, which is more than 2 % of the peak but not motion
    cfg = load_config("paper")
    transport = SimTransport(config=cfg)
    with transport:
        runner = Runner(transport, cfg)
        result = runner.run()
    y0 = np.abs([r.y[0] for r in runner.records])
    peak = max(np.max(np.abs(r.y)) for r in runner.records)
    assert np.sum(y0 > 0.02 * peak) > 0  # the plain share-of-peak test would flag these
    assert result.not_at_rest == []
