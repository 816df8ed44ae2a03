"""The examples in the identification docstrings run and print what they say."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = ["motorid.ident.experiment", "motorid.ident.estimate", "motorid.ident.rls",
           "motorid.ident.crb", "motorid.ident.study"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
