"""Study configuration: TOML tables → frozen dataclasses, checked key by key.

A config has four tables (``[report]`` is optional)::

    [experiment]  sample_period samples experiments rest voltage_limit block_size current
    [excitation]  kind + that kind's parameters; [excitation.<kind>] sub-tables give the
                  parameters used when another kind is chosen (``--excitation prbs``)
    [fit]         na nb nk methods
    [sim]         motor parameters J b R L K1 K2, seed, and rig options: noise_std
                  noise_percent encoder_cpr supply_voltage pwm_max friction
                  friction_negative viscous_negative torque_offset deadzone substeps,
                  [sim.load], [sim.current] (the current sensor: mv_per_a zero_mv
                  ref_mv bits noise_std bidirectional), [sim.drift] (parameters that
                  change with running time: ``b = { change = 0.3, at = 3600, ramp = 0 }``)
    [can]         bitrate: the CAN bus of the node (optional)

Every error is a :class:`ConfigError` whose message is one line naming the file, the key,
the value and what is allowed. Configs shipped with motorid (``configs/*.toml``, installed as
``motorid.configs``) are found by name: ``load_config("paper")``.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from motorid.motor import DCMotor
from motorid.rig import (
    DRIFT_PARAMETERS,
    LOAD_KINDS,
    CurrentSensor,
    LoadTorque,
    ParameterDrift,
    RigOptions,
)
from motorid.signals import Excitation, excitation_from_dict

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "ConfigError",
    "ExperimentConfig",
    "FitConfig",
    "SimConfig",
    "ReportConfig",
    "CanConfig",
    "Config",
    "load_config",
    "config_from_dict",
    "shipped_configs",
    "MAX_SAMPLES",
]

MAX_SAMPLES = 65535
"""Samples per experiment: the protocol's ``n_samples`` is a u16."""


class ConfigError(ValueError):
    """A config file or value is wrong; the message is one line naming key, value and fix."""


@dataclass(frozen=True)
class ExperimentConfig:
    """What every experiment of a study is.

    Parameters
    ----------
    sample_period : float
        s between samples.
    samples : int
        Samples per experiment.
    experiments : int
        Experiments in the study.
    rest : float
        s with zero input between experiments (the motor runs down).
    voltage_limit : float
        Largest |u| the runner allows, V; an excitation above it is refused.
    block_size : int
        Samples per block from the device; 0 lets the transport choose.
    current : bool
        Record the motor current when the device has a current channel (its INFO says
        so); ``false`` never asks for it.
    """

    sample_period: float = 0.1
    samples: int = 32
    experiments: int = 200
    rest: float = 5.0
    voltage_limit: float = 5.0
    block_size: int = 0
    current: bool = True


@dataclass(frozen=True)
class FitConfig:
    """Model orders and the estimators run at the end of a study."""

    na: int = 2
    nb: int = 2
    nk: int = 1
    methods: tuple[str, ...] = ("arx", "iv", "sriv", "oe")


@dataclass(frozen=True)
class SimConfig:
    """The simulated rig: motor physics, rig options, the noise seed, and the current
    sensor (``None``: the sim reports the exact armature current)."""

    motor: DCMotor
    rig: RigOptions = field(default_factory=RigOptions)
    seed: int = 0
    current: CurrentSensor | None = None


@dataclass(frozen=True)
class ReportConfig:
    """``paper = true`` prints the paper's eq. (14)–(16) beside the results."""

    paper: bool = False


@dataclass(frozen=True)
class CanConfig:
    """``[can]``: the CAN bus a study's node sits on.

    ``bitrate`` (bit/s) is the bus's; ``motorid run --can`` opens the interface at it
    (``--bitrate`` overrides it), and an slcan adapter opens its channel only with one.
    ``None`` leaves it to python-can's configuration.
    """

    bitrate: int | None = None


@dataclass(frozen=True)
class Config:
    """A whole study configuration."""

    experiment: ExperimentConfig
    excitation: Excitation
    fit: FitConfig
    sim: SimConfig
    report: ReportConfig = field(default_factory=ReportConfig)
    can: CanConfig = field(default_factory=CanConfig)
    excitation_tables: dict[str, dict[str, Any]] = field(default_factory=dict)
    name: str = "config"
    source: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """The config as TOML-shaped plain data (the session's config snapshot)."""
        ex = self.excitation
        exc: dict[str, Any] = {"kind": ex.kind}
        exc.update({f.name: getattr(ex, f.name) for f in dataclasses.fields(ex)})
        for kind, table in self.excitation_tables.items():
            if kind != ex.kind:
                exc[kind] = dict(table)
        rig = self.sim.rig
        sim: dict[str, Any] = dict(self.sim.motor.to_dict())
        sim["seed"] = self.sim.seed
        for f in dataclasses.fields(rig):
            if f.name not in ("load", "drift"):
                sim[f.name] = getattr(rig, f.name)
        if rig.drift:
            sim["drift"] = {d.parameter: {"change": d.change, "at": d.at, "ramp": d.ramp}
                            for d in rig.drift}
        sim["load"] = dataclasses.asdict(rig.load)
        if self.sim.current is not None:
            sim["current"] = dataclasses.asdict(self.sim.current)
        return {
            "name": self.name,
            "source": self.source,
            "experiment": dataclasses.asdict(self.experiment),
            "excitation": exc,
            "fit": {**dataclasses.asdict(self.fit), "methods": list(self.fit.methods)},
            "sim": sim,
            "report": dataclasses.asdict(self.report),
            "can": {} if self.can.bitrate is None else {"bitrate": self.can.bitrate},
        }

    def with_overrides(self, *, experiments: int | None = None, excitation: str | None = None,
                       seed: int | None = None, samples: int | None = None) -> Config:
        """A copy with command-line overrides applied and checked."""
        cfg = self
        where = f"config {self.name}"
        if experiments is not None:
            _check_int(f"{where}: --experiments", experiments, 1, None)
            cfg = dataclasses.replace(
                cfg, experiment=dataclasses.replace(cfg.experiment, experiments=experiments))
        if samples is not None:
            _check_int(f"{where}: --samples", samples, 1, MAX_SAMPLES)
            _check_samples_for_orders(f"{where}: --samples", samples, cfg.fit)
            cfg = dataclasses.replace(
                cfg, experiment=dataclasses.replace(cfg.experiment, samples=samples))
        if seed is not None:
            _check_int(f"{where}: --seed", seed, 0, None)
            cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, seed=seed))
        if excitation is not None and excitation != cfg.excitation.kind:
            table = {"kind": excitation, **cfg.excitation_tables.get(excitation, {})}
            exc = _excitation(table, f"{where}: --excitation")
            cfg = dataclasses.replace(cfg, excitation=exc)
        _check_limit(cfg, where)
        return cfg


# -- loading -------------------------------------------------------------------------------

def shipped_configs() -> dict[str, Path]:
    """Configs installed with motorid, by name (``paper``, ``uno``, ...)."""
    out: dict[str, Path] = {}
    for entry in resources.files("motorid.configs").iterdir():
        if entry.name.endswith(".toml"):
            out[entry.name[:-5]] = Path(str(entry))
    return dict(sorted(out.items()))


def resolve_config_path(name_or_path: str | Path) -> Path:
    """A config file path from a path or the name of a shipped config."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    shipped = shipped_configs()
    key = path.name[:-5] if path.name.endswith(".toml") else path.name
    if key in shipped and (path.parent == Path(".") or not path.exists()):
        return shipped[key]
    if path.is_dir():
        raise ConfigError(f"config {str(path)!r} is a folder; give a TOML file or one of the "
                          f"shipped configs: {', '.join(shipped)}")
    raise ConfigError(f"config file {str(path)!r} not found; give a path to a TOML file or one "
                      f"of the shipped configs: {', '.join(shipped)}")


def load_config(name_or_path: str | Path = "paper") -> Config:
    """Read and check a config file (a path, or the name of a shipped config).

    Raises
    ------
    ConfigError
        Missing file, TOML syntax error, unknown key, wrong type or out-of-range value.
    """
    path = resolve_config_path(name_or_path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config {path}: not valid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"config {path}: cannot be read: {e}") from None
    name = path.name[:-5] if path.name.endswith(".toml") else path.name
    return config_from_dict(data, name=name, source=str(path))


_TABLES = ("experiment", "excitation", "fit", "sim", "report", "can")
CAN_BITRATES = (10_000, 20_000, 50_000, 83_300, 100_000, 125_000, 250_000, 500_000,
                750_000, 800_000, 1_000_000)
"""Bit rates CAN interfaces offer (the slcan ``S0``–``S8`` set, 83.3k and 800k)."""
_EXPERIMENT_KEYS = {f.name for f in dataclasses.fields(ExperimentConfig)}
_FIT_KEYS = {"na", "nb", "nk", "methods"}
_MOTOR_KEYS = ("J", "b", "R", "L", "K1", "K2")
_RIG_KEYS = ("noise_std", "noise_percent", "encoder_cpr", "supply_voltage", "pwm_max",
             "friction", "substeps", "friction_negative", "viscous_negative", "torque_offset",
             "deadzone")
_SIM_KEYS = {*_MOTOR_KEYS, *_RIG_KEYS, "seed", "load", "current", "drift"}
_DRIFT_KEYS = {"change", "at", "ramp"}
_LOAD_KEYS = {f.name for f in dataclasses.fields(LoadTorque)}
_CURRENT_KEYS = {f.name for f in dataclasses.fields(CurrentSensor)}


def config_from_dict(data: dict[str, Any], name: str = "config",
                     source: str | None = None) -> Config:
    """Build a :class:`Config` from TOML-shaped data; missing keys take the paper's values."""
    where = f"config {source or name}"
    _check_keys(where, "", data, set(_TABLES))
    for table in _TABLES:
        if table in data and not isinstance(data[table], dict):
            raise ConfigError(f"{where}: [{table}] must be a table, got {data[table]!r}")

    ex = dict(data.get("experiment", {}))
    _check_keys(where, "experiment", ex, _EXPERIMENT_KEYS)
    d = ExperimentConfig()
    experiment = ExperimentConfig(
        sample_period=_check_float(f"{where}: [experiment] sample_period",
                                   ex.get("sample_period", d.sample_period), 1e-6, 10.0,
                                   low_open=False),
        samples=_check_int(f"{where}: [experiment] samples", ex.get("samples", d.samples),
                           1, MAX_SAMPLES),
        experiments=_check_int(f"{where}: [experiment] experiments",
                               ex.get("experiments", d.experiments), 1, None),
        rest=_check_float(f"{where}: [experiment] rest", ex.get("rest", d.rest), 0.0, 3600.0),
        voltage_limit=_check_float(f"{where}: [experiment] voltage_limit",
                                   ex.get("voltage_limit", d.voltage_limit), 0.0, 1000.0,
                                   low_open=True),
        block_size=_check_int(f"{where}: [experiment] block_size",
                              ex.get("block_size", d.block_size), 0, MAX_SAMPLES),
        current=_check_bool(f"{where}: [experiment] current", ex.get("current", d.current)),
    )

    exc = dict(data.get("excitation", {"kind": "step", "amplitude": 1.0, "delay": 1}))
    tables = {k: v for k, v in exc.items() if isinstance(v, dict)}
    scalars = {k: v for k, v in exc.items() if not isinstance(v, dict)}
    for kind, table in tables.items():
        _excitation({"kind": kind, **table}, f"{where}: [excitation.{kind}]")
    excitation = _excitation(scalars, f"{where}: [excitation]")
    tables[excitation.kind] = {k: v for k, v in scalars.items() if k != "kind"}

    fit_d = dict(data.get("fit", {}))
    _check_keys(where, "fit", fit_d, _FIT_KEYS)
    fd = FitConfig()
    methods = fit_d.get("methods", list(fd.methods))
    if isinstance(methods, str):
        methods = [methods]
    if not isinstance(methods, list) or not methods:
        raise ConfigError(f"{where}: [fit] methods must be a non-empty list of names, "
                          f"got {methods!r}")
    known = _known_methods()
    for m in methods:
        if known is not None and m not in known:
            raise ConfigError(f"{where}: [fit] methods: {m!r} is not one of {', '.join(known)}")
    fit = FitConfig(
        na=_check_int(f"{where}: [fit] na", fit_d.get("na", fd.na), 0, 20),
        nb=_check_int(f"{where}: [fit] nb", fit_d.get("nb", fd.nb), 1, 20),
        nk=_check_int(f"{where}: [fit] nk", fit_d.get("nk", fd.nk), 0, 100),
        methods=tuple(dict.fromkeys(methods)),
    )
    _check_samples_for_orders(f"{where}: [experiment] samples", experiment.samples, fit)

    sim = _sim(dict(data.get("sim", {})), where)

    rep = dict(data.get("report", {}))
    _check_keys(where, "report", rep, {"paper"})
    paper = rep.get("paper", False)
    if not isinstance(paper, bool):
        raise ConfigError(f"{where}: [report] paper must be true or false, got {paper!r}")

    can_d = dict(data.get("can", {}))
    _check_keys(where, "can", can_d, {"bitrate"})
    bitrate = can_d.get("bitrate")
    if bitrate is not None:
        _check_int(f"{where}: [can] bitrate", bitrate, 1, 8_000_000)
        if bitrate not in CAN_BITRATES:
            raise ConfigError(f"{where}: [can] bitrate = {bitrate} is not a CAN bit rate; "
                              f"allowed {', '.join(str(b) for b in CAN_BITRATES)}")

    cfg = Config(experiment=experiment, excitation=excitation, fit=fit, sim=sim,
                 report=ReportConfig(paper=paper), can=CanConfig(bitrate=bitrate),
                 excitation_tables=tables, name=name, source=source)
    _check_limit(cfg, where)
    return cfg


def _sim(s: dict[str, Any], where: str) -> SimConfig:
    _check_keys(where, "sim", s, _SIM_KEYS)
    from motorid.motor import PAPER_MOTOR

    params = {}
    for key in _MOTOR_KEYS:
        value = s.get(key, getattr(PAPER_MOTOR, key))
        params[key] = _check_float(f"{where}: [sim] {key}", value, 0.0, None,
                                   low_open=key in ("J", "R", "L", "K2"))
    motor = DCMotor(**params)
    load_d = s.get("load", {})
    if not isinstance(load_d, dict):
        raise ConfigError(f"{where}: [sim.load] must be a table, got {load_d!r}")
    _check_keys(where, "sim.load", load_d, _LOAD_KEYS)
    kind = load_d.get("kind", "none")
    if kind not in LOAD_KINDS:
        raise ConfigError(f"{where}: [sim.load] kind = {kind!r} is not one of "
                          f"{', '.join(LOAD_KINDS)}")
    load = LoadTorque(
        kind=kind,
        torque=_check_float(f"{where}: [sim.load] torque", load_d.get("torque", 0.0),
                            None, None),
        at=_check_float(f"{where}: [sim.load] at", load_d.get("at", 0.0), 0.0, None),
        correlation_time=_check_float(f"{where}: [sim.load] correlation_time",
                                      load_d.get("correlation_time", 0.0), 0.0, None),
    )
    if kind == "random" and load.torque < 0:
        raise ConfigError(f"{where}: [sim.load] torque = {load.torque!r} is the σ of a random "
                          "load and must be ≥ 0")
    rd = RigOptions()
    rig_kw: dict[str, Any] = {}
    for key in ("noise_std", "noise_percent", "supply_voltage", "friction", "deadzone"):
        rig_kw[key] = _check_float(f"{where}: [sim] {key}", s.get(key, getattr(rd, key)),
                                   0.0, None)
    for key in ("friction_negative", "viscous_negative"):  # unset: as the positive direction
        if s.get(key) is not None:
            rig_kw[key] = _check_float(f"{where}: [sim] {key}", s[key], 0.0, None)
    rig_kw["torque_offset"] = _check_float(f"{where}: [sim] torque_offset",
                                           s.get("torque_offset", 0.0), None, None)
    if rig_kw["noise_percent"] > 100:
        raise ConfigError(f"{where}: [sim] noise_percent = {rig_kw['noise_percent']!r} is out of "
                          "range; allowed 0 to 100 (%)")
    rig_kw["encoder_cpr"] = _check_int(f"{where}: [sim] encoder_cpr",
                                       s.get("encoder_cpr", 0), 0, 1 << 20)
    rig_kw["pwm_max"] = _check_int(f"{where}: [sim] pwm_max", s.get("pwm_max", 0), 0, 1 << 16)
    rig_kw["substeps"] = _check_int(f"{where}: [sim] substeps", s.get("substeps", rd.substeps),
                                    1, 1000)
    if rig_kw["pwm_max"] and not rig_kw["supply_voltage"]:
        raise ConfigError(f"{where}: [sim] pwm_max = {rig_kw['pwm_max']} needs supply_voltage "
                          "(the volts of full-scale duty); set supply_voltage > 0 or pwm_max = 0")
    if rig_kw["noise_std"] and rig_kw["noise_percent"]:
        raise ConfigError(f"{where}: [sim] set either noise_std or noise_percent, not both "
                          f"(got {rig_kw['noise_std']!r} and {rig_kw['noise_percent']!r})")
    rig = RigOptions(load=load, drift=_drift(s.get("drift", {}), where), **rig_kw)
    seed = _check_int(f"{where}: [sim] seed", s.get("seed", 0), 0, None)
    return SimConfig(motor=motor, rig=rig, seed=seed, current=_current(s, where))


def _drift(d: Any, where: str) -> tuple[ParameterDrift, ...]:
    """``[sim.drift]``: ``parameter = { change = …, at = …, ramp = … }`` per parameter."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: [sim.drift] must be a table such as "
                          f"b = {{ change = 0.3, at = 3600 }}, got {d!r}")
    out = []
    for name, spec in d.items():
        key = f"{where}: [sim.drift] {name}"
        if name not in DRIFT_PARAMETERS:
            raise ConfigError(f"{key}: {name!r} is not a parameter that can drift; allowed: "
                              f"{', '.join(DRIFT_PARAMETERS)}")
        if not isinstance(spec, dict):
            raise ConfigError(f"{key} must be a table such as {{ change = 0.3, at = 3600, "
                              f"ramp = 0 }}, got {spec!r}")
        _check_keys(where, f"sim.drift.{name}", spec, _DRIFT_KEYS)
        if "change" not in spec:
            raise ConfigError(f"{key}: 'change' is missing; give the relative change "
                              "(0.3 = +30 %, -0.1 = -10 %)")
        change = _check_float(f"{key} change", spec["change"], None, None)
        if change <= -1:
            raise ConfigError(f"{key} change = {change!r} would make {name} ≤ 0; allowed "
                              "above -1 (a relative change)")
        out.append(ParameterDrift(
            name, change, at=_check_float(f"{key} at", spec.get("at", 0.0), 0.0, None),
            ramp=_check_float(f"{key} ramp", spec.get("ramp", 0.0), 0.0, None)))
    return tuple(out)


def _current(s: dict[str, Any], where: str) -> CurrentSensor | None:
    if "current" not in s:
        return None
    c = s["current"]
    if not isinstance(c, dict):
        raise ConfigError(f"{where}: [sim.current] must be a table, got {c!r}")
    _check_keys(where, "sim.current", c, _CURRENT_KEYS)
    d = CurrentSensor()
    bidirectional = c.get("bidirectional", d.bidirectional)
    if not isinstance(bidirectional, bool):
        raise ConfigError(f"{where}: [sim.current] bidirectional must be true or false, got "
                          f"{bidirectional!r}")
    return CurrentSensor(
        mv_per_a=_check_float(f"{where}: [sim.current] mv_per_a",
                              c.get("mv_per_a", d.mv_per_a), 0.0, 65535.0, low_open=True),
        zero_mv=_check_float(f"{where}: [sim.current] zero_mv", c.get("zero_mv", d.zero_mv),
                             -32768.0, 32767.0),
        ref_mv=_check_float(f"{where}: [sim.current] ref_mv", c.get("ref_mv", d.ref_mv), 0.0,
                            65535.0, low_open=True),
        bits=_check_int(f"{where}: [sim.current] bits", c.get("bits", d.bits), 1, 16),
        noise_std=_check_float(f"{where}: [sim.current] noise_std",
                               c.get("noise_std", d.noise_std), 0.0, None),
        bidirectional=bidirectional,
    )


def _excitation(table: dict[str, Any], where: str) -> Excitation:
    try:
        exc = excitation_from_dict(table)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{where}: {e}") from None
    for f in dataclasses.fields(exc):
        value = getattr(exc, f.name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} {f.name} = {value!r} must be a number")
        if not math.isfinite(value):
            raise ConfigError(f"{where} {f.name} = {value!r} must be finite")
    try:  # generate once so that bad parameters fail now, not in the middle of a study
        exc.generate(64, 0.01)
    except ValueError as e:
        raise ConfigError(f"{where}: {exc.kind}: {e}") from None
    return exc


def _check_limit(cfg: Config, where: str) -> None:
    peak = cfg.excitation.peak
    limit = cfg.experiment.voltage_limit
    if peak > limit + 1e-12:
        raise ConfigError(f"{where}: [excitation] {cfg.excitation.kind} peak {peak:g} V is above "
                          f"[experiment] voltage_limit = {limit:g} V; lower the amplitude or "
                          "raise voltage_limit")
    supply = cfg.sim.rig.supply_voltage
    if supply and limit > supply:
        raise ConfigError(f"{where}: [experiment] voltage_limit = {limit:g} V is above "
                          f"[sim] supply_voltage = {supply:g} V; allowed up to the supply")


def _check_samples_for_orders(what: str, samples: int, fit: FitConfig) -> None:
    lag = max(fit.na, fit.nb + fit.nk - 1)
    if samples <= lag + fit.na + fit.nb:
        raise ConfigError(f"{what} = {samples} is too few for orders na={fit.na} nb={fit.nb} "
                          f"nk={fit.nk}; use more than {lag + fit.na + fit.nb} samples")


def _known_methods() -> tuple[str, ...] | None:
    try:
        from motorid.ident import METHODS
    except ImportError:  # the estimators are checked again when the study fits
        return None
    return tuple(METHODS)


def _check_keys(where: str, table: str, d: dict[str, Any], allowed: set[str]) -> None:
    unknown = sorted(set(d) - allowed)
    if unknown:
        loc = f"[{table}] " if table else ""
        what = "table" if not table else "key"
        raise ConfigError(f"{where}: unknown {what} {loc}{unknown[0]!r}; allowed: "
                          f"{', '.join(sorted(allowed))}")


def _check_float(what: str, value: Any, low: float | None, high: float | None,
                 low_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{what} = {value!r} must be a number")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{what} = {value!r} must be finite")
    if low is not None and (value <= low if low_open else value < low):
        rel = ">" if low_open else "≥"
        allowed = f"{rel} {low:g}" if high is None else f"{rel} {low:g} and ≤ {high:g}"
        raise ConfigError(f"{what} = {value:g} is out of range; allowed {allowed}")
    if high is not None and value > high:
        allowed = f"≤ {high:g}" if low is None else f"{low:g} to {high:g}"
        raise ConfigError(f"{what} = {value:g} is out of range; allowed {allowed}")
    return value


def _check_bool(what: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{what} = {value!r} must be true or false")
    return value


def _check_int(what: str, value: Any, low: int | None, high: int | None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{what} = {value!r} must be a whole number")
    if (low is not None and value < low) or (high is not None and value > high):
        if high is None:
            allowed = f"≥ {low}"
        elif low is None:
            allowed = f"≤ {high}"
        else:
            allowed = f"{low} to {high}"
        raise ConfigError(f"{what} = {value} is out of range; allowed {allowed}")
    return value
