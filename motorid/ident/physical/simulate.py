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

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from motorid.ident.physical.events import breakaway_time, crossing_time, expm_small
from motorid.ident.physical.structure import Structure, dead_zone

__all__ = ["Simulation", "simulate_structure", "CHUNK"]

CHUNK = 128
"""Sample periods computed in one linear step of a round (the work past a switch is redone)."""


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
           free: tuple[str, ...], T: float, sens: bool) -> np.ndarray:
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
    return expm_small(big), entering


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
        if m == 0:   # stuck: the drive at the substep boundaries 0..N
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
            for g in a[event]:
                xg, sg, dd, dsd = self._exact(x[g], None if s is None else s[g], ue[g],
                                              None if du is None else du[g])
                x[g] = xg
                disp[g] += dd
                if sens:
                    s[g] = sg
                    sd[g] += dsd
                j[g] += 1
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
