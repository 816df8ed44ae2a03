"""Physical (grey-box) identification: the motor's R, L, K, J, b, friction and dead zone.

Public API::

    Structure(kind="motor", friction="none"|"coulomb"|"asymmetric", deadzone=False,
              offset=False, measurement="speed"|"mean_speed", input_gain=None, substeps=20)
    fit_physical(experiments, structure=..., known={...}, true=None) -> PhysicalModel
    simulate_physical(structure, params, u, dt, current=False) -> speed (, current)

A :class:`PhysicalModel` holds every parameter as a :class:`Quantity` (value, unit, standard
deviation from the Jacobian, the Cramér–Rao bound, status ``estimated``/``known``/``not
determined``), derived quantities (τe, τm, Kv, Kt, the static gain, break-away voltages),
``to_tf()``, ``to_linear()``, ``simulate()`` and the comparison against true values.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from motorid.ident.physical.estimate import fit_physical, normalise_known
from motorid.ident.physical.model import STATUSES, PhysicalModel, Quantity
from motorid.ident.physical.simulate import simulate_structure
from motorid.ident.physical.structure import FRICTIONS, MEASUREMENTS, Structure, dead_zone

__all__ = ["Structure", "PhysicalModel", "Quantity", "fit_physical", "simulate_physical",
           "normalise_known", "dead_zone", "FRICTIONS", "MEASUREMENTS", "STATUSES"]


def simulate_physical(structure: Structure, params: Mapping[str, float], u: np.ndarray,
                      dt: float, *, current: bool = False
                      ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Simulate ``structure`` with ``params`` for input ``u`` (1-D or experiments × samples)
    from rest: the measured speed (and with ``current`` the current), as a rig would give them
    without noise."""
    u = np.asarray(u, dtype=float)
    one = u.ndim == 1
    sim = simulate_structure(structure, {n: float(params[n]) for n in structure.parameters},
                             np.atleast_2d(u), dt)
    y = sim.speed()
    if not current:
        return y[0] if one else y
    i = sim.current()
    return (y[0], i[0]) if one else (y, i)
