"""Exceptions of the identification core.

- ``ValueError`` — bad input (length mismatch, NaN/inf, too few samples, dt ≤ 0, orders < 0);
  the message names the argument and what is allowed.
- :class:`PoorExcitation` (a ``ValueError``) — the data does not determine the parameters:
  the regressor columns are collinear, typically a constant input after steady state.
- :class:`DegenerateFit` — an iterative estimator (IV, SRIV, OE) could not produce a stable
  model from the data.
"""

from __future__ import annotations

__all__ = ["PoorExcitation", "DegenerateFit", "POOR_EXCITATION_HINT"]

POOR_EXCITATION_HINT = ("poor excitation: the regressor columns are collinear (e.g. a constant "
                        "input after steady state); start the step from rest, use PRBS or a "
                        "multisine, or lower na/nb")


class PoorExcitation(ValueError):
    """The data does not excite the system enough to determine every parameter."""


class DegenerateFit(RuntimeError):
    """An iterative estimator could not reach a stable model on this data."""
