"""Benchmark of ``motorid run --sim``: wall time, and the share spent in Rerun and session I/O.

Measures, in one run:

1. ``motorid run --sim --config configs/paper.toml --no-viewer`` as a user runs it (a
   subprocess: imports, 200 experiments, fits, report with plots).
2. The same study in-process, with the session writer and the Rerun sink timed call by call,
   next to the same study with no sinks at all: the share of the run spent in Rerun logging
   and session I/O (target ≤ 25 %).
3. A 10,000-experiment study (320,000 samples) with every sink on: samples per second and
   the same shares.

Run: ``python benchmarks/bench_run.py`` (``--quick`` for 1,000 experiments in part 3).
Writes the "run" section of ``docs/performance.md``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import update_section  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


class Timed:
    """Forward every call to ``inner`` and add its duration to ``seconds``."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.seconds = 0.0

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self.inner, name)
        if not callable(attr):
            return attr

        def timed(*args: Any, **kw: Any) -> Any:
            t = time.perf_counter()
            try:
                return attr(*args, **kw)
            finally:
                self.seconds += time.perf_counter() - t
        return timed


def study(experiments: int, out: Path, sinks: bool) -> dict[str, float]:
    """Run the paper's study in-process; time the sinks when they are on."""
    from motorid.config import load_config
    from motorid.runner import Runner
    from motorid.session import SessionWriter, write_models
    from motorid.transport import create_transport
    from motorid.viz import RerunSink

    cfg = load_config("paper").with_overrides(experiments=experiments)
    t0 = time.perf_counter()
    transport = create_transport("sim", config=cfg)
    session = rerun = None
    if sinks:
        writer = SessionWriter(out, "sim", cfg.to_dict())
        session = Timed(writer)
        rerun = Timed(RerunSink(writer.path / "recording.rrd"))
    with transport:
        runner = Runner(transport, cfg, sinks=[session, rerun] if sinks else [])
        result = runner.run()
    t_models = time.perf_counter()
    if sinks:
        write_models(writer.path, result.to_dict())
    t_end = time.perf_counter()
    return {"total": t_end - t0, "fit": runner.fit_seconds,
            "session": (session.seconds if session else 0.0) + (t_end - t_models),
            "rerun": rerun.seconds if rerun else 0.0,
            "samples": experiments * cfg.experiment.samples}


def cli_run(out: Path) -> float:
    """Wall time of the command a user types."""
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "motorid", "run", "--sim", "--config",
                    str(REPO / "configs" / "paper.toml"), "--no-viewer", "--quiet",
                    "--out", str(out)], check=True, capture_output=True)
    return time.perf_counter() - t


def main() -> None:
    """Measure and write the results."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="1,000 experiments instead of 10,000")
    args = p.parse_args()
    big = 1000 if args.quick else 10_000
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        wall = cli_run(tmp / "cli")
        study(20, tmp / "warm", sinks=True)  # imports and caches out of the way
        bare = study(200, tmp / "bare", sinks=False)
        full = study(200, tmp / "full", sinks=True)
        large = study(big, tmp / "large", sinks=True)
    rows = []
    for name, r in (("paper study, 200 experiments, no sinks", bare),
                    ("paper study, 200 experiments, session + Rerun", full),
                    (f"{big:,} experiments ({big * 32:,} samples), session + Rerun", large)):
        io = r["session"] + r["rerun"]
        rows.append(
            f"| {name} | {r['total']:.2f} | {r['samples'] / r['total']:,.0f} | "
            f"{r['fit']:.2f} | {r['rerun']:.2f} | {r['session']:.2f} | "
            f"{100 * io / r['total']:.1f} % |")
        print(rows[-1])
    overhead = full["total"] / bare["total"]
    io_full = full["session"] + full["rerun"]
    body = "\n".join([
        f"`motorid run --sim --config configs/paper.toml --no-viewer` (a subprocess: imports, "
        f"200 experiments, fits, report with three PNG plots): **{wall:.2f} s** wall, of "
        f"which Rerun logging and session I/O (measured in-process below) are "
        f"**{io_full:.2f} s = {100 * io_full / wall:.1f} %** (target ≤ 25 %). Most of the "
        "rest is importing numpy/scipy/control/rerun/matplotlib and drawing the plots.",
        "",
        "In-process, the session writer and the Rerun sink timed call by call:",
        "",
        "| run | wall (s) | samples/s | fitting (s) | Rerun logging (s) | session I/O (s) | "
        "Rerun + session share |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
        f"With every sink on, the 200-experiment study takes {overhead:.2f}× the time of the "
        "same study with none (the machine is shared, so single runs vary by ±30 %). The "
        "share column is of the in-process study alone, a stricter measure than the share of "
        "the command's wall time. Rerun costs about 0.15 ms per `send_columns` call whatever "
        "its size, so the recording overlays the first 50 experiments as their own series "
        "and sends every sample in `u/session`, `y/session` in batches of up to 20,000.",
        "Fitting is the per-experiment LS as each experiment ends plus the final pooled "
        "LS/IV/SRIV/OE; the rest is the simulated rig and the runner.",
    ])
    update_section("run", "motorid run --sim", body)
    print(f"CLI wall {wall:.2f} s; sinks overhead ×{overhead:.2f}")


if __name__ == "__main__":
    main()
