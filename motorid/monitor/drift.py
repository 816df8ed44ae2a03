"""The drift tests and their thresholds from a false-alarm rate.

Two tests run side by side:

- **The parameter test** compares each window's estimate with the baseline's, using both
  covariances: ``d² = (θ̂_w − θ̂₀)ᵀ (P_w + P₀)⁻¹ (θ̂_w − θ̂₀)``, χ² with ``p`` degrees of
  freedom when nothing changed *on average over baselines*. For one user's baseline it is
  not: the baseline's own error ``δ₀ = θ̂₀ − θ`` is the same in every window of the run, so
  ``d²`` is non-central, and a window that knows a direction better than the baseline
  (most do, in their best direction) measures mostly ``δ₀`` there. The threshold therefore
  allows baseline errors up to ``κ`` of the baseline's σ in every direction
  (``δ₀ᵀ P₀⁻¹ δ₀ ≤ κ²``, the same set the CUSUM's ``κ β`` allowance tolerates): in the
  coordinates where ``P₀`` is the identity, with ``λᵢ ≥ 1`` the eigenvalues of the whitened
  ``P_w + P₀`` the test keeps, ``d² = Σ xᵢ²`` with independent
  ``xᵢ ~ N(−vᵢᵀδ₀/√λᵢ, (λᵢ − 1)/λᵢ)``, whose tail is bounded by that of the non-central χ²
  with ``q`` degrees of freedom and non-centrality ``κ² / min λᵢ``. A test runs every hop;
  by the union bound, a per-test level of ``rate · hop`` keeps its false alarms at or below
  ``rate`` (overlapping windows make the tests dependent, which only lowers the true rate).
- **The sequential test** is a two-sided CUSUM on the baseline model's simulation residual
  ``y − x̂`` averaged over blocks. Each block mean ``m_j`` is scaled by its noise ``σ_j``
  (measured on the baseline session), and the baseline's own uncertainty, projected on the
  block (``β_j = √(ψ̄_jᵀ P₀ ψ̄_j)``, ``ψ = ∂x̂/∂θ``), is allowed for with ``κ β_j``, so that
  an imperfect baseline does not drive the sums::

      S⁺ = max(0, S⁺ + (m_j − κ β_j)/σ_j − k),   S⁻ = max(0, S⁻ + (−m_j − κ β_j)/σ_j − k)

  Its threshold ``h`` makes the in-control run length (Siegmund's approximation for a
  CUSUM of unit-variance Gaussian increments) equal to one false alarm per ``1/rate``.

The user's rate is for the monitor as a whole: each test gets half of it
(:data:`TEST_SHARE`), so that together they raise no more than the chosen rate.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq
from scipy.stats import chi2, ncx2

__all__ = ["parse_rate", "chi2_threshold", "cusum_threshold", "mahalanobis",
           "resolved_distance", "Cusum",
           "CUSUM_ALLOWANCE", "BASELINE_ALLOWANCE", "TEST_SHARE"]

CUSUM_ALLOWANCE = 0.5
"""``k``: the CUSUM is tuned to a shift of one noise σ of a block mean."""

BASELINE_ALLOWANCE = 3.0
"""``κ``: baseline errors up to 3 of its σ (in every direction, ``δ₀ᵀ P₀⁻¹ δ₀ ≤ κ²``) are
not taken for drift, by either test."""

TEST_SHARE = 0.5
"""Each of the two tests gets half the chosen false-alarm rate."""

_UNITS = {"s": 1.0, "min": 60.0, "h": 3600.0, "day": 86400.0, "d": 86400.0,
          "week": 604800.0}


def parse_rate(text: str) -> float:
    """A false-alarm rate such as ``1/day``, ``2/week``, ``0.5/h``, in alarms per second.

    Raises
    ------
    ValueError
        Not ``COUNT/UNIT`` with a unit of s, min, h, day or week.

    Examples
    --------
    >>> parse_rate("1/day") * 86400
    1.0
    """
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:e-?[0-9]+)?)\s*/\s*([0-9]*\.?[0-9]*)\s*"
                     r"([a-z]+)\s*", text.lower())
    if not m or m.group(3) not in _UNITS:
        raise ValueError(f"false-alarm rate {text!r} is not COUNT/UNIT such as 1/day, "
                         "2/week or 1/h (units: s, min, h, day, week)")
    count = float(m.group(1))
    per = float(m.group(2)) if m.group(2) else 1.0
    if not count > 0 or not per > 0:
        raise ValueError(f"false-alarm rate {text!r} must be above zero, such as 1/day")
    return count / (per * _UNITS[m.group(3)])


def chi2_threshold(rate: float, hop: float, p: int, noncentrality: float = 0.0) -> float:
    """The ``d²`` threshold of a test every ``hop`` s at ``rate`` false alarms per s.

    ``noncentrality`` is the largest the baseline's error can make ``d²``'s (the module
    docstring's ``κ² / min λᵢ``); 0 gives the central χ² of a baseline known exactly.
    """
    alpha = min(rate * hop, 0.5)
    if noncentrality > 0:
        return float(ncx2.isf(alpha, p, noncentrality))
    return float(chi2.isf(alpha, p))


def _siegmund_arl(h: float, k: float) -> float:
    b = h + 1.166
    return (math.exp(2 * k * b) - 2 * k * b - 1) / (2 * k * k)


def cusum_threshold(rate: float, block: float, k: float = CUSUM_ALLOWANCE) -> float:
    """``h`` of a two-sided CUSUM of one increment every ``block`` s at ``rate`` false
    alarms per s (each side gets half the rate)."""
    arl = 2.0 / (rate * block)
    if _siegmund_arl(0.0, k) >= arl:
        return 0.0
    return float(brentq(lambda h: math.log(_siegmund_arl(h, k)) - math.log(arl), 0.0, 200.0))


def resolved_distance(theta: np.ndarray, cov: np.ndarray, theta0: np.ndarray,
                      cov0: np.ndarray, max_ratio: float) -> tuple[float, int, float]:
    """``d²`` in the directions the window resolves, how many there are, and the smallest
    of their ``λᵢ`` (how much of ``d²`` the baseline's own error can be, module docstring).

    In the coordinates where the baseline's covariance is the identity, the directions
    (eigenvectors of ``P₀^{-1/2} (P + P₀) P₀^{-T/2}``) whose variance is at most
    ``1 + max_ratio`` times the baseline's are kept: ``d² = Σ (vᵢᵀ Δ)² / λᵢ`` over them, χ²
    with as many degrees of freedom. A direction the input does not excite (an idle motor, a
    dither too small for one of the poles) has a huge variance, carries no information, and
    is left out rather than allowed to spread a poorly estimated parameter's tails into the
    test.
    """
    d = np.asarray(theta, float) - np.asarray(theta0, float)
    try:
        low = np.linalg.cholesky(np.asarray(cov0, float))
        dw = np.linalg.solve(low, d)
        sw = np.linalg.solve(low, np.linalg.solve(low, np.asarray(cov) + cov0).T)
        lam, vec = np.linalg.eigh(0.5 * (sw + sw.T))
    except np.linalg.LinAlgError:
        return math.nan, 0, math.nan
    keep = (lam > 0) & (lam <= 1.0 + max_ratio)
    if not keep.any():
        return math.nan, 0, math.nan
    proj = vec[:, keep].T @ dw
    return (float(np.sum(proj * proj / lam[keep])), int(keep.sum()),
            float(np.min(lam[keep])))


def mahalanobis(theta: np.ndarray, cov: np.ndarray, theta0: np.ndarray,
                cov0: np.ndarray) -> float:
    """``d² = Δᵀ (P + P₀)⁻¹ Δ`` of ``Δ = θ − θ₀`` (``inf`` when singular)."""
    d = np.asarray(theta, float) - np.asarray(theta0, float)
    try:
        return float(d @ np.linalg.solve(np.asarray(cov) + np.asarray(cov0), d))
    except np.linalg.LinAlgError:
        return math.inf


@dataclass
class Cusum:
    """The two-sided CUSUM of the module docstring (``h`` from :func:`cusum_threshold`)."""

    h: float
    k: float = CUSUM_ALLOWANCE
    kappa: float = BASELINE_ALLOWANCE
    upper: float = 0.0
    lower: float = 0.0

    def update(self, mean: float, sigma: float, beta: float) -> bool:
        """Add one block; whether either side is above ``h`` now."""
        self.upper = max(0.0, self.upper + (mean - self.kappa * beta) / sigma - self.k)
        self.lower = max(0.0, self.lower + (-mean - self.kappa * beta) / sigma - self.k)
        return self.statistic > self.h

    @property
    def statistic(self) -> float:
        """The larger side."""
        return max(self.upper, self.lower)

    def reset(self) -> None:
        """Start again from zero (after an alarm)."""
        self.upper = self.lower = 0.0
