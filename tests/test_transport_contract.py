"""The transport contract: one behaviour, checked over every backend (tier 5 of ARCHITECTURE.md).

Every backend of ``tests/backends.py`` — the sim, the serial emulator on a pty, the emulated
CAN node on python-can's virtual bus and behind an emulated slcan adapter, the real firmware
ELF in simavr, and real hardware when ``MOTORID_TEST_PORT`` / ``MOTORID_TEST_CAN`` name it —
must show, through the public :class:`~motorid.transport.base.Transport` API:

1. a complete experiment: every sample once, in order, on the device clock at the sample
   period, the applied input equal to the excitation rounded to duty counts, and counts in
   ``last_stats`` that say so;
2. a lost block is a counted gap (``gaps``, exact ``missing_samples``), the samples around it
   keep their own index and time, and the run goes on to the end;
3. a device that is there (it answers heartbeats) but stops streaming raises StallTimeout;
4. a device that vanishes raises LinkLost within 1 s, after every block it sent was yielded;
5. a device of another protocol version is refused at open, naming both versions;
6. the output is zero, seen from the device side, on close and on every way out of ``run``;

and, for protocol v2 (a v1 device — ``emulator-v1``, ``can-v1`` — refuses each of these
requests in one line that names the firmware update):

7. the current channel carries the motor's current (the plant's, to within the sensor's
   quantisation) beside u and y;
8. a continuous experiment runs until its consumer stops iterating, then ends with
   DONE(STOPPED) and the output zero;
9. a streamed experiment takes its values from the host, and a source that runs dry is
   counted as underruns, each of which applies the underrun voltage;
10. a closed-loop experiment applies exactly the ``u`` that ``motorid.speed_loop`` computes
    from the recorded setpoint and encoder counts;
11. with the encoder wired the wrong way round, the speed loop's runaway detection trips at
    the configured sample, zeroes the output and is reported naming the swap.

A backend that cannot show a behaviour for a real reason skips it with that reason
(``pytest -rs`` lists them). Run it against a board with, for example::

    MOTORID_TEST_PORT=/dev/ttyACM0 pytest tests/test_transport_contract.py -k hardware
    CAN_BITRATE=1000000 MOTORID_TEST_CAN=socketcan:can0 MOTORID_TEST_CAN_NODE=3 pytest ...
"""

from __future__ import annotations

import re
import threading
import time
from contextlib import suppress
from dataclasses import replace

import numpy as np
import pytest
from backends import (
    Faults,
    backend_params,
    build_firmware,
    expected_u,
    make_backend,
    wait_until,
)
from can.interfaces.virtual import channels as virtual_channels

from motorid.protocol.messages import FaultCode
from motorid.signals import PRBS, Square, Step
from motorid.speed_loop import SpeedLoopGains, run_loop
from motorid.transport import (
    DeviceFault,
    DeviceInfo,
    ExperimentRequest,
    LinkLost,
    ProtocolMismatch,
    SampleBlock,
    StallTimeout,
    Transport,
    TransportError,
    UnsupportedRequest,
)
from motorid.transport.calibration import Calibration
from motorid.transport.stream import stream_delay

N = 400
"""Samples of an experiment that runs to its end (0.4 s at 1 kHz)."""
N_LONG = 5000
"""Samples of an experiment the test leaves early (it must still be running then)."""
DT = 0.001
BLOCK = 20
EXPERIMENT = 7
HOLD = 1.5
"""Seconds a slow consumer spends on one block: longer than the stall timeout (1 s), the wait
for a lost DONE (0.5 s), a CAN node's silence timeout (0.5 s) and the serial read timeout."""
DEFAULT_STALL_TIMEOUT = 1.0
"""DeviceProtocolTransport's default stall_timeout, longer than the device's 500 ms
host-silence watchdog: a stall is only seen if the host heartbeats keep the device running."""


@pytest.fixture(scope="session")
def firmware_build(tmp_path_factory):
    """The firmware ELF and uno-sim, built once per session."""
    return build_firmware(tmp_path_factory.getbasetemp())


@pytest.fixture(params=backend_params())
def backend(request):
    return make_backend(request.param, request)


@pytest.fixture(params=backend_params("can"))
def can_backend(request):
    return make_backend(request.param, request)


@pytest.fixture(autouse=True)
def nothing_leaked():
    """As python-can's own suite does: no test leaves a virtual bus channel open, nor a
    thread (reader, heartbeat, node, emulator) running once its transport is closed."""
    channels, threads = set(virtual_channels), set(threading.enumerate())
    yield
    leaked = set(virtual_channels) - channels
    assert not leaked, f"virtual CAN channels left open: {sorted(leaked)}"

    def alive() -> list[str]:
        return sorted(t.name for t in set(threading.enumerate()) - threads if t.is_alive())

    with suppress(AssertionError):
        wait_until(lambda: not alive(), 2.0, "threads still running")
    assert not alive(), f"threads still running after the test: {alive()}"


def plan(info: DeviceInfo, kind: str = "prbs", n: int | None = N) -> ExperimentRequest:
    """The experiment a test asks for, within what the device says it supports.

    ``step`` starts at sample 5, ``drive`` at sample 0 (the output is on from the first
    block); ``prbs`` switches between +1/3 and −1/4 of the supply every 3 samples.
    """
    supply = info.supply_voltage or 12.0
    dt = min(max(DT, info.min_sample_period), info.max_sample_period)
    block = min(BLOCK, info.max_block)
    if kind == "step":
        excitation = Step(amplitude=supply / 3, delay=5)
    elif kind == "square":
        excitation = Square(high=supply / 3, low=-supply / 4, half_period=25)
    elif kind == "drive":
        excitation = Step(amplitude=supply / 3, delay=0)
    else:
        excitation = PRBS(high=supply / 3, low=-supply / 4, order=7, clock_period=3, seed=5)
    return ExperimentRequest(EXPERIMENT, dt, n, excitation, supply / 2, block)


def columns(blocks: list[SampleBlock]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample indices, device times and inputs of ``blocks``, concatenated."""
    if not blocks:
        return np.zeros(0, dtype=int), np.zeros(0), np.zeros(0)
    k = np.concatenate([np.arange(b.k0, b.k0 + len(b)) for b in blocks])
    for b in blocks:
        assert len(b.t) == len(b.u) == len(b.y) == len(b), f"block {b.seq} is ragged"
    return k, np.concatenate([b.t for b in blocks]), np.concatenate([b.u for b in blocks])


def busy_until(deadline: float) -> None:
    """A consumer at work until ``deadline`` (``time.monotonic()``)."""
    wait_until(lambda: time.monotonic() >= deadline, deadline - time.monotonic() + 1.0,
               "the consumer's work did not end")


def check_on_the_device_clock(k: np.ndarray, t: np.ndarray, dt: float) -> None:
    """Times strictly increase, and sample k sits at t[0] + (k − k[0]) · dt exactly (so no
    sample was moved to close a gap)."""
    assert np.all(np.diff(t) > 0), "device times do not strictly increase"
    np.testing.assert_allclose(t - t[0], (k - k[0]) * dt, rtol=0, atol=1e-9)


# -- 1 ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(("kind", "consumer"), [("step", "prompt"), ("prbs", "prompt"),
                                                ("prbs", "slow")])
def test_a_complete_experiment_arrives_whole_on_the_device_clock(backend, kind, consumer):
    with backend.rig() as rig, rig.transport() as tr:
        request = plan(tr.info, kind)
        blocks = []
        for block in tr.run(request):
            if consumer == "slow" and not blocks:
                # busy with the first block for longer than the stall timeout and the
                # experiment: time the consumer takes is not the device's silence
                busy_until(time.monotonic() + HOLD)
            blocks.append(block)
        stats = tr.last_stats
        rig.assert_output_zero(tr)
    info, n, block = tr.info, request.n_samples, request.block_size
    assert info.transport == backend.scheme
    if backend.protocol:
        assert info.protocol_version == backend.version or (
            backend.version is None and info.protocol_version in (1, 2))
    k, t, u = columns(blocks)
    np.testing.assert_array_equal(k, np.arange(n))
    assert [b.k0 for b in blocks] == list(range(0, n, block))
    assert [b.seq for b in blocks] == list(range(len(blocks)))
    assert {b.experiment_id for b in blocks} == {EXPERIMENT}
    np.testing.assert_allclose(np.diff(t), request.sample_period, rtol=0, atol=1e-9)
    check_on_the_device_clock(k, t, request.sample_period)
    np.testing.assert_allclose(u, expected_u(info, request), rtol=1e-12, atol=0)
    assert stats.experiment_id == EXPERIMENT and stats.n_expected == n
    assert (stats.n_received, stats.n_blocks) == (n, -(-n // block))
    assert (stats.gaps, stats.missing_samples, stats.duplicate_samples) == (0, 0, 0)
    assert stats.done_reason == "complete"


# -- 2 ---------------------------------------------------------------------------------------
def check_gap(blocks: list[SampleBlock], tr, request: ExperimentRequest,
              missing: set[int]) -> None:
    """Exactly ``missing`` is missing, counted as one gap; the rest is in place; run done."""
    stats, n = tr.last_stats, request.n_samples
    k, t, u = columns(blocks)
    np.testing.assert_array_equal(k, [i for i in range(n) if i not in missing])
    for b in blocks:  # a block never spans the hole
        assert not missing & set(range(b.k0, b.k0 + len(b))), f"block {b.seq} spans the gap"
    check_on_the_device_clock(k, t, request.sample_period)
    np.testing.assert_allclose(u, expected_u(tr.info, request)[k], rtol=1e-12, atol=0)
    assert stats.gaps == 1 and stats.missing_samples == len(missing)
    assert stats.n_received == n - len(missing) and stats.duplicate_samples == 0
    assert stats.done_reason == "complete", "the run did not go on to its end"


@pytest.mark.parametrize("lost", [0, 3, N // BLOCK - 1], ids=["first", "middle", "last"])
def test_a_lost_block_is_a_counted_gap_and_the_run_goes_on(backend, lost):
    with backend.rig(Faults(drop_block=lost)) as rig, rig.transport() as tr:
        request = plan(tr.info)
        blocks = list(tr.run(request))
    b = request.block_size
    check_gap(blocks, tr, request, set(range(lost * b, (lost + 1) * b)))
    assert [blk.seq for blk in blocks] == [q for q in range(-(-N // b)) if q != lost]


@pytest.mark.parametrize("lost", [0, 3 * BLOCK, 3 * BLOCK + 17, N - 1],
                         ids=["first", "block-start", "mid-block", "last"])
def test_a_lost_can_frame_is_a_counted_gap(can_backend, lost):
    # a lost SAMPLE frame splits its block: the samples after it form a block of their own
    with can_backend.rig(Faults(lose_sample=lost)) as rig, rig.transport() as tr:
        request = plan(tr.info)
        blocks = list(tr.run(request))
    check_gap(blocks, tr, request, {lost})


# -- 3 ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("stall_at", [0, 45], ids=["at-once", "third-block"])
def test_a_stalled_device_raises_stall_timeout(backend, stall_at):
    # from the block that holds sample stall_at on, nothing more arrives
    with backend.rig(Faults(stall_at=stall_at)) as rig, \
            rig.transport(stall_timeout=DEFAULT_STALL_TIMEOUT) as tr:
        request = plan(tr.info)
        got: list[SampleBlock] = []
        last = time.monotonic()
        with pytest.raises(StallTimeout) as err:
            for block in tr.run(request):
                got.append(block)
                last = time.monotonic()
        raised = time.monotonic()
        stats = tr.last_stats
        rig.assert_output_zero(tr)  # STOP reached it: the device was there all along
    b, n = request.block_size, request.n_samples
    delivered = stall_at // b * b
    k, _, _ = columns(got)
    np.testing.assert_array_equal(k, np.arange(delivered))
    assert stats.n_received == delivered and stats.gaps == 0
    message = str(err.value)
    assert f"experiment {EXPERIMENT}" in message and f"sample {delivered} of {n}" in message
    window = max(DEFAULT_STALL_TIMEOUT, 3 * b * request.sample_period + 0.5)
    assert window <= raised - last <= window + 1.0


# -- 4 ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("consumer", ["prompt", "slow"])
def test_a_vanished_device_raises_link_lost_within_a_second(backend, consumer):
    with backend.rig(Faults(vanish=True)) as rig, rig.transport() as tr:
        experiment = plan(tr.info)
        rig.arm_vanish(experiment)
        got: list[SampleBlock] = []
        resumed = None
        with pytest.raises(LinkLost) as err:
            for block in tr.run(experiment):
                got.append(block)
                if consumer == "slow" and resumed is None:
                    # busy with the first block until the device is long gone
                    wait_until(lambda: rig.vanished_at is not None, 5.0,
                               "the device did not vanish")
                    busy_until(rig.vanished_at + HOLD)
                    resumed = time.monotonic()
        noticed = time.monotonic()
        stats = tr.last_stats
    vanished = rig.vanished_at
    assert vanished is not None, "the device never vanished"
    if consumer == "prompt":
        assert noticed - vanished <= 1.0, f"LinkLost came {noticed - vanished:.3f} s after"
    else:  # it cannot be noticed while the consumer is busy; at once when it asks again
        assert noticed - resumed <= 1.0, f"LinkLost came {noticed - resumed:.3f} s after"
    assert "\n" not in str(err.value)
    k, _, _ = columns(got)
    np.testing.assert_array_equal(k, np.arange(len(k)))  # nothing lost before the end
    assert stats.n_received == len(k) and stats.gaps == 0
    low, high = rig.vanish_delivers(experiment)
    assert low <= len(k) <= high, f"{len(k)} samples yielded; the device sent {low}..{high}"


# -- 5 ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("version", [0, 3])
def test_a_protocol_version_mismatch_is_refused_at_open_naming_both(backend, version):
    with backend.rig(Faults(protocol_version=version)) as rig:
        tr = rig.transport()
        with pytest.raises(ProtocolMismatch) as err:
            tr.open()
        with pytest.raises(TransportError, match="not open"):
            tr.info  # noqa: B018 - refused at open: no device information
        message = str(err.value)
        assert re.search(rf"\bversion {version}\b", message), message
        assert re.search(r"\bversions 1 and 2\b", message), message
        # the refused transport let go of the link: a second host gets the same answer
        with pytest.raises(ProtocolMismatch):
            rig.transport().open()
        tr.close()


# -- 6 ---------------------------------------------------------------------------------------
class ConsumerError(Exception):
    """Raised by the test's own consumer, inside the loop over blocks."""


@pytest.mark.parametrize("way", ["complete", "consumer-leaves", "consumer-raises",
                                 "close-mid-run"])
def test_the_output_is_zeroed_on_close_and_on_every_way_out(backend, way):
    with backend.rig() as rig:
        tr = rig.transport()
        tr.open()
        try:
            request = plan(tr.info, "drive", n=N if way == "complete" else N_LONG)
            volts = request.excitation.amplitude
            if way == "complete":
                assert sum(len(b) for b in tr.run(request)) == request.n_samples
                rig.assert_output_zero(tr)
            elif way == "consumer-leaves":
                for _ in tr.run(request):
                    rig.assert_driving(tr, volts)
                    break
                rig.assert_output_zero(tr)
            elif way == "consumer-raises":
                with pytest.raises(ConsumerError):
                    for _ in tr.run(request):
                        rig.assert_driving(tr, volts)
                        raise ConsumerError
                rig.assert_output_zero(tr)
            else:  # the transport is closed while a run is suspended in the middle
                run = tr.run(request)
                next(run)
                rig.assert_driving(tr, volts)
                tr.close()
                rig.assert_output_zero(tr, closed=True)
                run.close()
        finally:
            tr.close()
        rig.assert_output_zero(tr, closed=True)
        tr.close()  # a second close is harmless


# -- protocol v2 -----------------------------------------------------------------------------
@pytest.fixture(params=backend_params())
def v2_backend(request):
    """A backend for a protocol-v2 behaviour."""
    return make_backend(request.param, request)


def refused_by_v1(backend, tr: Transport, request: ExperimentRequest) -> bool:
    """A v1 device refuses a v2 request before anything runs, in one line naming the
    firmware update; returns whether it was one. The firmware's column expects v2."""
    version = backend.target_version or backend.version or tr.info.protocol_version
    if version != 1:
        return False
    with pytest.raises(UnsupportedRequest) as err:
        list(tr.run(request))
    line = str(err.value)
    assert "protocol v1" in line and "make -C firmware flash" in line and "\n" not in line
    return True


def concat(blocks: list[SampleBlock], column: str) -> np.ndarray:
    """One column of ``blocks``, concatenated (each block must have it)."""
    parts = [getattr(b, column) for b in blocks]
    assert all(p is not None and len(p) == len(b) for p, b in zip(parts, blocks, strict=True)), \
        f"a block lacks its {column} column"
    return np.concatenate(parts)


# -- 7 ---------------------------------------------------------------------------------------
def test_the_current_channel_carries_the_motors_current(v2_backend):
    with v2_backend.rig() as rig, rig.transport() as tr:
        request = replace(plan(tr.info, "step"), current=True)
        if refused_by_v1(v2_backend, tr, request):
            return
        blocks = list(tr.run(request))
        stats = tr.last_stats
        info = tr.info
    assert stats.done_reason == "complete" and stats.n_received == request.n_samples
    assert "current" in info.capabilities
    i, u = concat(blocks, "i"), concat(blocks, "u")
    expected = rig.plant_current(u, request.sample_period)
    sensor = info.current_sensor
    step = 0.0 if sensor is None else sensor.amps_per_count
    # the reading of a current stands for the middle of its ADC code: half a count off
    tolerance = step * (0.5 + rig.current_slack_counts) + 1e-9
    error = np.abs(i - expected)
    assert error.max() <= tolerance, f"current off by {error.max():.4g} A (> {tolerance:.3g})"
    # and it is the physics: nothing before the step, then the motor draws current
    assert np.abs(i[:5]).max() <= tolerance
    assert i[5:].max() > 5 * max(tolerance, 1e-3)


# -- 8 ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("stop", ["break", "close"])
def test_a_continuous_run_ends_when_its_consumer_stops(v2_backend, stop):
    with v2_backend.rig() as rig, rig.transport() as tr:
        request = plan(tr.info, "drive", n=None)
        if refused_by_v1(v2_backend, tr, request):
            return
        volts, got = request.excitation.amplitude, 0
        if stop == "break":
            for block in tr.run(request):
                got += len(block)
                if got > N:  # past the length of any experiment here
                    rig.assert_driving(tr, volts)
                    break
        else:
            run = tr.run(request)
            for block in run:
                got += len(block)
                if got > N:
                    rig.assert_driving(tr, volts)
                    run.close()
        stats = tr.last_stats
        rig.assert_output_zero(tr)
    assert stats.n_expected is None and stats.done_reason == "stopped"
    assert stats.n_received == got > N and stats.gaps == 0
    if v2_backend.protocol:
        assert stats.link["device_samples"] >= got  # the device counted what it sent


# -- 9 ---------------------------------------------------------------------------------------
def test_a_starved_stream_counts_underruns_and_applies_the_underrun_voltage(v2_backend):
    with v2_backend.rig() as rig, rig.transport() as tr:
        info = tr.info
        supply = info.supply_voltage or 12.0
        values = np.where(np.arange(150) // 10 % 2 == 0, supply / 4, -supply / 5)
        request = ExperimentRequest(EXPERIMENT, DT, N, None, supply / 2, BLOCK,
                                    source=iter(values.tolist()),
                                    underrun_voltage=-supply / 8)
        if refused_by_v1(v2_backend, tr, request):
            return
        blocks = list(tr.run(request))
        stats = tr.last_stats
        rig.assert_output_zero(tr)
    delay, m = stream_delay(DT), len(values)
    cal = Calibration.of(info, DT)

    def applied(volts):
        return cal.volts(cal.duty(volts)) if info.pwm_max else np.asarray(volts, dtype=float)

    u = concat(blocks, "u")
    assert len(u) == N and stats.done_reason == "complete"
    np.testing.assert_array_equal(u[:delay], 0.0)
    np.testing.assert_allclose(u[delay:delay + m], applied(values), rtol=0, atol=1e-12)
    np.testing.assert_allclose(u[delay + m:], applied(-supply / 8), rtol=0, atol=1e-12)
    assert stats.underruns == N - delay - m == blocks[-1].underruns
    assert blocks[0].underruns == 0


# -- 10, 11 ------------------------------------------------------------------------------------
def closed_loop_plan(info: DeviceInfo, speed: float, n: int, runaway: int, margin: int
                     ) -> tuple[ExperimentRequest, SpeedLoopGains, int]:
    """A speed step at sample 5, with gains that drive the output to its limit at the step
    (so that a runaway is seen from its first sample)."""
    cal = Calibration.of(info, DT)
    supply = info.supply_voltage
    limit = int(cal.duty(supply / 2))
    r = int(cal.setpoint(speed))
    kp = min(32767, -(-2 * limit * 64 // r))
    gains = SpeedLoopGains(kp=kp, ki=max(1, kp // 16), shift=6, runaway_samples=runaway,
                           runaway_margin=margin)
    request = ExperimentRequest(EXPERIMENT, DT, n, Step(speed, delay=5), supply / 2, BLOCK,
                                mode="closed_loop", controller=gains)
    return request, gains, limit


def device_integers(info: DeviceInfo, blocks: list[SampleBlock]) -> tuple[np.ndarray, ...]:
    """The device's own integers behind the blocks: duty, encoder counts, setpoint."""
    cal = Calibration.of(info, DT)
    u, y, r = concat(blocks, "u"), concat(blocks, "y"), concat(blocks, "r")
    duty = np.rint(u / cal.volts(np.array([1.0]))[0]).astype(np.int64)
    dcount = np.rint(y / cal.speed(np.array([1.0]))[0]).astype(np.int64)
    setpoint = np.rint(r / cal.setpoint_speed(np.array([1.0]))[0]).astype(np.int64)
    np.testing.assert_allclose(cal.volts(duty), u, rtol=0, atol=1e-12)  # integers, exactly
    return duty, dcount, setpoint


def test_the_closed_loop_applies_exactly_what_the_speed_loop_computes(v2_backend):
    with v2_backend.rig(encoder=True) as rig, rig.transport() as tr:
        request, gains, limit = closed_loop_plan(tr.info, 10.0, N, runaway=100, margin=5)
        if refused_by_v1(v2_backend, tr, request):
            return
        blocks = list(tr.run(request))
        stats = tr.last_stats
        info = tr.info
        rig.assert_output_zero(tr)
    assert stats.done_reason == "complete" and stats.n_received == N and stats.gaps == 0
    duty, dcount, setpoint = device_integers(info, blocks)
    r = int(Calibration.of(info, DT).setpoint(10.0))
    np.testing.assert_array_equal(setpoint, [0] * 5 + [r] * (N - 5))
    trace = run_loop(gains, limit, setpoint, dcount)
    assert trace.tripped_at is None
    np.testing.assert_array_equal(duty, trace.u)
    assert duty[5] == limit and dcount[-50:].mean() > 0  # full drive, and the motor follows


def test_a_swapped_encoder_trips_the_runaway_detection_naming_the_swap(v2_backend):
    runaway = 100
    with v2_backend.rig(Faults(swap_encoder=True), encoder=True) as rig, \
            rig.transport() as tr:
        request, gains, limit = closed_loop_plan(tr.info, 10.0, 20 * N, runaway=runaway,
                                                 margin=0)
        if refused_by_v1(v2_backend, tr, request):
            return
        blocks: list[SampleBlock] = []
        with pytest.raises(DeviceFault) as err:
            for block in tr.run(request):
                blocks.append(block)
        stats = tr.last_stats
        info = tr.info
        rig.assert_output_zero(tr, fault=FaultCode.RUNAWAY)
    line = str(err.value)
    assert "RUNAWAY" in line and "swapped" in line and "\n" not in line
    assert stats.done_reason == "fault"
    duty, dcount, setpoint = device_integers(info, blocks)
    trip = 5 + runaway - 1  # the first sample at which the detector may trip: it does
    assert len(duty) == trip + 1 and duty[trip] == 0
    np.testing.assert_array_equal(duty[5:trip], limit)
    assert dcount[trip] < 0  # the shaft's counts run the wrong way
    assert run_loop(gains, limit, setpoint, dcount).tripped_at == trip
