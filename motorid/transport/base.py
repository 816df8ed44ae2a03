"""The one interface every transport implements: sim, serial, CAN.

A transport opens a device, tells what it is (:class:`DeviceInfo`), runs one experiment at a
time yielding :class:`SampleBlock` s in SI units with the device's own clock, and zeroes the
motor output on every way out. The runner, the sinks and the CLI use only this module and
:func:`motorid.transport.create_transport`; they never import a backend.

Exceptions
----------
All transport failures derive from :class:`TransportError`; ``str(error)`` is one line a
user can act on (it names the port, the experiment, the sample, what to check).

- :class:`DeviceNotFound` — the port, interface or channel does not exist or cannot be opened.
- :class:`HandshakeTimeout` — the device did not answer HELLO.
- :class:`ProtocolMismatch` — the device speaks another protocol version.
- :class:`UnsupportedRequest` — the device cannot run this experiment (period, excitation, limit).
- :class:`DeviceFault` — the device reported FAULT and zeroed its output.
- :class:`LinkLost` — the device disappeared (cable pulled, process killed, bus-off).
- :class:`StallTimeout` — the device is there but stopped sending samples.
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import numpy as np

from motorid.motor import DCMotor
from motorid.signals import Excitation

__all__ = [
    "DeviceInfo",
    "TrueModel",
    "ExperimentRequest",
    "SampleBlock",
    "ExperimentStats",
    "Transport",
    "TransportError",
    "DeviceNotFound",
    "HandshakeTimeout",
    "ProtocolMismatch",
    "UnsupportedRequest",
    "DeviceFault",
    "LinkLost",
    "StallTimeout",
]


class TransportError(RuntimeError):
    """Base of every transport failure; its message is one actionable line."""


class DeviceNotFound(TransportError):
    """The port, interface or channel does not exist or cannot be opened."""


class HandshakeTimeout(TransportError):
    """The device did not answer the handshake in time."""


class ProtocolMismatch(TransportError):
    """The device speaks another protocol version."""


class UnsupportedRequest(TransportError):
    """The device cannot run the requested experiment."""


class DeviceFault(TransportError):
    """The device reported a fault and zeroed its output."""


class LinkLost(TransportError):
    """The device disappeared mid-session."""


class StallTimeout(TransportError):
    """The device stopped sending samples."""


@dataclass(frozen=True)
class DeviceInfo:
    """What a transport learnt about its device, recorded in ``session.json``.

    Times in seconds, voltages in volts. Fields a backend cannot know are ``None``.
    """

    transport: str
    name: str
    min_sample_period: float
    max_sample_period: float
    max_block: int = 32
    protocol_version: int | None = None
    firmware_version: str | None = None
    clock_hz: int | None = None
    encoder_cpr: int | None = None
    pwm_max: int | None = None
    supply_voltage: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return asdict(self)


@dataclass(frozen=True)
class TrueModel:
    """What a simulated device knows of itself: the exact model of what it measures.

    ``theta, na, nb, nk`` in motorid's ARX convention at one sample period; ``motor`` the
    continuous physics behind it (its step response joins the comparison), when known.
    A real device has none (:meth:`Transport.true_model` returns ``None``).
    """

    theta: np.ndarray
    na: int
    nb: int
    nk: int
    motor: DCMotor | None = None

    @property
    def orders(self) -> tuple[int, int, int]:
        """``(na, nb, nk)``."""
        return (self.na, self.nb, self.nk)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (written into ``session.json``)."""
        return {"theta": np.asarray(self.theta, dtype=float).tolist(), "na": self.na,
                "nb": self.nb, "nk": self.nk,
                "motor": None if self.motor is None else self.motor.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrueModel:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        ValueError
            A field is missing or not of the right kind.
        """
        try:
            motor = DCMotor(**d["motor"]) if d.get("motor") else None
            return cls(np.asarray(d["theta"], dtype=float), int(d["na"]), int(d["nb"]),
                       int(d["nk"]), motor)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"not a true model record: {e}") from None


@dataclass(frozen=True)
class ExperimentRequest:
    """One experiment to run: what the runner asks of a transport.

    ``block_size`` 0 lets the transport choose the samples per block.
    """

    experiment_id: int
    sample_period: float
    n_samples: int
    excitation: Excitation
    voltage_limit: float
    block_size: int = 0

    def __post_init__(self) -> None:
        if not self.sample_period > 0:
            raise ValueError(f"sample_period must be > 0 s, got {self.sample_period!r}")
        if int(self.n_samples) != self.n_samples or self.n_samples < 1:
            raise ValueError(f"n_samples must be a positive integer, got {self.n_samples!r}")
        if not self.voltage_limit > 0:
            raise ValueError(f"voltage_limit must be > 0 V, got {self.voltage_limit!r}")
        if self.excitation.peak > self.voltage_limit + 1e-12:
            raise ValueError(
                f"excitation peak {self.excitation.peak:g} V is above the voltage limit "
                f"{self.voltage_limit:g} V; lower the amplitude or raise voltage_limit"
            )


@dataclass(frozen=True, eq=False)
class SampleBlock:
    """Consecutive samples ``k0 .. k0 + len − 1`` of one experiment, in SI units.

    ``t`` is the device clock (s since the device's epoch, unwrapped), ``u`` the applied
    input (V), ``y`` the measured speed (rad/s). ``seq`` numbers the blocks of the
    experiment from 0 as the device sent them.
    """

    experiment_id: int
    seq: int
    k0: int
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray

    def __len__(self) -> int:
        return len(self.u)


@dataclass
class ExperimentStats:
    """Counts for one experiment; gaps are counted here and never hidden.

    ``gaps`` counts places where samples are missing; ``missing_samples`` how many.
    ``link`` holds backend counters (CRC errors, COBS errors, garbage bytes, bad frames...).
    """

    experiment_id: int
    n_expected: int
    n_received: int = 0
    n_blocks: int = 0
    gaps: int = 0
    missing_samples: int = 0
    duplicate_samples: int = 0
    overruns: int = 0
    tx_dropped: int = 0
    done_reason: str | None = None
    link: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return asdict(self)


class Transport(ABC):
    """Base class: public methods own validation, gap counting and safety; backends fill hooks.

    A backend implements :meth:`_open`, :meth:`_run`, :meth:`_zero_output` and :meth:`_close`.
    Use it as a context manager: leaving the ``with`` block always zeroes the output and
    closes the device, and :meth:`close` may be called any number of times.
    """

    scheme: ClassVar[str] = ""

    def __init__(self) -> None:
        self._info: DeviceInfo | None = None
        self._closed = False
        self.last_stats: ExperimentStats | None = None

    # -- hooks -------------------------------------------------------------------------
    @abstractmethod
    def _open(self) -> DeviceInfo:
        """Open the device and return what it is."""

    @abstractmethod
    def _run(self, request: ExperimentRequest, stats: ExperimentStats) -> Iterator[SampleBlock]:
        """Run one experiment, yielding blocks; update ``stats`` backend counters."""

    @abstractmethod
    def _zero_output(self) -> None:
        """Set the motor voltage to zero now (must not raise if the link is gone)."""

    @abstractmethod
    def _close(self) -> None:
        """Release the device."""

    # -- public API --------------------------------------------------------------------
    @property
    def info(self) -> DeviceInfo:
        """Device information; :meth:`open` first."""
        if self._info is None:
            raise TransportError("transport is not open; call open() or use it in a with block")
        return self._info

    def open(self) -> DeviceInfo:
        """Open the device (idempotent) and return its :class:`DeviceInfo`."""
        if self._info is None:
            self._info = self._open()
        return self._info

    def check_request(self, request: ExperimentRequest) -> None:
        """Raise :class:`UnsupportedRequest` when the device cannot run ``request``."""
        info = self.info
        if not (info.min_sample_period - 1e-12 <= request.sample_period
                <= info.max_sample_period + 1e-12):
            raise UnsupportedRequest(
                f"sample period {request.sample_period:g} s is outside what {info.name} "
                f"supports ({info.min_sample_period:g} to {info.max_sample_period:g} s)"
            )
        if info.supply_voltage is not None and request.voltage_limit > info.supply_voltage:
            raise UnsupportedRequest(
                f"voltage limit {request.voltage_limit:g} V is above the supply of "
                f"{info.name} ({info.supply_voltage:g} V)"
            )

    def run(self, request: ExperimentRequest) -> Iterator[SampleBlock]:
        """Run one experiment and yield its sample blocks in order.

        Gaps (samples the device sent that never arrived) are counted in
        :attr:`last_stats`, which is valid even when the run raises.
        """
        self.check_request(request)
        stats = ExperimentStats(request.experiment_id, request.n_samples)
        self.last_stats = stats
        expected_k = 0
        for block in self._run(request, stats):
            n = len(block)
            if block.k0 > expected_k:
                stats.gaps += 1
                stats.missing_samples += block.k0 - expected_k
            elif block.k0 < expected_k:
                stats.duplicate_samples += expected_k - block.k0
                keep = block.k0 + n - expected_k
                if keep <= 0:
                    continue
                block = SampleBlock(block.experiment_id, block.seq, expected_k,
                                    block.t[-keep:], block.u[-keep:], block.y[-keep:])
                n = keep
            stats.n_received += n
            stats.n_blocks += 1
            expected_k = block.k0 + n
            yield block
        if expected_k < request.n_samples and stats.done_reason in (None, "complete"):
            stats.gaps += 1
            stats.missing_samples += request.n_samples - expected_k

    def true_model(self, sample_period: float) -> TrueModel | None:
        """The exact model of what the device measures at ``sample_period``, if it knows it.

        Only a simulated device does; the default is ``None``.
        """
        return None

    def zero_output(self) -> None:
        """Set the motor voltage to zero (safe to call at any time)."""
        if self._info is not None and not self._closed:
            self._zero_output()

    def close(self) -> None:
        """Zero the output and release the device; may be called twice."""
        if self._closed:
            return
        try:
            self.zero_output()
        finally:
            self._closed = True
            self._close()

    def __enter__(self) -> Transport:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_info", None) is not None and not getattr(self, "_closed", True):
            warnings.warn(f"{type(self).__name__} was not closed; the motor output may be "
                          "left on", ResourceWarning, stacklevel=2)
