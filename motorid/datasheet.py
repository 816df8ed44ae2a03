"""The datasheet card of a physical model: console text, Markdown for ``report.md``, JSON.

A card lists what a motor datasheet lists — resistance, inductance, the motor constant as Kt
and Kv, inertia, friction, dead zone, time constants — each measured value with its ±
(one standard deviation from the Jacobian) and the Cramér–Rao bound beside it, the known
values marked as given, the true values where a simulated rig knows them, and in plain words
what the data could not determine and what would determine it. Nothing here fits anything:
it presents a :class:`motorid.ident.physical.PhysicalModel`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from motorid.ident.physical import PhysicalModel, Quantity

__all__ = ["CardRow", "card_rows", "card_text", "card_markdown", "card_json", "format_value"]

_ORDER_MOTOR = ("R", "L", "K", "Kv", "J", "b", "b_pos", "b_neg", "Fc", "Fc_pos", "Fc_neg",
                "tau0", "u_dz", "tau_e", "tau_m", "gain", "tau_fast", "tau_slow", "u_friction",
                "u_friction_pos", "u_friction_neg", "u_breakaway_pos", "u_breakaway_neg")
_LABELS = {
    "R": "armature resistance", "L": "armature inductance", "K": "torque constant Kt = K",
    "Kv": "speed constant", "J": "inertia", "b": "viscous friction",
    "b_pos": "viscous friction, forward", "b_neg": "viscous friction, backward",
    "Fc": "Coulomb friction", "Fc_pos": "Coulomb friction, forward",
    "Fc_neg": "Coulomb friction, backward", "tau0": "torque offset", "u_dz": "dead zone",
    "tau_e": "electrical time constant L/R", "tau_m": "mechanical time constant RJ/K²",
    "gain": "static gain", "tau_fast": "fast pole (time constant)",
    "tau_slow": "slow pole (time constant)", "u_friction": "voltage to overcome friction",
    "u_friction_pos": "voltage to overcome friction, forward",
    "u_friction_neg": "voltage to overcome friction, backward",
    "u_breakaway_pos": "break-away voltage, forward",
    "u_breakaway_neg": "break-away voltage, backward",
    "M": "mass / inertia", "Fv": "viscous friction", "Fv_pos": "viscous friction, forward",
    "Fv_neg": "viscous friction, backward", "offset": "force offset",
    "Fc_mean": "Coulomb friction, mean", "offset_equivalent": "offset (Fc₊ − Fc₋)/2",
}
_PREFIXES = {"H": True, "s": True, "V": True, "A": True, "Ω": True, "N·m": True, "N": True}


@dataclass(frozen=True)
class CardRow:
    """One line of the card."""

    name: str
    symbol: str
    label: str
    value: str
    std: str
    crb: str
    unit: str
    status: str
    true: str
    z: str
    note: str


def _scale(unit: str, value: float) -> tuple[float, str]:
    """A decimal prefix for units that take one (mH, ms, mN·m …)."""
    if unit not in _PREFIXES or value == 0 or not math.isfinite(value):
        return 1.0, unit
    a = abs(value)
    for factor, prefix in ((1e3, "k"), (1.0, ""), (1e-3, "m"), (1e-6, "µ"), (1e-9, "n")):
        if a >= factor * 0.9995:
            return factor, prefix + unit
    return 1e-9, "n" + unit


def format_value(value: float | None, std: float | None, unit: str, *,
                 like: float | None = None) -> tuple[str, str, str]:
    """``(value, ± std, unit)`` as text, to the std's second significant digit; the prefix
    (mH, ms, mN·m …) follows ``like`` when given (to print a true value as its estimate).

    Examples
    --------
    >>> format_value(0.0015034, 0.0000412, "H")
    ('1.503', '0.041', 'mH')
    >>> format_value(2.0e-4, None, "kg·m²")
    ('2.000e-04', '', 'kg·m²')
    """
    if value is None:
        return "—", "", unit
    factor, shown = _scale(unit, value if like is None else like)
    v = value / factor
    s = None if std is None else std / factor
    scientific = shown == unit and unit not in _PREFIXES and (abs(v) < 1e-2 or abs(v) >= 1e5) \
        and v != 0
    if scientific:
        if s:
            digits = max(1, min(6, int(math.floor(math.log10(abs(v)))
                                    - math.floor(math.log10(s)) + 1)))
        else:
            digits = 3
        return f"{v:.{digits}e}", "" if s is None else f"{s:.1e}", shown
    if s:
        digits = max(0, min(8, -int(math.floor(math.log10(s))) + 1))
    else:
        digits = max(0, 4 - int(math.floor(math.log10(abs(v)))) - 1) if v else 3
        digits = min(digits, 6)
    return f"{v:.{digits}f}", "" if s is None else f"{s:.{digits}f}", shown


_MECHANICAL_LABELS = {"tau_m": "mechanical time constant M/Fv"}


def _row(q: Quantity, kind: str = "motor") -> CardRow:
    ref = q.value if q.value is not None else q.true
    if q.value is not None:
        value, std, unit = format_value(q.value, q.std, q.unit)
    else:
        value, std, unit = "—", "", _scale(q.unit, ref)[1] if ref is not None else q.unit
    crb = ""
    if q.crb_std is not None and q.value is not None:
        _, crb, _ = format_value(q.value, q.crb_std, q.unit)
    true = ""
    if q.true is not None:
        # the digits of the estimate (or its std), the prefix of the estimate
        if q.status == "known":   # its own digits: a given value may differ from the truth
            true, _, _ = format_value(q.true, None, q.unit, like=ref or q.true)
        else:
            true, _, _ = format_value(q.true, q.std, q.unit, like=ref)
    z = "" if q.z is None else f"{q.z:+.1f}"
    label = (_MECHANICAL_LABELS.get(q.name) if kind != "motor" else None) or \
        _LABELS.get(q.name, q.description)
    status = {"estimated": "", "known": "given", "not determined": "not determined"}[q.status]
    note = q.note if q.status == "not determined" else ""
    return CardRow(q.name, q.symbol, label, value, std, crb, unit, status, true, z, note or "")


def card_rows(model: PhysicalModel) -> list[CardRow]:
    """The card's lines: parameters then derived quantities, in datasheet order."""
    quantities = {q.name: q for q in model.quantities()}
    order = _ORDER_MOTOR if model.structure.kind == "motor" else tuple(quantities)
    names = [n for n in order if n in quantities] + [n for n in quantities if n not in order]
    kind = model.structure.kind
    return [_row(quantities[n], kind) for n in names if n != "Kt"]   # Kt is the row of K


def _title(model: PhysicalModel) -> str:
    kind = "DC motor" if model.structure.kind == "motor" else "mechanical drive"
    return f"{kind}, measured — {model.structure.describe()}"


def _fit_lines(model: PhysicalModel) -> list[str]:
    f = model.fit
    out = [f"{f.get('experiments', '?')} experiment(s), {f.get('samples', '?')} samples at "
           f"{model.dt:g} s; {f.get('evaluations', '?')} simulations with sensitivities in "
           f"{f.get('seconds', '?')} s ({f.get('optimizer', '')})"]
    speed_unit = "m/s" if model.structure.motion == "linear" else "rad/s"
    for name, ch in (f.get("channels") or {}).items():
        unit = "A" if name == "current" else speed_unit
        fp = ch.get("fit_percent")
        out.append(f"{name}: RMS simulation error {ch['rmse']:.4g} {unit} "
                   f"({100 * ch['relative_error']:.2f} % of its RMS"
                   + (f", fit {fp:.1f} %" if fp is not None else "") + ")")
    for name, nz in (f.get("noise") or {}).items():
        out.append(f"{name} residuals: AR({nz['ar_order']}) noise model (± from the "
                   "output-error sandwich with it; CRB for the same noise)")
    return out


def card_text(model: PhysicalModel, *, no_load_at: float | None = None) -> str:
    """The card as fixed-width text for the console."""
    rows = card_rows(model)
    extra = []
    if no_load_at is not None and model.structure.kind == "motor":
        extra.append(_row(model.no_load_speed(no_load_at)))
    rows = rows + extra
    has_true = any(r.true for r in rows)
    head = ["", "symbol", "value", "±", "CRB ±", "unit", ""]
    if has_true:
        head[-1:-1] = ["true", "z"]
    table = []
    for r in rows:
        cells = [r.label, r.symbol, r.value, r.std, r.crb, r.unit]
        if has_true:
            cells += [r.true, r.z]
        cells.append(r.status)
        table.append(cells)
    widths = [max(len(head[j]), *(len(c[j]) for c in table)) for j in range(len(head))]
    right = {2, 3, 4} | ({6, 7} if has_true else set())
    lines = [_title(model), ""]

    def fmt(cells):
        return "  ".join(c.rjust(w) if j in right else c.ljust(w)
                         for j, (c, w) in enumerate(zip(cells, widths, strict=True))).rstrip()

    lines.append(fmt(head))
    lines.append(fmt(["-" * w for w in widths]))
    lines += [fmt(c) for c in table]
    warning = contradicted_line(model)
    if warning:
        lines += ["", warning]
    lines += _undetermined_lines(model)
    lines.append("")
    lines += _fit_lines(model)
    return "\n".join(lines)


CONTRADICTED_Z = 3.0
"""An estimate this many standard deviations from the true value, with values given as known,
makes the card question those values."""


def contradicted_line(model: PhysicalModel) -> str | None:
    """When the truth is known (a simulated rig) and estimates lie more than
    :data:`CONTRADICTED_Z` standard deviations from it while some values were given as known:
    one sentence saying that a given value is the likely cause (``None`` otherwise)."""
    given = [n for n, q in model.parameters.items() if q.status == "known"]
    off = [(n, q.z) for n, q in model.parameters.items()
           if q.status == "estimated" and q.z is not None and abs(q.z) > CONTRADICTED_Z]
    if not given or not off:
        return None
    far = ", ".join(f"{n} {z:+.0f}σ" for n, z in off)
    values = ", ".join(f"{n}={model.parameters[n].value:g}" for n in given)
    return (f"Against the true values, {far}: a value given as known ({values}) is likely "
            "wrong — the fit holds it fixed and the others absorb its error.")


def _undetermined_lines(model: PhysicalModel) -> list[str]:
    ident = model.identifiability
    out = []
    if ident.get("undetermined"):
        out += ["", f"Not determined by these data: {', '.join(ident['undetermined'])}."]
        for n in ident["undetermined"]:
            q = model.parameters[n]
            if q.note:
                out.append(f"  {n}: {q.note}")
        out += [f"  {a}" for a in ident.get("advice", [])]
    return out


def card_markdown(model: PhysicalModel, *, no_load_at: float | None = None) -> str:
    """The card as a Markdown section (for ``report.md``)."""
    rows = card_rows(model)
    if no_load_at is not None and model.structure.kind == "motor":
        rows.append(_row(model.no_load_speed(no_load_at)))
    has_true = any(r.true for r in rows)
    head = ["quantity", "symbol", "value", "±", "CRB ±", "unit"] + (
        ["true", "z"] if has_true else []) + ["status"]
    lines = [f"## Physical model: {_title(model)}", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r.label, r.symbol, r.value, r.std, r.crb, r.unit]
        if has_true:
            cells += [r.true, r.z]
        cells.append(r.status)
        lines.append("| " + " | ".join(c or " " for c in cells) + " |")
    lines.append("")
    warning = contradicted_line(model)
    if warning:
        lines += [f"**{warning}**", ""]
    und = _undetermined_lines(model)
    if und:
        lines += [ln.strip() if not ln.startswith("  ") else f"- {ln.strip()}" for ln in und[1:]]
        lines.append("")
    lines += [f"- {ln}" for ln in _fit_lines(model)]
    lines += ["- ± is one standard deviation; CRB ± the Cramér–Rao bound for the noise "
              "measured (an estimator that used the noise model could reach it); \"given\" "
              "values were held fixed.", ""]
    return "\n".join(lines)


def card_json(model: PhysicalModel, *, no_load_at: float | None = None) -> dict[str, Any]:
    """The card as plain JSON: the rows (numbers, not text) and the notes."""
    quantities = [*model.quantities()]
    if no_load_at is not None and model.structure.kind == "motor":
        quantities.append(model.no_load_speed(no_load_at))
    return {
        "title": _title(model),
        "structure": model.structure.to_dict(),
        "quantities": [q.to_dict() for q in quantities],
        "undetermined": list(model.identifiability.get("undetermined", [])),
        "advice": list(model.identifiability.get("advice", [])),
        "fit": model.fit,
    }
