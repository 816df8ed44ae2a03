"""CanTransport against the emulated CAN node on python-can's in-process virtual bus."""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import replace

import can
import numpy as np
import pytest
from can.interfaces.virtual import channels as virtual_channels

from motorid.config import config_from_dict
from motorid.emulator.can_node import BusNode, CanNode
from motorid.emulator.device import DeviceFaults, EmulatedDevice
from motorid.motor import DCMotor
from motorid.protocol.can import CanCommand, unpack_frame
from motorid.protocol.can import CanFrame as Frame
from motorid.session import SessionWriter, load_session
from motorid.signals import PRBS, Step
from motorid.sink import SinkBase
from motorid.transport import (
    DeviceNotFound,
    ExperimentRequest,
    HandshakeTimeout,
    LinkLost,
    create_transport,
)
from motorid.transport.can import CanTransport

pytestmark = pytest.mark.can

MOTOR = DCMotor(J=1e-4, b=5e-5, R=1.0, L=1e-3, K1=0.05, K2=0.05)
DT = 0.002
_channels = itertools.count()


@pytest.fixture
def channel():
    """A virtual channel of its own for each test; no bus on it may outlive the test."""
    name = f"motorid-test-{next(_channels)}"
    yield name
    assert name not in virtual_channels, f"a bus on virtual channel {name} was not shut down"


def _device(faults: DeviceFaults | None = None) -> EmulatedDevice:
    return EmulatedDevice(MOTOR, encoder_cpr=65535, pwm_max=1000, supply_mv=24000,
                          faults=faults)


def _node(channel: str, node: int, **kw) -> BusNode:
    faults = kw.pop("faults", None)
    return BusNode(CanNode(_device(faults), node, **kw),
                   can.Bus(interface="virtual", channel=channel), own_bus=True)


def _request(e: int = 0, n: int = 200, excitation=None) -> ExperimentRequest:
    exc = excitation or PRBS(high=18.0, low=6.0, order=7, clock_period=3)
    return ExperimentRequest(e, DT, n, exc, 20.0, 32)


def _config(experiments: int, samples: int) -> object:
    return config_from_dict({
        "experiment": {"sample_period": DT, "samples": samples, "experiments": experiments,
                       "rest": 0.0, "voltage_limit": 20.0, "block_size": 32},
        "excitation": {"kind": "prbs", "high": 18.0, "low": 6.0, "order": 7,
                       "clock_period": 3, "seed": 1},
        "fit": {"na": 2, "nb": 3, "nk": 1, "methods": ["arx"]},
    }, name="can-test")


@pytest.mark.slow
def test_study_on_the_virtual_bus_records_a_session_and_recovers_the_motor(channel, tmp_path):
    from motorid.runner import Runner

    cfg = _config(experiments=2, samples=500)
    with _node(channel, 3), CanTransport(f"virtual:{channel}", node=3) as transport:
        session = SessionWriter(tmp_path, "can", cfg.to_dict())
        runner = Runner(transport, cfg, sinks=[session])
        runner.run()
    data = load_session(session.path)
    assert data.status == "complete"
    assert data.meta["samples"]["received"] == 1000
    assert data.meta["gaps"]["total"] == 0
    assert data.meta["transport"]["device"]["name"] == f"CAN node 3 on virtual:{channel}"
    assert data.meta["link"]["bad_frames"] == 0
    theta_true, *_ = MOTOR.discretize(DT).arx_theta("mean_speed")
    for record in runner.records:
        assert record.stats.n_received == 500 and record.stats.done_reason == "complete"
        theta = record.model.theta
        np.testing.assert_allclose(theta, theta_true, atol=0.01)
        gain = theta[2:].sum() / (1 + theta[:2].sum())
        assert gain == pytest.approx(theta_true[2:].sum() / (1 + theta_true[:2].sum()),
                                     rel=1e-3)


def test_the_node_heartbeats_every_100_ms(channel):
    with _node(channel, 4), can.Bus(interface="virtual", channel=channel) as bus:
        times = []
        deadline = time.monotonic() + 2.0
        while len(times) < 4 and time.monotonic() < deadline:
            msg = bus.recv(timeout=0.5)
            if msg is not None and msg.arbitration_id == (4 << 5 | CanCommand.HEARTBEAT):
                times.append(unpack_frame(Frame(msg.arbitration_id, bytes(msg.data)))[1])
    assert len(times) == 4
    assert [t["state"] for t in times] == [0, 0, 0, 0]
    steps = np.diff([t["time_us"] for t in times])
    assert np.all(steps >= 100_000) and np.median(steps) < 130_000 and steps.max() < 250_000


def test_node_heartbeat_schedule_on_the_device_clock():
    node = CanNode(_device(), 4)
    hb_id = 4 << 5 | CanCommand.HEARTBEAT

    def beats(frames):
        return [unpack_frame(f)[1]["time_us"] for f in frames if f.arbitration_id == hb_id]

    assert beats(node.poll(0.0)) == [0]
    assert node.poll(0.099) == [] and node.next_event_time() == pytest.approx(0.1)
    assert beats(node.poll(0.1)) == [100_000]
    # a host heartbeat is answered at once and restarts the 100 ms schedule
    assert beats(node.handle(Frame(4 << 5 | CanCommand.HOST_HEARTBEAT, b""), 0.15)) == [150_000]
    assert node.poll(0.2) == []
    assert beats(node.poll(0.25)) == [250_000]


def test_two_nodes_on_one_bus_do_not_disturb_each_other(channel):
    results: dict[int, list] = {}
    errors: list[BaseException] = []

    def study(node: int, excitation) -> None:
        try:
            with CanTransport(f"virtual:{channel}", node=node) as tr:
                blocks = list(tr.run(_request(0, 300, excitation)))
                results[node] = [blocks, tr.last_stats]
        except BaseException as exc:  # reported below
            errors.append(exc)

    with _node(channel, 1), _node(channel, 2):
        threads = [threading.Thread(target=study, args=(1, Step(amplitude=3.0, delay=10))),
                   threading.Thread(target=study, args=(2, Step(amplitude=-9.0, delay=50)))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=10)
    assert not errors, errors
    for node, level, delay in ((1, 3.0, 10), (2, -9.0, 50)):
        blocks, stats = results[node]
        u = np.concatenate([b.u for b in blocks])
        assert stats.n_received == 300 and stats.gaps == 0
        assert stats.link["bad_frames"] == 0
        assert np.all(u[:delay] == 0) and np.allclose(u[delay:], level)


def test_a_lost_sample_frame_is_a_counted_gap(channel):
    with _node(channel, 5, lose_samples=frozenset({77})):
        with CanTransport(f"virtual:{channel}", node=5) as tr:
            blocks = list(tr.run(_request(0, 200)))
    stats = tr.last_stats
    assert (stats.gaps, stats.missing_samples, stats.n_received) == (1, 1, 199)
    k = np.concatenate([np.arange(b.k0, b.k0 + len(b)) for b in blocks])
    assert 77 not in k and len(k) == 199
    t = np.concatenate([b.t for b in blocks])
    np.testing.assert_allclose(np.diff(t)[k[:-1] != 76], DT, rtol=1e-9)  # device clock kept


def test_a_silent_node_aborts_the_session_within_a_second_with_its_samples(channel, tmp_path):
    from motorid.runner import Runner

    cfg = _config(experiments=1, samples=400)
    faults = DeviceFaults(disconnect_after=0)  # vanishes halfway through the experiment
    seen: list[float] = []

    class Clock(SinkBase):
        def block(self, block) -> None:
            seen.append(time.monotonic())

    with _node(channel, 6, faults=faults), CanTransport(f"virtual:{channel}", node=6) as tr:
        session = SessionWriter(tmp_path, "can", cfg.to_dict())
        with pytest.raises(LinkLost, match="CAN node 6 .* went silent") as err:
            Runner(tr, cfg, sinks=[session, Clock()]).run()
        reported = time.monotonic()
    assert session.meta["error"] == str(err.value)  # the session sink marked it aborted
    assert reported - seen[-1] < 1.0
    data = load_session(session.path)
    assert data.status == "aborted" and "went silent" in data.meta["error"]
    received = data.meta["samples"]["received"]
    assert 100 <= received <= 200  # every sample before the node vanished is kept
    assert sum(len(e.k) for e in data.experiments()) == received


def test_bad_frames_from_the_bus_are_ignored_and_counted(channel):
    with _node(channel, 7), CanTransport(f"virtual:{channel}", node=7) as tr, \
            can.Bus(interface="virtual", channel=channel) as rogue:
        blocks = []
        for block in tr.run(_request(0, 200)):
            if not blocks:
                rogue.send(can.Message(arbitration_id=7 << 5 | CanCommand.SAMPLE,
                                       data=b"\x00" * 5, is_extended_id=False))
                rogue.send(can.Message(arbitration_id=7 << 5 | 0x1F, data=b"\x01",
                                       is_extended_id=False))
            blocks.append(block)
    stats = tr.last_stats
    assert stats.n_received == 200 and stats.gaps == 0
    assert (stats.link["bad_length"], stats.link["unknown_command"]) == (1, 1)


def test_bus_off_is_one_clear_line(channel):
    with _node(channel, 8), CanTransport(f"virtual:{channel}", node=8) as tr, \
            can.Bus(interface="virtual", channel=channel) as controller:
        with pytest.raises(LinkLost, match="CAN node 8 .* went bus-off") as err:
            for _ in tr.run(_request(0, 200)):
                controller.send(can.Message(arbitration_id=0x040, is_error_frame=True,
                                            data=bytes(8)))
    assert "\n" not in str(err.value) and "bitrate" in str(err.value)
    assert tr.last_stats.n_received < 200


def test_a_storm_of_error_frames_is_one_clear_line(channel):
    with _node(channel, 8), CanTransport(f"virtual:{channel}", node=8) as tr, \
            can.Bus(interface="virtual", channel=channel) as controller:
        with pytest.raises(LinkLost, match=r"50 CAN error frames in a row \(bus error\)"):
            for _ in tr.run(_request(0, 200)):
                for _ in range(60):
                    controller.send(can.Message(arbitration_id=0x080, is_error_frame=True,
                                                data=bytes(8)))
    assert tr.last_stats.link["error_frames"] >= 50


def test_error_frames_during_the_handshake_name_the_likely_cause(channel):
    tr = CanTransport(f"virtual:{channel}", node=3, handshake_timeout=0.3)
    stop = threading.Event()

    def unacknowledged(bus: can.BusABC) -> None:  # every frame the host sends draws an error
        while not stop.is_set():
            if bus.recv(timeout=0.02) is not None:
                bus.send(can.Message(arbitration_id=0x020, is_error_frame=True, data=bytes(8)))

    with can.Bus(interface="virtual", channel=channel) as controller:
        errors = threading.Thread(target=unacknowledged, args=(controller,))
        errors.start()
        try:
            with pytest.raises(HandshakeTimeout,
                               match=r"error frames \(no ACK on transmission\).*same bitrate"):
                tr.open()
        finally:
            stop.set()
            errors.join()


@pytest.mark.parametrize("source", ["environment", "~/.canrc"])
def test_python_can_configuration_is_honoured(source, channel, monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    if source == "environment":
        monkeypatch.setenv("CAN_INTERFACE", "virtual")
        monkeypatch.setenv("CAN_CHANNEL", channel)
    else:
        (tmp_path / ".canrc").write_text(f"[default]\ninterface = virtual\nchannel = {channel}\n")
    with _node(channel, 9), create_transport("can", channel=None, node=9, bitrate=None) as tr:
        assert tr.info.name == f"CAN node 9 on virtual:{channel}"
        assert tr.info.encoder_cpr == 65535
        assert tr.info.extra["can_node"] == 9
        assert tr.info.extra["can_interface"] == "virtual"


def test_no_interface_anywhere_is_one_clear_line(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    with pytest.raises(DeviceNotFound, match="no CAN interface given: pass --can"):
        CanTransport(None, node=0).open()


def test_an_absent_node_times_out_naming_the_node(channel):
    with _node(channel, 1):
        tr = CanTransport(f"virtual:{channel}", node=12, handshake_timeout=0.3)
        with pytest.raises(HandshakeTimeout, match="CAN node 12 .* check that node 12"):
            tr.open()


@pytest.mark.parametrize("spec, words", [
    ("slcan:/dev/motorid-no-such-adapter", "cannot open CAN channel slcan:/dev/motorid-no"),
    ("pcan:PCAN_USBBUS1", "cannot open CAN channel pcan:PCAN_USBBUS1"),
    ("gs_usb:0", "gs_usb"),
])
def test_missing_device_or_driver_is_one_clear_line(spec, words):
    with pytest.raises(DeviceNotFound) as err:
        CanTransport(spec, node=1, bitrate=1_000_000).open()
    assert words in str(err.value) and "\n" not in str(err.value)


def test_bad_arguments_name_the_fix():
    with pytest.raises(ValueError, match="unknown CAN interface 'nope'.*socketcan"):
        CanTransport("nope:can0")
    with pytest.raises(ValueError, match="node id must be in 0..63, got 64"):
        CanTransport("virtual:x", node=64)
    with pytest.raises(ValueError, match="bitrate must be a positive"):
        CanTransport("virtual:x", bitrate=-5)


# -- both protocol versions, and the DBC against captured frames -------------------------------
@pytest.mark.parametrize("version", [2, 1])
def test_a_node_of_either_version_runs_an_experiment(channel, version):
    device = EmulatedDevice(MOTOR, encoder_cpr=65535, pwm_max=1000, supply_mv=24000,
                            protocol_version=version)
    with BusNode(CanNode(device, 5), can.Bus(interface="virtual", channel=channel),
                 own_bus=True), CanTransport(f"virtual:{channel}", node=5) as tr:
        assert tr.info.protocol_version == version
        blocks = list(tr.run(_request(n=100)))
        stats = tr.last_stats
    assert sum(len(b) for b in blocks) == 100 and stats.done_reason == "complete"
    assert stats.gaps == 0 and stats.link["bad_frames"] == 0
    assert (stats.underruns is None) == (version == 1)


def test_the_dbc_decodes_every_frame_captured_on_the_bus_in_a_v2_session(channel):
    import cantools

    from motorid.protocol.can import dbc
    from motorid.speed_loop import SpeedLoopGains

    db = cantools.database.load_string(dbc(5), "dbc")
    captured: list[can.Message] = []
    device = EmulatedDevice(MOTOR, encoder_cpr=65535, pwm_max=1000, supply_mv=24000,
                            setpoint_buffer=64)
    with BusNode(CanNode(device, 5), can.Bus(interface="virtual", channel=channel),
                 own_bus=True), \
            can.Bus(interface="virtual", channel=channel) as listener, \
            CanTransport(f"virtual:{channel}", node=5) as tr:
        notifier = can.Notifier(listener, [captured.append])
        try:
            list(tr.run(replace(_request(n=200), current=True)))
            # 125 samples of lead at 2 ms, 120 values, then underruns
            list(tr.run(ExperimentRequest(1, DT, 300, None, 20.0, 10,
                                          source=iter(np.full(120, 9.0)))))
            gains = SpeedLoopGains(kp=40, ki=2, shift=6, runaway_samples=100,
                                   runaway_margin=10)
            list(tr.run(ExperimentRequest(2, DT, 200, Step(30.0, delay=5), 20.0, 10,
                                          mode="closed_loop", controller=gains,
                                          current=True)))
        finally:
            notifier.stop()
    seen = set()
    for msg in captured:
        frame = Frame(msg.arbitration_id, bytes(msg.data))
        message = db.get_message_by_frame_id(frame.arbitration_id)
        assert message.name == CanCommand(frame.command).name
        _, ours = unpack_frame(frame)
        theirs = message.decode(frame.data, decode_choices=False) if frame.data else {}
        assert theirs == ours, message.name
        seen.add(message.name)
    assert {"SAMPLES", "SAMPLE", "SAMPLE_SETPOINT", "SAMPLES_UNDERRUNS", "SETPOINTS",
            "CONTROL", "CONTROL_RUNAWAY", "INFO_CAPABILITIES", "INFO_CURRENT",
            "HEARTBEAT_STREAM", "DONE_STATUS", "RUN_REPEAT"} <= seen
