"""The device clock of an emulator process: it runs only while the emulator does.

A real device keeps its own time and sees each host byte when it arrives. An emulator is a
process on a shared machine: when it is not scheduled for a while, host bytes (heartbeats)
wait unread while wall time runs on, and the emulated device would then find its
host-silence watchdog expired although the host sent on time. :class:`EmulatorClock`
therefore leaves out of device time every span by which the emulator overslept a wait of
its own by more than :data:`OVERSLEEP_MARGIN`, and every stretch longer than
:data:`WORK_MARGIN` between two of its own looks at the clock while it was not waiting (a
process stopped or descheduled in the middle of its work): to the device, and to the host
that reads its timestamps, nothing happened then. A host that really falls silent still trips the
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

__all__ = ["EmulatorClock", "OVERSLEEP_MARGIN", "WORK_MARGIN"]

OVERSLEEP_MARGIN = 0.02
"""Seconds an emulator may wake late from a wait before the rest counts as not scheduled."""

WORK_MARGIN = 0.05
"""Seconds an emulator may work between two looks at its clock (outside a wait) before the
rest counts as not scheduled: far more than any step of its loop takes."""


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
        self._seen: float | None = None

    def _look(self, t: float) -> None:
        """A look at the clock at wall time ``t`` outside a wait: a stretch since the last
        look longer than :data:`WORK_MARGIN` is time the emulator did not run."""
        if self._seen is not None and t - self._seen > WORK_MARGIN:
            self.paused += t - self._seen - WORK_MARGIN
        self._seen = t

    def now(self) -> float:
        """The device time now."""
        t = time.monotonic()
        self._look(t)
        return self.start_time + (t - self._t0 - self.paused) * self.time_scale

    def wall_until(self, device_time: float) -> float:
        """Wall seconds until ``device_time`` (negative if past)."""
        return (device_time - self.now()) / self.time_scale

    def wait(self, rlist: list, wlist: list, timeout: float) -> tuple[list, list, list]:
        """:func:`select.select` for at most ``timeout`` s; oversleeping it (beyond
        :data:`OVERSLEEP_MARGIN`) is left out of device time."""
        before = time.monotonic()
        self._look(before)
        ready = select.select(rlist, wlist, [], timeout)
        after = time.monotonic()
        overslept = after - before - timeout - OVERSLEEP_MARGIN
        if overslept > 0:  # ready or not, it could not run for that long
            self.paused += overslept
        self._seen = after
        return ready
