"""The soak benchmark's short form (``--minutes``), as CI runs it: every check passes."""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import REPO
from test_firmware import require_firmware_toolchain

pytestmark = [pytest.mark.slow, pytest.mark.serial]


def test_a_short_soak_checks_every_sample_and_passes():
    run = subprocess.run([sys.executable, str(REPO / "benchmarks" / "bench_soak.py"),
                          "--minutes", "0.25", "--fault-rate", "3e-4", "--no-write"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    lines = run.stdout.splitlines()
    assert lines[-1] == "every sample received was the one sent, and every lost block a " \
                        "counted gap"
    table = {row.split(" | ")[0].strip("| "): row.split(" | ")[1].strip(" |")
             for row in lines if row.startswith("| ") and row.count(" | ") == 1}
    def numbers(key: str) -> list[int]:
        return [int(v.split()[0].strip("()").replace(",", "")) for v in table[key].split(" / ")]

    planned, received = numbers("samples planned / received")
    damaged, missing = numbers("samples in damaged blocks (emulator) / missing (host)")
    aborted = int(table["experiments ended by a lost ACK of RUN (their samples)"]
                  .split("(")[1].rstrip(")").replace(",", ""))
    assert planned == 75_000 and damaged == missing > 0  # faults did happen, all as gaps
    assert received + missing + aborted == planned
    assert table["experiments with a wrong or extra sample (digest)"] == "0"


@pytest.mark.firmware
def test_a_short_soak_through_the_firmware_checks_every_sample_and_passes(tmp_path_factory):
    require_firmware_toolchain()
    build = tmp_path_factory.getbasetemp() / "firmware-1000000"  # tests/test_firmware.py's
    run = subprocess.run([sys.executable, str(REPO / "benchmarks" / "bench_soak.py"),
                          "--firmware", "--minutes", "0.01", "--samples", "3000",
                          "--fault-rate", "5e-4", "--build-dir", str(build), "--no-write"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    lines = run.stdout.splitlines()
    assert lines[-1] == "every sample received was the one the firmware sent, and every lost " \
                        "block a counted gap with a fault behind it"
    table = {row.split(" | ")[0].strip("| "): row.split(" | ")[1].strip(" |")
             for row in lines if row.startswith("| ") and row.count(" | ") == 1}
    planned, received = (int(v.replace(",", ""))
                         for v in table["samples planned / received"].split(" / "))
    lost, explained = (int(v.replace(",", "")) for v in
                       table["sample blocks lost (host gaps) / with a fault on the wire"]
                       .split(" / "))
    missing = int(next(v for k, v in table.items() if k.startswith("samples missing"))
                  .replace(",", ""))
    assert planned == 3000 and received + missing == planned
    assert lost == explained and missing > 0  # faults did cost blocks, each one explained
    assert table["samples with u not the excitation's duty"] == f"0 of {received:,}"
    assert table["samples with y off the harness encoder by > 1 count (exact)"].startswith("0 ")
    assert table["experiments not aligned with the harness log"] == "0"
