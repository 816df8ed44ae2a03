"""The device clock of an emulator process: it runs only while the emulator does.

A real device keeps its own time and sees each host byte when it arrives. An emulator is a
process on a shared machine: when it is not scheduled for a while, host bytes (heartbeats)
wait unread while wall time runs on, and the emulated device would then find its
host-silence watchdog expired although the host sent on time. :class:`EmulatorClock`
therefore leaves out of device time every span by which the emulator overslept a wait of
its own by more than :data:`OVERSLEEP_MARGIN`: to the device, and to the host that reads its
timestamps, nothing happened then. A host that really falls silent still trips the
watchdog, since the emulator is running meanwhile.

>>> clock = EmulatorClock(time_scale=2.0)
>>> 0.0 <= clock.now() < 0.1
True
>>> clock.wait([], [], 0.0)
([], [], [])
"""

from __future__ import annotations

import select
import time

__all__ = ["EmulatorClock", "OVERSLEEP_MARGIN"]

OVERSLEEP_MARGIN = 0.02
"""Seconds an emulator may wake late from a wait before the rest counts as not scheduled."""


class EmulatorClock:
    """Device time in seconds: wall time since creation, times ``time_scale``, less the time
    the emulator was not scheduled (see the module docstring).

    Parameters
    ----------
    start_time : float
        Device time at creation.
    time_scale : float
        Device seconds per wall-clock second.

    Attributes
    ----------
    paused : float
        Wall seconds left out so far.
    """

    def __init__(self, start_time: float = 0.0, time_scale: float = 1.0) -> None:
        self.start_time = float(start_time)
        self.time_scale = float(time_scale)
        self.paused = 0.0
        self._t0 = time.monotonic()

    def now(self) -> float:
        """The device time now."""
        return self.start_time + (time.monotonic() - self._t0 - self.paused) * self.time_scale

    def wall_until(self, device_time: float) -> float:
        """Wall seconds until ``device_time`` (negative if past)."""
        return (device_time - self.now()) / self.time_scale

    def wait(self, rlist: list, wlist: list, timeout: float) -> tuple[list, list, list]:
        """:func:`select.select` for at most ``timeout`` s; oversleeping it (beyond
        :data:`OVERSLEEP_MARGIN`) is left out of device time."""
        before = time.monotonic()
        ready = select.select(rlist, wlist, [], timeout)
        overslept = time.monotonic() - before - timeout - OVERSLEEP_MARGIN
        if overslept > 0:  # ready or not, it could not run for that long
            self.paused += overslept
        return ready
