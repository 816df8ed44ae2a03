"""Host-streamed setpoints: the source, the pacing, and the thread that keeps a device fed.

In a STREAM experiment (``docs/protocol.md``, "SETPOINTS") the device buffers
``setpoint_buffer`` values ahead of the sample it applies next, ``k_next``. The host keeps
``k_sent < k_next + setpoint_buffer``: :class:`StreamPacer` holds the best lower bound of
``k_next`` it has — from the latest SAMPLES (``k0 + n``), and from each device HEARTBEAT, whose
``time_us`` placed on the sample grid of the latest SAMPLES tells how far the device got —
and :class:`SetpointSender` sends SETPOINTS of up to :data:`SETPOINTS_CHUNK` values whenever
there is room. The link's reader threads feed the pacer, not the consumer of the blocks, so a
busy consumer never starves the device. A lower bound never overfills the buffer; the lag of
the feedback only costs a little of the lead.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import numpy as np

from motorid.protocol.messages import DeviceHeartbeat, Samples, Setpoints

__all__ = ["STREAM_LEAD", "SETPOINTS_CHUNK", "stream_delay", "SetpointSource", "StreamPacer",
           "SetpointSender"]

STREAM_LEAD = 0.25
"""Seconds at zero that start a streamed experiment, so that its first values arrive in time:
the first SETPOINTS follows RUN on the wire, and the lead covers a host that the operating
system does not schedule for a while (a busy laptop), a slow link or a slow device."""

SETPOINTS_CHUNK = 32
"""Most values the host puts in one SETPOINTS message."""

_U32 = 1 << 32


def stream_delay(sample_period: float) -> int:
    """Samples at zero before the first streamed one (at least :data:`STREAM_LEAD`)."""
    return max(1, math.ceil(STREAM_LEAD / sample_period - 1e-9))


class SetpointSource:
    """A user's iterable of values (numbers, or 1-D arrays of them), taken a chunk at a time
    and converted by ``convert`` (to device integers: volts → duty, rad/s → setpoint; the
    sim on a rig without PWM keeps the volts).

    Raises whatever the iterable raises, from :meth:`take`.
    """

    def __init__(self, source: Iterable[Any], convert: Callable[[np.ndarray], np.ndarray]
                 ) -> None:
        self._it: Iterator[Any] = iter(source)
        self._convert = convert
        self._held = np.zeros(0)
        self.exhausted = False

    def take(self, m: int) -> np.ndarray:
        """Up to ``m`` converted values; fewer only when the source is exhausted."""
        while len(self._held) < m and not self.exhausted:
            try:
                item = next(self._it)
            except StopIteration:
                self.exhausted = True
                break
            values = np.atleast_1d(np.asarray(item, dtype=float)).ravel()
            if not np.all(np.isfinite(values)):
                raise ValueError(f"the setpoint source yielded a value that is not finite: "
                                 f"{item!r}")
            self._held = np.concatenate([self._held, values])
        out, self._held = self._held[:m], self._held[m:]
        return np.asarray(self._convert(out))


class StreamPacer:
    """The host's lower bound of the device's next sample, fed by the link's readers.

    Parameters
    ----------
    experiment_id : int
        The streamed experiment (wire value).
    period_us : int
        Sample period.
    """

    def __init__(self, experiment_id: int, period_us: int, buffer: int) -> None:
        self.experiment_id = experiment_id
        self.period_us = int(period_us)
        self.buffer = int(buffer)
        self.k_next = 0
        self.stream_level: int | None = None
        self.wake = threading.Event()
        self._ref: tuple[int, int] | None = None  # (k0, t0_us) of the latest block

    def note_block(self, k0: int, n: int, t0_us: int) -> None:
        """A SAMPLES block (or, on CAN, its header with ``n`` 0) arrived."""
        self._ref = (k0, t0_us)
        if k0 + n > self.k_next:
            self.k_next = k0 + n
            self.wake.set()

    def note_heartbeat(self, time_us: int, stream_level: int) -> None:
        """A device HEARTBEAT arrived."""
        self.stream_level = stream_level
        ref = self._ref
        if ref is not None:
            elapsed = (time_us - ref[1]) % _U32
            if elapsed < _U32 // 2:
                k = ref[0] + elapsed // self.period_us
                if k > self.k_next:
                    self.k_next = k
        if stream_level < self.buffer // 4:
            self.wake.set()

    def observe(self, msg: Any) -> None:
        """Take what a decoded device message says about the stream."""
        if isinstance(msg, Samples):
            if msg.experiment_id == self.experiment_id:
                self.note_block(msg.k0, len(msg.u), msg.t0_us)
        elif isinstance(msg, DeviceHeartbeat):
            self.note_heartbeat(msg.time_us, msg.stream_level)


class SetpointSender(threading.Thread):
    """Sends a source's values as SETPOINTS, as far ahead as the device holds them.

    Parameters
    ----------
    source : SetpointSource
    send : callable
        Sends one message (the transport's locked send); an exception from it ends the
        thread quietly (the consumer's side reports a lost link).
    pacer : StreamPacer
    k_start : int
        The first streamed sample (the RUN's delay).
    n_samples : int or None
        Samples in the experiment (``None``: continuous).
    """

    def __init__(self, source: SetpointSource, send: Callable[[Setpoints], None],
                 pacer: StreamPacer, k_start: int, n_samples: int | None) -> None:
        super().__init__(name="motorid-setpoints", daemon=True)
        self.source = source
        self.send = send
        self.pacer = pacer
        self.k_sent = int(k_start)
        self.n_samples = n_samples
        self.error: BaseException | None = None
        """What the source raised, for the consumer's side to report."""
        self.messages = 0
        self._halt = threading.Event()

    def send_first(self) -> None:
        """Send the first SETPOINTS now, right behind RUN (before its ACK: the device takes
        frames in order), so that the round trip of the ACK costs none of the lead."""
        room = self.pacer.buffer - self.k_sent
        if self.n_samples is not None:
            room = min(room, self.n_samples - self.k_sent)
        if room <= 0:
            return
        values = self.source.take(min(room, SETPOINTS_CHUNK))
        if len(values):
            self.send(Setpoints(self.pacer.experiment_id, self.k_sent % _U32, values))
            self.k_sent += len(values)
            self.messages += 1

    def run(self) -> None:
        pacer, end = self.pacer, self.n_samples
        try:
            while not self._halt.is_set():
                room = pacer.k_next + pacer.buffer - self.k_sent
                if end is not None:
                    room = min(room, end - self.k_sent)
                    if room <= 0 and self.k_sent >= end:
                        return
                if room >= min(SETPOINTS_CHUNK, pacer.buffer // 2) or (
                        end is not None and 0 < room == end - self.k_sent):
                    values = self.source.take(min(room, SETPOINTS_CHUNK))
                    if len(values):
                        try:
                            self.send(Setpoints(self.pacer.experiment_id,
                                                self.k_sent % _U32, values))
                        except Exception:
                            return  # the link is gone; the consumer's side says so
                        self.k_sent += len(values)
                        self.messages += 1
                    if self.source.exhausted and not len(values):
                        return
                    continue
                pacer.wake.wait(0.02)
                pacer.wake.clear()
        except BaseException as err:  # the user's source failed: reported by the consumer
            self.error = err

    def stop(self) -> None:
        """Stop sending (and wait for the thread, unless called from it)."""
        self._halt.set()
        self.pacer.wake.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout=2.0)
