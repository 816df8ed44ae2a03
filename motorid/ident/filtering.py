"""Batched linear filters from rest: ``1/A(q)`` and ``B(q)`` applied along the sample axis.

Signals are sample-major, shape ``(samples, groups, experiments)``, so that one time step
of every record is a contiguous array; every group has its own polynomial, shared by its
experiments. One group uses :func:`scipy.signal.lfilter`; many groups of short
records run one vectorised recursion over the samples; many groups of long records run
``lfilter`` per group, whichever costs fewer Python-level steps.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

__all__ = ["iir", "fir", "is_stable", "stabilize", "companion_roots", "denominators",
           "numerators", "simulate", "simulate_output", "transfer"]


def _as_groups(coef: np.ndarray, n_groups: int) -> np.ndarray:
    coef = np.asarray(coef, dtype=float)
    if coef.ndim == 1:
        coef = coef[None, :]
    if coef.shape[0] == 1 and n_groups > 1:
        coef = np.broadcast_to(coef, (n_groups, coef.shape[1]))
    return coef


def iir(a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Filter ``x`` by ``1/A(q)`` from rest: ``w_k = x_k − a1 w_{k−1} − … − a_n w_{k−n}``.

    Parameters
    ----------
    a : ndarray, shape (n + 1,) or (groups, n + 1)
        Monic denominators ``[1, a1, …, a_n]``.
    x : ndarray, shape (samples, groups, experiments)
        Sample-major signals (see the module docstring).

    Returns
    -------
    ndarray, shape of ``x``
    """
    x = np.ascontiguousarray(x, dtype=float)
    n, g, e = x.shape
    a = _as_groups(a, g)
    na = a.shape[1] - 1
    if na == 0:
        return x.copy()
    if _shared(a):
        return _lfilter(np.ones(1), a[0], x)
    # cost model: a vectorised recursion step per sample vs an lfilter call per group
    if n * na * (1.0 + 1e-3 * g * e) <= g * (5.0 + 2e-3 * e * n):
        w = np.empty_like(x)
        coeff = [np.ascontiguousarray(a[:, i][:, None]) for i in range(1, na + 1)]
        tmp = np.empty((g, e))
        for k in range(n):
            wk = w[k]
            np.copyto(wk, x[k])
            for i in range(1, min(na, k) + 1):
                np.multiply(coeff[i - 1], w[k - i], out=tmp)
                wk -= tmp
        return w
    out = np.empty_like(x)
    for j in range(g):
        out[:, j] = _lfilter(np.ones(1), a[j], x[:, j:j + 1])[:, 0]
    return out


def fir(b: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Apply ``B(q) = b_0 + b_1 q^{-1} + …`` (per group) to sample-major ``x`` from rest.

    Parameters
    ----------
    b : ndarray, shape (m,) or (groups, m)
        Coefficients by delay 0, 1, …, m − 1.
    x : ndarray, shape (samples, groups, experiments)
    """
    x = np.asarray(x, dtype=float)
    n, g, _e = x.shape
    b = _as_groups(b, g)
    out = np.empty_like(x)
    taps = [d for d in range(min(b.shape[1], n)) if np.any(b[:, d])]
    if not taps:
        out.fill(0.0)
        return out
    first = taps[0]
    out[:first] = 0.0
    np.multiply(b[:, first][:, None], x[: n - first], out=out[first:])
    tmp = np.empty_like(x) if len(taps) > 1 else None
    for d in taps[1:]:
        np.multiply(b[:, d][:, None], x[: n - d], out=tmp[: n - d])
        out[d:] += tmp[: n - d]
    return out


def _lfilter(b: np.ndarray, a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``lfilter`` along the sample axis (a single record runs as the faster 1-D case)."""
    n = x.shape[0]
    if x.size == n:
        return lfilter(b, a, x.reshape(n)).reshape(x.shape)
    return lfilter(b, a, x.reshape(n, -1), axis=0).reshape(x.shape)


def _shared(coef: np.ndarray) -> bool:
    return coef.shape[0] == 1 or bool(np.all(coef == coef[0]))


def transfer(b: np.ndarray, a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``B(q)/A(q) x`` from rest (one ``lfilter`` call when the groups share ``A`` and ``B``)."""
    x = np.asarray(x, dtype=float)
    g = x.shape[1]
    a = _as_groups(a, g)
    b = _as_groups(b, g)
    if _shared(a) and _shared(b):
        return _lfilter(b[0], a[0], x)
    return iir(a, fir(b, x))


def is_stable(a: np.ndarray) -> np.ndarray:
    """Whether every root of ``z^n + a1 z^{n−1} + … + a_n`` lies strictly inside the unit circle.

    Uses the Schur–Cohn step-down recursion, vectorised over the rows of ``a``
    (shape ``(groups, n + 1)``, monic).
    """
    a = np.atleast_2d(np.asarray(a, dtype=float))
    poly = a[:, 1:].copy()
    stable = np.all(np.isfinite(poly), axis=1)
    poly[~stable] = 0.0
    for n in range(poly.shape[1], 0, -1):
        k = poly[:, n - 1].copy()
        stable &= np.abs(k) < 1.0
        if n == 1:
            break
        denom = np.where(stable, 1.0 - k * k, 1.0)
        p = poly[:, : n - 1]
        rev = poly[:, n - 2:: -1] if n > 1 else p
        poly[:, : n - 1] = (p - k[:, None] * rev) / denom[:, None]
    return stable


def companion_roots(a: np.ndarray) -> np.ndarray:
    """Roots of each monic row ``[1, a1, …, a_n]`` (shape ``(groups, n)``, complex)."""
    a = np.atleast_2d(np.asarray(a, dtype=float))
    g, n1 = a.shape
    n = n1 - 1
    if n == 0:
        return np.zeros((g, 0), dtype=complex)
    c = np.zeros((g, n, n))
    c[:, 0, :] = -a[:, 1:]
    if n > 1:
        c[:, np.arange(1, n), np.arange(n - 1)] = 1.0
    return np.linalg.eigvals(c)


def _poly_from_roots(roots: np.ndarray) -> np.ndarray:
    g, n = roots.shape
    p = np.zeros((g, n + 1), dtype=complex)
    p[:, 0] = 1.0
    for i in range(n):
        p[:, 1: i + 2] = p[:, 1: i + 2] - roots[:, i: i + 1] * p[:, : i + 1]
    return p.real


def stabilize(a: np.ndarray) -> np.ndarray:
    """Reflect roots outside the unit circle to ``1/conj(z)`` (rows that need it only)."""
    a = np.atleast_2d(np.asarray(a, dtype=float)).copy()
    bad = ~is_stable(a)
    finite = np.all(np.isfinite(a), axis=1)
    fix = bad & finite
    if np.any(fix):
        r = companion_roots(a[fix])
        mag = np.abs(r)
        outside = mag >= 1.0
        r = np.where(outside, 0.99 * r / np.where(mag > 0, mag, 1.0) ** 2, r)
        a[fix] = _poly_from_roots(r)
    return a


def denominators(theta: np.ndarray, na: int) -> np.ndarray:
    """``[1, a1, …, a_na]`` for each row of ``theta`` (shape ``(groups, p)``)."""
    theta = np.atleast_2d(theta)
    return np.concatenate([np.ones((theta.shape[0], 1)), theta[:, :na]], axis=1)


def numerators(theta: np.ndarray, na: int, nk: int) -> np.ndarray:
    """``[0]*nk + [b1 … b_nb]`` (by delay) for each row of ``theta``."""
    theta = np.atleast_2d(theta)
    return np.concatenate([np.zeros((theta.shape[0], nk)), theta[:, na:]], axis=1)


def simulate(theta: np.ndarray, na: int, nk: int, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free output ``B/A u`` from rest of each group, and ``w = u/A`` on the way.

    Returns
    -------
    y_sim, w : ndarray, shape of ``u`` (samples, groups, experiments)
    """
    w = iir(denominators(theta, na), u)
    return fir(numerators(theta, na, nk), w), w


def simulate_output(theta: np.ndarray, na: int, nk: int, u: np.ndarray) -> np.ndarray:
    """Noise-free output ``B/A u`` from rest of each group (sample-major)."""
    return transfer(numerators(theta, na, nk), denominators(theta, na), u)
