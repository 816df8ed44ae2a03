"""Session folders: create, append samples crash-safely, finalise, load (never executes code).

:class:`SessionWriter` is the runner's sink that keeps the record of a run on disk.

Layout (one folder per run, ``<out>/<YYYYmmdd-HHMMSS>-<transport>/``)::

    session.json    status (running | complete | aborted), config snapshot, transport and
                    device info, calibration, versions, start/end, sample and gap counts,
                    the true model of a simulated device (null for hardware)
    samples.csv     experiment,k,t,u,y — appended and flushed after every block
    models.json     fitted models (written by :func:`write_models`)
    recording.rrd   the Rerun recording (motorid.viz)
    report.md       the report, with PNG plots beside it (motorid.report)

``session.json`` is replaced atomically (written to a temporary file, then renamed), so a
reader never sees half a file. ``samples.csv`` is the record of truth: after a crash, every
complete line is a sample, and :func:`load_session` ignores a torn last line.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from motorid.sink import ExperimentRecord, LiveEstimate, RunContext, SinkBase, contiguous_pieces
from motorid.transport.base import ExperimentStats, SampleBlock

__all__ = [
    "SessionError",
    "SessionWriter",
    "SessionData",
    "ExperimentData",
    "load_session",
    "list_sessions",
    "write_json_atomic",
    "write_models",
    "update_summary",
    "versions",
    "SAMPLES_HEADER",
]

SAMPLES_HEADER = "experiment,k,t,u,y"
SESSION_FORMAT = 1
_UPDATE_SECONDS = 1.0


class SessionError(RuntimeError):
    """A session folder cannot be created, written or read; the message says which and why."""


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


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


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as JSON to ``path`` through a temporary file and a rename."""
    tmp = path.with_name(f".{path.name}.tmp")
    text = json.dumps(data, indent=1, allow_nan=True, default=_json_default)
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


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
            "error": None,
            "summary": None,
            "true_model": None,
        }
        self._csv = open(self.path / "samples.csv", "w", encoding="utf-8", newline="\n")
        self._csv.write(SAMPLES_HEADER + "\n")
        self._csv.flush()
        self._last_update = 0.0
        self._write_meta()

    # -- writing ---------------------------------------------------------------------------
    def _write_meta(self) -> None:
        try:
            write_json_atomic(self.path / "session.json", self.meta)
        except OSError as e:
            raise SessionError(f"cannot write {self.path / 'session.json'}: {e}") from None
        self._last_update = time.monotonic()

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
        self.meta["calibration"] = cal
        self.meta["samples"]["planned"] = ex.experiments * ex.samples
        self.meta["samples"]["experiments_planned"] = ex.experiments
        if ctx.true_model is not None:
            self.meta["true_model"] = ctx.true_model.to_dict()
        self._write_meta()

    def block(self, block: SampleBlock) -> None:
        """Append one block to ``samples.csv`` and flush it to the operating system."""
        e = block.experiment_id
        ks = range(block.k0, block.k0 + len(block))
        lines = [f"{e},{k},{t!r},{u!r},{y!r}\n"
                 for k, t, u, y in zip(ks, block.t.tolist(), block.u.tolist(),
                                       block.y.tolist(), strict=True)]
        try:
            self._csv.write("".join(lines))
            self._csv.flush()
        except OSError as e_:
            raise SessionError(f"cannot append to {self.path / 'samples.csv'}: {e_}") from None
        self.meta["samples"]["received"] += len(block)

    def experiment_end(self, record: ExperimentRecord, live: LiveEstimate) -> None:
        """Count one finished experiment's samples and gaps."""
        if record.stats is not None:
            self._count(record.stats)
        if time.monotonic() - self._last_update >= _UPDATE_SECONDS:
            self._write_meta()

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
        if not self._csv.closed:
            try:
                self._csv.flush()
                os.fsync(self._csv.fileno())
            except OSError:
                pass
            self._csv.close()
        self.meta["status"] = status
        self.meta["end"] = _now()
        self.meta["error"] = error
        if summary is not None:
            self.meta["summary"] = summary
        self._write_meta()



def update_summary(folder: str | Path, meta: dict[str, Any], summary: dict[str, Any]) -> None:
    """Replace a saved session's headline results (after a re-fit) in its ``session.json``."""
    meta = dict(meta)
    meta["summary"] = summary
    write_json_atomic(Path(folder) / "session.json", meta)


# -- reading -----------------------------------------------------------------------------



@dataclass
class ExperimentData:
    """The samples of one experiment, and its contiguous pieces (split at gaps in k)."""

    experiment_id: int
    k: np.ndarray
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray

    def pieces(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """``(k, t, u, y)`` of each run of consecutive sample indices."""
        return contiguous_pieces(self.k, self.t, self.u, self.y)

    @property
    def gaps(self) -> int:
        """Places inside the received samples where sample indices jump."""
        return int(np.count_nonzero(np.diff(self.k) != 1)) if len(self.k) > 1 else 0


@dataclass
class SessionData:
    """A session read back from its folder: JSON and CSV only, no code is run."""

    path: Path
    meta: dict[str, Any]
    samples: np.ndarray = field(repr=False)
    models: dict[str, Any] | None = None

    @property
    def status(self) -> str:
        """``running``, ``complete`` or ``aborted``."""
        return str(self.meta.get("status", "unknown"))

    @property
    def sample_period(self) -> float:
        """Sample period of the session's experiments, s."""
        cal = self.meta.get("calibration") or {}
        if cal.get("sample_period"):
            return float(cal["sample_period"])
        return float(self.meta["config"]["experiment"]["sample_period"])

    def experiments(self) -> Iterator[ExperimentData]:
        """The experiments in the order they were recorded."""
        s = self.samples
        if len(s) == 0:
            return
        e = s[:, 0].astype(np.int64)
        cuts = np.flatnonzero(np.diff(e) != 0) + 1
        bounds = [0, *cuts.tolist(), len(e)]
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            yield ExperimentData(int(e[a]), s[a:b, 1].astype(np.int64), s[a:b, 2],
                                 s[a:b, 3], s[a:b, 4])


def read_samples(path: str | Path) -> np.ndarray:
    """``samples.csv`` as an (n, 5) float array; a torn last line (a crash) is ignored."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise SessionError(f"cannot read {path}: {e.strerror or e}") from None
    end = raw.rfind(b"\n")
    body = raw[: end + 1] if end >= 0 else b""
    first = body.find(b"\n")
    header = body[:first].decode("utf-8", "replace").strip() if first >= 0 else ""
    if header != SAMPLES_HEADER:
        raise SessionError(f"{path}: header is {header!r}, expected {SAMPLES_HEADER!r}")
    data = body[first + 1:]
    if not data.strip():
        return np.empty((0, 5))
    from io import BytesIO

    try:
        arr = np.loadtxt(BytesIO(data), delimiter=",", dtype=float, ndmin=2)
    except ValueError as e:
        raise SessionError(f"{path}: not a motorid samples file: {e}") from None
    if arr.shape[1] != 5:
        raise SessionError(f"{path}: expected 5 columns ({SAMPLES_HEADER}), got {arr.shape[1]}")
    return arr


def load_session(folder: str | Path) -> SessionData:
    """Read a session folder (``session.json``, ``samples.csv``, ``models.json`` if any).

    Raises
    ------
    SessionError
        Not a session folder, or a file is unreadable.
    """
    folder = Path(folder)
    meta_path = folder / "session.json"
    if not meta_path.is_file():
        raise SessionError(f"{str(folder)!r} is not a motorid session (no session.json); "
                           "pass a folder made by `motorid run`, e.g. sessions/<id>")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise SessionError(f"cannot read {meta_path}: {e}") from None
    samples = read_samples(folder / "samples.csv")
    models = None
    if (folder / "models.json").is_file():
        try:
            models = json.loads((folder / "models.json").read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise SessionError(f"cannot read {folder / 'models.json'}: {e}") from None
    return SessionData(folder, meta, samples, models)


def list_sessions(out: str | Path) -> list[dict[str, Any]]:
    """``session.json`` of every session under ``out`` (newest last), with its ``path``."""
    out = Path(out)
    rows = []
    if not out.is_dir():
        return rows
    for sub in sorted(out.iterdir()):
        meta_path = sub / "session.json"
        if not meta_path.is_file():
            continue
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            meta = {"status": "unreadable", "id": sub.name}
        meta["path"] = str(sub)
        rows.append(meta)
    return rows
