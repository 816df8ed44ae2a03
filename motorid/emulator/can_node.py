"""The emulated device as a CAN node: protocol v1 on CAN ids (``docs/protocol-can.md``).

:class:`CanNode` wraps an :class:`~motorid.emulator.device.EmulatedDevice` behind a node id:
frames in, frames out, device time given by the caller, no I/O. It adds what a CAN node
does beyond the serial device: a HEARTBEAT frame at least every 100 ms from power-on, and
answers (NACK) to frames of its id that it cannot decode.

:class:`BusNode` runs a :class:`CanNode` on a python-can bus in a thread, on the device's
own clock (``time.monotonic`` since start). Unit tests put it on the in-process ``virtual``
interface; :mod:`motorid.emulator.slcan` puts a :class:`CanNode` behind a pty instead.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import can

from motorid.emulator.device import EmulatedDevice
from motorid.protocol.can import (
    CanCommand,
    CanFrame,
    HostMessageAssembler,
    IncompleteMessage,
    SetpointFrame,
    encode_device_message,
    resolve_setpoints,
)
from motorid.protocol.messages import (
    Ack,
    DeviceHeartbeat,
    ErrorCode,
    Message,
    MessageType,
    Nack,
    ProtocolError,
    Run,
)

__all__ = ["CanNode", "BusNode", "NODE_HEARTBEAT_INTERVAL"]

NODE_HEARTBEAT_INTERVAL = 0.1
"""Seconds between a node's HEARTBEAT frames when nothing else asks for one."""

_U32 = 1 << 32


class CanNode:
    """An :class:`EmulatedDevice` that speaks the CAN mapping as node ``node``.

    Parameters
    ----------
    device : EmulatedDevice
        The device state machine (motor physics, experiments, faults).
    node : int
        Node id, 0..63.
    lose_samples : frozenset of int
        Sample indices whose SAMPLE frame never reaches the bus (a lost frame, for tests
        of the host's gap count); the device still counts them as sent.
    heartbeat_interval : float
        Seconds between HEARTBEAT frames.

    Notes
    -----
    When the device's ``disconnect_after`` fault fires the node falls silent (no
    heartbeat either), as a node that lost power would.
    """

    def __init__(self, device: EmulatedDevice, node: int = 0, *,
                 lose_samples: frozenset[int] = frozenset(),
                 heartbeat_interval: float = NODE_HEARTBEAT_INTERVAL) -> None:
        self.device = device
        self.node = node
        self.lose_samples = frozenset(lose_samples)
        self.heartbeat_interval = float(heartbeat_interval)
        self.counters = {"messages_in": 0, "frames_out": 0, "nacked": 0, "lost_on_purpose": 0}
        self.version = device.protocol_version
        self._assembler = HostMessageAssembler(node, self.version)
        self._period_us = 0
        self._next_heartbeat = 0.0

    @property
    def silent(self) -> bool:
        """Whether the node has gone off the bus (the disconnect fault fired)."""
        return self.device.disconnected

    def handle(self, frame: CanFrame, now: float) -> list[CanFrame]:
        """A frame arrived at device time ``now`` (s); return the frames to send, in order."""
        if self.silent:
            return []
        try:
            msg = self._assembler.feed(frame)
        except IncompleteMessage as exc:
            return self._nack(now, exc.command, ErrorCode.BAD_LENGTH)
        except ProtocolError:
            command = frame.arbitration_id & 0x1F
            known = command in CanCommand._value2member_map_
            return self._nack(now, command,
                              ErrorCode.BAD_LENGTH if known else ErrorCode.UNKNOWN_TYPE)
        if msg is None:
            return []
        if isinstance(msg, SetpointFrame):
            position = self.device.stream_position(now)
            if position is None:
                return self._nack(now, CanCommand.SETPOINTS, ErrorCode.BAD_PARAMETER)
            msg = resolve_setpoints(msg, *position)
        self.counters["messages_in"] += 1
        replies = self.device.receive(msg, now)
        return self._frames(replies, now, msg.sample_period_us if isinstance(msg, Run) else None)

    def poll(self, now: float) -> list[CanFrame]:
        """Frames due by device time ``now``: samples, DONE, FAULT, the heartbeat."""
        if self.silent:
            return []
        out = self._frames(self.device.poll(now), now)
        if now >= self._next_heartbeat and not self.silent:
            out += self._frames([self._heartbeat(now)], now)
        return out

    def next_event_time(self) -> float:
        """Device time (s) at which :meth:`poll` has something to send."""
        t = self.device.next_event_time()
        return self._next_heartbeat if t is None else min(t, self._next_heartbeat)

    # -- internals -----------------------------------------------------------------------
    def _heartbeat(self, now: float) -> DeviceHeartbeat:
        return self.device.heartbeat(now)

    def _nack(self, now: float, command: int, error: ErrorCode) -> list[CanFrame]:
        self.counters["nacked"] += 1
        return self._frames([*self.device.poll(now), Nack(command, error)], now)

    def _frames(self, messages: list[Message], now: float,
                run_period_us: int | None = None) -> list[CanFrame]:
        """Encode ``messages`` in order; an accepted RUN's period applies from its ACK on."""
        frames: list[CanFrame] = []
        for msg in messages:
            if (run_period_us is not None and isinstance(msg, Ack)
                    and msg.acked_type == MessageType.RUN):
                self._period_us = run_period_us
            if isinstance(msg, DeviceHeartbeat):
                self._next_heartbeat = now + self.heartbeat_interval
            encoded = encode_device_message(msg, self.node, self._period_us,
                                            version=self.version)
            if self.lose_samples and encoded and encoded[0].command == CanCommand.SAMPLES:
                kept = [encoded[0]]
                for f in encoded[1:]:
                    if f.command == CanCommand.SAMPLE and (
                            int.from_bytes(f.data[:2], "little") in self.lose_samples):
                        self.counters["lost_on_purpose"] += 1
                    else:
                        kept.append(f)
                encoded = kept
            frames += encoded
        self.counters["frames_out"] += len(frames)
        return frames


def _to_message(frame: CanFrame) -> can.Message:
    return can.Message(arbitration_id=frame.arbitration_id, data=frame.data,
                       is_extended_id=False, check=False)


class BusNode:
    """Runs a :class:`CanNode` on a python-can bus in a background thread.

    Parameters
    ----------
    node : CanNode
        The node to serve.
    bus : can.BusABC
        The bus it sits on (closed by :meth:`stop` only if ``own_bus``).
    own_bus : bool
        Shut the bus down on :meth:`stop`.
    clock : callable
        Host clock in seconds; device time is the time since :meth:`start`.

    Examples
    --------
    >>> import can
    >>> from motorid.emulator.device import EmulatedDevice
    >>> with BusNode(CanNode(EmulatedDevice(), node=3),
    ...              can.Bus(interface="virtual", channel="doc"), own_bus=True):
    ...     pass
    """

    def __init__(self, node: CanNode, bus: can.BusABC, *, own_bus: bool = False,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.node = node
        self.bus = bus
        self.own_bus = own_bus
        self.clock = clock
        self.error: BaseException | None = None
        """What ended the thread, if it was not :meth:`stop`."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=f"can-node-{node.node}",
                                        daemon=True)
        self._t0 = 0.0

    def start(self) -> BusNode:
        """Start serving; device time starts at 0 now."""
        self._t0 = self.clock()
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving (and shut the bus down if owned); may be called twice."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        if self.own_bus:
            self.bus.shutdown()
            self.own_bus = False

    def __enter__(self) -> BusNode:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _send(self, frames: list[CanFrame]) -> None:
        for frame in frames:
            self.bus.send(_to_message(frame))

    def _serve(self) -> None:
        node, bus = self.node, self.bus
        try:
            wait = 0.0
            while not self._stop.is_set():
                # host frames first: a node busy streaming must not miss a host heartbeat
                msg = bus.recv(timeout=wait)
                while msg is not None:
                    if not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id):
                        frame = CanFrame(msg.arbitration_id, bytes(msg.data))
                        self._send(node.handle(frame, self.clock() - self._t0))
                    msg = bus.recv(timeout=0.0)
                self._send(node.poll(self.clock() - self._t0))
                wait = min(max(node.next_event_time() - (self.clock() - self._t0), 0.0), 0.05)
        except can.CanError as exc:
            if not self._stop.is_set():
                self.error = exc
