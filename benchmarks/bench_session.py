"""Benchmark of the session writer's crash safety and of the samples.csv reader.

Measures, side by side in one run:

1. ``SessionWriter.block`` for device-sized blocks (32 samples): the CSV flush alone (the
   counts written only at experiments' ends), the CSV flush with ``session.json``'s counts
   rewritten every :data:`motorid.session.COUNTS_INTERVAL` (the default), and with them
   rewritten at every flush. From these, the CPU share each costs a 5 kHz device that
   sends 32-sample blocks (156 blocks/s).
2. ``read_samples`` (regular files only, chunked, every line's length bounded) next to
   reading the whole file and parsing it in one ``np.loadtxt`` call (what it did before),
   on a 10^6-row samples.csv: wall time and peak Python memory.

Run: ``python benchmarks/bench_session.py`` (``--quick`` for 10^5 rows). Prints its figures;
it writes no file outside a temporary folder.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import tracemalloc
from io import BytesIO
from pathlib import Path

import numpy as np

BLOCK = 32
RATE_HZ = 5000


def _writer(out: Path, interval: float):
    from motorid.config import load_config
    from motorid.session import SessionWriter
    from motorid.sink import RunContext
    from motorid.transport.base import DeviceInfo

    info = DeviceInfo("serial", "bench", 1e-5, 10.0, encoder_cpr=4000, pwm_max=255,
                      supply_voltage=12.0)
    cfg = load_config("uno")
    w = SessionWriter(out, "serial", cfg.to_dict())
    w.counts_interval = interval
    w.start(RunContext(info, cfg, 2e-4, ["a1", "a2", "b1", "b2", "b3"], ["arx"], 2,
                       realtime=True))
    return w


def block_costs(blocks: int) -> dict[str, float]:
    """Seconds per ``block()`` call for each counts policy."""
    from motorid.session import COUNTS_INTERVAL
    from motorid.transport.base import SampleBlock

    rng = np.random.default_rng(0)
    data = [SampleBlock(0, i, i * BLOCK, (i * BLOCK + np.arange(BLOCK)) * 2e-4,
                        rng.normal(size=BLOCK), rng.normal(size=BLOCK)) for i in range(blocks)]
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, interval in (("csv only", float("inf")),
                               (f"counts every {COUNTS_INTERVAL * 1e3:g} ms", COUNTS_INTERVAL),
                               ("counts every flush", 0.0)):
            w = _writer(Path(tmp) / name.replace(" ", "_"), interval)
            t = time.perf_counter()
            for b in data:
                w.block(b)
            out[name] = (time.perf_counter() - t) / blocks
            w.end("complete")
    return out


def _old_read(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    body = raw[: raw.rfind(b"\n") + 1]
    first = body.find(b"\n")
    return np.loadtxt(BytesIO(body[first + 1:]), delimiter=",", dtype=float, ndmin=2)


def read_costs(rows: int) -> dict[str, tuple[float, float]]:
    """(seconds, peak MB) of each reader on a samples.csv of ``rows`` rows."""
    from motorid.session import SAMPLES_HEADER, read_samples

    rng = np.random.default_rng(1)
    out: dict[str, tuple[float, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "samples.csv"
        k = np.arange(rows)
        with open(path, "w") as f:
            f.write(SAMPLES_HEADER + "\n")
            f.writelines(f"{i // 1000},{i % 1000},{t!r},{u!r},{y!r}\n" for i, t, u, y in zip(
                k, (k * 1e-3).tolist(), rng.normal(size=rows).tolist(),
                rng.normal(size=rows).tolist(), strict=True))
        ref = None
        for name, reader in (("one np.loadtxt (before)", _old_read),
                             ("read_samples (bounded, chunked)", read_samples)):
            tracemalloc.start()
            t = time.perf_counter()
            arr = reader(path)
            seconds = time.perf_counter() - t
            peak = tracemalloc.get_traced_memory()[1] / 1e6
            tracemalloc.stop()
            if ref is None:
                ref = arr
            else:
                assert np.array_equal(arr, ref), "the readers disagree"
            out[name] = (seconds, peak)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="10^5 rows instead of 10^6")
    args = p.parse_args()
    costs = block_costs(2000)
    base = costs["csv only"]
    per_s = RATE_HZ / BLOCK
    print(f"SessionWriter.block, {BLOCK}-sample blocks (a {RATE_HZ} Hz device sends "
          f"{per_s:.0f} blocks/s):")
    for name, sec in costs.items():
        print(f"  {name:<22} {sec * 1e6:8.1f} µs/block  ×{sec / base:5.2f}")
    from motorid.session import COUNTS_INTERVAL

    meta = costs["counts every flush"] - base
    print(f"  one session.json rewrite: {meta * 1e6:.0f} µs; at {RATE_HZ} Hz it costs "
          f"{per_s * meta * 100:.1f} % of a core at every flush, "
          f"{min(per_s, 1 / COUNTS_INTERVAL) * meta * 100:.1f} % every "
          f"{COUNTS_INTERVAL * 1e3:g} ms")
    rows = 100_000 if args.quick else 1_000_000
    reads = read_costs(rows)
    (_, (t0, m0)), (_, (t1, m1)) = reads.items()
    print(f"samples.csv of {rows:,} rows:")
    for name, (sec, peak) in reads.items():
        print(f"  {name:<32} {sec:6.2f} s  peak {peak:7.1f} MB")
    print(f"  time ×{t1 / t0:.2f}, peak memory ×{m1 / m0:.2f}")


if __name__ == "__main__":
    main()
