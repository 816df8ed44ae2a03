"""``motorid ports``: the serial ports of this machine, marking those that look like an Uno.

Ports come from pyserial's :func:`serial.tools.list_ports.comports`; a port is recognised
by its USB vendor and product id (:data:`KNOWN_USB_IDS`).
"""

from __future__ import annotations

from collections.abc import Iterable

from serial.tools import list_ports
from serial.tools.list_ports_common import ListPortInfo

__all__ = ["KNOWN_USB_IDS", "ARDUINO_UNO_IDS", "describe_usb_id", "format_ports_table"]

ARDUINO_UNO_IDS: frozenset[tuple[int, int]] = frozenset({
    (0x2341, 0x0043),  # Arduino Uno R3 (ATmega16U2)
    (0x2341, 0x0001),  # Arduino Uno (ATmega8U2)
    (0x2A03, 0x0043),  # Arduino Uno R3 sold under arduino.org
})
"""USB ids of genuine Arduino Uno boards."""

KNOWN_USB_IDS: dict[tuple[int, int], str] = {
    **{ids: "Arduino Uno" for ids in ARDUINO_UNO_IDS},
    (0x1A86, 0x7523): "USB-serial adapter (CH340, common on Uno clones)",
    (0x1A86, 0x55D4): "USB-serial adapter (CH9102)",
    (0x0403, 0x6001): "USB-serial adapter (FTDI FT232R)",
    (0x0403, 0x6015): "USB-serial adapter (FTDI FT231X)",
    (0x0403, 0x6014): "USB-serial adapter (FTDI FT232H)",
    (0x10C4, 0xEA60): "USB-serial adapter (Silicon Labs CP210x)",
    (0x067B, 0x2303): "USB-serial adapter (Prolific PL2303)",
}
"""USB (vendor, product) ids motorid recognises, and what they are."""


def describe_usb_id(vid: int | None, pid: int | None) -> str:
    """What a USB serial device with these ids looks like (empty when unknown)."""
    if vid is None or pid is None:
        return ""
    known = KNOWN_USB_IDS.get((vid, pid))
    if known:
        return known
    if vid in (0x2341, 0x2A03):
        return "Arduino board (not an Uno: check the firmware supports it)"
    return ""


def format_ports_table(ports: Iterable[ListPortInfo] | None = None) -> str:
    """A plain-text table of serial ports: path, USB id, what it looks like, description.

    Parameters
    ----------
    ports : iterable of ListPortInfo, optional
        Ports to list; default every port pyserial finds.
    """
    found = sorted(list_ports.comports() if ports is None else ports,
                   key=lambda p: p.device)
    if not found:
        return ("no serial ports found; plug the board in (a Uno appears as /dev/ttyACM0 on "
                "Linux, /dev/cu.usbmodem* on macOS, COMn on Windows)")
    rows = [("PORT", "USB ID", "LOOKS LIKE", "DESCRIPTION")]
    for p in found:
        usb = f"{p.vid:04X}:{p.pid:04X}" if p.vid is not None and p.pid is not None else "-"
        desc = p.description if p.description and p.description != "n/a" else ""
        rows.append((p.device, usb, describe_usb_id(p.vid, p.pid) or "-", desc))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = ["  ".join([r[0].ljust(widths[0]), r[1].ljust(widths[1]), r[2].ljust(widths[2]),
                        r[3]]).rstrip() for r in rows]
    unos = [p.device for p in found if (p.vid, p.pid) in ARDUINO_UNO_IDS]
    if unos:
        lines.append(f"\nrun on the Uno with: motorid run --port {unos[0]}")
    return "\n".join(lines)
