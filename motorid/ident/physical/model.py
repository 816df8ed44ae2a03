"""The identified physical model: every parameter with unit, standard deviation and status.

:class:`PhysicalModel` is what :func:`motorid.ident.physical.fit_physical` returns. Each
reported number is a :class:`Quantity` whose ``status`` says where it comes from:

- ``"estimated"``: fitted, with its standard deviation from the Jacobian (``std``) and the
  Cramér–Rao bound beside it (``crb_std``);
- ``"known"``: given by the user (an ohmmeter reading, a datasheet value), used as is;
- ``"not determined"``: the data cannot determine it (``value`` is ``None``; ``note`` says
  why and what would determine it). motorid never prints a number for such a parameter.

Besides the parameters, the model carries derived quantities (time constants, Kv, Kt, the
static gain, the voltage that overcomes friction, …) with their standard deviations by the
delta method, and, where a true model is known (a simulated rig), the comparison.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from motorid.ident.physical.simulate import simulate_structure
from motorid.ident.physical.structure import Structure

__all__ = ["Quantity", "PhysicalModel", "STATUSES", "derived_quantities"]

STATUSES = ("estimated", "known", "not determined")

RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)


def _num(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return None if not math.isfinite(x) else x


@dataclass(frozen=True)
class Quantity:
    """One reported number of a physical model.

    Attributes
    ----------
    name, symbol, unit, description : str
        What it is (``name`` is the key, e.g. ``"R"`` or ``"tau_e"``).
    value : float or None
        The estimate (or the known value); ``None`` when not determined.
    std : float or None
        Standard deviation from the Jacobian (``None`` for known or undetermined ones).
    status : str
        One of :data:`STATUSES`.
    crb_std : float or None
        Square root of the Cramér–Rao bound on its variance, for the noise measured.
    true : float or None
        The true value, when known (a simulated rig).
    note : str or None
        How it is derived, or why it is not determined.
    """

    name: str
    symbol: str
    unit: str
    description: str
    value: float | None
    std: float | None = None
    status: str = "estimated"
    crb_std: float | None = None
    true: float | None = None
    note: str | None = None

    @property
    def determined(self) -> bool:
        """True when the value is a number (estimated or known)."""
        return self.value is not None

    @property
    def relative_std(self) -> float | None:
        """``std / |value|`` (``None`` when either is missing or the value is 0)."""
        if self.value is None or self.std is None or self.value == 0:
            return None
        return abs(self.std / self.value)

    @property
    def z(self) -> float | None:
        """``(value − true) / std``: the error against the truth in standard deviations."""
        if self.value is None or self.true is None or not self.std:
            return None
        return (self.value - self.true) / self.std

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return {"name": self.name, "symbol": self.symbol, "unit": self.unit,
                "description": self.description, "value": _num(self.value),
                "std": _num(self.std), "status": self.status, "crb_std": _num(self.crb_std),
                "true": _num(self.true), "note": self.note}

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Quantity:
        """Inverse of :meth:`to_dict`."""
        return Quantity(str(d["name"]), str(d.get("symbol", d["name"])), str(d.get("unit", "")),
                        str(d.get("description", "")), _num(d.get("value")), _num(d.get("std")),
                        str(d.get("status", "estimated")), _num(d.get("crb_std")),
                        _num(d.get("true")), d.get("note"))


# -- derived quantities ----------------------------------------------------------------------

def _motor_poles(p: Mapping[str, float], b: float) -> np.ndarray:
    A = np.array([[-p["R"] / p["L"], -p["K"] / p["L"]], [p["K"] / p["J"], -b / p["J"]]])
    return np.linalg.eigvals(A)


def _time_constant(p: Mapping[str, float], b: float, which: int) -> float:
    s = _motor_poles(p, b)
    tc = np.sort(-1.0 / s.real)      # fast first
    return float(tc[which])


def derived_quantities(structure: Structure) -> dict[str, tuple[str, str, str, Any, str]]:
    """The derived quantities of a structure: name → (symbol, unit, description, function of
    the parameter point, how it is derived)."""
    out: dict[str, tuple[str, str, str, Any, str]] = {}
    asym = structure.friction == "asymmetric"
    if structure.kind == "motor":
        bpos = (lambda p: p["b_pos"]) if asym else (lambda p: p["b"])
        out["Kt"] = ("Kt", "N·m/A", "torque constant", lambda p: p["K"], "Kt = K")
        out["Kv"] = ("Kv", "rpm/V", "speed constant", lambda p: RPM_PER_RAD_S / p["K"],
                     "Kv = 60 / (2π K)")
        out["tau_e"] = ("τe", "s", "electrical time constant", lambda p: p["L"] / p["R"],
                        "τe = L / R")
        out["tau_m"] = ("τm", "s", "mechanical time constant", lambda p: p["R"] * p["J"] /
                        p["K"] ** 2, "τm = R J / K² (the datasheet definition)")
        out["gain"] = ("G0", "rad/s/V", "static gain (linear part)", lambda p: p["K"] / (
            bpos(p) * p["R"] + p["K"] ** 2), "G0 = K / (b R + K²): speed per volt")
        out["tau_fast"] = ("τ1", "s", "fast time constant of the speed (pole)",
                           lambda p: _time_constant(p, bpos(p), 0), "−1/s₁ of eq. (1)'s poles")
        out["tau_slow"] = ("τ2", "s", "slow time constant of the speed (pole)",
                           lambda p: _time_constant(p, bpos(p), 1), "−1/s₂ of eq. (1)'s poles")
        if structure.friction == "coulomb":
            out["u_friction"] = ("u_F", "V", "voltage that balances Coulomb friction",
                                 lambda p: p["R"] * p["Fc"] / p["K"], "u_F = R Fc / K")
        elif asym:
            out["u_friction_pos"] = ("u_F₊", "V", "voltage that balances Coulomb friction, "
                                     "forward", lambda p: p["R"] * p["Fc_pos"] / p["K"],
                                     "u_F₊ = R Fc₊ / K")
            out["u_friction_neg"] = ("u_F₋", "V", "voltage that balances Coulomb friction, "
                                     "backward", lambda p: p["R"] * p["Fc_neg"] / p["K"],
                                     "u_F₋ = R Fc₋ / K")
        if structure.friction != "none" or structure.deadzone:
            fp = (lambda p: p["Fc_pos"]) if asym else (
                (lambda p: p["Fc"]) if structure.friction == "coulomb" else (lambda p: 0.0))
            fn = (lambda p: p["Fc_neg"]) if asym else fp
            off = (lambda p: p["tau0"]) if structure.offset else (lambda p: 0.0)
            dz = (lambda p: p["u_dz"]) if structure.deadzone else (lambda p: 0.0)
            out["u_breakaway_pos"] = ("u_b₊", "V", "break-away voltage, forward",
                                      lambda p: dz(p) + p["R"] * (fp(p) + off(p)) / p["K"],
                                      "u_b₊ = u_dz + R (Fc₊ + τ0) / K")
            out["u_breakaway_neg"] = ("u_b₋", "V", "break-away voltage, backward (magnitude)",
                                      lambda p: dz(p) + p["R"] * (fn(p) - off(p)) / p["K"],
                                      "u_b₋ = u_dz + R (Fc₋ − τ0) / K")
    else:
        fvpos = (lambda p: p["Fv_pos"]) if asym else (lambda p: p["Fv"])
        g = float(structure.input_gain)
        speed = "m/s" if structure.motion == "linear" else "rad/s"
        out["gain"] = ("G0", f"({speed})/u", "static gain (linear part), per unit of input",
                       lambda p: g / fvpos(p), "G0 = g / Fv")
        out["tau_m"] = ("τm", "s", "mechanical time constant", lambda p: p["M"] / fvpos(p),
                        "τm = M / Fv")
        if asym:
            out["Fc_mean"] = ("Fc", structure.info["Fc_pos"].unit, "mean Coulomb friction",
                              lambda p: 0.5 * (p["Fc_pos"] + p["Fc_neg"]), "(Fc₊ + Fc₋) / 2")
            out["offset_equivalent"] = ("offset", structure.info["Fc_pos"].unit,
                                        "constant offset equivalent to Fc₊ ≠ Fc₋",
                                        lambda p: 0.5 * (p["Fc_pos"] - p["Fc_neg"]),
                                        "(Fc₊ − Fc₋) / 2")
    return out


# -- the model -------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PhysicalModel:
    """A fitted physical model.

    Attributes
    ----------
    structure : Structure
        What was fitted (and what was measured).
    dt : float
        Sample period of the data, s.
    point : dict
        Every parameter's value at the fit (known ones included). Where a parameter is not
        determined this is one point of the set of equally good ones: it simulates the data as
        well as any other, but it is not a measurement and is never reported as one —
        :meth:`to_dict` (``models.json``) writes ``null`` for it, and a model read back with
        :meth:`from_dict` holds NaN there (it gives its linear part, not its simulation).
    parameters : dict of Quantity
        The structure's parameters in order.
    derived : dict of Quantity
        Time constants, Kv, Kt, the static gain, break-away voltages, …
    free : tuple of str
        The fitted (not known) parameters, the order of ``covariance`` and ``crb``.
    covariance, crb : ndarray or None
        Covariance of the free parameters from the Jacobian, and the Cramér–Rao bound. The
        rows and columns of undetermined parameters describe the search, not a measurement:
        :meth:`to_dict` and :meth:`to_mat` write them as null / NaN.
    identifiability : dict
        ``undetermined`` (names), ``null_dimension``, ``advice`` (sentences), ``summary``.
    fit : dict
        Residuals per channel, fit %, noise model, iterations, samples, time taken.
    """

    structure: Structure
    dt: float
    point: dict[str, float]
    parameters: dict[str, Quantity]
    derived: dict[str, Quantity]
    free: tuple[str, ...] = ()
    covariance: np.ndarray | None = None
    crb: np.ndarray | None = None
    identifiability: dict[str, Any] = field(default_factory=dict)
    fit: dict[str, Any] = field(default_factory=dict)
    known: dict[str, float] = field(default_factory=dict)
    covariance_factor: np.ndarray | None = field(default=None, repr=False, compare=False)
    """``C`` with ``covariance = C Cᵀ`` (variances as sums of squares); not serialised."""
    linear_part: dict[str, Any] | None = field(default=None, repr=False, compare=False)
    """The linear part as written by :meth:`to_dict` (set by :meth:`from_dict`, where the
    point of an undetermined parameter is not kept)."""

    kind = "physical"

    # -- access ----------------------------------------------------------------------------
    def __getitem__(self, name: str) -> Quantity:
        if name in self.parameters:
            return self.parameters[name]
        if name in self.derived:
            return self.derived[name]
        raise KeyError(f"no parameter or derived quantity {name!r}; have "
                       f"{', '.join([*self.parameters, *self.derived])}")

    @property
    def determined(self) -> dict[str, float]:
        """Values of the parameters the data (or the user) determined."""
        return {n: q.value for n, q in self.parameters.items() if q.value is not None}

    @property
    def undetermined(self) -> tuple[str, ...]:
        """Parameters the data cannot determine."""
        return tuple(n for n, q in self.parameters.items() if q.value is None)

    def quantities(self) -> list[Quantity]:
        """Parameters then derived quantities."""
        return [*self.parameters.values(), *self.derived.values()]

    # -- responses -------------------------------------------------------------------------
    def simulate(self, u: np.ndarray, *, current: bool = False,
                 x0: np.ndarray | None = None) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """The model's measured speed for input ``u`` (1-D, or 2-D experiments × samples),
        from rest, with friction and dead zone; with ``current`` also the current.

        ``x0`` (motor ``[i, ω]``, mechanical ``[v]``) starts from another state.
        """
        missing = [n for n in self.structure.parameters if not math.isfinite(self.point[n])]
        if missing:
            raise ValueError(f"this model holds no value for {', '.join(missing)} (not "
                             "determined by the data, so not kept in models.json): it cannot "
                             "simulate; fit it again to simulate, or use to_linear() for its "
                             "linear part")
        u = np.asarray(u, dtype=float)
        one = u.ndim == 1
        u2 = np.atleast_2d(u)
        if x0 is not None:
            x0 = np.broadcast_to(np.asarray(x0, dtype=float),
                                 (u2.shape[0], self.structure.n_states))
        sim = simulate_structure(self.structure, self.point, u2, self.dt, x0=x0)
        y = sim.speed()
        if not current:
            return y[0] if one else y
        if self.structure.kind != "motor":
            raise ValueError("the mechanical structure has no current")
        i = sim.current()
        return (y[0], i[0]) if one else (y, i)

    def to_linear(self):
        """The linear part (no friction, no dead zone) as a discrete :class:`motorid.ident.Model`
        of what was measured (ZOH, exact), in motorid's convention ``[a…, b…]``.

        With direction-dependent viscous friction, the forward direction's.
        """
        from motorid.ident.model import Model
        from motorid.motor import DCMotor

        p = self.point
        st = self.structure
        if self.linear_part is not None and not all(math.isfinite(v) for v in p.values()):
            return Model.from_dict(self.linear_part)
        if st.kind == "motor":
            b = p["b_pos"] if st.friction == "asymmetric" else p["b"]
            motor = DCMotor(J=p["J"], b=b, R=p["R"], L=p["L"], K1=p["K"], K2=p["K"])
            theta, na, nb, nk = motor.discretize(self.dt).arx_theta(st.measurement)
        else:
            fv = p["Fv_pos"] if st.friction == "asymmetric" else p["Fv"]
            a = math.exp(-fv / p["M"] * self.dt)
            gain = float(st.input_gain) / fv
            if st.measurement == "speed":
                theta, na, nb, nk = np.array([-a, gain * (1 - a)]), 1, 1, 1
            else:  # mean over the period: b1 + b2 z^-1 after the integrator cancels
                tau = p["M"] / fv
                c = gain * (1 - tau / self.dt * (1 - a))
                theta, na, nb, nk = np.array([-a, c, gain * (1 - a) - c]), 1, 2, 1
        return Model(theta, na, nb, nk, self.dt, method="physical")

    def to_tf(self):
        """The linear part as a discrete python-control ``TransferFunction`` (``dt``)."""
        return self.to_linear().to_tf()

    def no_load_speed(self, voltage: float) -> Quantity:
        """Steady speed of the motor at ``voltage`` with no load (rad/s), with its std.

        ``ω = (K (U − u_dz) − R (Fc + τ0)) / (K² + b R)`` (forward direction).
        """
        if self.structure.kind != "motor":
            raise ValueError("no_load_speed is for the motor structure")
        st = self.structure

        def f(p):
            b = p["b_pos"] if st.friction == "asymmetric" else p["b"]
            fc = p["Fc_pos"] if st.friction == "asymmetric" else p.get("Fc", 0.0)
            dz = p.get("u_dz", 0.0) if st.deadzone else 0.0
            off = p.get("tau0", 0.0) if st.offset else 0.0
            fc = fc if st.friction != "none" else 0.0
            return (p["K"] * (voltage - dz) - p["R"] * (fc + off)) / (p["K"] ** 2 + b * p["R"])

        from motorid.ident.physical.estimate import delta_method

        value, std, ok = delta_method(self, f)
        return Quantity("no_load_speed", "ω₀", "rad/s", f"no-load speed at {voltage:g} V",
                        value if ok else None, std if ok else None,
                        "estimated" if ok else "not determined",
                        note=None if ok else "depends on parameters the data do not determine")

    # -- comparison ------------------------------------------------------------------------
    def compare(self, true: Mapping[str, float]) -> PhysicalModel:
        """A copy with the true values filled in (for every parameter and derived quantity
        computable from them)."""
        true = dict(true)
        params = {n: replace(q, true=_num(true.get(n))) for n, q in self.parameters.items()}
        derived = {}
        funcs = derived_quantities(self.structure)
        full = all(n in true for n in self.structure.parameters)
        for n, q in self.derived.items():
            t = None
            if full and n in funcs:
                try:
                    t = float(funcs[n][3](true))
                except (ValueError, ZeroDivisionError, KeyError, np.linalg.LinAlgError):
                    t = None
            derived[n] = replace(q, true=_num(t))
        return replace(self, parameters=params, derived=derived)

    def comparison(self) -> list[dict[str, Any]]:
        """Rows ``name, value, std, true, error_percent, z`` for every quantity with a truth."""
        rows = []
        for q in self.quantities():
            if q.true is None:
                continue
            err = None if q.value is None or q.true == 0 else 100.0 * (q.value - q.true) / q.true
            rows.append({"name": q.name, "value": q.value, "std": q.std, "true": q.true,
                         "error_percent": err, "z": q.z, "status": q.status})
        return rows

    # -- serialisation ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON description (``models.json``'s ``physical``); :meth:`from_dict` reads it."""
        def mat(a):
            if a is None:
                return None
            a = self._reported(a)
            return [[float(v) if math.isfinite(v) else None for v in row] for row in a]

        return {
            "kind": self.kind,
            "structure": self.structure.to_dict(),
            "description": self.structure.describe(),
            "dt": self.dt,
            "point": {k: None if k in self.undetermined else _num(v)
                      for k, v in self.point.items()},
            "known": {k: float(v) for k, v in self.known.items()},
            "parameters": {n: q.to_dict() for n, q in self.parameters.items()},
            "derived": {n: q.to_dict() for n, q in self.derived.items()},
            "free": list(self.free),
            "covariance": mat(self.covariance),
            "crb": mat(self.crb),
            "identifiability": self.identifiability,
            "fit": self.fit,
            "linear": self.to_linear().to_dict(),
        }

    def _reported(self, a: np.ndarray) -> np.ndarray:
        """``a`` (covariance or CRB of ``free``) with NaN in the rows and columns of the
        parameters the data do not determine."""
        a = np.array(a, dtype=float)
        gone = [q for q, n in enumerate(self.free) if n in self.undetermined]
        a[gone, :] = np.nan
        a[:, gone] = np.nan
        return a

    def to_mat(self) -> dict[str, Any]:
        """A MATLAB struct (for :func:`scipy.io.savemat`): each quantity as a struct of
        ``value``, ``std``, ``crb_std``, ``true`` (NaN where there is none), ``unit`` and
        ``status``; the linear part as ``A``, ``B``, ``Ts``; ``covariance`` and ``crb`` of the
        fitted parameters named in ``free``."""
        def num(x):
            return float("nan") if x is None else float(x)

        def quantity(q: Quantity) -> dict[str, Any]:
            return {"value": num(q.value), "std": num(q.std), "crb_std": num(q.crb_std),
                    "true": num(q.true), "unit": q.unit, "status": q.status}

        lin = self.to_linear()
        P = len(self.free)
        return {
            "structure": self.structure.describe(),
            "Ts": float(self.dt),
            "parameters": {n: quantity(q) for n, q in self.parameters.items()},
            "derived": {n: quantity(q) for n, q in self.derived.items()},
            "free": " ".join(self.free),
            "covariance": (np.zeros((P, P)) if self.covariance is None
                           else self._reported(self.covariance)),
            "crb": np.zeros((P, P)) if self.crb is None else self._reported(self.crb),
            "A": np.asarray(lin.a, dtype=float).reshape(1, -1),
            "B": np.asarray(lin.b, dtype=float).reshape(1, -1),
        }

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> PhysicalModel:
        """Rebuild a model written by :meth:`to_dict`."""
        def arr(a):
            return None if a is None else np.array(
                [[np.nan if v is None else v for v in row] for row in a], dtype=float)

        return PhysicalModel(
            structure=Structure(**d["structure"]), dt=float(d["dt"]),
            point={k: np.nan if v is None else float(v) for k, v in d["point"].items()},
            parameters={n: Quantity.from_dict(q) for n, q in d["parameters"].items()},
            derived={n: Quantity.from_dict(q) for n, q in d["derived"].items()},
            free=tuple(d.get("free", ())), covariance=arr(d.get("covariance")),
            crb=arr(d.get("crb")), identifiability=dict(d.get("identifiability") or {}),
            fit=dict(d.get("fit") or {}), known=dict(d.get("known") or {}),
            linear_part=d.get("linear"))

    def __repr__(self) -> str:
        vals = ", ".join(f"{n}={q.value:.4g}" if q.value is not None else f"{n}=?"
                         for n, q in self.parameters.items())
        return f"PhysicalModel({self.structure.kind}: {vals})"
