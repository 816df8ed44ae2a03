"""The baseline: a session of the healthy motor, fitted in the monitor's structure.

The baseline session's samples (a ``motorid run`` study) are fitted with the structure of
:mod:`motorid.monitor.regression`: least squares first, then instrumental variables twice,
each time with the instruments simulated from the previous estimate; its covariance is the
same HAC covariance every monitored window gets. A baseline whose iteration fails (an
unstable or undetermined model: instruments too weak for the session's input) is refused,
not replaced by an earlier, biased estimate: a monitor against a biased baseline would
take its bias for drift, or, as measured, miss every drift. The noise of the simulation
residual's block means (for the CUSUM) is measured on the same samples, in pieces of
:data:`NOISE_PIECE` s.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from motorid.monitor.physical import PhysicalEstimate, fit_physical_baseline
from motorid.monitor.regression import RowBuilder, Structure
from motorid.monitor.window import BatchState, HacSums, accumulate
from motorid.session import SessionError, load_session

__all__ = ["Baseline", "BaselineError", "fit_baseline", "NOISE_PIECE", "IV_ITERATIONS"]

IV_ITERATIONS = 2
"""Instrumental-variable iterations after least squares, each with the instruments
simulated from the previous estimate."""

NOISE_PIECE = 0.1
"""s: the simulation residual is averaged over pieces this long to measure its noise."""


class BaselineError(ValueError):
    """The baseline cannot be used (one line naming the session and what to do)."""


@dataclass(frozen=True)
class Baseline:
    """The healthy motor's model in the monitor's structure.

    Attributes
    ----------
    structure : Structure
    sample_period : float
        s.
    theta, covariance : ndarray
        The estimate and its HAC covariance.
    residual_variance : float
        Variance of the simulation residual's mean over one sample's worth of weight:
        a block of ``n`` valid rows has a mean with variance ``residual_variance / n``.
    n_rows : int
        Rows the fit used.
    session : str
        The baseline session's id.
    device : dict
        What the baseline's device was (transport, calibration) for the refusal of another.
    physical : PhysicalEstimate or None
        The motor's physical parameters from the session's current
        (:mod:`motorid.monitor.physical`); ``None`` when it recorded none.
    """

    structure: Structure
    sample_period: float
    theta: np.ndarray
    covariance: np.ndarray
    residual_variance: float
    n_rows: int
    session: str = ""
    device: dict[str, Any] = field(default_factory=dict)
    physical: PhysicalEstimate | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (``session.json``'s ``baseline``)."""
        s = self.structure
        return {"session": self.session, "na": s.na, "nb": s.nb, "nk": s.nk,
                "sample_period": self.sample_period, "names": s.names,
                "theta": self.theta.tolist(), "std": np.sqrt(np.diag(self.covariance)).tolist(),
                "covariance": self.covariance.tolist(),
                "residual_variance": self.residual_variance, "n_rows": self.n_rows,
                "device": self.device,
                "physical": None if self.physical is None else self.physical.to_dict()}

    def check_matches(self, sample_period: float, orders: tuple[int, int, int] | None,
                      calibration: dict[str, Any]) -> None:
        """Refuse a monitored device or config that is not the baseline's motor.

        Raises
        ------
        BaselineError
            Another sample period, other orders, or another device calibration.
        """
        s = self.structure
        where = f"baseline {self.session}"
        if abs(sample_period - self.sample_period) > 1e-12 * max(1.0, sample_period):
            raise BaselineError(
                f"{where} was sampled every {self.sample_period:g} s, this run every "
                f"{sample_period:g} s: it is another motor set-up; record a baseline at "
                f"{sample_period:g} s (motorid run) or monitor at {self.sample_period:g} s")
        if orders is not None and tuple(orders) != (s.na, s.nb, s.nk):
            raise BaselineError(
                f"{where} has orders na={s.na} nb={s.nb} nk={s.nk}, the config "
                f"na={orders[0]} nb={orders[1]} nk={orders[2]}: it is another model; use "
                "the baseline's config or record a new baseline")
        for key, what in (("encoder_cpr", "encoder counts per revolution"),
                          ("pwm_max", "full-scale PWM duty"),
                          ("supply_voltage", "supply voltage")):
            mine, theirs = calibration.get(key), self.device.get(key)
            if mine is not None and theirs is not None and abs(float(mine) - float(theirs)) \
                    > 1e-9 * max(1.0, abs(float(theirs))):
                raise BaselineError(
                    f"{where} was recorded on a device with {what} {theirs:g}, this one has "
                    f"{mine:g}: it is another motor; record a baseline on this one "
                    "(motorid run)")


def _orders(meta: dict[str, Any], where: str) -> Structure:
    fit = (meta.get("config") or {}).get("fit") or {}
    try:
        return Structure(int(fit["na"]), int(fit["nb"]), int(fit["nk"]))
    except (KeyError, TypeError, ValueError):
        raise BaselineError(f"{where}: its session.json names no model orders "
                            "(config.fit na, nb, nk); record the baseline with motorid run"
                            ) from None


def fit_baseline(folder: str | Path, sample_period: float | None = None,
                 orders: tuple[int, int, int] | None = None) -> Baseline:
    """Fit the baseline from a session folder.

    ``sample_period`` and ``orders``, when given, are checked before anything is fitted
    (:meth:`Baseline.check_matches`).

    Raises
    ------
    BaselineError
        Not a session, another motor set-up, no usable samples, or a fit that the data do
        not determine.
    """
    folder = Path(folder)
    try:
        data = load_session(folder)
        dt = data.sample_period
    except SessionError as e:
        raise BaselineError(f"--baseline: {e}") from None
    where = f"baseline {folder}"
    structure = _orders(data.meta, where)
    if sample_period is not None:
        Baseline(structure, dt, np.zeros(0), np.zeros((0, 0)), 0.0, 0,
                 str(data.meta.get("id", folder.name))).check_matches(sample_period, orders, {})
    pieces = [(u, y) for e in data.experiments() for (_, _, u, y) in e.pieces()
              if len(u) > structure.lags + 1]
    if not pieces:
        raise BaselineError(f"{where} has no samples to fit; give a session that ran "
                            "(motorid run)")
    p = structure.n_params
    # least squares: instruments are the regressors themselves (any stable θ for the rows)
    sums = HacSums(p)
    dummy = np.zeros(p)
    for u, y in pieces:
        rows = RowBuilder(structure, dummy, settle=False).rows(u, y)
        rows.z = rows.phi
        state = BatchState(p * (p + 1))
        accumulate(sums, rows, slice(None), state)
        state.close(sums)
    est = sums.solve(0.0)
    if est is None:
        raise BaselineError(f"{where}: its samples do not determine the model (the shaft "
                            "must turn, driven by a varying input); record a baseline with "
                            "a PRBS (motorid run)")
    if not _stable(structure, est.theta):
        raise BaselineError(f"{where}: its least-squares model is unstable; record a "
                            "baseline with a PRBS that keeps the shaft turning (motorid run)")
    theta = est.theta
    for i in range(IV_ITERATIONS):
        sums = HacSums(p)
        for u, y in pieces:
            rows = RowBuilder(structure, theta, settle=False).rows(u, y)
            state = BatchState(p * (p + 1))
            accumulate(sums, rows, slice(None), state)
            state.close(sums)
        step = sums.solve(0.0)
        if step is None or not _stable(structure, step.theta):
            what = "undetermined" if step is None else "unstable"
            raise BaselineError(
                f"{where}: its instrumental-variable fit is {what} (iteration {i + 1} of "
                f"{IV_ITERATIONS}): its samples do not determine the model well enough to "
                "monitor against; record a longer or richer baseline (motorid run with more "
                "--experiments, or a PRBS of higher order)")
        est, theta = step, step.theta
    residual_variance = _residual_variance(structure, theta, pieces, dt)
    cal = data.meta.get("calibration") or {}
    device = {"transport": (data.meta.get("transport") or {}).get("name"),
              "encoder_cpr": cal.get("encoder_cpr"), "pwm_max": cal.get("pwm_max"),
              "supply_voltage": cal.get("supply_voltage")}
    return Baseline(structure, dt, theta, est.covariance, residual_variance, est.n_rows,
                    str(data.meta.get("id", folder.name)), device,
                    _physical(data, structure, theta, dt))


def _physical(data: Any, structure: Structure, theta: np.ndarray, dt: float
              ) -> PhysicalEstimate | None:
    """The physical parameters of the session's experiments that recorded the current."""
    pieces = []
    for e in data.experiments():
        if e.i is None:
            return None
        cuts = np.flatnonzero(np.diff(e.k) != 1) + 1
        for a, b in zip([0, *cuts.tolist()], [*cuts.tolist(), len(e.k)], strict=True):
            if b - a > structure.lags + 4:
                u, y, i = e.u[a:b], e.y[a:b], e.i[a:b]
                rows = RowBuilder(structure, theta, settle=False).rows(u, y)
                pieces.append((u, y, i, rows.xhat, rows.valid))
    return fit_physical_baseline(pieces, dt) if pieces else None


def _stable(structure: Structure, theta: np.ndarray) -> bool:
    den = structure.polynomials(theta)[0]
    return bool(np.all(np.isfinite(theta))) and (
        len(den) == 1 or float(np.max(np.abs(np.roots(den)))) < 1.0)


def _residual_variance(structure: Structure, theta: np.ndarray,
                       pieces: list[tuple[np.ndarray, np.ndarray]], dt: float) -> float:
    """The variance of the simulation residual's piece means, times the piece's rows."""
    n_piece = max(10, int(round(NOISE_PIECE / dt)))
    means, counts = [], []
    for u, y in pieces:
        rows = RowBuilder(structure, theta, settle=True).rows(u, y)
        r = rows.y - rows.xhat
        for a in range(0, len(r) - n_piece + 1, n_piece):
            v = rows.valid[a:a + n_piece]
            if v.sum() >= n_piece // 2:
                means.append(float(r[a:a + n_piece][v].mean()))
                counts.append(int(v.sum()))
    if len(means) < 2:
        # too little settled data: fall back on the residual's per-sample variance
        r = np.concatenate([RowBuilder(structure, theta, settle=False).rows(u, y).y
                            - RowBuilder(structure, theta, settle=False).rows(u, y).xhat
                            for u, y in pieces])
        return float(np.var(r))
    m = np.asarray(means)
    n = np.asarray(counts, dtype=float)
    return float(np.sum(n * (m - np.average(m, weights=n)) ** 2) / (len(m) - 1))
