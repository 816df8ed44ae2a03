"""The examples in the docstrings run and print what they say."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = ["motorid.ident.experiment", "motorid.ident.estimate", "motorid.ident.rls",
           "motorid.ident.crb", "motorid.ident.study", "motorid.motor", "motorid.rig",
           "motorid.sink", "motorid.transport.deadline", "motorid.protocol.frames",
           "motorid.emulator.can_node", "motorid.interrupts",
           "motorid.control.quantities"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0, f"{name} has no docstring examples to run"
    assert result.failed == 0
