"""Shared pytest fixtures and the rule for optional tiers.

Tiers that need the AVR toolchain or simavr skip with a clear reason where those are
missing, and fail instead when ``CI`` is set (``.ci/run`` installs them).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DATASETS = REPO.parent / "shared" / "datasets"


def require(condition: bool, reason: str) -> None:
    """Skip with ``reason`` when ``condition`` is false; fail instead when ``CI`` is set."""
    if condition:
        return
    if os.environ.get("CI"):
        pytest.fail(f"required in CI: {reason}", pytrace=False)
    pytest.skip(reason)


def require_tools(*tools: str) -> None:
    """Require executables on PATH (see :func:`require`)."""
    missing = [t for t in tools if shutil.which(t) is None]
    require(not missing, f"missing {', '.join(missing)} (apt-get install gcc-avr avr-libc "
                         "simavr libsimavr-dev)")


@pytest.fixture
def datasets_dir() -> Path:
    """The shared measured data sets (../shared/datasets), skipped where absent."""
    require(DATASETS.is_dir(), f"measured data sets not found at {DATASETS}")
    return DATASETS
