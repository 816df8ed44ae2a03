"""``fit_physical``: output-error estimation of a physical structure, with its uncertainty.

The criterion is the simulation (output) error on the sampled data,
``Σ (y − ŷ)² / w_y² [+ Σ (i − î)² / w_i²]``, ``ŷ`` simulated from the input alone, from
rest, by :mod:`motorid.ident.physical.simulate` (the linear dynamics discretised exactly,
friction switching integrated in substeps). It is minimised by
:func:`scipy.optimize.least_squares` (dogbox trust regions; bounds keep the parameters
physical) with the Jacobian from the forward sensitivities — never finite differences.

Start: the linear output-error model of motorid (:func:`motorid.ident.fit`, ``"oe"``) gives
the static gain and the poles, which fix the three identifiable combinations of the linear
motor; the physical start honours every known value and the measured current, and friction
and dead zone start from a steady-state regression.

Uncertainty: the residuals of each channel get an autoregressive noise model (Yule–Walker,
order by AIC). The covariance is the output-error sandwich ``H⁻¹ Jᵀ Σ J H⁻¹`` with
``H = JᵀJ`` and ``Σ`` that noise model's covariance (it reduces to ``σ² (JᵀJ)⁻¹`` for white
residuals); the Cramér–Rao bound beside it is ``(Jᵀ Σ⁻¹ J)⁻¹`` for the same noise, at the true
parameters when they are given, else at the estimate.

Identifiability: a singular value decomposition of the Jacobian (columns scaled to relative
changes) finds the directions the data cannot see at all; a parameter with a component on
them, or whose standard deviation exceeds half its value, is reported as not determined,
with what would determine it.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from motorid.ident.experiment import Experiment, as_experiments
from motorid.ident.physical.model import (
    RPM_PER_RAD_S,
    PhysicalModel,
    Quantity,
    derived_quantities,
)
from motorid.ident.physical.simulate import simulate_structure
from motorid.ident.physical.structure import Structure

__all__ = ["fit_physical", "normalise_known", "delta_method", "UNDETERMINED_RELATIVE_STD",
           "NULL_TOLERANCE", "MAX_NOISE_ORDER"]

UNDETERMINED_RELATIVE_STD = 0.5
"""A positive parameter whose standard deviation exceeds this share of its value is reported
as not determined by the data (its ± would span most of its range)."""

NULL_TOLERANCE = 1e-10
"""Singular values below this share of the largest (of the relatively scaled Jacobian, each
channel's block normalised) are directions the data cannot see at all: an exact symmetry of
the model sits at rounding (1e-16); a direction the data barely see, with its huge standard
deviation, stays above and is judged by that."""

UNCONVERGED_STEP = 1.0
"""A parameter that one more Gauss–Newton step from the final point would move by more than
this many standard errors (and by more than :data:`NOISE_FLOOR` of its value) has not
converged — the search ran out of evaluations along a valley: it is reported as not
determined, never as a measurement."""

NOISE_FLOOR = 1e-6
"""Noise level (a share of each channel's RMS) below which residuals count as exact: whether
a parameter is determined is judged, and its ± given, at the measured noise or at this floor,
whichever is larger. A parameter that only residuals below a millionth of the signal could
determine is not determined by any real measurement (and noise-free data fit to rounding
would otherwise make every direction look determined)."""

MAX_NOISE_ORDER = 20
"""Highest order of the autoregressive model of the residuals."""

_ALIASES = {"Kt": "K"}


def normalise_known(structure: Structure, known: Mapping[str, float] | None) -> dict[str, float]:
    """``known`` checked against ``structure``: names, finite values, signs.

    ``Kt`` (N·m/A) and ``Kv`` (rpm/V) are accepted for ``K``.

    Raises
    ------
    ValueError
        An unknown name, a non-finite or wrongly signed value; the message names it.
    """
    out: dict[str, float] = {}
    info = structure.info
    for name, value in dict(known or {}).items():
        if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
            raise ValueError(f"known {name} = {value!r} must be a number")
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"known {name} = {value!r} must be finite")
        key = _ALIASES.get(name, name)
        if name == "Kv":
            if value <= 0:
                raise ValueError(f"known Kv = {value:g} rpm/V must be > 0")
            key, value = "K", RPM_PER_RAD_S / value
        if key not in info:
            raise ValueError(f"known {name!r} is not a parameter of this structure; it has "
                             f"{', '.join(structure.parameters)}"
                             + (" (and Kt, Kv for K)" if structure.kind == "motor" else ""))
        sign = info[key].sign
        if sign == "positive" and value <= 0 or sign == "nonnegative" and value < 0:
            rel = "> 0" if sign == "positive" else "≥ 0"
            raise ValueError(f"known {name} = {value:g} must be {rel}")
        if key in out:
            raise ValueError(f"known gives {key} twice (as {name} and another name)")
        out[key] = value
    return out


# -- data ------------------------------------------------------------------------------------

class _Batch:
    """Experiments of one length: ``u``, ``y`` (and ``i``) as experiments × samples."""

    def __init__(self, items: list[Experiment]) -> None:
        self.dt = items[0].dt
        self.u = np.concatenate([np.atleast_2d(e.u) for e in items])
        self.y = np.concatenate([np.atleast_2d(e.y) for e in items])
        self.i = (np.concatenate([np.atleast_2d(e.i) for e in items])
                  if items[0].i is not None else None)


def _batches(items: list[Experiment]) -> list[_Batch]:
    by_len: dict[int, list[Experiment]] = {}
    for e in items:
        by_len.setdefault(e.n_samples, []).append(e)
    return [_Batch(v) for _n, v in sorted(by_len.items())]


# -- the start -------------------------------------------------------------------------------

def _linear_starts(items: list[Experiment], structure: Structure,
                   offsets: tuple[float, float] | None = None
                   ) -> list[tuple[float, float, float | None]]:
    """Static gain, slow (mechanical) pole and fast (electrical) pole of motorid's linear
    models of the data — output error, SRIV and least squares, each where it gives a stable
    model — as candidate starts; the fast pole is ``None`` where a model does not resolve it
    (a discrete pole at or left of zero: an electrical time constant below the sample period),
    and every candidate with a fast pole also comes without (a linear fit of friction data can
    put a spurious pole there).

    ``offsets = (u_F, u_dz)``: fit the input ``u − u_F sgn(y) − u_dz sgn(u)`` instead — the
    Coulomb friction and dead zone taken out as the input offsets they roughly are, so that
    they do not bias the gain and the poles.

    Raises
    ------
    ValueError
        No linear model of the data is stable.
    """
    from motorid import ident

    if structure.kind == "motor":
        orders = (2, 2, 1) if structure.measurement == "speed" else (2, 3, 1)
    else:
        orders = (1, 1, 1) if structure.measurement == "speed" else (1, 2, 1)
    if offsets is None:
        plain = [Experiment(e.u, e.y, e.dt) for e in items]
    else:
        u_f, u_dz = offsets
        plain = [Experiment(e.u - u_f * np.sign(e.y) - u_dz * np.sign(e.u), e.y, e.dt)
                 for e in items]
    last: Exception | None = None
    dt = items[0].dt
    out: list[tuple[float, float, float | None]] = []
    for method in ("oe", "sriv", "arx"):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                m = ident.fit(plain, method=method, na=orders[0], nb=orders[1], nk=orders[2])
        except (ValueError, RuntimeError, np.linalg.LinAlgError) as err:
            last = err
            continue
        z = np.asarray(m.poles, dtype=complex)
        gain = float(m.static_gain)
        good = (np.abs(z) < 1) & (np.abs(z.imag) < 1e-9) & (z.real > 0)
        # speed follows the input: a positive gain (times the mechanical input gain's sign)
        sign = 1.0 if structure.kind == "motor" else math.copysign(1.0, structure.input_gain)
        if not good.any() or not (math.isfinite(gain) and gain * sign > 0):
            continue
        s = np.log(z[good].real) / dt
        slow = float(s.max())
        fast = float(s.min()) if good.sum() > 1 and good.all() else None
        for cand in ((gain, slow, fast), (gain, slow, None)):
            if cand not in out:
                out.append(cand)
        if structure.kind != "motor":
            break
    if not out:
        raise ValueError("no stable linear model of these data, with speed following the "
                         "input, to start the physical fit from ("
                         f"{last or 'the linear fits were unstable or of the wrong sign'}); "
                         "check that u drives y (and its sign) and that the records start at "
                         "rest")
    return out


def _speed_derivative(y: np.ndarray, dt: float) -> np.ndarray:
    return np.gradient(y, dt, axis=-1) if y.shape[-1] > 2 else np.zeros_like(y)


def _steady_friction(batches: list[_Batch], dt: float, structure: Structure,
                     gain: float) -> dict[str, float]:
    """Voltage-equivalent friction from a regression of ``u`` on ``[ω̇, ω, sgn ω (, 1)]``."""
    rows, target = [], []
    for b in batches:
        y = b.y
        dy = _speed_derivative(y, dt)
        move = np.abs(y) > 0.02 * (np.abs(y).max() + 1e-300)
        cols = [dy[move], y[move]]
        if structure.friction == "asymmetric":
            cols += [(y[move] > 0).astype(float), -(y[move] < 0).astype(float)]
        else:
            cols.append(np.sign(y[move]))
        if structure.offset:
            cols.append(np.ones(np.count_nonzero(move)))
        rows.append(np.column_stack(cols))
        target.append(b.u[move])
    X = np.concatenate(rows)
    t = np.concatenate(target)
    umax = float(max(np.abs(b.u).max() for b in batches)) or 1.0
    out = {"pos": 0.05 * umax, "neg": 0.05 * umax, "offset": 0.0}
    if len(t) < X.shape[1] + 2:
        return out
    coef, *_ = np.linalg.lstsq(X, t, rcond=None)
    if structure.friction == "asymmetric":
        out["pos"], out["neg"] = coef[2], coef[3]
        k = 4
    else:
        out["pos"] = out["neg"] = coef[2]
        k = 3
    if structure.offset:
        out["offset"] = float(coef[k])
    for side in ("pos", "neg"):
        v = float(out[side])
        out[side] = v if 0.002 * umax < v < 0.8 * umax else 0.05 * umax
    return out


def _motor_combos(p: Mapping[str, float]) -> np.ndarray:
    """``c0 = K/(JL)``, ``c1 = R/L + b/J``, ``c2 = (bR + K²)/(JL)`` of eq. (1)."""
    R, L, K, J, b = (p[n] for n in ("R", "L", "K", "J", "b"))
    return np.array([K / (J * L), R / L + b / J, (b * R + K * K) / (J * L)])


SPLITS = (1e-3, 1e-2, 0.1, 0.3, 0.5, 0.7, 0.9)
"""Shares ``β = bR / (bR + K²)`` of the damping that is viscous, tried as starts: the speed's
linear part fixes three combinations of R, L, K, J and b and leaves a curve (with R known,
one parameter) along which the friction of the data picks the point."""


def _on_the_curve(c0: float, c1: float, c2: float, R: float, beta: float
                  ) -> list[dict[str, float]]:
    """The motors with combinations ``c0, c1, c2``, resistance ``R`` and damping share ``β``:
    ``T = bR + K² = (1 − β) c2² / c0²``, ``K = √((1 − β) T)``, ``b = β T / R``,
    ``J L = T / c2``, and ``L`` a root of ``β c2 L² / R − c1 L + R = 0`` — two motors, one
    whose electrical pole is the fast one and one whose is the slow one."""
    T = (1.0 - beta) * c2 * c2 / (c0 * c0)
    disc = c1 * c1 - 4.0 * beta * c2
    if T <= 0 or disc < 0:
        return []
    roots = ([R / c1] if beta == 0 else
             [(c1 - sign * math.sqrt(disc)) * R / (2.0 * beta * c2) for sign in (1.0, -1.0)])
    return [{"R": R, "L": L, "K": math.sqrt((1.0 - beta) * T), "J": T / (c2 * L),
             "b": beta * T / R} for L in roots if L > 0]


def _electrical_regression(batches: list[_Batch], dt: float) -> dict[str, float] | None:
    """``u ≈ R i + L di/dt + K ω`` by least squares (when the current is measured)."""
    X, t = [], []
    for b in batches:
        di = _speed_derivative(b.i, dt)
        X.append(np.column_stack([b.i.ravel(), di.ravel(), b.y.ravel()]))
        t.append(b.u.ravel())
    coef, *_ = np.linalg.lstsq(np.concatenate(X), np.concatenate(t), rcond=None)
    R, L, K = (float(c) for c in coef)
    if R > 0 and K > 0:
        return {"R": R, "L": L if L > 0 else None, "K": K}
    return None


def _start(items: list[Experiment], batches: list[_Batch], structure: Structure,
           known: dict[str, float], has_current: bool) -> dict[str, float]:
    """Start values: from motorid's linear models of the data (the best of several, by how
    well the physical model they give simulates the data), honouring every known value."""
    dt = items[0].dt
    candidates = _linear_starts(items, structure)
    if structure.kind == "mechanical":
        gain, slow, _fast = candidates[0]
        g = float(structure.input_gain)
        fv = known.get("Fv", known.get("Fv_pos", abs(g / gain)))
        p: dict[str, float] = {"M": known.get("M", fv / -slow)}
        p.update(_mechanical_friction(batches, dt, structure, p["M"], g))
        if structure.deadzone:
            p["u_dz"] = 0.02 * float(max(np.abs(bt.u).max() for bt in batches))
        p.update(known)
        return {n: float(p[n]) for n in structure.parameters}
    fr = _steady_friction(batches, dt, structure, candidates[0][0])
    split = 0.5 if structure.deadzone and structure.friction != "none" else 1.0
    mean_offset = 0.5 * (fr["pos"] + fr["neg"])
    if structure.friction != "none" or structure.deadzone:
        # the linear fits again, with the friction and dead zone taken out of the input
        offsets = ((split if structure.friction != "none" else 0.0) * mean_offset,
                   ((1.0 - split) if structure.friction != "none" else 1.0) * mean_offset
                   if structure.deadzone else 0.0)
        try:
            candidates = _linear_starts(items, structure, offsets) + candidates
        except ValueError:
            pass
    best, best_cost, best_combos = None, math.inf, None
    for cand in candidates:
        p, combos = _motor_start(cand, batches, structure, known, has_current, fr, split, dt)
        if not all(math.isfinite(v) for v in p.values()):
            continue
        cost = _start_cost(p, batches, structure)
        if cost < best_cost:
            best, best_cost, best_combos = p, cost, combos
    # along the curve the linear part leaves, only friction tells the motors apart (without
    # it they fit alike)
    if best is None:
        raise ValueError("no linear model of these data gives a physical start; check that u "
                         "drives y and that the records start at rest")
    if not has_current and set(known) <= {"R", "u_dz"} and structure.friction == "coulomb":
        best = _best_on_the_curve(best, batches, structure, best_combos, known)
    return best


def _motor_start(candidate, batches, structure, known, has_current, fr, split, dt
                 ) -> tuple[dict[str, float], tuple[float, float, float]]:
    """The physical start from one linear candidate (gain, slow pole, fast pole), and the
    candidate's combinations ``c0, c1, c2``."""
    gain, slow, fast = candidate
    if fast is None:   # not resolved: an electrical time constant of a fifth of a period
        fast = -5.0 / dt
    c1 = -(fast + slow)
    c2 = fast * slow
    c0 = gain * c2
    prior = {"R": known.get("R", 1.0)}
    if has_current:
        reg = _electrical_regression(batches, dt)
        if reg:
            prior["R"] = known.get("R", reg["R"])
            prior["K"] = known.get("K", reg["K"])
            if reg["L"]:
                prior["L"] = known.get("L", reg["L"])
    tau_e = 1.0 / abs(fast)
    prior.setdefault("L", known.get("L", prior["R"] * tau_e))
    prior.setdefault("K", known.get("K", 1.0 / abs(gain)))
    prior.setdefault("J", known.get("J", prior["K"] ** 2 / (prior["R"] * abs(slow))))
    prior.setdefault("b", known.get("b", known.get("b_pos", 0.01 * prior["K"] ** 2 /
                                                   prior["R"])))
    free = [n for n in ("R", "L", "K", "J", "b") if n not in known and
            not (n == "b" and "b_pos" in known)]
    target = np.log([c0, c1, c2])

    def resid(z):
        q = dict(prior)
        q.update({n: math.exp(v) for n, v in zip(free, z, strict=True)})
        return np.concatenate([np.log(_motor_combos(q)) - target,
                               1e-2 * (z - np.log([prior[n] for n in free]))])

    if free:
        res = least_squares(resid, np.log([prior[n] for n in free]), method="lm")
        prior.update({n: math.exp(v) for n, v in zip(free, res.x, strict=True)})
    p: dict[str, float] = {n: prior[n] for n in ("R", "L", "K", "J")}
    if structure.friction == "asymmetric":
        p["b_pos"] = p["b_neg"] = prior["b"]
    else:
        p["b"] = prior["b"]
    k_over_r = p["K"] / p["R"]
    if structure.friction == "coulomb":
        p["Fc"] = split * 0.5 * (fr["pos"] + fr["neg"]) * k_over_r
    elif structure.friction == "asymmetric":
        p["Fc_pos"] = split * fr["pos"] * k_over_r
        p["Fc_neg"] = split * fr["neg"] * k_over_r
    if structure.offset:
        p["tau0"] = fr["offset"] * k_over_r
    if structure.deadzone:
        share = 1.0 - split if structure.friction != "none" else 1.0
        p["u_dz"] = share * 0.5 * (fr["pos"] + fr["neg"])
    p.update(known)
    return {n: float(p[n]) for n in structure.parameters}, (c0, c1, c2)


def _best_on_the_curve(p: dict[str, float], batches: list[_Batch], structure: Structure,
                       combos: tuple[float, float, float], known: dict[str, float]
                       ) -> dict[str, float]:
    """Of the motors on the linear part's curve (:data:`SPLITS`), the one whose simulation
    fits the speed best — with the friction and dead zone of ``p`` rescaled to stay the same
    in volts."""
    best, best_cost = p, _start_cost(p, batches, structure)
    for q in (q for beta in SPLITS for q in _on_the_curve(*combos, p["R"], beta)):
        cand = dict(p)
        cand.update(q)
        ratio = q["K"] / p["K"]          # friction torques scale with K/R (volts fixed)
        for n in ("Fc", "tau0"):
            if n in cand:
                cand[n] = p[n] * ratio
        cost = _start_cost(cand, batches, structure)
        if cost < best_cost:
            best, best_cost = cand, cost
    return best


def _start_cost(p: Mapping[str, float], batches: list[_Batch], structure: Structure) -> float:
    total = 0.0
    for b in batches:
        sim = simulate_structure(structure, p, b.u, b.dt)
        total += float(np.sum((b.y - sim.speed())[:, 1:] ** 2))
    return total if math.isfinite(total) else math.inf


def _mechanical_friction(batches, dt, structure, M, g) -> dict[str, float]:
    """Friction of the mechanical structure given ``M``: ``g u − M v̇`` regressed on the
    friction terms (the inverse model, as in the EMPS benchmark's IDIM)."""
    X, t = [], []
    for b in batches:
        v = b.y.ravel()
        a = _speed_derivative(b.y, dt).ravel()
        cols = []
        if structure.friction == "asymmetric":
            cols += [np.where(v > 0, v, 0.0), np.where(v < 0, v, 0.0),
                     (v > 0).astype(float), -(v < 0).astype(float)]
        else:
            cols.append(v)
            if structure.friction == "coulomb":
                cols.append(np.sign(v))
        if structure.offset:
            cols.append(np.ones_like(v))
        X.append(np.column_stack(cols))
        u = b.u.ravel()
        t.append(g * u - M * a)
    coef, *_ = np.linalg.lstsq(np.concatenate(X), np.concatenate(t), rcond=None)
    names = list(structure.parameters[1:])
    if structure.deadzone:
        names.remove("u_dz")
    out = {n: float(c) for n, c in zip(names, coef, strict=True)}
    scale = abs(g) * float(max(np.abs(b.u).max() for b in batches))
    for n in names:
        if n != "offset" and not out[n] > 0:
            out[n] = 0.01 * scale if n.startswith("Fc") else abs(out[n]) or 1e-3 * scale
    return out


# -- the criterion ---------------------------------------------------------------------------

class _Problem:
    """Residuals and Jacobian of the output-error criterion, with one simulation per point."""

    def __init__(self, structure, batches, dt, free, fixed, scale, weights, rows_from=1):
        self.st, self.batches, self.dt = structure, batches, dt
        self.free, self.fixed, self.scale = free, fixed, scale
        self.weights = weights
        self.k0 = rows_from
        self.rms = weights            # the channels' RMS: the weights start there
        self._cache: tuple[bytes, np.ndarray, np.ndarray] | None = None
        self.evaluations = 0
        self.switches = 0

    @property
    def floor(self) -> float:
        """:data:`NOISE_FLOOR` in weighted residual units (the smaller of the channels')."""
        return NOISE_FLOOR * min(r / w for r, w in zip(self.rms, self.weights, strict=True)
                                 if w > 0)

    def point(self, x: np.ndarray) -> dict[str, float]:
        p = dict(self.fixed)
        p.update({n: float(v) * s for n, v, s in zip(self.free, x, self.scale, strict=True)})
        return p

    def evaluate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = np.asarray(x, dtype=float).tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1], self._cache[2]
        p = self.point(x)
        res, jac = self.residuals(p, sensitivities=True)
        jac = jac * self.scale[None, :]
        self._cache = (key, res, jac)
        return res, jac

    def residuals(self, p: Mapping[str, float], sensitivities: bool
                  ) -> tuple[np.ndarray, np.ndarray | None]:
        """Weighted residuals (and their derivatives by the free parameters, physical units)
        over every batch and channel, in the order of :meth:`channels`."""
        self.evaluations += 1
        k0 = self.k0
        wy, wi = self.weights
        res, jac = [], []
        for b in self.batches:
            sim = simulate_structure(self.st, p, b.u, self.dt, self.free,
                                     sensitivities=sensitivities)
            self.switches += sim.switches
            res.append(((b.y - sim.speed())[:, k0:] / wy).ravel())
            if sensitivities:
                jac.append((-sim.speed_sensitivity()[:, k0:] / wy).reshape(-1, len(self.free)))
            if b.i is not None:
                res.append(((b.i - sim.current())[:, k0:] / wi).ravel())
                if sensitivities:
                    jac.append((-sim.current_sensitivity()[:, k0:] / wi)
                               .reshape(-1, len(self.free)))
        r = np.concatenate(res)
        if not np.all(np.isfinite(r)):
            r = np.where(np.isfinite(r), r, 1e150)
        J = np.concatenate(jac) if sensitivities else None
        return r, J

    def channels(self, r: np.ndarray, J: np.ndarray | None = None
                 ) -> dict[str, list[tuple[np.ndarray, np.ndarray | None]]]:
        """Split stacked residuals (and Jacobian rows) per channel and per experiment."""
        out: dict[str, list[tuple[np.ndarray, np.ndarray | None]]] = {"speed": [], "current": []}
        pos = 0
        for b in self.batches:
            E, n = b.y.shape
            m = n - self.k0
            for name in ("speed", "current") if b.i is not None else ("speed",):
                for e in range(E):
                    sl = slice(pos + e * m, pos + (e + 1) * m)
                    out[name].append((r[sl], None if J is None else J[sl]))
                pos += E * m
        return {k: v for k, v in out.items() if v}


# -- noise model and covariance ---------------------------------------------------------------

def _ar_noise(pieces: Sequence[np.ndarray], max_order: int = MAX_NOISE_ORDER
              ) -> tuple[np.ndarray, float, int]:
    """Autoregressive model ``a(q) e = ε`` of residual pieces: Yule–Walker by Levinson–Durbin
    on the pooled biased autocovariances, order by AIC. Returns ``a`` (``a[0] = 1``), the
    innovation variance and the order."""
    n_total = sum(len(x) for x in pieces)
    h_max = int(min(max_order, max(0, min(len(x) for x in pieces) // 4)))
    gamma = np.zeros(h_max + 1)
    for x in pieces:
        x = np.asarray(x, dtype=float)
        for h in range(h_max + 1):
            gamma[h] += float(x[h:] @ x[: len(x) - h])
    gamma /= max(n_total, 1)
    if gamma[0] <= 0:
        return np.ones(1), 0.0, 0
    best = (n_total * math.log(gamma[0]), np.ones(1), gamma[0], 0)
    a = np.ones(1)
    err = gamma[0]
    for m in range(1, h_max + 1):
        acc = gamma[m] + a[1:] @ gamma[m - 1:0:-1] if m > 1 else gamma[1]
        k = -acc / err
        a = np.concatenate([a, [0.0]])
        a = a + k * a[::-1]
        err *= 1.0 - k * k
        if err <= 0:
            break
        aic = n_total * math.log(err) + 2 * m
        if aic < best[0]:
            best = (aic, a.copy(), err, m)
    return best[1], float(best[2]), int(best[3])


def _noise_terms(problem: _Problem, r: np.ndarray, J: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, dict[str, dict[str, float]]]:
    """The Jacobian through the AR noise model of each channel's residuals: ``A⁻ᵀ J σ``
    (whose Gram matrix is the sandwich's middle ``Jᵀ Σ J``) and ``A J / σ`` (whose Gram
    matrix is the Fisher information ``Jᵀ Σ⁻¹ J``), stacked over experiments and channels."""
    P = J.shape[1]
    middle, whitened = [], []
    noise = {}
    for name, pieces in problem.channels(r, J).items():
        a, s2, order = _ar_noise([x for x, _ in pieces])
        noise[name] = {"innovation_std": math.sqrt(max(s2, 0.0)), "ar_order": order,
                       "residual_std": float(np.sqrt(np.mean(np.concatenate(
                           [x for x, _ in pieces]) ** 2)))}
        if s2 <= 0:
            continue
        sd = math.sqrt(s2)
        for _x, Jp in pieces:
            Jw = lfilter(a, [1.0], Jp, axis=0) if order else Jp            # A J
            Jb = lfilter([1.0], a, Jp[::-1], axis=0)[::-1] if order else Jp  # A⁻ᵀ J
            middle.append(Jb * sd)
            whitened.append(Jw / sd)
    if not middle:
        return np.zeros((0, P)), np.zeros((0, P)), noise
    return np.concatenate(middle), np.concatenate(whitened), noise


def _gram_factor(M: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """``W`` with ``W Wᵀ = (Kᵀ MᵀM K)⁻¹`` mapped back (``K`` = ``keep``'s orthonormal
    columns), from the SVD of ``M K``: never forming ``MᵀM`` (whose condition is the square)
    nor subtracting in a variance (a variance ``‖g W‖²`` is a sum of squares)."""
    P = M.shape[1]
    if keep.shape[1] == 0 or M.shape[0] == 0:
        return np.zeros((P, 0))
    _, sv, Vt = np.linalg.svd(M @ keep, full_matrices=False)
    good = sv > 1e-14 * sv[0]
    return keep @ Vt[good].T / sv[good]


def _gradient(f: Callable[[Mapping[str, float]], float], point: Mapping[str, float],
              free: tuple[str, ...], rel: np.ndarray) -> np.ndarray:
    """``∂f/∂p`` by the five-point stencil (steps of 1e-3 of each parameter's scale; error
    about 1e-12 of the gradient): accurate enough to tell a quantity that does not move along
    a practically undetermined direction — whose variance may be a million times the
    others' — from one that does."""
    g = np.zeros(len(free))
    for q, n in enumerate(free):
        h = 1e-3 * rel[q]
        vals = []
        for k in (-2, -1, 1, 2):
            x = dict(point)
            x[n] = x[n] + k * h
            vals.append(float(f(x)))
        g[q] = (vals[0] - 8 * vals[1] + 8 * vals[2] - vals[3]) / (12 * h)
    return g


# -- the fit ---------------------------------------------------------------------------------

def fit_physical(experiments: Experiment | Sequence[Experiment],
                 structure: Structure | str = "motor",
                 known: Mapping[str, float] | None = None, *,
                 true: Mapping[str, float] | None = None,
                 start: Mapping[str, float] | None = None,
                 max_evaluations: int = 200) -> PhysicalModel:
    """Fit a physical structure to experiments by output error.

    Parameters
    ----------
    experiments : Experiment or list of Experiment
        Records that start at rest (``u`` in volts, or the mechanical structure's input
        units; ``y`` the speed as ``structure.measurement`` says). A record with ``i``
        (the measured current) adds the current channel; give it for all records or none.
    structure : Structure or {"motor", "mechanical"}
        The model; a name means that structure with its defaults (the linear motor).
    known : dict, optional
        Parameters to hold at given values, e.g. ``{"R": 2.1}`` (an ohmmeter reading);
        ``Kt`` or ``Kv`` (rpm/V) may stand for ``K``.
    true : dict, optional
        The true parameters (a simulated rig): compared in the result, and the Cramér–Rao
        bound is evaluated there.
    start : dict, optional
        Start values overriding the automatic ones.
    max_evaluations : int
        Most simulations the optimiser may spend.

    Returns
    -------
    PhysicalModel

    Raises
    ------
    ValueError
        Bad structure, known values, mixed current channels, or no linear start.

    Examples
    --------
    >>> import numpy as np
    >>> from motorid.ident import Experiment
    >>> from motorid.ident.physical import Structure, fit_physical, simulate_physical
    >>> truth = {"R": 3.0, "L": 1.5e-3, "K": 0.1, "J": 2e-4, "b": 1e-5}
    >>> u = np.repeat(np.random.default_rng(0).choice([3.0, 9.0], 100), 10)
    >>> y = simulate_physical(Structure(), truth, u, 1e-3)
    >>> m = fit_physical(Experiment(u, y, 1e-3), known={"R": 3.0, "L": 1.5e-3})
    >>> print(f"K = {m['K'].value:.4f} ± {m['K'].std:.4f}, J = {m['J'].value:.3e}")
    K = 0.1000 ± 0.0001, J = 2.000e-04
    >>> fit_physical(Experiment(u, y, 1e-3))["R"].status
    'not determined'
    """
    t_start = time.perf_counter()
    if isinstance(structure, str):
        structure = Structure(kind=structure)
    if not isinstance(structure, Structure):
        raise ValueError(f"structure must be a Structure or 'motor'/'mechanical', got "
                         f"{type(structure).__name__}")
    items = as_experiments(experiments)
    expanded: list[Experiment] = []
    for e in items:
        expanded.extend(list(e) if e.is_batch else [e])
    items = expanded
    dt = items[0].dt
    with_i = [e.i is not None for e in items]
    if any(with_i) and not all(with_i):
        missing = [j for j, w in enumerate(with_i) if not w]
        raise ValueError(f"experiments {missing[:5]} have no current but others do; give the "
                         "current (i=...) for every experiment or for none")
    has_current = all(with_i)
    if has_current and structure.kind != "motor":
        raise ValueError("the mechanical structure has no current channel; drop i=...")
    for j, e in enumerate(items):
        if e.n_samples < 3:
            raise ValueError(f"experiments[{j}] has {e.n_samples} samples; a fit needs ≥ 3")
    known = normalise_known(structure, known)
    free = tuple(n for n in structure.parameters if n not in known)
    batches = _batches(items)

    p0 = _start(items, batches, structure, known, has_current)
    if start:
        for n, v in start.items():
            if n not in p0:
                raise ValueError(f"start value for {n!r}: not a parameter of this structure")
            p0[n] = float(v)
    info = structure.info
    scale = np.array([abs(p0[n]) if abs(p0[n]) > 0 else 1.0 for n in free])
    for q, n in enumerate(free):
        if info[n].sign == "any":
            torque = _torque_scale(structure, p0, batches)
            scale[q] = max(abs(p0[n]), 0.01 * torque)
    lower = np.array([1e-9 if info[n].sign == "positive" else
                      (0.0 if info[n].sign == "nonnegative" else -np.inf) for n in free])
    x0 = np.array([p0[n] for n in free]) / scale
    x0 = np.maximum(x0, np.where(np.isfinite(lower), lower + 1e-12, -np.inf))

    wy = float(np.sqrt(np.mean(np.concatenate([b.y.ravel() for b in batches]) ** 2))) or 1.0
    wi = (float(np.sqrt(np.mean(np.concatenate([b.i.ravel() for b in batches]) ** 2))) or 1.0
          ) if has_current else 1.0
    fixed = {n: known[n] for n in known}
    everything = _Problem(structure, batches, dt, free, fixed, scale, (wy, wi))
    # an exact symmetry of the model (a direction the data cannot see at all) is fixed by
    # holding one parameter of it at its start: the search then stays where the start put the
    # parameters the data cannot determine, and they are reported as such
    gauge = _gauge(everything, x0) if free else ()
    searched = tuple(n for n in free if n not in gauge)
    keep = np.array([n in searched for n in free], dtype=bool)
    problem = everything if not gauge else _Problem(
        structure, batches, dt, searched, {**fixed, **{n: p0[n] for n in gauge}},
        scale[keep], (wy, wi))
    x = x0[keep]
    nfev = 0
    status = "no free parameters"
    limited = False
    if searched:
        passes = 2 if has_current else 1
        for _ in range(passes):
            x, n_used, status, limited = _optimise(problem, x, lower[keep], max_evaluations)
            nfev += n_used
            if has_current:   # weight each channel by its residual spread, fit again
                r, _ = problem.evaluate(x)
                ch = problem.channels(r)
                sy = float(np.sqrt(np.mean(np.concatenate([a for a, _ in ch["speed"]]) ** 2)))
                si = float(np.sqrt(np.mean(np.concatenate([a for a, _ in ch["current"]]) ** 2)))
                # a residual below 1e-6 of the data's RMS is rounding: do not weight by it
                wy_new = max(problem.weights[0] * sy, 1e-6 * wy)
                wi_new = max(problem.weights[1] * si, 1e-6 * wi)
                problem.weights = (wy_new, wi_new)
                problem._cache = None
    point = problem.point(x)
    everything.weights = problem.weights
    everything.evaluations += problem.evaluations if problem is not everything else 0
    everything.switches += problem.switches if problem is not everything else 0
    return _assemble(structure, everything, point, known, free, dt, items, true, nfev, status,
                     time.perf_counter() - t_start, max_evaluations if limited else None)


def _gauge(problem: _Problem, x0: np.ndarray) -> tuple[str, ...]:
    """Parameters to hold so that no exact symmetry is left: for each direction the data
    cannot see at the start (channel blocks normalised, :data:`NULL_TOLERANCE`), the
    parameter with the largest share of it not yet held."""
    r, J = problem.evaluate(x0)
    blocks = []
    for pieces in problem.channels(r, J).values():
        Jc = np.concatenate([j for _, j in pieces])
        norm = np.linalg.norm(Jc, 2)
        if norm > 0:
            blocks.append(Jc / norm)
    if not blocks:
        return ()
    _, sv, Vt = np.linalg.svd(np.concatenate(blocks), full_matrices=False)
    null = Vt[sv < NULL_TOLERANCE * sv[0]]
    held: list[int] = []
    for v in null:
        order = np.argsort(-np.abs(v))
        held.append(next(int(q) for q in order if q not in held))
    return tuple(problem.free[q] for q in sorted(held))


STATISTICAL_TOLERANCE = 0.05
"""The search stops when two successive iterations each improve the fit by less than this
many standard errors: a cost decrease ``ΔF < ½ (0.05)² σ̂²`` (``σ̂²`` the residual variance,
``F = ½ Σ r²``). The criterion is piecewise smooth — it has kinks where a stick or a
break-away appears or vanishes — so its gradient need not vanish at the optimum, and the
trust region can shrink at a kink; neither then means "not converged"."""


class _StatisticalStop:
    """``least_squares`` callback: stop when iterations no longer improve the fit."""

    def __init__(self, problem: _Problem) -> None:
        self.problem = problem
        self.cost: float | None = None
        self.small = 0
        self.stopped = False

    def __call__(self, intermediate_result) -> None:
        cost = float(intermediate_result.cost)
        n = sum(b.y.shape[0] * (b.y.shape[1] - self.problem.k0) *
                (2 if b.i is not None else 1) for b in self.problem.batches)
        sigma2 = 2.0 * cost / max(n - len(intermediate_result.x), 1)
        if self.cost is not None:
            reduction = self.cost - cost
            small = reduction < 0.5 * STATISTICAL_TOLERANCE**2 * sigma2
            self.small = self.small + 1 if small else 0
            if self.small >= 2:
                self.stopped = True
                raise StopIteration
        self.cost = cost


SEARCH_ROUNDS = 8
"""Most rounds of :func:`_optimise` (each a search in the subspace the data determine, with
the parameters held at their bounds that the fit pushes against)."""

BOUND_TOLERANCE = 1e-9
"""A parameter within this (scaled: a share of its start) of its bound is on it."""


def _held_on_bounds(J: np.ndarray, r: np.ndarray, on_bound: np.ndarray, sigma: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The Gauss–Newton step from a point where ``on_bound`` parameters are on their lower
    bounds, and which of those the step would push below it (held there): the step is taken
    in the directions the data determine (a standard deviation ``sigma / s`` below
    :data:`UNDETERMINED_RELATIVE_STD`; along the others a step is noise, not progress), the
    parameters pushing against their bounds are held, and the step is taken again without
    them, until none pushes."""
    P = J.shape[1]
    held = np.zeros(P, dtype=bool)
    while True:
        cols = ~held
        step = np.zeros(P)
        if cols.any():
            U, sv, Vt = np.linalg.svd(J[:, cols], full_matrices=False)
            with np.errstate(divide="ignore"):
                det = (sv > 0) & (sigma / np.where(sv > 0, sv, 1.0) < UNDETERMINED_RELATIVE_STD)
            step[cols] = -(Vt[det].T @ ((U[:, det].T @ r) / sv[det]))
        pushing = on_bound & ~held & (step < 0)
        if not pushing.any():
            return step, held
        held |= pushing


def _optimise(problem: _Problem, x0: np.ndarray, lower: np.ndarray, max_evaluations: int
              ) -> tuple[np.ndarray, int, str, bool]:
    """Minimise the criterion from ``x0`` (scaled coordinates); returns ``x``, evaluations,
    how the search ended, and whether it ended at ``max_evaluations``.

    The search runs in the subspace of the directions the data determine: the singular value
    decomposition of the Jacobian gives, for each direction, its standard deviation
    ``σ / s`` (``σ`` the residual spread, at least the noise floor); those below
    :data:`UNDETERMINED_RELATIVE_STD` of the scaled parameters are searched, by
    :func:`scipy.optimize.least_squares` (dogbox trust regions, the Jacobian from the
    sensitivities, the statistical stop), the others keep their values — a search along them
    would follow noise down a valley. As the residual falls, more directions are determined
    and the search continues in the larger subspace, until it no longer grows (with
    noise-free data: every direction).

    A parameter on its bound (a Coulomb friction of 0) that the fit pushes against is held
    there and the subspace is taken without it (:func:`_held_on_bounds`); one that reaches
    its bound during a search stops there (the search may still pull it back, its Jacobian
    column is kept), and when the search ends the next round holds it if the fit pushes
    against it. Without that, every direction of the subspace would carry a share of the
    parameter pinned at its bound, the search would see its steps fall short of their
    prediction, shrink its trust region and stop short of the optimum.
    """
    opts = dict(ftol=1e-12, xtol=1e-12, gtol=1e-12)
    x = np.asarray(x0, dtype=float)
    bounded = np.isfinite(lower)
    nfev = 0
    kept_before, held_before = 0, None
    message = "no direction is determined by the data"
    limited = False
    for _ in range(SEARCH_ROUNDS):
        r, J = problem.evaluate(x)
        sigma = max(math.sqrt(float(r @ r) / max(len(r) - len(x), 1)), problem.floor)
        on_bound = bounded & (x <= lower + BOUND_TOLERANCE)
        _, held = _held_on_bounds(J, r, on_bound, sigma)
        cols = ~held
        if not cols.any():
            break
        _, sv, Vt = np.linalg.svd(J[:, cols], full_matrices=False)
        with np.errstate(divide="ignore"):
            spread = np.where(sv > 0, sigma / np.where(sv > 0, sv, 1.0), np.inf)
        keep = (spread < UNDETERMINED_RELATIVE_STD) & (sv > NULL_TOLERANCE * sv[0])
        kept = int(keep.sum())
        # the same parameters held and no more directions determined than the last search
        # had: it ended where this one would
        same_bounds = held_before is not None and np.array_equal(held, held_before)
        if kept == 0 or (same_bounds and kept <= kept_before) or nfev >= max_evaluations:
            break
        kept_before, held_before = kept, held
        V = np.zeros((len(x), kept))
        V[cols] = Vt[keep].T
        base = x.copy()
        base[held] = lower[held]

        def at(z, base=base, V=V):
            return np.maximum(base + V @ z, lower)

        stop = _StatisticalStop(problem)
        res = least_squares(lambda z, at=at: problem.evaluate(at(z))[0], np.zeros(kept),
                            jac=lambda z, at=at, V=V: problem.evaluate(at(z))[1] @ V,
                            method="dogbox", x_scale="jac", callback=stop,
                            max_nfev=max(max_evaluations - nfev, 1), **opts)
        x, nfev = at(res.x), nfev + res.nfev
        if stop.stopped:
            how = (f"converged: the fit improved by less than {STATISTICAL_TOLERANCE:g} "
                   "standard errors in two iterations")
        elif res.status > 0:
            how = f"converged: {_plain(res.message)}"
        else:
            how = f"stopped at its limit of {max_evaluations} evaluations"
        held_names = [n for n, h in zip(problem.free, held, strict=True) if h]
        message = how + (f" (in the {kept} of {len(x)} directions the data determine)"
                         if kept < len(x) - len(held_names) else "") + (
            f" ({', '.join(held_names)} held at {'its' if len(held_names) == 1 else 'their'} "
            "bound)" if held_names else "")
        if res.status == 0:
            limited = True
            break
    return x, nfev, message, limited


def _plain(message: str) -> str:
    """scipy's termination message without its backquotes and full stop."""
    return message.replace("`", "").rstrip(".")


def _torque_scale(structure: Structure, p: Mapping[str, float], batches: list[_Batch]) -> float:
    umax = float(max(np.abs(b.u).max() for b in batches)) or 1.0
    if structure.kind == "motor":
        return abs(p["K"] * umax / p["R"])
    return abs(float(structure.input_gain) * umax)


def _assemble(structure, problem, point, known, free, dt, items, true, nfev, status, seconds,
              limit=None):
    """The model at ``point``: ± and identifiability; ``limit`` is the evaluation limit the
    search stopped at (``None``: it converged)."""
    P = len(free)
    r, J = problem.residuals(point, sensitivities=True) if P else problem.residuals(point, False)
    crb_point = point
    info = structure.info
    # relative scaling: a unit column means "this parameter changes by 100 %"
    rel = np.array([max(abs(point[n]), s) for n, s in zip(free, problem.scale, strict=True)])
    if P:
        Js = J * rel[None, :]
        # the directions no channel sees: each channel's block normalised, so that the test
        # does not depend on how the channels are weighted against each other
        blocks = []
        for pieces in problem.channels(r, Js).values():
            Jc = np.concatenate([j for _, j in pieces])
            norm = np.linalg.norm(Jc, 2)
            if norm > 0:
                blocks.append(Jc / norm)
        _, sv, Vt = np.linalg.svd(np.concatenate(blocks) if blocks else Js, full_matrices=False)
        null = sv < NULL_TOLERANCE * (sv[0] if sv.size and sv[0] > 0 else 1.0)
        keep = Vt[~null].T
        V_null = Vt[null]
        middle, whitened, noise = _noise_terms(problem, r, Js)
        W = _gram_factor(Js, keep)                      # H⁻¹ = W Wᵀ (scaled)
        Q = middle @ W
        Rq = np.linalg.qr(Q, mode="r") if Q.size else np.zeros((0, W.shape[1]))
        factor = rel[:, None] * (W @ Rq.T)              # cov = factor factorᵀ (physical)
        cov = factor @ factor.T
        # what a residual at the noise floor would leave (judging determinedness only)
        floor_factor = problem.floor * rel[:, None] * W
        floor_var = (floor_factor ** 2).sum(axis=1)
        # the Gauss–Newton step still left at this point, in physical units: a parameter it
        # would move by more than its standard error has not converged (one held at a bound
        # it pushes against stays there)
        sigma_eff = max(math.sqrt(float(r @ r) / max(len(r) - P, 1)), problem.floor)
        gn_step = _gauss_newton_step(Js, r, rel, point, free, info, sigma_eff) * rel
        if true is not None and all(n in true for n in structure.parameters):
            crb_point = {n: float(true[n]) for n in structure.parameters}
            _, Jt = problem.residuals(crb_point, True)
            _m, whitened, _n = _noise_terms(problem, r, Jt * rel[None, :])
        crb_factor = rel[:, None] * _gram_factor(whitened, keep)
        crb = crb_factor @ crb_factor.T
        on_null = (V_null ** 2).sum(axis=0) if V_null.size else np.zeros(P)
    else:
        cov = crb = None
        gn_step = factor = floor_factor = crb_factor = None
        on_null = np.zeros(0)
        _m, _w, noise = _noise_terms(problem, r, np.zeros((len(r), 0)))
        V_null = np.zeros((0, 0))
    # any share of an exact symmetry means the data cannot pin the parameter (an exact null
    # vector puts only rounding, about 1e-14, on the parameters it does not involve)
    structural = {n for q, n in enumerate(free) if on_null[q] > 1e-12}

    params: dict[str, Quantity] = {}
    practical: set[str] = set()
    unconverged: set[str] = set()
    for n in structure.parameters:
        pi = info[n]
        if n in known:
            params[n] = Quantity(n, pi.symbol, pi.unit, pi.description, known[n], None, "known",
                                 note="given")
            continue
        q = free.index(n)
        std = float(np.linalg.norm(factor[q]))
        crb_std = float(np.linalg.norm(crb_factor[q]))
        judged = max(std, math.sqrt(max(floor_var[q], 0.0)))
        value = point[n]
        if abs(gn_step[q]) > max(UNCONVERGED_STEP * judged, NOISE_FLOOR * abs(value)) \
                and n not in structural:
            unconverged.add(n)
            steps = f"one more step would move it by {abs(gn_step[q]) / judged:.0f} standard errors"
            why = (f"the search stopped at its limit of {limit} evaluations before converging "
                   f"along it ({steps}); allow more evaluations (max_evaluations) or give more "
                   "knowledge" if limit else
                   f"the search did not converge along it ({steps}); give more knowledge")
            params[n] = Quantity(n, pi.symbol, pi.unit, pi.description, None, None,
                                 "not determined", note=why)
            continue
        if n in structural:
            params[n] = Quantity(n, pi.symbol, pi.unit, pi.description, None, None,
                                 "not determined", note="the data cannot distinguish it (an "
                                 "exact symmetry of the model)")
            continue
        if pi.sign != "any" and judged > UNDETERMINED_RELATIVE_STD * max(abs(value),
                                                                          1e-300):
            practical.add(n)
            if value:
                why = f"the data determine it only to ±{100.0 * judged / abs(value):.0f} %"
            else:
                why = f"the data do not bound it away from 0 (± {judged:.2g} {pi.unit})"
            params[n] = Quantity(n, pi.symbol, pi.unit, pi.description, None, None,
                                 "not determined", note=why)
            continue
        # never a ± below what a residual at the noise floor leaves (data fitted to rounding)
        params[n] = Quantity(n, pi.symbol, pi.unit, pi.description, value, judged,
                             "estimated", crb_std)

    model = PhysicalModel(structure, dt, dict(point), params, {}, free, cov, crb, {}, {},
                          dict(known), covariance_factor=factor)
    derived = {}
    for name, (symbol, unit, desc, f, how) in derived_quantities(structure).items():
        value, std, ok, why = _derived(model, f, V_null, rel, factor, point, gn_step,
                                       floor_factor)
        crb_std = None
        if ok and crb_factor is not None:
            _, crb_std, _, _ = _derived(model, f, V_null, rel, crb_factor, crb_point)
        if ok and std is not None and value and std > UNDETERMINED_RELATIVE_STD * abs(value) \
                and not name.startswith("u_breakaway") and "offset" not in name:
            ok, why = False, f"the data determine it only to ±{100 * std / abs(value):.0f} %"
        derived[name] = Quantity(name, symbol, unit, desc, value if ok else None,
                                 std if ok else None,
                                 "estimated" if ok and std is not None else
                                 ("known" if ok else "not determined"),
                                 crb_std if ok else None, note=how if ok else why)
    undetermined = [n for n, q in params.items() if q.value is None]
    advice = _advice(structure, known, free, set(undetermined), bool(items[0].i is not None),
                     problem.batches)
    ident_info = {
        "null_dimension": int(V_null.shape[0]) if P else 0,
        "undetermined": undetermined,
        "structural": sorted(structural),
        "practical": sorted(practical),
        "unconverged": sorted(unconverged),
        "advice": advice,
        "summary": _summary(structure, params, derived, undetermined),
    }
    ch = problem.channels(r)
    fit_info: dict[str, Any] = {"experiments": len(items),
                                "samples": int(sum(e.n_samples for e in items)),
                                "evaluations": int(problem.evaluations), "nfev": int(nfev),
                                "switching_periods": int(problem.switches),
                                "optimizer": str(status), "converged": not unconverged,
                                "stopped_at_limit": limit is not None,
                                **({"evaluation_limit": int(limit)} if limit else {}),
                                "seconds": round(seconds, 3),
                                "noise": noise, "channels": {}}
    wy, wi = problem.weights
    for name, pieces in ch.items():
        w = wy if name == "speed" else wi
        e = np.concatenate([x for x, _ in pieces]) * w
        meas = np.concatenate([(b.y if name == "speed" else b.i)[:, problem.k0:].ravel()
                               for b in problem.batches])
        spread = float(np.linalg.norm(meas - meas.mean()))
        fit_info["channels"][name] = {
            "rmse": float(np.sqrt(np.mean(e ** 2))),
            "fit_percent": float(100.0 * (1.0 - np.linalg.norm(e) / spread)) if spread else None,
            "relative_error": float(np.linalg.norm(e) / (np.linalg.norm(meas) or 1.0)),
            "rows": int(e.size)}
    model = PhysicalModel(structure, dt, dict(point), params, derived, free, cov, crb,
                          ident_info, fit_info, dict(known), covariance_factor=factor)
    if true is not None:
        model = model.compare(true)
    return model


def _gauss_newton_step(Js: np.ndarray, r: np.ndarray, rel: np.ndarray,
                       point: Mapping[str, float], free: tuple[str, ...], info,
                       sigma: float) -> np.ndarray:
    """The Gauss–Newton step from ``point`` in the scaled coordinates of ``Js``, in the
    directions the data determine; a parameter on its bound (0) that the step would push
    below it is held there (:func:`_held_on_bounds`)."""
    on_bound = np.array([info[n].sign != "any" and point[n] <= 1e-8 * rel[q]
                         for q, n in enumerate(free)])
    return _held_on_bounds(Js, r, on_bound, sigma)[0]


def delta_method(model: PhysicalModel, f: Callable[[Mapping[str, float]], float]
                 ) -> tuple[float | None, float | None, bool]:
    """``f(point)`` with its standard deviation by the delta method; ``ok`` is False when
    ``f`` depends on an undetermined parameter."""
    p = model.point
    try:
        value = float(f(p))
    except (ZeroDivisionError, ValueError, KeyError, np.linalg.LinAlgError):
        return None, None, False
    if not math.isfinite(value):
        return None, None, False
    if not model.free or model.covariance is None:
        return value, None, not model.undetermined
    if not all(math.isfinite(p[n]) for n in model.free):
        return None, None, False   # read back from models.json: no covariance to carry
    rel = np.array([abs(p[n]) or 1e-9 for n in model.free])
    g = _gradient(f, p, model.free, rel)
    undetermined = set(model.undetermined)
    for q, n in enumerate(model.free):
        if n in undetermined and abs(g[q]) * rel[q] > 1e-9 * (abs(value) or 1.0):
            return value, None, False
    factor = model.covariance_factor
    if factor is None:
        w, V = np.linalg.eigh(np.asarray(model.covariance, dtype=float))
        factor = V * np.sqrt(np.clip(w, 0.0, None))
    return value, float(np.linalg.norm(g @ factor)), True


def _derived(model, f, V_null, rel, factor, at, gn=None, floor_factor=None):
    """A derived quantity ``f`` of the parameters: value, std (``‖∇f · factor‖``, the
    gradient at ``at``, the point the factor belongs to), determined?, and why not. With
    ``gn`` (the Gauss–Newton step left) and ``floor_factor`` (a residual at the noise floor),
    a quantity the step would still move by more than its standard error is not converged."""
    p = model.point
    try:
        value = float(f(p))
    except (ZeroDivisionError, ValueError, KeyError, np.linalg.LinAlgError):
        return None, None, False, "cannot be computed at this point"
    if not math.isfinite(value):
        return None, None, False, "not finite at this point"
    free = model.free
    if not free or factor is None:
        return value, None, True, None
    try:
        g = _gradient(f, at, free, rel)
    except (ZeroDivisionError, ValueError, np.linalg.LinAlgError):
        return value, None, False, "not differentiable at this point"
    g_rel = g * rel
    if V_null.size:
        along = np.abs(V_null @ g_rel)
        if np.any(along > 1e-6 * (np.linalg.norm(g_rel) + 1e-300)):
            return None, None, False, "depends on what the data cannot determine"
    if not np.any(g):
        return value, None, True, None
    std = float(np.linalg.norm(g @ factor))
    if gn is not None:
        std = max(std, float(np.linalg.norm(g @ floor_factor)))   # not below the noise floor
        if abs(float(g @ gn)) > max(UNCONVERGED_STEP * std, NOISE_FLOOR * abs(value)):
            return None, None, False, "the search did not converge along it"
    return value, std, True, None


def _advice(structure, known, free, undetermined, has_current, batches) -> list[str]:
    """What would determine the undetermined parameters, in plain sentences."""
    out: list[str] = []
    if not undetermined:
        return out
    u = np.concatenate([b.u.ravel() for b in batches])
    y = np.concatenate([b.y.ravel() for b in batches])
    magnitudes = np.unique(np.round(np.abs(u[np.abs(u) > 0]), 9))
    both_ways = bool((u > 0).any() and (u < 0).any() or (y > 0).any() and (y < 0).any())
    torques = {("none", False): "", ("none", True): " and the torque offset /a"}.get(
        (structure.friction, structure.offset), " and the friction torques /a")
    if structure.kind == "motor" and "R" in undetermined and not has_current:
        out.append("From voltage and speed alone a common scale is missing: R·a, L·a, J/a, "
                   f"b/a{torques} (K unchanged) give the same speed for any "
                   "a > 0. Give one of them — an ohmmeter reading of R is easiest (known "
                   "R=2.1, --known R=2.1) — or measure the current.")
    if structure.kind == "motor" and "K" in undetermined and not has_current:
        options = [n for n in ("K", "J", "b") if n not in known]
        if "L" not in known and "L" in undetermined:
            options.insert(0, "L")
        hint = ", ".join("Kv (rpm/V, from the datasheet)" if n == "K" else
                         ("b (b=0 when the viscous friction is small against the back-EMF "
                          "damping K²/R, as in most small motors)" if n == "b" else n)
                         for n in options)
        why = "the linear part of the speed gives only the gain and two poles, and " + (
            "the Coulomb friction acting on the shaft (at reversals and stops) did not "
            "separate them in these data" if structure.friction != "none" else
            "nothing else in this structure tells them apart")
        out.append("The split of the damping between the viscous friction b and the "
                   f"back-EMF damping K²/R is not determined: {why}. "
                   f"Give one of {hint}; or measure the current.")
    if structure.deadzone and len(magnitudes) == 1 and (undetermined - {"R", "L"}):
        out.append(f"The input takes one magnitude only (|u| = {magnitudes[0]:g}): a dead zone "
                   "then acts as an input gain and cannot be told from K, J, b and the "
                   "friction. Excite at two or more amplitudes (e.g. a PRBS between −4 V and "
                   "+9 V).")
    if structure.deadzone and structure.friction != "none" and not both_ways and \
            {"u_dz", "Fc", "Fc_pos", "Fc_neg"} & undetermined:
        out.append("The motor never reversed: the dead zone and the Coulomb friction then act "
                   "as one offset (their sum, the break-away voltage, is determined). Drive "
                   "both ways, or give one of them as known.")
    if not out and undetermined:
        out.append("Longer or richer excitation (both directions, several amplitudes, stops "
                   "and reversals) or a known value of one of them would determine them.")
    return out


def _summary(structure, params, derived, undetermined) -> str:
    if not undetermined:
        return "every parameter of the structure is determined"
    det = [n for n, q in params.items() if q.status == "estimated"]
    combos = [q.symbol for n, q in derived.items() if q.status == "estimated"]
    return (f"not determined: {', '.join(undetermined)}; determined: "
            f"{', '.join(det) or 'no parameter'}"
            + (f"; and the combinations {', '.join(combos)}" if combos else ""))
