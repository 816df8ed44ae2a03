"""The backends of the transport contract suite (``tests/test_transport_contract.py``).

Each backend starts a device (:meth:`Backend.rig`) with the faults a test asks for and hands
back a :class:`Rig`: a way to make the transport that reaches it, and device-side views of it
(is it driving the motor, is its output zero, when did it vanish). The faults are the hooks
the project already has: :class:`~motorid.emulator.device.DeviceFaults` (``drop_blocks``,
``stall_at``, ``disconnect_after``, ``protocol_version``) and
:class:`~motorid.emulator.can_node.CanNode`'s ``lose_samples``. A backend that cannot show
a fault for a real reason skips with that reason (:func:`pytest.skip`, never ``require``).

=================  =========================================================================
``sim``            :class:`~motorid.transport.sim.SimTransport` (the transport is the device)
``emulator``       :class:`~motorid.emulator.device.EmulatedDevice` served on a pty by
                   :class:`~motorid.emulator.serial_pty.PtyDeviceServer`, opened with
                   :class:`~motorid.transport.serial.SerialTransport`
``can-virtual``    the emulated node (:class:`~motorid.emulator.can_node.BusNode` /
                   :class:`~motorid.emulator.can_node.CanNode`) on python-can's virtual bus,
                   opened with :class:`~motorid.transport.can.CanTransport`
``slcan``          the emulated slcan adapter (:class:`~motorid.emulator.slcan.SlcanAdapter`)
                   with that node behind it, on a pty, through python-can's slcan interface
``emulator-v1``    the same emulator as a protocol-v1 device (v1 framing and layouts)
``can-v1``         the emulated CAN node as a protocol-v1 node, on the virtual bus
``firmware``       the real ELF in simavr (``firmware/sim/harness.py``), over its pty
``hardware-serial``  ``MOTORID_TEST_PORT=/dev/ttyACM0`` (``MOTORID_TEST_BAUD``, default
                   1000000): a board running motorid firmware
``hardware-can``   ``MOTORID_TEST_CAN=socketcan:can0`` (``MOTORID_TEST_CAN_NODE``, default 0;
                   bitrate and interface options from python-can's own configuration:
                   ``CAN_BITRATE``, ``CAN_CONFIG``, ``~/.canrc``)
=================  =========================================================================

The hardware backends exist only when their variable is set; their device-side checks go
through the device itself (a RUN it accepts is a RUN it was idle for; the state in the
HEARTBEAT it answers or broadcasts), since nothing else can look at a real board's output.

Where the plant is known (the sim, the emulated devices, the harness's motor), a rig can
replay an applied input on the same plant from rest (:meth:`Rig.plant_current`), which is
how the contract checks that a current channel carries the motor's current.
"""

from __future__ import annotations

import importlib.util
import itertools
import os
import select
import subprocess
import sys
import threading
import time
import tty
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
import serial
from conftest import REPO, require, require_tools

from motorid.emulator.can_node import BusNode, CanNode
from motorid.emulator.device import DeviceFaults, EmulatedDevice
from motorid.emulator.serial_pty import PtyDeviceServer
from motorid.emulator.slcan import SlcanAdapter
from motorid.motor import PAPER_MOTOR, DCMotor
from motorid.protocol.can import CanCommand, CanFrame, arbitration_id, node_filter, unpack_frame
from motorid.protocol.frames import StreamDecoder, encode_message
from motorid.protocol.messages import (
    DeviceHeartbeat,
    DeviceState,
    FaultCode,
    Heartbeat,
    ProtocolError,
    decode_device_message,
)
from motorid.rig import MotorRig, RigOptions
from motorid.signals import Step, volts_to_duty
from motorid.transport import DeviceInfo, ExperimentRequest, Transport
from motorid.transport.can import CanTransport, parse_channel
from motorid.transport.serial import SerialTransport
from motorid.transport.sim import SimTransport

__all__ = ["Faults", "Rig", "Backend", "BACKENDS", "backend_params", "make_backend",
           "load_harness", "build_firmware", "wait_until", "NO_SLEEP"]

NO_SLEEP = {"sleep_after_open": 0}
"""python-can's slcan waits 2 s after opening an adapter; the emulated one does not reset."""

CAN_NODE = 3
"""Node id of the emulated CAN node (not 0, so that the node bits of every id are exercised)."""

SEED = 0
"""Seed of everything random here (the sim's rig)."""

WATCHDOG_US = 500_000
"""The host-silence watchdog the host asks a device for (HOST_TIMEOUT_MS), in µs."""

_channels = itertools.count()


def wait_until(condition: Callable[[], bool], timeout: float, what: str) -> None:
    """Wait for ``condition`` until a deadline; fail naming ``what`` if it never holds.

    For device state that another thread or process changes (no event to wait on).
    """
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} within {timeout:g} s")
        time.sleep(0.002)


@dataclass(frozen=True)
class Faults:
    """Faults a test asks the device for.

    ``drop_block``: the SAMPLES block with this sequence number is lost on the way.
    ``lose_sample``: (CAN) the SAMPLE frame of this sample index is lost on the bus.
    ``stall_at``: the device stops streaming at this sample but stays running and answers.
    ``vanish``: the device vanishes halfway through the first experiment.
    ``protocol_version``: the version the device announces in INFO.
    ``swap_encoder``: the encoder's A and B are swapped (the device counts backwards).
    """

    drop_block: int | None = None
    lose_sample: int | None = None
    stall_at: int | None = None
    vanish: bool = False
    protocol_version: int | None = None
    swap_encoder: bool = False

    def device_faults(self) -> DeviceFaults:
        """The :class:`DeviceFaults` of an emulated device."""
        kw: dict[str, Any] = {}
        if self.drop_block is not None:
            kw["drop_blocks"] = frozenset({self.drop_block})
        if self.stall_at is not None:
            kw["stall_at"] = self.stall_at
        if self.vanish:
            kw["disconnect_after"] = 0  # halfway through the very first experiment
        if self.protocol_version is not None:
            kw["protocol_version"] = self.protocol_version
        if self.swap_encoder:
            kw["swap_encoder"] = True
        return DeviceFaults(**kw)


@dataclass
class Rig:
    """A started device and what a test may observe of it, device-side."""

    make_transport: Callable[..., Transport]
    output_zero: Callable[[Transport, bool], None]
    driving: Callable[[Transport, float], None] = lambda tr, volts: None
    arm: Callable[[ExperimentRequest], None] = lambda request: None
    vanished: Callable[[], float | None] = lambda: None
    delivers: Callable[[ExperimentRequest], tuple[int, int]] = \
        lambda request: (request.n_samples // 2, request.n_samples)
    plant: Callable[[float], MotorRig] | None = None
    """A fresh copy of the device's plant at a sample period, at rest (``None``: unknown)."""

    def plant_current(self, u: np.ndarray, dt: float) -> np.ndarray:
        """The armature current (A) at each instant when ``u`` (V) is applied from rest:
        what a current channel must carry (before its sensor's quantisation)."""
        if self.plant is None:
            pytest.skip("this backend's plant is not known here, so its current cannot be "
                        "compared with a model")
        rig = self.plant(dt)
        rig.start_experiment()
        return rig.sample(u).i

    def transport(self, **options: Any) -> Transport:
        """A new, unopened transport to this device."""
        return self.make_transport(**options)

    latched: list[int] = field(default_factory=list)
    """Faults the device is expected to have latched (set by a test before it checks)."""
    current_slack_counts: float = 0.0
    """ADC counts a current reading may differ from the plant's beyond its quantisation."""

    def assert_output_zero(self, transport: Transport, closed: bool = False,
                           fault: int | None = None) -> None:
        """Device-side: the device is not running and its output is 0 (waits for it).

        ``closed`` says that the test has closed ``transport``; ``fault`` is a fault the
        device itself zeroed its output for (RUNAWAY), else the host must have stopped it.
        """
        self.latched[:] = [] if fault is None else [fault]
        self.output_zero(transport, closed)

    def assert_driving(self, transport: Transport, volts: float) -> None:
        """Device-side: the device applies ``volts`` now (where that can be seen)."""
        self.driving(transport, volts)

    def arm_vanish(self, request: ExperimentRequest) -> None:
        """Make the device vanish halfway through ``request`` (for a ``vanish`` rig whose
        device does not do it by itself)."""
        self.arm(request)

    @property
    def vanished_at(self) -> float | None:
        """``time.monotonic()`` no later than the moment the device vanished, once it has."""
        return self.vanished()

    def vanish_delivers(self, request: ExperimentRequest) -> tuple[int, int]:
        """Bounds on the samples the device sent before it vanished."""
        return self.delivers(request)


def _plant(motor: DCMotor, cpr: int, supply: float, pwm_max: int) -> Callable[[float], MotorRig]:
    options = RigOptions(encoder_cpr=cpr, supply_voltage=supply, pwm_max=pwm_max)
    return lambda dt: MotorRig(motor, dt, options)


EMULATED_PLANT = _plant(PAPER_MOTOR, 16384, 12.0, 255)
"""The plant of ``EmulatedDevice()``: the paper's motor, noise-free, with its encoder and PWM."""


class Backend:
    """One way of reaching a device; :meth:`rig` starts one with the faults asked for."""

    name = ""
    scheme = ""
    """What :attr:`DeviceInfo.transport` says for this backend."""
    protocol = True
    """Whether the device speaks the wire protocol (has a version, a link, a heartbeat)."""
    version: int | None = 2
    """The protocol version the device speaks (``None``: whichever it was built with)."""
    target_version: int | None = None
    """The version the protocol-v2 behaviours expect (``None``: ``version``, or what the
    device says)."""

    def __init__(self, request: pytest.FixtureRequest) -> None:
        self.request = request

    def rig(self, faults: Faults = Faults()) -> Any:  # a context manager of Rig
        raise NotImplementedError


def _skip_unsupported(faults: Faults, reasons: dict[str, str]) -> None:
    for name, reason in reasons.items():
        value = getattr(faults, name)
        if value is not None and value is not False:
            pytest.skip(reason)


# -- sim ------------------------------------------------------------------------------------
class SimBackend(Backend):
    name, scheme, protocol, version = "sim", "sim", False, None

    @contextmanager
    def rig(self, faults: Faults = Faults(), encoder: bool = False) -> Iterator[Rig]:
        """``encoder``: the rig of the emulated device (encoder, PWM) instead of the
        paper's ideal one (speed measured exactly, voltage continuous)."""
        _skip_unsupported(faults, {
            "drop_block": "SimTransport yields its blocks from memory in-process: there is "
                          "no link on which a block could be lost and no hook to drop one",
            "lose_sample": "SimTransport has no CAN frames to lose",
            "stall_at": "SimTransport computes every block on demand in-process; it has no "
                        "stall hook and no device that could stop streaming",
            "vanish": "SimTransport is in-process: there is no device or link that could "
                      "vanish",
            "protocol_version": "SimTransport speaks no wire protocol, so there is no "
                                "protocol version to mismatch",
        })

        def output_zero(tr: Transport, closed: bool) -> None:
            assert tr.output_zeroed, "the sim's output is not zeroed"

        def driving(tr: Transport, volts: float) -> None:
            assert not tr.output_zeroed, "the sim is not driving its motor"

        options = (RigOptions(encoder_cpr=16384, supply_voltage=12.0, pwm_max=255) if encoder
                   else RigOptions())
        yield Rig(lambda **kw: SimTransport(seed=SEED, rig=options,
                                            swap_encoder=faults.swap_encoder),
                  output_zero, driving,
                  plant=lambda dt: MotorRig(PAPER_MOTOR, dt, options))


# -- emulated devices (serial pty, virtual CAN, slcan) --------------------------------------
def _device_idle(device: EmulatedDevice, what: str, expected: list[int] | None = None) -> None:
    """The emulated device's output is zero: no experiment runs (the emulator applies its
    duty only while one does, and zeroes it when it ends) and nothing is scheduled; and it
    was the host that ended it, not the device's own host-silence watchdog (which would
    have latched HOST_TIMEOUT) — unless the test expects a fault the device latched."""
    wait_until(lambda: not device.running, 2.0, f"the {what}'s device did not stop")
    assert device.next_event_time() is None, f"the {what}'s device still has events due"
    latched = device.latched_fault
    if expected:
        assert latched in (FaultCode.NONE, *expected), \
            f"the {what}'s device latched {latched.name}, expected {expected}"
        return
    assert latched == FaultCode.NONE, \
        f"the {what}'s device stopped on its own watchdog ({latched.name}), " \
        "not on a STOP from the host"


def _device_running(device: EmulatedDevice, what: str) -> None:
    assert device.running, f"the {what}'s device is not running"


def _half_delivers(request: ExperimentRequest) -> tuple[int, int]:
    """Samples an emulated device with ``disconnect_after=0`` sends before it vanishes: the
    blocks that end by the middle of the experiment, exactly."""
    half, block = request.n_samples // 2, request.block_size
    return half // block * block, half // block * block


class _WatchedPtyServer(PtyDeviceServer):
    """A PtyDeviceServer that notes when it closed its pty because the device vanished."""

    vanished_at: float | None = None

    def close(self) -> None:
        if self.vanished_at is None and self.device.disconnected:
            self.vanished_at = time.monotonic()
        super().close()


class EmulatorBackend(Backend):
    name, scheme = "emulator", "serial"

    @contextmanager
    def rig(self, faults: Faults = Faults(), encoder: bool = False) -> Iterator[Rig]:
        _skip_unsupported(faults, {
            "lose_sample": "the serial emulator has no CAN frames to lose",
        })
        device = EmulatedDevice(faults=faults.device_faults(), protocol_version=self.version)
        expected: list[int] = []
        server = _WatchedPtyServer(device)
        stop = threading.Event()
        thread = threading.Thread(target=server.serve_forever, args=(stop,),
                                  name="contract-emulator", daemon=True)
        thread.start()
        try:
            yield Rig(lambda **kw: SerialTransport(server.path, **kw),
                      lambda tr, closed: _device_idle(device, "emulator", expected),
                      lambda tr, volts: _device_running(device, "emulator"),
                      vanished=lambda: server.vanished_at,
                      delivers=_half_delivers, plant=EMULATED_PLANT, latched=expected)
        finally:
            stop.set()
            thread.join(timeout=5)
            server.close()
            assert not thread.is_alive(), "the emulator's server thread did not stop"


class _WatchedBus:
    """A python-can bus that notes when its owner last sent a frame (the node's last word)."""

    def __init__(self, bus: can.BusABC) -> None:
        self._bus = bus
        self.last_send: float | None = None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)
        self.last_send = time.monotonic()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


class CanVirtualBackend(Backend):
    name, scheme = "can-virtual", "can"

    @contextmanager
    def rig(self, faults: Faults = Faults(), encoder: bool = False) -> Iterator[Rig]:
        channel = f"motorid-contract-{next(_channels)}"
        lose = frozenset() if faults.lose_sample is None else frozenset({faults.lose_sample})
        device = EmulatedDevice(faults=faults.device_faults(), protocol_version=self.version)
        expected: list[int] = []
        bus = _WatchedBus(can.Bus(interface="virtual", channel=channel))
        node = BusNode(CanNode(device, CAN_NODE, lose_samples=lose), bus, own_bus=True)
        node.start()
        try:
            yield Rig(lambda **kw: CanTransport(f"virtual:{channel}", node=CAN_NODE, **kw),
                      lambda tr, closed: _device_idle(device, "CAN node", expected),
                      lambda tr, volts: _device_running(device, "CAN node"),
                      vanished=lambda: bus.last_send if device.disconnected else None,
                      delivers=_half_delivers, plant=EMULATED_PLANT, latched=expected)
        finally:
            node.stop()
            assert node.error is None, f"the CAN node failed: {node.error!r}"


class SlcanPty:
    """An emulated slcan adapter with its node, served on a pty by a thread.

    What ``motorid emulate --slcan`` does in a process of its own, here in the test's
    process so that the node's device can be looked at: host bytes go to
    :meth:`SlcanAdapter.feed`, what the node sends comes from :meth:`SlcanAdapter.poll`,
    both on the adapter's own clock. :attr:`last_node_frame` is when the node last put a
    frame on the bus.
    """

    def __init__(self, adapter: SlcanAdapter) -> None:
        self.adapter = adapter
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self.last_node_frame: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="contract-slcan",
                                        daemon=True)

    def __enter__(self) -> SlcanPty:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        alive = self._thread.is_alive()
        for fd in (self._master, self._slave):
            with suppress(OSError):
                os.close(fd)
        assert not alive, "the slcan adapter's thread did not stop"

    def _take(self, out: bytearray, data: bytes) -> None:
        if b"t" in data:  # a received-frame line: the node spoke (host acks are z/Z)
            self.last_node_frame = time.monotonic()
        out += data

    def _serve(self) -> None:
        adapter, node, fd = self.adapter, self.adapter.node, self._master
        out = bytearray()
        t0 = time.monotonic()
        while not self._stop.is_set():
            wait = min(max(node.next_event_time() - (time.monotonic() - t0), 0.0), 0.02)
            readable, _, _ = select.select([fd], [fd] if out else [], [], wait)
            if readable:
                try:
                    data = os.read(fd, 4096)
                except (BlockingIOError, InterruptedError):
                    data = b""
                if data:
                    self._take(out, adapter.feed(data, time.monotonic() - t0))
            self._take(out, adapter.poll(time.monotonic() - t0))
            if out:
                with suppress(BlockingIOError, InterruptedError):
                    del out[:os.write(fd, out)]


class SlcanBackend(Backend):
    name, scheme = "slcan", "can"

    @contextmanager
    def rig(self, faults: Faults = Faults(), encoder: bool = False) -> Iterator[Rig]:
        lose = frozenset() if faults.lose_sample is None else frozenset({faults.lose_sample})
        device = EmulatedDevice(faults=faults.device_faults())
        expected: list[int] = []
        adapter = SlcanAdapter(CanNode(device, CAN_NODE, lose_samples=lose), 1_000_000)
        with SlcanPty(adapter) as pty:
            yield Rig(lambda **kw: CanTransport(f"slcan:{pty.path}", node=CAN_NODE,
                                                bitrate=1_000_000, bus_options=NO_SLEEP,
                                                **kw),
                      lambda tr, closed: _device_idle(device, "slcan node", expected),
                      lambda tr, volts: _device_running(device, "slcan node"),
                      vanished=lambda: pty.last_node_frame if device.disconnected else None,
                      delivers=_half_delivers, plant=EMULATED_PLANT, latched=expected)


# -- the firmware in simavr -----------------------------------------------------------------
_HARNESS = "motorid_firmware_harness"


def load_harness() -> Any:
    """``firmware/sim/harness.py`` as a module (shared with tests/test_firmware*.py)."""
    if _HARNESS not in sys.modules:
        spec = importlib.util.spec_from_file_location(_HARNESS,
                                                      REPO / "firmware" / "sim" / "harness.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[_HARNESS] = module
        spec.loader.exec_module(module)
    return sys.modules[_HARNESS]


def build_firmware(base: Path, announce_version: int | None = None) -> tuple[Path, Path]:
    """Build the ELF and uno-sim at 1 Mbaud (skip where the toolchain is missing; fail in CI).

    The folder is the one tests/test_firmware.py builds into, so a session running both
    builds once (make finds it up to date). ``announce_version``: a firmware whose INFO
    announces that protocol version (``make ANNOUNCE_VERSION=N``), in a folder of its own.
    """
    require_tools("avr-gcc", "avr-objcopy", "avr-size", "avr-nm", "simavr", "make", "gcc")
    require(Path("/usr/include/simavr/sim_avr.h").is_file(),
            "missing /usr/include/simavr/sim_avr.h (apt-get install libsimavr-dev)")
    folder = "firmware-1000000" if announce_version is None else \
        f"firmware-1000000-announces-v{announce_version}"
    return load_harness().build(base / folder, 1_000_000, announce_version=announce_version)


class FirmwareBackend(Backend):
    name, scheme, version, target_version = "firmware", "serial", None, 2

    @contextmanager
    def rig(self, faults: Faults = Faults(), encoder: bool = False) -> Iterator[Rig]:
        _skip_unsupported(faults, {
            "lose_sample": "the firmware speaks serial, not CAN: no CAN frames to lose",
        })
        harness = load_harness()
        if faults.protocol_version is None:
            elf, uno_sim = self.request.getfixturevalue("firmware_build")
        else:  # the same firmware, built to announce another version in INFO
            base = self.request.getfixturevalue("tmp_path_factory").getbasetemp()
            elf, uno_sim = build_firmware(base, faults.protocol_version)
        workdir = self.request.getfixturevalue("tmp_path") / "uno-sim"
        # a lost block and a stalled stream are the harness's, on the wire from the firmware;
        # a swapped encoder its pins' wiring
        sim = harness.UnoSim(elf, uno_sim, workdir, swap_encoder=bool(faults.swap_encoder),
                             faults=harness.LinkFaults(drop_block=faults.drop_block,
                                                       stall_at=faults.stall_at))
        vanished: list[float] = []

        def duty_of(tr: Transport, volts: float) -> int:
            info = tr.info
            return int(volts_to_duty(volts, info.supply_voltage, info.pwm_max))

        def driving(tr: Transport, volts: float) -> None:
            duty = duty_of(tr, volts)
            # the harness averages the pins over 1.024 ms windows: the level within a count
            sim.wait_duty(lambda c: abs(c.duty - duty) <= 1, timeout=2.0)

        def output_zero(tr: Transport, closed: bool) -> None:
            def last_is_zero() -> bool:
                changes = sim.duty_changes()
                return bool(changes) and changes[-1].duty == 0
            wait_until(last_is_zero, 2.0, "the harness logged no final duty change to 0")
            changes = sim.duty_changes()
            assert any(c.duty != 0 for c in changes), \
                "the harness never saw a duty other than 0: nothing was checked"
            # zeroed while the host was talking (heartbeats every 100 ms, then STOP), not
            # by the firmware's 500 ms host-silence watchdog
            silent_us = changes[-1].sim_us - changes[-1].last_rx_us
            assert silent_us < WATCHDOG_US - 50_000, \
                f"the output went to 0 {silent_us} us after the host's last byte: the " \
                "firmware's watchdog zeroed it, not the host"

        def pull_the_plug(request: ExperimentRequest) -> None:
            # device-side, from the harness log: once the firmware has applied the input of
            # the middle of the experiment, its process is killed (the board is gone)
            try:
                first = sim.wait_duty(lambda c: c.duty != 0, timeout=5.0)
                half_us = request.n_samples // 2 * request.sample_period * 1e6
                sim.wait_duty(lambda c: c.sim_us >= first.sim_us + half_us, timeout=5.0)
            except AssertionError as exc:
                failures.append(exc)
                return
            vanished.append(time.monotonic())
            sim.stop()

        def arm(request: ExperimentRequest) -> None:
            if faults.vanish:
                watcher = threading.Thread(target=pull_the_plug, args=(request,),
                                           name="contract-unplug", daemon=True)
                watchers.append(watcher)
                watcher.start()

        def delivers(request: ExperimentRequest) -> tuple[int, int]:
            # every block completed before the middle, less one that may be on the wire
            half, block = request.n_samples // 2, request.block_size
            return half // block * block - block, request.n_samples

        watchers: list[threading.Thread] = []
        failures: list[AssertionError] = []
        sim.start()
        try:
            yield Rig(lambda **kw: SerialTransport(sim.port, 1_000_000, **kw), output_zero,
                      driving, arm=arm, vanished=lambda: vanished[0] if vanished else None,
                      delivers=delivers,
                      plant=_plant(harness.PLANT, harness.ENCODER_CPR, harness.SUPPLY_VOLTAGE,
                                   256), current_slack_counts=2.0)
        finally:
            for watcher in watchers:
                watcher.join(timeout=10)
            sim.stop()
        assert not failures, failures


# -- real hardware, named by environment variables ------------------------------------------
_HW_REASONS = {
    "drop_block": "real hardware cannot be made to lose a SAMPLES block on demand",
    "lose_sample": "real hardware cannot be made to lose a CAN frame on demand",
    "stall_at": "real hardware cannot be made to stall on demand",
    "vanish": "real hardware cannot be made to vanish on demand (it takes pulling the cable "
              "in the middle of a run)",
    "protocol_version": "real hardware announces the protocol version it was flashed with; "
                        "it cannot be made to announce another",
    "swap_encoder": "real hardware cannot swap its encoder's wires on demand",
}


def _accepts_a_run(tr: Transport) -> None:
    """Device-side, through the device itself: it accepts a new RUN, which a device still
    running an experiment refuses (NACK BUSY, raised as UnsupportedRequest)."""
    info = tr.info
    dt = min(max(1e-3, info.min_sample_period), info.max_sample_period)
    blocks = list(tr.run(ExperimentRequest(0xFFF, dt, 1, Step(0.0, delay=0),
                                           info.supply_voltage or 1.0, 1)))
    assert sum(len(b) for b in blocks) == 1 and tr.last_stats.done_reason == "complete"


def _serial_state(port: str, baud: int, timeout: float = 2.0) -> int:
    """The state in the HEARTBEAT a serial device answers (0 idle, 1 running, 2 fault)."""
    decoder = StreamDecoder()
    with serial.Serial(port, baud, timeout=0.05) as ser:
        ser.reset_input_buffer()
        deadline = time.monotonic() + timeout
        next_ask = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_ask:  # a board that resets on open misses the first
                ser.write(b"\x00" + encode_message(Heartbeat()))
                next_ask = time.monotonic() + 0.25
            for payload in decoder.feed(ser.read(max(1, ser.in_waiting))):
                with suppress(ProtocolError):
                    msg = decode_device_message(payload)
                    if isinstance(msg, DeviceHeartbeat):
                        return msg.state
    raise AssertionError(f"no HEARTBEAT answer from {port} within {timeout:g} s")


def _can_state(spec: str, node: int, timeout: float = 2.0) -> int:
    """The state in the next HEARTBEAT the node broadcasts (it does every 100 ms)."""
    heartbeat = arbitration_id(node, CanCommand.HEARTBEAT)
    with can.Bus(**parse_channel(spec), can_filters=[node_filter(node)]) as bus:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = bus.recv(timeout=left)
            if msg is not None and msg.arbitration_id == heartbeat and not msg.is_error_frame:
                return unpack_frame(CanFrame(msg.arbitration_id, bytes(msg.data)))[1]["state"]
    raise AssertionError(f"no HEARTBEAT from CAN node {node} on {spec} within {timeout:g} s")


class HardwareSerialBackend(Backend):
    name, scheme, version = "hardware-serial", "serial", None

    @contextmanager
    def rig(self, faults: Faults = Faults(), encoder: bool = False) -> Iterator[Rig]:
        _skip_unsupported(faults, _HW_REASONS)
        port = os.environ["MOTORID_TEST_PORT"]
        baud = int(os.environ.get("MOTORID_TEST_BAUD") or 1_000_000)

        def output_zero(tr: Transport, closed: bool) -> None:
            if not closed:
                _accepts_a_run(tr)
            else:  # NB: a board that resets when its port opens (an Uno) is idle anyway
                state = _serial_state(port, baud)
                assert state == DeviceState.IDLE, \
                    f"{port} answers HEARTBEAT with state {state} (0 idle, 1 running, 2 fault)"

        yield Rig(lambda **kw: SerialTransport(port, baud, **kw), output_zero)


class HardwareCanBackend(Backend):
    name, scheme, version = "hardware-can", "can", None

    @contextmanager
    def rig(self, faults: Faults = Faults(), encoder: bool = False) -> Iterator[Rig]:
        _skip_unsupported(faults, _HW_REASONS)
        spec = os.environ["MOTORID_TEST_CAN"]
        node = int(os.environ.get("MOTORID_TEST_CAN_NODE") or 0)

        def output_zero(tr: Transport, closed: bool) -> None:
            if not closed:
                _accepts_a_run(tr)
            else:
                state = _can_state(spec, node)
                assert state == DeviceState.IDLE, \
                    f"CAN node {node} heartbeats state {state} (0 idle, 1 running, 2 fault)"

        yield Rig(lambda **kw: CanTransport(spec, node=node, **kw), output_zero)


# -- the parameter list ---------------------------------------------------------------------
@dataclass(frozen=True)
class _Entry:
    cls: type[Backend]
    marks: tuple[str, ...]
    env: str | None = None
    tags: frozenset[str] = field(default_factory=frozenset)


class EmulatorV1Backend(EmulatorBackend):
    name, version = "emulator-v1", 1


class CanV1Backend(CanVirtualBackend):
    name, version = "can-v1", 1


BACKENDS: dict[str, _Entry] = {
    "sim": _Entry(SimBackend, ()),
    "emulator": _Entry(EmulatorBackend, ("serial",)),
    "emulator-v1": _Entry(EmulatorV1Backend, ("serial",)),
    "can-virtual": _Entry(CanVirtualBackend, ("can",), tags=frozenset({"can"})),
    "can-v1": _Entry(CanV1Backend, ("can",), tags=frozenset({"can"})),
    "slcan": _Entry(SlcanBackend, ("can",), tags=frozenset({"can"})),
    "firmware": _Entry(FirmwareBackend, ("firmware", "serial")),
    "hardware-serial": _Entry(HardwareSerialBackend, ("serial",), env="MOTORID_TEST_PORT"),
    "hardware-can": _Entry(HardwareCanBackend, ("can",), env="MOTORID_TEST_CAN",
                           tags=frozenset({"can"})),
}
"""Backend name → class, pytest marks, the variable that enables it, tags."""


def backend_params(tag: str | None = None) -> list[Any]:
    """``pytest.param`` per backend (hardware only where its variable is set)."""
    out = []
    for name, entry in BACKENDS.items():
        if entry.env is not None and not os.environ.get(entry.env):
            continue
        if tag is not None and tag not in entry.tags:
            continue
        out.append(pytest.param(name, id=name,
                                marks=[getattr(pytest.mark, m) for m in entry.marks]))
    return out


def make_backend(name: str, request: pytest.FixtureRequest) -> Backend:
    """The backend called ``name`` for one test."""
    return BACKENDS[name].cls(request)


def expected_u(info: DeviceInfo, request: ExperimentRequest) -> np.ndarray:
    """The input (V) a backend applies for ``request``: a device rounds step and PRBS to
    its duty counts as :mod:`motorid.signals` does; the sim (no PWM) applies the volts."""
    exc, n = request.excitation, request.n_samples
    if info.pwm_max and info.supply_voltage:
        duty = exc.duty(n, info.supply_voltage, info.pwm_max).astype(np.float64)
        return duty * (info.supply_voltage / info.pwm_max)
    limit = request.voltage_limit
    return np.clip(exc.generate(n, request.sample_period), -limit, limit)


def record_uno_drift_baseline(out: Path) -> Path:
    """``motorid run --sim --config uno-drift`` into ``out``: a monitor's baseline session
    (20 s of PRBS with the ACS712's current, in the rig's first minute: no drift yet)."""
    r = subprocess.run([sys.executable, "-m", "motorid", "run", "--sim", "--config",
                        "uno-drift", "--out", str(out), "--no-plots", "--quiet", "--no-viewer"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    (path,) = out.iterdir()
    return path
