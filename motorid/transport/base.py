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
- :class:`UnsupportedRequest` — the device cannot run this experiment (period, excitation,
  limit, a capability it lacks: the current channel, continuous, streamed or closed loop).
- :class:`DeviceFault` — the device reported FAULT and zeroed its output.
- :class:`LinkLost` — the device disappeared (cable pulled, process killed, bus-off).
- :class:`StallTimeout` — the device is there but stopped sending samples.
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field, replace
from typing import Any, ClassVar

import numpy as np

from motorid.motor import DCMotor
from motorid.rig import CurrentSensor
from motorid.signals import Excitation
from motorid.speed_loop import SpeedLoopGains

__all__ = [
    "CAPABILITIES",
    "MODES",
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


CAPABILITIES = ("current", "stream", "closed_loop", "continuous")
"""What a device may offer beyond a fixed-length open-loop experiment (protocol v2's
INFO capabilities): a current channel, host-streamed setpoints, the PI speed loop, and
experiments without a fixed length."""

MODES = ("open_loop", "closed_loop")
"""``ExperimentRequest.mode``: the excitation drives the voltage, or the speed setpoint."""


@dataclass(frozen=True)
class DeviceInfo:
    """What a transport learnt about its device, recorded in ``session.json``.

    Times in seconds, voltages in volts. Fields a backend cannot know are ``None``.
    ``capabilities`` holds names from :data:`CAPABILITIES` (a protocol-v1 device has none);
    ``current_sensor`` is the current channel's calibration (``None`` without one, and for a
    simulated rig that reports the exact current); ``setpoint_buffer`` the setpoints the
    device holds ahead in a streamed experiment.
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
    capabilities: frozenset[str] = frozenset()
    setpoint_buffer: int = 0
    current_sensor: CurrentSensor | None = None

    def __post_init__(self) -> None:
        unknown = set(self.capabilities) - set(CAPABILITIES)
        if unknown:
            raise ValueError(f"unknown capabilities {sorted(unknown)}; known: "
                             f"{', '.join(CAPABILITIES)}")
        object.__setattr__(self, "capabilities", frozenset(self.capabilities))

    def supports(self, capability: str) -> bool:
        """Whether the device offers ``capability`` (one of :data:`CAPABILITIES`)."""
        return capability in self.capabilities

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (with the current sensor's calibration, when there is one)."""
        d = asdict(self)
        d["capabilities"] = sorted(self.capabilities)
        return d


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

    Parameters
    ----------
    experiment_id : int
    sample_period : float
        s.
    n_samples : int or None
        Samples in the experiment; ``None`` runs continuously until the consumer stops
        iterating over :meth:`Transport.run` (needs the ``continuous`` capability).
    excitation : Excitation or None
        What the device generates: volts in open loop, the speed setpoint in rad/s in closed
        loop. ``None`` with ``source``.
    voltage_limit : float
        V; every applied voltage is clamped to ±this.
    block_size : int
        Samples per block; 0 lets the transport choose.
    current : bool
        Record the motor current (``SampleBlock.i``; needs ``current``).
    mode : {"open_loop", "closed_loop"}
        ``closed_loop`` runs the device's PI speed loop with ``controller`` (needs
        ``closed_loop``); the blocks then carry the setpoint (``SampleBlock.r``).
    controller : SpeedLoopGains, optional
        The loop's integer gains and runaway detection (sent as CONTROL before RUN).
    repeat : int
        The excitation restarts every ``repeat`` samples counted from its delay (0: never).
    source : iterable, optional
        Host-streamed values (needs ``stream``): an iterable of numbers or of 1-D arrays,
        volts in open loop and rad/s in closed loop, for consecutive samples from the first
        streamed one (the transport starts a streamed experiment with 250 ms at zero,
        so that the first values arrive before they are due). When it is exhausted the
        samples after it are underruns.
    underrun_voltage : float
        What a streamed sample whose value has not arrived applies, V (the loop is bypassed).
    """

    experiment_id: int
    sample_period: float
    n_samples: int | None
    excitation: Excitation | None
    voltage_limit: float
    block_size: int = 0
    current: bool = False
    mode: str = "open_loop"
    controller: SpeedLoopGains | None = None
    repeat: int = 0
    source: Iterable[Any] | None = field(default=None, compare=False)
    underrun_voltage: float = 0.0

    def __post_init__(self) -> None:
        if not self.sample_period > 0:
            raise ValueError(f"sample_period must be > 0 s, got {self.sample_period!r}")
        if self.n_samples is not None and (int(self.n_samples) != self.n_samples
                                           or self.n_samples < 1):
            raise ValueError(f"n_samples must be a positive integer or None (continuous), "
                             f"got {self.n_samples!r}")
        if not self.voltage_limit > 0:
            raise ValueError(f"voltage_limit must be > 0 V, got {self.voltage_limit!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.closed_loop and self.controller is None:
            raise ValueError("a closed-loop experiment needs a controller (SpeedLoopGains)")
        if not self.closed_loop and self.controller is not None:
            raise ValueError("a controller is for mode='closed_loop'; this is open loop")
        if (self.excitation is None) == (self.source is None):
            raise ValueError("give either an excitation (the device generates it) or a "
                             "source (the host streams it), not both or neither")
        if self.source is not None and not hasattr(self.source, "__iter__"):
            raise ValueError(f"source must be an iterable of values, got {self.source!r}")
        if int(self.repeat) != self.repeat or self.repeat < 0:
            raise ValueError(f"repeat must be an integer ≥ 0 samples, got {self.repeat!r}")
        if self.repeat and self.source is not None:
            raise ValueError("repeat is for a device-generated excitation, not a source")
        if abs(self.underrun_voltage) > self.voltage_limit + 1e-12:
            raise ValueError(f"underrun_voltage {self.underrun_voltage:g} V is beyond the "
                             f"voltage limit {self.voltage_limit:g} V")
        if (not self.closed_loop and self.excitation is not None
                and self.excitation.peak > self.voltage_limit + 1e-12):
            raise ValueError(
                f"excitation peak {self.excitation.peak:g} V is above the voltage limit "
                f"{self.voltage_limit:g} V; lower the amplitude or raise voltage_limit"
            )

    @property
    def continuous(self) -> bool:
        """Whether the experiment has no fixed length."""
        return self.n_samples is None

    @property
    def closed_loop(self) -> bool:
        """Whether the device's speed loop runs."""
        return self.mode == "closed_loop"

    @property
    def streamed(self) -> bool:
        """Whether the host streams the values."""
        return self.source is not None

    def needs(self) -> dict[str, str]:
        """The capabilities this request needs, each with what in it needs that one."""
        out = {}
        if self.current:
            out["current"] = "the current channel"
        if self.continuous:
            out["continuous"] = "a continuous experiment"
        if self.streamed:
            out["stream"] = "host-streamed setpoints"
        if self.closed_loop:
            out["closed_loop"] = "closed-loop speed control"
        return out


@dataclass(frozen=True, eq=False)
class SampleBlock:
    """Consecutive samples ``k0 .. k0 + len − 1`` of one experiment, in SI units.

    ``t`` is the device clock (s since the device's epoch, unwrapped), ``u`` the applied
    input (V), ``y`` the measured speed (rad/s), ``i`` the motor current (A) when the
    experiment records it, ``r`` the speed loop's setpoint (rad/s) in closed loop, each
    ``None`` otherwise. ``seq`` numbers the blocks of the experiment from 0 as the device
    sent them; ``underruns`` counts the experiment's streamed samples, up to the end of
    this block, that ran without their value.
    """

    experiment_id: int
    seq: int
    k0: int
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    i: np.ndarray | None = None
    r: np.ndarray | None = None
    underruns: int = 0

    def __len__(self) -> int:
        return len(self.u)

    def tail(self, keep: int) -> SampleBlock:
        """The last ``keep`` samples of this block."""
        cut = len(self) - keep
        return replace(self, k0=self.k0 + cut, t=self.t[cut:], u=self.u[cut:], y=self.y[cut:],
                       i=None if self.i is None else self.i[cut:],
                       r=None if self.r is None else self.r[cut:])


@dataclass
class ExperimentStats:
    """Counts for one experiment; gaps are counted here and never hidden.

    ``gaps`` counts places where samples are missing; ``missing_samples`` how many.
    ``n_expected`` is ``None`` for a continuous experiment. The device's own counters:
    ``overruns``, ``tx_dropped``, ``rx_overflows`` (UART receive overflows),
    ``quadrature_errors`` (illegal encoder transitions) and ``underruns`` (streamed samples
    that ran without their value); ``None`` where the device does not report one (a
    protocol-v1 device has no ``rx_overflows``, ``quadrature_errors``, ``underruns``).
    ``link`` holds backend counters (CRC errors, COBS errors, garbage bytes, bad frames...).
    """

    experiment_id: int
    n_expected: int | None
    n_received: int = 0
    n_blocks: int = 0
    gaps: int = 0
    missing_samples: int = 0
    duplicate_samples: int = 0
    overruns: int = 0
    tx_dropped: int = 0
    rx_overflows: int | None = 0
    quadrature_errors: int | None = 0
    underruns: int | None = 0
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

    def _capability_hint(self, missing: list[str]) -> str:
        """What to do when the device lacks ``missing`` capabilities (one clause)."""
        return "use a device that offers them"

    def check_request(self, request: ExperimentRequest) -> None:
        """Raise :class:`UnsupportedRequest` when the device cannot run ``request``."""
        info = self.info
        needs = request.needs()
        missing = [c for c in needs if not info.supports(c)]
        if missing:
            what = ", ".join(needs[c] for c in missing)
            raise UnsupportedRequest(
                f"experiment {request.experiment_id} needs {what}, which {info.name} does "
                f"not offer; {self._capability_hint(missing)}"
            )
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
        :attr:`last_stats`, which is valid even when the run raises. A continuous experiment
        ends when the consumer stops iterating (``break``, or ``close()`` on the
        generator): the device is stopped and its counts collected before that returns.
        """
        self.check_request(request)
        stats = ExperimentStats(request.experiment_id, request.n_samples)
        self.last_stats = stats
        expected_k = 0
        blocks = self._run(request, stats)
        try:
            for block in blocks:
                n = len(block)
                if block.k0 > expected_k:
                    stats.gaps += 1
                    stats.missing_samples += block.k0 - expected_k
                elif block.k0 < expected_k:
                    stats.duplicate_samples += expected_k - block.k0
                    keep = block.k0 + n - expected_k
                    if keep <= 0:
                        continue
                    block = block.tail(keep)
                    n = keep
                stats.n_received += n
                stats.n_blocks += 1
                expected_k = block.k0 + n
                yield block
        finally:
            # a consumer that stops iterating closes this generator: the backend's run ends
            # now (it stops the device and collects its counts), not when garbage collected
            blocks.close()
        if (request.n_samples is not None and expected_k < request.n_samples
                and stats.done_reason in (None, "complete")):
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
