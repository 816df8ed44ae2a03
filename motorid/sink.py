"""What the runner hands its sinks: the :class:`Sink` protocol and the records it carries.

A sink consumes a run as it happens. The runner holds one list of sinks (the session
writer, the Rerun recording, the progress bar, anything a notebook adds) and calls, in
this order::

    start(ctx)                      once, before the first sample
    block(block)                    every SampleBlock, as it arrives
    experiment_end(record, live)    each finished experiment, fitted, with the live estimate
    finish(result)                  once, with the analysis of the whole run
    abort(reason, partial)          instead of finish, when the run stops early

:class:`SinkBase` gives every method a no-op default, so a sink overrides only what it
needs. Sinks only consume: none of them feeds anything back into the runner.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from motorid.config import Config
from motorid.transport.base import DeviceInfo, ExperimentStats, SampleBlock, TrueModel

__all__ = ["CHANNELS", "CHANNEL_UNITS", "RunContext", "ExperimentRecord", "LiveEstimate",
           "Sink", "SinkBase", "contiguous_pieces"]

CHANNELS = ("i", "r")
"""The optional channels of a run, beside ``u`` and ``y``: the motor current and the
closed-loop setpoint (:class:`~motorid.transport.base.SampleBlock` ``.i`` and ``.r``)."""

CHANNEL_UNITS = {"t": "s", "u": "V", "y": "rad/s", "i": "A", "r": "rad/s"}
"""The unit of every recorded quantity, as ``session.json`` states it."""


def contiguous_pieces(k: np.ndarray, t: np.ndarray, u: np.ndarray,
                      y: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Split one experiment's samples into runs of consecutive sample indices ``k``.

    Returns ``(k, t, u, y)`` per run: what is fitted when a gap lost samples, so that no
    regressor ever spans the gap.

    Examples
    --------
    >>> k = np.array([0, 1, 2, 5, 6])
    >>> [p[0].tolist() for p in contiguous_pieces(k, k * 0.1, k * 1.0, k * 2.0)]
    [[0, 1, 2], [5, 6]]
    """
    if len(k) == 0:
        return []
    cuts = np.flatnonzero(np.diff(k) != 1) + 1
    bounds = [0, *cuts.tolist(), len(k)]
    return [(k[a:b], t[a:b], u[a:b], y[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


@dataclass
class RunContext:
    """What sinks learn when a run starts.

    Attributes
    ----------
    info : DeviceInfo
        The device, as its transport reported it.
    config : Config
        The study.
    sample_period : float
        s.
    param_names : list of str
        ``a1 … a_na, b1 … b_nb`` of the fitted model.
    methods : list of str
        The pooled estimators run at the end.
    first_row : int
        First sample of an experiment whose every regressor lag exists.
    true_model : TrueModel, optional
        The exact model of a simulated device; ``None`` for hardware.
    realtime : bool
        Samples arrive at wall-clock pace (sinks then show every experiment as it ends).
    channels : tuple of str
        The optional channels the run records beside ``u`` and ``y``, in the order of
        :data:`CHANNELS`: ``"i"`` the motor current (A), ``"r"`` the speed loop's
        setpoint (rad/s, closed loop). The session writer gives each a column of
        ``samples.csv``.
    """

    info: DeviceInfo
    config: Config
    sample_period: float
    param_names: list[str]
    methods: list[str]
    first_row: int
    true_model: TrueModel | None = None
    realtime: bool = False
    channels: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        unknown = [c for c in self.channels if c not in CHANNELS]
        if unknown:
            raise ValueError(f"unknown channels {unknown}; known: {', '.join(CHANNELS)}")
        self.channels = tuple(c for c in CHANNELS if c in self.channels)

    @property
    def true_theta(self) -> np.ndarray | None:
        """The true θ when the true model has the fitted orders, else ``None``."""
        tm = self.true_model
        if tm is None:
            return None
        fit = self.config.fit
        if tm.orders != (fit.na, fit.nb, fit.nk):
            return None
        return np.asarray(tm.theta, dtype=float)


@dataclass
class ExperimentRecord:
    """One finished (or stopped) experiment: its samples, counts and fitted model.

    ``i`` is the motor current (A) when the experiment recorded it and ``r`` the speed
    loop's setpoint (rad/s) in closed loop, each ``None`` otherwise (and aligned with ``k``
    when given). ``model`` is the per-experiment least-squares fit (pooled over the
    experiment's contiguous pieces when a gap split it), fitted once by
    :func:`motorid.analysis.fit_records`; ``error`` says why there is none.
    """

    experiment_id: int
    stats: ExperimentStats | None
    k: np.ndarray
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    model: Any = None
    error: str | None = None
    gaps: int | None = None
    i: np.ndarray | None = None
    r: np.ndarray | None = None

    @property
    def n_gaps(self) -> int:
        """Gaps the transport counted (or, read back from a file, the jumps in ``k``)."""
        if self.gaps is not None:
            return self.gaps
        if self.stats is not None:
            return self.stats.gaps
        return int(np.count_nonzero(np.diff(self.k) != 1)) if len(self.k) > 1 else 0

    @property
    def pieces_kt(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """``(k, t, u, y)`` of each run of consecutive samples."""
        return contiguous_pieces(self.k, self.t, self.u, self.y)

    @classmethod
    def from_blocks(cls, experiment_id: int, blocks: list[SampleBlock],
                    stats: ExperimentStats | None) -> ExperimentRecord:
        """The record of the blocks one experiment delivered."""
        if blocks:
            k = np.concatenate([np.arange(b.k0, b.k0 + len(b)) for b in blocks])
            t = np.concatenate([b.t for b in blocks])
            u = np.concatenate([b.u for b in blocks])
            y = np.concatenate([b.y for b in blocks])
            i = (np.concatenate([b.i for b in blocks])
                 if all(b.i is not None for b in blocks) else None)
            r = (np.concatenate([b.r for b in blocks])
                 if all(b.r is not None for b in blocks) else None)
        else:
            k = np.zeros(0, dtype=np.int64)
            t = u = y = np.zeros(0)
            i = r = None
        return cls(experiment_id, stats, k, t, u, y, i=i, r=r)


@dataclass
class LiveEstimate:
    """The estimates while the run goes on: running mean/std of per-experiment LS, and RLS."""

    n: int
    mean: np.ndarray
    std: np.ndarray
    rls: np.ndarray | None = None


@runtime_checkable
class Sink(Protocol):
    """The interface every consumer of a run implements (see the module docstring)."""

    def start(self, ctx: RunContext) -> None:
        """The run starts; ``ctx`` tells the device, the study and the model's shape."""

    def block(self, block: SampleBlock) -> None:
        """One block of samples arrived (in order, never spliced across a gap)."""

    def experiment_end(self, record: ExperimentRecord, live: LiveEstimate) -> None:
        """An experiment ended and was fitted; ``live`` holds the estimates so far."""

    def finish(self, result: Any) -> None:
        """The run completed; ``result`` is its analysis
        (:class:`motorid.analysis.StudyResult`)."""

    def abort(self, reason: str, partial: ExperimentStats | None) -> None:
        """The run stopped early (``reason`` is one line); ``partial`` counts the
        experiment that was in progress, if any."""


class SinkBase:
    """A :class:`Sink` whose methods do nothing: subclass it and override what you need."""

    def start(self, ctx: RunContext) -> None:
        """Do nothing."""

    def block(self, block: SampleBlock) -> None:
        """Do nothing."""

    def experiment_end(self, record: ExperimentRecord, live: LiveEstimate) -> None:
        """Do nothing."""

    def finish(self, result: Any) -> None:
        """Do nothing."""

    def abort(self, reason: str, partial: ExperimentStats | None) -> None:
        """Do nothing."""
