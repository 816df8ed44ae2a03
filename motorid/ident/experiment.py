"""Identification data: :class:`Experiment` (input ``u``, output ``y``, sample period ``dt``).

An :class:`Experiment` holds one record (1-D ``u`` and ``y``) or a batch of records of equal
length (2-D, experiments × samples). The estimators group experiments into blocks of equal
length, shaped ``(groups, experiments, samples)``: a *group* is one independent fit, the
experiments of a group are pooled (rows stacked, never spanning an experiment boundary).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from motorid.ident.threads import run_shared

__all__ = ["Experiment", "Orders", "check_orders", "Blocks", "as_experiments",
           "pooled_blocks", "each_blocks"]


@dataclass(frozen=True)
class Orders:
    """Model orders of ``y_k + a1 y_{k-1} + ... = b1 u_{k-nk} + ... + b_nb u_{k-nk-nb+1}``.

    ``start`` moves the first regression row later (never earlier than where every lag
    exists); :func:`motorid.ident.metrics.select_order` fits every candidate on the rows of
    the largest one, so that they are compared on the same data.
    """

    na: int
    nb: int
    nk: int
    start: int = 0

    @property
    def n_params(self) -> int:
        """Number of parameters, ``na + nb``."""
        return self.na + self.nb

    @property
    def first_row(self) -> int:
        """First sample index (0-based) of the regression rows: where every lag exists,
        ``max(na, nk + nb − 1)``, or ``start`` if that is later."""
        return max(self.na, self.nk + self.nb - 1, self.start)


def check_orders(na: int, nb: int, nk: int, first_row: int | None = None) -> Orders:
    """Validate model orders and return them as :class:`Orders`.

    Parameters
    ----------
    na, nb, nk : int
    first_row : int, optional
        Start the regression rows at this sample (or where every lag exists, if later).

    Raises
    ------
    ValueError
        If an order is not an integer, ``na < 0``, ``nb < 1``, ``nk < 0`` or
        ``first_row < 0``.
    """
    checks = [("na", na, 0), ("nb", nb, 1), ("nk", nk, 0)]
    if first_row is not None:
        checks.append(("first_row", first_row, 0))
    for name, value, low in checks:
        if isinstance(value, bool) or int(value) != value:
            raise ValueError(f"{name} must be an integer ≥ {low}, got {value!r}")
        if value < low:
            raise ValueError(f"{name} must be ≥ {low}, got {value!r}")
    return Orders(int(na), int(nb), int(nk), int(first_row or 0))


PARALLEL_CHECK = 2**19
"""Samples from which the checks of ``u`` and ``y`` run in two threads."""


def _float_array(name: str, value: object) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim not in (1, 2):
        raise ValueError(f"{name} must be 1-D (samples) or 2-D (experiments × samples), "
                         f"got shape {arr.shape}")
    return arr


def _check_finite(name: str, arr: np.ndarray) -> np.ndarray:
    # one summation finds NaN/inf (an overflowing sum of finite values is checked in full)
    if not np.isfinite(np.add.reduce(arr, axis=None)) and not np.isfinite(arr).all():
        bad = np.flatnonzero(~np.isfinite(arr.ravel()))[0]
        raise ValueError(f"{name} contains NaN or inf (first at flat index {bad}); drop or "
                         "interpolate those samples before fitting")
    return arr


def _finite_array(name: str, value: object) -> np.ndarray:
    return _check_finite(name, _float_array(name, value))


def _finite_pair(u: object, y: object) -> tuple[np.ndarray, np.ndarray]:
    """``u`` and ``y`` as checked float arrays (errors in that order: u first, then y)."""
    u_arr = _float_array("u", u)
    if u_arr.size < PARALLEL_CHECK or not isinstance(y, np.ndarray):
        return _check_finite("u", u_arr), _finite_array("y", y)
    # the summations release the GIL: check the two signals side by side
    u_arr, y_arr = run_shared(_finite_array, [("u", u_arr), ("y", y)])
    return u_arr, y_arr


class Experiment:
    """Input/output record(s) sampled every ``dt`` seconds.

    Parameters
    ----------
    u : array_like, shape (n,) or (experiments, n)
        Input (volts).
    y : array_like, same shape as ``u``
        Output (rad/s).
    dt : float
        Sample period in seconds, > 0.
    t : array_like, optional
        Sample times in seconds (same length as the samples); default ``dt * arange(n)``.
    i : array_like, optional
        Measured armature current (A), same shape as ``u``: a second output that the
        physical estimator (:func:`motorid.ident.physical.fit_physical`) uses; the linear
        estimators fit ``y`` only.
    at_rest : bool
        The system is at rest (``u`` and ``y`` zero) before the first sample, as motorid
        starts every experiment. ``False`` for a record that starts in motion (a piece after
        a gap, a file cut from a longer run): the estimators that simulate the model (IV,
        SRIV, OE) and the simulation metrics then estimate its initial state.

    Raises
    ------
    ValueError
        On a shape or length mismatch, NaN/inf, or a non-positive ``dt``.

    Examples
    --------
    >>> import numpy as np
    >>> e = Experiment(np.ones(32), np.zeros(32), dt=0.1)
    >>> e.n_samples, e.n_experiments
    (32, 1)
    >>> Experiment(np.ones(32), np.zeros(32), dt=0.1, i=np.full(32, 0.5)).has_current
    True
    """

    __slots__ = ("u", "y", "dt", "_t", "i", "at_rest")

    def __init__(self, u: object, y: object, dt: float, t: object | None = None,
                 i: object | None = None, *, at_rest: bool = True) -> None:
        u_arr, y_arr = _finite_pair(u, y)
        if u_arr.shape != y_arr.shape:
            raise ValueError(f"u and y must have the same shape, got u {u_arr.shape} and "
                             f"y {y_arr.shape}")
        if isinstance(dt, bool) or not np.isscalar(dt) or not np.isfinite(dt) or not dt > 0:
            raise ValueError(f"dt (sample period, s) must be a finite number > 0, got {dt!r}")
        t_arr = None
        if t is not None:
            t_arr = np.asarray(t, dtype=float)
            if t_arr.shape not in (u_arr.shape, u_arr.shape[-1:]):
                raise ValueError(f"t must have {u_arr.shape[-1]} samples like u and y, got "
                                 f"shape {t_arr.shape}")
            if not np.isfinite(t_arr).all():
                raise ValueError("t contains NaN or inf")
        i_arr = None
        if i is not None:
            i_arr = _finite_array("i", i)
            if i_arr.shape != u_arr.shape:
                raise ValueError(f"i (current) must have the shape of u, got i {i_arr.shape} and "
                                 f"u {u_arr.shape}")
            i_arr.setflags(write=False)
        u_arr.setflags(write=False)
        y_arr.setflags(write=False)
        object.__setattr__(self, "i", i_arr)
        object.__setattr__(self, "u", u_arr)
        object.__setattr__(self, "y", y_arr)
        object.__setattr__(self, "dt", float(dt))
        object.__setattr__(self, "_t", t_arr)
        object.__setattr__(self, "at_rest", bool(at_rest))

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError("Experiment is immutable")

    def __repr__(self) -> str:
        rest = "" if self.at_rest else ", at_rest=False"
        return (f"Experiment(n_experiments={self.n_experiments}, n_samples={self.n_samples}, "
                f"dt={self.dt!r}{rest})")

    @property
    def t(self) -> np.ndarray:
        """Sample times in seconds."""
        if self._t is not None:
            return self._t
        return self.dt * np.arange(self.n_samples)

    @property
    def has_current(self) -> bool:
        """True when the record carries the measured current ``i``."""
        return self.i is not None

    @property
    def is_batch(self) -> bool:
        """True when ``u`` and ``y`` are 2-D (experiments × samples)."""
        return self.u.ndim == 2

    @property
    def n_samples(self) -> int:
        """Samples per experiment."""
        return self.u.shape[-1]

    @property
    def n_experiments(self) -> int:
        """Number of records held (1 for 1-D data)."""
        return self.u.shape[0] if self.is_batch else 1

    def __len__(self) -> int:
        return self.n_experiments

    def __iter__(self) -> Iterator[Experiment]:
        """Yield each record as a 1-D :class:`Experiment`."""
        if not self.is_batch:
            yield self
            return
        t = self._t
        for j in range(self.n_experiments):
            tj = None if t is None else (t[j] if t.ndim == 2 else t)
            yield Experiment(self.u[j], self.y[j], self.dt, tj,
                             None if self.i is None else self.i[j], at_rest=self.at_rest)

    def __getitem__(self, index: int) -> Experiment:
        if not self.is_batch:
            if index in (0, -1):
                return self
            raise IndexError(f"experiment index {index} out of range for 1 experiment")
        t = self._t
        return Experiment(self.u[index], self.y[index], self.dt,
                          None if t is None else (t[index] if t.ndim == 2 else t),
                          None if self.i is None else self.i[index],
                          at_rest=self.at_rest)


@dataclass
class Blocks:
    """Experiments grouped into equal-length blocks for the estimators.

    ``u[b]`` and ``y[b]`` have shape ``(groups, experiments_b, samples_b)``; every block has
    the same number of groups. For per-experiment fits ``index[b]`` gives, for each group
    of block ``b``, its position in the caller's list. ``free[b]`` (shape ``(groups,
    experiments_b)``, or None when every record starts at rest) marks the records whose
    initial state is estimated.
    """

    u: list[np.ndarray]
    y: list[np.ndarray]
    dt: float
    index: list[np.ndarray]
    free: list[np.ndarray | None] | None = None

    @property
    def n_groups(self) -> int:
        return self.u[0].shape[0]


def as_experiments(experiments: Experiment | Sequence[Experiment]) -> list[Experiment]:
    """Normalise ``experiments`` to a non-empty list of :class:`Experiment`."""
    if isinstance(experiments, Experiment):
        return [experiments]
    if isinstance(experiments, (str, bytes)) or not isinstance(experiments, Sequence):
        raise ValueError("experiments must be an Experiment or a list of Experiment, got "
                         f"{type(experiments).__name__}")
    items = list(experiments)
    if not items:
        raise ValueError("experiments is empty; pass at least one Experiment")
    for i, e in enumerate(items):
        if not isinstance(e, Experiment):
            raise ValueError(f"experiments[{i}] must be an Experiment, got {type(e).__name__}")
    dt = items[0].dt
    for i, e in enumerate(items):
        if not np.isclose(e.dt, dt, rtol=1e-9, atol=0.0):
            raise ValueError(f"experiments[{i}].dt = {e.dt!r} differs from experiments[0].dt "
                             f"= {dt!r}; fit experiments of one sample period together")
    return items


def _check_length(n: int, orders: Orders, what: str) -> None:
    rows = n - orders.first_row
    if rows < 1:
        raise ValueError(f"{what} has {n} samples but orders na={orders.na}, nb={orders.nb}, "
                         f"nk={orders.nk} need more than {orders.first_row} (lags) samples")


def pooled_blocks(experiments: Experiment | Sequence[Experiment], orders: Orders) -> Blocks:
    """One group pooling every experiment; blocks by record length."""
    items = as_experiments(experiments)
    by_len: dict[int, list[tuple[np.ndarray, np.ndarray, bool]]] = {}
    for i, e in enumerate(items):
        _check_length(e.n_samples, orders, f"experiments[{i}]")
        u2 = e.u if e.is_batch else e.u[None, :]
        y2 = e.y if e.is_batch else e.y[None, :]
        by_len.setdefault(e.n_samples, []).append((u2, y2, e.at_rest))
    total_rows = sum((n - orders.first_row) * sum(len(p[0]) for p in parts)
                     for n, parts in by_len.items())
    if total_rows < orders.n_params:
        raise ValueError(f"{total_rows} regression rows for {orders.n_params} parameters: "
                         "record more samples or lower na/nb")
    us, ys, free = [], [], []
    for _n, parts in sorted(by_len.items()):
        us.append(np.concatenate([p[0] for p in parts])[None])
        ys.append(np.concatenate([p[1] for p in parts])[None])
        mask = np.concatenate([np.full(len(p[0]), not p[2]) for p in parts])[None]
        free.append(mask if mask.any() else None)
    any_free = any(f is not None for f in free)
    return Blocks(us, ys, items[0].dt, [np.zeros(1, dtype=int)] * len(us),
                  free if any_free else None)


def each_blocks(experiments: Experiment | Sequence[Experiment], orders: Orders) -> Blocks:
    """One group per experiment (record); blocks by record length.

    The blocks here are separate batches (each block has its own number of groups), so
    callers iterate over them one at a time.
    """
    items = as_experiments(experiments)
    by_len: dict[int, list[tuple[int, np.ndarray, np.ndarray, bool]]] = {}
    position = 0
    for i, e in enumerate(items):
        _check_length(e.n_samples, orders, f"experiments[{i}]")
        if e.n_samples - orders.first_row < orders.n_params:
            raise ValueError(f"experiments[{i}] gives {e.n_samples - orders.first_row} "
                             f"regression rows for {orders.n_params} parameters: record more "
                             "samples or lower na/nb")
        u2 = e.u if e.is_batch else e.u[None, :]
        y2 = e.y if e.is_batch else e.y[None, :]
        by_len.setdefault(e.n_samples, []).append((position, u2, y2, e.at_rest))
        position += len(u2)
    us, ys, idx, free = [], [], [], []
    for _n, parts in sorted(by_len.items()):
        if len(parts) == 1:
            us.append(parts[0][1][:, None, :])
            ys.append(parts[0][2][:, None, :])
        else:
            us.append(np.concatenate([p[1] for p in parts])[:, None, :])
            ys.append(np.concatenate([p[2] for p in parts])[:, None, :])
        idx.append(np.concatenate([p[0] + np.arange(len(p[1])) for p in parts]))
        mask = np.concatenate([np.full(len(p[1]), not p[3]) for p in parts])[:, None]
        free.append(mask if mask.any() else None)
    any_free = any(f is not None for f in free)
    return Blocks(us, ys, items[0].dt, idx, free if any_free else None)
