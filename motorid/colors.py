"""One colour per estimator, shared by the report's PNGs and the Rerun recording.

Keys are the estimate names of :class:`motorid.analysis.StudyResult` (``"oe"``,
``"mean"``, ``"true"`` …). :data:`ESTIMATOR_COLORS` holds matplotlib hex strings;
:func:`rgb` gives the same colour as 0–255 integers for Rerun.
"""

from __future__ import annotations

__all__ = ["ESTIMATOR_COLORS", "color", "rgb", "EXPERIMENT_CYCLE"]

ESTIMATOR_COLORS: dict[str, str] = {
    "true": "#d62728",        # red: the truth, dash-dotted as in the paper's Fig. 5
    "continuous": "#7f7f7f",  # grey: the continuous motor, eq. (1)
    "noise_free": "#8c564b",  # brown: LS on noise-free data (the paper's eq. 14)
    "first": "#000000",       # black: LS on one experiment (the paper's eq. 15)
    "mean": "#2ca02c",        # green: the paper's mean of per-experiment LS (eq. 16)
    "arx": "#9467bd",         # purple: pooled least squares
    "iv": "#ff7f0e",          # orange: instrumental variables
    "sriv": "#e377c2",        # pink: simplified refined IV
    "oe": "#1f77b4",          # blue: output error, the default estimator
    "rls": "#bcbd22",         # olive: the live recursive least squares
    "experiment": "#a0a0a0",  # light grey: one experiment's own LS estimate
}
"""Estimate name → colour (matplotlib's tab10, chosen to match the paper's Fig. 5)."""

EXPERIMENT_CYCLE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
                    "#e377c2", "#17becf")
"""Colours of the experiments paired with their model output (measurement and model share one)."""


def color(name: str) -> str:
    """The hex colour of an estimate (grey for a name without its own)."""
    return ESTIMATOR_COLORS.get(name, "#595959")


def rgb(name_or_hex: str) -> list[int]:
    """``[r, g, b]`` 0–255 of an estimate name or a ``#rrggbb`` string."""
    h = name_or_hex if name_or_hex.startswith("#") else color(name_or_hex)
    return [int(h[i:i + 2], 16) for i in (1, 3, 5)]
