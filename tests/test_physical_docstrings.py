"""The examples in the physical model's docstrings run and print what they say."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = ["motorid.ident.physical.estimate", "motorid.ident.physical.structure",
           "motorid.datasheet", "motorid.datasets"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0, f"{name} has no docstring examples to run"
    assert result.failed == 0


def test_the_python_example_of_the_identification_docs_runs_as_printed():
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "identification.md").read_text(
        encoding="utf-8")
    section = text[text.index("## The physical model"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    scope: dict = {}
    exec(compile(code, "docs/identification.md (the physical model)", "exec"), scope)
    m = scope["m"]
    assert m["R"].status == "known" and m["L"].status == "estimated"
    assert {"K", "J", "b", "Fc"} <= set(m.undetermined)   # what the docs' table says of R alone
