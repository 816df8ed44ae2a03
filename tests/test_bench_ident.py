"""The identification benchmark's options and wording (the measurements themselves are the
benchmark's, run by hand: ``python benchmarks/bench_ident.py``)."""

from __future__ import annotations

import sys

import pytest
from conftest import REPO

sys.path.insert(0, str(REPO / "benchmarks"))
bench_ident = pytest.importorskip("bench_ident")


@pytest.mark.parametrize("argv, writes", [
    ([], True),                                   # the full run rewrites the docs and figure
    (["--print-only"], False),
    (["--quick"], False),
    (["--section", "physical"], False),
    (["--section", "physical", "--print-only"], False),
    (["--print-only", "--figure"], True),
    (["--section", "physical", "--quick", "--figure"], True),
])
def test_only_the_full_run_or_figure_rewrites_the_emps_figure(argv, writes):
    assert bench_ident.writes_figure(bench_ident.parse_args(argv)) is writes


def test_the_section_option_names_the_physical_section():
    assert bench_ident.parse_args(["--section", "physical"]).section == "physical"
    with pytest.raises(SystemExit):
        bench_ident.parse_args(["--section", "arx"])


def test_the_cpu_ratio_is_said_the_right_way_round():
    assert bench_ident.compare_cpu(5.22, 1.81) == "2.9× less CPU than finite differences"
    assert bench_ident.compare_cpu(0.082, 0.121) == "finite differences are 1.5× faster here"
