"""Exports of a session's models: MATLAB ``.mat`` and python-control objects.

In MATLAB, ``load models.mat`` gives one struct per estimate (``oe``, ``sriv``, ``iv``,
``arx``, ``mean``, ``true`` …) with the fields of an ``idpoly``::

    A, B, C, D, F     polynomials in z^-1 (B with nk leading zeros). Equation-error
                      estimates (arx, iv, the paper's mean, one experiment's LS) are ARX:
                      A = [1 a1 …], F = 1; output-error estimates (oe, sriv, the true
                      model of a simulated rig) are B/F: A = 1, F = [1 f1 …]
    NoiseVariance     variance of the residuals (rad/s)²
    Covariance        covariance of ``theta`` (p × p, the order of ``ParameterNames``)
    theta, ParameterNames, Structure ('arx' or 'oe'), na, nb, nk, Ts, method, Name
    InputName, InputUnit, OutputName, OutputUnit, TimeUnit

so ``idpoly(m.A, m.B, m.C, m.D, m.F, m.NoiseVariance, m.Ts)`` rebuilds it (and
``setcov`` its covariance). With the session's samples, ``data`` is an iddata-like struct:
``y`` and ``u`` (cell arrays, one column vector per experiment), ``Ts``, ``Tstart``,
``ExperimentName``, names and units, so ``iddata(data.y, data.u, data.Ts)`` rebuilds it.
Where the session measured the motor current, ``data.i`` holds it beside ``y`` (amperes,
``CurrentName``, ``CurrentUnit``; an experiment without it has an empty cell), so
``iddata([data.y{k} data.i{k}], data.u{k}, data.Ts)`` is experiment k with both outputs.

From Python, :func:`load_models` rebuilds :class:`motorid.ident.Model` objects from
``models.json`` (plain JSON, no code is run) and :func:`transfer_function` gives
python-control's ``TransferFunction``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["export_mat", "mat_model", "mat_data", "load_models", "transfer_function",
           "OUTPUT_ERROR_METHODS", "UNITS", "CURRENT_UNITS"]

OUTPUT_ERROR_METHODS = frozenset({"oe", "sriv", "true"})
"""Estimates whose structure is output error (``B/F``); the others are ARX (``B/A``)."""

UNITS = {"InputName": "u", "InputUnit": "V", "OutputName": "speed", "OutputUnit": "rad/s",
         "TimeUnit": "seconds"}
"""Names and units of motorid's signals (input voltage, shaft speed)."""

CURRENT_UNITS = {"CurrentName": "current", "CurrentUnit": "A"}
"""Name and unit of the measured motor current (``data.i``), where a session has it."""


def _matlab_name(name: str) -> str:
    out = "".join(c if c.isalnum() else "_" for c in name)
    return out if out[:1].isalpha() else f"m_{out}"


def _row(values: Any) -> np.ndarray:
    return np.asarray(values, dtype=float).reshape(1, -1)


def mat_model(name: str, m: Any) -> dict[str, Any]:
    """The ``idpoly``-style struct of one estimate (see the module docstring)."""
    from motorid.analysis import LABELS, param_names

    oe = name in OUTPUT_ERROR_METHODS or m.method in OUTPUT_ERROR_METHODS
    a = np.asarray(m.a, dtype=float)
    names = param_names(m.na, m.nb)
    if oe:
        names = [n.replace("a", "f", 1) if n.startswith("a") else n for n in names]
    cov = getattr(m, "covariance", None)
    p = m.na + m.nb
    cov = np.full((p, p), np.nan) if cov is None else np.asarray(cov, dtype=float)
    return {
        "A": _row([1.0]) if oe else _row(a),
        "B": _row(m.b),
        "C": _row([1.0]),
        "D": _row([1.0]),
        "F": _row(a) if oe else _row([1.0]),
        "NoiseVariance": float(m.noise_variance),
        "Covariance": cov,
        "theta": _row(m.theta),
        "ParameterNames": np.array(names, dtype=object).reshape(1, -1),
        "Structure": "oe" if oe else "arx",
        "Ts": float(m.dt),
        "na": float(m.na), "nb": float(m.nb), "nk": float(m.nk),
        "method": str(m.method),
        "Name": LABELS.get(name, name),
        **UNITS,
    }


def mat_data(records: Sequence[Any], dt: float) -> dict[str, Any]:
    """The iddata-like struct of a study's samples: one experiment per cell (with the
    current ``i`` where any record carries it)."""
    ys = np.empty((1, len(records)), dtype=object)
    us = np.empty((1, len(records)), dtype=object)
    t0 = np.zeros((1, len(records)))
    names = np.empty((1, len(records)), dtype=object)
    for i, r in enumerate(records):
        ys[0, i] = np.asarray(r.y, dtype=float).reshape(-1, 1)
        us[0, i] = np.asarray(r.u, dtype=float).reshape(-1, 1)
        t0[0, i] = float(r.t[0]) if len(r.t) else 0.0
        names[0, i] = f"exp{int(r.experiment_id):04d}"
    out = {"y": ys, "u": us, "Ts": float(dt), "Tstart": t0, "ExperimentName": names, **UNITS,
           "Note": "one experiment per cell, sampled at Ts; where a block was lost the "
                   "samples on either side follow each other (samples.csv's k tells where)"}
    if any(getattr(r, "i", None) is not None for r in records):
        cur = np.empty((1, len(records)), dtype=object)
        for k, r in enumerate(records):
            i = getattr(r, "i", None)
            cur[0, k] = np.asarray([] if i is None else i, dtype=float).reshape(-1, 1)
        out.update(i=cur, **CURRENT_UNITS)
    return out


def export_mat(models: dict[str, Any], path: str | Path, records: Sequence[Any] | None = None,
               dt: float | None = None, physical: Any = None) -> Path:
    """Write ``models`` (key → Model) to a MATLAB ``.mat`` file.

    Parameters
    ----------
    models : dict
        Estimates by name (``Model`` objects, or their ``to_dict()`` form).
    path : path
        File to write.
    records : sequence of ExperimentRecord, optional
        The samples, written as the struct ``data``.
    dt : float, optional
        Sample period of ``records`` (default: the first model's).
    physical : PhysicalModel, optional
        Also written, as the struct ``physical`` (:meth:`PhysicalModel.to_mat`).
    """
    from scipy.io import savemat

    from motorid.ident import Model

    out: dict[str, Any] = {}
    for name, m in models.items():
        if isinstance(m, dict):
            m = Model.from_dict(m)
        out[_matlab_name(name)] = mat_model(name, m)
    if records:
        if dt is None:
            dt = float(next(iter(models.values())).dt) if models else 1.0
        out["data"] = mat_data(records, dt)
    if physical is not None:
        out["physical"] = physical.to_mat()
    from motorid.safefile import replacing

    path = Path(path)
    with replacing(path) as tmp, open(tmp, "wb") as f:
        savemat(f, out, oned_as="row")
    return path


def load_models(session: str | Path) -> dict[str, Any]:
    """The estimates of a session's ``models.json`` as ``Model`` objects, by name."""
    from motorid.ident import Model
    from motorid.session import MAX_MODELS_BYTES, read_json

    data = read_json(Path(session) / "models.json", MAX_MODELS_BYTES)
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
