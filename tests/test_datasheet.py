"""The datasheet card: numbers only where the data (or the user) determined them."""

from __future__ import annotations

import re

import numpy as np
import pytest

from motorid.datasheet import card_json, card_markdown, card_rows, card_text, format_value
from motorid.ident import Experiment
from motorid.ident.physical import Structure, fit_physical, simulate_physical

TRUTH = {"R": 3.0, "L": 1.5e-3, "K": 0.1, "J": 2e-4, "b": 1e-5}


@pytest.fixture(scope="module")
def speed_only():
    u = np.repeat(np.random.default_rng(0).choice([3.0, 9.0], 200), 10)
    y = simulate_physical(Structure(), TRUTH, u, 1e-3)
    y = y + 0.02 * np.random.default_rng(1).standard_normal(len(y))
    return fit_physical(Experiment(u, y, 1e-3), known={"R": 3.0}, true=TRUTH)


def test_undetermined_rows_carry_no_number(speed_only):
    rows = {r.name: r for r in card_rows(speed_only)}
    assert rows["R"].status == "given" and rows["R"].value == "3.000"
    for name in speed_only.undetermined:
        assert rows[name].value == "—" and rows[name].std == "" and rows[name].crb == ""
        assert rows[name].status == "not determined"
    assert "Kt" not in rows                    # Kt is the K row
    text = card_text(speed_only)
    for line in text.splitlines():
        if line.startswith(("armature inductance", "inertia")):
            # the estimate column is a dash; only the truth (a simulated motor) has digits
            assert " — " in line and "not determined" in line
    assert "Not determined by these data" in text and "measure the current" in text


def test_markdown_and_json(speed_only):
    md = card_markdown(speed_only)
    assert md.startswith("## Physical model: DC motor, measured")
    assert "| quantity | symbol | value | ± | CRB ± | unit | true | z | status |" in md
    js = card_json(speed_only)
    values = {q["name"]: q for q in js["quantities"]}
    assert values["L"]["value"] is None and values["L"]["status"] == "not determined"
    assert values["gain"]["value"] == pytest.approx(speed_only["gain"].value)
    assert js["undetermined"] == list(speed_only.undetermined)
    assert js["advice"]


def test_no_load_speed_row():
    model = fit_physical(
        Experiment(*(lambda u: (u, simulate_physical(Structure(), TRUTH, u, 1e-3)))(
            np.repeat(np.random.default_rng(3).choice([3.0, 9.0], 200), 10)), 1e-3),
        known={"R": 3.0, "L": 1.5e-3})
    text = card_text(model, no_load_at=12.0)
    line = next(ln for ln in text.splitlines() if ln.startswith("no-load speed at 12 V"))
    speed = float(re.findall(r"\d+\.\d+", line)[0])
    assert speed == pytest.approx(0.1 * 12 / (0.01 + 3e-5), rel=1e-4)


def test_format_value_prefixes_and_digits():
    assert format_value(0.0015034, 0.0000412, "H") == ("1.503", "0.041", "mH")
    assert format_value(0.02, 0.0003, "N·m") == ("20.00", "0.30", "mN·m")
    assert format_value(95.49, 0.013, "rpm/V") == ("95.490", "0.013", "rpm/V")
    assert format_value(None, None, "Ω") == ("—", "", "Ω")


def test_a_known_value_the_truth_contradicts_is_flagged():
    u = np.repeat(np.random.default_rng(0).choice([3.0, 9.0], 200), 10)
    y = simulate_physical(Structure(), TRUTH, u, 1e-3)
    y = y + 0.02 * np.random.default_rng(1).standard_normal(len(y))
    # b = 0 given, while the motor's b is 1e-5 (0.3 % of the damping): K and J absorb it
    wrong = fit_physical(Experiment(u, y, 1e-3), known={"R": 3.0, "b": 0.0}, true=TRUTH)
    assert abs(wrong["K"].z) > 100 and abs(wrong["J"].z) > 10
    line = "a value given as known (R=3, b=0) is likely wrong"
    assert line in card_text(wrong) and line in card_markdown(wrong)
    assert "K +" in card_text(wrong).split("Against the true values, ")[1]
    right = fit_physical(Experiment(u, y, 1e-3), known={"R": 3.0, "b": 1e-5}, true=TRUTH)
    assert "likely wrong" not in card_text(right) and "likely wrong" not in card_markdown(right)
