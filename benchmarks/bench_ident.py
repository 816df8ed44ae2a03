"""Identification speed and accuracy, measured side by side in one run.

    python benchmarks/bench_ident.py               # full size, rewrites docs/performance.md#ident
    python benchmarks/bench_ident.py --print-only  # full size, prints only
    python benchmarks/bench_ident.py --quick       # smaller, prints only
    python benchmarks/bench_ident.py --section physical [--quick] [--figure]
                                                   # the physical model alone, prints only

Only the full run (or ``--figure``) rewrites docs/images/emps_physical.png.

Compared on the same data in the same process (best of several interleaved repeats):

1. ARX on the paper's setup (2nd order, 32-sample steps): a Python loop of
   ``np.linalg.lstsq``, plain batched normal equations in numpy (``np.linalg.solve``), and
   ``motorid.ident.fit_each`` on one 2-D ``Experiment`` (validation and ``ModelBatch`` included).
   ``fit_each`` shares a large batch over ``os.cpu_count()`` threads
   (:mod:`motorid.ident.threads`); the loop and the numpy variant run in one thread (BLAS is
   pinned to one thread here), and the output says so.
2. Output error per experiment: a Python loop of ``scipy.optimize.least_squares`` (the
   reference OE fit), against batched ``fit_each(method="sriv"|"oe")``.
3. One record of 1e6 samples: ``fit(method="arx")`` against ``fit(method="oe")``.
4. Accuracy: MSE / trace(CRB) of every estimator on the paper's Monte Carlo study.
5. Lost samples: the paper's study with one sample lost in 10 % of the experiments, pooled
   OE with the initial state of every piece after a gap estimated, against the same pieces
   simulated from rest; MSE / trace(CRB of the complete design), target ≤ 1.5.
6. The physical model (:func:`motorid.ident.physical.fit_physical`): the EMPS fit (24,841
   samples, direction-dependent friction) and its validation against the linear OE model;
   200 paper-sized experiments pooled; both against a plain ``scipy.optimize.least_squares``
   with finite differences on the same problem; the coverage of ±2σ on the Uno rig.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402
from scipy.signal import lfilter  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _report import update_section  # noqa: E402

from motorid.ident import DEFAULT_METHOD, Experiment, fit, fit_each  # noqa: E402
from motorid.ident import threads as ident_threads  # noqa: E402
from motorid.ident.arx import PARALLEL_MIN  # noqa: E402
from motorid.ident.crb import cramer_rao_bound  # noqa: E402
from motorid.ident.study import paper_step_input, paper_study, paper_true_model  # noqa: E402


def best_of(fn, repeats: int) -> float:
    """Smallest wall-clock time of ``repeats`` calls (the machine is shared)."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def paper_batch(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    truth = paper_true_model()
    u = np.tile(paper_step_input(), (n, 1))
    y = truth.simulate(u) + 0.012 * rng.standard_normal(u.shape)
    return u, y


def lstsq_loop(u: np.ndarray, y: np.ndarray) -> np.ndarray:
    out = np.empty((len(u), 4))
    for i in range(len(u)):
        phi = np.column_stack([-y[i, 1:-1], -y[i, :-2], u[i, 1:-1], u[i, :-2]])
        out[i] = np.linalg.lstsq(phi, y[i, 2:], rcond=None)[0]
    return out


def numpy_normal_equations(u: np.ndarray, y: np.ndarray) -> np.ndarray:
    phi = np.stack([-y[:, 1:-1], -y[:, :-2], u[:, 1:-1], u[:, :-2]], axis=2)
    gram = np.einsum("gki,gkj->gij", phi, phi)
    rhs = np.einsum("gki,gk->gi", phi, y[:, 2:])
    return np.linalg.solve(gram, rhs[..., None])[..., 0]


def oe_least_squares_loop(u: np.ndarray, y: np.ndarray, start: np.ndarray) -> np.ndarray:
    """The reference: one ``scipy.optimize.least_squares`` OE fit per experiment."""
    out = np.empty_like(start)
    for i in range(len(u)):
        ui, yi = u[i], y[i]

        def residual(th, ui=ui, yi=yi):
            return (yi - lfilter([0.0, th[2], th[3]], [1.0, th[0], th[1]], ui))[2:]

        def jac(th, ui=ui):
            a = [1.0, th[0], th[1]]
            w = lfilter([1.0], a, ui)
            ys = lfilter([0.0, th[2], th[3]], a, ui)
            v = lfilter([1.0], a, ys)
            cols = [-np.r_[0.0, v[:-1]], -np.r_[0.0, 0.0, v[:-2]], np.r_[0.0, w[:-1]],
                    np.r_[0.0, 0.0, w[:-2]]]
            return -np.column_stack(cols)[2:]

        out[i] = least_squares(residual, start[i], jac=jac, method="lm").x
    return out


def lost_sample_study(repetitions: int, lost_share: float = 0.1, n_experiments: int = 200,
                      sigma: float = 0.012, seed: int = 0) -> dict[str, float]:
    """Pooled OE on the paper's study where ``lost_share`` of the experiments lose a sample.

    Every experiment that loses one (at k = 1 … 30, uniformly) is split there into two
    pieces, as the runner records it; pieces of 6 samples or fewer cannot be fitted and are
    left out (as ``motorid.analysis`` does). Returns the MSE over ``trace(CRB)`` of the
    complete design, with the pieces after a gap fitted from their estimated initial state
    (``"estimated"``) and, for contrast, simulated as if at rest (``"from_rest"``).
    """
    truth = paper_true_model()
    u = paper_step_input()
    crb = cramer_rao_bound(truth, [u] * n_experiments, sigma)
    rng = np.random.default_rng(seed)
    errors: dict[str, list[np.ndarray]] = {"estimated": [], "from_rest": []}
    for _ in range(repetitions):
        y = truth.simulate(np.tile(u, (n_experiments, 1)))
        y = y + sigma * rng.standard_normal(y.shape)
        hit = set(rng.choice(n_experiments, int(round(lost_share * n_experiments)),
                             replace=False).tolist())
        pieces = {"estimated": [], "from_rest": []}
        for i in range(n_experiments):
            bounds = [(0, 32)]
            if i in hit:
                k = int(rng.integers(1, 31))
                bounds = [(0, k), (k + 1, 32)]
            for a, b in bounds:
                if b - a > 6:
                    pieces["estimated"].append(Experiment(u[a:b], y[i, a:b], 0.1,
                                                          at_rest=a == 0))
                    pieces["from_rest"].append(Experiment(u[a:b], y[i, a:b], 0.1))
        for name, data in pieces.items():
            errors[name].append(fit(data, method="oe").theta - truth.theta)
    out = {}
    std = np.sqrt(np.diag(crb))
    for name, errs in errors.items():
        e = np.array(errs)
        out[name] = float(np.mean(np.sum(e**2, axis=1)) / np.trace(crb))
        out[f"{name}_bias"] = float(np.max(np.abs(e.mean(axis=0) / std)))
    return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line (``argv`` defaults to ``sys.argv[1:]``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes; do not write docs")
    parser.add_argument("--print-only", action="store_true",
                        help="full sizes, but print only (docs/performance.md and "
                        "docs/images/emps_physical.png untouched)")
    parser.add_argument("--section", choices=("all", "physical"), default="all",
                        help="run every section (default) or only the physical model's "
                        "(section 6; prints only)")
    parser.add_argument("--figure", action="store_true",
                        help="(re)write docs/images/emps_physical.png, which otherwise only "
                        "the full run writes")
    return parser.parse_args(argv)


def writes_figure(args: argparse.Namespace) -> bool:
    """Whether this run rewrites docs/images/emps_physical.png: ``--figure``, or the full run
    (the one that also rewrites docs/performance.md)."""
    return args.figure or not (args.quick or args.print_only or args.section != "all")


def main() -> None:
    args = parse_args()
    figure = writes_figure(args)
    if args.section == "physical":
        only: list[str] = []
        physical_section(args.quick, only, [], figure=figure)
        print("\n".join(only))
        return
    rng = np.random.default_rng(0)
    warnings.simplefilter("ignore", RuntimeWarning)
    repeats = 3 if args.quick else 5
    rows: list[tuple[str, str]] = []
    lines: list[str] = []

    # 1. batched ARX ---------------------------------------------------------------------
    n_batch = 20_000 if args.quick else 100_000
    n_loop = 1_000 if args.quick else 3_000
    u, y = paper_batch(n_batch, rng)
    t_loop = t_ne = t_batch = t_one = float("inf")
    threads = ident_threads.THREADS
    for _ in range(repeats):          # interleaved, so that load changes hit all alike
        t_loop = min(t_loop, best_of(lambda: lstsq_loop(u[:n_loop], y[:n_loop]), 1) / n_loop)
        t_ne = min(t_ne, best_of(lambda: numpy_normal_equations(u, y), 1) / n_batch)
        t_batch = min(t_batch, best_of(lambda: fit_each(Experiment(u, y, 0.1)), 1) / n_batch)
        ident_threads.THREADS = 1
        try:
            t_one = min(t_one, best_of(lambda: fit_each(Experiment(u, y, 0.1)), 1) / n_batch)
        finally:
            ident_threads.THREADS = threads
    batch = fit_each(Experiment(u, y, 0.1))
    np.testing.assert_allclose(batch.theta[:n_loop], lstsq_loop(u[:n_loop], y[:n_loop]),
                               atol=1e-8)
    lines.append(f"ARX, {n_batch} experiments × 32 samples (2nd order):")
    lines.append(f"  lstsq loop                 {1 / t_loop:12,.0f} fits/s")
    lines.append(f"  numpy normal equations     {1 / t_ne:12,.0f} fits/s  "
                 f"({t_loop / t_ne:.0f}× the loop)")
    lines.append(f"  motorid fit_each (arx)     {1 / t_batch:12,.0f} fits/s  "
                 f"({t_loop / t_batch:.0f}× the loop; target ≥ 60×, ≥ 1 M fits/s)")
    lines.append(f"  motorid fit_each, 1 thread {1 / t_one:12,.0f} fits/s  "
                 f"({t_loop / t_one:.0f}× the loop)")
    used = threads if n_batch >= PARALLEL_MIN else 1
    threads_note = (f"fit_each uses {used} thread{'s' if used > 1 else ''} "
                    f"(os.cpu_count() = {os.cpu_count()}); the lstsq loop and the numpy normal "
                    "equations are single-threaded (BLAS pinned to one thread)")
    lines.append(f"  ({threads_note})")
    rows += [("ARX: Python loop of `np.linalg.lstsq`", f"{1 / t_loop:,.0f} fits/s"),
             ("ARX: numpy batched normal equations", f"{1 / t_ne:,.0f} fits/s "
              f"({t_loop / t_ne:.0f}× loop)"),
             ("ARX: `fit_each` on a 2-D Experiment (ModelBatch included)",
              f"{1 / t_batch:,.0f} fits/s (**{t_loop / t_batch:.0f}× loop**)"),
             ("ARX: the same, `motorid.ident.threads.THREADS = 1`",
              f"{1 / t_one:,.0f} fits/s ({t_loop / t_one:.0f}× loop)")]

    # 2. batched SRIV / OE vs a least_squares loop --------------------------------------
    n_oe = 2_000 if args.quick else 10_000
    n_ref = 100 if args.quick else 300
    u, y = paper_batch(n_oe, rng)
    start = fit_each(Experiment(u[:n_ref], y[:n_ref], 0.1), method="arx").theta
    t_ref = best_of(lambda: oe_least_squares_loop(u[:n_ref], y[:n_ref], start), 2) / n_ref
    t_sriv = best_of(lambda: fit_each(Experiment(u, y, 0.1), method="sriv"), repeats) / n_oe
    t_oe = best_of(lambda: fit_each(Experiment(u, y, 0.1), method="oe"), repeats) / n_oe
    lines.append(f"Output error, {n_oe} experiments × 32 samples:")
    lines.append(f"  least_squares loop (OE)    {1 / t_ref:12,.0f} fits/s")
    lines.append(f"  motorid fit_each (sriv)    {1 / t_sriv:12,.0f} fits/s  "
                 f"({t_ref / t_sriv:.0f}× the loop)")
    lines.append(f"  motorid fit_each (oe)      {1 / t_oe:12,.0f} fits/s  "
                 f"({t_ref / t_oe:.0f}× the loop; target ≥ 20,000 fits/s)")
    rows += [("OE: Python loop of `scipy.optimize.least_squares`", f"{1 / t_ref:,.0f} fits/s"),
             ("SRIV: `fit_each(method=\"sriv\")`", f"{1 / t_sriv:,.0f} fits/s "
              f"({t_ref / t_sriv:.0f}× loop)"),
             ("OE: `fit_each(method=\"oe\")`", f"{1 / t_oe:,.0f} fits/s "
              f"(**{t_ref / t_oe:.0f}× loop**)")]

    # 3. one long record ------------------------------------------------------------------
    n_long = 200_000 if args.quick else 1_000_000
    truth = paper_true_model()
    u1 = np.repeat(rng.choice([-1.0, 1.0], n_long // 10), 10)
    y1 = truth.simulate(u1) + 0.02 * rng.standard_normal(n_long)
    e1 = Experiment(u1, y1, 0.1)
    t_ls = t_long = float("inf")
    for _ in range(repeats):
        t_ls = min(t_ls, best_of(lambda: fit(e1, method="arx"), 1))
        t_long = min(t_long, best_of(lambda: fit(e1, method="oe"), 1))
    m_oe = fit(e1, method="oe")
    lines.append(f"One record of {n_long:,} samples:")
    lines.append(f"  fit(method='arx')          {t_ls:8.3f} s")
    lines.append(f"  fit(method='oe')           {t_long:8.3f} s  ({t_long / t_ls:.1f}× LS; "
                 "target ≤ 5×)")
    lines.append(f"  OE error / std: {np.round((m_oe.theta - truth.theta) / m_oe.theta_std, 2)}")
    rows += [(f"LS, one record of {n_long:,} samples", f"{t_ls:.3f} s"),
             ("OE, the same record", f"{t_long:.3f} s (**{t_long / t_ls:.1f}× LS**)")]

    # 4. accuracy on the paper's study ----------------------------------------------------
    reps = 50 if args.quick else 200
    start_t = time.perf_counter()
    table = paper_study(n_experiments=200, repetitions=reps, seed=0)
    t_study = time.perf_counter() - start_t
    lines.append(str(table))
    lines.append(f"  ({t_study:.1f} s; default estimator {DEFAULT_METHOD!r}: MSE/CRB "
                 f"{table['OE pooled'].mse_over_crb:.2f}, target ≤ 1.1)")

    # 5. lost samples ---------------------------------------------------------------------
    reps_lost = 30 if args.quick else 100
    start_t = time.perf_counter()
    lost = lost_sample_study(reps_lost)
    t_lost = time.perf_counter() - start_t
    lines.append(f"Lost samples: the paper's study with one sample lost in 10 % of the "
                 f"experiments, {reps_lost} repetitions ({t_lost:.1f} s):")
    lines.append(f"  OE pooled, initial state after a gap estimated  MSE/CRB "
                 f"{lost['estimated']:8.2f}  (largest bias {lost['estimated_bias']:.2f} σ; "
                 "target ≤ 1.5)")
    lines.append(f"  OE pooled, every piece simulated from rest      MSE/CRB "
                 f"{lost['from_rest']:8.2f}  (largest bias {lost['from_rest_bias']:.2f} σ)")
    rows += [("OE, 10 % of the paper's experiments lose a sample (initial state estimated)",
              f"MSE/CRB **{lost['estimated']:.2f}** (pieces simulated from rest: "
              f"{lost['from_rest']:.0f})")]
    # 6. the physical model ------------------------------------------------------------------
    physical_section(args.quick, lines, rows, figure=figure)

    print("\n".join(lines))
    if args.quick or args.print_only:
        return
    body = ["| measurement | result |", "|---|---|"]
    body += [f"| {name} | {value} |" for name, value in rows]
    body.append("")
    body.append(f"The paper's study ({reps} Monte Carlo repetitions × 200 step experiments × "
                f"32 samples, σ = 0.012, in {t_study:.1f} s):")
    body.append("")
    body.append(table.to_markdown())
    body.append("")
    body.append("Targets: batched ARX ≥ 60× the lstsq loop (≥ 1 M fits/s); batched SRIV/OE "
                "≥ 20,000 fits/s; a 1e6-sample OE fit ≤ 5× the LS fit; MSE/trace(CRB) ≤ 1.1 for "
                f"the default estimator (`{DEFAULT_METHOD}`). Times are the best of "
                f"{repeats} interleaved repeats on a shared machine, BLAS single-threaded; "
                "reproduce with `python benchmarks/bench_ident.py`.")
    body.append("")
    body.append(f"Threads: {threads_note}. The headline ARX ratio therefore compares {used} "
                "cores with one; the one-thread row compares one core with one.")
    update_section("ident", "Identification (`motorid.ident`)", "\n".join(body))
    print("\nwrote the ident section of docs/performance.md")


# -- 5. the physical model ----------------------------------------------------------------------

EMPS_ERROR = "relative error ‖v − v̂‖ / ‖v‖ of the velocity simulated from vir alone, from rest"


def _timed(fn, repeats: int) -> tuple[float, float, object]:
    """Best wall and CPU seconds of ``repeats`` calls, and the last result."""
    wall = cpu = float("inf")
    out = None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall = min(wall, time.perf_counter() - w0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu, out


def _finite_difference_fit(structure, experiments, known: dict):
    """The same output-error problem with a plain ``least_squares`` and finite differences:
    the same start (computed inside, as fit_physical does), simulation, bounds and weights,
    the Jacobian by ``jac="2-point"``; returns the point and the simulations it ran."""
    from motorid.ident.physical.simulate import simulate_structure

    start = _physical_start(structure, experiments, known)
    free = [n for n in structure.parameters if n not in known]
    scale = np.array([abs(start[n]) or 1.0 for n in free])
    u = np.array([e.u for e in experiments])
    y = np.array([e.y for e in experiments])
    dt = experiments[0].dt
    w = float(np.sqrt(np.mean(y ** 2)))

    def residuals(x):
        p = {**start, **known, **dict(zip(free, x * scale, strict=True))}
        return ((y - simulate_structure(structure, p, u, dt).speed())[:, 1:] / w).ravel()

    lower = np.array([0.0 if structure.info[n].sign != "any" else -np.inf for n in free])
    x0 = np.array([start[n] for n in free]) / scale
    res = least_squares(residuals, x0, jac="2-point", bounds=(lower, np.inf), method="dogbox",
                        x_scale="jac", ftol=1e-10, xtol=1e-10, gtol=1e-10, max_nfev=200)
    # a 2-point Jacobian costs one simulation per parameter (not counted in res.nfev)
    return {**known, **dict(zip(free, res.x * scale, strict=True))}, \
        int(res.nfev + res.njev * len(free))


def _physical_start(structure, experiments, known):
    from motorid.ident.physical import estimate

    items = list(experiments)
    return estimate._start(items, estimate._batches(items), structure, known, False)


def emps_figure(t, v, v_linear, v_physical, err_linear: float, err_physical: float,
                path: Path | None = None) -> Path:
    """The EMPS validation set: measured velocity, the linear OE model and the friction
    model, simulated from vir alone (the whole record, and a reversal up close)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    path = path or Path(__file__).resolve().parent.parent / "docs" / "images" / \
        "emps_physical.png"
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6))
    zoom = (t > 9.0) & (t < 13.0)
    for ax, sel in ((a1, slice(None)), (a2, zoom)):
        ax.plot(t[sel], v[sel], color="k", lw=1.2, label="measured (dqm/dt)")
        ax.plot(t[sel], v_linear[sel], color="tab:purple", lw=1, ls="--",
                label=f"linear OE (1, 1, 1): {100 * err_linear:.1f} %")
        ax.plot(t[sel], v_physical[sel], color="tab:orange", lw=1,
                label=f"physical, direction-dependent friction: {100 * err_physical:.1f} %")
        ax.set_ylabel("velocity (m/s)")
        ax.grid(alpha=0.3)
    a1.set_title("EMPS validation set (DATA_EMPS_PULSES), velocity simulated from vir alone")
    a1.legend(fontsize=8, loc="lower left")
    a2.set_xlabel("time (s)")
    a2.set_title("9–13 s up close: after each zero crossing the linear model misses the level, "
                 "the friction model holds it", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def compare_cpu(fd_cpu: float, cpu: float) -> str:
    """The CPU ratio of the finite-difference fit and ``fit_physical``, said the right way
    round: "2.9× less CPU than finite differences" or "finite differences are 1.5× faster
    here"."""
    if fd_cpu >= cpu:
        return f"{fd_cpu / cpu:.1f}× less CPU than finite differences"
    return f"finite differences are {cpu / fd_cpu:.1f}× faster here"


def physical_section(quick: bool, lines: list[str], rows: list[tuple[str, str]],
                     figure: bool = False) -> None:
    """The physical estimator: speed on the EMPS and the paper's setup, against finite
    differences, and the ±2σ coverage on the Uno rig; appends to ``lines`` and ``rows``;
    ``figure`` rewrites docs/images/emps_physical.png."""
    import dataclasses

    from motorid import ident
    from motorid.config import load_config
    from motorid.datasets import EMPS_GTAU, read_dataset
    from motorid.ident.physical import Structure, fit_physical, simulate_physical
    from motorid.rig import MotorRig

    repeats = 2 if quick else 3
    # the EMPS: fit on DATA_EMPS, validate on DATA_EMPS_PULSES -------------------------------
    est, val = read_dataset("emps"), read_dataset("emps-pulses")
    dt = float(np.median(np.diff(est["t"])))
    v_est, v_val = np.gradient(est["qm"], est["t"]), np.gradient(val["qm"], val["t"])
    e_est = Experiment(est["vir"], v_est, dt)
    emps = Structure("mechanical", friction="asymmetric", input_gain=EMPS_GTAU, motion="linear")
    wall, cpu, model = _timed(lambda: fit_physical(e_est, emps), repeats)
    lin = ident.fit(e_est, method="oe", na=1, nb=1, nk=1)
    err_phys = np.linalg.norm(v_val - model.simulate(val["vir"])) / np.linalg.norm(v_val)
    err_lin = np.linalg.norm(v_val - lin.simulate(val["vir"])) / np.linalg.norm(v_val)
    fd_wall, fd_cpu, (fd_point, fd_nfev) = _timed(
        lambda: _finite_difference_fit(emps, [e_est], {}), 1)
    fd_err = np.linalg.norm(v_val - simulate_physical(emps, fd_point, val["vir"], dt)) / \
        np.linalg.norm(v_val)
    evals = model.fit["evaluations"]
    lines.append(f"Physical model, EMPS ({e_est.n_samples:,} samples, direction-dependent "
                 "friction):")
    lines.append(f"  fit_physical (sensitivities)   {cpu:7.3f} s CPU, {wall:.3f} s wall, "
                 f"{evals} simulations (target ≤ 2 s)")
    lines.append(f"  least_squares, 2-point FD      {fd_cpu:7.3f} s CPU, {fd_wall:.3f} s wall, "
                 f"{fd_nfev} simulations (fit_physical: {compare_cpu(fd_cpu, cpu)})")
    lines.append(f"  validation on DATA_EMPS_PULSES ({EMPS_ERROR}):")
    lines.append(f"    linear OE (1, 1, 1)          {100 * err_lin:6.2f} %  (about 18 %)")
    lines.append(f"    physical, fit_physical       {100 * err_phys:6.2f} %  (target ≤ 6 %)")
    lines.append(f"    physical, FD least_squares   {100 * fd_err:6.2f} %")
    if figure:
        emps_figure(val["t"], v_val, lin.simulate(val["vir"]), model.simulate(val["vir"]),
                    err_lin, err_phys)
        lines.append("  (figure: docs/images/emps_physical.png)")
    rows += [("Physical, EMPS fit (24,841 samples, asymmetric friction)",
              f"{cpu:.2f} s CPU ({wall:.2f} s wall), {evals} simulations; `least_squares` "
              f"with finite differences {fd_cpu:.2f} s CPU ({fd_wall:.2f} s wall), "
              f"{fd_nfev} simulations: **{compare_cpu(fd_cpu, cpu)}**"),
             ("Physical, EMPS validation error (velocity from vir, DATA_EMPS_PULSES)",
              f"**{100 * err_phys:.2f} %** against {100 * err_lin:.2f} % for linear OE")]

    # 200 paper-sized experiments (32 samples, h = 0.1 s, a unit step), pooled ---------------
    truth = {"R": 1.348, "L": 0.5, "K": 0.1, "J": 0.01, "b": 0.178, "Fc": 0.004}
    rng = np.random.default_rng(0)
    u = np.tile(np.r_[0.0, np.ones(31)], (200, 1))
    for name, st, known in (
            ("linear motor, R and L known", Structure(), {"R": 1.348, "L": 0.5}),
            ("Coulomb friction, R known", Structure(friction="coulomb"), {"R": 1.348})):
        clean = simulate_physical(st, {n: truth[n] for n in st.parameters}, u, 0.1)
        y = clean + 0.03 * 0.4 * rng.standard_normal(u.shape)
        exps = [Experiment(a, b, 0.1) for a, b in zip(u, y, strict=True)]
        w, c, m = _timed(lambda st=st, exps=exps, known=known: fit_physical(exps, st, known),
                         repeats)
        fw, fc, (_fp, fn) = _timed(
            lambda st=st, exps=exps, known=known: _finite_difference_fit(st, exps, known), 1)
        lines.append(f"Physical model, 200 paper-sized experiments pooled ({name}):")
        lines.append(f"  fit_physical                   {c:7.3f} s CPU, {w:.3f} s wall, "
                     f"{m.fit['evaluations']} simulations (target ≤ 1 s)")
        lines.append(f"  least_squares, 2-point FD      {fc:7.3f} s CPU, {fw:.3f} s wall, "
                     f"{fn} simulations (fit_physical: {compare_cpu(fc, c)})")
        rows.append((f"Physical, 200 paper-sized experiments pooled ({name})",
                     f"{c:.3f} s CPU ({w:.3f} s wall), {m.fit['evaluations']} simulations; "
                     f"finite differences {fc:.3f} s CPU ({fw:.3f} s wall), {fn} simulations: "
                     f"**{compare_cpu(fc, c)}**"))

    # coverage on the Uno rig: speed (encoder) and a known R --------------------------------
    cfg = load_config("uno-physical")
    seeds = 20 if quick else 100
    st = Structure(friction="coulomb", deadzone=True, measurement="mean_speed")
    true = {"R": 3.0, "L": 1.5e-3, "K": 0.1, "J": 2e-4, "b": 1e-5, "Fc": 0.02, "u_dz": 0.3}
    z: dict[str, list[float]] = {}
    t0 = time.perf_counter()
    for seed in range(seeds):
        rig = MotorRig(cfg.sim.motor, 1e-3, cfg.sim.rig, seed=seed)
        exc = dataclasses.replace(cfg.excitation, seed=1 + seed % 50)
        exps = []
        for e in range(3):
            uu = rig.applied_voltage(exc.generate(1000, 1e-3))
            if e:
                rig.rest(0.5)
            rig.start_experiment()
            exps.append(Experiment(uu, rig.measure(uu), 1e-3))
        m = fit_physical(exps, st, known={"R": 3.0}, true=true)
        for q in m.quantities():
            if q.status == "estimated" and q.z is not None:
                z.setdefault(q.name, []).append(q.z)
    seconds = time.perf_counter() - t0
    lines.append(f"Physical model, Uno rig (friction 0.02 N·m, dead zone 0.3 V), speed from the "
                 f"encoder and a known R, {seeds} seeds ({seconds:.0f} s): share within 2σ of "
                 "the truth (target ≥ 90 %)")
    cover = []
    for name, values in z.items():
        share = 100 * np.mean(np.abs(values) < 2)
        lines.append(f"  {name:16s} {share:5.1f} %  (determined in {len(values)} of {seeds})")
        cover.append(f"{name} {share:.0f} %")
    rows.append((f"Physical, Uno rig, speed and known R: share within 2σ ({seeds} seeds)",
                 ", ".join(cover)))


if __name__ == "__main__":
    main()
