"""Exports of a session's models: MATLAB ``.mat`` and python-control objects.

In MATLAB, ``load models.mat`` gives one struct per estimate (``oe``, ``sriv``, ``iv``,
``arx``, ``mean``, ``true`` …) with fields ``A`` and ``B`` (polynomials in ``z^-1``, so
``tf(B, A, Ts, 'Variable', 'z^-1')`` or ``idpoly(A, B, [], [], [], [], Ts)``), ``Ts``,
``theta``, ``na``, ``nb``, ``nk`` and ``method``. From Python, :func:`load_models` rebuilds
:class:`motorid.ident.Model` objects from ``models.json`` (plain JSON, no code is run) and
:func:`transfer_function` gives python-control's ``TransferFunction``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["export_mat", "load_models", "transfer_function"]


def _matlab_name(name: str) -> str:
    out = "".join(c if c.isalnum() else "_" for c in name)
    return out if out[:1].isalpha() else f"m_{out}"


def export_mat(models: dict[str, Any], path: str | Path, physical: Any = None) -> Path:
    """Write ``models`` (key → Model) to a MATLAB ``.mat`` file.

    Parameters
    ----------
    models : dict
        Estimates by name (``Model`` objects, or their ``to_dict()`` form).
    path : path
        File to write.
    physical : PhysicalModel, optional
        Also written, as the struct ``physical`` (:meth:`PhysicalModel.to_mat`).
    """
    from scipy.io import savemat

    from motorid.ident import Model

    out: dict[str, Any] = {}
    for name, m in models.items():
        if isinstance(m, dict):
            m = Model.from_dict(m)
        out[_matlab_name(name)] = {
            "A": np.asarray(m.a, dtype=float).reshape(1, -1),
            "B": np.asarray(m.b, dtype=float).reshape(1, -1),
            "Ts": float(m.dt),
            "theta": np.asarray(m.theta, dtype=float).reshape(1, -1),
            "na": float(m.na), "nb": float(m.nb), "nk": float(m.nk),
            "method": str(m.method),
        }
    if physical is not None:
        out["physical"] = physical.to_mat()
    path = Path(path)
    savemat(path, out, oned_as="row")
    return path


def load_models(session: str | Path) -> dict[str, Any]:
    """The estimates of a session's ``models.json`` as ``Model`` objects, by name."""
    import json

    from motorid.ident import Model

    data = json.loads((Path(session) / "models.json").read_text(encoding="utf-8"))
    models = {name: Model.from_dict(d) for name, d in data["models"].items()}
    if data.get("true"):
        t = data["true"]
        models["true"] = Model(np.asarray(t["theta"], dtype=float), t["na"], t["nb"], t["nk"],
                               float(data["dt"]), method="true")
    return models


def transfer_function(session: str | Path, method: str = "oe") -> Any:
    """python-control ``TransferFunction`` of one estimate of a session."""
    models = load_models(session)
    if method not in models:
        raise KeyError(f"session has no {method!r} estimate; it has {', '.join(models)}")
    return models[method].to_tf()
