"""The soak benchmark's short form (``--minutes``), as CI runs it: every check passes."""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import REPO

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
