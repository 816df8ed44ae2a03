"""The README's CAN "try it without a bus" commands, run exactly as printed."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"

pytestmark = [pytest.mark.can, pytest.mark.slow]


def _readme_commands() -> tuple[str, str]:
    text = " ".join(README.read_text(encoding="utf-8").split())
    section = text[text.index("To try it without a bus"):]
    commands = re.findall(r"`([^`]*motorid (?:emulate|run)[^`]*)`", section)
    emulate = next(c for c in commands if "emulate" in c)
    run = next(c for c in commands if " run " in c)
    return emulate, run


def test_the_readme_can_commands_run_as_printed(tmp_path):
    emulate, run = _readme_commands()
    assert emulate == "motorid emulate --slcan --config can"
    assert "<pty>" in run and "--bitrate" not in run
    bin_dir = Path(sys.executable).parent  # the motorid of this environment, as a user's PATH
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}"}
    emu = subprocess.Popen(emulate, shell=True, cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    try:
        pty = emu.stdout.readline().strip()
        assert pty.startswith("/dev/"), pty
        r = subprocess.run(run.replace("<pty>", pty), shell=True, cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=300)
    finally:
        os.killpg(emu.pid, signal.SIGINT)
        emu.wait(timeout=20)
        emu.stdout.close()
    assert r.returncode == 0, r.stderr
    folder = next((tmp_path / "sessions").iterdir())
    meta = json.loads((folder / "session.json").read_text())
    assert meta["status"] == "complete"
    assert meta["samples"]["received"] == meta["samples"]["planned"] == 10 * 2000
    assert meta["transport"]["device"]["extra"]["can_bitrate"] == 1_000_000
    assert meta["gaps"]["total"] == 0


def test_no_bit_rate_is_named_in_the_error(monkeypatch):
    from motorid.transport.can import CanTransport

    monkeypatch.delenv("CAN_BITRATE", raising=False)
    t = CanTransport("virtual:nobody", node=5)
    assert "no bit rate was set" in t._no_answer_hint()
    t = CanTransport("virtual:nobody", node=5, bitrate=500_000)
    assert "no bit rate" not in t._no_answer_hint()
