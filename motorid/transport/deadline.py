"""One deadline helper for every wait loop of the transports (pyserial's ``Timeout`` idea).

>>> d = Deadline(0.0)
>>> d.expired(), d.time_left()
(True, 0.0)
>>> Deadline(None).time_left() is None
True
"""

from __future__ import annotations

import time

__all__ = ["Deadline"]


class Deadline:
    """A point on the monotonic clock, ``seconds`` from now (``None``: never).

    Parameters
    ----------
    seconds : float or None
        Time from now until the deadline.
    """

    __slots__ = ("end",)

    def __init__(self, seconds: float | None) -> None:
        self.end = None if seconds is None else time.monotonic() + max(float(seconds), 0.0)

    def time_left(self, cap: float | None = None) -> float | None:
        """Seconds until the deadline (0 when passed), at most ``cap``; ``None`` if never."""
        if self.end is None:
            return cap
        left = max(self.end - time.monotonic(), 0.0)
        return left if cap is None else min(left, cap)

    def expired(self) -> bool:
        """Whether the deadline has passed."""
        return self.end is not None and time.monotonic() >= self.end

    def restart(self, seconds: float) -> None:
        """Move the deadline to ``seconds`` from now."""
        self.end = time.monotonic() + max(float(seconds), 0.0)

    def sooner(self, other: Deadline) -> Deadline:
        """The earlier of two deadlines."""
        if other.end is None or (self.end is not None and self.end <= other.end):
            return self
        return other
