"""Serial transport: the motorid protocol in COBS frames over a serial port.

``create_transport("serial", port="/dev/ttyACM0", baud=1_000_000)``. The port goes through
:func:`serial.serial_for_url`, so ``/dev/ttyACM0``, ``COM3``, ``socket://host:port`` and
``rfc2217://host:port`` all work, as does the pseudo-terminal of ``motorid emulate
--serial``. A reader thread feeds a :class:`~motorid.protocol.frames.StreamDecoder` and
queues decoded messages; the protocol itself lives in
:class:`~motorid.transport.device.DeviceProtocolTransport`.
"""

from __future__ import annotations

import errno
import queue
import threading

import serial

from motorid.interrupts import deferred
from motorid.protocol.frames import StreamDecoder, encode_message
from motorid.protocol.messages import (
    PROTOCOL_VERSION,
    PROTOCOL_VERSIONS,
    SAMPLES_HEADER_BYTES,
    ForeignInfo,
    Message,
    MessageType,
    ProtocolError,
    decode_device_message,
    row_bytes,
)
from motorid.transport.base import DeviceNotFound, ExperimentRequest, LinkLost, UnsupportedRequest
from motorid.transport.device import DeviceProtocolTransport, build_run

__all__ = ["SerialTransport", "DEFAULT_BAUD", "open_error_line"]

DEFAULT_BAUD = 1_000_000
"""Baud rate of the motorid firmware (115,200 is supported too)."""

_READ_CHUNK = 4096
_BUSY = {errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK}
_DENIED = {errno.EACCES, errno.EPERM}
_MISSING = {errno.ENOENT, errno.ENODEV, errno.ENXIO}


def open_error_line(port: str, err: BaseException) -> str:
    """One line saying why ``port`` could not be opened and what to do about it."""
    code = getattr(err, "errno", None)
    if code is None and err.args and isinstance(err.args[0], int):
        code = err.args[0]
    text = str(err)
    if code in _MISSING or "No such file" in text:
        return (f"serial port {port} does not exist; plug the board in and list the ports "
                "with `motorid ports`")
    if code in _DENIED or "ermission denied" in text:
        return (f"permission denied opening {port}; add your user to the dialout group "
                "(sudo usermod -aG dialout $USER, then log out and in)")
    if code in _BUSY or "exclusively lock" in text or "Access is denied" in text:
        return (f"serial port {port} is busy: another program (a serial monitor, another "
                "motorid) has it open; close that program and retry")
    return f"cannot open serial port {port}: {text}"


class SerialTransport(DeviceProtocolTransport):
    """A motorid device on a serial port (real board, simavr or the emulator's pty).

    Parameters
    ----------
    port : str
        Device path or pyserial URL.
    baud : int
        Baud rate, 8N1; default 1,000,000.
    handshake_timeout, ack_timeout, stall_timeout : float
        See :class:`~motorid.transport.device.DeviceProtocolTransport`.
    """

    scheme = "serial"

    def __init__(self, port: str, baud: int = DEFAULT_BAUD, handshake_timeout: float = 2.5,
                 ack_timeout: float = 1.0, stall_timeout: float = 1.0) -> None:
        super().__init__(handshake_timeout, ack_timeout, stall_timeout)
        if not port:
            raise ValueError("port is empty; give a device path such as /dev/ttyACM0 (see "
                             "`motorid ports`) or a URL such as socket://host:port")
        if int(baud) != baud or baud <= 0:
            raise ValueError(f"baud must be a positive integer such as 1000000 or 115200, "
                             f"got {baud!r}")
        self.port = str(port)
        self.baud = int(baud)
        self.decoder = StreamDecoder(versions=(2, 1))
        self.bad_messages = 0
        self._version: int | None = None
        self._serial: serial.SerialBase | None = None
        self._queue: queue.Queue[Message | ForeignInfo | BaseException] = queue.Queue()
        self._reader: threading.Thread | None = None
        self._stopping = threading.Event()

    # -- link hooks ----------------------------------------------------------------------
    def _link_name(self) -> str:
        return f"{self.port} at {self.baud} baud"

    def _no_answer_hint(self) -> str:
        return (f"check the cable, that the firmware uses {self.baud} baud (--baud), and that "
                "the board runs motorid firmware (make -C firmware flash)")

    def _connect(self) -> None:
        try:
            ser = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0.05,
                                        write_timeout=2.0, exclusive=True, do_not_open=True)
            ser.open()
        except (serial.SerialException, OSError) as err:
            raise DeviceNotFound(open_error_line(self.port, err)) from None
        except ValueError as err:
            raise DeviceNotFound(f"cannot open serial port {self.port}: {err}") from None
        self._version = None
        self.decoder.accept((2, 1))
        self.decoder.reset()
        try:
            ser.reset_input_buffer()
            # a lone delimiter ends any partial frame the device holds from an earlier host
            ser.write(b"\x00")
        except (serial.SerialException, OSError):
            pass
        self._serial = ser
        self._stopping.clear()
        self._reader = threading.Thread(target=self._read_loop, name=f"motorid-read {self.port}",
                                        daemon=True)
        with deferred():  # a signal must not leave the reader half started
            self._reader.start()

    def _disconnect(self) -> None:
        self._stopping.set()
        ser = self._serial
        if ser is not None:
            try:
                ser.cancel_read()
            except (AttributeError, NotImplementedError, serial.SerialException, OSError):
                pass
        if self._reader is not None and self._reader.is_alive() \
                and self._reader is not threading.current_thread():
            self._reader.join(timeout=1.0)
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass
        self._serial = None

    def _set_version(self, version: int) -> None:
        self._version = version
        self.decoder.accept(version)

    def _send_message(self, msg: Message, version: int) -> None:
        try:
            self._serial.write(encode_message(msg, version))
        except (serial.SerialException, OSError) as err:
            raise self._link_lost(err) from None

    def _recv_message(self, timeout: float) -> Message | ForeignInfo | None:
        try:
            item = self._queue.get(timeout=timeout) if timeout > 0 else self._queue.get_nowait()
        except queue.Empty:
            return None
        if isinstance(item, BaseException):
            raise item if isinstance(item, LinkLost) else self._link_lost(item)
        return item

    def _link_counters(self) -> dict[str, int]:
        counters = self.decoder.counters.to_dict()
        counters["bad_messages"] = self.bad_messages
        return counters

    # -- reader thread -------------------------------------------------------------------
    def _link_lost(self, err: BaseException) -> LinkLost:
        return LinkLost(f"lost the device on {self._link_name()} ({err}); check the cable and "
                        "the board's power, then run again")

    def _read_loop(self) -> None:
        ser, decoder, put = self._serial, self.decoder, self._queue.put
        assert ser is not None
        try:
            while not self._stopping.is_set():
                data = ser.read(min(ser.in_waiting or 1, _READ_CHUNK))
                if not data:
                    continue
                version = self._version
                if version is not None:
                    tagged = [(version, p) for p in decoder.feed(data)]
                else:
                    tagged = decoder.feed_versioned(data)
                for framing, payload in tagged:
                    if (payload[0] == MessageType.INFO and len(payload) > 1
                            and payload[1] in PROTOCOL_VERSIONS and payload[1] != framing):
                        self.bad_messages += 1  # an INFO must come in its own framing
                        continue
                    try:
                        msg = decode_device_message(payload, framing)
                    except ProtocolError:
                        foreign = ForeignInfo.from_payload(payload)
                        if foreign is None:
                            self.bad_messages += 1
                        else:
                            put(foreign)
                        continue
                    self._observe(msg)
                    put(msg)
        except (serial.SerialException, OSError, TypeError) as err:
            # TypeError: pyserial reading a descriptor closed under it
            if not self._stopping.is_set():
                put(self._link_lost(err))

    # -- requests ------------------------------------------------------------------------
    def check_request(self, request: ExperimentRequest) -> None:
        """Also refuse an experiment whose sample stream would not fit the baud rate."""
        super().check_request(request)
        version = self.protocol_version or PROTOCOL_VERSION
        run = build_run(request, self.info, version)
        body = 1 + SAMPLES_HEADER_BYTES[version] + row_bytes(run.channels) * run.block_size + 2
        frame_bytes = body + 1 + body // 254 + 1  # type, header, rows, CRC; COBS codes, 0x00
        bits_per_s = 10 * frame_bytes * (1.0 / (run.sample_period_us / 1e6)) / run.block_size
        if bits_per_s > 0.9 * self.baud:
            raise UnsupportedRequest(
                f"experiment {request.experiment_id} streams {bits_per_s / 1000:.0f} kbit/s, "
                f"more than {self.port} carries at {self.baud} baud; use --baud 1000000 or a "
                "longer sample period"
            )
