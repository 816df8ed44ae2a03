"""The simulated rig: the one plant behind ``--sim``, the emulator and the tests.

:class:`MotorRig` adds what a real rig has around the linear motor of :mod:`motorid.motor`:
a supply that saturates, PWM that quantises the voltage, a driver dead zone, Coulomb friction
with stiction (optionally different in each direction, with direction-dependent viscous
friction), a constant torque offset, a load torque (constant, step or random), an incremental
encoder that quantises the angle, and measurement noise; all seeded. The motor's state is
carried from block to block and across rests, so a rig behaves like one physical motor over a
whole session.

The equations are those of :mod:`motorid.ident.physical`, which fits them::

    u_eff = dz(u, u_dz) = sgn(u) · max(|u| − u_dz, 0)
    L di/dt = u_eff − R i − K1 ω
    J dω/dt = K2 i − b_d ω − Fc_d · d − τ0 − τ_load      (d = sgn ω, moving)
    ω = 0 while −Fc₋ ≤ K2 i − τ0 − τ_load ≤ Fc₊          (stuck)

with ``b_d, Fc_d`` the viscous and Coulomb terms of the direction of motion. With friction the
period is integrated in ``substeps`` exact zero-order-hold steps, the friction torque held in
each; a step that would reverse the shaft stops it instead (see :meth:`MotorRig._friction_rows`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from motorid.motor import DCMotor

__all__ = ["LOAD_KINDS", "DRIFT_PARAMETERS", "DRIFT_RESOLUTION", "LoadTorque", "ParameterDrift",
           "RigOptions", "MotorRig", "RigSample", "CurrentSensor"]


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


DRIFT_PARAMETERS = ("J", "b", "R", "L", "K", "K1", "K2", "friction", "deadzone",
                    "torque_offset")
"""Physical parameters a :class:`ParameterDrift` can change (``K`` changes K1 and K2 together,
as wear or a weakened magnet does)."""

DRIFT_RESOLUTION = 1.0
"""s: a ramp's parameter is held constant over each second of rig time (a step is exact to
the sample)."""


@dataclass(frozen=True)
class ParameterDrift:
    """A physical parameter that changes with the rig's running time: a step or a ramp.

    Parameters
    ----------
    parameter : str
        One of :data:`DRIFT_PARAMETERS`.
    change : float
        Relative change at the end: 0.3 is +30 %, −0.1 is −10 %, 1.0 doubles it (> −1).
    at : float
        Rig time (s since the rig was powered on) when the change starts.
    ramp : float
        Seconds over which it grows linearly to ``change``; 0 is a step at ``at``.

    Examples
    --------
    >>> d = ParameterDrift("b", 0.3, at=3600.0, ramp=7200.0)
    >>> d.factor(0.0), d.factor(7200.0), d.factor(20000.0)
    (1.0, 1.15, 1.3)
    """

    parameter: str
    change: float
    at: float = 0.0
    ramp: float = 0.0

    def __post_init__(self) -> None:
        if self.parameter not in DRIFT_PARAMETERS:
            raise ValueError(f"drift parameter {self.parameter!r} is not one of "
                             f"{', '.join(DRIFT_PARAMETERS)}")
        if not (math.isfinite(self.change) and self.change > -1):
            raise ValueError(f"drift change must be a relative change > −1 (0.3 = +30 %), got "
                             f"{self.change!r}")
        for name in ("at", "ramp"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"drift {name} must be ≥ 0 s, got {value!r}")

    def factor(self, t: float) -> float:
        """The parameter's multiplier at rig time ``t`` (s)."""
        if t < self.at:
            return 1.0
        if not self.ramp or t >= self.at + self.ramp:
            return 1.0 + self.change
        return 1.0 + self.change * (t - self.at) / self.ramp

    def changes_after(self, t: float) -> float:
        """The next rig time after ``t`` at which the held value changes (``inf``: never)."""
        if t < self.at:
            return self.at
        if self.ramp and t < self.at + self.ramp:
            return min(self.at + self.ramp,
                       (math.floor(t / DRIFT_RESOLUTION + 1e-9) + 1) * DRIFT_RESOLUTION)
        return math.inf

    def held(self, t: float) -> float:
        """The multiplier the rig holds at ``t``: a ramp's value at the start of its second."""
        if self.ramp and self.at < t < self.at + self.ramp:
            return self.factor(max(self.at, math.floor(t / DRIFT_RESOLUTION + 1e-9)
                                   * DRIFT_RESOLUTION))
        return self.factor(t)


def drifted(motor: DCMotor, options: RigOptions, t: float) -> tuple[DCMotor, RigOptions]:
    """The motor and rig options that ``options.drift`` gives at rig time ``t``."""
    m: dict[str, float] = {}
    o: dict[str, float] = {}
    for d in options.drift:
        f = d.held(t)
        names = ("K1", "K2") if d.parameter == "K" else (d.parameter,)
        for name in names:
            if name in ("friction", "deadzone", "torque_offset"):
                o[name] = o.get(name, getattr(options, name)) * f
            else:
                m[name] = m.get(name, getattr(motor, name)) * f
    return (dataclasses.replace(motor, **m) if m else motor,
            dataclasses.replace(options, **o) if o else options)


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
        while the motor torque is below it). With ``friction_negative`` set, the torque for
        positive speeds.
    friction_negative : float or None
        Coulomb friction for negative speeds, N·m; ``None``: the same as ``friction``.
    viscous_negative : float or None
        Viscous friction for negative speeds, N·m·s/rad; ``None``: the motor's ``b`` in both
        directions.
    torque_offset : float
        Constant torque τ0 opposing positive speed, N·m, in every direction and at rest
        (gravity on an arm, a preloaded spring, brush asymmetry).
    deadzone : float
        Driver dead zone u_dz, V: the motor sees ``sgn(u) · max(|u| − u_dz, 0)`` (a bipolar
        H-bridge's voltage drop, PWM dead time). The applied (recorded) voltage is ``u``.
    load : LoadTorque
        Load torque profile.
    substeps : int
        Integration steps per sample period when friction is on (the linear motor is
        integrated exactly, in one step per period).
    drift : tuple of ParameterDrift
        Physical parameters that change with the rig's running time (``[sim.drift]``).
    """

    noise_std: float = 0.0
    noise_percent: float = 0.0
    encoder_cpr: int = 0
    supply_voltage: float = 0.0
    pwm_max: int = 0
    friction: float = 0.0
    load: LoadTorque = field(default_factory=LoadTorque)
    substeps: int = 20
    friction_negative: float | None = None
    viscous_negative: float | None = None
    torque_offset: float = 0.0
    deadzone: float = 0.0
    drift: tuple[ParameterDrift, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "drift", tuple(self.drift))
        for name in ("noise_std", "noise_percent", "supply_voltage", "friction", "deadzone"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number ≥ 0, got {value!r}")
        for name in ("friction_negative", "viscous_negative"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number ≥ 0 (or unset), got {value!r}")
        if not math.isfinite(self.torque_offset):
            raise ValueError(f"torque_offset must be finite, got {self.torque_offset!r}")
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
        return (not self.supply_voltage and not self.pwm_max and not self.has_friction
                and not self.deadzone and self.viscous_negative is None
                and not self.encoder_cpr and self.load.kind in ("none", "constant"))

    @property
    def has_friction(self) -> bool:
        """True when Coulomb friction acts in either direction."""
        return bool(self.friction or self.friction_negative)

    def dead_zone(self, u: np.ndarray) -> np.ndarray:
        """The voltage the motor sees for the applied ``u``: ``sgn(u) · max(|u| − u_dz, 0)``."""
        u = np.asarray(u, dtype=float)
        if not self.deadzone:
            return u
        return np.sign(u) * np.maximum(np.abs(u) - self.deadzone, 0.0)


@dataclass(frozen=True)
class CurrentSensor:
    """A current sensor read by an ADC (a shunt amplifier such as an INA169, or a Hall
    sensor such as an ACS712): how a device turns the armature current into counts.

    Parameters
    ----------
    mv_per_a : float
        Sensitivity, mV per A.
    zero_mv : float
        Output at 0 A, mV (mid-supply for a bidirectional Hall sensor, 0 for a shunt amplifier).
    ref_mv : float
        ADC reference, mV.
    bits : int
        ADC resolution.
    noise_std : float
        Sensor noise, A (Gaussian, before quantisation).
    bidirectional : bool
        The output follows the sign of the current; ``False``: the sensor sees the
        magnitude only (the host signs it by the applied voltage).

    Examples
    --------
    >>> s = CurrentSensor(mv_per_a=185.0, zero_mv=2500.0)
    >>> counts = s.adc(np.array([0.0, 1.0, -1.0]))
    >>> counts.tolist(), s.amps(counts).round(3).tolist()
    ([512, 549, 474], [0.013, 0.99, -0.99])
    """

    mv_per_a: float = 1000.0
    zero_mv: float = 0.0
    ref_mv: float = 5000.0
    bits: int = 10
    noise_std: float = 0.0
    bidirectional: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mv_per_a) and self.mv_per_a > 0):
            raise ValueError(f"current sensor mv_per_a must be > 0, got {self.mv_per_a!r}")
        if not (math.isfinite(self.ref_mv) and self.ref_mv > 0):
            raise ValueError(f"current sensor ref_mv must be > 0, got {self.ref_mv!r}")
        if int(self.bits) != self.bits or not 1 <= self.bits <= 16:
            raise ValueError(f"current sensor bits must be 1..16, got {self.bits!r}")
        if not (math.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ValueError(f"current sensor noise_std must be ≥ 0, got {self.noise_std!r}")

    @property
    def amps_per_count(self) -> float:
        """Current per ADC count, A."""
        return self.ref_mv / 2**self.bits / self.mv_per_a

    def adc(self, current: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """ADC counts (int64, clipped to the ADC's range) for the armature ``current`` (A)."""
        i = np.asarray(current, dtype=float)
        if self.noise_std and rng is not None:
            i = i + rng.normal(0.0, self.noise_std, i.shape)
        if not self.bidirectional:
            i = np.abs(i)
        mv = self.zero_mv + i * self.mv_per_a
        counts = np.floor(mv / self.ref_mv * 2**self.bits)
        return np.clip(counts, 0, 2**self.bits - 1).astype(np.int64)

    def amps(self, counts: np.ndarray, sign: np.ndarray | None = None) -> np.ndarray:
        """The current (A) that ``counts`` stand for, at the middle of each count.

        ``sign``: for a magnitude-only sensor, the sign of the applied voltage.
        """
        mv = (np.asarray(counts, dtype=float) + 0.5) * (self.ref_mv / 2**self.bits)
        i = (mv - self.zero_mv) / self.mv_per_a
        if not self.bidirectional and sign is not None:
            i = i * np.sign(sign)
        return i


@dataclass(frozen=True)
class RigSample:
    """What one call of :meth:`MotorRig.sample` measured, one entry per sample instant.

    Attributes
    ----------
    y : ndarray
        Measured speed, rad/s (noise included).
    dcount : ndarray or None
        Encoder count differences (int64) with an encoder, else ``None``.
    i : ndarray
        Armature current at the instants, A (the true state; a sensor adds its own noise
        and quantisation, :class:`CurrentSensor`).
    """

    y: np.ndarray
    dcount: np.ndarray | None
    i: np.ndarray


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

    Notes
    -----
    Sample instant ``k`` of an experiment: the rig measures (``ω(t_k)``, or with an encoder
    the count difference over the period that ends at ``t_k``), then applies ``u[k]`` until
    ``t_{k+1}``. :meth:`measure` returns speeds in rad/s, :meth:`measure_counts` the integer
    count differences a device reports; both advance the same state.

    Examples
    --------
    >>> from motorid.motor import PAPER_MOTOR
    >>> rig = MotorRig(PAPER_MOTOR, 0.1, RigOptions())
    >>> rig.start_experiment()
    >>> y = rig.measure(rig.applied_voltage(np.r_[0.0, np.ones(31)]))
    >>> round(float(y[2]), 4)
    0.0541
    """

    def __init__(self, motor: DCMotor, dt: float, options: RigOptions | None = None,
                 seed: int = 0) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        self.dt = float(dt)
        self.base_motor = motor
        self.base_options = options if options is not None else RigOptions()
        self.clock = 0.0
        """Rig time, s since power-on (experiments and rests): what drifts follow."""
        self.rng = np.random.default_rng(seed)
        self.x = np.zeros(3)
        self._t_exp = 0.0
        self._tau_random = 0.0
        self._count_prev = 0
        self.noise_sigma = 0.0
        self._tune(*drifted(motor, self.base_options, 0.0))

    def _tune(self, motor: DCMotor, options: RigOptions) -> None:
        """Discretise ``motor`` with ``options`` (the parameters in force now)."""
        self.motor = motor
        self.options = options
        self.discrete = motor.discretize(self.dt)
        self._rest_cache: dict[tuple[float, float], np.ndarray] = {}
        o = self.options
        sub = o.substeps
        fine = motor.discretize(self.dt / sub)
        self._fine = (fine.Ad, fine.Bd)
        b_neg = motor.b if o.viscous_negative is None else o.viscous_negative
        if b_neg != motor.b:
            fine_neg = dataclasses.replace(motor, b=b_neg).discretize(self.dt / sub)
            self._fine_neg = (fine_neg.Ad, fine_neg.Bd)
        else:
            self._fine_neg = self._fine
        self._elec_decay = math.exp(-motor.R * self.dt / sub / motor.L)
        # Coulomb friction or a viscous term that depends on the direction: integrate in substeps
        self._directional = o.has_friction or b_neg != motor.b

    def with_period(self, dt: float) -> MotorRig:
        """This rig discretised at another sample period, carrying its state and generator.

        Returns ``self`` when the period is the same.
        """
        if abs(dt - self.dt) <= 1e-15:
            return self
        rig = MotorRig(self.base_motor, dt, self.base_options)
        rig.x, rig.rng, rig._tau_random = self.x.copy(), self.rng, self._tau_random
        rig._count_prev, rig.noise_sigma = self._count_prev, self.noise_sigma
        rig.clock = self.clock
        if self.base_options.drift:
            rig._tune(*drifted(rig.base_motor, rig.base_options, rig.clock))
        return rig

    def _follow_drift(self) -> None:
        """Re-discretise when a drift has changed a parameter by now."""
        motor, options = drifted(self.base_motor, self.base_options, self.clock + 1e-12)
        if motor != self.motor or options != self.options:
            self._tune(motor, options)

    def _drift_run(self, n: int) -> int:
        """How many of the next ``n`` periods run before a drift changes a parameter."""
        nxt = min((d.changes_after(self.clock + 1e-12) for d in self.base_options.drift),
                  default=math.inf)
        if nxt == math.inf:
            return n
        return max(1, min(n, int(math.ceil((nxt - self.clock) / self.dt - 1e-9))))

    @property
    def state(self) -> np.ndarray:
        """Motor state ``[i, ω, θ]`` (A, rad/s, rad) now."""
        return self.x.copy()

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

    def _step(self, u_applied: np.ndarray) -> np.ndarray:
        """Advance over ``len(u)`` periods; the states at the instants before each input."""
        u = np.asarray(u_applied, dtype=float)
        n = len(u)
        if not self.base_options.drift:
            states = self._advance(u, self._load(n))
            self._t_exp += n * self.dt
            self.clock += n * self.dt
            return states[:n]
        out = np.empty((n, 3))
        done = 0
        while done < n:
            self._follow_drift()
            m = self._drift_run(n - done)
            out[done:done + m] = self._advance(u[done:done + m], self._load(m))[:m]
            self._t_exp += m * self.dt
            self.clock += m * self.dt
            done += m
        return out

    def _counts(self, states: np.ndarray) -> np.ndarray:
        counts = np.floor(states[:, 2] * (self.options.encoder_cpr / (2 * math.pi)))
        counts = counts.astype(np.int64)
        dcount = np.diff(counts, prepend=self._count_prev)
        if len(counts):
            self._count_prev = int(counts[-1])
        return dcount

    def measure(self, u_applied: np.ndarray) -> np.ndarray:
        """Apply ``u_applied[k]`` over period k and return the measured speed ``y[k]``.

        ``y[k]`` is taken at sample instant k, before ``u[k]`` acts: ω(t_k) without an
        encoder, the mean speed over the period ending at t_k with one. Noise is added last.
        """
        states = self._step(u_applied)
        n = len(states)
        if self.options.encoder_cpr:
            y = self._counts(states) * (2 * math.pi / (self.options.encoder_cpr * self.dt))
        else:
            y = states[:, 1].copy()
        if self.noise_sigma:
            y = y + self.rng.normal(0.0, self.noise_sigma, n)
        return y

    def measure_counts(self, u_applied: np.ndarray) -> np.ndarray:
        """Like :meth:`measure`, as the encoder count differences a device reports (int64).

        Measurement noise, when set, is rounded to whole counts (a device can only report
        counts). Needs an encoder (``encoder_cpr > 0``).
        """
        if not self.options.encoder_cpr:
            raise ValueError("measure_counts needs an encoder: set encoder_cpr > 0")
        return self._noisy_counts(self._counts(self._step(u_applied)))

    def sample(self, u_applied: np.ndarray) -> RigSample:
        """Apply ``u_applied`` like :meth:`measure` and return everything a device measures:
        the speed, the encoder counts (with an encoder) and the armature current."""
        states = self._step(u_applied)
        i = states[:, 0].copy()
        if self.options.encoder_cpr:
            dcount = self._noisy_counts(self._counts(states))
            y = dcount * (2 * math.pi / (self.options.encoder_cpr * self.dt))
            return RigSample(y, dcount, i)
        y = states[:, 1].copy()
        if self.noise_sigma:
            y = y + self.rng.normal(0.0, self.noise_sigma, len(y))
        return RigSample(y, None, i)

    def _noisy_counts(self, dcount: np.ndarray) -> np.ndarray:
        if self.noise_sigma:
            per_count = 2 * math.pi / (self.options.encoder_cpr * self.dt)
            noise = self.rng.normal(0.0, self.noise_sigma / per_count, len(dcount))
            dcount = dcount + np.rint(noise).astype(np.int64)
        return dcount

    def rest(self, duration: float) -> None:
        """Let the motor run down with zero input for ``duration`` seconds.

        With an encoder, the count one period before the end becomes the reference of the
        next sample (so its count difference covers exactly the period before it).
        """
        if duration <= 0:
            return
        if self.base_options.drift:
            self._follow_drift()
        self.clock += duration
        if self.options.encoder_cpr and duration > self.dt:
            self._coast(duration - self.dt)
            reference = self._count(self.x[2])
            self._coast(self.dt)
            self._count_prev = reference
            return
        self._coast(duration)
        if self.options.encoder_cpr:
            # shorter than a period: extrapolate the count one period back
            self._count_prev = self._count(self.x[2] - self.x[1] * self.dt)

    def _coast(self, duration: float) -> None:
        load = self.options.load
        tau = load.torque if load.kind == "constant" else 0.0
        if not self._directional:
            tau += self.options.torque_offset
            # exact: x(t + T) = e^{AT} x + ∫ e^{As} ds B τ, in one matrix exponential
            key = (float(duration), float(tau))
            E = self._rest_cache.get(key)
            if E is None:
                if len(self._rest_cache) > 64:
                    self._rest_cache.clear()
                A, B = self.motor.state_space()
                M = np.zeros((4, 4))
                M[:3, :3] = A
                M[:3, 3] = B[:, 1] * tau
                E = self._rest_cache[key] = expm(M * duration)
            self.x = E[:3, :3] @ self.x + E[:3, 3]
        else:
            steps = max(1, min(int(round(duration / self.dt)), 400))
            h = duration / steps
            o = self.options
            sub = MotorRig(self.motor, h, RigOptions(
                friction=o.friction, friction_negative=o.friction_negative,
                viscous_negative=o.viscous_negative, torque_offset=o.torque_offset,
                substeps=o.substeps))
            sub.x = self.x
            sub._advance(np.zeros(steps), np.full(steps, tau))
            self.x = sub.x

    # -- integration -----------------------------------------------------------------------
    def _advance(self, u: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Advance over the applied voltages ``u`` and load torques ``tau``, one per period."""
        n = len(u)
        out = np.empty((n + 1, 3))
        out[0] = self.x
        u = self.options.dead_zone(u)
        if not self._directional:
            offset = self.options.torque_offset
            rows = self._linear_rows(self.discrete.Ad, self.discrete.Bd, u,
                                     tau + offset if offset else tau)
        else:
            rows = self._friction_rows(u, tau)
        if n:
            out[1:] = rows
        self.x = out[n].copy()
        return out

    def _linear_rows(self, Ad: np.ndarray, Bd: np.ndarray, u: np.ndarray,
                     tau: np.ndarray) -> list[tuple[float, float, float]]:
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = Ad.tolist()
        (bu0, bt0), (bu1, bt1), (bu2, bt2) = Bd.tolist()
        x0, x1, x2 = self.x.tolist()
        rows = []
        for uk, tk in zip(u.tolist(), tau.tolist(), strict=True):
            x0, x1, x2 = (a00 * x0 + a01 * x1 + a02 * x2 + bu0 * uk + bt0 * tk,
                          a10 * x0 + a11 * x1 + a12 * x2 + bu1 * uk + bt1 * tk,
                          a20 * x0 + a21 * x1 + a22 * x2 + bu2 * uk + bt2 * tk)
            rows.append((x0, x1, x2))
        return rows

    def _friction_rows(self, u: np.ndarray, tau: np.ndarray) -> list[tuple[float, float, float]]:
        """Coulomb friction with stiction, integrated exactly: ``substeps`` exact ZOH steps a
        period detect the events, and each event is placed at its own instant.

        ``u`` is the voltage the motor sees (after the dead zone), ``tau`` the load torque. A
        stopped shaft (ω = 0) stays stuck while the drive ``K2 i − τ0 − τ_load`` lies in
        ``[−Fc₋, Fc₊]`` (only the current moves: ω = 0, no back-EMF); when the drive leaves
        the band it breaks away at that instant. A moving shaft has the friction torque
        ``τ0 + τ_load + Fc_d · d`` and the viscous term of its direction ``d``; when its speed
        reaches zero it sticks or, if the drive is outside the band, reverses — at the instant
        of the zero crossing. (Two zero crossings inside one substep are not resolved.)
        """
        m, o, sub = self.motor, self.options, self.options.substeps
        fp = o.friction
        fn = o.friction if o.friction_negative is None else o.friction_negative
        offset = o.torque_offset
        (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = self._fine[0].tolist()
        (pu0, pt0), (pu1, pt1), (pu2, pt2) = self._fine[1].tolist()
        (n00, n01, n02), (n10, n11, n12), (n20, n21, n22) = self._fine_neg[0].tolist()
        (nu0, nt0), (nu1, nt1), (nu2, nt2) = self._fine_neg[1].tolist()
        decay, k2, r = self._elec_decay, m.K2, m.R
        x0, x1, x2 = self.x.tolist()
        rows = []
        for uk, tk in zip(u.tolist(), tau.tolist(), strict=True):
            tk = tk + offset
            i_ss = uk / r
            for _ in range(sub):
                if x1 == 0.0:
                    drive = k2 * x0 - tk
                    if -fn <= drive <= fp:
                        n0 = i_ss + (x0 - i_ss) * decay
                        if -fn <= k2 * n0 - tk <= fp:   # stuck all through the substep
                            x0 = n0
                            continue
                        x0, x1, x2 = self._exact_substep(x0, x1, x2, uk, tk, fp, fn)
                        continue
                    positive = drive > 0
                else:
                    positive = x1 > 0
                if positive:
                    te = tk + fp
                    n1 = p10 * x0 + p11 * x1 + p12 * x2 + pu1 * uk + pt1 * te
                    if n1 <= 0.0:  # the speed reaches zero inside the substep
                        x0, x1, x2 = self._exact_substep(x0, x1, x2, uk, tk, fp, fn)
                        continue
                    n0 = p00 * x0 + p01 * x1 + p02 * x2 + pu0 * uk + pt0 * te
                    n2 = p20 * x0 + p21 * x1 + p22 * x2 + pu2 * uk + pt2 * te
                else:
                    te = tk - fn
                    n1 = n10 * x0 + n11 * x1 + n12 * x2 + nu1 * uk + nt1 * te
                    if n1 >= 0.0:
                        x0, x1, x2 = self._exact_substep(x0, x1, x2, uk, tk, fp, fn)
                        continue
                    n0 = n00 * x0 + n01 * x1 + n02 * x2 + nu0 * uk + nt0 * te
                    n2 = n20 * x0 + n21 * x1 + n22 * x2 + nu2 * uk + nt2 * te
                x0, x1, x2 = n0, n1, n2
            rows.append((x0, x1, x2))
        return rows

    def _moving(self, direction: int, uk: float, tk: float, fp: float, fn: float
                ) -> tuple[np.ndarray, np.ndarray]:
        """Continuous ``ẋ = A x + g`` of ``[i, ω, θ]`` moving in ``direction``."""
        m, o = self.motor, self.options
        b = m.b if direction > 0 or o.viscous_negative is None else o.viscous_negative
        te = tk + (fp if direction > 0 else -fn)
        A = np.array([[-m.R / m.L, -m.K1 / m.L, 0.0], [m.K2 / m.J, -b / m.J, 0.0],
                      [0.0, 1.0, 0.0]])
        return A, np.array([uk / m.L, -te / m.J, 0.0])

    def _exact_substep(self, x0: float, x1: float, x2: float, uk: float, tk: float,
                       fp: float, fn: float) -> tuple[float, float, float]:
        """One substep in which the shaft stops, sticks, breaks away or reverses, each event
        at its own instant (see :mod:`motorid.ident.physical.events`)."""
        from motorid.ident.physical.events import breakaway_time, crossing_time, expm_small

        m = self.motor
        k2 = m.K2
        remaining = self.dt / self.options.substeps
        x = np.array([x0, x1, x2])
        i_ss = uk / m.R
        tau_e = m.L / m.R
        forced = 0
        for _ in range(8):
            if remaining <= 0.0:
                break
            if x[1] == 0.0 and not forced:
                drive = k2 * x[0] - tk
                if -fn <= drive <= fp:
                    i_end = i_ss + (x[0] - i_ss) * math.exp(-remaining / tau_e)
                    d_end = k2 * i_end - tk
                    if -fn <= d_end <= fp:
                        x[0] = i_end
                        break
                    edge = fp if d_end > fp else -fn
                    i_edge = (edge + tk) / k2
                    t_b = min(max(breakaway_time(x[0], i_ss, i_edge, tau_e), 0.0), remaining)
                    x[0] = i_edge
                    remaining -= t_b
                    forced = 1 if d_end > fp else -1
                    continue
                direction = 1 if drive > 0 else -1
            else:
                direction = forced or (1 if x[1] > 0 else -1)
            forced = 0
            A, g = self._moving(direction, uk, tk, fp, fn)
            Z = np.zeros((4, 4))
            Z[:3, :3] = A * remaining
            Z[:3, 3] = g * remaining
            E = expm_small(Z)
            end = E[:3, :3] @ x + E[:3, 3]
            if end[1] * direction > 0.0:
                x = end
                break
            t = crossing_time(A[:2, :2], g[:2], x[:2], 1, remaining)
            Z[:3, :3] = A * t
            Z[:3, 3] = g * t
            E = expm_small(Z)
            x = E[:3, :3] @ x + E[:3, 3]
            x[1] = 0.0
            remaining -= t
        return float(x[0]), float(x[1]), float(x[2])
