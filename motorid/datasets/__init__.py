"""Measured data shipped with motorid (compressed CSV inside the package, with provenance).

- ``emps``: the EMPS benchmark (a DC motor on a ball screw, 1 kHz, 24,841 samples), the
  estimation set ``DATA_EMPS.csv.gz``; ``emps-pulses``: its validation set with force pulses.
  See ``motorid/datasets/emps/README.md`` for the columns, provenance and licence.

:func:`resolve_csv` lets ``motorid fit --csv`` take a file path, a shipped dataset name or a
shipped file's name; :func:`read_dataset` reads a shipped one as named columns.
"""

from __future__ import annotations

import gzip
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

__all__ = ["Dataset", "DATASETS", "EMPS_GTAU", "shipped_datasets", "resolve_csv",
           "read_dataset", "open_text", "header_comment", "input_gain_from_header",
           "read_gzip_lines"]

EMPS_GTAU = 35.15065188248547
"""EMPS: motor force per volt of ``vir`` (N/V), from the files' header comment."""


@dataclass(frozen=True)
class Dataset:
    """A shipped data file."""

    name: str
    file: str
    description: str


DATASETS = {
    "emps": Dataset("emps", "emps/DATA_EMPS.csv.gz",
                    "EMPS estimation set: t, vir (V), qm (m), qg (m); force = 35.15 N/V · vir"),
    "emps-pulses": Dataset("emps-pulses", "emps/DATA_EMPS_PULSES.csv.gz",
                           "EMPS validation set (force pulses added): t, vir, qm, qg, pulses_N"),
}
"""Shipped datasets by name."""


def _path(ds: Dataset) -> Path:
    return Path(str(resources.files("motorid.datasets").joinpath(ds.file)))


def shipped_datasets() -> dict[str, Path]:
    """The shipped datasets' names and installed paths."""
    return {name: _path(ds) for name, ds in DATASETS.items()}


def resolve_csv(name_or_path: str) -> str:
    """A CSV path for ``motorid fit --csv``: an existing file as given; else a shipped
    dataset by its name (``emps``, ``emps-pulses``) or its file name (``DATA_EMPS.csv``,
    ``DATA_EMPS_PULSES.csv.gz``, any case).

    A name that matches nothing is returned unchanged (the reader then reports it missing).
    """
    if Path(name_or_path).exists():
        return name_or_path
    key = name_or_path.strip().lower()
    if key in DATASETS:
        return str(_path(DATASETS[key]))
    base = Path(key).name
    for ds in DATASETS.values():
        shipped = Path(ds.file).name.lower()
        if base in (shipped, shipped[:-3]):
            return str(_path(ds))
    return name_or_path


def open_text(path: str | Path):
    """Open a text file for reading, gzip-compressed when its name ends in ``.gz``."""
    path = str(path)
    if path.endswith(".gz"):
        return gzip.open(path, "rt", encoding="utf-8", newline="")
    return open(path, encoding="utf-8", newline="")


def read_gzip_lines(path: str | Path, max_line: int, limit: int = 1 << 30) -> list[str]:
    """The lines of a gzip-compressed UTF-8 text file (line ends kept), read as
    :func:`motorid.safefile.read_text_lines` reads a plain one: a regular file only, no line
    longer than ``max_line`` bytes; at most ``limit`` bytes decompressed.

    Raises
    ------
    FileNotFoundError, OSError
        No such file, not a regular file, a line too long, too large decompressed, not gzip.
    EOFError, UnicodeDecodeError
        A truncated file, or one that is not UTF-8.
    """
    from motorid.safefile import check_line_lengths, open_regular

    with open_regular(path) as raw, gzip.GzipFile(fileobj=raw) as gz:
        data = gz.read(limit + 1)
    if len(data) > limit:
        raise OSError(f"{path}: decompresses to more than {limit} bytes; refusing to read it")
    check_line_lengths(data, max_line, 1, path, 0)
    return data.decode("utf-8").splitlines(keepends=True)


def header_comment(path: str | Path) -> str:
    """The leading ``#`` comment lines of a CSV file, joined."""
    out = []
    with open_text(path) as fh:
        for line in fh:
            if not line.lstrip().startswith("#"):
                break
            out.append(line.lstrip()[1:].strip())
    return " ".join(out)


def read_dataset(name: str) -> dict[str, np.ndarray]:
    """A shipped dataset as columns by name (float arrays).

    Examples
    --------
    >>> d = read_dataset("emps")
    >>> len(d["t"]), sorted(d)
    (24841, ['qg', 'qm', 't', 'vir'])
    """
    if name not in DATASETS:
        raise ValueError(f"no shipped dataset {name!r}; there are {', '.join(DATASETS)}")
    path = _path(DATASETS[name])
    with open_text(path) as fh:
        lines = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    header = [h.strip() for h in lines[0].split(",")]
    values = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    return {h: values[:, j] for j, h in enumerate(header)}


def input_gain_from_header(path: str | Path) -> float | None:
    """The EMPS-style ``gtau=…`` of a file's header comment (force per input unit), if any."""
    m = re.search(r"gtau\s*=\s*([0-9.eE+-]+)", header_comment(path))
    return float(m.group(1)) if m else None
