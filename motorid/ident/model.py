"""The identified model: :class:`Model`, and :class:`ModelBatch` (one fit per experiment).

Convention (shared by all of motorid)::

    y_k + a1 y_{k−1} + … + a_na y_{k−na} = b1 u_{k−nk} + … + b_nb u_{k−nk−nb+1}
    theta = [a1 … a_na, b1 … b_nb]

The paper prints ``P = [−a1, −a2, b1, b2]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from scipy.signal import lfilter

from motorid.ident.experiment import Orders, check_orders

__all__ = ["Model", "ModelBatch", "AveragedModel", "MergedModel", "METHOD_NAMES", "d2c"]

METHOD_NAMES = {
    "arx": "ARX least squares",
    "iv": "instrumental variables",
    "sriv": "simplified refined instrumental variables",
    "oe": "output error (prediction-error minimisation)",
    "rls": "recursive least squares",
    "mean": "mean of per-experiment estimates (the paper)",
    "merge": "covariance-weighted merge",
    "true": "true model",
}


def _float_list(a: np.ndarray | None) -> Any:
    """Nested lists of floats for JSON, ``None`` for NaN (``np.array(…, float)`` reads it back)."""
    if a is None:
        return None
    arr = np.asarray(a, dtype=float)
    if np.isnan(arr).any():
        return np.where(np.isnan(arr), None, arr.astype(object)).tolist()
    return arr.tolist()


def _number(x: float) -> float | None:
    """A float for JSON: ``None`` stands for NaN (strict JSON has no NaN)."""
    x = float(x)
    return None if math.isnan(x) else x


@dataclass(frozen=True, eq=False)
class Model:
    """A discrete-time transfer function model ``B(q)/A(q)`` with delay ``nk``.

    Parameters
    ----------
    theta : ndarray, shape (na + nb,)
        ``[a1 … a_na, b1 … b_nb]``.
    na, nb, nk : int
        Orders and input delay (samples).
    dt : float
        Sample period, s.
    method : str
        Estimator that produced it (a key of :data:`METHOD_NAMES`).
    covariance : ndarray, shape (p, p), optional
        Estimated covariance of ``theta``.
    noise_variance : float
        Estimated variance of the residuals (RSS / (N − p)).
    n_samples : int
        Number of residuals the fit used.
    loss : float
        Mean squared residual of the fit criterion (RSS / N).
    converged : bool
        The estimator met its stopping rule (always true for the linear ``"arx"``); false
        when an iterative one (IV, SRIV, OE) stopped at ``max_iterations`` or found no step
        that lowers its cost.
    iterations : int
        Iterations the estimator took (0 for ``"arx"``).
    cost_ratio : float
        ``loss`` over the noise estimate: the one-step prediction-error variance of least
        squares of the same orders on the same data, which bounds the variance of white
        measurement noise from above. At or below 1 the model reproduces the data to the
        noise floor; well above (see :data:`motorid.ident.metrics.COST_RATIO_WARNING`) the
        fit is a local minimum, the orders are too low, or the noise is coloured or fed
        back. NaN when unknown.
    initial_states : int
        Records (pieces) whose initial state the fit estimated because they did not start
        at rest (see :class:`motorid.ident.Experiment`).

    Notes
    -----
    Models from ``"arx"`` and ``"rls"`` describe one-step prediction errors
    (equation error); models from ``"iv"``, ``"sriv"`` and ``"oe"`` describe output
    (simulation) errors. :func:`motorid.ident.metrics` names the two apart.
    """

    theta: np.ndarray
    na: int
    nb: int
    nk: int
    dt: float
    method: str = "arx"
    covariance: np.ndarray | None = None
    noise_variance: float = float("nan")
    n_samples: int = 0
    loss: float = float("nan")
    converged: bool = True
    iterations: int = 0
    cost_ratio: float = float("nan")
    initial_states: int = 0

    kind: ClassVar[str] = "model"

    def __post_init__(self) -> None:
        orders = check_orders(self.na, self.nb, self.nk)
        theta = np.array(self.theta, dtype=float).reshape(-1)
        if theta.shape != (orders.n_params,):
            raise ValueError(f"theta must have na + nb = {orders.n_params} entries, got "
                             f"{theta.shape[0]}")
        if not np.isfinite(theta).all():
            raise ValueError("theta contains NaN or inf")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt (sample period, s) must be > 0, got {self.dt!r}")
        theta.setflags(write=False)
        object.__setattr__(self, "theta", theta)
        if self.covariance is not None:
            cov = np.array(self.covariance, dtype=float)
            if cov.shape != (orders.n_params, orders.n_params):
                raise ValueError(f"covariance must be {orders.n_params}×{orders.n_params}, got "
                                 f"{cov.shape}")
            cov.setflags(write=False)
            object.__setattr__(self, "covariance", cov)
        object.__setattr__(self, "na", orders.na)
        object.__setattr__(self, "nb", orders.nb)
        object.__setattr__(self, "nk", orders.nk)
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "noise_variance", float(self.noise_variance))
        object.__setattr__(self, "n_samples", int(self.n_samples))
        object.__setattr__(self, "loss", float(self.loss))
        object.__setattr__(self, "converged", bool(self.converged))
        object.__setattr__(self, "iterations", int(self.iterations))
        object.__setattr__(self, "cost_ratio", float(self.cost_ratio))
        object.__setattr__(self, "initial_states", int(self.initial_states))

    # --- structure -----------------------------------------------------------------------
    @property
    def orders(self) -> Orders:
        """``Orders(na, nb, nk)``."""
        return Orders(self.na, self.nb, self.nk)

    @property
    def n_params(self) -> int:
        """Number of parameters."""
        return self.na + self.nb

    @property
    def a(self) -> np.ndarray:
        """Denominator ``[1, a1, …, a_na]`` in powers of ``q^{-1}``."""
        return np.concatenate([[1.0], self.theta[: self.na]])

    @property
    def b(self) -> np.ndarray:
        """Numerator in powers of ``q^{-1}`` from delay 0: ``[0]*nk + [b1 … b_nb]``."""
        return np.concatenate([np.zeros(self.nk), self.theta[self.na:]])

    @property
    def theta_std(self) -> np.ndarray:
        """Standard deviation of each parameter from :attr:`covariance` (NaN if unknown)."""
        if self.covariance is None:
            return np.full(self.n_params, np.nan)
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    # --- responses -----------------------------------------------------------------------
    def simulate(self, u: np.ndarray) -> np.ndarray:
        """Noise-free response to ``u`` from rest (``u`` 1-D, or 2-D experiments × samples)."""
        u = np.asarray(u, dtype=float)
        if not np.isfinite(u).all():
            raise ValueError("u contains NaN or inf")
        return lfilter(self.b, self.a, u, axis=-1)

    def predict(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """One-step-ahead prediction ``ŷ_k = −Σ a_i y_{k−i} + Σ b_j u_{k−nk−j+1}``.

        Samples before the record are taken as zero (the motor at rest).
        """
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        if u.shape != y.shape:
            raise ValueError(f"u and y must have the same shape, got {u.shape} and {y.shape}")
        ar = np.concatenate([[0.0], -self.theta[: self.na]])
        return lfilter(self.b, [1.0], u, axis=-1) + lfilter(ar, [1.0], y, axis=-1)

    def step_response(self, n: int) -> np.ndarray:
        """Response to a unit step applied at sample 0, ``n`` samples."""
        return self.simulate(np.ones(int(n)))

    # --- transfer functions --------------------------------------------------------------
    def _z_polynomials(self) -> tuple[np.ndarray, np.ndarray]:
        n = max(self.na, self.nk + self.nb - 1)
        den = np.zeros(n + 1)
        den[: self.na + 1] = self.a
        num = np.zeros(n + 1)
        num[: len(self.b)] = self.b
        return num, den

    def to_tf(self):
        """The model as a discrete python-control ``TransferFunction`` in ``z`` with ``dt``."""
        import control

        num, den = self._z_polynomials()
        nz = np.flatnonzero(num)
        num = num[nz[0]:] if len(nz) else np.zeros(1)
        return control.tf(num, den, self.dt)

    @property
    def poles(self) -> np.ndarray:
        """Discrete poles (roots of ``z^na + a1 z^{na−1} + …``)."""
        return np.roots(self.a) if self.na else np.zeros(0, dtype=complex)

    @property
    def continuous_poles(self) -> np.ndarray:
        """``ln(z) / dt`` for each discrete pole (NaN for poles at or left of ``z = 0``)."""
        z = self.poles.astype(complex)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where((np.abs(z) > 0) & ~((z.imag == 0) & (z.real < 0)), np.log(z) / self.dt,
                         np.nan)
        return s

    @property
    def static_gain(self) -> float:
        """Steady-state output per unit input, ``B(1)/A(1)`` (inf for a pole at ``z = 1``)."""
        den = float(np.sum(self.a))
        num = float(np.sum(self.b))
        return num / den if den != 0 else math.copysign(math.inf, num or 1.0)

    @property
    def time_constants(self) -> np.ndarray:
        """``−1/Re(s)`` of each continuous pole, s (inf for integrators, NaN if undefined)."""
        s = self.continuous_poles
        with np.errstate(divide="ignore", invalid="ignore"):
            return -1.0 / s.real

    @property
    def damping(self) -> tuple[np.ndarray, np.ndarray]:
        """Natural frequency (rad/s) and damping ratio of each continuous pole."""
        s = self.continuous_poles
        wn = np.abs(s)
        with np.errstate(divide="ignore", invalid="ignore"):
            zeta = -s.real / wn
        return wn, zeta

    def to_continuous(self, measurement: str = "auto"):
        """Continuous-time model whose sampling at ``dt`` gives this model (d2c).

        Parameters
        ----------
        measurement : {"auto", "sample", "mean"}
            How ``y`` was measured. ``"sample"``: the output at the sample instants, the input
            held over each period (ZOH); ``nb ≤ na`` (after the delay). ``"mean"``: the mean
            of the output over each period, as an encoder's count difference over the
            period measures speed: the model is ``(1 − q⁻¹)/h`` times the ZOH sampling of
            ``G(s)/s``, which has one more input lag than poles (``nb = na + 1``, e.g.
            motorid's mean-speed model (2, 3, 1)). ``"auto"`` (default): ``"mean"`` when
            ``nb > na``, else ``"sample"``.

        Returns
        -------
        control.TransferFunction
            ``G(s)`` from the input to the (instantaneous) output; an input delay ``nk > 1``
            must be handled by the caller as a pure delay of ``(nk − 1)·dt``, it is not part
            of the result.

        Raises
        ------
        ValueError
            If the model has no such continuous equivalent: a pole at ``z = 0`` or on the
            negative real axis, or more input lags than the measurement explains
            (``nb > na`` when sampled, ``nb > na + 1`` for the mean); the message says which.
        """
        return d2c(self, measurement)

    def _zoh_d2c(self):
        """The ZOH inverse of this model (``measurement="sample"``)."""
        import control
        from scipy.linalg import expm, logm

        shifted = Model(self.theta, self.na, self.nb, min(self.nk, 1), self.dt, self.method)
        num, den = shifted._z_polynomials()
        n = len(den) - 1
        if n == 0:
            return control.tf([float(num[0])], [1.0])
        z = np.roots(den)
        bad = (np.abs(z) < 1e-12) | ((np.abs(z.imag) < 1e-12) & (z.real < 0))
        if np.any(bad):
            extra = "" if self.nb <= self.na else (
                f" (with nb = {self.nb} > na = {self.na} the extra input lags put poles at "
                "z = 0)")
            raise ValueError(f"pole at z = {z[bad][0]:.4g} has no continuous ZOH equivalent"
                             f"{extra}; fit with nb ≤ na, or nb = na + 1 for a mean over the "
                             "period (measurement='mean'), and a pole away from z ≤ 0")
        sysd = control.ss(control.tf(num, den, self.dt))
        ad, bd = np.asarray(sysd.A), np.asarray(sysd.B)
        c, d = np.asarray(sysd.C), np.asarray(sysd.D)
        m = np.zeros((n + 1, n + 1))
        m[:n, :n] = ad
        m[:n, n:] = bd
        m[n, n] = 1.0
        lg = logm(m) / self.dt
        lg = np.real_if_close(lg, tol=1e6)
        if np.iscomplexobj(lg):
            raise ValueError("the matrix logarithm of the model is complex; it has no real "
                             "continuous ZOH equivalent")
        a_c, b_c = lg[:n, :n], lg[:n, n:]
        if not np.allclose(expm(lg * self.dt), m, atol=1e-9 * max(1.0, np.abs(m).max())):
            raise ValueError("d2c did not reproduce the discrete model")
        tf = control.ss2tf(control.ss(a_c, b_c, c, d))
        numc = np.atleast_1d(np.squeeze(tf.num[0][0]))
        denc = np.atleast_1d(np.squeeze(tf.den[0][0]))
        lead = denc[0]
        numc, denc = numc / lead, denc / lead
        scale = max(np.abs(numc).max(), 1e-300)
        while len(numc) > 1 and abs(numc[0]) < 1e-9 * scale:
            numc = numc[1:]
        return control.tf(numc, denc)

    # --- serialisation -------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON description (numbers and lists only); inverse of :meth:`from_dict`."""
        return {
            "kind": self.kind,
            "method": self.method,
            "na": self.na, "nb": self.nb, "nk": self.nk,
            "dt": self.dt,
            "theta": _float_list(self.theta),
            "covariance": _float_list(self.covariance),
            "noise_variance": _number(self.noise_variance),
            "n_samples": self.n_samples,
            "loss": _number(self.loss),
            "converged": self.converged,
            "iterations": self.iterations,
            "cost_ratio": _number(self.cost_ratio),
            "initial_states": self.initial_states,
            **self._extra_dict(),
        }

    def _extra_dict(self) -> dict[str, Any]:
        return {}

    @staticmethod
    def from_dict(data: dict[str, Any]) -> Model:
        """Rebuild a model written by :meth:`to_dict` (any subclass, by its ``kind``)."""
        kinds = {cls.kind: cls for cls in (Model, AveragedModel, MergedModel)}
        kind = data.get("kind", "model")
        if kind not in kinds:
            raise ValueError(f"unknown model kind {kind!r}; expected one of {sorted(kinds)}")
        cls = kinds[kind]
        names = [f for f in cls.__dataclass_fields__ if f != "kind"]
        missing = [n for n in ("theta", "na", "nb", "nk", "dt") if n not in data]
        if missing:
            raise ValueError(f"model dict lacks {', '.join(missing)}")
        kwargs = {n: data[n] for n in names if n in data}
        for n in ("noise_variance", "loss", "chi2", "p_value", "cost_ratio"):
            if n in kwargs and kwargs[n] is None:
                kwargs[n] = float("nan")
        return cls(**kwargs)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Model):
            return NotImplemented
        return self.to_dict().__repr__() == other.to_dict().__repr__()

    def __hash__(self) -> int:
        return hash(repr(self.to_dict()))

    def __repr__(self) -> str:
        th = ", ".join(f"{v:.6g}" for v in self.theta)
        return (f"{type(self).__name__}(method={self.method!r}, na={self.na}, nb={self.nb}, "
                f"nk={self.nk}, dt={self.dt!r}, theta=[{th}])")


def d2c(model: Model, measurement: str = "auto"):
    """The continuous-time ``G(s)`` of a discrete model (see :meth:`Model.to_continuous`).

    Examples
    --------
    >>> from motorid.ident.study import paper_true_model
    >>> tf = d2c(paper_true_model())          # eq. (3) → eq. (2): 20 / (s² + 20.5 s + 50)
    >>> [round(float(c), 6) for c in tf.den[0][0]]
    [1.0, 20.5, 50.0]
    """
    import control

    if measurement not in ("auto", "sample", "mean"):
        raise ValueError(f"measurement must be 'auto', 'sample' or 'mean', got {measurement!r}")
    if measurement == "auto":
        measurement = "mean" if model.nb > model.na else "sample"
    if measurement == "sample":
        return model._zoh_d2c()
    if model.nb > model.na + 1:
        raise ValueError(f"a mean over the period explains one input lag more than poles; "
                         f"this model has nb = {model.nb} for na = {model.na}: fit with "
                         f"nb ≤ {model.na + 1}")
    # mean of y over [k−1, k] = (Y(k) − Y(k−1))/h with Y the ZOH-sampled integral of y:
    # Y has the poles of A and one at z = 1, and numerator h·B
    h = model.dt
    a_int = np.convolve(model.a, [1.0, -1.0])
    integral = Model(np.r_[a_int[1:], h * model.theta[model.na:]], model.na + 1, model.nb,
                     model.nk, h)
    tf = integral._zoh_d2c()
    num = np.atleast_1d(np.squeeze(tf.num[0][0]))
    den = np.atleast_1d(np.squeeze(tf.den[0][0]))
    # G(s) = s · (G(s)/s): the integrator's pole at s = 0 is the last coefficient
    if abs(den[-1]) > 1e-6 * np.max(np.abs(den)):
        raise ValueError("the mean-over-the-period model has no continuous equivalent (its "
                         "integral has no pole at s = 0)")
    return control.tf(num, den[:-1])


@dataclass(frozen=True, eq=False)
class AveragedModel(Model):
    """The paper's mean of per-experiment estimates, with their spread.

    ``covariance`` is the covariance of the mean (sample covariance / n).
    """

    theta_std_sample: np.ndarray = field(default_factory=lambda: np.zeros(0))
    n: int = 0
    kind: ClassVar[str] = "average"

    def __post_init__(self) -> None:
        super().__post_init__()
        sd = np.array(self.theta_std_sample, dtype=float).reshape(-1)
        sd.setflags(write=False)
        object.__setattr__(self, "theta_std_sample", sd)
        object.__setattr__(self, "n", int(self.n))

    @property
    def theta_std(self) -> np.ndarray:  # type: ignore[override]
        """Spread (sample standard deviation, ddof = 1) of the per-experiment estimates."""
        return self.theta_std_sample

    @property
    def theta_sem(self) -> np.ndarray:
        """Standard error of the mean, ``theta_std / sqrt(n)``."""
        return self.theta_std_sample / math.sqrt(max(self.n, 1))

    def _extra_dict(self) -> dict[str, Any]:
        return {"theta_std_sample": _float_list(self.theta_std_sample), "n": self.n}


@dataclass(frozen=True, eq=False)
class MergedModel(Model):
    """Covariance-weighted merge of estimates, with a χ² test of their consistency.

    ``chi2 = Σ (θ_i − θ)ᵀ P_i⁻¹ (θ_i − θ)`` has ``dof = (n − 1)·p`` degrees of freedom
    when the estimates describe the same system; ``p_value`` below 0.01 says they do not.
    """

    chi2: float = float("nan")
    dof: int = 0
    p_value: float = float("nan")
    n: int = 0
    kind: ClassVar[str] = "merge"

    @property
    def consistent(self) -> bool:
        """True when the χ² test does not reject consistency at the 1 % level."""
        return bool(self.p_value >= 0.01)

    def _extra_dict(self) -> dict[str, Any]:
        return {"chi2": _number(self.chi2), "dof": int(self.dof),
                "p_value": _number(self.p_value), "n": int(self.n)}


class ModelBatch:
    """Per-experiment fits of one batch.

    Attributes
    ----------
    theta : ndarray, shape (experiments, p)
        One row per experiment; NaN rows where the fit failed.
    covariance : ndarray, shape (experiments, p, p)
    noise_variance, loss : ndarray, shape (experiments,)
    n_samples : ndarray of int, shape (experiments,)
    ok : ndarray of bool, shape (experiments,)
    failures : dict[int, str]
        Experiment index → why its fit failed.
    converged, iterations, cost_ratio : ndarray, shape (experiments,)
        As the :class:`Model` attributes of the same names.

    Notes
    -----
    ``len(batch)`` and iteration count the successful fits only (iteration yields a
    :class:`Model` for each, in experiment order); :attr:`n_experiments` counts all, and
    ``batch[i]`` addresses experiment ``i`` (``ValueError`` with the reason if it failed).
    """

    def __init__(self, theta: np.ndarray, na: int, nb: int, nk: int, dt: float, method: str,
                 covariance: np.ndarray | Callable[[], np.ndarray], noise_variance: np.ndarray,
                 n_samples: np.ndarray, loss: np.ndarray, ok: np.ndarray,
                 failures: dict[int, str], converged: np.ndarray | None = None,
                 iterations: np.ndarray | None = None,
                 cost_ratio: np.ndarray | None = None) -> None:
        self.theta = theta
        self.na, self.nb, self.nk, self.dt, self.method = na, nb, nk, float(dt), method
        self._covariance = covariance
        self.noise_variance = noise_variance
        self.n_samples = n_samples
        self.loss = loss
        self.ok = ok
        self.failures = failures
        g = theta.shape[0]
        self.converged = ok.copy() if converged is None else converged
        self.iterations = np.zeros(g, dtype=int) if iterations is None else iterations
        self.cost_ratio = np.full(g, np.nan) if cost_ratio is None else cost_ratio

    @property
    def covariance(self) -> np.ndarray:
        """Parameter covariance of each fit, shape (experiments, p, p) (computed on first use)."""
        if callable(self._covariance):
            self._covariance = self._covariance()
        return self._covariance

    @property
    def n_experiments(self) -> int:
        """Number of experiments in the batch, failed ones included."""
        return self.theta.shape[0]

    def __len__(self) -> int:
        return int(np.count_nonzero(self.ok))

    def __getitem__(self, index: int) -> Model:
        i = range(self.n_experiments)[index]
        if not self.ok[i]:
            raise ValueError(f"experiment {i} has no model: {self.failures.get(i, 'fit failed')}")
        return Model(self.theta[i], self.na, self.nb, self.nk, self.dt, self.method,
                     self.covariance[i], float(self.noise_variance[i]), int(self.n_samples[i]),
                     float(self.loss[i]), bool(self.converged[i]), int(self.iterations[i]),
                     float(self.cost_ratio[i]))

    def __iter__(self) -> Iterator[Model]:
        for i in np.flatnonzero(self.ok):
            yield self[int(i)]

    def __repr__(self) -> str:
        return (f"ModelBatch(method={self.method!r}, experiments={self.n_experiments}, "
                f"ok={len(self)}, failures={len(self.failures)})")

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON description; failed rows have ``theta`` null and their reason listed."""
        rows = [None if not self.ok[i] else self.theta[i].tolist()
                for i in range(self.n_experiments)]
        return {"kind": "batch", "method": self.method, "na": self.na, "nb": self.nb,
                "nk": self.nk, "dt": self.dt, "theta": rows,
                "converged": [bool(c) for c in self.converged],
                "iterations": [int(i) for i in self.iterations],
                "cost_ratio": [_number(c) for c in self.cost_ratio],
                "failures": {str(k): v for k, v in self.failures.items()}}
