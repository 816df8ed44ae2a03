"""DC motor physics: the paper's eq. (1) and its exact zero-order-hold discretisation.

State ``x = [i, ω, θ]`` (armature current A, shaft speed rad/s, shaft angle rad), input
armature voltage ``u`` (V)::

    L di/dt = u − R i − K1 ω
    J dω/dt = K2 i − b ω − τ_load
    dθ/dt  = ω

so that ``ω(s)/u(s) = K2 / (J L s² + (J R + b L) s + (b R + K1 K2))`` (eq. 1).

This module is the linear physics only; :mod:`motorid.rig` builds the simulated rig
(saturation, PWM, friction, load, encoder, noise) on it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.linalg import expm

__all__ = ["DCMotor", "PAPER_MOTOR", "DiscreteMotor"]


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

    Examples
    --------
    The paper's motor gives its eq. (2) and, sampled at 0.1 s, its eq. (3):

    >>> num, den = PAPER_MOTOR.tf_coefficients()
    >>> num.tolist(), den.round(6).tolist()
    ([20.0], [1.0, 20.5, 50.0])
    >>> round(PAPER_MOTOR.static_gain, 6)
    0.4
    >>> theta, na, nb, nk = PAPER_MOTOR.discretize(0.1).arx_theta("speed")
    >>> theta.round(4).tolist(), (na, nb, nk)
    ([-0.9244, 0.1287, 0.0541, 0.0276], (2, 2, 1))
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
