"""CAN transport: the motorid protocol (v2, or v1) on a CAN bus, through python-can.

``create_transport("can", channel="socketcan:can0", node=3, bitrate=1_000_000)``. The
channel is ``INTERFACE:CHANNEL`` in python-can's terms (``socketcan:can0``,
``slcan:/dev/ttyACM0``, ``pcan:PCAN_USBBUS1``, ``virtual:bench``); whatever is not given
(interface, channel, bitrate, interface options) comes from python-can's own configuration
(``~/.canrc``, ``/etc/can.conf``, ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE`` /
``CAN_CONFIG`` in the environment), as :func:`can.util.load_config` reads it.

All protocol logic (handshake, RUN, SI conversion, DONE, host heartbeat, stall, FAULT,
STOP) is :class:`~motorid.transport.device.DeviceProtocolTransport`'s; this module carries
its messages as frames of one node id, with an acceptance filter for that node, drains the
bus in a receive thread (so a busy consumer never overflows the interface's own buffer),
rebuilds sample blocks with :class:`~motorid.protocol.can.DeviceMessageAssembler`, and turns
the failures of a CAN link into one line each: a missing interface package or driver, a
channel that does not open, bus errors, bus-off, error frames, and a node whose heartbeat
stops (reported after :attr:`CanTransport.silence_timeout`, 0.5 s by default).
"""

from __future__ import annotations

import queue
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import can

from motorid.interrupts import deferred
from motorid.protocol.can import (
    LAYOUTS_V2,
    CanCommand,
    CanFrame,
    DeviceMessageAssembler,
    arbitration_id,
    encode_host_message,
    node_filter,
)
from motorid.protocol.messages import Hello, Message, Run
from motorid.transport.base import DeviceInfo, DeviceNotFound, LinkLost
from motorid.transport.deadline import Deadline
from motorid.transport.device import DeviceProtocolTransport
from motorid.transport.slcan import SlcanError, create_bus

__all__ = ["CanTransport", "parse_channel", "SILENCE_TIMEOUT"]

SILENCE_TIMEOUT = 0.5
"""Seconds without any frame from the node (it heartbeats every 100 ms) before LinkLost."""

_ERROR_FRAME_LIMIT = 50
"""Error frames in a row, with no good frame between them, before the bus counts as broken."""

# error classes in the arbitration id of a SocketCAN error frame (linux/can/error.h)
_ERR_CLASSES = {0x001: "TX timeout", 0x002: "lost arbitration", 0x004: "controller problem",
                0x008: "protocol violation", 0x010: "transceiver problem",
                0x020: "no ACK on transmission", 0x040: "bus-off", 0x080: "bus error",
                0x100: "controller restarted"}
_ERR_BUSOFF = 0x040


def parse_channel(spec: str | None) -> dict[str, Any]:
    """``"INTERFACE:CHANNEL"`` → ``{"interface": ..., "channel": ...}`` for python-can.

    A bare word is the interface when python-can knows it by that name (``"virtual"``),
    otherwise the channel (``"can0"``); the other part then comes from python-can's
    configuration. ``None`` or ``""`` leaves both to it.

    Raises
    ------
    ValueError
        An interface python-can does not know; the message lists the ones it does.
    """
    if not spec:
        return {}
    interface, sep, channel = spec.partition(":")
    if not sep:
        return {"interface": spec} if spec in can.VALID_INTERFACES else {"channel": spec}
    if interface not in can.VALID_INTERFACES:
        raise ValueError(
            f"unknown CAN interface {interface!r} in {spec!r}; use INTERFACE:CHANNEL with "
            f"one of python-can's interfaces: {', '.join(sorted(can.VALID_INTERFACES))}"
        )
    out: dict[str, Any] = {"interface": interface}
    if channel:
        out["channel"] = channel
    return out


def _describe_error_frame(msg: can.Message) -> str:
    classes = [name for bit, name in _ERR_CLASSES.items() if msg.arbitration_id & bit]
    return ", ".join(classes) or f"error class 0x{msg.arbitration_id:x}"


class _BusReader(threading.Thread):
    """Drains the bus into a queue, so the interface's own receive buffer (a SocketCAN
    socket holds a few hundred frames) never overflows while the consumer is busy.

    Only standard data frames of ``node`` (when filtering in software) and error frames are
    queued; an exception that ends the thread is queued too, for the consumer to raise.
    ``observe`` sees every data frame of the node as it arrives (the pacing of a streamed
    experiment must not wait for the consumer).
    """

    def __init__(self, bus: can.BusABC, node: int, software_filter: bool,
                 counters: dict[str, int],
                 observe: Callable[[can.Message], None] | None = None) -> None:
        super().__init__(name=f"motorid-can-rx-{node}", daemon=True)
        self.bus, self.node, self.software_filter = bus, node, software_filter
        self.counters = counters
        self.observe = observe
        self.queue: queue.SimpleQueue[can.Message | BaseException] = queue.SimpleQueue()
        self.cpu_seconds = 0.0
        """CPU time this thread has used (updated as it runs)."""
        self.last_frame: float | None = None
        """``time.monotonic()`` when the last data frame of the node arrived."""
        self.last_poll: float | None = None
        """``time.monotonic()`` when a read of the bus last returned (a frame or a timeout):
        silence counts only up to a moment this thread was looking."""
        self._stopping = threading.Event()

    def run(self) -> None:
        bus, put, node = self.bus, self.queue.put, self.node
        n = 0
        try:
            while not self._stopping.is_set():
                msg = bus.recv(timeout=0.05)
                self.last_poll = time.monotonic()
                n += 1
                if n % 256 == 0 or msg is None:
                    self.cpu_seconds = time.thread_time()
                if msg is None:
                    continue
                if not msg.is_error_frame and (
                        msg.is_extended_id or msg.is_remote_frame or msg.is_fd
                        or (self.software_filter and msg.arbitration_id >> 5 != node)):
                    self.counters["foreign"] += 1
                    continue
                if not msg.is_error_frame:
                    self.last_frame = time.monotonic()
                    if self.observe is not None:
                        self.observe(msg)
                put(msg)
        except BaseException as exc:  # handed to the consumer, which raises LinkLost
            if not self._stopping.is_set():
                put(exc)
        finally:
            self.cpu_seconds = time.thread_time()

    def stop(self) -> None:
        self._stopping.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout=1.0)


_HEADER = LAYOUTS_V2[CanCommand.SAMPLES].struct
_STREAM = LAYOUTS_V2[CanCommand.HEARTBEAT_STREAM].struct
_TIME = struct.Struct("<I")


class CanTransport(DeviceProtocolTransport):
    """A motorid node on a CAN bus.

    Parameters
    ----------
    channel : str, optional
        ``INTERFACE:CHANNEL`` (``socketcan:can0``, ``slcan:/dev/ttyACM0``,
        ``pcan:PCAN_USBBUS1``, ``virtual:bench``); missing parts come from python-can's
        configuration.
    node : int
        Node id of the device, 0..63.
    bitrate : int, optional
        Bus bitrate in bit/s; ``None`` leaves it to python-can's configuration (and, for
        interfaces such as socketcan, to how the interface was set up).
    bus_options : dict, optional
        Further keyword arguments for :class:`can.Bus` (for example
        ``{"sleep_after_open": 0}`` for slcan adapters that do not reset on open).
    silence_timeout : float
        Seconds without a frame from the node before :class:`LinkLost`.
    **protocol_options
        ``handshake_timeout``, ``ack_timeout``, ``stall_timeout`` of
        :class:`DeviceProtocolTransport`.
    """

    scheme = "can"
    handshake_versions = (2,)  # no framing to tell versions apart: INFO names the node's

    def __init__(self, channel: str | None = None, node: int | None = 0,
                 bitrate: int | None = None, *, bus_options: dict[str, Any] | None = None,
                 silence_timeout: float = SILENCE_TIMEOUT, **protocol_options: float) -> None:
        super().__init__(**protocol_options)
        node = 0 if node is None else int(node)
        arbitration_id(node, 0)  # validates 0..63 with a clear message
        if bitrate is not None and (int(bitrate) != bitrate or bitrate <= 0):
            raise ValueError(f"bitrate must be a positive number of bit/s, got {bitrate!r}")
        self.node = node
        self.spec = channel or ""
        self.silence_timeout = float(silence_timeout)
        config = parse_channel(channel)
        if bitrate is not None:
            config["bitrate"] = int(bitrate)
        config.update(bus_options or {})
        self._requested = config
        self._bus: can.BusABC | None = None
        self._reader: _BusReader | None = None
        self._bus_config: dict[str, Any] = {}
        self._software_filter = False
        self._assembler = DeviceMessageAssembler(node)
        self._pending: deque[Message] = deque()
        self._error_frames = 0
        self._error_run = 0
        self._last_error = ""
        self._stream_level = 0

    # -- naming --------------------------------------------------------------------------
    def _link_name(self) -> str:
        cfg = self._bus_config or self._requested
        where = f"{cfg.get('interface')}:{cfg.get('channel')}" if cfg else self.spec
        return f"CAN node {self.node} on {where}"

    def _no_answer_hint(self) -> str:
        if self._error_frames:
            return (f"the bus reported {self._error_frames} error frames ({self._last_error}): "
                    "check that every node uses the same bitrate and that the bus is "
                    "terminated (120 Ω at both ends)")
        if "bitrate" not in (self._bus_config or self._requested):
            return (f"no bit rate was set: give --bitrate (or [can] bitrate in the config, or "
                    f"CAN_BITRATE), since an slcan adapter does not open its channel without "
                    f"one; also check that node {self.node} is powered and on this bus")
        return (f"check that node {self.node} is powered and on this bus, its node id, and "
                "the bitrate (--bitrate)")

    # -- link hooks ----------------------------------------------------------------------
    def _open(self) -> DeviceInfo:
        info = super()._open()
        cfg = self._bus_config
        extra = {**info.extra, "can_node": self.node, "can_interface": cfg.get("interface"),
                 "can_channel": None if cfg.get("channel") is None else str(cfg["channel"]),
                 "can_bitrate": cfg.get("bitrate")}
        return replace(info, extra=extra)

    def _connect(self) -> None:
        try:
            config = dict(can.util.load_config(config=dict(self._requested)))
        except (can.CanInterfaceNotImplementedError, ValueError) as exc:
            if "None" in str(exc):  # python-can found no interface anywhere
                raise DeviceNotFound(
                    f"no CAN interface given{_for_channel(self._requested)}: pass --can "
                    "INTERFACE:CHANNEL (for example "
                    "socketcan:can0 or slcan:/dev/ttyACM0) or set interface and channel in "
                    "python-can's configuration (~/.canrc or CAN_INTERFACE / CAN_CHANNEL)"
                ) from None
            raise DeviceNotFound(f"python-can configuration is not usable: {exc}; fix "
                                 "~/.canrc or the CAN_* environment variables") from None
        interface, channel = config.get("interface"), config.get("channel")
        self._bus_config = config
        where = f"{interface}:{channel}"
        # python-can filters in software on the virtual bus, and would drop error frames
        # there; motorid filters by node itself, which is the same work.
        self._software_filter = interface == "virtual"
        if not self._software_filter:
            config["can_filters"] = [node_filter(self.node)]
        try:
            self._bus = create_bus(config)  # motorid's chunked reader for slcan
        except SlcanError as exc:  # a port that is not an slcan adapter, a refused bitrate
            raise DeviceNotFound(f"cannot open CAN channel {where}: {exc}") from None
        except can.CanInterfaceNotImplementedError as exc:
            raise DeviceNotFound(
                f"CAN interface {interface} is not usable on this machine ({exc}); install "
                "its driver or python package, or choose another --can interface"
            ) from None
        except Exception as exc:  # python-can backends raise many kinds; name it in one line
            text = _one_line(exc)
            if channel is None and "channel" in text:
                raise DeviceNotFound(
                    f"CAN interface {interface} needs a channel: pass --can "
                    f"{interface}:CHANNEL or set channel in python-can's configuration"
                ) from None
            if "librar" in text.lower() or isinstance(exc, (NameError, ImportError)):
                hint = "install the adapter's driver library, or choose another --can interface"
            else:
                hint = ("check that the adapter is plugged in, the channel name, and "
                        "(socketcan) that the interface is up: ip link set can0 up type can "
                        "bitrate 1000000")
            raise DeviceNotFound(f"cannot open CAN channel {where}: {text}; {hint}") from None
        self._reader = _BusReader(self._bus, self.node, self._software_filter,
                                  self._assembler.counters, self._observe_frame)
        with deferred():  # a signal must not leave the reader half started
            self._reader.start()

    def _disconnect(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.stop()
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:  # shutting down a bus that already failed
                pass

    def _set_version(self, version: int) -> None:
        self._assembler.set_version(version)

    def _observe_frame(self, msg: can.Message) -> None:
        """Reader thread: what a frame says about a streamed experiment's progress."""
        pacer = self._pacer
        if pacer is None or self.protocol_version != 2:
            return
        command, data = msg.arbitration_id & 0x1F, msg.data
        if command == CanCommand.SAMPLES and len(data) == 8:
            k0, t0 = _HEADER.unpack(data)
            pacer.note_block(k0, 0, t0)
        elif command == CanCommand.HEARTBEAT_STREAM and len(data) == 4:
            self._stream_level = _STREAM.unpack(data)[0]
        elif command == CanCommand.HEARTBEAT and len(data) == 5:
            pacer.note_heartbeat(_TIME.unpack_from(data)[0], self._stream_level)

    def _send_message(self, msg: Message, version: int) -> None:
        bus = self._bus
        if isinstance(msg, Hello):
            self._assembler.reset()
        elif isinstance(msg, Run):
            self._assembler.expect(msg)
        for frame in encode_host_message(msg, self.node, version):
            message = can.Message(arbitration_id=frame.arbitration_id, data=frame.data,
                                  is_extended_id=False)
            try:
                bus.send(message, timeout=0.2)
            except can.CanError as exc:
                raise LinkLost(
                    f"{self._link_name()}: CAN bus error while sending "
                    f"{type(msg).__name__.upper()} ({_one_line(exc)}); check the adapter, the "
                    "cabling, the termination and that a node acknowledges frames"
                ) from None

    def _recv_message(self, timeout: float) -> Message | None:
        deadline = Deadline(timeout)
        while not self._pending:
            # frames the receive thread queued before the node fell silent come first: the
            # silence counts only once they are taken
            msg = self._recv_frame(0.0)
            if msg is None:
                self._check_silence(time.monotonic())
                expired = deadline.expired()
                msg = self._recv_frame(deadline.time_left(0.05))
                if msg is None:
                    if expired:
                        return None
                    continue
            self._pending.extend(self._assembler.feed(msg))
        return self._pending.popleft()

    def _link_counters(self) -> dict[str, int]:
        counters = dict(self._assembler.counters)
        counters["error_frames"] = self._error_frames
        return counters

    # -- internals -----------------------------------------------------------------------
    def _check_silence(self, now: float) -> None:
        """A node is silent when the receive thread has been reading the bus for longer than
        :attr:`silence_timeout` without a frame of it. A thread that the operating system
        did not run meanwhile saw nothing either way, so only its own reads count: a host
        starved of CPU does not call a node that is there silent."""
        reader = self._reader
        if reader is None:
            return
        last, polled = reader.last_frame, reader.last_poll
        if last is not None and polled is not None and polled - last > self.silence_timeout:
            raise LinkLost(
                f"{self._link_name()} went silent: no frame for {polled - last:.2f} s "
                "although a node heartbeats every 100 ms; check its power, wiring and node id"
            )

    @property
    def receive_cpu_seconds(self) -> float:
        """CPU time used so far by the thread that drains the bus."""
        return self._reader.cpu_seconds if self._reader is not None else 0.0

    def _recv_frame(self, timeout: float) -> CanFrame | None:
        reader = self._reader
        try:
            msg = reader.queue.get(timeout=timeout) if timeout > 0 else reader.queue.get_nowait()
        except queue.Empty:
            return None
        if isinstance(msg, BaseException):
            raise self._lost_error(msg)
        if msg.is_error_frame:
            self._error_frame(msg)
            return None
        self._error_run = 0
        return CanFrame(msg.arbitration_id, bytes(msg.data))

    def _lost_error(self, exc: BaseException) -> LinkLost:
        if isinstance(exc, can.CanError):
            return LinkLost(f"{self._link_name()}: CAN bus error ({_one_line(exc)}); check "
                            "the adapter, its cable and the bus wiring")
        # a serial adapter unplugged mid-read, or a backend failing in its own way
        return LinkLost(f"{self._link_name()}: the CAN adapter is gone ({_one_line(exc)}); "
                        "check its cable")

    def _error_frame(self, msg: can.Message) -> None:
        self._error_frames += 1
        self._error_run += 1
        self._last_error = _describe_error_frame(msg)
        if msg.arbitration_id & _ERR_BUSOFF:
            raise LinkLost(
                f"{self._link_name()}: the CAN controller went bus-off after too many errors; "
                "check that every node uses the same bitrate, the termination (120 Ω at both "
                "ends) and the wiring, then restart the interface"
            )
        if self._error_run >= _ERROR_FRAME_LIMIT:
            raise LinkLost(
                f"{self._link_name()}: {self._error_run} CAN error frames in a row "
                f"({self._last_error}); check the bitrate, the termination and the wiring"
            )


def _for_channel(config: dict[str, Any]) -> str:
    return f" for channel {config['channel']}" if config.get("channel") else ""


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__
