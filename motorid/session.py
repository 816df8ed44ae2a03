"""Session folders: create, append samples crash-safely, finalise, load, check, repair.

:class:`SessionWriter` is the runner's sink that keeps the record of a run on disk.

Layout (one folder per run, ``<out>/<YYYYmmdd-HHMMSS>-<transport>/``)::

    session.json    status (running | complete | aborted | crashed), config snapshot,
                    transport and device info, calibration, versions, start/end, sample and
                    gap counts, the writer (PID and host), the true model of a simulated
                    device (null for hardware)
    samples.csv     experiment,k,t,u,y[,i][,r] — appended and flushed after every block;
                    ``i`` (the motor current, A) when the run records it, ``r`` (the speed
                    setpoint, rad/s) in closed loop; the units are in ``session.json``
                    (``columns`` and ``calibration.<column>_unit``). A session written
                    before these columns existed has the first five only, and loads.
    models.json     fitted models (written by :func:`write_models`)
    recording.rrd   the Rerun recording (motorid.viz)
    report.md       the report, with PNG plots beside it (motorid.report)

Writing. ``session.json`` is replaced atomically (a temporary file in the folder, then a
rename: :mod:`motorid.safefile`), so a reader never sees half a file, and never through a
link. Its counts are rewritten with the flushes of ``samples.csv`` (at most every
:data:`COUNTS_INTERVAL` s, and at every experiment's end), so after a kill they lag the
CSV by the last 50 ms at most. ``samples.csv`` is the record of truth: after a crash,
every complete line is a sample, and :func:`load_session` ignores a torn last line.

Who writes. The writer holds an exclusive ``flock`` on ``samples.csv`` from the moment the
file exists until the session ends; the kernel drops it when the process dies, however it
dies. A reader that finds ``running`` takes a shared lock without waiting: if it gets it,
no writer is left and the session is reported ``crashed``, with its counts recounted from
``samples.csv``. An ``flock`` rather than a PID file: a PID outlives its process (it is
reused, and in another PID namespace, a container, it names another process altogether),
while a lock is released exactly when the writer goes, kill -9 and power cuts included,
with no stale file to clean. The writer's PID and host are kept in ``session.json`` for
people; a session written on another host is not declared dead from here (a lock on a
network file system is only as good as its lock manager). :func:`repair_session`
(``motorid fit``) writes the ``crashed`` record.

Reading. Every file is read only if it is a regular file, with bounded sizes and lines
(:mod:`motorid.safefile`), and ``session.json`` is checked key by key
(:func:`check_meta`): a damaged one is one line naming the key, never a traceback.
"""

from __future__ import annotations

import json
import math
import os
import platform
import socket
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from motorid import interrupts, safefile
from motorid.sink import (
    CHANNEL_UNITS,
    CHANNELS,
    ExperimentRecord,
    LiveEstimate,
    RunContext,
    SinkBase,
    contiguous_pieces,
)
from motorid.transport.base import ExperimentStats, SampleBlock, TrueModel

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: the writer cannot be checked
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "SessionError",
    "SessionWriter",
    "SessionData",
    "ExperimentData",
    "load_session",
    "list_sessions",
    "check_meta",
    "read_meta",
    "read_samples",
    "read_samples_columns",
    "samples_header",
    "read_json",
    "recount",
    "repair_session",
    "repair_recording_of",
    "observed_meta",
    "refuse_links",
    "SESSION_FILES",
    "write_json_atomic",
    "write_models",
    "update_summary",
    "versions",
    "SAMPLES_HEADER",
    "SAMPLES_COLUMNS",
    "STATUSES",
    "COUNTS_INTERVAL",
    "MAX_SAMPLES_LINE",
]

SAMPLES_COLUMNS = ("experiment", "k", "t", "u", "y")
"""The columns every ``samples.csv`` has; ``i`` and ``r`` (:data:`motorid.sink.CHANNELS`)
follow them when the run recorded them."""
SAMPLES_HEADER = ",".join(SAMPLES_COLUMNS)
"""The header of a session without the optional columns."""
SESSION_FORMAT = 1
STATUSES = ("running", "complete", "aborted", "crashed")
COUNTS_INTERVAL = 0.05
"""Seconds between rewrites of ``session.json``'s counts while samples are flushed."""
MAX_META_BYTES = 64 << 20
"""Largest ``session.json`` read (a real one is a few kB, with 10^6 experiments' gap
counts a few MB)."""
MAX_MODELS_BYTES = 512 << 20
"""Largest ``models.json`` read."""
MAX_SAMPLES_LINE = 4096
"""Longest line of ``samples.csv`` read (a line of five exact floats is under 120 bytes)."""
_CHUNK = 16 << 20


class SessionError(RuntimeError):
    """A session folder cannot be created, written or read; the message says which and why."""


def samples_header(channels: tuple[str, ...] = ()) -> str:
    """The header of ``samples.csv`` for a run that records ``channels`` (``"i"``, ``"r"``).

    Examples
    --------
    >>> samples_header(("i",))
    'experiment,k,t,u,y,i'
    """
    unknown = [c for c in channels if c not in CHANNELS]
    if unknown:
        raise ValueError(f"unknown channels {unknown}; known: {', '.join(CHANNELS)}")
    return ",".join([*SAMPLES_COLUMNS, *(c for c in CHANNELS if c in channels)])


_HEADERS = {samples_header(tuple(c for c in CHANNELS if c in chosen)): chosen
            for chosen in ((), ("i",), ("r",), ("i", "r"))}


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _iso(timestamp: float) -> str:
    return datetime.fromtimestamp(timestamp, timezone.utc).isoformat(
        timespec="milliseconds").replace("+00:00", "Z")


def versions() -> dict[str, str]:
    """Versions of motorid, Python and the libraries a result depends on."""
    from importlib import metadata

    import motorid

    out = {"motorid": motorid.__version__, "python": platform.python_version(),
           "platform": platform.platform()}
    for dist in ("numpy", "scipy", "control", "rerun-sdk", "pyserial", "python-can"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def write_json_atomic(path: Path, data: Any, *, durable: bool = True) -> None:
    """Write ``data`` as JSON to ``path`` through a temporary file and a rename.

    Raises
    ------
    motorid.safefile.FileRefusedError
        ``path`` is a link, a folder or not a regular file, or cannot be written.
    """
    text = json.dumps(data, indent=1, allow_nan=True, default=_json_default) + "\n"
    safefile.atomic_write(path, text, durable=durable)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.integer | np.floating | np.bool_):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")


def write_models(folder: Path, models: dict[str, Any]) -> Path:
    """Write ``models.json`` into a session folder (atomically)."""
    path = Path(folder) / "models.json"
    write_json_atomic(path, models)
    return path


class SessionWriter(SinkBase):
    """Writes one session folder while a study runs (a runner :class:`~motorid.sink.Sink`).

    Parameters
    ----------
    out : path
        Parent folder of session folders; created if missing.
    transport_name : str
        Scheme of the transport (``sim``, ``serial``, ``can``): part of the folder name.
    config : dict
        The config snapshot (``Config.to_dict()``).
    command : list of str, optional
        The command line that started the session.

    Raises
    ------
    SessionError
        The folder cannot be created or written (the message names it).
    """

    def __init__(self, out: str | Path, transport_name: str, config: dict[str, Any],
                 command: list[str] | None = None) -> None:
        out = Path(out)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise SessionError(f"cannot create the sessions folder {str(out)!r}: "
                               f"{e.strerror or e}; choose a writable --out") from None
        if not os.access(out, os.W_OK | os.X_OK):
            raise SessionError(f"the sessions folder {str(out)!r} is not writable; choose a "
                               "writable --out")
        stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
        base = f"{stamp}-{transport_name}"
        for i in range(1, 1000):
            name = base if i == 1 else f"{base}-{i}"
            try:
                (out / name).mkdir()
            except FileExistsError:
                continue
            except OSError as e:
                raise SessionError(f"cannot create a session folder in {str(out)!r}: "
                                   f"{e.strerror or e}; choose a writable --out") from None
            break
        else:  # pragma: no cover
            raise SessionError(f"too many sessions named {base} in {out}")
        self.path = out / name
        self.counts_interval = COUNTS_INTERVAL
        self.meta: dict[str, Any] = {
            "format": SESSION_FORMAT,
            "id": name,
            "status": "running",
            "created": _now(),
            "start": None,
            "end": None,
            "command": command if command is not None else list(sys.argv),
            "transport": {"name": transport_name, "device": None},
            "calibration": None,
            "config": config,
            "versions": versions(),
            "samples": {"planned": None, "received": 0, "experiments_planned": None,
                        "experiments_complete": 0},
            "gaps": {"total": 0, "missing_samples": 0, "duplicate_samples": 0,
                     "per_experiment": []},
            "link": {},
            "writer": {"pid": os.getpid(), "host": socket.gethostname(), "lock": None},
            "error": None,
            "summary": None,
            "true_model": None,
        }
        csv_path = self.path / "samples.csv"
        try:
            fd = safefile.create_new(csv_path)
        except OSError as e:
            raise SessionError(str(e)) from None
        if fcntl is not None:
            try:  # held until the session ends or this process dies (see the module doc)
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                self.meta["writer"]["lock"] = "flock"
            except OSError:
                pass  # a file system without locks: readers cannot tell it ended
        self._csv = os.fdopen(fd, "w", encoding="utf-8", newline="\n")
        self.channels: tuple[str, ...] = ()
        self.meta["columns"] = {c: CHANNEL_UNITS.get(c) for c in SAMPLES_COLUMNS}
        self._csv.write(SAMPLES_HEADER + "\n")
        self._csv.flush()
        self._last_update = 0.0
        self._write_meta()

    # -- writing ---------------------------------------------------------------------------
    def _write_meta(self, durable: bool = False) -> None:
        try:
            write_json_atomic(self.path / "session.json", self.meta, durable=durable)
        except OSError as e:
            raise SessionError(f"cannot write {self.path / 'session.json'}: {e}") from None
        self._last_update = time.monotonic()

    def _counts_due(self) -> None:
        if time.monotonic() - self._last_update >= self.counts_interval:
            self._write_meta()

    def _release(self) -> None:
        """Close ``samples.csv``, which lets go of the writer's lock (what dying does too)."""
        if not self._csv.closed:
            try:
                self._csv.flush()
                os.fsync(self._csv.fileno())
            except OSError:
                pass
            self._csv.close()

    # -- the Sink interface ----------------------------------------------------------------
    def start(self, ctx: RunContext) -> None:
        """Record the device, its calibration, the plan and the true model; the run starts."""
        info, ex = ctx.info, ctx.config.experiment
        self.meta["start"] = _now()
        self.meta["transport"]["device"] = info.to_dict()
        cal: dict[str, Any] = {"sample_period": ctx.sample_period,
                               "supply_voltage": info.supply_voltage,
                               "pwm_max": info.pwm_max, "encoder_cpr": info.encoder_cpr,
                               "u_unit": "V", "y_unit": "rad/s", "t_unit": "s"}
        if info.supply_voltage and info.pwm_max:
            cal["volts_per_duty"] = info.supply_voltage / info.pwm_max
        if info.encoder_cpr:
            cal["rad_s_per_count"] = 2 * np.pi / (info.encoder_cpr * ctx.sample_period)
        self._set_channels(ctx.channels)
        for c in self.channels:
            cal[f"{c}_unit"] = CHANNEL_UNITS[c]
        self.meta["calibration"] = cal
        self.meta["samples"]["planned"] = ex.experiments * ex.samples
        self.meta["samples"]["experiments_planned"] = ex.experiments
        if ctx.true_model is not None:
            self.meta["true_model"] = ctx.true_model.to_dict()
        self._write_meta()

    def _set_channels(self, channels: tuple[str, ...]) -> None:
        """Give ``samples.csv`` the columns of ``channels`` (before its first sample)."""
        channels = tuple(c for c in CHANNELS if c in channels)
        self.meta["columns"] = {c: CHANNEL_UNITS.get(c)
                                for c in samples_header(channels).split(",")}
        if channels == self.channels:
            return
        if self.meta["samples"]["received"]:
            raise SessionError("the columns of samples.csv cannot change after its first "
                               "sample")
        try:
            self._csv.seek(0)
            self._csv.truncate()
            self._csv.write(samples_header(channels) + "\n")
            self._csv.flush()
        except OSError as e:
            raise SessionError(f"cannot write {self.path / 'samples.csv'}: {e}") from None
        self.channels = channels

    def block(self, block: SampleBlock) -> None:
        """Append one block to ``samples.csv``, flush it to the operating system, and write
        the counts (at most every :data:`COUNTS_INTERVAL` s).

        A channel of the session that the block lacks is written ``nan`` (never made up)."""
        e = block.experiment_id
        n = len(block)
        ks = range(block.k0, block.k0 + n)
        cols = [block.t.tolist(), block.u.tolist(), block.y.tolist()]
        for c in self.channels:
            v = getattr(block, c)
            cols.append([math.nan] * n if v is None else np.asarray(v, dtype=float).tolist())
        if len(cols) == 3:
            text = "".join(f"{e},{k},{t!r},{u!r},{y!r}\n"
                           for k, t, u, y in zip(ks, *cols, strict=True))
        else:
            text = "".join(f"{e},{k}," + ",".join(map(repr, row)) + "\n"
                           for k, row in zip(ks, zip(*cols, strict=True), strict=True))
        with interrupts.deferred():  # a signal never separates the rows from their count
            try:
                self._csv.write(text)
                self._csv.flush()
            except OSError as e_:
                raise SessionError(f"cannot append to {self.path / 'samples.csv'}: "
                                   f"{e_}") from None
            self.meta["samples"]["received"] += len(block)
            self._counts_due()

    def experiment_end(self, record: ExperimentRecord, live: LiveEstimate) -> None:
        """Count one finished experiment's samples and gaps."""
        if record.stats is not None:
            self._count(record.stats)
        self._counts_due()

    def abort(self, reason: str, partial: ExperimentStats | None) -> None:
        """Count the experiment in progress and mark the session ``aborted`` with ``reason``."""
        if partial is not None and self.meta["status"] == "running":
            self._count(partial)
        self.end("aborted", reason)

    def finish(self, result: Any) -> None:
        """Mark the session ``complete`` with the headline results of ``result``."""
        self.end("complete", summary=result.summary())

    # -- the rest ---------------------------------------------------------------------------
    def _count(self, stats: ExperimentStats) -> None:
        g = self.meta["gaps"]
        g["total"] += stats.gaps
        g["missing_samples"] += stats.missing_samples
        g["duplicate_samples"] += stats.duplicate_samples
        g["per_experiment"].append(stats.gaps)
        if stats.done_reason == "complete" and stats.gaps == 0:
            self.meta["samples"]["experiments_complete"] += 1
        link = self.meta["link"]
        for key in ("overruns", "tx_dropped", "rx_overflows", "quadrature_errors", "underruns"):
            value = getattr(stats, key, None)
            if value:
                link[key] = link.get(key, 0) + value
        for key, value in stats.link.items():
            link[key] = link.get(key, 0) + int(value)

    def end(self, status: str, error: str | None = None,
            summary: dict[str, Any] | None = None) -> None:
        """Close ``samples.csv`` and write the final ``session.json`` (once; later calls
        do nothing).

        Parameters
        ----------
        status : {"complete", "aborted"}
        error : str, optional
            Why the session stopped early.
        summary : dict, optional
            Headline results for ``motorid sessions`` (gain, time constants, method).
        """
        if self.meta["status"] != "running":
            return
        with interrupts.deferred():
            try:
                self._csv.flush()  # every sample is on disk before the record says so
                os.fsync(self._csv.fileno())
            except (OSError, ValueError):
                pass
            self.meta["status"] = status
            self.meta["end"] = _now()
            self.meta["error"] = error
            if summary is not None:
                self.meta["summary"] = summary
            try:
                self._write_meta(durable=True)
            finally:
                self._release()  # the final record is on disk before the lock goes


def update_summary(folder: str | Path, meta: dict[str, Any], summary: dict[str, Any]) -> None:
    """Replace a saved session's headline results (after a re-fit) in its ``session.json``."""
    meta = dict(meta)
    meta["summary"] = summary
    write_json_atomic(Path(folder) / "session.json", meta)


# -- reading -----------------------------------------------------------------------------

def read_json(path: str | Path, limit: int) -> Any:
    """Parse a JSON file that must be a regular file of at most ``limit`` bytes.

    Raises
    ------
    FileNotFoundError
        No such file.
    SessionError
        Not a regular file, too large, not UTF-8, not JSON, or nested too deeply; one line.
    """
    try:
        raw = safefile.read_regular(path, limit)
    except FileNotFoundError:
        raise
    except OSError as e:
        raise SessionError(str(e)) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SessionError(f"{path} is not UTF-8 text (byte {e.start}); not a motorid "
                           "file") from None
    try:
        return json.loads(text)
    except RecursionError:
        raise SessionError(f"{path} is nested deeper than a JSON reader follows; not a "
                           "motorid file") from None
    except ValueError as e:
        raise SessionError(f"{path} is not valid JSON ({e}); restore it from a copy") from None


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


class _Checker:
    """Checks one ``session.json``: every message names the file and the key."""

    def __init__(self, where: str) -> None:
        self.where = where

    def fail(self, key: str, what: str, value: Any = None, got: bool = True) -> None:
        msg = f"{self.where}: {key!r} {what}"
        if got:
            msg += f", got {_describe(value)}"
        raise SessionError(msg)

    def table(self, d: dict, key: str, name: str, required: bool = False,
              nullable: bool = False) -> dict | None:
        if key not in d:
            if required:
                self.fail(name, "is missing; this session.json is damaged (restore it from a "
                                "copy)", got=False)
            return None
        value = d[key]
        if value is None and nullable:
            return None
        if not isinstance(value, dict):
            self.fail(name, "must be an object" + (" or null" if nullable else ""), value)
        return value

    def count(self, d: dict, key: str, name: str, nullable: bool = False) -> None:
        if key not in d or (nullable and d[key] is None):
            return
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            self.fail(name, "must be a whole number ≥ 0" + (" or null" if nullable else ""), v)

    def number(self, d: dict, key: str, name: str, positive: bool = False) -> None:
        if key not in d or d[key] is None:
            return
        v = d[key]
        ok = isinstance(v, int | float) and not isinstance(v, bool)
        if ok and positive:
            ok = math.isfinite(v) and v > 0
        if not ok:
            self.fail(name, "must be a number > 0" if positive else "must be a number or null",
                      v)

    def text(self, d: dict, key: str, name: str) -> None:
        if key in d and d[key] is not None and not isinstance(d[key], str):
            self.fail(name, "must be text or null", d[key])


def check_meta(meta: Any, where: str | Path = "session.json") -> dict[str, Any]:
    """Check the keys of a ``session.json`` that motorid reads; return it.

    Unknown keys are allowed (a later motorid may add some); every key motorid reads must
    have the type and range it writes.

    Raises
    ------
    SessionError
        One line: the file, the key, what it must be and what it is.
    """
    c = _Checker(str(where))
    if not isinstance(meta, dict):
        kind = {list: "a list", str: "a string"}.get(type(meta), type(meta).__name__)
        raise SessionError(f"{where} is not a JSON object (it is {kind}); not a motorid "
                           "session.json")
    status = meta.get("status")
    if status not in STATUSES:
        c.fail("status", f"must be one of {', '.join(STATUSES)}", status)
    for key in ("id", "created", "start", "end", "error"):
        c.text(meta, key, key)
    transport = c.table(meta, "transport", "transport", required=True)
    if transport is not None:
        c.text(transport, "name", "transport.name")
        c.table(transport, "device", "transport.device", nullable=True)
    samples = c.table(meta, "samples", "samples", required=True)
    if samples is not None:
        c.count(samples, "received", "samples.received")
        c.count(samples, "experiments_complete", "samples.experiments_complete")
        c.count(samples, "planned", "samples.planned", nullable=True)
        c.count(samples, "experiments_planned", "samples.experiments_planned", nullable=True)
    gaps = c.table(meta, "gaps", "gaps", nullable=True)
    if gaps is not None:
        for key in ("total", "missing_samples", "duplicate_samples"):
            c.count(gaps, key, f"gaps.{key}")
        per = gaps.get("per_experiment", [])
        if not isinstance(per, list) or any(isinstance(g, bool) or not isinstance(g, int)
                                            or g < 0 for g in per):
            c.fail("gaps.per_experiment", "must be a list of whole numbers ≥ 0", per)
    summary = c.table(meta, "summary", "summary", nullable=True)
    if summary is not None:
        c.text(summary, "method", "summary.method")
        c.number(summary, "static_gain", "summary.static_gain")
        tcs = summary.get("time_constants")
        if tcs is not None and (not isinstance(tcs, list) or any(
                x is not None and (isinstance(x, bool) or not isinstance(x, int | float))
                for x in tcs)):
            c.fail("summary.time_constants", "must be a list of numbers", tcs)
    config = c.table(meta, "config", "config", required=True)
    calibration = c.table(meta, "calibration", "calibration", nullable=True)
    if calibration is not None:
        c.number(calibration, "sample_period", "calibration.sample_period", positive=True)
    experiment = c.table(config, "experiment", "config.experiment") if config else None
    if experiment is not None:
        c.number(experiment, "sample_period", "config.experiment.sample_period",
                 positive=True)
    true_model = c.table(meta, "true_model", "true_model", nullable=True)
    if true_model is not None:
        try:
            TrueModel.from_dict(true_model)
        except ValueError as e:
            c.fail("true_model", str(e), got=False)
    c.table(meta, "link", "link", nullable=True)
    columns = c.table(meta, "columns", "columns", nullable=True)
    if columns is not None:
        for name in columns:
            c.text(columns, name, f"columns.{name}")
    writer = c.table(meta, "writer", "writer", nullable=True)
    if writer is not None:
        c.count(writer, "pid", "writer.pid", nullable=True)
        c.text(writer, "host", "writer.host")
    return meta


def read_meta(folder: str | Path) -> dict[str, Any]:
    """The checked ``session.json`` of a session folder.

    Raises
    ------
    SessionError
        No ``session.json``, or one that :func:`read_json` or :func:`check_meta` refuses.
    """
    path = Path(folder) / "session.json"
    try:
        meta = read_json(path, MAX_META_BYTES)
    except FileNotFoundError:
        raise SessionError(f"{str(folder)!r} is not a motorid session (no session.json); "
                           "pass a folder made by `motorid run`, e.g. sessions/<id>") from None
    return check_meta(meta, path)


@dataclass
class ExperimentData:
    """The samples of one experiment, and its contiguous pieces (split at gaps in k)."""

    experiment_id: int
    k: np.ndarray
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    i: np.ndarray | None = None
    """The motor current, A, when the session recorded it."""
    r: np.ndarray | None = None
    """The speed setpoint, rad/s, when the session ran in closed loop."""

    def pieces(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """``(k, t, u, y)`` of each run of consecutive sample indices."""
        return contiguous_pieces(self.k, self.t, self.u, self.y)

    @property
    def gaps(self) -> int:
        """Places inside the received samples where sample indices jump."""
        return int(np.count_nonzero(np.diff(self.k) != 1)) if len(self.k) > 1 else 0


@dataclass
class SessionData:
    """A session read back from its folder: JSON and CSV only, no code is run.

    ``meta`` is the checked ``session.json``; for a crashed session (``running`` with no
    writer left) it is what :func:`repair_session` would write: status ``crashed``, the
    counts recounted from ``samples.csv``, the end time of the last sample written.
    """

    path: Path
    meta: dict[str, Any]
    samples: np.ndarray = field(repr=False)
    models: dict[str, Any] | None = None
    crashed: bool = False
    """The record said ``running`` but no process writes it any more."""
    models_error: str | None = None
    """Why ``models.json`` could not be read (``models`` is then ``None``)."""
    columns: tuple[str, ...] = SAMPLES_COLUMNS
    """The columns of ``samples`` (``experiment, k, t, u, y`` then ``i``, ``r`` if any)."""

    @property
    def channels(self) -> tuple[str, ...]:
        """The optional channels the session recorded (``"i"``, ``"r"``)."""
        return tuple(c for c in self.columns if c in CHANNELS)

    @property
    def status(self) -> str:
        """``running``, ``complete``, ``aborted`` or ``crashed``."""
        return str(self.meta.get("status", "unknown"))

    @property
    def sample_period(self) -> float:
        """Sample period of the session's experiments, s.

        Raises
        ------
        SessionError
            Neither the calibration nor the config snapshot gives one.
        """
        cal = self.meta.get("calibration") or {}
        if cal.get("sample_period"):
            return float(cal["sample_period"])
        experiment = (self.meta.get("config") or {}).get("experiment")
        if not isinstance(experiment, dict) or not experiment.get("sample_period"):
            key = "config.experiment" if experiment is None else "config.experiment.sample_period"
            raise SessionError(f"{self.path / 'session.json'}: {key!r} is missing and "
                               "'calibration' gives no sample period either; this "
                               "session.json is damaged (restore it from a copy)")
        return float(experiment["sample_period"])

    def experiments(self) -> Iterator[ExperimentData]:
        """The experiments in the order they were recorded."""
        s = self.samples
        if len(s) == 0:
            return
        e = s[:, 0].astype(np.int64)
        cuts = np.flatnonzero(np.diff(e) != 0) + 1
        bounds = [0, *cuts.tolist(), len(e)]
        extra = {c: self.columns.index(c) for c in self.channels}
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            yield ExperimentData(int(e[a]), s[a:b, 1].astype(np.int64), s[a:b, 2],
                                 s[a:b, 3], s[a:b, 4],
                                 **{c: s[a:b, j] for c, j in extra.items()})


def read_samples(path: str | Path) -> np.ndarray:
    """``samples.csv`` as an (n, columns) float array; a torn last line (a crash) is
    ignored. The first five columns are always ``experiment, k, t, u, y``
    (:func:`read_samples_columns` also names the others).

    Raises
    ------
    SessionError
        As :func:`read_samples_columns`.
    """
    return read_samples_columns(path)[1]


def read_samples_columns(path: str | Path) -> tuple[tuple[str, ...], np.ndarray]:
    """The column names of ``samples.csv`` and its samples as an (n, columns) float array.

    A torn last line (a crash) is ignored, and so is a file a crash left empty (no
    samples). Only a regular file is read, in chunks, and no line may be longer than
    :data:`MAX_SAMPLES_LINE` bytes. The header is ``experiment,k,t,u,y`` followed by
    ``i``, ``r`` or both (:func:`samples_header`).

    Raises
    ------
    SessionError
        Missing, not a regular file, a line too long, a wrong header or a value that is not
        a number; one line naming the file.
    """
    from io import BytesIO

    path = Path(path)
    try:
        f = safefile.open_regular(path)
    except FileNotFoundError:
        raise SessionError(f"{path} not found; the session has no samples") from None
    except OSError as e:
        raise SessionError(str(e)) from None
    parts: list[np.ndarray] = []
    columns: tuple[str, ...] = SAMPLES_COLUMNS
    expected = " or ".join(repr(h) for h in _HEADERS)
    with f:
        rest, line_no, carry, header = b"", 1, 0, None
        while True:
            try:
                chunk = f.read(_CHUNK)
            except OSError as e:
                raise SessionError(f"cannot read {path}: {e.strerror or e}") from None
            if not chunk:
                break
            try:
                carry = safefile.check_line_lengths(chunk, MAX_SAMPLES_LINE, line_no, path,
                                                    carry)
            except OSError as e:
                raise SessionError(str(e)) from None
            data = rest + chunk
            end = data.rfind(b"\n")
            if end < 0:
                rest = data
                continue
            body, rest = data[:end + 1], data[end + 1:]
            line_no += body.count(b"\n")
            if header is None:
                first = body.find(b"\n")
                header = body[:first].decode("utf-8", "replace").strip()
                if header not in _HEADERS:
                    raise SessionError(f"{path}: header is {header!r}, expected {expected}")
                columns = tuple(header.split(","))
                body = body[first + 1:]
            if not body.strip():
                continue
            try:
                arr = np.loadtxt(BytesIO(body), delimiter=",", dtype=float, ndmin=2)
            except ValueError as e:
                raise SessionError(f"{path}: not a motorid samples file: {e}") from None
            if arr.shape[1] != len(columns):
                raise SessionError(f"{path}: expected {len(columns)} columns "
                                   f"({','.join(columns)}), got {arr.shape[1]}")
            parts.append(arr)
    if header is None:
        if not rest:  # a crash between creating the file and writing its header
            return columns, np.empty((0, len(columns)))
        raise SessionError(f"{path}: header is {rest[:40].decode('utf-8', 'replace')!r}, "
                           f"expected {expected}")
    return columns, (np.concatenate(parts) if parts else np.empty((0, len(columns))))


def _writer_alive(folder: Path, meta: dict[str, Any]) -> bool | None:
    """``True`` while a process holds the session's lock, ``False`` when none does, ``None``
    when it cannot be told from here (another host, no lock taken, no ``flock``)."""
    writer = meta.get("writer") or {}
    if writer and writer.get("lock") != "flock":
        return None
    if writer.get("host") not in (None, socket.gethostname()) or fcntl is None:
        return None
    try:
        f = safefile.open_regular(folder / "samples.csv")
    except FileNotFoundError:
        return False
    except OSError as e:
        raise SessionError(str(e)) from None
    with f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        except OSError:
            return None
        fcntl.flock(f.fileno(), fcntl.LOCK_UN)
    return False


def recount(meta: dict[str, Any], samples: np.ndarray) -> dict[str, Any]:
    """Counts of a session from its samples: ``{"samples": …, "gaps": …}`` as
    ``session.json`` holds them.

    An experiment that is not the last one recorded and ends short lost its tail (one gap);
    the last one may simply have been cut off, and its tail is not counted.
    """
    planned = dict(meta.get("samples") or {})
    n_exp = planned.get("experiments_planned")
    per_exp = (planned["planned"] // n_exp if n_exp and planned.get("planned") is not None
               else None)
    gaps_per: list[int] = []
    missing = complete = 0
    if len(samples):
        e = samples[:, 0].astype(np.int64)
        cuts = np.flatnonzero(np.diff(e) != 0) + 1
        bounds = [0, *cuts.tolist(), len(e)]
        for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
            k = samples[a:b, 1].astype(np.int64)
            jumps = np.diff(np.r_[-1, k]) - 1
            g = int(np.count_nonzero(jumps > 0))
            m = int(jumps[jumps > 0].sum())
            last = i == len(bounds) - 2
            if per_exp is not None and not last and k[-1] + 1 < per_exp:
                g += 1
                m += per_exp - int(k[-1]) - 1
            if per_exp is not None and g == 0 and len(k) == per_exp:
                complete += 1
            gaps_per.append(g)
            missing += m
    planned["received"] = int(len(samples))
    planned["experiments_complete"] = complete
    gaps = dict(meta.get("gaps") or {})
    gaps.update(total=sum(gaps_per), missing_samples=missing, per_experiment=gaps_per)
    gaps.setdefault("duplicate_samples", 0)
    return {"samples": planned, "gaps": gaps}


def _crashed_meta(folder: Path, meta: dict[str, Any], samples: np.ndarray) -> dict[str, Any]:
    out = dict(meta)
    out.update(recount(meta, samples))
    writer = meta.get("writer") or {}
    who = (f"the recording process (PID {writer['pid']} on {writer.get('host') or '?'})"
           if writer.get("pid") else "the recording process")
    out["status"] = "crashed"
    out["error"] = (f"{who} is no longer running and did not close the session (killed or "
                    "crashed); the counts were recounted from samples.csv")
    try:
        out["end"] = _iso(os.stat(folder / "samples.csv").st_mtime)
    except OSError:
        pass
    return out


def _observed(folder: Path, meta: dict[str, Any],
              samples: np.ndarray | None = None) -> tuple[dict[str, Any], bool]:
    """The record as a reader should take it: a ``running`` one with no writer left is
    ``crashed``."""
    if meta.get("status") != "running" or _writer_alive(folder, meta) is not False:
        return meta, False
    meta = read_meta(folder)  # the writer may have ended between the two looks
    if meta.get("status") != "running":
        return meta, False
    if samples is None:
        samples = read_samples(folder / "samples.csv")
    return _crashed_meta(folder, meta, samples), True


def observed_meta(folder: str | Path) -> tuple[dict[str, Any], bool]:
    """The checked ``session.json`` of ``folder`` as a reader should take it, and whether the
    session crashed (``running`` with no writer left: then the counts are recounted).

    Raises
    ------
    SessionError
        ``session.json`` or ``samples.csv`` cannot be read or is malformed.
    """
    folder = Path(folder)
    return _observed(folder, read_meta(folder))


SESSION_FILES = ("session.json", "samples.csv", "models.json", "models.mat", "report.md",
                 "recording.rrd")
"""The files motorid writes in a session folder (besides the report's ``*.png``)."""


def refuse_links(folder: str | Path) -> None:
    """Refuse a session folder in which a file motorid writes is a symbolic link.

    Raises
    ------
    motorid.safefile.FileRefusedError
        The first such link, named.
    """
    folder = Path(folder)
    for path in [*(folder / n for n in SESSION_FILES), *sorted(folder.glob("*.png"))]:
        if path.is_symlink():
            safefile.check_target(path)


def load_session(folder: str | Path,
                 time_range: tuple[float | None, float | None] | None = None) -> SessionData:
    """Read a session folder (``session.json``, ``samples.csv``, ``models.json`` if any).

    A monitoring session (``motorid monitor``) keeps its samples in rotating chunks; of
    those only the ones in ``time_range`` (device seconds, either end open) are read.

    A ``models.json`` that cannot be read does not stop the load: ``models`` is then
    ``None`` and ``models_error`` says why.

    Raises
    ------
    SessionError
        Not a session folder, or ``session.json`` / ``samples.csv`` is unreadable or
        malformed (one line naming the file and the key).
    """
    folder = Path(folder)
    meta = read_meta(folder)
    if meta.get("kind") == "monitor":  # a monitoring session keeps its samples in chunks
        from motorid.monitor.record import read_chunks

        samples = read_chunks(folder, meta, *(time_range or (None, None)))
        columns = SAMPLES_COLUMNS
    else:
        columns, samples = read_samples_columns(folder / "samples.csv")
    meta, crashed = _observed(folder, meta, samples)
    models, models_error = None, None
    if os.path.lexists(folder / "models.json"):
        try:
            models = read_json(folder / "models.json", MAX_MODELS_BYTES)
        except (OSError, SessionError) as e:
            models_error = str(e)
    return SessionData(folder, meta, samples, models, crashed=crashed,
                       models_error=models_error, columns=columns)


def repair_session(data: SessionData) -> str | None:
    """Write the ``crashed`` record of a session whose writer died; rewrite its recording
    with the footer it lost. Returns one line saying what was repaired, or ``None``.

    Raises
    ------
    SessionError
        ``session.json`` cannot be written (the folder is read-only, a link …).
    """
    if not data.crashed:
        return None
    meta = dict(data.meta)
    meta["repaired"] = _now()
    try:
        write_json_atomic(data.path / "session.json", meta)
    except OSError as e:
        raise SessionError(f"cannot repair {data.path / 'session.json'}: {e}") from None
    data.meta = meta
    n = meta["samples"]["received"]
    line = (f"session {data.path} marked crashed: its recording process is gone; "
            f"{n} samples recounted from samples.csv")
    note = repair_recording_of(data.path)
    return line + (f"; {note}" if note else "")


def repair_recording_of(folder: Path) -> str | None:
    """Give a crashed session's ``recording.rrd`` its footer back; what was done, if
    anything (a failure is said, not raised: the samples are in ``samples.csv``)."""
    from motorid.recording import RecordingError, repair_recording

    rrd = Path(folder) / "recording.rrd"
    if not os.path.lexists(rrd):
        return None
    try:
        return "recording.rrd rewritten with its footer" if repair_recording(rrd) else None
    except (OSError, RecordingError) as e:
        return f"recording.rrd left as it is ({e})"


def list_sessions(out: str | Path) -> list[dict[str, Any]]:
    """``session.json`` of every session under ``out`` (in name order), with its ``path``.

    A session whose writer is gone is listed as ``crashed`` with its counts recounted; one
    whose ``session.json`` cannot be read or is malformed is listed with status ``bad`` and
    the reason in ``error`` (the others are listed as usual).
    """
    out = Path(out)
    rows: list[dict[str, Any]] = []
    if not out.is_dir():
        return rows
    for sub in sorted(out.iterdir()):
        if not os.path.lexists(sub / "session.json"):
            continue
        try:
            meta, _ = _observed(sub, read_meta(sub))
            meta = dict(meta)
        except SessionError as e:
            meta = {"status": "bad", "id": sub.name, "error": str(e)}
        meta["path"] = str(sub)
        rows.append(meta)
    return rows
