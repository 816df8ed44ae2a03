"""A session's recording: its parts, the ones a time range needs, and their repair.

A study's session (``motorid run``) has one ``recording.rrd``; a monitoring session
(``motorid monitor``) has one part per sample chunk, ``chunks/recording-000000.rrd`` …,
all of one recording id (the viewer merges them), part ``i`` covering the device times
of ``chunks/samples-00000i.csv`` (:func:`session_parts`, :func:`parts_in_range`).

A recording that lost its footer (its writer was killed) is checked and rewritten here.
Rerun writes an ``.rrd`` as a stream of chunks and closes it with a footer (a manifest of
what the file holds) when the recording is disconnected. A process killed in mid-run leaves
every chunk it sent but no footer: ``rerun rrd verify`` fails, ``RrdReader.store()`` refuses
it and readers warn. :func:`repair_recording` rewrites such a file with ``rerun rrd
optimize``, which keeps every chunk (the data and the blueprint) and writes the footer, by
a temporary file in the same folder and a rename (:func:`motorid.safefile.replacing`).
``motorid fit`` and ``motorid view`` call it for a crashed session.
"""

from __future__ import annotations

import math
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from motorid import safefile

__all__ = ["RecordingError", "RecordingPart", "has_footer", "repair_recording", "FOOTER_MAGIC",
           "PARTS_FOLDER", "part_name", "session_parts", "parts_in_range"]

PARTS_FOLDER = "chunks"
"""The folder of a monitoring session that holds its recording's parts (beside the
sample chunks)."""

FOOTER_MAGIC = b"RRF2FOOT"
"""The last 12 bytes of a closed ``.rrd`` are this tag and a 4-byte version (Rerun 0.41)."""


class RecordingError(RuntimeError):
    """A recording cannot be checked or rewritten; the message says why."""


def has_footer(path: str | Path) -> bool:
    """Whether ``path`` ends with Rerun's footer (the file was closed by its writer)."""
    with safefile.open_regular(path) as f:
        size = os.fstat(f.fileno()).st_size
        if size < 12:
            return False
        f.seek(size - 12)
        return f.read(12)[:8] == FOOTER_MAGIC


def repair_recording(path: str | Path, timeout: float = 600.0) -> bool:
    """Rewrite ``path`` with its footer if it has none; ``True`` if it was rewritten.

    Raises
    ------
    RecordingError
        ``rerun rrd optimize`` failed or produced no footer (the file is left as it was).
    motorid.safefile.FileRefusedError
        The file is a link or not a regular file, or its folder is not writable.
    """
    from motorid.viz import rerun_executable

    path = Path(path)
    if has_footer(path):
        return False
    with safefile.replacing(path) as tmp:
        try:
            r = subprocess.run([*rerun_executable(), "rrd", "optimize", str(path), "-o",
                                str(tmp)], stdin=subprocess.DEVNULL, capture_output=True,
                               text=True, timeout=timeout)
        except (OSError, subprocess.TimeoutExpired) as e:
            raise RecordingError(f"{path}: `rerun rrd optimize` could not run: {e}") from None
        if r.returncode != 0 or not has_footer(tmp):
            lines = [ln for ln in (r.stderr or "").splitlines() if ln.strip()]
            raise RecordingError(f"{path} cannot be repaired: "
                                 f"{lines[-1] if lines else f'exit {r.returncode}'}")
    return True


def part_name(index: int) -> str:
    """The file name of a monitoring session's ``index``-th recording part."""
    return f"recording-{index:06d}.rrd"


@dataclass(frozen=True)
class RecordingPart:
    """One ``.rrd`` of a session's recording and the device times it covers.

    Attributes
    ----------
    path : Path
    t0, t1 : float
        Device seconds from which it holds what was logged, and up to which (the next
        part's start; ``inf`` for the last part: everything after its start is in it).
    """

    path: Path
    t0: float
    t1: float


def session_parts(folder: str | Path, meta: dict[str, Any],
                  span: tuple[float, float] | None = None) -> list[RecordingPart]:
    """The parts of a session's recording, in time order.

    Parameters
    ----------
    folder : path
        The session folder.
    meta : dict
        Its ``session.json``: a monitoring session's chunk list gives each part's times.
    span : (float, float), optional
        Device seconds of a study's first and last sample (its one ``recording.rrd``).

    Returns
    -------
    list of RecordingPart
        Empty when the session has no recording; a last part still empty is left out.
    """
    folder = Path(folder)
    found = sorted((folder / PARTS_FOLDER).glob("recording-" + "[0-9]" * 6 + ".rrd"))
    # a part made but not yet written to (its writer killed between the two) holds nothing
    while found and found[-1].stat().st_size == 0:
        found.pop()
    if not found:
        rrd = folder / "recording.rrd"
        if not os.path.lexists(rrd):
            return []
        lo, hi = span if span is not None else (-math.inf, math.inf)
        return [RecordingPart(rrd, lo, hi)]
    chunks = (meta.get("monitor") or {}).get("chunks") or []
    parts = []
    for i, path in enumerate(found):
        if i < len(chunks):
            t0 = float(chunks[i]["t0"])
            t1 = float(chunks[i + 1]["t0"]) if i + 1 < len(chunks) else math.inf
        else:  # opened after session.json was last written
            t0 = float(chunks[-1]["t0"]) if chunks else -math.inf
            t1 = math.inf
        parts.append(RecordingPart(path, t0, t1))
    return parts


def parts_in_range(parts: list[RecordingPart], t_from: float,
                   t_to: float) -> list[RecordingPart]:
    """The parts that hold anything of ``[t_from, t_to]`` (device seconds; a part holds
    ``[t0, t1)``)."""
    return [p for p in parts if p.t0 <= t_to and p.t1 > t_from]
