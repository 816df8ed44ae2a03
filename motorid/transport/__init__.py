"""Transports: where samples come from. A lazy registry keyed by scheme.

``create_transport("sim", config=...)``, ``create_transport("serial", port=..., baud=...)``,
``create_transport("can", channel=..., node=...)``. Backends are imported only when asked
for, so a missing optional package (for example a CAN interface's driver) only matters to
the user who chose that backend.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

from motorid.transport.base import (
    DeviceFault,
    DeviceInfo,
    DeviceNotFound,
    ExperimentRequest,
    ExperimentStats,
    HandshakeTimeout,
    LinkLost,
    ProtocolMismatch,
    SampleBlock,
    StallTimeout,
    Transport,
    TransportError,
    TrueModel,
    UnsupportedRequest,
)

__all__ = [
    "TRANSPORTS",
    "create_transport",
    "get_transport_class",
    "ports_table",
    "TrueModel",
    "DeviceFault",
    "DeviceInfo",
    "DeviceNotFound",
    "ExperimentRequest",
    "ExperimentStats",
    "HandshakeTimeout",
    "LinkLost",
    "ProtocolMismatch",
    "SampleBlock",
    "StallTimeout",
    "Transport",
    "TransportError",
    "UnsupportedRequest",
]

TRANSPORTS: dict[str, tuple[str, str]] = {
    "sim": ("motorid.transport.sim", "SimTransport"),
    "serial": ("motorid.transport.serial", "SerialTransport"),
    "can": ("motorid.transport.can", "CanTransport"),
}
"""Scheme → (module, class), imported on demand."""


def get_transport_class(scheme: str) -> type[Transport]:
    """The transport class registered for ``scheme``.

    Raises
    ------
    ValueError
        Unknown scheme; the message lists the known ones.
    """
    try:
        module, cls = TRANSPORTS[scheme]
    except KeyError:
        raise ValueError(
            f"unknown transport {scheme!r}; known: {', '.join(sorted(TRANSPORTS))}"
        ) from None
    return getattr(import_module(module), cls)


def create_transport(scheme: str, **options: Any) -> Transport:
    """Instantiate the transport for ``scheme`` with backend-specific keyword options."""
    return get_transport_class(scheme)(**options)


def ports_table() -> str:
    """A table of this machine's serial ports, marking the ones that look like an Arduino.

    Raises
    ------
    ImportError
        pyserial is not installed.
    """
    return import_module("motorid.transport.serial_ports").format_ports_table()
