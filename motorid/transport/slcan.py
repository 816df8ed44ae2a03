"""motorid's slcan reader: a python-can bus for slcan (Lawicel) USB-CAN adapters that keeps
up with a saturated 1 Mbit/s bus.

Cheap USB-CAN adapters (CANable and its clones, Lawicel CANUSB, many Arduino and STM32
projects) speak slcan: ASCII lines such as ``t0B38...`` + CR over a serial port. python-can's
own ``slcan`` interface reads that port one byte at a time, which costs a few hundred µs
of CPU per frame, so it loses most frames of a saturated bus. :class:`SlcanBus` reads
whatever the port holds in one system call and parses all the lines of the chunk at once
(:class:`SlcanDecoder`), applies the acceptance filters before a :class:`can.Message` is
built, and checks the adapter's answers while it sets it up.

How it is selected
------------------
- :class:`~motorid.transport.can.CanTransport` builds its bus with :func:`create_bus`: for
  the interface ``slcan`` (``--can slcan:/dev/ttyACM0``) that is :class:`SlcanBus`, unless
  the bus options say ``"slcan_reader": "python-can"`` (for example
  ``CAN_CONFIG='{"slcan_reader": "python-can"}'``), which keeps python-can's stock reader
  for comparison (``benchmarks/bench_can.py`` measures both side by side).
- The class is also registered with python-can under the interface name ``motorid_slcan``
  (the ``can.interface`` entry point), so any python-can program can use it:
  ``can.Bus(interface="motorid_slcan", channel="/dev/ttyACM0", bitrate=1_000_000)``.

It takes the keyword arguments of python-can's ``slcan`` interface (``tty_baudrate``,
``bitrate``, ``timing``, ``sleep_after_open``, ``rtscts``, ``listen_only``, the channel's
``@baud`` suffix) and adds two.

Behaviour
---------
- **Opening.** The adapter must answer ``C`` (close the channel, in case a previous program
  left it open) with CR or BEL; a port that does not is not an slcan adapter, and the error
  says so. With ``sleep_after_open=None`` (the default) ``C`` is repeated for up to 2.5 s
  until the adapter answers, so an adapter that resets when its port opens (an Arduino)
  works, and one that does not (a CANable) opens at once. Then ``Sn`` (the bitrate) and
  ``O`` (or ``L``, listen only) must each be answered CR; a BEL is a one-line error naming
  the command and what to do.
- **Receiving.** Standard and extended data frames, remote frames and CAN FD frames
  (``t T r R d D b B``), with or without the adapter's 4-digit millisecond time stamp (it
  is checked and dropped: ``Message.timestamp`` is the host's receive time of the chunk).
  Answers (CR, BEL, ``z``/``Z``) and unparseable lines are not frames; bad lines are
  counted in :attr:`SlcanBus.counters` and skipped, and the reader resynchronises at the
  next CR.
- **Filters** are applied in the reader (``filtered=True`` for python-can); error frames
  always pass.
- **Bus errors.** While no frame arrives, the reader asks the adapter's status flags
  (``F``) every ``status_interval`` seconds and turns bus-error, error-passive, warning and
  overrun flags into python-can error frames (SocketCAN's error classes), so a wrong bitrate
  shows as error frames. Adapters that answer ``F`` with BEL are not asked again.
- **An unplugged adapter** ends a read with an error or end of file: every frame read
  before it is returned first, then :class:`can.CanOperationError` is raised.
"""

from __future__ import annotations

import binascii
import os
import select
import threading
import time
from collections import deque
from typing import Any

import can
from can.util import CAN_FD_DLC, len2dlc

from motorid.transport.deadline import Deadline

__all__ = ["SlcanBus", "SlcanDecoder", "SlcanError", "SlcanOptionError", "create_bus",
           "BITRATE_COMMANDS", "READER_OPTION", "READERS"]

BITRATE_COMMANDS: dict[int, str] = {
    10_000: "S0", 20_000: "S1", 50_000: "S2", 100_000: "S3", 125_000: "S4",
    250_000: "S5", 500_000: "S6", 750_000: "S7", 1_000_000: "S8", 83_300: "S9",
}
"""Bitrates an slcan adapter sets with one command (``S9``, 83.3 kbit/s, is an extension)."""

READER_OPTION = "slcan_reader"
"""Bus option that chooses the reader of the ``slcan`` interface (see :data:`READERS`)."""

READERS = ("motorid", "python-can")
"""``motorid``: :class:`SlcanBus` (the default); ``python-can``: python-can's stock reader."""

_CR, _BEL = 0x0D, 0x07
_OPEN_PROBE = 2.5  # s: how long C is repeated for an adapter that resets when opened
_PROBE_EVERY = 0.2
_MAX_LINE = 160  # longest valid line: an extended CAN FD frame of 64 bytes with time stamp
_MAX_STAMP = 59_999  # the adapter's millisecond time stamp wraps at 60,000

# Lawicel status flags (answer of F) and the SocketCAN error classes they become
_FLAG_RX_FULL, _FLAG_TX_FULL, _FLAG_WARNING, _FLAG_OVERRUN = 0x01, 0x02, 0x04, 0x08
_FLAG_PASSIVE, _FLAG_ARBITRATION, _FLAG_BUS_ERROR = 0x20, 0x40, 0x80
_ERR_LOSTARB, _ERR_CRTL, _ERR_BUSERROR = 0x002, 0x004, 0x080
_CRTL_RX_OVERFLOW, _CRTL_TX_OVERFLOW = 0x01, 0x02
_CRTL_WARNING, _CRTL_PASSIVE = 0x04 | 0x08, 0x10 | 0x20


class SlcanError(can.CanInitializationError):
    """The adapter could not be set up; the message is one line naming the fix."""


class SlcanOptionError(SlcanError, ValueError):
    """An option the reader cannot use: a bitrate slcan cannot set, an unknown reader."""


class SlcanDecoder:
    """slcan lines in, :class:`can.Message` objects out, a whole chunk at a time.

    Feed it the bytes read from the port in any chunks; a line split across chunks is
    joined. It never raises on bad input: a line that is neither a frame nor an answer is
    counted (``bad_lines``, ``garbage_bytes``) and skipped.

    Attributes
    ----------
    messages : collections.deque of can.Message
        Frames decoded and passed by the filters, oldest first.
    answers : collections.deque of bytes
        The adapter's answers to commands, oldest first: ``b""`` (CR: done), ``b"\\a"``
        (BEL: refused), or an answer line such as ``b"z"``, ``b"F00"``, ``b"V1013"``.
    counters : dict
        ``frames`` decoded, ``filtered`` out by the filters, ``answers``, ``bel`` answers,
        ``bad_lines`` and their ``garbage_bytes``.

    Examples
    --------
    >>> d = SlcanDecoder()
    >>> d.feed(b"t0B3201AB\\r\\rT1234567" b"80\\r\\a", timestamp=0.0)
    2
    >>> [(hex(m.arbitration_id), m.is_extended_id, bytes(m.data)) for m in d.messages]
    [('0xb3', False, b'\\x01\\xab'), ('0x12345678', True, b'')]
    >>> list(d.answers)
    [b'', b'\\x07']
    """

    def __init__(self) -> None:
        self.messages: deque[can.Message] = deque()
        self.answers: deque[bytes] = deque()
        self.counters = {"frames": 0, "filtered": 0, "answers": 0, "bel": 0,
                         "bad_lines": 0, "garbage_bytes": 0}
        self._partial = b""
        self._overlong = False  # skipping the rest of a line longer than any slcan line
        self._filters: tuple[tuple[int, int, bool | None], ...] = ()

    def set_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """Pass only frames that match one of python-can's ``filters`` (all if none)."""
        self._filters = tuple(
            (f["can_id"] & f["can_mask"], f["can_mask"], f.get("extended")) for f in filters or ()
        )

    def reset(self) -> None:
        """Forget the unfinished line, the frames and the answers held."""
        self._partial = b""
        self._overlong = False
        self.messages.clear()
        self.answers.clear()

    def feed(self, data: bytes, timestamp: float) -> int:
        """Decode the complete lines of ``data``; return the number of frames queued.

        ``timestamp`` (s, the host's clock) becomes every frame's ``Message.timestamp``.
        """
        buf = self._partial + data if self._partial else data
        if _BEL in buf:  # a BEL is an answer of its own, with no CR after it
            buf = buf.replace(b"\a", b"\a\r")
        lines = buf.split(b"\r")
        partial = lines.pop()
        if self._overlong and lines:  # the rest of a line already counted as bad
            self._overlong = False
            bel = lines[0].endswith(b"\a")
            self.counters["garbage_bytes"] += len(lines[0]) - bel
            lines[0:1] = [b"\a"] if bel else []
        if len(partial) > _MAX_LINE:  # no line is this long: count it once, skip to its CR
            if self._overlong:
                self.counters["garbage_bytes"] += len(partial)
            else:
                self._bad(partial)
                self._overlong = True
            partial = b""
        self._partial = partial
        messages, answers, filters = self.messages, self.answers, self._filters
        unhexlify, message = binascii.unhexlify, can.Message
        before = len(messages)
        for line in lines:
            if not line:
                answers.append(b"")
                continue
            if line[0] == 0x74 and len(line) >= 5:  # t: standard data frame, tIIIL + data
                try:
                    raw = unhexlify(line[1:])
                except ValueError:
                    self._other(line, timestamp)  # garbage (perhaps ended by a BEL)
                    continue
                dlc = raw[1] & 0x0F
                stamp = len(raw) - 2 - dlc
                can_id = raw[0] << 4 | raw[1] >> 4
                if dlc > 8 or can_id > 0x7FF or not (
                        stamp == 0 or (stamp == 2 and raw[-2] << 8 | raw[-1] <= _MAX_STAMP)):
                    self._bad(line)
                    continue
                if filters and not _matches(filters, can_id, False):
                    self.counters["filtered"] += 1
                    continue
                messages.append(message(timestamp, can_id, False, False, False, None, dlc,
                                        raw[2:2 + dlc]))
            else:
                msg = self._other(line, timestamp)
                if msg is not None:
                    if filters and not msg.is_error_frame and not _matches(
                            filters, msg.arbitration_id, msg.is_extended_id):
                        self.counters["filtered"] += 1
                    else:
                        messages.append(msg)
        added = len(messages) - before
        self.counters["frames"] += added
        return added

    # -- internals -----------------------------------------------------------------------
    def _bad(self, line: bytes) -> None:
        self.counters["bad_lines"] += 1
        self.counters["garbage_bytes"] += len(line)

    def _answer(self, line: bytes) -> None:
        self.counters["answers"] += 1
        if line == b"\a":
            self.counters["bel"] += 1
        self.answers.append(line)

    def _other(self, line: bytes, timestamp: float) -> can.Message | None:
        """Every line but a standard data frame: the rarer frames, answers and garbage."""
        head = line[:1]
        if line.endswith(b"\a"):
            if len(line) > 1:
                self._bad(line[:-1])
            self._answer(b"\a")
            return None
        try:
            if head in b"TR" and len(line) >= 10:  # extended data / remote frame
                can_id = int.from_bytes(binascii.unhexlify(line[1:9]), "big")
                dlc = line[9] - 0x30
                remote = head == b"R"
                size = 0 if remote else 2 * dlc
                if (can_id > 0x1FFFFFFF or not 0 <= dlc <= 8
                        or len(line) not in (10 + size, 14 + size)
                        or not _stamp_ok(line[10 + size:])):
                    raise ValueError
                data = b"" if remote else binascii.unhexlify(line[10:10 + size])
                return can.Message(timestamp=timestamp, arbitration_id=can_id,
                                   is_extended_id=True, is_remote_frame=remote, dlc=dlc,
                                   data=data)
            if head == b"r" and len(line) >= 5:  # standard remote frame
                raw = binascii.unhexlify(line[1:5])
                can_id, dlc = raw[0] << 4 | raw[1] >> 4, raw[1] & 0x0F
                if can_id > 0x7FF or dlc > 8 or len(line) not in (5, 9) or not _stamp_ok(
                        line[5:]):
                    raise ValueError
                return can.Message(timestamp=timestamp, arbitration_id=can_id,
                                   is_extended_id=False, is_remote_frame=True, dlc=dlc)
            if head in b"dbDB" and len(line) >= 5:  # CAN FD, b/B with bit rate switch
                extended = head in b"DB"
                id_end = 9 if extended else 4
                can_id = int.from_bytes(binascii.unhexlify(line[1:id_end].rjust(8, b"0")),
                                        "big")
                dlc = int(line[id_end:id_end + 1], 16)
                size = CAN_FD_DLC[dlc]
                data_end = id_end + 1 + 2 * size
                if (can_id > (0x1FFFFFFF if extended else 0x7FF)
                        or len(line) not in (data_end, data_end + 4)
                        or not _stamp_ok(line[data_end:])):
                    raise ValueError
                return can.Message(timestamp=timestamp, arbitration_id=can_id,
                                   is_extended_id=extended, is_fd=True,
                                   bitrate_switch=head in b"bB", dlc=size,
                                   data=binascii.unhexlify(line[id_end + 1:data_end]))
        except (ValueError, IndexError):
            self._bad(line)
            return None
        if (head in b"zZ" and len(line) == 1) or (head == b"F" and len(line) == 3) or (
                head in b"VvN" and len(line) <= 32):
            self._answer(line)
            return None
        self._bad(line)
        return None


def _matches(filters: tuple[tuple[int, int, bool | None], ...], can_id: int,
             extended: bool) -> bool:
    for fid, mask, ext in filters:
        if (ext is None or ext == extended) and can_id & mask == fid:
            return True
    return False


def _stamp_ok(rest: bytes) -> bool:
    """What follows a frame's data: nothing, or the adapter's 4-digit millisecond stamp."""
    if not rest:
        return True
    return len(rest) == 4 and int.from_bytes(binascii.unhexlify(rest), "big") <= _MAX_STAMP


def _error_frame(flags: int, timestamp: float) -> can.Message | None:
    """A SocketCAN-style error frame for the adapter's status ``flags`` (None if none)."""
    classes, crtl = 0, 0
    if flags & _FLAG_BUS_ERROR:
        classes |= _ERR_BUSERROR
    if flags & _FLAG_ARBITRATION:
        classes |= _ERR_LOSTARB
    if flags & _FLAG_PASSIVE:
        crtl |= _CRTL_PASSIVE
    if flags & _FLAG_WARNING:
        crtl |= _CRTL_WARNING
    if flags & (_FLAG_RX_FULL | _FLAG_OVERRUN):
        crtl |= _CRTL_RX_OVERFLOW
    if flags & _FLAG_TX_FULL:
        crtl |= _CRTL_TX_OVERFLOW
    if crtl:
        classes |= _ERR_CRTL
    if not classes:
        return None
    return can.Message(timestamp=timestamp, arbitration_id=classes, is_error_frame=True,
                       is_extended_id=False, dlc=8, data=bytes((0, crtl, 0, 0, 0, 0, 0, 0)))


class SlcanBus(can.BusABC):
    """An slcan adapter, read in chunks (see the module docstring).

    Parameters
    ----------
    channel : str
        The serial port (``/dev/ttyACM0``, ``COM8``, a pyserial URL), optionally with
        ``@BAUD`` for the port's own baud rate.
    tty_baudrate : int
        Baud rate of the serial port (USB adapters ignore it).
    bitrate : int, optional
        CAN bitrate, one of :data:`BITRATE_COMMANDS`; ``None`` keeps the adapter's.
    timing : can.BitTiming, optional
        SJA1000 bit timing at 8 MHz instead of ``bitrate`` (the ``sXXYY`` command).
    sleep_after_open : float, optional
        Seconds to wait after opening the port before talking to the adapter; ``None``
        (default) repeats the first command until the adapter answers, for up to 2.5 s.
    rtscts : bool
        Hardware handshake on the serial port.
    listen_only : bool
        Open the channel listen-only (``L``): no acknowledgements, no transmissions.
    answer_timeout : float
        Seconds to wait for the adapter's answer to each setup command.
    status_interval : float or None
        Seconds without a frame between two status-flag requests (``F``); ``None`` never asks.
    can_filters : list of dict, optional
        python-can acceptance filters, applied as lines are parsed.
    **kwargs
        Ignored options of python-can's slcan interface (``timeout``, ``btr``...).

    Raises
    ------
    SlcanError
        The port does not open, is not an slcan adapter, or the adapter refuses a bitrate or
        the channel; one line naming the fix.
    SlcanOptionError
        A bitrate the slcan protocol cannot set (a ``ValueError`` too).
    """

    def __init__(self, channel: str | None = None, tty_baudrate: int = 115200,
                 bitrate: int | None = None, timing: can.BitTiming | None = None,
                 sleep_after_open: float | None = None, rtscts: bool = False,
                 listen_only: bool = False, answer_timeout: float = 1.0,
                 status_interval: float | None = 0.25,
                 can_filters: can.typechecking.CanFilters | None = None,
                 **kwargs: Any) -> None:
        import serial  # pyserial, a dependency of motorid

        if not channel:
            raise ValueError("an slcan adapter needs its serial port as the channel, for "
                             "example slcan:/dev/ttyACM0")
        channel = str(channel)
        if "@" in channel:
            channel, baud = channel.rsplit("@", 1)
            tty_baudrate = int(baud)
        if timing is None and bitrate is not None and int(bitrate) not in BITRATE_COMMANDS:
            raise SlcanOptionError(
                f"bitrate {bitrate} bit/s cannot be set on an slcan adapter; use one of "
                f"{', '.join(str(b) for b in sorted(BITRATE_COMMANDS))} (--bitrate)"
            )
        self.channel_info = f"slcan adapter on {channel}"
        self.port = channel
        self.bitrate = None if bitrate is None else int(bitrate)
        self.listen_only = bool(listen_only)
        self.answer_timeout = float(answer_timeout)
        self.status_interval = None if status_interval is None else float(status_interval)
        self._decoder = SlcanDecoder()
        self._decoder.set_filters(can_filters)
        self._write_lock = threading.Lock()
        self._status_asked: float | None = None  # when F was sent, while its answer is due
        self._status_refused = 0
        self._last_rx = time.monotonic()
        self._can_protocol = can.CanProtocol.CAN_20
        self.counters: dict[str, int] = self._decoder.counters
        """What the reader saw: ``frames``, ``filtered``, ``answers``, ``bel``, ``bad_lines``,
        ``garbage_bytes``, and ``status_polls`` / ``error_frames`` from the status flags."""
        self.counters.update(status_polls=0, error_frames=0)
        try:
            self._serial = serial.serial_for_url(channel, baudrate=tty_baudrate,
                                                 rtscts=rtscts, timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise SlcanError(
                f"cannot open serial port {channel} ({_one_line(exc)}); check that the "
                "adapter is plugged in and the port name (motorid ports lists them)"
            ) from None
        self._fd: int | None = getattr(self._serial, "fd", None)
        if self._fd is not None:
            os.set_blocking(self._fd, False)
        try:
            self._set_up(sleep_after_open, timing)
        except BaseException:
            self._serial.close()
            raise
        super().__init__(channel, can_filters=can_filters, **kwargs)

    # -- python-can hooks ----------------------------------------------------------------
    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        self._decoder.set_filters(filters)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        messages = self._decoder.messages
        if not messages:
            self._fill(timeout)
            if not messages:
                return None, True
        return messages.popleft(), True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Transmit ``msg`` (the adapter answers later; its answer is counted, not awaited).

        Raises
        ------
        can.CanOperationError
            The adapter is gone, or did not take the line within ``timeout`` seconds.
        """
        self._write(_encode(msg), timeout)

    def shutdown(self) -> None:
        """Close the CAN channel (``C``) and the port; may be called twice."""
        if self._is_shutdown:
            return
        super().shutdown()
        try:
            self._write(b"C\r", 0.1)
        except can.CanError:  # an adapter already gone
            pass
        self._serial.close()

    def fileno(self) -> int:
        if self._fd is None:
            raise NotImplementedError("this port has no file descriptor")
        return self._fd

    # -- reading -------------------------------------------------------------------------
    def _read(self, timeout: float | None) -> bytes:
        """What the port holds, waiting up to ``timeout`` s for the first byte (b"" if none)."""
        fd = self._fd
        try:
            if fd is None:  # a port without a file descriptor (Windows, some URLs)
                ser = self._serial
                ser.timeout = timeout
                return ser.read(max(1, ser.in_waiting))
            readable, _, _ = select.select([fd], [], [], timeout)
            if not readable:
                return b""
            data = os.read(fd, 65536)
        except (OSError, ValueError, TypeError) as exc:  # pyserial's errors are OSErrors
            raise self._gone(_one_line(exc)) from None
        if not data:
            raise self._gone("end of file")
        return data

    def _fill(self, timeout: float | None) -> None:
        """Read and decode until a frame is queued or ``timeout`` s have passed."""
        decoder = self._decoder
        deadline = Deadline(timeout)
        while True:
            wait = deadline.time_left(self.status_interval)
            data = self._read(wait)
            now = time.monotonic()
            if data:
                if decoder.feed(data, time.time()):
                    self._last_rx = now
                if decoder.answers:
                    self._take_answers()
                if decoder.messages:
                    return
            elif self.status_interval is not None:
                self._ask_status(now)
                if decoder.messages:
                    return
            if deadline.expired():
                return

    def _gone(self, reason: str) -> can.CanOperationError:
        return can.CanOperationError(
            f"the slcan adapter on {self.port} is gone ({reason}); check its USB cable"
        )

    # -- status flags --------------------------------------------------------------------
    def _ask_status(self, now: float) -> None:
        asked = self._status_asked
        if self._status_refused >= 2 or now - self._last_rx < self.status_interval:
            return
        if asked is not None and now - asked < 1.0:  # its answer is still due
            return
        self._status_asked = now
        self._last_rx = now  # the next request comes an interval later
        self.counters["status_polls"] += 1
        self._write(b"F\r", 0.1)

    def _take_answers(self) -> None:
        answers = self._decoder.answers
        while answers:
            answer = answers.popleft()
            if self._status_asked is None:
                continue  # a transmission's acknowledgement
            if answer[:1] == b"F":
                self._status_asked = None
                self._status_refused = 0
                try:
                    flags = int(answer[1:], 16)
                except ValueError:
                    continue
                frame = _error_frame(flags, time.time())
                if frame is not None:
                    self.counters["error_frames"] += 1
                    self._decoder.messages.append(frame)
            elif answer == b"\a":
                self._status_asked = None
                self._status_refused += 1  # F not supported (or a refused transmission)

    # -- writing and setting up ----------------------------------------------------------
    def _write(self, data: bytes, timeout: float | None) -> None:
        deadline = Deadline(timeout)
        view = memoryview(data)
        with self._write_lock:
            try:
                if self._fd is None:
                    self._serial.write_timeout = timeout
                    self._serial.write(data)
                    return
                while view:
                    try:
                        view = view[os.write(self._fd, view):]
                    except BlockingIOError:
                        pass
                    if view:
                        _, ready, _ = select.select([], [self._fd], [], deadline.time_left())
                        if not ready:
                            raise can.CanOperationError(
                                f"the slcan adapter on {self.port} took no bytes for "
                                f"{timeout:g} s; check that it is not stuck (replug it)")
            except can.CanError:
                raise
            except (OSError, ValueError, TypeError) as exc:
                raise self._gone(_one_line(exc)) from None

    def _answer(self, timeout: float) -> bytes | None:
        """The adapter's next answer within ``timeout`` s (frames read meanwhile are dropped)."""
        decoder = self._decoder
        deadline = Deadline(timeout)
        while not decoder.answers:
            if deadline.expired():
                return None
            decoder.feed(self._read(deadline.time_left()), time.time())
            decoder.messages.clear()
        return decoder.answers.popleft()

    def _command(self, command: str, what: str, fix: str) -> None:
        self._write(command.encode("ascii") + b"\r", self.answer_timeout)
        answer = self._answer(self.answer_timeout)
        if answer is None:
            raise SlcanError(f"the slcan adapter on {self.port} did not answer {command!r} "
                             f"({what}) within {self.answer_timeout:g} s; replug it")
        if answer == b"\a":
            raise SlcanError(f"the slcan adapter on {self.port} refused {command!r} ({what}); "
                             f"{fix}")

    def _set_up(self, sleep_after_open: float | None, timing: can.BitTiming | None) -> None:
        if sleep_after_open:
            time.sleep(float(sleep_after_open))
        self._probe(self.answer_timeout if sleep_after_open is not None else _OPEN_PROBE)
        replug = "unplug and replug the adapter, or choose another --bitrate"
        if timing is not None:
            timing = can.util.check_or_adjust_timing_clock(timing, valid_clocks=[8_000_000])
            self._command(f"s{timing.btr0:02X}{timing.btr1:02X}",
                          f"bit timing of {timing.bitrate} bit/s", replug)
            self.bitrate = timing.bitrate
        elif self.bitrate is not None:
            self._command(BITRATE_COMMANDS[self.bitrate], f"bitrate {self.bitrate} bit/s",
                          replug)
        self._command("L" if self.listen_only else "O", "open the CAN channel",
                      "set its bitrate (--bitrate), or replug it")
        self._decoder.reset()

    def _probe(self, within: float) -> None:
        """``C`` until the adapter answers (CR or BEL), then let late answers pass."""
        deadline = Deadline(within)
        while True:
            self._write(b"C\r", self.answer_timeout)
            if self._answer(deadline.time_left(_PROBE_EVERY)) is not None:
                break
            if deadline.expired():
                raise SlcanError(
                    f"{self.port} does not answer slcan commands (no CR or BEL to 'C' within "
                    f"{within:g} s): it is not an slcan adapter, or another program holds "
                    "it; check the port (motorid ports), and for a motorid board on a serial "
                    f"port use --port {self.port}"
                )
        quiet = Deadline(0.5)  # answers to repeated probes may still be on their way
        while not quiet.expired() and self._read(0.03):
            pass
        self._decoder.reset()


def _encode(msg: can.Message) -> bytes:
    """The slcan line that transmits ``msg``."""
    can_id, ext = msg.arbitration_id, msg.is_extended_id
    if msg.is_error_frame:
        raise ValueError("an slcan adapter cannot send error frames")
    if not 0 <= can_id <= (0x1FFFFFFF if ext else 0x7FF):
        raise ValueError(f"arbitration id 0x{can_id:X} does not fit a "
                         f"{'29' if ext else '11'}-bit identifier")
    ident = f"{can_id:08X}" if ext else f"{can_id:03X}"
    if msg.is_remote_frame:
        if not 0 <= msg.dlc <= 8:
            raise ValueError(f"a remote frame's DLC is 0..8, got {msg.dlc}")
        return f"{'R' if ext else 'r'}{ident}{msg.dlc}\r".encode("ascii")
    data = bytes(msg.data)
    if msg.is_fd:
        head = ("B" if ext else "b") if msg.bitrate_switch else ("D" if ext else "d")
        return f"{head}{ident}{len2dlc(len(data)):X}{data.hex().upper()}\r".encode("ascii")
    if len(data) > 8:
        raise ValueError(f"a classic CAN frame carries 0..8 bytes, got {len(data)}")
    return f"{'T' if ext else 't'}{ident}{len(data)}{data.hex().upper()}\r".encode("ascii")


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def create_bus(config: dict[str, Any]) -> can.BusABC:
    """The python-can bus ``config`` describes, with motorid's reader for ``slcan``.

    ``config`` is what :func:`can.util.load_config` returns (``interface``, ``channel``,
    ``bitrate``, interface options); its :data:`READER_OPTION` chooses the slcan reader.

    Raises
    ------
    SlcanOptionError
        An unknown :data:`READER_OPTION` (a ``ValueError`` too).
    """
    config = dict(config)
    reader = config.pop(READER_OPTION, "motorid")
    if reader not in READERS:
        raise SlcanOptionError(f"{READER_OPTION} must be one of {', '.join(READERS)}, got "
                               f"{reader!r}; fix it in CAN_CONFIG or the bus options")
    if config.get("interface") == "slcan" and reader == "motorid":
        config.pop("interface")
        return SlcanBus(**config)
    return can.Bus(**config)
