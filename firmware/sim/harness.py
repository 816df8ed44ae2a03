"""Drive the firmware-in-the-loop rig from Python: build, run uno-sim on its own pty, read its log.

Used by ``tests/test_firmware*.py`` and ``benchmarks/bench_firmware.py``::

    elf, uno_sim = build(Path("/tmp/fw"), baud=1_000_000)
    with UnoSim(elf, uno_sim, Path("/tmp/fw/run1")) as rig:
        subprocess.run(["motorid", "run", "--port", rig.port, ...])
    rig.stats["isr_sample_max"]      # cycles of the sample interrupt, measured by simavr
    rig.stats["quadrature_errors"]   # the firmware's own counter, read from its RAM

The plant is :data:`PLANT` (the harness's default motor, passed on its command line), so a
test can compare what the firmware measured with ``PLANT.discretize(dt)``.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import serial
from cobs import cobs

from motorid.motor import DCMotor
from motorid.protocol.frames import StreamDecoder, crc16, encode_frame, encode_message
from motorid.protocol.messages import Message, decode_device_message

FIRMWARE = Path(__file__).resolve().parent.parent
"""The firmware/ folder (its Makefile)."""

PLANT = DCMotor(J=2e-5, b=1e-5, R=2.0, L=2e-3, K1=0.05, K2=0.05)
"""A small hobby motor: mechanical time constant 16 ms, electrical 1 ms, 19.8 rad/s per volt."""

ENCODER_CPR = 1200
"""Counts per revolution after ×4 decoding (a 300-line encoder), as the firmware reports."""

SUPPLY_VOLTAGE = 12.0
"""H-bridge supply, volts, as the firmware reports."""

PWM_MAX = 256
"""Full-scale duty of the firmware."""


def _settings(baud: int) -> list[str]:
    """The make variables of the harness's board (reported to the host in INFO)."""
    return [f"BAUD={baud}", f"ENCODER_CPR={ENCODER_CPR}", f"SUPPLY_MV={int(SUPPLY_VOLTAGE * 1000)}"]


def build(build_dir: Path, baud: int = 1_000_000) -> tuple[Path, Path]:
    """Build the firmware for ``baud`` and the harness into ``build_dir`` with ``make``.

    Returns
    -------
    elf, uno_sim
        The firmware ELF and the harness executable.

    Raises
    ------
    RuntimeError
        ``make`` failed; the message carries its output.
    """
    build_dir = Path(build_dir)
    cmd = ["make", "-s", "-C", str(FIRMWARE), f"BUILD={build_dir}", *_settings(baud), "all", "sim"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stdout}{done.stderr}")
    return build_dir / "motorid-uno.elf", build_dir / "uno-sim"


def firmware_size(build_dir: Path, baud: int = 1_000_000) -> dict[str, int]:
    """Flash and RAM bytes of the ELF that :func:`build` made in ``build_dir`` for ``baud``.

    The same settings are passed to ``make size``, so it measures that ELF rather than
    rebuilding it with the Makefile's defaults.
    """
    done = subprocess.run(["make", "-s", "-C", str(FIRMWARE), f"BUILD={build_dir}",
                           *_settings(baud), "size"], capture_output=True, text=True)
    out = done.stdout + done.stderr
    sizes = {k: int(v) for k, v in re.findall(r"^(flash|ram): (\d+) bytes", out, re.M)}
    if done.returncode != 0 or len(sizes) != 2:
        raise RuntimeError(f"make size failed:\n{out}")
    return sizes


@dataclass(frozen=True)
class DutyChange:
    """One line of the harness log: the applied duty changed."""

    sim_us: int
    wall_ns: int
    last_rx_us: int
    duty: int


@dataclass
class UnoSim:
    """One uno-sim process: the firmware ELF on a simulated Uno with :data:`PLANT` attached.

    Each instance has its own pty (never simavr's shared ``/tmp/simavr-uart0`` link) and its
    own log in ``workdir``, so several can run side by side.
    """

    elf: Path
    uno_sim: Path
    workdir: Path
    motor: DCMotor = PLANT
    encoder_cpr: int = ENCODER_CPR
    supply_voltage: float = SUPPLY_VOLTAGE
    trace: bool = False
    encoder_jump_s: float | None = None
    """Simulated time at which the encoder jumps two states at once (an illegal transition)."""
    stats: dict[str, float] = field(default_factory=dict)
    _proc: subprocess.Popen | None = None
    port: str = ""

    @property
    def log_path(self) -> Path:
        """The harness log."""
        return self.workdir / "uno-sim.log"

    def start(self, timeout: float = 10.0) -> UnoSim:
        """Start the harness and wait until its pty exists."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        pty_file = self.workdir / "pty"
        pty_file.unlink(missing_ok=True)
        m = self.motor
        cmd = [str(self.uno_sim), "--elf", str(self.elf), "--pty-file", str(pty_file),
               "--log", str(self.log_path), "--J", repr(m.J), "--b", repr(m.b), "--R", repr(m.R),
               "--L", repr(m.L), "--K1", repr(m.K1), "--K2", repr(m.K2),
               "--supply", repr(self.supply_voltage), "--cpr", str(self.encoder_cpr)]
        if self.trace:
            cmd.append("--trace")
        if self.encoder_jump_s is not None:
            cmd += ["--encoder-jump", repr(self.encoder_jump_s)]
        stderr_path = self.workdir / "stderr.txt"
        with open(stderr_path, "wb") as stderr:  # the child keeps its own descriptor
            self._proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=stderr)
        deadline = time.monotonic() + timeout
        while not pty_file.exists():
            if self._proc.poll() is not None:
                raise RuntimeError(f"uno-sim exited with {self._proc.returncode}: "
                                   f"{stderr_path.read_text(errors='replace')}")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"uno-sim gave no pty within {timeout} s")
            time.sleep(0.01)
        self.port = pty_file.read_text().strip()
        return self

    def duty_changes(self) -> list[DutyChange]:
        """Every change of the applied duty the harness logged so far."""
        out = []
        for line in self.log_path.read_text().splitlines():
            if line.startswith("duty "):
                out.append(DutyChange(*(int(v) for v in line.split()[1:5])))
        return out

    def wait_duty(self, predicate, timeout: float = 2.0) -> DutyChange:
        """The first logged duty change for which ``predicate(change)`` holds.

        The harness logs a change at the end of its 1.024 ms window, so a test that has just
        heard from the device waits here for the log to catch up.
        """
        deadline = time.monotonic() + timeout
        while True:
            for change in self.duty_changes():
                if predicate(change):
                    return change
            if time.monotonic() > deadline:
                raise AssertionError(f"the harness logged no such duty change within {timeout} s")
            time.sleep(0.005)

    def stop(self) -> dict[str, float]:
        """Stop the harness (SIGTERM) and return its closing statistics."""
        host_cpu = None
        proc = self._proc
        if proc is not None and proc.returncode is None:
            proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + 10
            while True:  # reap it ourselves to learn the CPU time it used
                pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
                if pid:
                    proc.returncode = os.waitstatus_to_exitcode(status)
                    host_cpu = usage.ru_utime + usage.ru_stime
                    break
                if time.monotonic() > deadline:
                    proc.kill()
                    proc.wait()
                    break
                time.sleep(0.005)
        self._proc = None
        self.stats = _closing_stats(self.log_path.read_text() if self.log_path.exists() else "")
        if host_cpu is not None:
            self.stats["host_cpu_s"] = host_cpu
        return self.stats

    def __enter__(self) -> UnoSim:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _closing_stats(log: str) -> dict[str, float]:
    stats: dict[str, float] = {}
    for line in log.splitlines():
        f = line.split()
        if f[:1] == ["isr"] and len(f) == 6:
            name = f"isr_{f[1]}"
            stats[f"{name}_count"], stats[f"{name}_min"] = int(f[2]), int(f[3])
            stats[f"{name}_max"], stats[f"{name}_mean"] = int(f[4]), float(f[5])
        elif f[:1] == ["cpu"]:
            stats["cpu_busy"] = float(f[1])
        elif f[:1] == ["time"]:
            stats["sim_s"], stats["wall_s"], stats["lag_dropped_s"] = map(float, f[1:4])
        elif f[:1] == ["uart"]:
            stats["rx_bytes"], stats["tx_bytes"] = int(f[1]), int(f[2])
        elif f[:1] == ["encoder"]:
            stats["encoder_counts"] = int(f[1])
        elif f[:1] == ["quadrature"]:  # the firmware's counters are -1 if the ELF lacks them
            stats["encoder_jumps"], stats["quadrature_errors"] = int(f[1]), int(f[2])
        elif f[:1] == ["rx_overflows"]:
            stats["rx_overflows"] = int(f[1])
        elif f[:1] == ["watchdog"]:
            stats["wdtcsr"] = int(f[1], 16)
    return stats


class DeviceLink:
    """The host end of the wire, message by message, with pyserial and motorid's codec."""

    def __init__(self, port: str) -> None:
        self.serial = serial.Serial(port, 1_000_000, timeout=0.02)
        self.serial.reset_input_buffer()
        self.decoder = StreamDecoder()
        self._pending: list[Message] = []

    def send(self, msg: Message) -> float:
        """Send one message; return the wall time (``time.monotonic``) after the write."""
        self.serial.write(encode_message(msg))
        self.serial.flush()
        return time.monotonic()

    def send_payload(self, payload: bytes, corrupt_crc: bool = False) -> None:
        """Send a raw payload, optionally with its CRC broken."""
        if corrupt_crc:
            crc = crc16(payload) ^ 0x0100
            frame = cobs.encode(bytes(payload) + bytes((crc & 0xFF, crc >> 8))) + b"\x00"
        else:
            frame = encode_frame(payload)
        self.serial.write(frame)
        self.serial.flush()

    def receive(self, timeout: float) -> Message | None:
        """The next message within ``timeout`` seconds, or None."""
        deadline = time.monotonic() + timeout
        while not self._pending:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            data = self.serial.read(max(1, self.serial.in_waiting))
            self._pending.extend(decode_device_message(p) for p in self.decoder.feed(data))
        return self._pending.pop(0)

    def expect(self, kind: type, timeout: float = 2.0, keep: list | None = None) -> Message:
        """The next message of type ``kind``; others go to ``keep`` (or are dropped)."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = self.receive(left)
            if isinstance(msg, kind):
                return msg
            if msg is not None and keep is not None:
                keep.append(msg)
        raise AssertionError(f"no {kind.__name__} from the device within {timeout} s "
                             f"(also got {[type(m).__name__ for m in (keep or [])]})")

    def close(self) -> None:
        """Close the port."""
        self.serial.close()

    def __enter__(self) -> DeviceLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def encoder_residual_counts(u_duty: np.ndarray, dcount: np.ndarray, dt: float,
                            motor: DCMotor = PLANT) -> np.ndarray:
    """Measured counts minus the counts ``motor``'s exact mean-speed model predicts from u.

    With the firmware's timing right, this is the encoder's quantisation only: every value
    within ±1 count, RMS about 0.41 count.
    """
    from scipy.signal import lfilter

    theta, _, _, _ = motor.discretize(dt).arx_theta("mean_speed")
    volts = np.asarray(u_duty, dtype=float) * SUPPLY_VOLTAGE / PWM_MAX
    omega = lfilter(np.r_[0.0, theta[2:]], np.r_[1.0, theta[:2]], volts)
    return np.asarray(dcount, dtype=float) - omega * dt * ENCODER_CPR / (2 * np.pi)


__all__ = ["FIRMWARE", "PLANT", "ENCODER_CPR", "SUPPLY_VOLTAGE", "PWM_MAX", "build",
           "firmware_size", "DutyChange", "UnoSim", "DeviceLink", "encoder_residual_counts"]
