"""Benchmark of ecmfate.mechanics on paper-size states.

    python benchmarks/bench_mechanics.py [--quick]

Builds the paper-size state (1600 random fibres, crossings linked with probability 0.4,
190 non-overlapping cells at R_max, |Omega| = 1300) and the same at 4x and 16x the area at
equal density, relaxes each once, then measures:

* one energy + gradient evaluation (numba, over Verlet lists) and, at 1x, the NumPy
  reference over all pairs; their ratio; elementary pair terms per second;
* ``relax`` from a perturbed state (cells grown by 1 %, every position jittered by 1e-3);
* ``relax`` after one growth step of the simulation (R^3 += 7e-4), the warm path of a time
  step, averaged over a few steps;
* time ratios against the area ratio.

Prints a table and writes it as markdown to benchmarks/out/mechanics.md. Timings are wall
clock on one core (numba kernels are serial); on a shared machine they are noisy: each is
the best (gradient) or the median (relax) of several runs.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # one core: NumPy's BLAS too
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

from ecmfate import mechanics as M  # noqa: E402
from ecmfate.neighbours import crossing_pairs, pairs_within  # noqa: E402
from ecmfate.params import Params  # noqa: E402
from ecmfate.state import Tissue, wrap_positions  # noqa: E402


def paper_state(params: Params, scale: int, seed: int = 0) -> Tissue:
    """Random fibres and links (probability 0.4 per crossing), cells at R_max placed at random
    without overlap (random sequential addition), in a box of area scale * |Omega|."""
    rng = np.random.default_rng(seed)
    L = float(np.sqrt(params.domain_area * scale))
    m, n = params.n_fibers * scale, params.n_cells_target * scale
    Y = rng.uniform(-L / 2, L / 2, (m, 2))
    theta = rng.uniform(-np.pi / 2, np.pi / 2, m)
    R = params.R_max
    X = np.zeros((0, 2))
    while len(X) < n:
        cand = rng.uniform(-L / 2, L / 2, (4 * (n - len(X)), 2))
        for x in cand:
            if len(X):
                d = X - x
                d -= L * np.round(d / L)
                if np.min(d[:, 0] ** 2 + d[:, 1] ** 2) < (2 * R) ** 2:
                    continue
            X = np.vstack([X, x])
            if len(X) == n:
                break
    assert len(pairs_within(wrap_positions(X, L), L, 2 * R * 0.999)) == 0
    t = Tissue(box_length=L, X=X, R=np.full(n, R), eta=np.zeros(n), Y=Y, theta=theta, W_cell=np.full(m, np.nan))
    pairs, s, tt = crossing_pairs(Y, theta, params.L_f, L)
    take = rng.random(len(pairs)) < 0.4
    t.add_links(pairs[take], np.stack([s[take], tt[take]], 1))
    t.W_cell = M.cell_fiber_strength(t, params)
    return t


def tiled(t: Tissue, k: int) -> Tissue:
    """k x k periodic copies of t in a box k times wider: the same local structure at k^2 times
    the area (isolates how the cost scales from how relaxed a larger random state happens to be)."""
    L1 = t.box_length
    L = k * L1
    offs = [np.array([i * L1, j * L1]) - (L - L1) / 2 for i in range(k) for j in range(k)]
    c = len(offs)
    # a link across the 1x box boundary joins fibre k of copy (i, j) to its partner in the
    # neighbouring copy (i + n_x, j + n_y), n = the partner's image shift in the 1x box
    d = t.Y[t.pairs[:, 0]] - t.Y[t.pairs[:, 1]]
    n = np.rint(d / L1).astype(np.int64)
    pairs = []
    for i in range(k):
        for j in range(k):
            q = i * k + j
            q2 = ((i + n[:, 0]) % k) * k + (j + n[:, 1]) % k
            pairs.append(np.stack([t.pairs[:, 0] + q * t.n_fibers, t.pairs[:, 1] + q2 * t.n_fibers], 1))
    pairs = np.concatenate(pairs)
    ell = np.tile(t.ell, (c, 1))
    swap = pairs[:, 0] > pairs[:, 1]  # keep k < m
    pairs[swap] = pairs[swap][:, ::-1]
    ell[swap] = ell[swap][:, ::-1]
    out = Tissue(box_length=L, X=wrap_positions(np.concatenate([t.X + o for o in offs]), L),
                 R=np.tile(t.R, c), eta=np.tile(t.eta, c),
                 Y=wrap_positions(np.concatenate([t.Y + o for o in offs]), L), theta=np.tile(t.theta, c),
                 is_new=np.tile(t.is_new, c), W_cell=np.tile(t.W_cell, c), pairs=pairs, ell=ell)
    if t.n_links:  # the copies satisfy the links exactly as well as the 1x state does
        assert np.isclose(out.link_errors().max(), t.link_errors().max(), rtol=1e-6, atol=1e-9)
    return out


def best_time(fn, repeat: int, number: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def bench_scale(params: Params, scale: int, quick: bool, reference: bool, base: Tissue | None = None) -> dict:
    """Measurements on a fresh random state of `scale` times the area, or (base given) on
    sqrt(scale) x sqrt(scale) tiled copies of the equilibrated 1x state."""
    row = {"scale": scale, "kind": "random" if base is None else "tiled"}
    t0 = time.perf_counter()
    if base is None:
        t = paper_state(params, scale)
        # equilibrate once (a longer relaxation than a time step does)
        eq, info = M.relax(t, params.replace(solver_max_iter=300 if quick else 1000))
        row["cold_iterations"] = info.iterations
    else:
        eq = tiled(base, int(round(np.sqrt(scale))))
    row["n_fibres"], row["n_cells"], row["n_links"] = eq.n_fibers, eq.n_cells, eq.n_links
    row["setup_s"] = time.perf_counter() - t0
    row["state"] = eq
    nl = M.build_neighbour_lists(eq, params)
    row["pair_terms"] = nl.n_terms
    M.energy_and_gradient(eq, params, nl)
    number = max(1, int(200 / scale)) if not quick else max(1, int(50 / scale))
    row["grad_ms"] = 1e3 * best_time(lambda: M.energy_and_gradient(eq, params, nl), 3 if quick else 7, number)
    row["terms_per_s"] = nl.n_terms / (row["grad_ms"] * 1e-3)
    delta = params.solver_kink_smoothing
    row["grad_smoothed_ms"] = 1e3 * best_time(lambda: M.energy_and_gradient(eq, params, nl, smoothing=delta),
                                              3 if quick else 7, number)
    if reference:
        row["reference_ms"] = 1e3 * best_time(lambda: M.energy_and_gradient_reference(eq, params), 1 if quick else 3, 1)
        row["speedup"] = row["reference_ms"] / row["grad_ms"]
    # relax from a perturbed state: cells grown by 1 %, positions jittered by 1e-3 (warm lists)
    rng = np.random.default_rng(1)
    times, its = [], []
    for _ in range(2 if quick else 5):
        pert = eq.copy()
        pert.R = pert.R * 1.01
        pert.X = pert.X + rng.normal(0, 1e-3, pert.X.shape)
        pert.Y = pert.Y + rng.normal(0, 1e-3, pert.Y.shape)
        pert.theta = pert.theta + rng.normal(0, 1e-3, pert.theta.shape)
        nl_p = M.build_neighbour_lists(eq, params)
        t0 = time.perf_counter()
        _, inf = M.relax(pert, params, nl_p)
        times.append(time.perf_counter() - t0)
        its.append(inf.iterations)
    row["perturbed_relax_ms"] = 1e3 * statistics.median(times)
    row["perturbed_iterations"] = statistics.median(its)
    # the warm path of a time step: growth R^3 += 7e-4, reused lists and warm start
    cur, nl_w = eq, M.build_neighbour_lists(eq, params)
    times, its = [], []
    for step in range(5 if quick else 20):
        grown = cur.copy()
        grown.R = np.cbrt(grown.R**3 + 7e-4)
        t0 = time.perf_counter()
        cur, inf = M.relax(grown, params, nl_w)
        if step:  # the first call also builds the warm start
            times.append(time.perf_counter() - t0)
            its.append(inf.iterations)
    row["step_relax_ms"] = 1e3 * statistics.median(times)
    row["step_relax_mean_ms"] = 1e3 * statistics.mean(times)
    row["step_iterations"] = statistics.mean(its)
    return row


def interleaved_gradient_times(params: Params, rows: list, rounds: int) -> None:
    """Gradient timings again, round-robin over all states, best of all rounds: on a shared machine
    the load drifts, and timing the sizes at different moments distorts their ratio."""
    lists = [M.build_neighbour_lists(r["state"], params) for r in rows]
    best = [np.inf] * len(rows)
    for _ in range(rounds):
        for q, (r, nl) in enumerate(zip(rows, lists)):
            eq = r["state"]
            best[q] = min(best[q], best_time(lambda eq=eq, nl=nl: M.energy_and_gradient(eq, params, nl), 1,
                                             max(2, int(160 / r["scale"]))))
    for r, b, nl in zip(rows, best, lists):
        r["grad_ms"] = min(r["grad_ms"], 1e3 * b)
        r["terms_per_s"] = nl.n_terms / (r["grad_ms"] * 1e-3)
        if "reference_ms" in r:
            r["speedup"] = r["reference_ms"] / r["grad_ms"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and a shorter equilibration")
    args = ap.parse_args(argv)
    params = Params()
    rows = [bench_scale(params, s, args.quick, reference=(s == 1)) for s in (1, 4, 16)]
    rows += [bench_scale(params, s, args.quick, reference=False, base=rows[0]["state"]) for s in (4, 16)]
    interleaved_gradient_times(params, rows, rounds=4 if args.quick else 12)
    base = rows[0]
    lines = [
        "# Mechanics benchmark",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared: timings are noisy), "
        f"numba serial kernels, `{'--quick' if args.quick else 'full'}` run. Paper-size state at 1x: "
        f"{base['n_fibres']} fibres, {base['n_cells']} cells at R_max, {base['n_links']} links, |Omega| = 1300.",
        "",
        "| area | state | fibres | cells | links | pair terms | grad (ms) | grad W_delta (ms) | M terms/s "
        "| NumPy ref (ms) | ref / numba | relax perturbed (ms, its) | relax growth step (ms median / mean, its) "
        "| grad vs 1x | step relax vs 1x |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ref = f"{r['reference_ms']:.1f}" if "reference_ms" in r else "-"
        spd = f"{r['speedup']:.0f}x" if "speedup" in r else "-"
        lines.append(
            f"| {r['scale']}x | {r['kind']} | {r['n_fibres']} | {r['n_cells']} | {r['n_links']} | {r['pair_terms']} "
            f"| {r['grad_ms']:.3f} | {r['grad_smoothed_ms']:.3f} | {r['terms_per_s'] / 1e6:.0f} | {ref} | {spd} "
            f"| {r['perturbed_relax_ms']:.1f} ({r['perturbed_iterations']:.0f}) "
            f"| {r['step_relax_ms']:.1f} / {r['step_relax_mean_ms']:.1f} ({r['step_iterations']:.1f}) "
            f"| {r['grad_ms'] / base['grad_ms']:.1f}x | {r['step_relax_mean_ms'] / base['step_relax_mean_ms']:.1f}x |")
    lines += [
        "",
        "Area ratios 1 : 4 : 16. A pair term is one elementary potential W evaluated with its gradient "
        "(one per cell-fibre candidate pair, two per fibre-fibre candidate pair of the Verlet lists). "
        "'relax perturbed': cells grown by 1 %, all coordinates jittered by 1e-3, from the equilibrated state. "
        "'relax growth step': R^3 += 7e-4 (one simulation step), lists and warm start reused, 5-20 steps. "
        "'random': a fresh random state of that area, equilibrated like the 1x one (it need not end as relaxed, "
        "so it may have more pairs inside their supports); 'tiled': periodic copies of the equilibrated 1x "
        "state, the same local structure, which isolates the cost scaling.",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    out = Path(__file__).resolve().parent / "out"
    out.mkdir(parents=True, exist_ok=True)
    (out / "mechanics.md").write_text(text)
    print(f"written {out / 'mechanics.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
