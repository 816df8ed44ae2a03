"""Excitation design before running: the error each design allows, and the cheapest one.

For a config's motor (or a session's identified model) :func:`plan` predicts, for every
excitation kind of the config side by side, the standard deviation that pooled output error
will have on every parameter, on the static gain and on every time constant, after the
config's number of experiments. Under white output noise that covariance is the Cramér–Rao
bound (OE reaches it); when the speed comes from an encoder's count difference, the
quantisation error is the noise and it is not white (the count error of one sample enters
two differences with opposite signs), so the prediction is OE's own covariance under that
noise (the sandwich ``(ΨᵀΨ)⁻¹ Ψᵀ R Ψ (ΨᵀΨ)⁻¹``). Gain and time constants take the
first-order (delta-method) propagation of that covariance.

It then searches, over the kinds and over experiment lengths (from an eighth to eight times
the config's, or ``samples`` when given), the design that brings the relative standard
deviation of the gain and of every time constant of at least one sample period below a
target in the fewest samples, with every pole determined well enough
(:data:`POLE_STD_LIMIT`) for the prediction's linearisation to hold: every experiment of a
design is the same, so the covariance falls as one over the number of experiments.

The prediction assumes the linear model: friction, saturation and loads are not in it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from motorid.config import MAX_SAMPLES, Config, ConfigError
from motorid.ident.crb import gradient_matrix
from motorid.ident.model import Model

__all__ = ["KINDS", "Noise", "Prediction", "Plan", "plan", "config_noise", "config_model",
           "design_input", "predict_covariance", "derived_std", "LENGTH_FACTORS"]

KINDS = ("step", "prbs", "multisine", "chirp")
"""Excitation kinds compared, in the table's order."""

LENGTH_FACTORS = (0.125, 0.25, 0.5, 1, 2, 4, 8)
"""Experiment lengths searched for the recommendation: these multiples of the config's."""

MIN_SAMPLES = 16
"""Shortest experiment the recommendation considers."""

POLE_STD_LIMIT = 0.05
"""Largest standard deviation of a pole (in ``z``) of a design the recommendation accepts.

The prediction is a linearisation about the true model; when the data leave a pole
uncertain by more than this, the output-error estimate is no longer near-Gaussian (it can
wander to other poles, or fail), whatever the gain and the slow time constant look like."""

QUANTISATION_MAX_SAMPLES = 2048
"""Longest experiment searched when the noise is an encoder's quantisation (its covariance
costs ``samples²`` operations)."""


@dataclass(frozen=True)
class Noise:
    """The measurement noise of a design.

    Attributes
    ----------
    white : float
        Standard deviation of white output noise.
    quantum : float
        Speed of one encoder count per period, ``2π / (cpr · dt)`` (0 without an encoder):
        the count difference carries the difference of two uniform position errors.
    """

    white: float = 0.0
    quantum: float = 0.0

    @property
    def variance(self) -> float:
        """Variance of one sample's noise: ``white² + quantum²/6``."""
        return self.white**2 + self.quantum**2 / 6.0

    @property
    def std(self) -> float:
        """Standard deviation of one sample's noise."""
        return math.sqrt(self.variance)


def config_model(cfg: Config) -> Model:
    """The exact discrete model of what the config's rig measures, at its sample period."""
    theta, na, nb, nk = _rig(cfg).true_theta()
    return Model(theta, na, nb, nk, cfg.experiment.sample_period, "true")


def _rig(cfg: Config, rig: Any = None) -> Any:
    from motorid.rig import MotorRig

    return rig if rig is not None else MotorRig(cfg.sim.motor, cfg.experiment.sample_period,
                                                cfg.sim.rig)


def design_input(cfg: Config, kind: str, samples: int, rig: Any = None) -> np.ndarray:
    """The input one experiment of ``kind`` applies: generated, limited and PWM-quantised.

    Raises
    ------
    ConfigError
        The kind is unknown or asks for more than the config's voltage limit.
    """
    exc = cfg.with_overrides(excitation=kind).excitation
    dt = cfg.experiment.sample_period
    u = np.clip(exc.generate(samples, dt), -cfg.experiment.voltage_limit,
                cfg.experiment.voltage_limit)
    return _rig(cfg, rig).applied_voltage(u)


def config_noise(cfg: Config, kind: str, rig: Any = None) -> Noise:
    """The noise the config's rig adds for an experiment of ``kind`` (its peak voltage)."""
    exc = cfg.with_overrides(excitation=kind).excitation
    dt = cfg.experiment.sample_period
    white = _rig(cfg, rig).noise_for_peak(min(exc.peak, cfg.experiment.voltage_limit))
    cpr = cfg.sim.rig.encoder_cpr
    return Noise(float(white), 2 * math.pi / (cpr * dt) if cpr else 0.0)


QUANTISATION_BLOCK = 512
"""Rows per block of the quantisation covariance (memory: this × samples doubles)."""


def _quantisation_meat(model: Model, u: np.ndarray, psi: np.ndarray,
                       quantum: float) -> np.ndarray:
    """``Ψᵀ R Ψ`` for the encoder's quantisation noise of one experiment (``Ψ`` scaled).

    The shaft follows the model's trajectory from rest and the encoder's phase is uniform
    and unknown: the position error of sample ``j`` is ``e_j = frac(x_j + φ) − ½`` counts,
    whose covariance is ``B₂(frac(x_l − x_j)) / 2`` (``B₂(t) = t² − t + 1/6``, the Bernoulli
    polynomial); the count difference of sample ``k`` carries ``e_{k−1} − e_k``. Consecutive
    errors are therefore as alike as the shaft's motion makes them, not independent.
    """
    dt = model.dt
    speed = model.simulate(u)                               # mean speed over each period
    x = np.r_[0.0, np.cumsum(speed) * dt / (quantum * dt)]  # positions k = −1 … n−1, counts
    k0 = model.orders.first_row
    n = len(u)
    h = np.zeros((n + 1, psi.shape[1]))
    h[k0:n] += psi                                          # e_{k−1}: position index k
    h[k0 + 1:n + 1] -= psi                                  # e_k: position index k + 1
    meat = np.zeros((psi.shape[1], psi.shape[1]))
    frac = (x - np.floor(x)).astype(np.float32)    # only the fractional parts matter
    h32 = h.astype(np.float32)
    for s in range(0, n + 1, QUANTISATION_BLOCK):
        t = frac[None, :] - frac[s:s + QUANTISATION_BLOCK, None]
        t -= np.floor(t)
        c = t * t
        c -= t
        c += np.float32(1.0 / 6.0)
        meat += h[s:s + QUANTISATION_BLOCK].T @ (c @ h32).astype(float)
    return 0.5 * quantum**2 * meat


def predict_covariance(model: Model, u: np.ndarray, experiments: int,
                       noise: Noise) -> np.ndarray:
    """Covariance of pooled OE over ``experiments`` repeats of input ``u`` from rest.

    White noise: the Cramér–Rao bound ``σ² (ΨᵀΨ)⁻¹ / N``. With an encoder quantum, the
    sandwich ``(ΨᵀΨ)⁻¹ Ψᵀ R Ψ (ΨᵀΨ)⁻¹ / N`` for the noise covariance ``R`` of the count
    differences along the model's trajectory (see :func:`_quantisation_meat`), each
    experiment with its own encoder phase.

    Raises
    ------
    ValueError
        The input does not determine the parameters (named).
    """
    psi = gradient_matrix(model, u)
    scale = np.linalg.norm(psi, axis=0)
    if np.any(scale == 0):
        raise ValueError("the input leaves a parameter undetermined (zero information)")
    ps = psi / scale
    r = np.linalg.qr(ps, mode="r")
    _, sv, vt = np.linalg.svd(r)
    if sv[-1] <= max(ps.shape) * np.finfo(float).eps * sv[0]:
        raise ValueError(f"the input does not determine every parameter (reciprocal "
                         f"condition {(sv[-1] / sv[0]) ** 2:.1e})")
    inv = (vt.T / sv**2) @ vt                    # (Ψsᵀ Ψs)⁻¹
    meat = noise.white**2 * (ps.T @ ps)
    if noise.quantum:
        meat += _quantisation_meat(model, u, ps, noise.quantum)
    cov = inv @ meat @ inv / experiments
    return cov / np.outer(scale, scale)


def _gain(theta: np.ndarray, na: int) -> float:
    return float(np.sum(theta[na:]) / (1.0 + np.sum(theta[:na])))


def _time_constants(theta: np.ndarray, model: Model) -> np.ndarray:
    m = Model(theta, model.na, model.nb, model.nk, model.dt)
    tc = np.asarray(m.time_constants, dtype=float)
    return np.sort(tc)[::-1]


def derived_std(model: Model, cov: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
    """Static gain and time constants (slowest first) of ``model``, with their standard
    deviations by first-order propagation of ``cov``."""
    theta = model.theta
    g = _gain(theta, model.na)
    tc = _time_constants(theta, model)
    p = len(theta)
    step = 1e-6 * np.maximum(np.abs(theta), 1e-3 * np.max(np.abs(theta)))
    jg = np.zeros(p)
    jt = np.zeros((len(tc), p))
    for i in range(p):
        d = np.zeros(p)
        d[i] = step[i]
        jg[i] = (_gain(theta + d, model.na) - _gain(theta - d, model.na)) / (2 * step[i])
        jt[:, i] = (_time_constants(theta + d, model) - _time_constants(theta - d, model)) / (
            2 * step[i])
    g_std = float(np.sqrt(max(jg @ cov @ jg, 0.0)))
    tc_std = np.sqrt(np.clip(np.einsum("ij,jk,ik->i", jt, cov, jt), 0.0, None))
    return g, g_std, tc, tc_std


@dataclass
class Prediction:
    """What one design gives: standard deviations after ``experiments`` experiments."""

    kind: str
    samples: int
    experiments: int
    dt: float
    rest: float
    noise: Noise
    theta: np.ndarray
    theta_std: np.ndarray
    gain: float
    gain_std: float
    time_constants: np.ndarray
    time_constants_std: np.ndarray

    @property
    def targeted(self) -> np.ndarray:
        """Which time constants the target applies to: those of at least one sample period
        (a faster one decays within a sample; it is shown, not targeted)."""
        tc = self.time_constants
        return np.isfinite(tc) & (tc >= self.dt)

    @property
    def pole_std(self) -> np.ndarray:
        """Standard deviation of each real pole ``z = exp(−h/τ)``, by the time constants."""
        tc, sd = self.time_constants, self.time_constants_std
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            return np.where(np.isfinite(tc) & (tc > 0),
                            np.exp(-self.dt / tc) * self.dt / tc**2 * sd, np.nan)

    @property
    def linear(self) -> bool:
        """Whether every pole is determined to :data:`POLE_STD_LIMIT` (the prediction's
        linearisation then holds)."""
        ps = self.pole_std
        return bool(np.all(np.isfinite(self.time_constants)) and
                    np.all(np.nan_to_num(ps, nan=np.inf) <= POLE_STD_LIMIT))

    @property
    def relative(self) -> float:
        """The largest relative standard deviation of the gain and the targeted time
        constants."""
        values = [self.gain_std / abs(self.gain)] if self.gain else [math.inf]
        for tc, sd, on in zip(self.time_constants, self.time_constants_std, self.targeted,
                              strict=True):
            if on:
                values.append(sd / tc)
        return max(values)

    def experiments_for(self, target: float) -> int:
        """Experiments of this design that bring :attr:`relative` to ``target``."""
        return max(1, math.ceil(self.experiments * (self.relative / target) ** 2 - 1e-9))

    def scaled(self, experiments: int) -> Prediction:
        """The same design with another number of experiments."""
        f = math.sqrt(self.experiments / experiments)
        return dataclasses.replace(self, experiments=experiments, theta_std=self.theta_std * f,
                                   gain_std=self.gain_std * f,
                                   time_constants_std=self.time_constants_std * f)

    @property
    def total_samples(self) -> int:
        """Samples of every experiment of the design."""
        return self.experiments * self.samples

    @property
    def duration(self) -> float:
        """Seconds of the whole run: experiments and the rests between them."""
        return self.experiments * self.samples * self.dt + (self.experiments - 1) * self.rest

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return {"kind": self.kind, "samples": self.samples, "experiments": self.experiments,
                "total_samples": self.total_samples, "duration_s": self.duration,
                "noise_std": self.noise.std, "theta": self.theta.tolist(),
                "theta_std": self.theta_std.tolist(), "gain": self.gain,
                "gain_std": self.gain_std, "time_constants": self.time_constants.tolist(),
                "time_constants_std": self.time_constants_std.tolist(),
                "time_constants_targeted": [bool(x) for x in self.targeted],
                "pole_std": [None if not np.isfinite(x) else float(x) for x in self.pole_std],
                "relative_std": self.relative}


@dataclass
class Plan:
    """The side-by-side predictions and the recommended design."""

    config: str
    source: str
    model: Model
    target: float
    rows: list[Prediction]
    refused: dict[str, str]
    recommendation: Prediction | None
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (the ``--json`` output's body)."""
        return {"config": self.config, "model_source": self.source,
                "model": self.model.to_dict(), "target": self.target,
                "param_names": ([f"a{i}" for i in range(1, self.model.na + 1)]
                                + [f"b{j}" for j in range(1, self.model.nb + 1)]),
                "designs": [r.to_dict() for r in self.rows], "refused": dict(self.refused),
                "recommendation": None if self.recommendation is None
                else self.recommendation.to_dict(), "notes": list(self.notes)}


def _longer_reason(best: Prediction, fewest: Prediction, target: float) -> str:
    """Why the recommendation is longer than the design that meets the target in the
    fewest samples: that design leaves a pole above :data:`POLE_STD_LIMIT`."""
    ps = np.nan_to_num(fewest.pole_std, nan=np.inf)
    i = int(np.argmax(ps))
    pole = math.exp(-fewest.dt / fewest.time_constants[i])
    return (f"the recommendation takes {best.total_samples:,} samples, not the "
            f"{fewest.total_samples:,} of {fewest.kind}, {fewest.experiments:,} × "
            f"{fewest.samples:,}, that meets the {100 * target:g} % target: there the pole at "
            f"z = {pole:.4g} (τ{i + 1}) has a standard deviation of {ps[i]:.3g}, and every "
            f"pole must be determined to {POLE_STD_LIMIT:g} for this linearised prediction "
            "to hold (an OE fit beyond it can wander to other poles)")


def _prediction(cfg: Config, model: Model, kind: str, samples: int, experiments: int,
                noise: Noise | None, rig: Any = None) -> Prediction:
    u = design_input(cfg, kind, samples, rig)
    nz = noise if noise is not None else config_noise(cfg, kind, rig)
    if nz.variance <= 0:
        raise ValueError("the config's rig has no measurement noise (noise_std, "
                         "noise_percent and encoder_cpr all 0): every design is exact")
    cov = predict_covariance(model, u, experiments, nz)
    g, g_std, tc, tc_std = derived_std(model, cov)
    return Prediction(kind, samples, experiments, cfg.experiment.sample_period,
                      cfg.experiment.rest, nz, model.theta.copy(),
                      np.sqrt(np.clip(np.diag(cov), 0.0, None)), g, g_std, tc, tc_std)


def plan(cfg: Config, *, model: Model | None = None, noise: Noise | None = None,
         kinds: Sequence[str] | None = None, experiments: int | None = None,
         samples: int | None = None, target: float = 0.01, source: str | None = None) -> Plan:
    """Predict every design's errors and recommend the cheapest that meets ``target``.

    Parameters
    ----------
    cfg : Config
        Sample period, rest, voltage limit, the excitation tables and (without ``model``)
        the rig whose exact model and noise are used.
    model : Model, optional
        The model to plan for (a session's identified one), at the config's sample period.
    noise : Noise, optional
        Its measurement noise (default: the config rig's, per kind).
    kinds : sequence of str, optional
        Excitation kinds to compare (default :data:`KINDS`).
    experiments, samples : int, optional
        The design shown side by side (default: the config's); ``samples`` given also fixes
        the experiment length of the recommendation.
    target : float
        Relative standard deviation (0.01 for 1 %) the recommendation must reach on the
        static gain and on every time constant.
    source : str, optional
        Where ``model`` came from (shown).

    Raises
    ------
    ValueError
        A bad target, kind, count, or a model at another sample period.
    ConfigError
        An excitation kind the config cannot run (its voltage limit).
    """
    if not (math.isfinite(target) and 0 < target < 1):
        raise ValueError(f"target must be a relative error between 0 and 100 %, got "
                         f"{100 * target:g} %")
    kinds = list(kinds or KINDS)
    for k in kinds:
        if k not in KINDS:
            raise ValueError(f"excitation kind {k!r} is not one of {', '.join(KINDS)}")
    n_exp = cfg.experiment.experiments if experiments is None else int(experiments)
    n_samples = cfg.experiment.samples if samples is None else int(samples)
    if n_exp < 1 or n_samples < 1 or n_samples > MAX_SAMPLES:
        raise ValueError(f"experiments must be ≥ 1 and samples in 1..{MAX_SAMPLES}")
    dt = cfg.experiment.sample_period
    if model is None:
        model = config_model(cfg)
        source = source or f"the exact model of config {cfg.name}'s motor"
    elif not math.isclose(model.dt, dt, rel_tol=1e-9):
        raise ValueError(f"the model is sampled every {model.dt:g} s but config {cfg.name} "
                         f"every {dt:g} s")
    rig = _rig(cfg)
    notes = []
    if cfg.sim.rig.friction and noise is None:
        notes.append(f"the rig's Coulomb friction ({cfg.sim.rig.friction:g} N·m) is not in the "
                     "linear model: expect larger errors at low speed")
    rows, refused = [], {}
    for k in kinds:
        try:
            rows.append(_prediction(cfg, model, k, n_samples, n_exp, noise, rig))
        except (ConfigError, ValueError) as err:
            refused[k] = str(err)
    candidates, unconstrained = [], []
    shortest = max(MIN_SAMPLES, 2 * (model.na + model.nb) + model.orders.first_row)
    longest = MAX_SAMPLES
    if (noise.quantum if noise is not None else cfg.sim.rig.encoder_cpr):
        longest = max(QUANTISATION_MAX_SAMPLES, n_samples)
    lengths = [n_samples] if samples is not None else sorted(
        {min(max(int(n_samples * f), shortest), longest) for f in LENGTH_FACTORS})
    for k in kinds:
        if k in refused:
            continue
        for n in lengths:
            try:
                one = _prediction(cfg, model, k, n, 1, noise, rig)
            except (ConfigError, ValueError):
                continue
            if not math.isfinite(one.relative):
                continue
            design = one.scaled(one.experiments_for(target))
            if np.all(np.isfinite(design.time_constants)):
                unconstrained.append(design)
            while not design.linear and design.experiments < 10**7:
                design = one.scaled(2 * design.experiments)   # until every pole is pinned
            if design.linear:
                candidates.append(design)
    best = min(candidates, key=lambda p: (p.total_samples, p.experiments), default=None)
    fewest = min(unconstrained, key=lambda p: (p.total_samples, p.experiments), default=None)
    if best is not None and fewest is not None and fewest.total_samples < best.total_samples:
        notes.append(_longer_reason(best, fewest, target))
    return Plan(cfg.name, source or "the given model", model, target, rows, refused, best, notes)
