"""``motorid monitor``'s figures: false alarms, detection delays, memory, CPU.

    python benchmarks/bench_monitor.py false-alarms --hours 24      # no drift, virtual time
    python benchmarks/bench_monitor.py delays --seeds 20            # b +10 %, K −10 %, 2× Fc
    python benchmarks/bench_monitor.py calibration --hours 1        # where d²'s tail comes from
    python benchmarks/bench_monitor.py memory --samples 1e7         # resident memory, flat?
                                                  # (without and with the recording)
    python benchmarks/bench_monitor.py cost                         # CPU per sample at 1 kHz

Everything runs on the uno-drift rig (configs/uno-drift.toml) at the monitor's defaults
(30 s window, 5 s hop, 1/day false alarms, 0.3 V dither on the simulated duty cycle); the
baselines are ``motorid run --sim --config uno-drift`` sessions (20 experiments of 1 s).
It prints its figures; docs/monitoring.md holds the table of the last run.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from motorid.config import load_config  # noqa: E402
from motorid.monitor.baseline import BaselineError, fit_baseline  # noqa: E402
from motorid.monitor.core import Monitor, MonitorSettings  # noqa: E402
from motorid.monitor.profile import SIM_PROFILE, streamed_input  # noqa: E402
from motorid.rig import ParameterDrift  # noqa: E402
from motorid.transport import create_transport  # noqa: E402
from motorid.transport.base import ExperimentRequest  # noqa: E402

DT = 1e-3


def _config(seed: int, drift: tuple[ParameterDrift, ...] = ()):
    cfg = load_config("uno-drift")
    rig = dataclasses.replace(cfg.sim.rig, drift=drift)
    return dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, rig=rig, seed=seed))


def record_baseline(seed: int, out: Path) -> Path:
    """A baseline session of the uno-drift rig with noise seed ``seed``."""
    # the PRBS's seed and the rig's
    text = (REPO / "configs" / "uno-drift.toml").read_text().replace("seed = 1\n",
                                                                      f"seed = {seed}\n")
    toml = out / f"seed{seed}.toml"
    toml.write_text(text)
    sessions = out / f"base{seed}"
    subprocess.run([sys.executable, "-m", "motorid", "run", "--sim", "--config", str(toml),
                    "--out", str(sessions), "--no-plots", "--quiet", "--no-viewer"],
                   check=True, capture_output=True, cwd=REPO)
    (path,) = sessions.iterdir()
    return path


def monitored(cfg, baseline, seconds: float, seed: int, stop_at_alarm: bool = False,
              progress: bool = False):
    """Run the monitor for ``seconds`` of device time; the alarms, the wall time, the
    monitor, and the closest each test came to its threshold (the largest ratio of its
    statistic to its threshold, and when)."""
    monitor = Monitor(baseline, MonitorSettings())
    alarms = []
    closest = {"parameters": (0.0, 0.0), "residuals": (0.0, 0.0)}
    t0 = time.perf_counter()
    with create_transport("sim", config=cfg) as tr:
        req = ExperimentRequest(1, DT, None, None, 10.0,
                                source=streamed_input(SIM_PROFILE, DT, 0.3, 10.0, seed=seed))
        blocks = tr.run(req)
        last = 0.0
        try:
            for block in blocks:
                reports, events = monitor.update(block)
                for r in reports:
                    if r.excited and r.d2 / r.d2_threshold > closest["parameters"][0]:
                        closest["parameters"] = (r.d2 / r.d2_threshold, r.t)
                ratio = monitor.cusum.statistic / monitor.cusum.h
                if ratio > closest["residuals"][0]:
                    closest["residuals"] = (ratio, float(block.t[-1]))
                alarms += [e for e in events if e["event"] == "alarm"]
                if stop_at_alarm and alarms:
                    break
                if progress and block.t[-1] - last >= 3600:
                    last = block.t[-1]
                    print(f"  {block.t[-1] / 3600:.0f} h: {len(alarms)} alarm(s), "
                          f"{time.perf_counter() - t0:.0f} s wall", flush=True)
                if block.t[-1] >= seconds:
                    break
        finally:
            blocks.close()
    return alarms, time.perf_counter() - t0, monitor, closest


def false_alarms(args: argparse.Namespace) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        base = fit_baseline(record_baseline(args.seed, Path(tmp)))
    seconds = args.hours * 3600
    alarms, wall, monitor, closest = monitored(_config(args.seed + 1), base, seconds,
                                               seed=args.seed + 1, progress=True)
    rate = MonitorSettings().false_alarms * 86400
    by = {}
    for a in alarms:
        by[a["test"]] = by.get(a["test"], 0) + 1
    print(f"false alarms: {len(alarms)} in {args.hours:g} simulated hours (no drift) at a "
          f"chosen rate of {rate:g}/day, i.e. {rate * args.hours / 24:.2f} allowed on average; "
          f"by test: {by or 'none'}; {monitor.n_samples} samples in {wall:.0f} s wall")
    for a in alarms:
        print(f"  {a['message']}")
    for test, (ratio, t) in closest.items():
        print(f"  closest to an alarm, the {test} test: {ratio:.2f} of its threshold at "
              f"{t / 3600:.2f} h")


def calibration(args: argparse.Namespace) -> None:
    """Where the parameter test's tail comes from, per baseline (no drift): how close d²
    came to the central χ² threshold of the whole rate (as the monitor had it) and to
    today's; whether the windows' HAC covariance is right (the d² of two windows 30 s apart,
    in which the baseline's error cancels, is χ² if it is: mean d²/q 1); and the baseline's
    error, the windows' pooled estimate minus θ̂₀ in the baseline's σ (``√χ²₆``, about 2.4
    for a baseline whose covariance is right)."""
    from scipy.stats import chi2

    from motorid.monitor.drift import resolved_distance

    rate = MonitorSettings().false_alarms
    for seed in [int(s) for s in args.seeds.split(",")]:
        with tempfile.TemporaryDirectory() as tmp:
            base = fit_baseline(record_baseline(seed, Path(tmp)))
        monitor = Monitor(base, MonitorSettings())
        windows = []
        with create_transport("sim", config=_config(seed + 1000)) as tr:
            req = ExperimentRequest(1, DT, None, None, 10.0, source=streamed_input(
                SIM_PROFILE, DT, 0.3, 10.0, seed=seed + 1000))
            blocks = tr.run(req)
            try:
                for block in blocks:
                    windows += [r for r in monitor.update(block)[0] if r.excited]
                    if block.t[-1] >= args.hours * 3600:
                        break
            finally:
                blocks.close()
        old = max(r.d2 / chi2.isf(rate * monitor.hop_seconds, r.resolved) for r in windows)
        new = max(r.d2 / r.d2_threshold for r in windows)
        step = round(monitor.window_seconds / monitor.hop_seconds)
        pairs = [resolved_distance(a.estimate.theta, a.estimate.covariance, b.estimate.theta,
                                   b.estimate.covariance, monitor.settings.max_ratio)[:2]
                 for a, b in zip(windows[:-step], windows[step:], strict=True)
                 if abs(b.t - a.t - monitor.window_seconds) < 1e-6]
        pairs = [(d2, q) for d2, q in pairs if q]
        ratio = np.mean([d2 / q for d2, q in pairs])
        tail = np.mean([chi2.sf(d2, q) < 0.01 for d2, q in pairs])
        every = windows[::step]
        info = sum(np.linalg.inv(r.estimate.covariance) for r in every)
        pooled = np.linalg.solve(info, sum(np.linalg.solve(r.estimate.covariance,
                                                           r.estimate.theta) for r in every))
        err = pooled - base.theta
        print(f"seed {seed}: {len(windows)} windows in {args.hours:g} h; largest d² / "
              f"threshold: {old:.2f} of the central χ² at the whole rate, {new:.2f} of "
              f"today's; windows 30 s apart: mean d²/q {ratio:.2f}, {100 * tail:.1f} % beyond "
              f"the 1 % point ({len(pairs)} pairs); the baseline's error "
              f"{math.sqrt(err @ np.linalg.solve(base.covariance, err)):.1f} σ", flush=True)


SCENARIOS = (("b +10 %", ParameterDrift("b", 0.10, at=60.0)),
             ("K −10 %", ParameterDrift("K", -0.10, at=60.0)),
             ("Coulomb friction ×2", ParameterDrift("friction", 1.0, at=60.0)))


def delays(args: argparse.Namespace) -> None:
    horizon = 60.0 + args.horizon
    results: dict[str, list[float]] = {name: [] for name, _ in SCENARIOS}
    tests: dict[str, dict[str, int]] = {name: {} for name, _ in SCENARIOS}
    early = 0
    refused = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            try:
                base = fit_baseline(record_baseline(100 + seed, Path(tmp)))
            except BaselineError as e:
                refused.append(seed)
                print(f"  seed {seed}: baseline refused ({e})", flush=True)
                continue
            for name, drift in SCENARIOS:
                alarms, _, _, _ = monitored(_config(200 + seed, (drift,)), base, horizon,
                                         seed=seed, stop_at_alarm=True)
                if alarms and alarms[0]["t"] < drift.at:
                    early += 1
                    alarms = [a for a in alarms if a["t"] >= drift.at]
                delay = alarms[0]["t"] - drift.at if alarms else float("inf")
                results[name].append(delay)
                if alarms:
                    test = alarms[0]["test"]
                    tests[name][test] = tests[name].get(test, 0) + 1
            print(f"  seed {seed}: " + ", ".join(f"{n} {results[n][-1]:.1f} s"
                                                 for n, _ in SCENARIOS), flush=True)
    print(f"\ndetection delay after a step at 60 s, median over "
          f"{args.seeds - len(refused)} seeds (false-alarm rate 1/day; {early} alarm(s) "
          f"before the step; baselines refused: {refused or 'none'}):")
    print("| drift | median delay | range | detected | first alarm by |")
    print("|---|---|---|---|---|")
    for name, _ in SCENARIOS:
        d = results[name]
        found = [x for x in d if np.isfinite(x)]
        med = statistics.median(d)
        print(f"| {name} | {med:.1f} s | {min(d):.1f}–{max(d):.1f} s | "
              f"{len(found)}/{len(d)} within {args.horizon:g} s | "
              f"{', '.join(f'{k} {v}' for k, v in tests[name].items())} |")


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _synthetic_blocks(baseline, n_total: int, block: int = 4096, seed: int = 0):
    """The baseline model's own output plus an encoder-like noise, under the profile and
    dither, in blocks as a transport yields them (cheap to make: the monitor is measured)."""
    from motorid.monitor.regression import RowBuilder
    from motorid.transport.base import SampleBlock

    rng = np.random.default_rng(seed)
    source = streamed_input(SIM_PROFILE, DT, 0.3, 10.0, seed=seed, chunk=block)
    sim = RowBuilder(baseline.structure, baseline.theta)
    k = 0
    while k < n_total:
        u = next(source)
        rows = sim.rows(u, np.zeros(block))
        y = rows.xhat + rng.normal(0.0, 0.45, block)
        # a current (the rig's steady armature current plus the sensor's noise) so that the
        # physical parameters are estimated too, as on a device that measures it
        i = (u - 0.3 * np.sign(u) - 0.1 * y) / 3.0 + rng.normal(0.0, 0.02, block)
        yield SampleBlock(1, k // block, k, (k + np.arange(block)) * DT, u, y, i)
        k += block


def memory(args: argparse.Namespace) -> None:
    """The resident memory of one process per case (RSS is per process), side by side:
    the monitor and its session alone, then with the recording (one part per chunk)."""
    if args.no_rerun or args.with_rerun:
        return memory_case(args)
    lines = {}
    for case in ("--no-rerun", "--with-rerun"):
        print(f"{case[2:]}:", flush=True)
        r = subprocess.run([sys.executable, __file__, "memory", "--samples", args.samples,
                            case], stdout=subprocess.PIPE, text=True, check=True, cwd=REPO)
        print(r.stdout, end="", flush=True)
        lines[case] = r.stdout.strip().splitlines()[-1]
    print("\n".join(["side by side:", *lines.values()]))


def memory_case(args: argparse.Namespace) -> None:
    from motorid.monitor.record import MonitorSession
    from motorid.monitor.viz import MonitorRecording

    n_total = int(float(args.samples))
    with tempfile.TemporaryDirectory() as tmp:
        base = fit_baseline(record_baseline(1, Path(tmp)))
        monitor = Monitor(base, MonitorSettings())
        session = MonitorSession(Path(tmp) / "s", "sim", {}, ["bench"])
        rec = None if args.no_rerun else MonitorRecording(session)
        marks = {int(n_total * f) for f in (0.01, 0.1, 0.25, 0.5, 0.75, 1.0)}
        rss = []
        t0 = time.perf_counter()
        done = 0
        for block in _synthetic_blocks(base, n_total):
            session.block(block)
            if rec is not None:
                rec.block(block, DT)
            reports, events = monitor.update(block)
            for r in reports:
                session.estimate(r, base.structure.names)
                if rec is not None:
                    rec.window(r)
            done += len(block)
            if any(done - len(block) < m <= done for m in marks):
                rss.append((done, _rss_mb()))
                print(f"  {done:>11,} samples: RSS {rss[-1][1]:.1f} MB", flush=True)
        if rec is not None:
            rec.close()
        session.end("complete")
        wall = time.perf_counter() - t0
        disk = sum(p.stat().st_size for p in session.path.rglob("*") if p.is_file())
    first, last = rss[1][1], rss[-1][1]
    n, mb = np.array([r[0] for r in rss[1:]], float), np.array([r[1] for r in rss[1:]])
    slope = np.polyfit(n / 1e6, mb, 1)[0]  # over the marks from the 10 % one on
    what = "without the recording" if rec is None else (
        f"with the recording in {len(rec.parts)} part(s)")
    print(f"memory {what}: RSS {first:.1f} MB after {rss[1][0]:,} samples, {last:.1f} MB "
          f"after {rss[-1][0]:,} ({last - first:+.1f} MB, ratio {last / first:.3f}; "
          f"fitted slope {slope:+.2f} MB per 10^6 samples); {disk / 1e6:.0f} MB on disk; "
          f"{wall:.0f} s wall")


def cost(args: argparse.Namespace) -> None:
    """CPU µs per sample of each part (thread CPU time, so a loaded machine does not inflate
it), measured side by side on the same blocks."""
    from motorid.monitor.record import MonitorSession
    from motorid.monitor.viz import MonitorRecording

    n = int(float(args.samples))
    with tempfile.TemporaryDirectory() as tmp:
        base = fit_baseline(record_baseline(1, Path(tmp)))
        blocks = list(_synthetic_blocks(base, n, block=50))  # 50 ms blocks, as from a device
        monitor = Monitor(base, MonitorSettings())
        session = MonitorSession(Path(tmp) / "s", "sim", {}, ["bench"])
        rec = MonitorRecording(session, physical=True)
        parts = {"estimates and tests": 0.0, "session chunks": 0.0, "Rerun": 0.0}
        c0 = time.process_time()
        for block in blocks:
            a = time.thread_time()
            reports, _ = monitor.update(block)
            b = time.thread_time()
            session.block(block)
            for r in reports:
                session.estimate(r, base.structure.names)
            c = time.thread_time()
            rec.block(block, DT)
            for r in reports:
                rec.window(r)
            d = time.thread_time()
            parts["estimates and tests"] += b - a
            parts["session chunks"] += c - b
            parts["Rerun"] += d - c
        cpu = time.process_time() - c0
        rec.close()
        session.end("complete")
    total = sum(parts.values())
    print(f"CPU of monitoring {n:,} samples in blocks of 50 (one every 50 ms at 1 kHz), "
          "the main thread's CPU time per part, and the process's (Rerun's threads too):")
    for name, s in parts.items():
        print(f"  {name:22s} {s / n * 1e6:6.2f} µs/sample = {s / n * 1e3 * 100:.2f} % of a "
              "core at 1 kHz")
    print(f"  {'total, main thread':22s} {total / n * 1e6:6.2f} µs/sample = "
          f"{total / n * 1e3 * 100:.2f} % of a core at 1 kHz; process CPU "
          f"{cpu / n * 1e3 * 100:.2f} %")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    f = sub.add_parser("false-alarms")
    f.add_argument("--hours", type=float, default=24.0)
    f.add_argument("--seed", type=int, default=1,
                   help="the baseline's seed; the monitored run has the next")
    d = sub.add_parser("delays")
    d.add_argument("--seeds", type=int, default=20)
    d.add_argument("--first-seed", type=int, default=0)
    d.add_argument("--horizon", type=float, default=600.0,
                   help="s after the step without an alarm that count as not detected")
    m = sub.add_parser("memory")
    m.add_argument("--samples", default="1e7")
    m.add_argument("--no-rerun", action="store_true",
                   help="only the case without the recording (default: both, side by side)")
    m.add_argument("--with-rerun", action="store_true",
                   help="only the case with the recording")
    k = sub.add_parser("calibration")
    k.add_argument("--hours", type=float, default=1.0)
    k.add_argument("--seeds", default="1,3,5,7", help="baseline seeds, comma-separated")
    c = sub.add_parser("cost")
    c.add_argument("--samples", default="3e5")
    args = p.parse_args()
    {"false-alarms": false_alarms, "delays": delays, "memory": memory, "cost": cost,
     "calibration": calibration}[args.what](args)


if __name__ == "__main__":
    main()
