"""A simulated motorid device that speaks the wire protocol, for tests and demos without hardware.

:class:`~motorid.emulator.device.EmulatedDevice` is the device as a state machine;
:mod:`motorid.emulator.serial_pty` serves it on a pseudo-terminal
(``motorid emulate --serial``), and the CAN node wraps the same class.
"""

from motorid.emulator.device import DeviceFaults, EmulatedDevice

__all__ = ["DeviceFaults", "EmulatedDevice"]
