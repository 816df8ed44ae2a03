"""Simulation of a physical structure from rest, with its forward sensitivities.

The model is the continuous-time one of :mod:`motorid.ident.physical.structure`, integrated
as :class:`motorid.rig.MotorRig` integrates the simulated motor: the linear dynamics of each
mode (forward, backward, stuck) exactly (zero-order hold), ``substeps`` per period as the
grid on which events are detected, and every event — a stop, a break-away, a reversal —
placed at its own instant inside its substep (:mod:`motorid.ident.physical.events`).

Computing substep by substep in Python would be slow, so the simulation runs in rounds:

- **clean periods** (the shaft keeps its mode through every substep) are computed many at a
  time by the exact full-period map of that mode (the composition of its substeps), as a
  linear recursion in :func:`scipy.signal.lfilter`; the speeds at the substep ends (stuck:
  the drive at the substep boundaries) are checked, vectorised, for the first period that is
  not clean;
- **switching periods** are integrated substep by substep, vectorised over the experiments
  that switch in the same round, and the substeps with an event piece by piece.

The sensitivities ``∂x/∂p`` follow the same maps (their derivatives from one matrix
exponential of a block-triangular matrix) and, at each event, the jump of the continuous-time
model ``s⁺ = s⁻ + (f⁻ − f⁺) ∂t*/∂p`` with ``∂t*/∂p = −s_ω⁻ / f_ω⁻``: a stop that sticks sets
the speed's sensitivity to zero (``f⁺ = 0``), a reversal scales it by ``f⁺/f⁻`` (the ratios
of the accelerations after and before the zero crossing), a break-away leaves it (there
``f⁺ = f⁻ = 0``). Because events are placed exactly, the simulated output is continuous in
the parameters and these are its derivatives.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from motorid.ident.physical.events import breakaway_time, crossing_time, expm_small
from motorid.ident.physical.structure import Structure, dead_zone

__all__ = ["Simulation", "simulate_structure", "CHUNK"]

CHUNK = 128
"""Sample periods computed in one linear step of a round (the work past a switch is redone)."""

SCALAR_EVENTS = 3
"""Substeps with events in one round up to which they are integrated row by row (above, all
rows at once: less Python per row, more numpy per call)."""


@dataclass
class _Maps:
    """One mode's step map ``x⁺ = Φ x + Γ w``, displacement ``c̄·x + d̄·w`` and derivatives."""

    Phi: np.ndarray
    Gam: np.ndarray
    cbar: np.ndarray
    dbar: np.ndarray
    dPhi: np.ndarray   # (P, ns, ns)
    dGam: np.ndarray   # (P, ns, 2)
    dcbar: np.ndarray  # (P, ns)
    ddbar: np.ndarray  # (P, 2)


@dataclass
class _Mode:
    full: _Maps        # one period
    powers: _Maps      # q substeps for q = 0..N, stacked on a leading axis
    check: np.ndarray  # (N or N + 1, ns + 2): substep speeds (moving) or drives (stuck)
    tau: float
    dtau: np.ndarray   # (P,)


def _block(structure: Structure, A: np.ndarray, B: np.ndarray, dAB: dict,
           free: tuple[str, ...], T: float, sens: bool, exponential: bool = True
           ) -> tuple[np.ndarray, list[int]]:
    """``e^{ZT}`` of ``Z = [[A, B, 0], [0, 0, 0], [e_ωᵀ, 0, 0]]`` (state, the two inputs and
    the displacement) and, in its first block row, the derivatives along each free
    parameter's ``dZ``: one exponential of ``[[Z, dZ_1, …], [0, Z, 0 …], …]``."""
    ns = structure.n_states
    n = ns + 3
    Z = np.zeros((n, n))
    Z[:ns, :ns] = A
    Z[:ns, ns:ns + 2] = B
    Z[ns + 2, structure.speed_index] = 1.0  # the displacement integrates the speed
    entering = [q for q, name in enumerate(free) if name in dAB] if sens else []
    m = len(entering)
    big = np.zeros((n * (m + 1), n * (m + 1)))
    for j in range(m + 1):
        big[j * n:(j + 1) * n, j * n:(j + 1) * n] = Z * T
    for j, q in enumerate(entering, start=1):
        dA, dB = dAB[free[q]]
        big[:ns, j * n:j * n + ns] = dA * T
        big[:ns, j * n + ns:j * n + ns + 2] = dB * T
    return (expm_small(big) if exponential else big), entering


def _unpack(structure: Structure, Ebig: np.ndarray, entering: list[int], P: int) -> _Maps:
    """Split block exponentials (one, or stacked on leading axes) into the maps."""
    ns = structure.n_states
    n = ns + 3
    E = Ebig[..., :n, :n]
    lead = Ebig.shape[:-2]
    dE = np.zeros((*lead, P, n, n))
    for j, q in enumerate(entering, start=1):
        dE[..., q, :, :] = Ebig[..., :n, j * n:(j + 1) * n]
    return _Maps(E[..., :ns, :ns].copy(), E[..., :ns, ns:ns + 2].copy(),
                 E[..., ns + 2, :ns].copy(), E[..., ns + 2, ns:ns + 2].copy(),
                 dE[..., :ns, :ns].copy(), dE[..., :ns, ns:ns + 2].copy(),
                 dE[..., ns + 2, :ns].copy(), dE[..., ns + 2, ns:ns + 2].copy())


def _maps(structure: Structure, A: np.ndarray, B: np.ndarray, dAB: dict, free: tuple[str, ...],
          dt: float, sens: bool) -> tuple[_Maps, _Maps]:
    """The maps of one mode over ``q`` substeps for ``q = 0..N`` (stacked) and over the
    period (``q = N``, the composition of its substeps, as the rig integrates)."""
    N = structure.substeps
    if not structure.directional:   # no events: only the period's map is used
        Efull, entering = _block(structure, A, B, dAB, free, dt, sens)
        full = _unpack(structure, Efull, entering, len(free))
        return full, full
    Esub, entering = _block(structure, A, B, dAB, free, dt / N, sens)
    seq = np.empty((N + 1, *Esub.shape))
    seq[0] = np.eye(Esub.shape[0])
    for q in range(1, N + 1):
        seq[q] = seq[q - 1] @ Esub
    powers = _unpack(structure, seq, entering, len(free))
    full = _Maps(*(getattr(powers, f)[N] for f in _Maps.__dataclass_fields__))
    return powers, full


def _recurse(Phi: np.ndarray, x0: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``x_{j+1} = Φ x_j + g_j`` from ``x0``: shape ``(..., C + 1, ns)`` (``x0`` first).

    Through :func:`scipy.signal.lfilter`: a first-order filter for one state; for two, each
    component obeys ``x_{j+2} + a1 x_{j+1} + a2 x_j = g_{j+1} + (Φ + a1 I) g_j`` (Cayley–
    Hamilton, ``a1 = −tr Φ``, ``a2 = det Φ``), one second-order filter for every component.
    """
    ns = Phi.shape[0]
    C = g.shape[-2]
    batch = x0.shape[:-1]
    out = np.empty((*batch, C + 1, ns))
    out[..., 0, :] = x0
    if C == 0:
        return out
    if ns == 1:
        phi = float(Phi[0, 0])
        rows = g[..., 0].reshape(-1, C)
        zi = (phi * x0[..., 0]).reshape(-1, 1)
        y, _ = lfilter([1.0], [1.0, -phi], rows, axis=-1, zi=zi)
        out[..., 1:, 0] = y.reshape(*batch, C)
        return out
    x1 = x0 @ Phi.T + g[..., 0, :]
    out[..., 1, :] = x1
    if C == 1:
        return out
    a1 = -float(Phi[0, 0] + Phi[1, 1])
    a2 = float(Phi[0, 0] * Phi[1, 1] - Phi[0, 1] * Phi[1, 0])
    M = Phi + a1 * np.eye(2)
    F = g[..., 1:, :] + g[..., :-1, :] @ M.T          # (..., C − 1, 2)
    rows = np.moveaxis(F, -1, -2).reshape(-1, C - 1)  # (rows·2, C − 1)
    x0r = x0.reshape(-1)
    x1r = x1.reshape(-1)
    zi = np.stack([-a1 * x1r - a2 * x0r, -a2 * x1r], axis=-1)
    y, _ = lfilter([1.0], [1.0, a1, a2], rows, axis=-1, zi=zi)
    out[..., 2:, :] = np.moveaxis(y.reshape(*batch, 2, C - 1), -2, -1)
    return out


@dataclass
class Simulation:
    """States and per-period displacements of a batch of experiments (and sensitivities).

    Attributes
    ----------
    x : ndarray, shape (E, n + 1, ns)
        States at the sample instants 0..n.
    disp : ndarray, shape (E, n)
        Displacement (angle or position) over each period.
    sx : ndarray, shape (E, n + 1, ns, P) or None
    sdisp : ndarray, shape (E, n, P) or None
        Their derivatives by the free parameters.
    switches : int
        Periods integrated substep by substep (stops, break-aways, reversals).
    """

    structure: Structure
    dt: float
    x: np.ndarray
    disp: np.ndarray
    sx: np.ndarray | None
    sdisp: np.ndarray | None
    switches: int

    def speed(self) -> np.ndarray:
        """What the speed sensor reads, ``(E, n)``: ω at the instants, or the mean speed over
        the period that ends at each instant (0 at the first instant: from rest)."""
        st = self.structure
        if st.measurement == "speed":
            return self.x[:, :-1, st.speed_index]
        out = np.empty_like(self.disp)
        out[:, 0] = self.x[:, 0, st.speed_index]
        out[:, 1:] = self.disp[:, :-1] / self.dt
        return out

    def speed_sensitivity(self) -> np.ndarray:
        """``∂ speed / ∂p``, shape ``(E, n, P)``."""
        st = self.structure
        if st.measurement == "speed":
            return self.sx[:, :-1, st.speed_index, :]
        out = np.empty_like(self.sdisp)
        out[:, 0] = self.sx[:, 0, st.speed_index, :]
        out[:, 1:] = self.sdisp[:, :-1] / self.dt
        return out

    def current(self) -> np.ndarray:
        """Armature current at the instants, ``(E, n)`` (motor structure)."""
        return self.x[:, :-1, 0]

    def current_sensitivity(self) -> np.ndarray:
        """``∂i/∂p``, shape ``(E, n, P)``."""
        return self.sx[:, :-1, 0, :]


def simulate_structure(structure: Structure, params: Mapping[str, float], u: np.ndarray,
                       dt: float, free: tuple[str, ...] = (), *, sensitivities: bool = False,
                       x0: np.ndarray | None = None, chunk: int = CHUNK) -> Simulation:
    """Simulate ``structure`` with ``params`` for the inputs ``u`` (E × n), from rest.

    Parameters
    ----------
    structure : Structure
    params : mapping
        Every parameter of the structure by name.
    u : ndarray, shape (E, n) or (n,)
        Input per period (volts, or the mechanical structure's input units).
    dt : float
        Sample period, s.
    free : tuple of str
        Parameters to differentiate by (with ``sensitivities``).
    sensitivities : bool
        Also compute ``∂x/∂p`` and ``∂disp/∂p``.
    x0 : ndarray, shape (E, ns), optional
        Initial states (default rest: zero, stuck).
    chunk : int
        Periods per linear step of a round.
    """
    u = np.atleast_2d(np.asarray(u, dtype=float))
    E, n = u.shape
    ns, om = structure.n_states, structure.speed_index
    free = tuple(free) if sensitivities else ()
    P = len(free)
    sensitivities = sensitivities and P > 0
    u_dz = float(params["u_dz"]) if structure.deadzone else 0.0
    ueff, dueff = dead_zone(u, u_dz)
    q_dz = free.index("u_dz") if "u_dz" in free else -1

    modes: dict[int, _Mode] = {}
    continuous: dict[int, tuple] = {}
    for m in structure.modes:
        A, B, dAB = structure.matrices(params, m, free)
        powers, full = _maps(structure, A, B, dAB, free, dt, sensitivities)
        tau, grad = structure.torque(params, m)
        dtau = np.array([grad.get(name, 0.0) for name in free])
        step = np.concatenate([powers.Phi, powers.Gam], axis=-1)     # (N + 1, ns, ns + 2)
        if not structure.directional:
            check = np.zeros((0, ns + 2))
        elif m == 0:   # stuck: the drive at the substep boundaries 0..N
            cx, cu, _c0 = structure.drive_coefficients(params)
            check = cx @ step
            check[:, ns] += cu
        else:        # moving: the speed at the ends of substeps 1..N
            check = step[1:, om]
        modes[m] = _Mode(full, powers, check, tau, dtau)
        continuous[m] = (A, B, dAB, tau, dtau)

    x = np.zeros((E, n + 1, ns))
    if x0 is not None:
        x[:, 0] = np.asarray(x0, dtype=float).reshape(E, ns)
    disp = np.zeros((E, n))
    sx = np.zeros((E, n + 1, ns, P))
    sdisp = np.zeros((E, n, P))
    sim = Simulation(structure, dt, x, disp, sx, sdisp, 0)
    if n == 0:
        return sim
    ctx = _Context(structure, params, modes, continuous, ueff, dueff, q_dz, free,
                   sensitivities, sim)
    if not structure.directional:
        ctx.linear(np.arange(E), np.zeros(E, dtype=int), 1, n)
        return sim
    k = np.zeros(E, dtype=int)
    w0 = x[:, 0, om]
    mode = np.where(w0 > 0, 1, np.where(w0 < 0, -1, 0))
    pending = np.zeros(E, dtype=bool)
    run = np.full(E, chunk)          # clean periods in each record's last linear step
    while True:
        active = k < n
        if not active.any():
            break
        linear = active & ~pending
        switching = active & pending
        for m in (1, -1, 0):
            rows = np.flatnonzero(linear & (mode == m))
            if rows.size:
                # twice these records' typical clean stretch (a slowly fading memory of
                # the long ones): long stretches take few rounds, little work is wasted
                size = int(np.clip(2 * run[rows].max(), 32, 8192))
                steps, flagged = ctx.linear(rows, k[rows], m, size)
                k[rows] += steps
                pending[rows] = flagged
                run[rows] = np.maximum(run[rows] // 2, steps)
        rows = np.flatnonzero(switching)
        if rows.size:
            mode[rows] = ctx.switch(rows, k[rows])
            k[rows] += 1
            pending[rows] = False
            sim.switches += rows.size
    return sim


class _Context:
    """The data one simulation shares between its rounds."""

    def __init__(self, structure, params, modes, continuous, ueff, dueff, q_dz, free, sens,
                 sim):
        self.st = structure
        self.modes = modes
        self.continuous = continuous
        self.h = sim.dt / structure.substeps
        self._piece_cache: dict[tuple[int, float], _Maps] = {}
        self.ueff, self.dueff, self.q_dz = ueff, dueff, q_dz
        self.free, self.sens, self.sim = free, sens, sim
        self.fp, self.fn = structure.band(params)
        self.cx, self.cu, self.c0 = structure.drive_coefficients(params)
        self.n = ueff.shape[1]
        band = max(self.fp, self.fn)
        self.band_tol = 1e-9 * band if band > 0 else 0.0

    # -- clean periods, many at a time ------------------------------------------------------
    def linear(self, rows: np.ndarray, k: np.ndarray, m: int, chunk: int
               ) -> tuple[np.ndarray, np.ndarray]:
        """Advance ``rows`` (each from its period ``k``) in mode ``m`` over at most ``chunk``
        periods, up to the first that is not clean. Returns the periods advanced and whether
        a switching period was found."""
        st, sim, mode = self.st, self.sim, self.modes[m]
        om, n = st.speed_index, self.n
        remaining = n - k
        C = int(min(chunk, remaining.max()))
        idx = k[:, None] + np.arange(C)
        valid = idx < n
        idxc = np.minimum(idx, n - 1)
        ue = np.where(valid, self.ueff[rows[:, None], idxc], 0.0)
        W = np.empty((rows.size, C, 2))
        W[..., 0] = ue
        W[..., 1] = mode.tau
        f = mode.full
        xs = _recurse(f.Phi, sim.x[rows, k], W @ f.Gam.T)       # (G, C + 1, ns)
        n_valid = np.minimum(remaining, C)
        if st.directional:
            Zw = np.concatenate([xs[:, :C], W], axis=-1)         # (G, C, ns + 2)
            vals = Zw @ mode.check.T                             # (G, C, N)
            if m == 0:
                drive = vals + self.c0
                bad = ((drive > self.fp - self.band_tol) |
                       (drive < -self.fn + self.band_tol)).any(axis=-1)
            else:
                scale = np.abs(xs[..., om]).max(axis=-1, keepdims=True) + 1e-300
                bad = (vals * m <= 1e-12 * scale[..., None]).any(axis=-1)
            bad &= valid
            flagged = bad.any(axis=1)
            steps = np.where(flagged, bad.argmax(axis=1), n_valid)
        else:
            flagged = np.zeros(rows.size, dtype=bool)
            steps = n_valid
        S = int(steps.max())
        if S == 0:
            return steps, flagged
        disp = xs[:, :S] @ f.cbar + W[:, :S] @ f.dbar
        take = np.arange(S)[None, :] < steps[:, None]
        gi, gj = np.nonzero(take)
        sim.x[rows[gi], k[gi] + gj + 1] = xs[gi, gj + 1]
        sim.disp[rows[gi], k[gi] + gj] = disp[gi, gj]
        if self.sens:
            self._linear_sensitivities(rows, k, S, xs, W, idxc, valid, f, mode, gi, gj)
        return steps, flagged

    def _linear_sensitivities(self, rows, k, S, xs, W, idxc, valid, f, mode, gi, gj):
        sim = self.sim
        xs_S, W_S = xs[:, :S], W[:, :S]
        r = np.einsum("pij,gcj->gpci", f.dPhi, xs_S) + np.einsum("pij,gcj->gpci", f.dGam, W_S)
        r += (f.Gam[:, 1][None, None, None, :] * mode.dtau[None, :, None, None])
        sd = (np.einsum("pj,gcj->gpc", f.dcbar, xs_S) + np.einsum("pj,gcj->gpc", f.ddbar, W_S)
              + f.dbar[1] * mode.dtau[None, :, None])
        if self.q_dz >= 0:
            du = np.where(valid[:, :S], self.dueff[rows[:, None], idxc[:, :S]], 0.0)
            r[:, self.q_dz] += du[..., None] * f.Gam[:, 0][None, None, :]
            sd[:, self.q_dz] += f.dbar[0] * du
        s0 = np.moveaxis(sim.sx[rows, k], -1, -2)                # (G, P, ns)
        ss = _recurse(f.Phi, s0, r)                             # (G, P, S + 1, ns)
        sd += np.einsum("j,gpcj->gpc", f.cbar, ss[:, :, :S])
        sim.sx[rows[gi], k[gi] + gj + 1] = np.swapaxes(ss[gi, :, gj + 1], -1, -2)
        sim.sdisp[rows[gi], k[gi] + gj] = sd[gi, :, gj]

    # -- a switching period, substep by substep ---------------------------------------------
    def _stacked(self) -> tuple:
        """The maps of ``q = 0..N`` substeps of the three modes stacked (mode index 0:
        forward, 1: backward, 2: stuck), built on first use."""
        if getattr(self, "_stack", None) is None:
            pw = [self.modes[m].powers for m in (1, -1, 0)]
            st = [np.stack([getattr(f, name) for f in pw]) for name in
                  ("Phi", "Gam", "cbar", "dbar", "dPhi", "dGam", "dcbar", "ddbar")]
            tau = np.array([self.modes[m].tau for m in (1, -1, 0)])
            dtau = np.stack([self.modes[m].dtau for m in (1, -1, 0)])
            checks = np.stack([self.modes[1].check, self.modes[-1].check,
                               self.modes[0].check[1:]])        # (3, N, ns + 2): ends 1..N
            self._stack = (*st, tau, dtau, checks)
        return self._stack

    def _in_band(self, drive: np.ndarray | float) -> np.ndarray | bool:
        return (drive >= -self.fn) & (drive <= self.fp)

    def switch(self, rows: np.ndarray, k: np.ndarray) -> np.ndarray:
        """Integrate period ``k`` of each of ``rows``: clean substeps many at a time (the map
        of ``q`` substeps), each substep with an event piece by piece; returns the new modes.
        """
        st, sim = self.st, self.sim
        om, N = st.speed_index, st.substeps
        Phi, Gam, cbar, dbar, dPhi, dGam, dcbar, ddbar, tau, dtau, checks = self._stacked()
        G = rows.size
        x = sim.x[rows, k].copy()                               # (G, ns)
        ue = self.ueff[rows, k]
        disp = np.zeros(G)
        sens = self.sens
        P = len(self.free)
        s = np.swapaxes(sim.sx[rows, k], -1, -2).copy() if sens else None   # (G, P, ns)
        sd = np.zeros((G, P))
        du = self.dueff[rows, k] if (sens and self.q_dz >= 0) else None
        j = np.zeros(G, dtype=int)                              # substeps done
        steps = np.arange(N)
        for _ in range(4 * N + 4):
            a = np.flatnonzero(j < N)
            if a.size == 0:
                break
            xa, uea = x[a], ue[a]
            w = xa[:, om]
            drive = xa @ self.cx + self.cu * uea + self.c0
            d = np.where(w > 0, 1, np.where(w < 0, -1,
                         np.where(drive > self.fp, 1, np.where(drive < -self.fn, -1, 0))))
            mi = np.where(d > 0, 0, np.where(d < 0, 1, 2))
            W = np.stack([uea, tau[mi]], axis=-1)
            # the first substep (of those left) with an event: the speed reaches zero, or a
            # stuck drive leaves the band at its end
            vals = np.einsum("gqc,gc->gq", checks[mi], np.concatenate([xa, W], axis=-1))
            left = steps[None, :] < (N - j[a])[:, None]
            moving = (d != 0)[:, None]
            bad = np.where(moving, vals * d[:, None] <= 0.0,
                           ~self._in_band(vals + self.c0)) & left
            event = bad.any(axis=1)
            q = np.where(event, bad.argmax(axis=1), N - j[a])   # clean substeps first
            x[a] = (Phi[mi, q] @ xa[:, :, None])[..., 0] + (Gam[mi, q] @ W[:, :, None])[..., 0]
            disp[a] += np.einsum("gj,gj->g", cbar[mi, q], xa) + np.einsum("gj,gj->g",
                                                                          dbar[mi, q], W)
            if sens:
                sa = s[a]
                Ga = Gam[mi, q]
                dt_ = dtau[mi]                                   # (g, P)
                sd[a] += ((dcbar[mi, q] @ xa[:, :, None])[..., 0]
                          + (ddbar[mi, q] @ W[:, :, None])[..., 0]
                          + dbar[mi, q][:, 1, None] * dt_ + (sa @ cbar[mi, q][:, :, None])[..., 0])
                ns_ = (np.einsum("gij,gpj->gpi", Phi[mi, q], sa)
                       + (dPhi[mi, q] @ xa[:, None, :, None])[..., 0]
                       + (dGam[mi, q] @ W[:, None, :, None])[..., 0]
                       + Ga[:, None, :, 1] * dt_[:, :, None])
                if du is not None:
                    ns_[:, self.q_dz] += du[a][:, None] * Ga[:, :, 0]
                    sd[a, self.q_dz] += dbar[mi, q][:, 0] * du[a]
                s[a] = ns_
            j[a] += q
            ev = a[event]
            if ev.size > SCALAR_EVENTS:
                xg, sg, dd, dsd = self._exact_rows(x[ev], None if s is None else s[ev], ue[ev],
                                                   None if du is None else du[ev])
                x[ev] = xg
                disp[ev] += dd
                if sens:
                    s[ev] = sg
                    sd[ev] += dsd
            else:   # a few rows: the scalar code has less overhead
                for g in ev:
                    xg, sg, dd, dsd = self._exact(x[g], None if s is None else s[g], ue[g],
                                                  None if du is None else du[g])
                    x[g] = xg
                    disp[g] += dd
                    if sens:
                        s[g] = sg
                        sd[g] += dsd
            j[ev] += 1
        sim.x[rows, k + 1] = x
        sim.disp[rows, k] = disp
        if sens:
            sim.sx[rows, k + 1] = np.swapaxes(s, -1, -2)
            sim.sdisp[rows, k] = sd
        w = x[:, om]
        return np.where(w > 0, 1, np.where(w < 0, -1, 0))

    # -- one substep with events, piece by piece --------------------------------------------
    def _piece(self, m: int, T: float) -> _Maps:
        """Maps of mode ``m`` over a piece of length ``T`` (with derivatives)."""
        key = (m, T)
        maps = self._piece_cache.get(key)
        if maps is None:
            A, B, dAB, _tau, _dtau = self.continuous[m]
            Ebig, entering = _block(self.st, A, B, dAB, self.free, T, self.sens)
            maps = _unpack(self.st, Ebig, entering, len(self.free))
            if len(self._piece_cache) > 256:
                self._piece_cache.clear()
            self._piece_cache[key] = maps
        return maps

    def _advance(self, m, T, x, s, ue, du):
        """State, sensitivity, displacement and its sensitivity after mode ``m`` for ``T``."""
        f = self._piece(m, T)
        tau, dtau = self.continuous[m][3], self.continuous[m][4]
        w = np.array([ue, tau])
        nx = f.Phi @ x + f.Gam @ w
        dd = float(f.cbar @ x + f.dbar @ w)
        if not self.sens:
            return nx, None, dd, None
        ns_ = s @ f.Phi.T + f.dPhi @ x + f.dGam @ w + np.outer(dtau, f.Gam[:, 1])
        dsd = f.dcbar @ x + f.ddbar @ w + f.dbar[1] * dtau + s @ f.cbar
        if du is not None:
            ns_[self.q_dz] += du * f.Gam[:, 0]
            dsd[self.q_dz] += f.dbar[0] * du
        return nx, ns_, dd, dsd

    def _acceleration(self, m: int, x: np.ndarray, ue: float) -> float:
        A, B, _dAB, tau, _dtau = self.continuous[m]
        om = self.st.speed_index
        return float(A[om] @ x + B[om, 0] * ue + B[om, 1] * tau)

    def _exact(self, x, s, ue, du):
        """One substep with events at their own instants (as :meth:`MotorRig._exact_substep`)."""
        st = self.st
        om = st.speed_index
        remaining = self.h
        x = x.copy()
        s = s.copy() if s is not None else None
        disp = 0.0
        dsd = np.zeros(len(self.free))
        forced = 0
        for _ in range(8):
            if remaining <= 0.0:
                break
            if x[om] == 0.0 and not forced:
                drive = float(x @ self.cx + self.cu * ue + self.c0)
                if self._in_band(drive):
                    if st.kind != "motor":        # the drive is constant: stuck to the end
                        x, s, dd, ds = self._advance(0, remaining, x, s, ue, du)
                        disp += dd
                        dsd = dsd + ds if ds is not None else dsd
                        break
                    xe, se, dd, ds = self._advance(0, remaining, x, s, ue, du)
                    d_end = float(xe @ self.cx + self.c0)
                    if self._in_band(d_end):
                        x, s = xe, se
                        disp += dd
                        dsd = dsd + ds if ds is not None else dsd
                        break
                    edge = self.fp if d_end > self.fp else -self.fn
                    i_edge = (edge - self.c0) / self.cx[0]
                    A0, B0 = self.continuous[0][0], self.continuous[0][1]
                    tau_e = -1.0 / A0[0, 0]                  # L / R
                    i_ss = ue * B0[0, 0] * tau_e             # u / R
                    t_b = min(max(breakaway_time(float(x[0]), i_ss, i_edge, tau_e), 0.0),
                              remaining)
                    x, s, dd, ds = self._advance(0, t_b, x, s, ue, du)
                    disp += dd
                    dsd = dsd + ds if ds is not None else dsd
                    remaining -= t_b
                    forced = 1 if edge > 0 or (edge == 0 and d_end > 0) else -1
                    continue
                d = 1 if drive > 0 else -1
            else:
                d = forced or (1 if x[om] > 0 else -1)
            forced = 0
            xe, se, dd, ds = self._advance(d, remaining, x, s, ue, du)
            if xe[om] * d > 0.0:
                x, s = xe, se
                disp += dd
                dsd = dsd + ds if ds is not None else dsd
                break
            A, B, _dAB, tau_d, _dt = self.continuous[d]
            g = B @ np.array([ue, tau_d])
            t = crossing_time(A, g, x, om, remaining)
            x, s, dd, ds = self._advance(d, t, x, s, ue, du)
            disp += dd
            dsd = dsd + ds if ds is not None else dsd
            remaining -= t
            f_minus = self._acceleration(d, np.where(np.arange(len(x)) == om, 0.0, x), ue)
            x[om] = 0.0
            drive = float(x @ self.cx + self.cu * ue + self.c0)
            if self._in_band(drive):
                if self.sens:
                    s[:, om] = 0.0               # sticks: f⁺ = 0
            else:
                d_new = 1 if drive > 0 else -1
                f_plus = self._acceleration(d_new, x, ue)
                if self.sens and f_minus != 0.0:
                    s[:, om] *= f_plus / f_minus  # reversal: s⁺ = s⁻ f⁺ / f⁻
                forced = d_new
        return x, s, disp, dsd

    # -- substeps with events, vectorised over the rows ------------------------------------------
    def _powers(self, m: int) -> tuple[np.ndarray, float]:
        """Powers ``Z^k`` (k = 0..14) of mode ``m``'s block matrix (derivatives included) for
        the batched exponentials of :meth:`_maps_rows`, and the matrix's 1-norm."""
        cache = self.__dict__.setdefault("_zpowers", {})
        if m not in cache:
            A, B, dAB, _tau, _dtau = self.continuous[m]
            Z, entering = _block(self.st, A, B, dAB, self.free, 1.0, self.sens, exponential=False)
            pw = np.empty((15, *Z.shape))
            pw[0] = np.eye(Z.shape[0])
            for k in range(1, 15):
                pw[k] = pw[k - 1] @ Z / k            # Z^k / k!
            cache[m] = (pw, float(np.abs(Z).sum(axis=0).max()), entering)
        return cache[m]

    def _maps_rows(self, m: int, T: np.ndarray) -> _Maps:
        """The maps of mode ``m`` over a piece of length ``T[r]`` for each row (batched
        scaling and squaring: ``e^{ZT} = (Σ_k (T/2^s)^k Z^k/k!)^(2^s)``)."""
        pw, norm, entering = self._powers(m)
        tmax = float(np.max(T)) if T.size else 0.0
        sq = max(0, int(math.ceil(math.log2(norm * tmax / 0.125)))) if norm * tmax > 0.125 else 0
        scaled = np.asarray(T, dtype=float) / 2.0**sq
        coef = scaled[:, None] ** np.arange(15)[None, :]           # (G, 15)
        E = np.tensordot(coef, pw, axes=(1, 0))                     # (G, S, S)
        for _ in range(sq):
            E = E @ E
        return _unpack(self.st, E, entering, len(self.free))

    def _advance_rows(self, m, T, x, s, ue, du):
        """:meth:`_advance` for many rows at once (row ``r`` over ``T[r]``)."""
        f = self._maps_rows(m, T)
        tau, dtau = self.continuous[m][3], self.continuous[m][4]
        W = np.stack([ue, np.full(len(ue), tau)], axis=-1)
        nx = (f.Phi @ x[:, :, None])[..., 0] + (f.Gam @ W[:, :, None])[..., 0]
        dd = np.einsum("gj,gj->g", f.cbar, x) + np.einsum("gj,gj->g", f.dbar, W)
        if not self.sens:
            return nx, None, dd, None
        Gt = f.Gam[:, :, 1]                                          # (G, ns)
        ns_ = (np.einsum("gij,gpj->gpi", f.Phi, s) + (f.dPhi @ x[:, None, :, None])[..., 0]
               + (f.dGam @ W[:, None, :, None])[..., 0] + Gt[:, None, :] * dtau[None, :, None])
        dsd = ((f.dcbar @ x[:, :, None])[..., 0] + (f.ddbar @ W[:, :, None])[..., 0]
               + f.dbar[:, 1, None] * dtau[None, :] + (s @ f.cbar[:, :, None])[..., 0])
        if du is not None:
            ns_[:, self.q_dz] += du[:, None] * f.Gam[:, :, 0]
            dsd[:, self.q_dz] += f.dbar[:, 0] * du
        return nx, ns_, dd, dsd

    def _accelerations(self, m: int, x: np.ndarray, ue: np.ndarray) -> np.ndarray:
        A, B, _dAB, tau, _dtau = self.continuous[m]
        om = self.st.speed_index
        return x @ A[om] + B[om, 0] * ue + B[om, 1] * tau

    def _crossings(self, m: int, x0: np.ndarray, ue: np.ndarray, T: np.ndarray) -> np.ndarray:
        """First instant in ``(0, T[r]]`` at which the speed of row ``r`` reaches zero in mode
        ``m`` (the rows were seen to cross by the end of ``T``): closed form for one state,
        vectorised Newton on the modal solution for two (scalar :func:`crossing_time` where
        the modes are (nearly) defective)."""
        A, B, _dAB, tau, _dtau = self.continuous[m]
        om = self.st.speed_index
        g = np.stack([ue, np.full(len(ue), tau)], axis=-1) @ B.T      # (G, ns)
        f0 = x0[:, om]
        if A.shape[0] == 1:
            a = float(A[0, 0])
            b = g[:, 0]
            if a == 0.0:
                t = np.where(b != 0, -f0 / np.where(b != 0, b, 1.0), T)
            else:
                ratio = b / (b + a * f0)
                with np.errstate(invalid="ignore", divide="ignore"):
                    t = np.where(ratio > 0, np.log(np.where(ratio > 0, ratio, 1.0)) / a, T)
            return np.clip(t, 0.0, T)
        modal = self.__dict__.setdefault("_modal", {})
        if m not in modal:
            lam, V = np.linalg.eig(A)
            ok = abs(lam[0] - lam[1]) > 1e-6 * (abs(lam[0]) + abs(lam[1])) and \
                np.linalg.cond(V) < 1e8 and np.all(lam != 0)
            modal[m] = (lam, V, np.linalg.inv(V) if ok else None, np.linalg.inv(A) if ok else None)
        lam, V, Vinv, Ainv = modal[m]
        if Vinv is None:
            return np.array([crossing_time(A, g[r], x0[r], om, float(T[r]))
                             for r in range(len(T))])
        x_ss = -g @ Ainv.T                                            # (G, ns)
        c = ((x0 - x_ss) @ Vinv.T) * V[om][None, :]                   # (G, 2)
        w_ss = x_ss[:, om]

        def value(t):
            e = np.exp(lam[None, :] * t[:, None])
            return (w_ss + (c * e).sum(axis=1)).real, ((c * lam[None, :]) * e).sum(axis=1).real

        lo, hi = np.zeros_like(T), np.asarray(T, dtype=float).copy()
        f_hi, _ = value(hi)
        t = np.where(f0 - f_hi != 0, hi * f0 / np.where(f0 - f_hi != 0, f0 - f_hi, 1.0), hi)
        f_lo = f0.copy()
        for _ in range(60):
            f, df = value(t)
            same = f * f_lo > 0
            lo = np.where(same, t, lo)
            f_lo = np.where(same, f, f_lo)
            hi = np.where(same, hi, t)
            with np.errstate(divide="ignore", invalid="ignore"):
                step = np.where(df != 0, t - f / np.where(df != 0, df, 1.0), -1.0)
            t_new = np.where((lo < step) & (step < hi), step, 0.5 * (lo + hi))
            t_new = np.where(f == 0, t, t_new)
            if np.all(np.abs(t_new - t) <= 4e-16 * np.maximum(T, 1e-300)):
                return t_new
            t = t_new
        return t

    def _exact_rows(self, x, s, ue, du):
        """One substep of each row with events at their own instants, rows in lockstep piece
        by piece (the vectorised :meth:`_exact`)."""
        st = self.st
        om = st.speed_index
        G = len(ue)
        x = x.copy()
        s = s.copy() if s is not None else None
        disp = np.zeros(G)
        dsd = np.zeros((G, len(self.free)))
        remaining = np.full(G, self.h)
        forced = np.zeros(G, dtype=int)
        done = np.zeros(G, dtype=bool)

        def apply(rows, m, T, accept=True):
            nx, ns_, dd, ds = self._advance_rows(m, T, x[rows], None if s is None else s[rows],
                                                 ue[rows], None if du is None else du[rows])
            if accept:
                x[rows] = nx
                disp[rows] += dd
                if s is not None:
                    s[rows] = ns_
                    dsd[rows] += ds
            return nx, ns_, dd, ds

        for _ in range(8):
            a = np.flatnonzero(~done & (remaining > 0.0))
            if a.size == 0:
                break
            w = x[a, om]
            drive = x[a] @ self.cx + self.cu * ue[a] + self.c0
            stuck = (w == 0.0) & (forced[a] == 0) & self._in_band(drive)
            d = np.where(forced[a] != 0, forced[a], np.where(w > 0, 1, np.where(w < 0, -1,
                         np.where(drive > 0, 1, -1))))
            forced[a] = 0
            # stuck rows: through the rest of the substep, or until the drive leaves the band
            rows = a[stuck]
            if rows.size:
                if st.kind != "motor":
                    apply(rows, 0, remaining[rows])
                    done[rows] = True
                else:
                    nx, ns_, dd, ds = apply(rows, 0, remaining[rows], accept=False)
                    d_end = nx @ self.cx + self.c0
                    through = self._in_band(d_end)
                    keep = rows[through]
                    x[keep] = nx[through]
                    disp[keep] += dd[through]
                    if s is not None:
                        s[keep] = ns_[through]
                        dsd[keep] += ds[through]
                    done[keep] = True
                    brk = rows[~through]
                    if brk.size:
                        de = d_end[~through]
                        edge = np.where(de > self.fp, self.fp, -self.fn)
                        A0, B0 = self.continuous[0][0], self.continuous[0][1]
                        tau_e = -1.0 / A0[0, 0]
                        i_ss = ue[brk] * B0[0, 0] * tau_e
                        i_edge = (edge - self.c0) / self.cx[0]
                        with np.errstate(divide="ignore", invalid="ignore"):
                            t_b = tau_e * np.log((x[brk, 0] - i_ss) / (i_edge - i_ss))
                        t_b = np.clip(np.nan_to_num(t_b, nan=0.0), 0.0, remaining[brk])
                        apply(brk, 0, t_b)
                        remaining[brk] -= t_b
                        forced[brk] = np.where(de > self.fp, 1, -1)
            # moving rows: to the end of the substep, or to the zero crossing
            for m in (1, -1):
                rows = a[~stuck & (d == m)]
                if not rows.size:
                    continue
                nx, ns_, dd, ds = apply(rows, m, remaining[rows], accept=False)
                ok = nx[:, om] * m > 0.0
                keep = rows[ok]
                x[keep] = nx[ok]
                disp[keep] += dd[ok]
                if s is not None:
                    s[keep] = ns_[ok]
                    dsd[keep] += ds[ok]
                done[keep] = True
                cross = rows[~ok]
                if not cross.size:
                    continue
                t = self._crossings(m, x[cross], ue[cross], remaining[cross])
                apply(cross, m, t)
                remaining[cross] -= t
                xz = x[cross].copy()
                xz[:, om] = 0.0
                f_minus = self._accelerations(m, xz, ue[cross])
                x[cross, om] = 0.0
                drv = x[cross] @ self.cx + self.cu * ue[cross] + self.c0
                sticks = self._in_band(drv)
                if s is not None:
                    s[cross[sticks], :, om] = 0.0                 # sticks: f⁺ = 0
                rev = cross[~sticks]
                if rev.size:
                    d_new = np.where(drv[~sticks] > 0, 1, -1)
                    f_plus = np.empty(rev.size)
                    for mm in (1, -1):
                        sel = d_new == mm
                        if sel.any():
                            f_plus[sel] = self._accelerations(mm, x[rev[sel]], ue[rev[sel]])
                    fm = f_minus[~sticks]
                    if s is not None:
                        ratio = np.where(fm != 0, f_plus / np.where(fm != 0, fm, 1.0), 1.0)
                        s[rev, :, om] *= ratio[:, None]            # reversal: s⁺ = s⁻ f⁺/f⁻
                    forced[rev] = d_new
        return x, s, disp, dsd
