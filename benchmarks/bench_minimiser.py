"""Benchmark of the minimiser of ``mechanics.relax`` (issue 12) at paper size, one core.

    python benchmarks/bench_minimiser.py [--steps 12] [--refs 3] [--repeats 3] [--protocols] [--inputs] [--scale16]

1. States: a paper-size homeostasis (regular tissue, seed 1) and the first 6 t_ref of a
   reconstruction (nu_f* 2, P_f 0.5, as ``bench_protocols.py``) with the default minimiser; the relax
   inputs at the end of the homeostasis and at t = 5 t_ref (cached in benchmarks/out/minimiser_states.pkl).
   (Until issue 29 they were the states of model version 2's projected gradient, the minimiser the
   issue was measured on, which was removed then: docs/performance.md's tables used those.)
2. Each state is relaxed to a stationary point (L-BFGS to residual 1e-3, not timed); then, for each
   tolerance, 10 growth steps (R^3 += 7e-4, one time step of cell growth) along the run's
   own path, lists and warm start carried as in the protocols: median ms per step (first step left
   out; each step's time the best of ``--repeats`` runs of the deterministic path), median
   iterations, median / largest relative KKT residual (``RelaxInfo.residual``), and the
   largest relative excess of the exact energy over a very tight relax (L-BFGS to residual 1e-4)
   from the same input, over the first ``--refs`` steps; and over the very tight relax continued
   from the step's own output (what the step left of the descent in its own basin: on this glassy
   landscape the tight relax from the input may end in another local minimum, docs/performance-history.md);
   and the same excess after the last of the 10 steps (the lag accumulated along the path: each stop
   leaves part of the avalanche-like creep to the next step, docs/performance-history.md).
3. ``--protocols``: the default minimiser through a whole homeostasis and an 80 t_ref reconstruction,
   with the lag of each run's final (written) state: its energy above its very tight relax.
4. ``--inputs``: the default minimiser from every cached input (3 growth steps each): the energy
   excess depends on the start on this glassy landscape, so this gives its distribution.
5. ``--scale16``: growth steps on the 1x and 16x states of bench_mechanics (tiled and fresh random)
   with L-BFGS at residual 0.01, and the cost ratio.

Wall clock on one core (numba kernels are serial); the machine may be shared: medians over the steps,
each step the best of its repeats (the growth paths of 2, 4 and 5; the protocols run once).
Writes benchmarks/out/minimiser.md.
"""

from __future__ import annotations

import argparse
import os
import pickle
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # one core: NumPy's BLAS too
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

from ecmfate import MODEL_VERSION, mechanics, protocols  # noqa: E402
from ecmfate.params import Params  # noqa: E402

OUT = Path(__file__).parent / "out"

CONFIGS = [  # (label, overrides)
    ("lbfgs, residual 0.03", dict(solver_residual_rtol=0.03)),
    ("lbfgs, residual 0.01 (default)", dict(solver_residual_rtol=0.01)),
    ("lbfgs, residual 0.003", dict(solver_residual_rtol=0.003)),
]
DEFAULT = CONFIGS[1][1]
TIGHT = dict(solver_residual_rtol=1e-4, solver_max_iter=3000)


def base_params() -> Params:
    return Params(chi_l=0.1, nu_d=1e-3)


def warm_jit(p: Params) -> None:
    tiny = p.replace(domain_area=144.0, n_fibers=177, N_omega=144, n_cells_target=21, t_homeostasis=0.1,
                     t_reconstruction=0.1)
    h = protocols.homeostasis(tiny, 0)
    protocols.reconstruct(*protocols.injure(h.snapshots[-1], tiny), tiny, 0)


def run_protocols(p: Params, steps: int, label: str) -> tuple[list[str], dict]:
    """Homeostasis (seed 1) and an 80 t_ref reconstruction (nu_f* 2, P_f 0.5) with the minimiser of
    ``p``: wall times, per-step relax statistics, and the relax inputs of ``steps`` consecutive steps at
    the end of the homeostasis and from t = 5 t_ref of the reconstruction."""
    inner = mechanics.relax
    rec = {"k": 0, "lo": 0, "hi": 0, "keep": [], "log": []}

    def wrapped(tissue, params, nl=None):
        if rec["lo"] <= rec["k"] < rec["hi"]:
            rec["keep"].append(tissue.copy())
        rec["k"] += 1
        t0 = time.perf_counter()
        out, info = inner(tissue, params, nl)
        rec["log"].append((time.perf_counter() - t0, info.iterations, info.residual))
        return out, info

    mechanics.relax = wrapped
    rows, states = [], {}
    try:
        n_h = round(p.t_homeostasis / p.dt)
        rec.update(k=0, lo=n_h - steps, hi=n_h, keep=[], log=[])
        t0 = time.perf_counter()
        hom = protocols.homeostasis(p, 1)
        rows.append(("homeostasis 40 t_ref", time.perf_counter() - t0, rec["log"], hom.snapshots[-1]))
        states["homeostasis (end)"] = rec["keep"]
        q = p.replace(nu_f=2.0, P_f=0.5)
        pre, inj = protocols.injure(hom.snapshots[-1], q)
        k5 = round(5.0 / q.dt)
        rec.update(k=0, lo=k5, hi=k5 + steps, keep=[], log=[])
        t0 = time.perf_counter()
        r = protocols.reconstruct(pre, inj, q, 1)
        rows.append((f"reconstruction {q.t_reconstruction:g} t_ref", time.perf_counter() - t0, rec["log"],
                     r.snapshots[-1]))
        states["reconstruction (t = 5)"] = rec["keep"]
    finally:
        mechanics.relax = inner
    lines = []
    tight = p.replace(**{**TIGHT, "solver_max_iter": 20000})
    for name, wall, log, s in rows:
        a = np.array(log)
        E_t = mechanics.relax(s, tight)[1].energy  # the written state's lag: above its very tight relax
        lag = (mechanics.energy(s, p) - E_t) / abs(E_t)
        lines.append(f"| {label} | {name} | {wall:.1f} | {a[:, 0].sum():.1f} | {1e3 * np.median(a[:, 0]):.2f} | "
                     f"{np.median(a[:, 1]):.0f} | {np.median(a[:, 2]):.4f} / {np.percentile(a[:, 2], 99):.4f} | "
                     f"{100 * lag:+.3f} | {s.n_cells} / {s.n_fibers} / {s.n_links} |")
        print(lines[-1], flush=True)
    return lines, states


def capture(p: Params, steps: int) -> dict:
    """States at the end of the homeostasis and at t = 5 t_ref of a reconstruction (the default minimiser,
    seed 1, nu_f* 2, P_f 0.5): the relax inputs of ``steps`` consecutive steps there (cached in
    benchmarks/out/minimiser_states.pkl)."""
    path = OUT / "minimiser_states.pkl"
    q = p.replace(t_reconstruction=6.0)
    key = (MODEL_VERSION, q.physics_json())  # a cache from another model version or stream key is stale
    if path.exists():
        with open(path, "rb") as f:
            got = pickle.load(f)
        if isinstance(got, dict) and got.get("key") == key and len(got["states"]["homeostasis"]) >= steps:
            return got["states"]
    got = run_protocols(q, steps, "default")[1]
    got = {"homeostasis": got["homeostasis (end)"], "reconstruction": got["reconstruction (t = 5)"]}
    OUT.mkdir(exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump({"key": key, "states": got}, f)
    return got


def growth_step(cur, q: Params, nl):
    """One time step of cell growth (R^3 += 7e-4) relaxed with ``q``, lists and warm start carried:
    (relax input, output, RelaxInfo, wall seconds of the relax)."""
    g = cur.copy()
    g.R = np.cbrt(g.R**3 + 7e-4)
    t0 = time.perf_counter()
    out, info = mechanics.relax(g, q, nl)
    return g, out, info, time.perf_counter() - t0


def timed_path(start, q: Params, steps: int, repeats: int):
    """``steps`` growth steps from ``start`` (lists and warm start carried), run ``repeats`` times:
    the path is deterministic (checked: the same iterations each time), so each step's wall time
    is its minimum over the repeats (timeit's rule: the machine's noise only ever adds). Returns
    (wall seconds per step, [(relax input, output, RelaxInfo)] of the first run)."""
    best, path, its0 = None, None, None
    for _ in range(repeats):
        nl, cur, times, run = None, start, [], []
        for _ in range(steps):
            g, cur, info, dt = growth_step(cur, q, nl)
            nl = info.neighbour_lists
            times.append(dt)
            run.append((g, cur, info))
        its = [r[2].iterations for r in run]
        if path is None:
            best, path, its0 = times, run, its
        else:
            if its != its0:
                raise RuntimeError(f"the growth path is not deterministic: iterations {its} vs {its0}")
            best = [min(a, b) for a, b in zip(best, times)]
    return best, path


def bench_steps(p: Params, states: dict, refs: int, steps: int = 10, repeats: int = 3) -> list[str]:
    """From each captured state, first relaxed to a stationary point (L-BFGS, residual 1e-3, not
    timed), ``steps`` growth steps R^3 += 7e-4 (one time step of cell growth) with each tolerance, lists
    and warm start carried (timed by :func:`timed_path`: the best of ``repeats`` runs); the first
    ``refs`` step inputs also relaxed very tightly (the reference energy)."""
    lines = ["| state | minimiser, stopping test | ms per step (median) | iterations (median) | residual median / max "
             "| energy above the tight relax (max, %) | energy above its own tight continuation (max, %) "
             "| after the 10th step: above the tight relax (%) |",
             "|---|---|---|---|---|---|---|---|"]
    prep = p.replace(solver_residual_rtol=1e-3, solver_max_iter=5000)
    for name, sts in states.items():
        s0, info0 = mechanics.relax(sts[-1], prep)
        print(f"{name}: prepared, residual {info0.residual:.2g}, {info0.iterations} iterations", flush=True)
        for label, over in CONFIGS:
            q = p.replace(**over)
            res, its, exc, tight_res, own = [], [], [], [], []
            times, path = timed_path(mechanics.relax(s0, q)[0], q, steps, repeats)
            for k, (g, cur, info) in enumerate(path):  # growth steps along the run's own path
                res.append(info.residual)
                its.append(info.iterations)
                if k < refs or k == steps - 1:  # the same input relaxed very tightly, and this step's output too
                    ti = mechanics.relax(g, p.replace(**TIGHT))[1]
                    Et = ti.energy
                    tight_res.append(ti.residual)
                    Ec = mechanics.relax(cur, p.replace(**TIGHT))[1].energy
                    if k < refs:
                        exc.append((info.energy - Et) / abs(Et))
                        own.append((info.energy - Ec) / abs(Ec))
                    if k == steps - 1:
                        last = (info.energy - Et) / abs(Et)
            lines.append(f"| {name} | {label} | {1e3 * statistics.median(times[1:]):.2f} | "
                         f"{statistics.median(its[1:]):.0f} | "
                         f"{statistics.median(res):.4f} / {max(res):.4f} | {100 * max(exc):+.3f} | "
                         f"{100 * max(own):+.3f} | {100 * last:+.3f} |")
            print(f"   (tight references reached residuals {max(tight_res):.2g} or less)", flush=True)
            print(lines[-1], flush=True)
    return lines


def bench_inputs(p: Params, states: dict, steps: int = 3, repeats: int = 3) -> list[str]:
    """The default minimiser from *every* cached relax input, not only the last: each input relaxed
    to a stationary point (L-BFGS, residual 1e-3, not timed), then ``steps`` growth steps, each
    compared with the very tight relax from its input and with the one continued from its output.
    On this glassy landscape the excess depends on the start (which local minimum, how much creep
    is left), so one input is one sample: the table gives each input's worst step and a summary."""
    lines = ["| state | input | ms per step (median) | iterations (median) | residual max "
             "| above the tight relax (max, %) | above its own tight continuation (max, %) |",
             "|---|---|---|---|---|---|---|"]
    prep = p.replace(solver_residual_rtol=1e-3, solver_max_iter=5000)
    tight = p.replace(**TIGHT)
    summary = []
    for name, sts in states.items():
        exc_all, own_all = [], []
        for i, st in enumerate(sts):
            times, path = timed_path(mechanics.relax(mechanics.relax(st, prep)[0], p)[0], p, steps, repeats)
            its, res, exc, own = [], [], [], []
            for g, cur, info in path:
                its.append(info.iterations)
                res.append(info.residual)
                Et = mechanics.relax(g, tight)[1].energy
                Ec = mechanics.relax(cur, tight)[1].energy
                exc.append((info.energy - Et) / abs(Et))
                own.append((info.energy - Ec) / abs(Ec))
            exc_all += exc
            own_all += own
            lines.append(f"| {name} | {i} | {1e3 * statistics.median(times):.2f} | {statistics.median(its):.0f} | "
                         f"{max(res):.4f} | {100 * max(exc):+.3f} | {100 * max(own):+.3f} |")
            print(lines[-1], flush=True)
        ex, ow = np.array(exc_all), np.array(own_all)
        summary.append(f"- {name}: {len(ex)} steps from {len(sts)} inputs; above the tight relax from the "
                       f"input: median {100 * np.median(ex):+.3f} %, max {100 * ex.max():+.3f} %, "
                       f"{100 * np.mean(ex <= 1e-3):.0f} % of the steps within 0.1 %; above the own "
                       f"continuation: median {100 * np.median(ow):+.3f} %, max {100 * ow.max():+.3f} %, "
                       f"{100 * np.mean(ow <= 1e-3):.0f} % within 0.1 %")
    return lines + [""] + summary


def bench_scale16(p: Params, methods, repeats: int = 3) -> list[str]:
    """Growth steps on the 1x state of bench_mechanics and on its 4 x 4 tiled copy (the same local
    structure at 16x the area: both follow nearly the same path, so the iteration counts match and the
    ratio measures the cost scaling) and on a fresh random 16x state. The iteration counts of
    successive steps vary by 50x (a few steps need hundreds), so the table gives the total over the
    steps (first 2 left out) and the time per iteration as well as the median. Each path is run
    ``repeats`` times and each step's time is its best (:func:`timed_path`; until 2026-12-22 one run,
    whose 1x steps of a few ms moved the ratio by up to +-30 % on a shared machine)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_mechanics import paper_state, tiled

    lines = ["| minimiser | state | steps | 1x: ms per step (median / mean), iterations "
             "| 16x: ms per step (median / mean), iterations | 16x / 1x: total time | per iteration |",
             "|---|---|---|---|---|---|---|"]
    base = paper_state(p, 1)
    prep = p.replace(**DEFAULT, solver_max_iter=5000)
    base = mechanics.relax(base, prep)[0]
    big_r = mechanics.relax(paper_state(p, 16), prep)[0]
    for label, over in methods:
        q = p.replace(**over)
        runs = {}
        for name, t in (("1x", base), ("tiled", tiled(base, 4)), ("fresh random", big_r)):
            ts, path = timed_path(t, q, 10, repeats)
            runs[name] = (ts[2:], [info.iterations for _, _, info in path[2:]])
        t1, i1 = runs["1x"]
        for name in ("tiled", "fresh random"):
            t16, i16 = runs[name]
            med1, mean1 = 1e3 * statistics.median(t1), 1e3 * statistics.mean(t1)
            med16, mean16 = 1e3 * statistics.median(t16), 1e3 * statistics.mean(t16)
            per_it = (sum(t16) / sum(i16)) / (sum(t1) / sum(i1))
            lines.append(f"| {label} | {name} | {len(t1)} | {med1:.1f} / {mean1:.1f}, {sum(i1)} | "
                         f"{med16:.0f} / {mean16:.0f}, {sum(i16)} | {sum(t16) / sum(t1):.1f} | {per_it:.1f} |")
            print(lines[-1], flush=True)
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--refs", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3,
                    help="runs of each timed growth path; a step's time is its best (default 3)")
    ap.add_argument("--protocols", action="store_true", help="also run the minimiser through the protocols")
    ap.add_argument("--scale16", action="store_true")
    ap.add_argument("--inputs", action="store_true",
                    help="also run the default minimiser from every cached relax input (3 steps each)")
    a = ap.parse_args(argv)
    p = base_params()
    warm_jit(p)
    text = ["# Minimiser benchmark", "",
            f"Machine: {platform.machine()}, {os.cpu_count()} cores (shared with other jobs), one numba thread.", ""]
    states = capture(p, a.steps)
    text += bench_steps(p, states, a.refs, repeats=a.repeats) + [""]
    if a.protocols:
        text += ["| minimiser | run | wall (s) | in relax (s) | ms per step (median) | iterations (median) | "
                 "residual median / 99th percentile | final state above its tight relax (%) "
                 "| final cells / fibres / links |",
                 "|---|---|---|---|---|---|---|---|---|"]
        text += run_protocols(p, a.steps, "lbfgs, residual 0.01 (default)")[0]
    if a.inputs:
        text += bench_inputs(p, states, repeats=a.repeats) + [""]
    if a.scale16:
        text += bench_scale16(p, [("lbfgs, residual 0.01", DEFAULT)], repeats=a.repeats) + [""]
    OUT.mkdir(exist_ok=True)
    (OUT / "minimiser.md").write_text("\n".join(text) + "\n")
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
