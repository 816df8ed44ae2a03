"""Exact event times of Coulomb friction: when a moving shaft reaches zero speed, and when a
stuck one breaks away.

Shared by the simulated rig (:mod:`motorid.rig`) and the physical estimator's simulation
(:mod:`motorid.ident.physical.simulate`), so that both integrate the same continuous-time
model: between events the linear dynamics are exact (zero-order hold), and each event is
placed at its own instant inside the substep where it is detected.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["expm_small", "crossing_time", "breakaway_time"]


def expm_small(M: np.ndarray) -> np.ndarray:
    """``e^M`` by scaling and squaring a 14-term Taylor series (``‖M‖/2^s ≤ 1/8``, truncation
    below 1e-22): fast and exact to rounding for the small matrices of a motor model."""
    norm = float(np.abs(M).sum(axis=0).max()) if M.size else 0.0
    squarings = max(0, int(math.ceil(math.log2(norm / 0.125)))) if norm > 0.125 else 0
    X = M / 2.0**squarings
    term = np.eye(M.shape[0])
    out = term.copy()
    for j in range(1, 15):
        term = term @ X / j
        out += term
    for _ in range(squarings):
        out = out @ out
    return out


def _state_at(A: np.ndarray, g: np.ndarray, x0: np.ndarray, t: float) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """``x(t)`` and ``ẋ(t)`` of ``ẋ = A x + g`` (``g`` constant) from ``x0``."""
    n = A.shape[0]
    Z = np.zeros((n + 1, n + 1))
    Z[:n, :n] = A * t
    Z[:n, n] = g * t
    E = expm_small(Z)
    x = E[:n, :n] @ x0 + E[:n, n]
    return x, A @ x + g


def crossing_time(A: np.ndarray, g: np.ndarray, x0: np.ndarray, index: int,
                  t_max: float) -> float:
    """The first ``t`` in ``(0, t_max]`` at which ``x(t)[index] = 0`` under ``ẋ = A x + g``.

    ``x0[index]`` and ``x(t_max)[index]`` must not have the same strict sign (the caller saw
    the crossing at the end of a substep). One state: in closed form. Two: safeguarded
    Newton iterations on the modal solution ``x_ss + Σ c_j e^{λ_j t}``, or on the matrix
    exponential where the modes are (nearly) defective; to rounding.
    """
    x0 = np.asarray(x0, dtype=float)
    f0 = float(x0[index])
    if f0 == 0.0:
        return 0.0
    n = A.shape[0]
    if n == 1:
        a, b = float(A[0, 0]), float(g[0])
        if a == 0.0:
            t = -f0 / b if b != 0.0 else t_max
        else:
            ratio = b / (b + a * f0)          # e^{a t} = −x_ss / (x0 − x_ss), x_ss = −b/a
            t = math.log(ratio) / a if ratio > 0 else t_max
        return float(min(max(t, 0.0), t_max))
    lam, V = np.linalg.eig(A)
    modal = n == 2 and abs(lam[0] - lam[1]) > 1e-6 * (abs(lam[0]) + abs(lam[1])) \
        and np.linalg.cond(V) < 1e8 and np.all(lam != 0)
    if modal:
        x_ss = -np.linalg.solve(A, g)
        c = np.linalg.solve(V, x0 - x_ss) * V[index]
        w_ss = float(x_ss[index])

        def value(t):
            e = np.exp(lam * t)
            return float((w_ss + c @ e).real), float(((c * lam) @ e).real)
    else:
        def value(t):
            x, dx = _state_at(A, g, x0, t)
            return float(x[index]), float(dx[index])
    lo, hi = 0.0, float(t_max)
    f_hi, _ = value(hi)
    if f_hi == 0.0 or f_hi * f0 > 0:
        return hi
    f_lo = f0
    t = hi * f0 / (f0 - f_hi)                       # secant start
    for _ in range(60):
        f, df = value(t)
        if f == 0.0:
            return t
        if f * f_lo > 0:
            lo, f_lo = t, f
        else:
            hi = t
        step = t - f / df if df != 0.0 else -1.0
        t_new = step if lo < step < hi else 0.5 * (lo + hi)
        if abs(t_new - t) <= 4e-16 * max(t_max, 1e-300):
            return t_new
        t = t_new
    return t


def breakaway_time(i0: float, i_ss: float, i_edge: float, tau_e: float) -> float:
    """When a stuck motor's current ``i(t) = i_ss + (i0 − i_ss) e^{−t/τe}`` reaches
    ``i_edge`` (the current whose torque equals the stiction band's edge)."""
    return tau_e * math.log((i0 - i_ss) / (i_edge - i_ss))
