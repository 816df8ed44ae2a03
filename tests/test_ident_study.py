"""The paper's noisy study: LS each → mean is biased; SRIV/OE reach the Cramér–Rao bound."""

from __future__ import annotations

import json

import numpy as np
import pytest

from motorid.ident import DEFAULT_METHOD
from motorid.ident.study import ESTIMATORS, paper_study


@pytest.fixture(scope="module")
def table():
    # 200 repetitions of 40 step experiments (σ = 3 % of the steady state): seconds, not minutes
    return paper_study(n_experiments=40, repetitions=200, seed=2)


def test_paper_mean_is_biased_far_beyond_the_bound(table):
    paper = table["LS each → mean (the paper)"]
    assert paper.relative_error > 0.5                 # the estimate is far from eq. (3)
    assert np.max(np.abs(paper.bias_over_crb_std)) > 5
    assert paper.mse_over_crb > 50
    assert table["LS pooled"].mse_over_crb > 50


def test_sriv_and_oe_are_unbiased_and_efficient(table):
    for name in ("SRIV pooled", "OE pooled"):
        row = table[name]
        assert row.failures == 0
        assert np.all(np.abs(row.bias_over_crb_std) <= 0.3), (name, row.bias_over_crb_std)
        assert row.mse_over_crb <= 1.25, (name, row.mse_over_crb)
        assert row.relative_error < 0.1
    assert DEFAULT_METHOD == "oe"
    iv = table["IV pooled"]
    assert iv.mse_over_crb > table["OE pooled"].mse_over_crb


def test_noise_free_row_is_exact_and_table_presents_itself(table):
    assert table["noise-free LS"].relative_error < 1e-10
    assert [r.name for r in table.rows] == list(ESTIMATORS)
    text = str(table)
    assert "LS each → mean (the paper)" in text and "MSE/CRB" in text
    d = json.loads(json.dumps(table.to_dict(), allow_nan=False))
    assert d["settings"]["repetitions"] == 200 and len(d["rows"]) == 7
    assert table.to_markdown().count("\n") == 8
