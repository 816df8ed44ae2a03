"""A monitoring session on disk: it grows as it runs, in rotating chunks.

The folder is a motorid session (``session.json`` of the same format, so ``motorid
sessions``, ``fit`` and ``view`` read it) with::

    chunks/samples-000000.csv   samples.csv's columns (with ``i``, the current, when the
                                device measures it), one file per CHUNK_SECONDS of device time
    events.jsonl                one JSON object a line: alarms, gaps, "cannot tell", the end
    estimates.csv               one row per window: t, θ, σ, d², its threshold, CUSUM, h,
                                and R, L, K, J, b, Fc, u_dz with their σ (nan without
                                a current channel)
    recording.rrd               the Rerun trends (written by motorid.monitor.viz)

Every row is flushed to the operating system as its block arrives, so a reader sees the
session while it grows and a crash loses nothing that was written; a chunk is closed (and
synced) before the next one opens. ``session.json`` is rewritten at most every few seconds
with the counts; ``samples.csv`` holds only its header, and the writer's ``flock`` on it
while it writes (a reader tells a live session from a crashed one by it, as for ``motorid
run``'s sessions).
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from motorid import interrupts, safefile
from motorid.monitor.physical import PHYSICAL_NAMES
from motorid.session import (
    SAMPLES_HEADER,
    SessionError,
    SessionWriter,
    samples_header,
    write_json_atomic,
)

__all__ = ["MonitorSession", "CHUNK_SECONDS", "CHUNKS_FOLDER", "read_chunks"]

CHUNK_SECONDS = 600.0
"""Device seconds per sample chunk (ten minutes: 600,000 rows at 1 kHz, about 30 MB)."""

CHUNKS_FOLDER = "chunks"
META_INTERVAL = 2.0


class MonitorSession:
    """Writes a monitoring session folder.

    Parameters
    ----------
    out : path
        Parent folder of session folders.
    transport_name : str
    config : dict
        The config snapshot.
    command : list of str
    chunk_seconds : float
        Device seconds per chunk.

    Raises
    ------
    SessionError
        The folder cannot be created or written.
    """

    def __init__(self, out: str | Path, transport_name: str, config: dict[str, Any],
                 command: list[str], chunk_seconds: float = CHUNK_SECONDS) -> None:
        # the folder, its name, session.json's layout and the writer's lock (an flock on
        # samples.csv, which keeps only its header here) are those of a study's session
        self._base = SessionWriter(out, f"{transport_name}-monitor", config, command)
        self.path = self._base.path
        self.meta = self._base.meta
        self.meta.update({"kind": "monitor",
                          "monitor": {"chunks": [], "chunk_seconds": chunk_seconds,
                                      "alarms": 0, "baseline": None, "settings": None}})
        self.meta["transport"]["name"] = transport_name
        self.chunk_seconds = float(chunk_seconds)
        (self.path / CHUNKS_FOLDER).mkdir()
        self._events = os.fdopen(safefile.create_new(self.path / "events.jsonl"), "w",
                                 encoding="utf-8", newline="\n")
        self._estimates = os.fdopen(safefile.create_new(self.path / "estimates.csv"), "w",
                                    encoding="utf-8", newline="\n")
        self._estimates_header = False
        self._chunk: Any = None
        self._chunk_index = -1
        self._chunk_end = -math.inf
        self._chunk_current = False
        self._last_meta = 0.0
        self._write_meta()

    # -- writing --------------------------------------------------------------------------
    def _write_meta(self, durable: bool = False) -> None:
        try:
            write_json_atomic(self.path / "session.json", self.meta, durable=durable)
        except OSError as e:
            raise SessionError(f"cannot write {self.path / 'session.json'}: {e}") from None
        self._last_meta = time.monotonic()

    def start(self, info: Any, calibration: dict[str, Any], baseline: dict[str, Any],
              settings: dict[str, Any], true_model: Any = None) -> None:
        """Record the device, its calibration, the baseline and the settings."""
        self.meta["start"] = self.meta["created"]
        self.meta["transport"]["device"] = info.to_dict()
        self.meta["calibration"] = calibration
        self.meta["monitor"]["baseline"] = baseline
        self.meta["monitor"]["settings"] = settings
        if true_model is not None:
            self.meta["true_model"] = true_model.to_dict()
        self._write_meta()

    def _rotate(self, t: float, current: bool) -> None:
        if self._chunk is not None:
            self._chunk.flush()
            os.fsync(self._chunk.fileno())
            self._chunk.close()
        self._chunk_index += 1
        name = f"{CHUNKS_FOLDER}/samples-{self._chunk_index:06d}.csv"
        self._chunk = os.fdopen(safefile.create_new(self.path / name), "w",
                                encoding="utf-8", newline="\n")
        self._chunk_current = current
        self._chunk.write((samples_header(("i",)) if current else SAMPLES_HEADER) + "\n")
        self._chunk_end = t + self.chunk_seconds
        self.meta["monitor"]["chunks"].append({"file": name, "t0": t, "t1": None})

    def block(self, block: Any) -> None:
        """Append a block's samples (to as many chunks as it spans)."""
        e = block.experiment_id
        t = block.t
        start = 0
        n = len(block)
        with interrupts.deferred():
            try:
                while start < n:
                    if self._chunk is None or t[start] >= self._chunk_end:
                        self._rotate(float(t[start]), block.i is not None)
                    stop = start + int(np.searchsorted(t[start:], self._chunk_end))
                    stop = max(stop, start + 1)
                    ks = range(block.k0 + start, block.k0 + stop)
                    cols = [ks, t[start:stop].tolist(), block.u[start:stop].tolist(),
                            block.y[start:stop].tolist()]
                    if not self._chunk_current:
                        self._chunk.write("".join(
                            f"{e},{k},{tt!r},{u!r},{y!r}\n" for k, tt, u, y in zip(
                                *cols, strict=True)))
                    else:
                        i = (block.i[start:stop].tolist() if block.i is not None
                             else [math.nan] * (stop - start))
                        self._chunk.write("".join(
                            f"{e},{k},{tt!r},{u!r},{y!r},{c!r}\n" for k, tt, u, y, c in zip(
                                *cols, i, strict=True)))
                    self.meta["monitor"]["chunks"][-1]["t1"] = float(t[stop - 1])
                    start = stop
                self._chunk.flush()
            except OSError as err:
                raise SessionError(f"cannot append to {self.path / CHUNKS_FOLDER}: {err}"
                                   ) from None
            self.meta["samples"]["received"] += n
        if time.monotonic() - self._last_meta >= META_INTERVAL:
            self._write_meta()

    def event(self, event: dict[str, Any]) -> None:
        """Append one event to ``events.jsonl`` (flushed at once)."""
        if event.get("event") == "alarm":
            self.meta["monitor"]["alarms"] += 1
        self._events.write(json.dumps(event, allow_nan=False, default=float) + "\n")
        self._events.flush()

    def estimate(self, report: Any, names: list[str]) -> None:
        """Append one window's row to ``estimates.csv``: θ and σ, the tests, and the
        physical parameters and their σ (``nan`` without a current channel)."""
        if not self._estimates_header:
            self._estimates.write(",".join(["t", *names, *(f"std_{n}" for n in names),
                                            "excited", "d2", "d2_threshold", "cusum",
                                            "cusum_threshold", *PHYSICAL_NAMES,
                                            *(f"std_{n}" for n in PHYSICAL_NAMES)]) + "\n")
            self._estimates_header = True
        est = report.estimate
        phys = getattr(report, "physical", None)
        if phys is None:
            values = std = [math.nan] * len(PHYSICAL_NAMES)
        else:
            values, std = phys.values.tolist(), phys.std.tolist()
        cells = [report.t, *est.theta.tolist(), *est.std.tolist(), int(report.excited),
                 report.d2, report.d2_threshold, report.cusum, report.cusum_threshold,
                 *values, *std]
        self._estimates.write(",".join(repr(float(c)) for c in cells) + "\n")
        self._estimates.flush()

    def count(self, stats: Any) -> None:
        """The experiment's counts (gaps, link counters) into ``session.json``."""
        g = self.meta["gaps"]
        g["total"] += stats.gaps
        g["missing_samples"] += stats.missing_samples
        g["duplicate_samples"] += stats.duplicate_samples
        g["per_experiment"].append(stats.gaps)
        for key in ("overruns", "tx_dropped", "rx_overflows", "quadrature_errors",
                    "underruns"):
            value = getattr(stats, key, None)
            if value:
                self.meta["link"][key] = self.meta["link"].get(key, 0) + value

    def end(self, status: str, error: str | None = None,
            summary: dict[str, Any] | None = None) -> None:
        """Close every file and write the final ``session.json`` (once)."""
        if self.meta["status"] != "running":
            return
        with interrupts.deferred():
            for f in (self._chunk, self._events, self._estimates):
                if f is not None and not f.closed:
                    try:
                        f.flush()
                        os.fsync(f.fileno())
                    except OSError:
                        pass
                    f.close()
            self.meta["status"] = status
            self.meta["end"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
            self.meta["error"] = error
            if summary is not None:
                self.meta["summary"] = summary
            try:
                self._write_meta(durable=True)
            finally:
                self._base._release()


def read_chunks(folder: str | Path, meta: dict[str, Any], t_from: float | None = None,
                t_to: float | None = None) -> np.ndarray:
    """The samples of a monitoring session's chunks (n, 5), within ``[t_from, t_to]`` if
    given (seconds since the session's first sample); only the chunks that overlap the
    range are read."""
    from motorid.session import read_samples

    folder = Path(folder)
    chunks = sorted((folder / CHUNKS_FOLDER).glob("samples-*.csv"))
    listed = (meta.get("monitor") or {}).get("chunks") or []
    if listed and (t_from is not None or t_to is not None):
        t0 = float(listed[0]["t0"])
        t_from = None if t_from is None else t0 + t_from
        t_to = None if t_to is None else t0 + t_to
    elif t_from is not None or t_to is not None:
        first = read_samples(chunks[0]) if chunks else np.zeros((0, 5))
        t0 = float(first[0, 2]) if len(first) else 0.0
        t_from = None if t_from is None else t0 + t_from
        t_to = None if t_to is None else t0 + t_to
    parts = []
    for path in chunks:
        data = read_samples(path)
        if not len(data):
            continue
        if t_from is not None and data[-1, 2] < t_from:
            continue
        if t_to is not None and data[0, 2] > t_to:
            break
        keep = np.ones(len(data), bool)
        if t_from is not None:
            keep &= data[:, 2] >= t_from
        if t_to is not None:
            keep &= data[:, 2] <= t_to
        parts.append(data[keep])
    return np.concatenate(parts) if parts else np.zeros((0, 5))
