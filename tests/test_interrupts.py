"""motorid.interrupts: SIGTERM and SIGHUP raise like Ctrl+C, once; deferred sections."""

from __future__ import annotations

import signal
import threading

import pytest

from motorid.interrupts import (
    EXIT_HANGUP,
    EXIT_INTERRUPTED,
    EXIT_TERMINATED,
    Terminated,
    deferred,
    exit_code,
    stop_signals,
)


@pytest.mark.parametrize("sig, exc, code", [
    (signal.SIGTERM, Terminated, 143), (signal.SIGHUP, Terminated, 129),
    (signal.SIGINT, KeyboardInterrupt, 130)])
def test_each_signal_raises_with_its_exit_code(sig, exc, code):
    with stop_signals(), pytest.raises(exc) as info:
        signal.raise_signal(sig)
    assert exit_code(info.value) == code
    assert (EXIT_TERMINATED, EXIT_HANGUP, EXIT_INTERRUPTED) == (143, 129, 130)


def test_terminated_is_not_caught_by_except_exception():
    with stop_signals():
        with pytest.raises(Terminated, match="terminated by SIGTERM"):
            try:
                signal.raise_signal(signal.SIGTERM)
            except Exception:  # noqa: BLE001 - what a clean-up must not swallow it with
                pytest.fail("Terminated was caught as an Exception")


def test_only_the_first_signal_raises_so_the_clean_up_runs_to_its_end():
    cleaned = []
    with stop_signals(), pytest.raises(Terminated) as info:
        try:
            signal.raise_signal(signal.SIGHUP)
        finally:
            signal.raise_signal(signal.SIGTERM)  # arrives during the clean-up
            signal.raise_signal(signal.SIGINT)
            cleaned.append("output zeroed")
    assert info.value.signum == signal.SIGHUP and cleaned == ["output zeroed"]


def test_a_deferred_section_is_not_split_and_raises_at_its_end():
    steps = []
    with stop_signals(), pytest.raises(Terminated):
        with deferred():
            steps.append("rows written")
            signal.raise_signal(signal.SIGTERM)
            steps.append("rows counted")
        steps.append("never")
    assert steps == ["rows written", "rows counted"]


def test_the_handlers_are_restored_and_a_new_command_starts_afresh():
    before = signal.getsignal(signal.SIGTERM)
    for _ in range(2):
        with stop_signals(), pytest.raises(Terminated):
            signal.raise_signal(signal.SIGTERM)
    assert signal.getsignal(signal.SIGTERM) is before


def test_outside_the_main_thread_nothing_is_installed():
    seen = []

    def run():
        with stop_signals(), deferred():
            seen.append(signal.getsignal(signal.SIGTERM))

    before = signal.getsignal(signal.SIGTERM)
    t = threading.Thread(target=run)
    t.start()
    t.join()
    assert seen == [before]
