"""``motorid characterize`` through the real firmware: the ELF in simavr (the harness's
Uno, firmware/sim), against the harness's plant, with the current the firmware samples on
A0. Runs once the firmware measures the current (its INFO offers the ``current``
capability); until then it skips and says so.

The plant has no Coulomb friction and no dead zone, so the fit ends with both on their bound
(0): it must hold them there and converge in the other directions, not stop short (the
search once did, in about half the runs, and left J or b not determined)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from backends import build_firmware, load_harness

from motorid.motor import DCMotor
from motorid.transport.serial import SerialTransport

pytestmark = [pytest.mark.firmware, pytest.mark.serial, pytest.mark.slow]


@pytest.fixture(scope="module")
def firmware_build(tmp_path_factory):
    """The firmware ELF and uno-sim, built once per session (as the contract suite's)."""
    return build_firmware(tmp_path_factory.getbasetemp())


def test_characterize_through_the_firmware_in_simavr(firmware_build, tmp_path):
    harness = load_harness()
    elf, uno_sim = firmware_build
    # the harness's motor with a viscous friction that is 14 % of the damping (its own b is
    # 0.8 %, which the card rightly calls not determined in some runs): every one of R, L,
    # K, J and b is then determined, and each must be within 5 % of the plant's
    plant = DCMotor(**{**harness.PLANT.to_dict(), "b": 2e-4})
    sim = harness.UnoSim(elf, uno_sim, tmp_path / "uno-sim", motor=plant)
    sim.start()
    try:
        with SerialTransport(sim.port, 1_000_000) as tr:
            info = tr.info
        if not info.supports("current"):
            pytest.skip("the firmware built from firmware/ reports no current channel: its "
                        "INFO lacks protocol v2's 'current' capability (firmware v2's ADC "
                        "current on A0, with its CURRENT_* calibration); characterize then "
                        "has no current to fit")
        r = subprocess.run([sys.executable, "-m", "motorid", "characterize", "--port",
                            sim.port, "--config", "uno", "--out", str(tmp_path / "s"),
                            "--json", "--quiet"],
                           capture_output=True, text=True, timeout=900)
    finally:
        sim.stop()
    assert r.returncode == 0, r.stderr
    card = json.loads(r.stdout)
    assert card["current"]["status"] == "measured", card["current"]
    rows = {q["name"]: q for q in card["card"]}
    # the harness's plant: within 5 % of it (issue 14)
    for name, truth in (("R", plant.R), ("L", plant.L), ("K", plant.K1), ("J", plant.J),
                        ("b", plant.b)):
        assert rows[name]["value"] == pytest.approx(truth, rel=0.05), name
    # the plant has no Coulomb friction and no dead zone: the card finds them not
    # determined (at their bound, 0) or small against the stall torque and the supply
    stall_torque = plant.K2 * info.supply_voltage / plant.R
    fc, dz = rows["Fc"]["value"], rows["u_dz"]["value"]
    assert fc is None or abs(fc) < 0.05 * stall_torque
    assert dz is None or abs(dz) < 0.05 * info.supply_voltage
    assert card["held_out"]["speed_fit_percent"] > 90
    assert card["held_out"]["current_fit_percent"] > 80
