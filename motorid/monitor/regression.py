"""The monitor's model structure and its rows, built block by block in bounded memory.

The monitored model is motorid's ARX structure of orders ``(na, nb, nk)`` with one more
column, the direction of drive ``s(k) = sgn u(k − nk)``::

    y(k) + a₁ y(k−1) + … + a_na y(k−na) = b₁ u(k−nk) + … + b_nb u(k−nk−nb+1) + c · s(k) + e(k)

``c`` carries what a rig adds to the linear motor while the shaft turns the way it is
driven: the Coulomb friction and the driver's dead zone (both constant torques then, so the
structure is exact for the rig of :mod:`motorid.rig` as long as the shaft keeps turning the
way it is driven). Rows where the inputs or outputs of the lags change sign, or where the
input is zero, are left out: there the shaft may stick, and no linear model holds.

The instruments are the baseline model's noise-free output ``x̂`` simulated from the input
alone (a function of ``u`` only, so they are uncorrelated with the measurement noise, and
the instrumental-variable estimate is consistent whatever the noise's colour and whatever
the input's spectrum). The same simulation gives the baseline's simulation residual
``y − x̂`` and its sensitivity ``∂x̂/∂θ`` for the sequential test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

__all__ = ["Structure", "Rows", "RowBuilder", "warmup_samples"]


@dataclass(frozen=True)
class Structure:
    """Orders of the monitored model: ``na, nb, nk`` and the drive-direction column."""

    na: int
    nb: int
    nk: int

    def __post_init__(self) -> None:
        if self.na < 1 or self.nb < 1 or self.nk < 0:
            raise ValueError(f"orders must have na ≥ 1, nb ≥ 1, nk ≥ 0; got "
                             f"({self.na}, {self.nb}, {self.nk})")

    @property
    def n_params(self) -> int:
        """``na + nb + 1``."""
        return self.na + self.nb + 1

    @property
    def lags(self) -> int:
        """Samples of history a row needs."""
        return max(self.na, self.nk + self.nb - 1, self.nk)

    @property
    def names(self) -> list[str]:
        """Parameter names: ``a1 … b1 … c``."""
        return ([f"a{i}" for i in range(1, self.na + 1)]
                + [f"b{i}" for i in range(1, self.nb + 1)] + ["c"])

    def polynomials(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(den, num_u, num_s)`` of ``x̂ = num_u/den · u + num_s/den · sgn u``."""
        theta = np.asarray(theta, dtype=float)
        den = np.r_[1.0, theta[:self.na]]
        num_u = np.r_[np.zeros(self.nk), theta[self.na:self.na + self.nb]]
        num_s = np.r_[np.zeros(self.nk), theta[-1]]
        return den, num_u, num_s


def _run_lengths(ok: np.ndarray, before: int) -> np.ndarray:
    """For each entry, how many consecutive ``ok`` entries end there (``before`` carried in
    from earlier blocks)."""
    n = len(ok)
    idx = np.arange(1, n + 1)
    last_bad = np.maximum.accumulate(np.where(ok, 0, idx))
    runs = idx - last_bad
    first = last_bad == 0  # no bad entry yet in this block: the run continues from before
    return np.where(first, runs + before, runs)


def warmup_samples(structure: Structure, theta: np.ndarray, decay: float = 1e-8) -> int:
    """Samples after a (re)start until the simulated output has forgotten its initial state
    to ``decay`` (from the slowest pole of ``theta``): far below the noise of a block mean,
    which the sequential test compares it with."""
    den = structure.polynomials(theta)[0]
    radius = float(np.max(np.abs(np.roots(den)))) if len(den) > 1 else 0.0
    if radius >= 1.0:
        raise ValueError(f"the baseline model is unstable (pole radius {radius:.6g}); it "
                         "cannot be simulated to monitor against")
    if radius <= 0.0:
        return structure.lags
    return max(structure.lags, int(math.ceil(math.log(decay) / math.log(radius))))


@dataclass
class Rows:
    """The rows of one block: regressors ``phi`` and instruments ``z`` (n × p), the output
    ``y``, the baseline's simulated output ``xhat`` and its sensitivity ``psi`` (n × p), and
    which rows the model holds for (``valid``)."""

    phi: np.ndarray
    z: np.ndarray
    y: np.ndarray
    xhat: np.ndarray
    psi: np.ndarray
    valid: np.ndarray


class RowBuilder:
    """Turns consecutive samples into :class:`Rows`, carrying lags and filter states.

    Parameters
    ----------
    structure : Structure
    theta0 : array_like
        The baseline model (``na + nb + 1`` parameters) whose simulation gives the
        instruments.
    settle : bool
        Leave out the rows after a (re)start until the simulation has forgotten its initial
        state (:func:`warmup_samples`); ``False`` for pieces that start from rest, as a
        study's experiments do.
    """

    def __init__(self, structure: Structure, theta0: np.ndarray, settle: bool = True) -> None:
        self.structure = structure
        self.theta0 = np.asarray(theta0, dtype=float)
        if self.theta0.shape != (structure.n_params,):
            raise ValueError(f"theta0 has {self.theta0.size} parameters; the structure needs "
                             f"{structure.n_params}")
        self.den, self.num_u, self.num_s = structure.polynomials(self.theta0)
        self.warmup = (warmup_samples(structure, self.theta0) if settle
                       else structure.lags)
        self.restart()

    def restart(self) -> None:
        """Forget the history (after a gap in the samples): the next rows wait for lags and
        for the simulation to settle."""
        L = self.structure.lags
        p = self.structure.n_params
        self._u = np.zeros(L)
        self._y = np.zeros(L)
        self._x = np.zeros(L)
        self._have = 0
        self._held = 0
        self._zu = np.zeros(max(len(self.den), len(self.num_u)) - 1)
        self._zs = np.zeros(max(len(self.den), len(self.num_s)) - 1)
        self._zpsi = np.zeros((p, len(self.den) - 1))

    def rows(self, u: np.ndarray, y: np.ndarray) -> Rows:
        """The rows of the next ``len(u)`` samples."""
        st = self.structure
        na, nb, nk, L = st.na, st.nb, st.nk, st.lags
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        n = len(u)
        sgn = np.sign(u)
        xu, self._zu = lfilter(self.num_u, self.den, u, zi=self._zu)
        xs, self._zs = lfilter(self.num_s, self.den, sgn, zi=self._zs)
        x = xu + xs
        eu = np.r_[self._u, u]
        ey = np.r_[self._y, y]
        ex = np.r_[self._x, x]
        idx = np.arange(L, L + n)
        p = st.n_params
        phi = np.empty((n, p))
        z = np.empty((n, p))
        for i in range(1, na + 1):
            phi[:, i - 1] = -ey[idx - i]
            z[:, i - 1] = -ex[idx - i]
        for i in range(1, nb + 1):
            col = eu[idx - nk - i + 1]
            phi[:, na + i - 1] = col
            z[:, na + i - 1] = col
        s = np.sign(eu[idx - nk])
        phi[:, -1] = s
        z[:, -1] = s
        valid = s != 0
        for i in range(1, nb + 1):
            valid &= np.sign(eu[idx - nk - i + 1]) == s
        for i in range(1, na + 1):
            valid &= np.sign(ey[idx - i]) == s
        # lags from before a restart are not there; and wherever the model did not hold
        # (a restart, a stretch at zero or reversing), the simulation's error takes
        # `warmup` samples to die away: a row counts after that many that held
        position = self._have + np.arange(n)
        valid &= position >= L
        held = _run_lengths(valid, self._held)
        self._held = int(held[-1]) if n else self._held
        valid &= held > self.warmup
        psi = np.empty((n, p))
        for j in range(p):
            psi[:, j], self._zpsi[j] = lfilter([1.0], self.den, z[:, j], zi=self._zpsi[j])
        self._u = eu[-L:].copy()
        self._y = ey[-L:].copy()
        self._x = ex[-L:].copy()
        self._have += n
        return Rows(phi, z, y, x, psi, valid)
