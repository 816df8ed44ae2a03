"""SIGTERM and SIGHUP handled like Ctrl+C: an exception in the main thread, raised once.

A command that drives a device (``motorid run``, ``motorid monitor``) must stop it on
every way out: Ctrl+C, ``kill`` (SIGTERM, what systemd, Docker and a CI runner send), a
closed terminal or SSH session (SIGHUP). Python turns only SIGINT into an exception
(:class:`KeyboardInterrupt`); the default action of the other two ends the process on the
spot, with the motor still driven until the device's watchdog notices the silence.

Inside :func:`stop_signals`:

- SIGINT raises :class:`KeyboardInterrupt`, as always; SIGTERM and SIGHUP raise
  :class:`Terminated` (a :class:`BaseException`, like ``KeyboardInterrupt``, so no
  ``except Exception`` swallows it). The ``finally`` blocks and ``except BaseException``
  clean-ups that already stop the device on Ctrl+C run the same way.
- Only the first signal raises. A second one while the first is being handled (a closing
  terminal sends SIGHUP and then SIGTERM; an impatient user presses Ctrl+C twice) is
  noted and ignored, so it cannot cut the clean-up short (stopping the device, writing the
  final ``session.json``). The clean-ups are bounded by the transports' timeouts; SIGKILL
  still ends the process at once.
- :func:`deferred` marks a section that a signal must not split (appending a block to
  ``samples.csv`` and counting it): a signal that arrives inside is raised when the
  section ends.

Exit codes follow the shell's rule, 128 + the signal number: 130 (SIGINT), 143 (SIGTERM),
129 (SIGHUP); :func:`exit_code` gives them. Signal handlers exist only in the main thread;
elsewhere :func:`stop_signals` does nothing (and :func:`deferred` only nests).

Example
-------
>>> import signal
>>> with stop_signals():
...     try:
...         signal.raise_signal(signal.SIGTERM)
...     except Terminated as stop:
...         print(stop, stop.exit_code)
terminated by SIGTERM 143
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

__all__ = ["Terminated", "stop_signals", "deferred", "exit_code", "EXIT_INTERRUPTED",
           "EXIT_TERMINATED", "EXIT_HANGUP"]

EXIT_INTERRUPTED = 128 + signal.SIGINT
EXIT_TERMINATED = 128 + signal.SIGTERM
EXIT_HANGUP = 128 + signal.SIGHUP


class Terminated(BaseException):
    """SIGTERM or SIGHUP arrived: stop as on Ctrl+C.

    Attributes
    ----------
    signum : int
        The signal.
    exit_code : int
        128 + ``signum`` (143 for SIGTERM, 129 for SIGHUP).
    """

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        self.signal_name = signal.Signals(signum).name
        self.exit_code = 128 + self.signum
        super().__init__(f"terminated by {self.signal_name}")


def exit_code(exc: BaseException) -> int | None:
    """The exit code a command returns after ``exc`` (130, 143, 129), else ``None``."""
    if isinstance(exc, Terminated):
        return exc.exit_code
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED
    return None


class _State:
    """What the handler knows: deferral depth, a pending signal, whether it has raised."""

    def __init__(self) -> None:
        self.active = 0
        self.defer = 0
        self.pending: int | None = None
        self.raised = False


_state = _State()


def _exception(signum: int) -> BaseException:
    return KeyboardInterrupt() if signum == signal.SIGINT else Terminated(signum)


def _handler(signum: int, frame: FrameType | None) -> None:
    if _state.raised:
        return  # already stopping: let the clean-up finish
    if _state.defer:
        if _state.pending is None:
            _state.pending = signum
        return
    _state.raised = True
    raise _exception(signum)


def _signals() -> list[int]:
    return [s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP"))
            if s is not None]


@contextlib.contextmanager
def stop_signals() -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP raise in the main thread while the block runs (see the
    module docstring); the previous handlers are restored after it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, _handler) for s in _signals()}
    if _state.active == 0:
        _state.raised = False
        _state.pending = None
    _state.active += 1
    try:
        yield
    finally:
        _state.active -= 1
        for s, h in previous.items():
            signal.signal(s, h)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """A section no signal splits: one that arrives inside is raised when it ends.

    Signals are handled in the main thread only, so elsewhere this is a plain block.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _state.defer += 1
    try:
        yield
    finally:
        _state.defer -= 1
        if _state.defer == 0 and _state.pending is not None and not _state.raised:
            signum, _state.pending = _state.pending, None
            if _state.active:
                _state.raised = True
                raise _exception(signum)
