"""Write one benchmark's results into its own section of ``docs/performance.md``.

Each benchmark script owns the text between ``<!-- BEGIN name -->`` and
``<!-- END name -->``; other sections are left as they are.
"""

from __future__ import annotations

import platform
import re
from datetime import datetime, timezone
from pathlib import Path

PERFORMANCE_MD = Path(__file__).resolve().parent.parent / "docs" / "performance.md"
_HEADER = (
    "# motorid performance\n\n"
    "Every figure here is printed by a script in `benchmarks/`, which measures the compared\n"
    "variants side by side in one run and rewrites its own section below.\n"
)


def machine_line() -> str:
    """One line naming the machine and the time of the measurement."""
    import os

    now = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return (f"_Measured {now} on {platform.machine()}, {os.cpu_count()} cores, "
            f"Python {platform.python_version()}._")


def update_section(name: str, title: str, body: str, path: Path = PERFORMANCE_MD) -> None:
    """Replace (or append) the section ``name`` of ``docs/performance.md``.

    Parameters
    ----------
    name : str
        Marker name, for example ``"ident"``.
    title : str
        Heading of the section (without ``##``).
    body : str
        Markdown under the heading.
    """
    text = path.read_text() if path.exists() else _HEADER
    block = (f"<!-- BEGIN {name} -->\n## {title}\n\n{machine_line()}\n\n{body.strip()}\n"
             f"<!-- END {name} -->")
    pattern = re.compile(rf"<!-- BEGIN {re.escape(name)} -->.*?<!-- END {re.escape(name)} -->",
                         re.S)
    if pattern.search(text):
        text = pattern.sub(lambda _: block, text)
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
