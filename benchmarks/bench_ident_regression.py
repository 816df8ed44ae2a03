"""Batched and pooled output error now against an earlier commit, side by side.

Extracts ``motorid/`` of an earlier commit (default ``aad25b8``, the last one before the
fixes for identification on awkward data: initial states after gaps, convergence flags,
scale-invariant thresholds) with ``git archive`` into a temporary folder and times the
same fits with that code and with this checkout's, each in its own subprocess on one
thread, alternately (old, new, new, old, …) for several rounds, so that a load change on
the machine hits both alike. Prints CPU seconds (the process's, not the wall clock) of
each case and the ratio new / old per round and its median.

Cases (the paper's system and step design, σ = 0.012):

- ``fit_each(method="oe")`` on 2,000 experiments × 32 samples (batched Gauss–Newton);
- the same with ``max_iterations=30``, the earlier code's default (the fits it stopped
  there, unconverged, now go on: this row shows the cost of the rest of the changes);
- pooled ``fit(method="oe")`` on the paper's study, 200 experiments × 32 samples;
- ``fit_each(method="sriv")`` on the same 2,000 experiments.

It also compares where the two versions' batched OE fits stop, experiment by experiment:
the cost each reaches (time saved by stopping early is not a saving) and the distance
between their estimates in units of the spread of the 2,000 fits.

Usage::

    python benchmarks/bench_ident_regression.py [--commit aad25b8] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))           # this checkout's motorid, for the cost comparison

WORKER = r"""
import json, sys, time, warnings
import numpy as np
warnings.simplefilter("ignore")
import motorid
from motorid.ident import threads
threads.THREADS = 1
from motorid.ident import Experiment, fit, fit_each
from motorid.ident.study import paper_step_input, paper_true_model

truth = paper_true_model()
rng = np.random.default_rng(0)
u = np.tile(paper_step_input(), (2000, 1))
batch = Experiment(u, truth.simulate(u) + 0.012 * rng.standard_normal(u.shape), 0.1)
study = [Experiment(u[i], batch.y[i], 0.1) for i in range(200)]
repeats = int(sys.argv[1])


def best(fn):
    t_best = float("inf")
    for _ in range(repeats):
        t = time.process_time()
        out = fn()
        t_best = min(t_best, time.process_time() - t)
    return t_best, out


t_oe, oe = best(lambda: fit_each(batch, method="oe"))
t_cap, _ = best(lambda: fit_each(batch, method="oe", max_iterations=30))
t_pool, pool = best(lambda: fit(study, method="oe"))
t_sriv, _ = best(lambda: fit_each(batch, method="sriv"))
iters = getattr(oe, "iterations", None)
print(json.dumps({"motorid": motorid.__file__, "oe_each": t_oe, "oe_pooled": t_pool,
                  "sriv_each": t_sriv, "oe_each_30": t_cap,
                  "oe_each_theta": np.asarray(oe.theta).tolist(),
                  "oe_each_iterations": None if iters is None else float(np.mean(iters)),
                  "oe_pooled_theta": [float(x) for x in pool.theta]}))
"""

CASES = (("oe_each", "OE fit_each, 2,000 × 32"),
         ("oe_each_30", "  the same, ≤ 30 iterations"), ("oe_pooled", "pooled OE, 200 × 32 study"),
         ("sriv_each", "SRIV fit_each, 2,000 × 32"))


def extract(commit: str, into: Path) -> Path:
    """``motorid/`` of ``commit`` under ``into`` (by ``git archive``)."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "motorid"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def run(code: Path, repeats: int) -> dict:
    """One worker run with ``code`` first on the path, on one thread."""
    env = {**os.environ, "PYTHONPATH": str(code), "OMP_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", WORKER, str(repeats)], env=env, check=True,
                         capture_output=True, text=True, cwd=code).stdout
    result = json.loads(out.splitlines()[-1])
    if not result["motorid"].startswith(str(code)):
        raise RuntimeError(f"the worker imported {result['motorid']}, not {code}")
    return result


def _compare_optima(old: np.ndarray, new: np.ndarray) -> None:
    """Print where the two versions' batched OE fits of the same data differ."""
    from motorid.ident import Model
    from motorid.ident.study import paper_step_input, paper_true_model

    truth = paper_true_model()
    u = paper_step_input()
    rng = np.random.default_rng(0)                 # the worker's data
    y = truth.simulate(np.tile(u, (len(old), 1))) + 0.012 * rng.standard_normal(
        (len(old), len(u)))

    def cost(theta: np.ndarray, i: int) -> float:
        e = (y[i] - Model(theta, truth.na, truth.nb, truth.nk, truth.dt).simulate(u))[2:]
        return float(e @ e)

    spread = np.std(new, axis=0)
    dist = np.max(np.abs(old - new) / spread, axis=1)
    differ = np.flatnonzero(dist > 0.01)
    ratio = np.array([cost(old[i], i) / cost(new[i], i) for i in differ])
    print(f"OE fit_each, experiment by experiment: {differ.size} of {len(old)} estimates differ "
          f"by more than 0.01 σ (σ = the spread of the fits), {int(np.sum(dist > 1))} by more "
          f"than 1 σ (largest {dist.max():.2f} σ); of those {differ.size}, the old code's cost "
          f"is higher in {int(np.sum(ratio > 1 + 1e-9))} (up to {ratio.max():.4g}×) and lower "
          f"in {int(np.sum(ratio < 1 - 1e-9))} (down to {ratio.min():.6f}×)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--commit", default="aad25b8", help="the earlier commit (aad25b8)")
    parser.add_argument("--rounds", type=int, default=5, help="old/new pairs (5)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="best of this many fits per case and run (3)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="motorid-old-") as tmp:
        old = extract(args.commit, Path(tmp))
        runs: dict[str, list[dict]] = {"old": [], "new": []}
        for i in range(args.rounds):
            order = ("old", "new") if i % 2 == 0 else ("new", "old")
            for which in order:
                runs[which].append(run(old if which == "old" else ROOT, args.repeats))
            print(f"round {i + 1}/{args.rounds} done", file=sys.stderr, flush=True)
    print(f"CPU seconds, one thread, best of {args.repeats} per run; {args.rounds} rounds "
          f"alternating {args.commit} (old) and this checkout (new)")
    print(f"{'case':28s} {'old (median)':>13s} {'new (median)':>13s} {'new/old per round':>30s}"
          f" {'median':>7s}")
    for key, label in CASES:
        o = [r[key] for r in runs["old"]]
        n = [r[key] for r in runs["new"]]
        ratios = [b / a for a, b in zip(o, n, strict=True)]
        print(f"{label:28s} {statistics.median(o):13.4f} {statistics.median(n):13.4f} "
              f"{' '.join(f'{x:.2f}' for x in ratios):>30s} {statistics.median(ratios):7.2f}")
    _compare_optima(np.array(runs["old"][0]["oe_each_theta"]),
                    np.array(runs["new"][0]["oe_each_theta"]))
    for which in ("old", "new"):
        it = runs[which][0]["oe_each_iterations"]
        print(f"{which}: mean OE iterations per experiment "
              f"{'not recorded' if it is None else f'{it:.2f}'}; pooled OE θ "
              + " ".join(f"{x:.5f}" for x in runs[which][0]["oe_pooled_theta"]))


if __name__ == "__main__":
    main()
