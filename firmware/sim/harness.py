"""Drive the firmware-in-the-loop rig from Python: build, run uno-sim on its own pty, read its log.

Used by ``tests/test_firmware*.py``, ``tests/backends.py`` and ``benchmarks/bench_firmware.py``::

    elf, uno_sim = build(Path("/tmp/fw"), baud=1_000_000)
    with UnoSim(elf, uno_sim, Path("/tmp/fw/run1")) as rig:
        subprocess.run(["motorid", "run", "--port", rig.port, ...])
    rig.stats["isr_sample_max"]      # cycles of the sample interrupt, measured by simavr
    rig.stats["quadrature_errors"]   # the firmware's own counter, read from its RAM

The plant is :data:`PLANT` (the harness's default motor, passed on its command line) with a
current sensor :data:`SENSOR` on A0 (the firmware is built with the same calibration, which it
reports in INFO), so a test can compare what the firmware measured with
``PLANT.discretize(dt)`` and the current the plant computed (``UnoSim(log_current=True)``,
:meth:`UnoSim.conversions`). Faults of the link (bytes dropped, duplicated, corrupted; a lost
SAMPLES block; a stalled stream), a plant that drifts, and a swapped encoder are options of
:class:`UnoSim`; another announced protocol version is a build setting of :func:`build`.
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

from motorid.motor import DCMotor
from motorid.protocol.frames import StreamDecoder, encode_frame, encode_message
from motorid.protocol.messages import Message, decode_device_message

FIRMWARE = Path(__file__).resolve().parent.parent
"""The firmware/ folder (its Makefile)."""

VERSION = 2
"""The protocol version the firmware speaks (its framing and layouts)."""

PLANT = DCMotor(J=2e-5, b=1e-5, R=2.0, L=2e-3, K1=0.05, K2=0.05)
"""A small hobby motor: mechanical time constant 16 ms, electrical 1 ms, 19.8 rad/s per volt."""

ENCODER_CPR = 1200
"""Counts per revolution after ×4 decoding (a 300-line encoder), as the firmware reports."""

SUPPLY_VOLTAGE = 12.0
"""H-bridge supply, volts, as the firmware reports."""

PWM_MAX = 256
"""Full-scale duty of the firmware."""


@dataclass(frozen=True)
class Sensor:
    """The current sensor on A0 and the ADC behind it (the firmware's CURRENT_* settings).

    ``sense`` 1 is bidirectional (an ACS712: ``zero_mv`` at 0 A), 2 magnitude only (an
    INA169 or an L298N's sense resistor through an op-amp). The harness adds Gaussian noise
    of ``noise_mv`` (RMS, seeded) to the sensor's output before the ADC quantises it.
    """

    sense: int = 1
    mv_per_a: int = 185
    zero_mv: int = 2500
    ref_mv: int = 5000
    adc_bits: int = 10
    noise_mv: float = 0.0

    def make_settings(self) -> list[str]:
        """The make variables of this sensor."""
        return [f"CURRENT_SENSE={self.sense}", f"CURRENT_MV_PER_A={self.mv_per_a}",
                f"CURRENT_ZERO_MV={self.zero_mv}", f"CURRENT_REF_MV={self.ref_mv}"]

    def amperes(self, code: np.ndarray) -> np.ndarray:
        """A reading's current, as the host converts it (docs/protocol.md, INFO): the middle
        of the code's interval."""
        volts_mv = (np.asarray(code, dtype=float) + 0.5) * self.ref_mv / 2**self.adc_bits
        return (volts_mv - self.zero_mv) / self.mv_per_a

    @property
    def amperes_per_code(self) -> float:
        """One ADC code in amperes."""
        return self.ref_mv / 2**self.adc_bits / self.mv_per_a


SENSOR = Sensor()
"""An ACS712-05B (185 mV/A, 2.5 V at 0 A) on the Uno's 5 V AVcc, noise-free."""


def _settings(baud: int, sensor: Sensor, announce_version: int | None) -> list[str]:
    """The make variables of the harness's board (reported to the host in INFO)."""
    out = [f"BAUD={baud}", f"ENCODER_CPR={ENCODER_CPR}", f"SUPPLY_MV={int(SUPPLY_VOLTAGE * 1000)}",
           *sensor.make_settings()]
    if announce_version is not None:
        out.append(f"ANNOUNCE_VERSION={announce_version}")
    return out


def build(build_dir: Path, baud: int = 1_000_000, sensor: Sensor = SENSOR,
          announce_version: int | None = None, c_framing: bool = False) -> tuple[Path, Path]:
    """Build the firmware for ``baud`` and the harness into ``build_dir`` with ``make``.

    ``announce_version`` builds a firmware whose INFO announces that protocol version (it
    still speaks version 2): for the host's version check. ``c_framing`` builds the link's
    per-byte paths from core's C instead of the Uno's assembly (``make C_FRAMING=1``): for the
    firmware benchmark's comparison.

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
    cmd = ["make", "-s", "-C", str(FIRMWARE), f"BUILD={build_dir}",
           *_settings(baud, sensor, announce_version), *(["C_FRAMING=1"] if c_framing else []),
           "all", "sim"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stdout}{done.stderr}")
    return build_dir / "motorid-uno.elf", build_dir / "uno-sim"


def firmware_size(build_dir: Path, baud: int = 1_000_000, sensor: Sensor = SENSOR
                  ) -> dict[str, int]:
    """Flash and RAM bytes of the ELF that :func:`build` made in ``build_dir``.

    The same settings are passed to ``make size``, so it measures that ELF rather than
    rebuilding it with the Makefile's defaults.
    """
    done = subprocess.run(["make", "-s", "-C", str(FIRMWARE), f"BUILD={build_dir}",
                           *_settings(baud, sensor, None), "size"], capture_output=True, text=True)
    out = done.stdout + done.stderr
    sizes = {k: int(v) for k, v in re.findall(r"^(flash|ram): (\d+) bytes", out, re.M)}
    if done.returncode != 0 or len(sizes) != 2:
        raise RuntimeError(f"make size failed:\n{out}")
    return sizes


def ram_end(elf: Path) -> int:
    """The first RAM address above the firmware's variables (the ELF's ``_end``)."""
    out = subprocess.run(["avr-nm", str(elf)], capture_output=True, text=True, check=True).stdout
    m = re.search(r"^([0-9a-f]+) \w _end$", out, re.M)
    if not m:
        raise RuntimeError(f"{elf} has no _end symbol")
    return int(m.group(1), 16) & 0xFFFF


@dataclass(frozen=True)
class DutyChange:
    """One line of the harness log: the applied duty changed."""

    sim_us: int
    wall_ns: int
    last_rx_us: int
    duty: int


@dataclass(frozen=True)
class Conversion:
    """One line of the harness log (``log_current``): an ADC conversion's sample-and-hold."""

    sim_us: int
    amperes: float
    """The plant's armature current at that instant."""
    sensor_mv: float
    """The sensor's output (with its noise), clipped to the ADC's range."""
    code: int
    """What the conversion reads."""


@dataclass(frozen=True)
class LinkFaults:
    """Faults of the serial link, made by the harness (firmware/sim/link.h).

    ``rate`` is the probability that a byte is dropped, duplicated or corrupted (``kinds``)
    in the ``direction`` asked ("rx": host to device, "tx", "both"), from ``seed``.
    ``drop_block``: the SAMPLES message of that sequence number is lost in every experiment.
    ``stall_at``: every SAMPLES message holding sample ``stall_at`` or later is lost, and the
    experiment's DONE, while the firmware runs on and answers.
    """

    rate: float = 0.0
    kinds: tuple[str, ...] = ("drop", "duplicate", "corrupt")
    direction: str = "both"
    seed: int = 1
    from_s: float = 0.0
    until_s: float = 0.0
    """Byte faults only from ``from_s`` to ``until_s`` of simulated time (0: no end)."""
    drop_block: int | None = None
    stall_at: int | None = None

    def arguments(self) -> list[str]:
        """uno-sim's command-line options for these faults."""
        out = []
        if self.rate:
            out += ["--fault-rate", repr(self.rate), "--fault-kinds", ",".join(self.kinds),
                    "--fault-direction", self.direction, "--fault-seed", str(self.seed),
                    "--fault-from", repr(self.from_s), "--fault-until", repr(self.until_s)]
        if self.drop_block is not None:
            out += ["--drop-block", str(self.drop_block)]
        if self.stall_at is not None:
            out += ["--stall-at", str(self.stall_at)]
        return out


@dataclass(frozen=True)
class Drift:
    """A plant parameter (one of J b R L K1 K2) times ``factor`` from ``t0`` seconds of
    simulated time on, or ramped from 1 at ``t0`` to ``factor`` at ``t1``."""

    param: str
    factor: float
    t0: float
    t1: float | None = None

    def argument(self) -> str:
        """uno-sim's ``--drift`` value."""
        tail = "" if self.t1 is None else f":{self.t1!r}"
        return f"{self.param}={self.factor!r}@{self.t0!r}{tail}"


@dataclass
class UnoSim:
    """One uno-sim process: the firmware ELF on a simulated Uno with :data:`PLANT` attached.

    Each instance has its own pty and its own log in ``workdir``, so several can run side by
    side.
    """

    elf: Path
    uno_sim: Path
    workdir: Path
    motor: DCMotor = PLANT
    encoder_cpr: int = ENCODER_CPR
    supply_voltage: float = SUPPLY_VOLTAGE
    sensor: Sensor = SENSOR
    sensor_seed: int = 1
    log_current: bool = False
    """Log every conversion (:meth:`conversions`)."""
    trace: bool = False
    """Log every sample tick with the encoder count (:meth:`ticks`) and every received byte."""
    encoder_jump_s: float | None = None
    """Simulated time at which the encoder jumps two states at once (an illegal transition)."""
    swap_encoder: bool = False
    """The encoder's A and B wired the wrong way round (the firmware counts backwards)."""
    faults: LinkFaults = field(default_factory=LinkFaults)
    drifts: tuple[Drift, ...] = ()
    status_every_s: float | None = None
    """A ``status`` line (CPU load, stack depth) this often (:meth:`status`)."""
    stats: dict[str, float] = field(default_factory=dict)
    _proc: subprocess.Popen | None = None
    port: str = ""

    @property
    def log_path(self) -> Path:
        """The harness log."""
        return self.workdir / "uno-sim.log"

    def command(self) -> list[str]:
        """uno-sim's command line."""
        m, s = self.motor, self.sensor
        cmd = [str(self.uno_sim), "--elf", str(self.elf), "--pty-file", str(self.workdir / "pty"),
               "--log", str(self.log_path), "--J", repr(m.J), "--b", repr(m.b), "--R", repr(m.R),
               "--L", repr(m.L), "--K1", repr(m.K1), "--K2", repr(m.K2),
               "--supply", repr(self.supply_voltage), "--cpr", str(self.encoder_cpr),
               "--current-sense", str(s.sense), "--current-mv-per-a", str(s.mv_per_a),
               "--current-zero-mv", str(s.zero_mv), "--current-ref-mv", str(s.ref_mv),
               "--current-noise-mv", repr(s.noise_mv), "--current-seed", str(self.sensor_seed),
               "--ram-end", hex(ram_end(self.elf)), *self.faults.arguments()]
        for drift in self.drifts:
            cmd += ["--drift", drift.argument()]
        if self.log_current:
            cmd.append("--log-current")
        if self.trace:
            cmd.append("--trace")
        if self.encoder_jump_s is not None:
            cmd += ["--encoder-jump", repr(self.encoder_jump_s)]
        if self.swap_encoder:
            cmd.append("--swap-encoder")
        if self.status_every_s:
            cmd += ["--status-every", repr(self.status_every_s)]
        return cmd

    def start(self, timeout: float = 10.0) -> UnoSim:
        """Start the harness and wait until its pty exists."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        pty_file = self.workdir / "pty"
        pty_file.unlink(missing_ok=True)
        stderr_path = self.workdir / "stderr.txt"
        with open(stderr_path, "wb") as stderr:  # the child keeps its own descriptor
            self._proc = subprocess.Popen(self.command(), stdout=subprocess.DEVNULL, stderr=stderr)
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

    def _lines(self, tag: str) -> list[list[str]]:
        prefix = tag + " "
        return [line.split()[1:] for line in self.log_path.read_text().splitlines()
                if line.startswith(prefix)]

    def duty_changes(self) -> list[DutyChange]:
        """Every change of the applied duty the harness logged so far (1.024 ms windows)."""
        return [DutyChange(*(int(v) for v in f[:4])) for f in self._lines("duty")]

    def conversions(self) -> list[Conversion]:
        """Every ADC conversion so far (with ``log_current``)."""
        return [Conversion(int(f[0]), float(f[1]), float(f[2]), int(f[3]))
                for f in self._lines("adc")]

    def ticks(self) -> np.ndarray:
        """``(sim_us, encoder_count)`` at every sample-interrupt entry so far (with ``trace``)."""
        rows = [(int(f[0]), int(f[1])) for f in self._lines("tick")]
        return np.array(rows, dtype=np.int64).reshape(-1, 2)

    def link_faults(self) -> list[tuple[int, str, str]]:
        """``(sim_us, direction, kind)`` of every byte fault made so far."""
        return [(int(f[0]), f[1], f[2]) for f in self._lines("fault")]

    def lost_blocks(self) -> list[tuple[str, int, int]]:
        """``(why, seq, k0)`` of every SAMPLES message the harness kept from the host
        (``lost``: drop_block, ``stalled``: stall_at)."""
        out = [("lost", int(f[2]), int(f[4])) for f in self._lines("lost")]
        return out + [("stalled", int(f[2]), int(f[4])) for f in self._lines("stalled")
                      if f[1] == "block"]

    def status(self) -> list[dict[str, float]]:
        """The ``status`` lines so far: simulated time, CPU busy fraction and stack depth."""
        return [{"sim_s": float(f[0]), "cpu": float(f[2]), "stack": int(f[4])}
                for f in self._lines("status")]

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
        elif f[:1] == ["faults"] and len(f) == 9:
            for i, kind in enumerate(("drop", "duplicate", "corrupt")):
                stats[f"rx_{kind}"], stats[f"tx_{kind}"] = int(f[2 + i]), int(f[6 + i])
        elif f[:1] == ["frames"]:
            stats["tx_frames"], stats["blocks_lost"], stats["blocks_stalled"] = \
                int(f[1]), int(f[3]), int(f[5])
        elif f[:1] == ["receiver_overruns"]:
            stats["receiver_overruns"] = int(f[1])
        elif f[:1] == ["pty_dropped"]:
            stats["pty_dropped"] = int(f[1])
        elif f[:1] == ["stack"]:
            stats["stack_bytes"] = int(f[1])
    return stats


class DeviceLink:
    """The host end of the wire, message by message, with pyserial and motorid's codec
    (protocol version 2, the firmware's)."""

    def __init__(self, port: str) -> None:
        self.serial = serial.Serial(port, 1_000_000, timeout=0.02)
        self.serial.reset_input_buffer()
        self.decoder = StreamDecoder(versions=VERSION)
        self._pending: list[Message] = []

    def send(self, msg: Message) -> float:
        """Send one message; return the wall time (``time.monotonic``) after the write."""
        self.serial.write(encode_message(msg, VERSION))
        self.serial.flush()
        return time.monotonic()

    def send_payload(self, payload: bytes, corrupt_crc: bool = False) -> None:
        """Send a raw payload, optionally with its CRC broken."""
        frame = encode_frame(payload, VERSION)
        if corrupt_crc:
            from cobs import cobs

            from motorid.protocol.frames import frame_crc
            crc = frame_crc(payload, VERSION) ^ 0x0100
            frame = cobs.encode(bytes(payload) + bytes((crc & 0xFF, crc >> 8))) + b"\x00"
        self.serial.write(frame)
        self.serial.flush()

    def send_bytes(self, data: bytes) -> None:
        """Raw bytes on the wire."""
        self.serial.write(data)
        self.serial.flush()

    def receive(self, timeout: float) -> Message | None:
        """The next message within ``timeout`` seconds, or None."""
        deadline = time.monotonic() + timeout
        while not self._pending:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            data = self.serial.read(max(1, self.serial.in_waiting))
            self._pending.extend(decode_device_message(p, VERSION)
                                 for p in self.decoder.feed(data))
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


__all__ = ["FIRMWARE", "VERSION", "PLANT", "ENCODER_CPR", "SUPPLY_VOLTAGE", "PWM_MAX", "Sensor",
           "SENSOR", "build", "firmware_size", "ram_end", "DutyChange", "Conversion",
           "LinkFaults", "Drift", "UnoSim", "DeviceLink", "encoder_residual_counts"]
