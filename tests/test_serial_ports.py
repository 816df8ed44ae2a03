"""``motorid ports``: the table marks Arduino Unos and USB-serial adapters by USB id."""

from __future__ import annotations

import pytest
from serial.tools.list_ports_common import ListPortInfo

from motorid.transport.serial_ports import describe_usb_id, format_ports_table


def port(device: str, vid: int | None = None, pid: int | None = None,
         description: str = "n/a") -> ListPortInfo:
    info = ListPortInfo(device, skip_link_detection=True)
    info.vid, info.pid, info.description = vid, pid, description
    return info


@pytest.mark.parametrize(("vid", "pid"), [(0x2341, 0x0043), (0x2341, 0x0001), (0x2A03, 0x0043)])
def test_arduino_uno_ids_are_recognised(vid, pid):
    assert describe_usb_id(vid, pid) == "Arduino Uno"


@pytest.mark.parametrize(("vid", "pid", "chip"), [
    (0x1A86, 0x7523, "CH340"), (0x0403, 0x6001, "FT232R"), (0x10C4, 0xEA60, "CP210x"),
    (0x067B, 0x2303, "PL2303"),
])
def test_usb_serial_chips_are_recognised(vid, pid, chip):
    assert describe_usb_id(vid, pid).startswith("USB-serial adapter") and chip in \
        describe_usb_id(vid, pid)


def test_unknown_and_missing_ids_are_not_marked():
    assert describe_usb_id(0x1234, 0x5678) == ""
    assert describe_usb_id(None, None) == ""
    assert "not an Uno" in describe_usb_id(0x2341, 0x0042)  # a Mega 2560


def test_table_lists_every_port_and_suggests_the_uno():
    table = format_ports_table([
        port("/dev/ttyUSB0", 0x1A86, 0x7523, "USB2.0-Serial"),
        port("/dev/ttyS0"),
        port("/dev/ttyACM0", 0x2341, 0x0043, "Arduino Uno"),
    ])
    lines = table.splitlines()
    assert lines[0].split() == ["PORT", "USB", "ID", "LOOKS", "LIKE", "DESCRIPTION"]
    assert [line.split()[0] for line in lines[1:4]] == ["/dev/ttyACM0", "/dev/ttyS0",
                                                       "/dev/ttyUSB0"]
    assert "2341:0043  Arduino Uno" in lines[1]
    assert lines[2].split() == ["/dev/ttyS0", "-", "-"]
    assert "1A86:7523  USB-serial adapter (CH340" in lines[3]
    assert lines[-1] == "run on the Uno with: motorid run --port /dev/ttyACM0"


def test_no_ports_says_what_to_do():
    assert format_ports_table([]).startswith("no serial ports found; plug the board in")


def test_listing_this_machine_shows_each_of_its_ports():
    from serial.tools.list_ports import comports

    ports = sorted(p.device for p in comports())
    text = format_ports_table()
    if not ports:
        assert text.startswith("no serial ports found")
        return
    lines = text.splitlines()
    assert lines[0].split()[0] == "PORT"
    assert [line.split()[0] for line in lines[1:1 + len(ports)]] == ports
