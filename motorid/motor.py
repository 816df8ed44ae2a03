"""DC motor physics: the paper's eq. (1) and its exact zero-order-hold discretisation.

State ``x = [i, ω, θ]`` (armature current A, shaft speed rad/s, shaft angle rad), input
armature voltage ``u`` (V)::

    L di/dt = u − R i − K1 ω
    J dω/dt = K2 i − b ω − τ_load
    dθ/dt  = ω

so that ``ω(s)/u(s) = K2 / (J L s² + (J R + b L) s + (b R + K1 K2))`` (eq. 1).

:class:`MotorRig` adds what a real rig has around the linear motor: a supply that saturates,
PWM that quantises the voltage, Coulomb friction, a load torque (constant, step or random),
an incremental encoder that quantises the angle, and measurement noise; all seeded.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.linalg import expm

__all__ = ["DCMotor", "PAPER_MOTOR", "DiscreteMotor", "LoadTorque", "RigOptions", "MotorRig",
           "LOAD_KINDS"]


@dataclass(frozen=True)
class DCMotor:
    """Physical parameters of a brushed DC motor (SI units).

    Parameters
    ----------
    J : float
        Rotor inertia, kg·m².
    b : float
        Viscous friction, N·m·s/rad.
    R : float
        Armature resistance, Ω.
    L : float
        Armature inductance, H.
    K1 : float
        Back-EMF constant, V·s/rad.
    K2 : float
        Torque constant, N·m/A.
    """

    J: float
    b: float
    R: float
    L: float
    K1: float
    K2: float

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not np.isfinite(value):
                raise ValueError(f"motor parameter {name} must be finite, got {value!r}")
        for name in ("J", "R", "L", "K2"):
            if getattr(self, name) <= 0:
                raise ValueError(f"motor parameter {name} must be > 0, got {getattr(self, name)!r}")
        for name in ("b", "K1"):
            if getattr(self, name) < 0:
                raise ValueError(f"motor parameter {name} must be ≥ 0, got {getattr(self, name)!r}")

    def tf_coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """Numerator and denominator of eq. (1), normalised to a monic denominator."""
        jl = self.J * self.L
        num = np.array([self.K2 / jl])
        den = np.array([1.0, (self.J * self.R + self.b * self.L) / jl,
                        (self.b * self.R + self.K1 * self.K2) / jl])
        return num, den

    def transfer_function(self):
        """Eq. (1) as a python-control ``TransferFunction`` (continuous time)."""
        import control

        num, den = self.tf_coefficients()
        return control.tf(num, den)

    @property
    def static_gain(self) -> float:
        """Steady-state speed per volt, rad/s/V."""
        return self.K2 / (self.b * self.R + self.K1 * self.K2)

    def state_space(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous ``(A, B)`` of the state ``[i, ω, θ]``; B column 2 is load torque."""
        A = np.array([
            [-self.R / self.L, -self.K1 / self.L, 0.0],
            [self.K2 / self.J, -self.b / self.J, 0.0],
            [0.0, 1.0, 0.0],
        ])
        B = np.array([[1.0 / self.L, 0.0], [0.0, -1.0 / self.J], [0.0, 0.0]])
        return A, B

    def discretize(self, dt: float) -> DiscreteMotor:
        """Exact ZOH discretisation with sample period ``dt`` (s)."""
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt!r}")
        A, B = self.state_space()
        n, m = B.shape
        M = np.zeros((n + m, n + m))
        M[:n, :n] = A
        M[:n, n:] = B
        E = expm(M * dt)
        return DiscreteMotor(self, dt, E[:n, :n], E[:n, n:])

    @property
    def stall_torque_per_volt(self) -> float:
        """Torque at zero speed per volt of armature voltage, N·m/V."""
        return self.K2 / self.R

    def step_response(self, duration: float, points: int = 400) -> tuple[np.ndarray, np.ndarray]:
        """Speed ω(t) after a 1 V step at t = 0 from rest, at ``points`` instants (exact).

        Returns
        -------
        t, omega : ndarray
        """
        h = duration / (points - 1)
        fine = self.discretize(h)
        _, omega = fine.simulate(np.ones(points))
        return np.arange(points) * h, omega

    def to_dict(self) -> dict[str, float]:
        """The six parameters as a JSON-ready dict."""
        return {k: float(v) for k, v in asdict(self).items()}


PAPER_MOTOR = DCMotor(J=0.01, b=0.185, R=1.0, L=0.5, K1=0.65, K2=0.1)
"""Parameters that give the paper's eq. (2), ``Gc = 20 / (s² + 20.5 s + 50)``."""


@dataclass(frozen=True)
class DiscreteMotor:
    """ZOH-discretised motor: ``x[k+1] = Ad x[k] + Bd [u[k], τ_load[k]]``."""

    motor: DCMotor
    dt: float
    Ad: np.ndarray
    Bd: np.ndarray

    def arx_theta(self, output: str = "speed") -> tuple[np.ndarray, int, int, int]:
        """The true discrete model in motorid's convention.

        Parameters
        ----------
        output : {"speed", "mean_speed"}
            ``"speed"``: ω sampled at the sample instant (eq. 3: na = 2, nb = 2, nk = 1).
            ``"mean_speed"``: (θ[k] − θ[k−1]) / dt, what an encoder count difference measures
            (na = 2, nb = 3, nk = 1).

        Returns
        -------
        theta, na, nb, nk
            ``theta = [a1..a_na, b1..b_nb]``.
        """
        Ad, bu = self.Ad[:2, :2], self.Bd[:2, 0]
        # characteristic polynomial of the electrical-mechanical block
        a = np.poly(Ad)  # [1, a1, a2]
        if output == "speed":
            c = np.array([0.0, 1.0])
            # numerator of c (zI - A)^-1 b: b1 z + b2
            b1 = c @ bu
            b2 = c @ (Ad @ bu) + a[1] * b1
            return np.array([a[1], a[2], b1, b2]), 2, 2, 1
        if output == "mean_speed":
            # θ[k+1] − θ[k] = Cθ (Ad_full x + Bd u) − θ[k]: use the full 3-state model
            Af, bf = self.Ad, self.Bd[:, 0]
            c = np.array([0.0, 0.0, 1.0]) / self.dt
            # y[k] = (θ[k] − θ[k−1]) / dt; transfer function from u via 3-state model,
            # then cancel the integrator pole at z = 1.
            import control

            sys = control.ss(Af, bf.reshape(-1, 1), c.reshape(1, -1), 0.0, self.dt)
            tf = control.ss2tf(sys)
            num = np.atleast_1d(np.squeeze(tf.num[0][0]))
            den = np.atleast_1d(np.squeeze(tf.den[0][0]))
            # multiply by (1 − z^-1) = (z − 1)/z and cancel (z − 1) from den
            den_red, rem = np.polydiv(den, [1.0, -1.0])
            if np.max(np.abs(rem)) > 1e-9:
                raise RuntimeError("angle model has no integrator to cancel")
            # y = num / (z · den_red) in z; den_red is degree 2, num degree ≤ 2
            num = np.concatenate([np.zeros(3 - len(num)), num])
            den_red = den_red / den_red[0]
            scale = 1.0 / tf.den[0][0][0]
            return np.array([den_red[1], den_red[2], *(num * scale)]), 2, 3, 1
        raise ValueError(f"output must be 'speed' or 'mean_speed', got {output!r}")

    def simulate(self, u: np.ndarray, x0: np.ndarray | None = None,
                 load_torque: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Simulate the linear motor from state ``x0`` (default rest).

        Returns
        -------
        x : ndarray, shape (n + 1, 3)
            States at the sample instants 0..n.
        omega : ndarray, shape (n,)
            Speed ``ω[k]`` at the sample instants 0..n−1 (what eq. 3 predicts from ``u``).
        """
        u = np.asarray(u, dtype=float)
        n = len(u)
        tl = np.broadcast_to(np.asarray(load_torque, dtype=float), (n,))
        x = np.empty((n + 1, 3))
        x[0] = np.zeros(3) if x0 is None else x0
        Bu, Bt = self.Bd[:, 0], self.Bd[:, 1]
        for k in range(n):
            x[k + 1] = self.Ad @ x[k] + Bu * u[k] + Bt * tl[k]
        return x, x[:n, 1]


LOAD_KINDS = ("none", "constant", "step", "random")
"""Load torque profiles a :class:`MotorRig` applies during an experiment."""


@dataclass(frozen=True)
class LoadTorque:
    """Load torque on the shaft during an experiment (N·m, opposing positive speed).

    Parameters
    ----------
    kind : {"none", "constant", "step", "random"}
        ``"constant"``: ``torque`` all the time (also while resting); ``"step"``: ``torque``
        from ``at`` seconds after the experiment's first sample on; ``"random"``: a
        Gauss–Markov torque of standard deviation ``torque`` and correlation time
        ``correlation_time`` (0: a new independent value every sample), held over each period.
    torque : float
        Level, step height or standard deviation, N·m.
    at : float
        Step time, s since the experiment's start.
    correlation_time : float
        Random load: time constant of its first-order correlation, s.
    """

    kind: str = "none"
    torque: float = 0.0
    at: float = 0.0
    correlation_time: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in LOAD_KINDS:
            raise ValueError(f"load kind {self.kind!r} is not one of {', '.join(LOAD_KINDS)}")
        if not math.isfinite(self.torque):
            raise ValueError(f"load torque must be finite, got {self.torque!r}")
        if self.kind == "random" and self.torque < 0:
            raise ValueError(f"random load torque (its σ) must be ≥ 0, got {self.torque!r}")
        if not self.at >= 0:
            raise ValueError(f"load step time 'at' must be ≥ 0 s, got {self.at!r}")
        if not self.correlation_time >= 0:
            raise ValueError(f"load correlation_time must be ≥ 0 s, got {self.correlation_time!r}")


@dataclass(frozen=True)
class RigOptions:
    """What a real rig adds around the linear motor. Defaults are the ideal linear motor.

    Parameters
    ----------
    noise_std : float
        Standard deviation of white Gaussian noise added to the measured speed, rad/s.
    noise_percent : float
        The same as a percentage of the steady-state speed for the experiment's peak input
        voltage (the paper's 3 %); used when ``noise_std`` is 0.
    encoder_cpr : int
        Encoder counts per revolution after ×4 decoding; 0 measures ω exactly at the sample
        instant. With an encoder the measured speed is the mean over the period that ends at
        the sample instant, ``(count[k] − count[k−1]) · 2π / (cpr · dt)``.
    supply_voltage : float
        H-bridge supply, V: the applied voltage saturates at ``±supply_voltage``; 0 means none.
    pwm_max : int
        Full-scale PWM duty (255 for 8-bit PWM): the applied voltage is rounded to
        ``supply_voltage / pwm_max`` steps; 0 means a continuous voltage. Needs a supply.
    friction : float
        Coulomb friction torque, N·m (stiction equal to it: a stopped shaft stays stopped
        while the motor torque is below it).
    load : LoadTorque
        Load torque profile.
    substeps : int
        Integration steps per sample period when friction is on (the linear motor is
        integrated exactly, in one step per period).
    """

    noise_std: float = 0.0
    noise_percent: float = 0.0
    encoder_cpr: int = 0
    supply_voltage: float = 0.0
    pwm_max: int = 0
    friction: float = 0.0
    load: LoadTorque = field(default_factory=LoadTorque)
    substeps: int = 20

    def __post_init__(self) -> None:
        for name in ("noise_std", "noise_percent", "supply_voltage", "friction"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number ≥ 0, got {value!r}")
        for name in ("encoder_cpr", "pwm_max"):
            value = getattr(self, name)
            if int(value) != value or value < 0:
                raise ValueError(f"{name} must be an integer ≥ 0, got {value!r}")
        if self.pwm_max and not self.supply_voltage:
            raise ValueError("pwm_max needs supply_voltage (the volts of full-scale duty); "
                             "set supply_voltage or pwm_max = 0")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"substeps must be an integer ≥ 1, got {self.substeps!r}")

    @property
    def measurement(self) -> str:
        """``"mean_speed"`` with an encoder, ``"speed"`` without (see ``arx_theta``)."""
        return "mean_speed" if self.encoder_cpr else "speed"

    @property
    def is_linear(self) -> bool:
        """True when the rig is the linear motor of eq. (1) plus output noise only."""
        return (not self.supply_voltage and not self.pwm_max and not self.friction
                and not self.encoder_cpr and self.load.kind in ("none", "constant"))


class MotorRig:
    """A simulated rig: the motor's state carried from block to block and across rests.

    Parameters
    ----------
    motor : DCMotor
        Physical parameters.
    dt : float
        Sample period, s.
    options : RigOptions
        Saturation, PWM, friction, load, encoder and noise.
    seed : int
        Seed of the noise and random-load generator.

    Examples
    --------
    >>> rig = MotorRig(PAPER_MOTOR, 0.1, RigOptions())
    >>> rig.start_experiment()
    >>> y = rig.measure(rig.applied_voltage(np.r_[0.0, np.ones(31)]))
    >>> round(float(y[2]), 4)
    0.0541
    """

    def __init__(self, motor: DCMotor, dt: float, options: RigOptions | None = None,
                 seed: int = 0) -> None:
        self.motor = motor
        self.dt = float(dt)
        self.options = options if options is not None else RigOptions()
        self.discrete = motor.discretize(self.dt)
        self.rng = np.random.default_rng(seed)
        self.x = np.zeros(3)
        self._t_exp = 0.0
        self._tau_random = 0.0
        self._count_prev = 0
        self.noise_sigma = 0.0
        self._rest_cache: dict[tuple[float, float], np.ndarray] = {}
        sub = self.options.substeps
        fine = motor.discretize(self.dt / sub)
        self._fine = (fine.Ad, fine.Bd)
        self._elec_decay = math.exp(-motor.R * self.dt / sub / motor.L)

    # -- input side ------------------------------------------------------------------------
    def applied_voltage(self, u: np.ndarray) -> np.ndarray:
        """The voltage the rig applies for the requested ``u``: supply saturation, PWM steps."""
        u = np.asarray(u, dtype=float)
        o = self.options
        if o.supply_voltage:
            u = np.clip(u, -o.supply_voltage, o.supply_voltage)
        if o.pwm_max:
            u = np.rint(u / o.supply_voltage * o.pwm_max) * (o.supply_voltage / o.pwm_max)
        return u

    def true_theta(self) -> tuple[np.ndarray, int, int, int]:
        """The true ARX model of what this rig measures (``speed`` or ``mean_speed``)."""
        return self.discrete.arx_theta(self.options.measurement)

    def noise_for_peak(self, peak_voltage: float) -> float:
        """The noise σ (rad/s) for an experiment whose largest input is ``peak_voltage``."""
        o = self.options
        if o.noise_std:
            return o.noise_std
        return o.noise_percent / 100.0 * abs(self.motor.static_gain * peak_voltage)

    # -- experiment ------------------------------------------------------------------------
    def start_experiment(self, noise_sigma: float = 0.0) -> None:
        """Mark the next sample as sample 0 of an experiment with measurement noise σ."""
        self._t_exp = 0.0
        self.noise_sigma = float(noise_sigma)

    def _load(self, n: int) -> np.ndarray:
        load = self.options.load
        if load.kind == "none":
            return np.zeros(n)
        if load.kind == "constant":
            return np.full(n, load.torque)
        t = self._t_exp + np.arange(n) * self.dt
        if load.kind == "step":
            return np.where(t >= load.at - 1e-12, load.torque, 0.0)
        # random: Gauss–Markov, held over each sample period
        phi = math.exp(-self.dt / load.correlation_time) if load.correlation_time else 0.0
        e = self.rng.standard_normal(n) * load.torque * math.sqrt(1.0 - phi * phi)
        out = np.empty(n)
        tau = self._tau_random
        for k in range(n):
            tau = phi * tau + e[k]
            out[k] = tau
        self._tau_random = tau
        return out

    def _count(self, theta: float) -> int:
        return math.floor(theta * self.options.encoder_cpr / (2 * math.pi))

    def measure(self, u_applied: np.ndarray) -> np.ndarray:
        """Apply ``u_applied[k]`` over period k and return the measured speed ``y[k]``.

        ``y[k]`` is taken at sample instant k, before ``u[k]`` acts: ω(t_k) without an
        encoder, the mean speed over the period ending at t_k with one. Noise is added last.
        """
        u = np.asarray(u_applied, dtype=float)
        n = len(u)
        tau = self._load(n)
        states = self._advance(u, tau)  # states at instants k = 0..n (n + 1 rows)
        if self.options.encoder_cpr:
            cpr = self.options.encoder_cpr
            counts = np.floor(states[:n, 2] * cpr / (2 * math.pi)).astype(np.int64)
            prev = np.concatenate([[self._count_prev], counts[:-1]])
            y = (counts - prev) * (2 * math.pi / (cpr * self.dt))
            self._count_prev = int(counts[-1])
        else:
            y = states[:n, 1].copy()
        if self.noise_sigma:
            y = y + self.rng.normal(0.0, self.noise_sigma, n)
        self._t_exp += n * self.dt
        return y

    def rest(self, duration: float) -> None:
        """Let the motor run down with zero input for ``duration`` seconds."""
        if duration <= 0:
            return
        load = self.options.load
        tau = load.torque if load.kind == "constant" else 0.0
        if self.options.friction == 0.0:
            # exact: x(t + T) = e^{AT} x + ∫ e^{As} ds B τ, in one matrix exponential
            key = (float(duration), float(tau))
            E = self._rest_cache.get(key)
            if E is None:
                A, B = self.motor.state_space()
                M = np.zeros((4, 4))
                M[:3, :3] = A
                M[:3, 3] = B[:, 1] * tau
                E = self._rest_cache[key] = expm(M * duration)
            self.x = E[:3, :3] @ self.x + E[:3, 3]
        else:
            steps = max(1, min(int(round(duration / self.dt)), 400))
            h = duration / steps
            sub = MotorRig(self.motor, h, RigOptions(friction=self.options.friction,
                                                     substeps=self.options.substeps))
            sub.x = self.x
            sub._advance(np.zeros(steps), np.full(steps, tau))
            self.x = sub.x
        if self.options.encoder_cpr:
            # the count one period before the next sample instant: the motor is (nearly) still
            w = self.x[1]
            self._count_prev = self._count(self.x[2] - w * self.dt)

    # -- integration -----------------------------------------------------------------------
    def _advance(self, u: np.ndarray, tau: np.ndarray) -> np.ndarray:
        n = len(u)
        out = np.empty((n + 1, 3))
        out[0] = self.x
        if self.options.friction == 0.0:
            Ad, Bd = self.discrete.Ad, self.discrete.Bd
            (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = Ad.tolist()
            (bu0, bt0), (bu1, bt1), (bu2, bt2) = Bd.tolist()
            x0, x1, x2 = self.x.tolist()
            uu, tt = u.tolist(), tau.tolist()
            rows = []
            for k in range(n):
                uk, tk = uu[k], tt[k]
                x0, x1, x2 = (a00 * x0 + a01 * x1 + a02 * x2 + bu0 * uk + bt0 * tk,
                              a10 * x0 + a11 * x1 + a12 * x2 + bu1 * uk + bt1 * tk,
                              a20 * x0 + a21 * x1 + a22 * x2 + bu2 * uk + bt2 * tk)
                rows.append((x0, x1, x2))
            if n:
                out[1:] = rows
        else:
            x = self.x.copy()
            for k in range(n):
                for _ in range(self.options.substeps):
                    x = self._friction_substep(x, u[k], tau[k])
                out[k + 1] = x
        self.x = out[n].copy()
        return out

    def _friction_substep(self, x: np.ndarray, u: float, tau_load: float) -> np.ndarray:
        m, tc = self.motor, self.options.friction
        Ad, Bd = self._fine
        i, w, th = x
        if w == 0.0:
            drive = m.K2 * i - tau_load
            if abs(drive) <= tc:
                # stuck: only the current moves (ω = 0, no back-EMF)
                i_ss = u / m.R
                i = i_ss + (i - i_ss) * self._elec_decay
                return np.array([i, 0.0, th])
            direction = math.copysign(1.0, drive)
        else:
            direction = math.copysign(1.0, w)
        new = Ad @ x + Bd[:, 0] * u + Bd[:, 1] * (tau_load + tc * direction)
        if new[1] * direction < 0.0:  # friction would reverse the shaft: it stops instead
            new[1] = 0.0
        return new
