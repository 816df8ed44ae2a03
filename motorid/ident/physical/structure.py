"""Model structures of the physical estimator: which parameters, their units, the equations.

Two structures:

``"motor"`` — a brushed DC motor driven by a voltage, state ``x = [i, ω]``::

    u_eff = dz(u, u_dz) = sgn(u) · max(|u| − u_dz, 0)
    L di/dt = u_eff − R i − K ω
    J dω/dt = K i − b_d ω − Fc_d · d − τ0          moving, d = sgn ω
    ω = 0 while −Fc₋ ≤ K i − τ0 ≤ Fc₊               stuck (stiction = Coulomb level)

``"mechanical"`` — a mass or inertia driven by a known force or torque ``g·u`` (the input
gain ``g`` is given, e.g. a drive's current loop times the motor constant), state ``x = [v]``::

    M dv/dt = g·u_eff − Fv_d v − Fc_d · d − offset  moving
    v = 0 while −Fc₋ ≤ g·u_eff − offset ≤ Fc₊        stuck

Friction is ``"none"`` (the linear model), ``"coulomb"`` (one Coulomb level and one viscous
coefficient for both directions) or ``"asymmetric"`` (``Fc_pos, Fc_neg, b_pos, b_neg``: each
direction its own). A constant offset (``tau0`` / ``offset``) is available with ``"none"``
and ``"coulomb"``; with ``"asymmetric"`` it is not separately identifiable (a shift of the
offset is a shift of ``Fc_pos`` against ``Fc_neg``), so it is part of those two.

The units are SI; in the motor ``K`` is both the back-EMF constant (V·s/rad) and the torque
constant (N·m/A), which are the same number in SI units (see docs/identification.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["Structure", "ParameterInfo", "PARAMETER_INFO", "FRICTIONS", "MEASUREMENTS",
           "dead_zone"]

FRICTIONS = ("none", "coulomb", "asymmetric")
"""Friction models: linear only, one Coulomb level for both directions, one per direction."""

MEASUREMENTS = ("speed", "mean_speed")
"""``"speed"``: ω at the sample instant; ``"mean_speed"``: the mean over the period that
ends at the sample instant (an encoder's count difference)."""


@dataclass(frozen=True)
class ParameterInfo:
    """Name, unit and meaning of one physical parameter."""

    name: str
    symbol: str
    unit: str
    description: str
    sign: str = "positive"
    """``"positive"`` (> 0), ``"nonnegative"`` (≥ 0) or ``"any"``."""


def _info(name, symbol, unit, description, sign="positive"):
    return ParameterInfo(name, symbol, unit, description, sign)


_ROTARY = {
    "R": _info("R", "R", "Ω", "armature resistance"),
    "L": _info("L", "L", "H", "armature inductance"),
    "K": _info("K", "K", "V·s/rad", "motor constant (back-EMF V·s/rad = torque N·m/A)"),
    "J": _info("J", "J", "kg·m²", "inertia of rotor and load"),
    "b": _info("b", "b", "N·m·s/rad", "viscous friction", "nonnegative"),
    "b_pos": _info("b_pos", "b₊", "N·m·s/rad", "viscous friction, positive speed",
                   "nonnegative"),
    "b_neg": _info("b_neg", "b₋", "N·m·s/rad", "viscous friction, negative speed",
                   "nonnegative"),
    "Fc": _info("Fc", "Fc", "N·m", "Coulomb friction (and stiction)", "nonnegative"),
    "Fc_pos": _info("Fc_pos", "Fc₊", "N·m", "Coulomb friction, positive speed", "nonnegative"),
    "Fc_neg": _info("Fc_neg", "Fc₋", "N·m", "Coulomb friction, negative speed", "nonnegative"),
    "tau0": _info("tau0", "τ0", "N·m", "constant torque offset", "any"),
    "u_dz": _info("u_dz", "u_dz", "V", "driver dead zone", "nonnegative"),
}

_MECHANICAL = {
    "linear": {"M": ("kg", "moving mass"), "Fv": ("N·s/m", "viscous friction"),
               "Fc": ("N", "Coulomb friction (and stiction)"), "offset": ("N", "constant force "
                                                                          "offset")},
    "rotary": {"M": ("kg·m²", "inertia"), "Fv": ("N·m·s/rad", "viscous friction"),
               "Fc": ("N·m", "Coulomb friction (and stiction)"),
               "offset": ("N·m", "constant torque offset")},
}


def _mechanical_info(motion: str) -> dict[str, ParameterInfo]:
    units = _MECHANICAL[motion]
    out = {"M": _info("M", "M", *units["M"])}
    for base in ("Fv", "Fc"):
        unit, desc = units[base]
        out[base] = _info(base, base, unit, desc, "nonnegative")
        out[f"{base}_pos"] = _info(f"{base}_pos", f"{base}₊", unit, f"{desc}, positive speed",
                                   "nonnegative")
        out[f"{base}_neg"] = _info(f"{base}_neg", f"{base}₋", unit, f"{desc}, negative speed",
                                   "nonnegative")
    out["offset"] = _info("offset", "offset", *units["offset"], "any")
    out["u_dz"] = _info("u_dz", "u_dz", "input units", "input dead zone", "nonnegative")
    return out


PARAMETER_INFO = _ROTARY
"""Parameters of the motor structure, by name."""


def dead_zone(u: np.ndarray, u_dz: float) -> tuple[np.ndarray, np.ndarray]:
    """``dz(u, u_dz) = sgn(u) · max(|u| − u_dz, 0)`` and its derivative by ``u_dz``."""
    u = np.asarray(u, dtype=float)
    if u_dz == 0.0:
        return u, -np.sign(u)
    outside = np.abs(u) > u_dz
    s = np.sign(u)
    return np.where(outside, u - s * u_dz, 0.0), np.where(outside, -s, 0.0)


@dataclass(frozen=True)
class Structure:
    """What the physical model contains and what was measured.

    Parameters
    ----------
    kind : {"motor", "mechanical"}
        The DC motor from voltage, or a mechanical system from a known force or torque.
    friction : {"none", "coulomb", "asymmetric"}
        See :data:`FRICTIONS`.
    deadzone : bool
        Estimate an input dead zone ``u_dz``.
    offset : bool
        Estimate a constant torque (force) offset; not with ``friction="asymmetric"``.
    measurement : {"speed", "mean_speed"}
        What the speed samples are (see :data:`MEASUREMENTS`).
    input_gain : float, optional
        ``"mechanical"``: the known gain ``g`` from input to force or torque (required).
    motion : {"rotary", "linear"}
        ``"mechanical"``: units of the parameters (kg, N, m/s for linear motion).
    substeps : int
        Integration steps per sample period where friction switches (the linear dynamics
        between switches are discretised exactly over the whole period).

    Examples
    --------
    >>> Structure("motor", friction="coulomb", deadzone=True).parameters
    ('R', 'L', 'K', 'J', 'b', 'Fc', 'u_dz')
    >>> Structure("mechanical", friction="asymmetric", input_gain=35.15, motion="linear").parameters
    ('M', 'Fv_pos', 'Fv_neg', 'Fc_pos', 'Fc_neg')
    """

    kind: str = "motor"
    friction: str = "none"
    deadzone: bool = False
    offset: bool = False
    measurement: str = "speed"
    input_gain: float | None = None
    motion: str = "rotary"
    substeps: int = 20

    def __post_init__(self) -> None:
        if self.kind not in ("motor", "mechanical"):
            raise ValueError(f"structure kind must be 'motor' or 'mechanical', got {self.kind!r}")
        if self.friction not in FRICTIONS:
            raise ValueError(f"friction must be one of {', '.join(FRICTIONS)}, got "
                             f"{self.friction!r}")
        if self.measurement not in MEASUREMENTS:
            raise ValueError(f"measurement must be one of {', '.join(MEASUREMENTS)}, got "
                             f"{self.measurement!r}")
        if self.motion not in ("rotary", "linear"):
            raise ValueError(f"motion must be 'rotary' or 'linear', got {self.motion!r}")
        if self.offset and self.friction == "asymmetric":
            raise ValueError("an offset is not identifiable beside direction-dependent Coulomb "
                             "friction (a shift of the offset is a shift of Fc_pos against "
                             "Fc_neg); use friction='coulomb' with offset=True, or "
                             "friction='asymmetric' without an offset")
        if self.kind == "mechanical":
            g = self.input_gain
            if g is None or not (isinstance(g, int | float) and math.isfinite(g) and g != 0):
                raise ValueError("the mechanical structure needs the input gain g (force or "
                                 "torque per input unit, non-zero), e.g. input_gain=35.15 for "
                                 f"the EMPS; got {g!r}")
        if isinstance(self.substeps, bool) or int(self.substeps) != self.substeps or \
                self.substeps < 1:
            raise ValueError(f"substeps must be an integer ≥ 1, got {self.substeps!r}")

    # -- parameters ----------------------------------------------------------------------
    @property
    def info(self) -> dict[str, ParameterInfo]:
        """Name, unit and meaning of every parameter of this structure."""
        table = _ROTARY if self.kind == "motor" else _mechanical_info(self.motion)
        return {name: table[name] for name in self.parameters}

    @property
    def parameters(self) -> tuple[str, ...]:
        """The parameters in their fixed order (known ones included)."""
        if self.kind == "motor":
            names = ["R", "L", "K", "J"]
            visc, coul, off = "b", "Fc", "tau0"
        else:
            names = ["M"]
            visc, coul, off = "Fv", "Fc", "offset"
        if self.friction == "asymmetric":
            names += [f"{visc}_pos", f"{visc}_neg", f"{coul}_pos", f"{coul}_neg"]
        else:
            names.append(visc)
            if self.friction == "coulomb":
                names.append(coul)
        if self.offset:
            names.append(off)
        if self.deadzone:
            names.append("u_dz")
        return tuple(names)

    @property
    def n_states(self) -> int:
        """2 (``[i, ω]``) for the motor, 1 (``[v]``) for the mechanical structure."""
        return 2 if self.kind == "motor" else 1

    @property
    def speed_index(self) -> int:
        """Index of the speed in the state."""
        return 1 if self.kind == "motor" else 0

    @property
    def directional(self) -> bool:
        """True when the dynamics depend on the direction of motion (Coulomb friction)."""
        return self.friction != "none"

    @property
    def modes(self) -> tuple[int, ...]:
        """Modes of motion: ``(1,)`` for the linear model; ``(1, −1, 0)`` with friction
        (moving forward, moving backward, stuck)."""
        return (1, -1, 0) if self.directional else (1,)

    def describe(self) -> str:
        """One line naming the structure."""
        parts = ["DC motor (R, L, K, J, b)" if self.kind == "motor" else
                 f"mechanical (M dv/dt = g·u − …, g = {self.input_gain:g})"]
        parts.append({"none": "no Coulomb friction", "coulomb": "Coulomb friction",
                      "asymmetric": "direction-dependent friction"}[self.friction])
        if self.offset:
            parts.append("offset")
        if self.deadzone:
            parts.append("dead zone")
        parts.append(f"measured {self.measurement.replace('_', ' ')}")
        return ", ".join(parts)

    def to_dict(self) -> dict[str, object]:
        """Plain-JSON description; ``Structure(**d)`` rebuilds it."""
        return {"kind": self.kind, "friction": self.friction, "deadzone": self.deadzone,
                "offset": self.offset, "measurement": self.measurement,
                "input_gain": self.input_gain, "motion": self.motion,
                "substeps": self.substeps}

    # -- equations -----------------------------------------------------------------------
    def viscous(self, p: Mapping[str, float], mode: int) -> tuple[float, str]:
        """Viscous coefficient of a mode and its parameter name."""
        visc = "b" if self.kind == "motor" else "Fv"
        if self.friction == "asymmetric":
            name = f"{visc}_pos" if mode >= 0 else f"{visc}_neg"
        else:
            name = visc
        return float(p[name]), name

    def band(self, p: Mapping[str, float]) -> tuple[float, float]:
        """``(Fc₊, Fc₋)``: a stopped shaft stays stopped while ``−Fc₋ ≤ drive ≤ Fc₊``."""
        if self.friction == "asymmetric":
            return float(p["Fc_pos"]), float(p["Fc_neg"])
        if self.friction == "coulomb":
            return float(p["Fc"]), float(p["Fc"])
        return 0.0, 0.0

    def offset_value(self, p: Mapping[str, float]) -> float:
        """The constant torque (force) offset, 0 when the structure has none."""
        name = "tau0" if self.kind == "motor" else "offset"
        return float(p[name]) if self.offset else 0.0

    def torque(self, p: Mapping[str, float], mode: int) -> tuple[float, dict[str, float]]:
        """Constant opposing torque (force) of a mode, and its derivative by each parameter.

        Moving with direction ``d``: ``offset + Fc_d · d``; stuck: 0 (unused).
        """
        if mode == 0:
            return 0.0, {}
        tau, grad = 0.0, {}
        if self.offset:
            name = "tau0" if self.kind == "motor" else "offset"
            tau += float(p[name])
            grad[name] = 1.0
        if self.friction == "asymmetric":
            name = "Fc_pos" if mode > 0 else "Fc_neg"
            tau += float(p[name]) * mode
            grad[name] = float(mode)
        elif self.friction == "coulomb":
            tau += float(p["Fc"]) * mode
            grad["Fc"] = float(mode)
        return tau, grad

    def drive_coefficients(self, p: Mapping[str, float]) -> tuple[np.ndarray, float, float]:
        """``drive = cx · x + cu · u_eff + c0``: the torque (force) that breaks a shaft away."""
        off = self.offset_value(p)
        if self.kind == "motor":
            return np.array([float(p["K"]), 0.0]), 0.0, -off
        return np.array([0.0]), float(self.input_gain), -off

    def matrices(self, p: Mapping[str, float], mode: int, free: tuple[str, ...]
                 ) -> tuple[np.ndarray, np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]:
        """Continuous ``A``, ``B`` (inputs ``[u_eff, torque]``) of a mode and their
        derivatives by the ``free`` parameters that enter them."""
        if self.kind == "motor":
            return self._motor_matrices(p, mode, free)
        return self._mechanical_matrices(p, mode, free)

    def _motor_matrices(self, p, mode, free):
        R, L, K, J = (float(p[n]) for n in ("R", "L", "K", "J"))
        b, bname = self.viscous(p, mode)
        z = np.zeros((2, 2))
        d: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        if mode == 0:  # stuck: ω = 0, only the current moves
            A = np.array([[-R / L, 0.0], [0.0, 0.0]])
            B = np.array([[1.0 / L, 0.0], [0.0, 0.0]])
            if "R" in free:
                d["R"] = (np.array([[-1.0 / L, 0.0], [0.0, 0.0]]), z)
            if "L" in free:
                d["L"] = (np.array([[R / L**2, 0.0], [0.0, 0.0]]),
                          np.array([[-1.0 / L**2, 0.0], [0.0, 0.0]]))
            return A, B, d
        A = np.array([[-R / L, -K / L], [K / J, -b / J]])
        B = np.array([[1.0 / L, 0.0], [0.0, -1.0 / J]])
        if "R" in free:
            d["R"] = (np.array([[-1.0 / L, 0.0], [0.0, 0.0]]), z)
        if "L" in free:
            d["L"] = (np.array([[R / L**2, K / L**2], [0.0, 0.0]]),
                      np.array([[-1.0 / L**2, 0.0], [0.0, 0.0]]))
        if "K" in free:
            d["K"] = (np.array([[0.0, -1.0 / L], [1.0 / J, 0.0]]), z)
        if "J" in free:
            d["J"] = (np.array([[0.0, 0.0], [-K / J**2, b / J**2]]),
                      np.array([[0.0, 0.0], [0.0, 1.0 / J**2]]))
        if bname in free:
            d[bname] = (np.array([[0.0, 0.0], [0.0, -1.0 / J]]), z)
        return A, B, d

    def _mechanical_matrices(self, p, mode, free):
        M = float(p["M"])
        g = float(self.input_gain)
        d: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        if mode == 0:
            return np.zeros((1, 1)), np.zeros((1, 2)), d
        fv, fname = self.viscous(p, mode)
        A = np.array([[-fv / M]])
        B = np.array([[g / M, -1.0 / M]])
        if "M" in free:
            d["M"] = (np.array([[fv / M**2]]), np.array([[-g / M**2, 1.0 / M**2]]))
        if fname in free:
            d[fname] = (np.array([[-1.0 / M]]), np.zeros((1, 2)))
        return A, B, d
