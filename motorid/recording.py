"""A ``recording.rrd`` that lost its footer (its writer was killed): check it, rewrite it.

Rerun writes an ``.rrd`` as a stream of chunks and closes it with a footer (a manifest of
what the file holds) when the recording is disconnected. A process killed in mid-run leaves
every chunk it sent but no footer: ``rerun rrd verify`` fails, ``RrdReader.store()`` refuses
it and readers warn. :func:`repair_recording` rewrites such a file with ``rerun rrd
optimize``, which keeps every chunk (the data and the blueprint) and writes the footer, by
a temporary file in the same folder and a rename (:func:`motorid.safefile.replacing`).
``motorid fit`` and ``motorid view`` call it for a crashed session.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from motorid import safefile

__all__ = ["RecordingError", "has_footer", "repair_recording", "FOOTER_MAGIC"]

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
