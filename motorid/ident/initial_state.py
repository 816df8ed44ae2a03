"""Records that do not start at rest: their initial state, estimated and projected out.

A record that starts with the motor already moving (the piece after a lost sample, a file
cut from a longer run) adds to its output, on the rows ``k ≥ k0`` a fit uses, the free
response of the model: a solution of ``A(q) t_k = 0``. Those solutions are the span of the
``na`` sequences ``g_j = q^{−j} g``, ``j = 0 … na − 1``, with ``g = (1/A) δ_{k0−na}`` (the
impulse response of ``1/A`` started ``na`` samples before the first row), so

    y = B/A u + G c + e,        G = [g_0 … g_{na−1}]    (rows k ≥ k0)

with ``c`` (``na`` numbers per record) unknown. For a given ``θ`` the best ``c`` is a small
least-squares problem, and the estimators eliminate it (variable projection, with
Kaufman's Jacobian): the output-error normal equations of ``θ`` become
``Σ ψᵀψ − Σ_r (Gᵀψ)ᵀ (GᵀG)⁻¹ (Gᵀψ)`` over records ``r``, the instrument sums of SRIV
likewise. Nothing then treats a moving motor as one at rest.

Signals here are sample-major, ``(samples, groups, experiments)``; a *free mask* of shape
``(groups, experiments)`` marks the records whose initial state is estimated.
"""

from __future__ import annotations

import numpy as np

from motorid.ident.filtering import iir
from motorid.ident.regressors import Column, lagged_products

__all__ = ["free_records", "transient_basis", "basis_columns", "fit_transient",
           "projection_correction", "sum_over_groups"]


def free_records(free: np.ndarray | None) -> tuple[np.ndarray, np.ndarray] | None:
    """``(groups, experiments)`` index arrays of the records marked in ``free`` (None if none)."""
    if free is None:
        return None
    gi, ei = np.nonzero(free)
    if gi.size == 0:
        return None
    return gi, ei


def transient_basis(a: np.ndarray, gi: np.ndarray, n: int, k0: int) -> np.ndarray:
    """``g = (1/A) δ_{k0−na}`` of each selected record, shape ``(n, records, 1)``.

    Parameters
    ----------
    a : ndarray, shape (groups, na + 1)
        Monic denominators of every group.
    gi : ndarray of int
        The group of each selected record.
    n, k0 : int
        Record length and first row.
    """
    na = a.shape[1] - 1
    delta = np.zeros((n, len(gi), 1))
    delta[k0 - na] = 1.0
    return iir(a[gi], delta)


def basis_columns(index: int, na: int) -> list[Column]:
    """The columns ``g_j = q^{−j} g`` (``j < na``) of signal ``index``."""
    return [(index, j, 1.0) for j in range(na)]


def _gram_inverse(m: np.ndarray) -> np.ndarray:
    """Pseudo-inverses of the ``(na, na, records)`` Gram matrices of the bases.

    A pole at ``z = 0`` leaves nothing of its free response on the rows (its column is
    zero); the pseudo-inverse simply leaves that direction out.
    """
    mm = np.moveaxis(m, -1, 0)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        return np.linalg.pinv(mm, rcond=1e-12, hermitian=True)


def fit_transient(g: np.ndarray, e: np.ndarray, k0: int, na: int) -> np.ndarray:
    """The least-squares free response ``G c`` of each record to its residual ``e``.

    Parameters
    ----------
    g : ndarray, shape (n, records, 1)
        :func:`transient_basis`.
    e : ndarray, shape (n, records)
        Residual of the simulation from rest (only rows ``k ≥ k0`` are fitted).

    Returns
    -------
    ndarray, shape (n, records)
        ``Σ_j c_j g[k − j]`` at every sample (zero before ``k0 − na``).
    """
    n, p, _ = g.shape
    signals = [g, e.reshape(n, p, 1)]
    cols = basis_columns(0, na)
    s = lagged_products(signals, cols, cols + [(1, 0, 1.0)], k0, sample_major=True)
    inv = _gram_inverse(s[:, :na])                       # (records, na, na)
    c = np.einsum("pjl,lp->pj", inv, s[:, na])           # (records, na)
    t = np.zeros((n, p))
    for j in range(na):
        t[j:] += c[:, j] * g[: n - j, :, 0]
    return t


def projection_correction(signals: list[np.ndarray], basis: int, rows: list[Column],
                          cols: list[Column], k0: int, na: int) -> np.ndarray:
    """``(Gᵀ R)ᵀ (GᵀG)⁻¹ (Gᵀ C)`` of each record, for column sets ``R`` (rows) and ``C``.

    Subtracting it from ``Σ R Cᵀ`` of a record gives the sums of ``R`` and ``C`` projected
    on the complement of the record's free responses.

    Parameters
    ----------
    signals : list of ndarray, each (n, records, 1)
        The signals of the selected records; ``signals[basis]`` is :func:`transient_basis`.
    rows, cols : list of Column
    k0, na : int

    Returns
    -------
    ndarray, shape (len(rows), len(cols), records)
    """
    gcols = basis_columns(basis, na)
    gr = lagged_products(signals, gcols, rows, k0, sample_major=True)       # (na, R, P)
    gc = lagged_products(signals, gcols, cols + gcols, k0, sample_major=True)
    inv = _gram_inverse(gc[:, len(cols):])                                  # (P, na, na)
    x = np.einsum("pjl,lcp->pjc", inv, gc[:, : len(cols)])                  # (P, na, C)
    return np.einsum("jrp,pjc->rcp", gr, x)


def sum_over_groups(per_record: np.ndarray, gi: np.ndarray, n_groups: int) -> np.ndarray:
    """Sum ``(…, records)`` values into ``(…, groups)`` by each record's group."""
    out = np.zeros(per_record.shape[:-1] + (n_groups,))
    np.add.at(np.moveaxis(out, -1, 0), gi, np.moveaxis(per_record, -1, 0))
    return out
