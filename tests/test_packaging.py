"""What `pip install .` (not editable) puts in the wheel: every package of the source tree."""

from __future__ import annotations

import tomllib
from conftest import REPO


def test_every_package_of_the_tree_is_listed_for_the_wheel():
    # setuptools takes the explicit list in pyproject.toml: a package missing from it is
    # missing from a regular install, and `motorid` then fails on its first import
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    tree = {".".join(p.parent.relative_to(REPO).parts)
            for p in (REPO / "motorid").rglob("__init__.py")}
    assert tree <= listed, f"not in pyproject.toml's packages: {sorted(tree - listed)}"
    assert "motorid.configs" in listed  # the shipped configs (package-dir configs/)
