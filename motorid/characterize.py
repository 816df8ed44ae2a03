"""``motorid characterize``: a measured datasheet of the motor from one designed set of
experiments.

The set (:func:`design`), every experiment from rest and of the same length:

- steps at three amplitudes in both directions (a third, two thirds and all of the
  voltage limit): the steady speeds against the voltage give the viscous and the Coulomb
  friction and the dead zone, their rise the mechanical time constant;
- a slow ramp each way from 0 to half the limit: the voltage at which the shaft breaks
  away;
- two PRBS between ± the limit (two seeds): the dynamics, the second one held out of the
  fit and used only to check the card.

:func:`characterize` runs the set on any transport (the session writer and any other
:class:`~motorid.sink.Sink` see it as a run), checks the current channel
(:func:`check_current`: a sensor that is not wired reads a constant, a swapped one reads
the current against the voltage), fits :func:`motorid.ident.physical.fit_physical` with
the current when there is one, and simulates the card's model against the held-out
experiment (:class:`HeldOutCheck`, fit % of speed and current). Without a current channel
the speed alone fixes three combinations of R, L, K, J and b (with the friction, the dead
zone and the break-away voltage); the card then says so, and a known R (``--known R=…``,
an ohmmeter reading) with one of Kv (the datasheet's), J or b = 0 determines the rest.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from motorid.config import MAX_SAMPLES, Config
from motorid.signals import PRBS, Excitation, Ramp, Step
from motorid.sink import ExperimentRecord, LiveEstimate, RunContext, Sink
from motorid.transport.base import ExperimentRequest, SampleBlock, Transport

__all__ = ["DesignedExperiment", "CurrentCheck", "HeldOutCheck", "Characterization",
           "design", "experiment_seconds", "check_current", "fit_percent", "characterize",
           "fit_characterization", "characterization_json", "CharacterizeError",
           "STEP_FRACTIONS", "RAMP_FRACTION", "EXPERIMENT_SECONDS"]

STEP_FRACTIONS = (1 / 3, 2 / 3, 1.0)
"""Step amplitudes as fractions of the voltage limit, each run in both directions."""
RAMP_FRACTION = 0.5
"""The ramps rise to this fraction of the voltage limit over the whole experiment."""
EXPERIMENT_SECONDS = 2.0
"""Length of every designed experiment, s (about 30 mechanical time constants of a small
motor; at 1 kHz, 2,000 samples)."""
CONSTANT_COUNTS = 2.0
"""A current whose standard deviation is below this many ADC counts reads a constant."""


class CharacterizeError(RuntimeError):
    """The characterization cannot go on; the message is one line with the fix."""


@dataclass(frozen=True)
class DesignedExperiment:
    """One experiment of the set: what it is for, its excitation and whether the fit sees
    it (``held_out`` ones only check the card)."""

    name: str
    purpose: str
    excitation: Excitation
    held_out: bool = False


def experiment_seconds(config: Config) -> int:
    """Samples of every designed experiment: :data:`EXPERIMENT_SECONDS` at the config's
    sample period, never fewer than ``[experiment] samples``."""
    dt = config.experiment.sample_period
    return int(min(MAX_SAMPLES, max(config.experiment.samples,
                                    round(EXPERIMENT_SECONDS / dt))))


def design(config: Config, n_samples: int) -> list[DesignedExperiment]:
    """The designed set for ``config``'s voltage limit and ``n_samples`` per experiment.

    Examples
    --------
    >>> from motorid.config import load_config
    >>> [e.name for e in design(load_config("uno"), 2000)][:4]
    ['step +3.33 V', 'step -3.33 V', 'step +6.67 V', 'step -6.67 V']
    """
    limit = config.experiment.voltage_limit
    delay = max(1, n_samples // 20)
    out = []
    for f in STEP_FRACTIONS:
        for sign in (1, -1):
            a = sign * f * limit
            out.append(DesignedExperiment(f"step {a:+.3g} V", "friction, dead zone",
                                          Step(amplitude=a, delay=delay)))
    for sign in (1, -1):
        end = sign * RAMP_FRACTION * limit
        out.append(DesignedExperiment(f"ramp 0 → {end:+.3g} V", "break-away voltage",
                                      Ramp(start=0.0, end=end, length=n_samples - 1,
                                           delay=1)))
    # a clock of about a tenth of the experiment over ten: the PRBS's bits last ~ 10 ms
    # at 1 kHz, shorter than the mechanical and longer than the electrical time constant
    clock = max(1, n_samples // 200)
    for seed, held in ((1, False), (5, True)):
        out.append(DesignedExperiment(f"PRBS ±{limit:.3g} V (seed {seed})",
                                      "held-out check" if held else "dynamics",
                                      PRBS(high=limit, low=-limit, order=7,
                                           clock_period=clock, seed=seed), held_out=held))
    return out


@dataclass(frozen=True)
class CurrentCheck:
    """What the current channel measured: ``status`` is ``measured``, ``none`` (no
    channel), ``constant`` (a sensor that is not wired) or ``swapped`` (its sign is
    opposite to the voltage); ``message`` is one line naming the problem and the fix."""

    status: str
    message: str | None = None
    resistance: float | None = None
    """R of the fit ``u = R i + K ω + u_dz sgn(u)`` on the steps (Ω), if made."""

    @property
    def usable(self) -> bool:
        """The current can be fitted (as measured, or negated when ``swapped``)."""
        return self.status in ("measured", "swapped")


def check_current(records: Sequence[ExperimentRecord], amps_per_count: float | None = None
                  ) -> CurrentCheck:
    """Check the current of a set of records before it is fitted.

    A sensor that is not wired (or not powered) reads a constant: the current's standard
    deviation is below :data:`CONSTANT_COUNTS` ADC counts (``amps_per_count``; 1 mA when
    unknown) while the voltage varies. A sensor wired the wrong way round reads the current
    against the voltage: the resistance of the least-squares fit of the armature's steady
    equation ``u = R i + K ω + u_dz sgn(u)`` over the samples where the motor is driven is
    negative.

    Examples
    --------
    >>> import numpy as np
    >>> u = np.r_[np.zeros(10), np.full(90, 6.0)]
    >>> rec = ExperimentRecord(0, None, np.arange(100), np.arange(100) * 1e-3, u, u * 9,
    ...                        i=np.full(100, 0.013))
    >>> check_current([rec], 0.026).status
    'constant'
    """
    with_i = [r for r in records if r.i is not None and len(r.i)]
    if not with_i:
        return CurrentCheck("none", "no current channel: the device does not measure the "
                            "motor current")
    i = np.concatenate([np.asarray(r.i, float) for r in with_i])
    u = np.concatenate([r.u for r in with_i])
    y = np.concatenate([r.y for r in with_i])
    ok = np.isfinite(i) & np.isfinite(u) & np.isfinite(y)
    i, u, y = i[ok], u[ok], y[ok]
    resolution = amps_per_count or 1e-3
    if len(i) < 3 or float(np.std(i)) < CONSTANT_COUNTS * resolution:
        level = float(np.mean(i)) if len(i) else math.nan
        return CurrentCheck(
            "constant",
            f"the current channel reads a constant ({level:.3g} A, spread "
            f"{float(np.std(i)) if len(i) else 0.0:.2g} A over {len(i)} samples while the "
            f"voltage went from {float(np.min(u)):.3g} to {float(np.max(u)):.3g} V): the "
            "current sensor is not wired or not powered; check its output on the analog "
            "pin (A0) and its supply; fitted from the speed alone (R, L and the split of K, J, "
            "b need --known R=<ohms> with b=0 or Kv=<rpm/V>)")
    driven = np.abs(u) > 0.05 * float(np.max(np.abs(u)))
    X = np.column_stack([i[driven], y[driven], np.sign(u[driven])])
    coef, *_ = np.linalg.lstsq(X, u[driven], rcond=None)
    resistance = float(coef[0])
    if resistance < 0:
        return CurrentCheck(
            "swapped",
            f"the current is opposite in sign to the voltage (u = R·i + K·ω fits R = "
            f"{resistance:.3g} Ω): the current sensor's leads are swapped; swap the two "
            "wires through the sensor (IP+ and IP−, or the shunt's), and run again; "
            "fitted here with the current negated", resistance)
    return CurrentCheck("measured", None, resistance)


def fit_percent(measured: np.ndarray, simulated: np.ndarray) -> float:
    """The normalised fit ``100 (1 − ‖y − ŷ‖ / ‖y − ȳ‖)``, %: 100 is exact, 0 is no
    better than the mean."""
    y = np.asarray(measured, float)
    e = np.linalg.norm(y - np.asarray(simulated, float))
    d = np.linalg.norm(y - np.mean(y))
    return float(100.0 * (1.0 - e / d)) if d > 0 else math.nan


@dataclass(frozen=True)
class HeldOutCheck:
    """The card's model simulated against an experiment the fit did not see."""

    experiment: str
    experiment_id: int
    speed_fit_percent: float
    current_fit_percent: float | None
    speed_rmse: float
    current_rmse: float | None

    def line(self) -> str:
        """One line for the console."""
        text = (f"check against the held-out {self.experiment} (experiment "
                f"{self.experiment_id}): speed fit {self.speed_fit_percent:.1f} % (RMS error "
                f"{self.speed_rmse:.3g} rad/s)")
        if self.current_fit_percent is not None:
            text += (f", current fit {self.current_fit_percent:.1f} % (RMS error "
                     f"{self.current_rmse:.3g} A)")
        return text


@dataclass
class Characterization:
    """A finished characterization: the model, the card's extras, and how it was got."""

    model: Any
    """The :class:`~motorid.ident.physical.PhysicalModel`."""
    records: list[ExperimentRecord]
    plan: list[DesignedExperiment]
    current: CurrentCheck
    check: HeldOutCheck | None
    supply_voltage: float
    notes: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def no_load_speed(self) -> Any:
        """The no-load speed at the supply voltage, with its ± (a ``Quantity``)."""
        return self.model.no_load_speed(self.supply_voltage)


def _structure(config: Config, encoder_cpr: int | None, simulated: bool):
    from motorid.analysis import physical_measurement
    from motorid.ident.physical import Structure

    return Structure(kind="motor", friction="coulomb", deadzone=True,
                     measurement=physical_measurement(encoder_cpr),
                     substeps=config.sim.rig.substeps if simulated else 20)


def fit_characterization(records: Sequence[ExperimentRecord], plan: Sequence[DesignedExperiment],
                         dt: float, structure: Any, *, current: CurrentCheck,
                         known: Mapping[str, float] | None = None,
                         true: Mapping[str, float] | None = None,
                         max_evaluations: int = 200) -> tuple[Any, HeldOutCheck | None,
                                                              list[str]]:
    """Fit the physical model to the records the plan does not hold out, then check it on
    the held-out one. Returns ``(model, check, notes)``; a fit that stopped at its limit of
    ``max_evaluations`` simulations says so in the notes (and the parameters it did not
    converge along are not determined, with that reason).

    Raises
    ------
    CharacterizeError
        No experiment to fit (all of them lost their first samples).
    """
    from motorid.analysis import physical_experiments
    from motorid.ident.physical import fit_physical

    by_id = {r.experiment_id: r for r in records}
    use_i = current.usable
    sign = -1.0 if current.status == "swapped" else 1.0

    def prepared(rec: ExperimentRecord) -> ExperimentRecord:
        i = None if not use_i or rec.i is None else sign * np.asarray(rec.i, float)
        return replace(rec, i=i)

    fitted = [prepared(by_id[j]) for j, p in enumerate(plan) if not p.held_out and j in by_id]
    experiments, notes = physical_experiments(fitted, dt)
    if not experiments:
        raise CharacterizeError("no experiment has samples from rest to fit; the link lost "
                                "them: check the cable and run again")
    model = fit_physical(experiments, structure, known, true=true,
                         max_evaluations=max_evaluations)
    if model.fit.get("stopped_at_limit"):
        along = model.identifiability.get("unconverged", [])
        notes.append(f"the fit stopped at its limit of {model.fit['evaluation_limit']} "
                     "evaluations before it converged"
                     + (f" along {', '.join(along)} (left not determined)" if along else "")
                     + "; give known values (--known) or run again")
    check = None
    held = [j for j, p in enumerate(plan) if p.held_out and j in by_id]
    if held:
        j = held[0]
        exps, _ = physical_experiments([prepared(by_id[j])], dt)
        if exps:
            e = exps[0]
            y_sim, i_sim = model.simulate(e.u, current=True)
            check = HeldOutCheck(
                plan[j].name, j, fit_percent(e.y, y_sim),
                None if e.i is None else fit_percent(e.i, i_sim),
                float(np.sqrt(np.mean((e.y - y_sim) ** 2))),
                None if e.i is None else float(np.sqrt(np.mean((e.i - i_sim) ** 2))))
    return model, check, notes


def characterize(transport: Transport, config: Config, *, sinks: Sequence[Sink] = (),
                 known: Mapping[str, float] | None = None, n_samples: int | None = None,
                 current: bool = True,
                 progress: Callable[[str], None] | None = None) -> Characterization:
    """Run the designed set on ``transport`` and fit the physical model.

    Parameters
    ----------
    transport : Transport
        Any transport (opened here if it is not yet); zeroed at the end, also on an error.
    config : Config
        The rig: sample period, voltage limit, rest between experiments, the simulated
        motor (whose true values the card then shows).
    sinks : sequence of Sink
        Consumers of the run (the session writer …): ``start``, ``block``,
        ``experiment_end``, then ``abort`` on an error (``finish`` is the caller's, with
        the characterization).
    known : dict, optional
        Parameters to hold, e.g. ``{"R": 2.1}`` (needed for R and L without a current).
    n_samples : int, optional
        Samples per experiment; default :func:`experiment_seconds`.
    current : bool
        Record the current when the device has a channel.
    progress : callable, optional
        Called with one line per step (an experiment starts, the fit starts).

    Returns
    -------
    Characterization

    Raises
    ------
    CharacterizeError, TransportError, ValueError
        As the run or the fit fails (the sinks are told with ``abort``).
    """
    from motorid.analysis import param_names, physical_truth
    from motorid.config import config_from_dict

    say = progress or (lambda line: None)
    n = n_samples or experiment_seconds(config)
    plan = design(config, n)
    ex = config.experiment
    snap = config.to_dict()
    snap["experiment"] = {**snap["experiment"], "experiments": len(plan), "samples": n}
    run_cfg = config_from_dict({k: v for k, v in snap.items() if k not in ("name", "source")},
                               name=config.name, source=config.source)
    info = transport.open()
    virtual = bool(info.extra.get("virtual_time"))
    simulated = info.transport == "sim"
    true_model = transport.true_model(ex.sample_period)
    record_i = current and ex.current and info.supports("current")
    fit = config.fit
    ctx = RunContext(info, run_cfg, ex.sample_period, param_names(fit.na, fit.nb), [],
                     max(fit.na, fit.nb + fit.nk - 1), true_model, realtime=not virtual,
                     channels=("i",) if record_i else ())
    records: list[ExperimentRecord] = []
    t0 = time.perf_counter()
    try:
        for s in sinks:
            s.start(ctx)
        for e, p in enumerate(plan):
            if e > 0 and ex.rest > 0 and not virtual:
                transport.zero_output()
                time.sleep(ex.rest)
            say(f"experiment {e + 1}/{len(plan)}: {p.name} ({p.purpose}), {n} samples")
            request = ExperimentRequest(e, ex.sample_period, n, p.excitation,
                                        ex.voltage_limit, ex.block_size, current=record_i)
            blocks: list[SampleBlock] = []
            for block in transport.run(request):
                for s in sinks:
                    s.block(block)
                blocks.append(block)
            record = ExperimentRecord.from_blocks(e, blocks, transport.last_stats)
            if not record_i:
                record.i = None  # not asked for: a device may send it anyway, unused
            records.append(record)
            live = LiveEstimate(0, np.zeros(0), np.zeros(0))
            for s in sinks:
                s.experiment_end(record, live)
        transport.zero_output()
        t_run = time.perf_counter() - t0
        sensor = info.current_sensor
        check = check_current(records, sensor.amps_per_count if sensor else None)
        structure = _structure(config, info.encoder_cpr, simulated and true_model is not None)
        truth = physical_truth(config, structure) if simulated and true_model else None
        n_fit = sum(not p.held_out for p in plan)
        say(f"fitting the physical model to {n_fit} experiments"
            f"{' with the current' if check.usable else ', speed only'} …")
        t1 = time.perf_counter()
        model, held, notes = fit_characterization(records, plan, ex.sample_period, structure,
                                                  current=check, known=known, true=truth)
        t_fit = time.perf_counter() - t1
    except BaseException as exc:
        try:
            transport.zero_output()
        except Exception:  # noqa: BLE001 - the abort must still reach every sink
            pass
        reason = "interrupted (Ctrl+C)" if isinstance(exc, KeyboardInterrupt) else (
            str(exc) or type(exc).__name__)
        for s in sinks:
            try:
                s.abort(reason, None)
            except Exception:  # noqa: BLE001
                pass
        raise
    supply = info.supply_voltage or ex.voltage_limit
    return Characterization(model, records, plan, check, held, float(supply), notes,
                            {"run": t_run, "fit": t_fit})


def _quantity(q: Any) -> dict[str, Any]:
    d = q.to_dict()
    return {k: d.get(k) for k in ("name", "symbol", "unit", "description", "value", "std",
                                  "crb_std", "status", "true", "note") if k in d}


CARD_ROWS = ("R", "L", "K", "Kv", "J", "b", "Fc", "u_dz", "tau_e", "tau_m",
             "u_breakaway_pos", "u_breakaway_neg")
"""The card's rows, in datasheet order (then the no-load speed)."""


def characterization_json(c: Characterization) -> dict[str, Any]:
    """``characterization.json``: the card's rows (numbers with ±), the current check, the
    held-out check, the experiments and the whole physical model."""
    from motorid.datasheet import card_json

    model = c.model
    rows = []
    for name in CARD_ROWS:
        try:
            rows.append(_quantity(model[name]))
        except KeyError:
            continue
    kt = dict(rows[2]) if len(rows) > 2 and rows[2]["name"] == "K" else None
    if kt is not None:
        kt.update(name="Kt", symbol="Kt", description="torque constant Kt = K")
        rows.insert(3, kt)
    rows.append(_quantity(c.no_load_speed))
    check = c.check
    return {
        "format": 1,
        "card": rows,
        "supply_voltage": c.supply_voltage,
        "current": {"status": c.current.status, "message": c.current.message,
                    "resistance_check": c.current.resistance},
        "held_out": None if check is None else {
            "experiment": check.experiment, "experiment_id": check.experiment_id,
            "speed_fit_percent": check.speed_fit_percent,
            "current_fit_percent": check.current_fit_percent,
            "speed_rmse": check.speed_rmse, "current_rmse": check.current_rmse},
        "experiments": [{"id": j, "name": p.name, "purpose": p.purpose,
                         "held_out": p.held_out, "samples": int(len(r.u)) if r else 0}
                        for j, (p, r) in enumerate(zip(c.plan, _by_plan(c), strict=True))],
        "undetermined": list(model.identifiability.get("undetermined", [])),
        "advice": list(model.identifiability.get("advice", [])),
        "notes": list(c.notes),
        "seconds": dict(c.seconds),
        "physical": card_json(model, no_load_at=c.supply_voltage),
    }


def _by_plan(c: Characterization) -> list[ExperimentRecord | None]:
    by_id = {r.experiment_id: r for r in c.records}
    return [by_id.get(j) for j in range(len(c.plan))]
