"""Benchmark of the structural quantifiers on one paper-size snapshot.

Random Tissue: 1600 fibres (uniform centres and angles), 190 non-overlapping cells of radius
R_max = 0.66 (rejection sampling), every crossing linked with probability 0.4. Times
``quantify_regions`` (clusters once, both regions "wound" and "domain") after JIT warm-up,
and its parts. Target: <= 50 ms per snapshot.

Run:  .venv/bin/python benchmarks/bench_quantifiers.py   (prints, writes benchmarks/out/quantifiers.md)
"""

from __future__ import annotations

import platform
import time
from pathlib import Path

import numpy as np

from ecmfate import Params, Tissue
from ecmfate.neighbours import crossing_pairs, pairs_within
from ecmfate.quantifiers import (
    cell_neighbour_pairs,
    cell_neighbour_pairs_brute,
    connected_components,
    fiber_neighbour_pairs,
    fiber_neighbour_pairs_brute,
    quantify,
    quantify_regions,
    quantify_snapshots,
    structures,
)
from ecmfate.state import wrap_positions

TARGET_MS = 50.0


def random_tissue(params: Params, rng: np.random.Generator, n_fibers=1600, n_cells=190, R=0.66, p_link=0.4):
    L = params.box_length
    Y = rng.uniform(-L / 2, L / 2, (n_fibers, 2))
    theta = rng.uniform(-np.pi / 2, np.pi / 2, n_fibers)
    X = np.zeros((0, 2))
    while len(X) < n_cells:  # rejection sampling of non-overlapping discs
        x = rng.uniform(-L / 2, L / 2, 2)
        d = X - x
        d -= L * np.round(d / L)
        if not len(X) or np.min(np.hypot(d[:, 0], d[:, 1])) >= 2 * R:
            X = np.vstack([X, x])
    cr, s, t = crossing_pairs(Y, theta, params.L_f, L)
    keep = rng.random(len(cr)) < p_link
    return Tissue(L, X=wrap_positions(X, L), R=np.full(n_cells, R), eta=rng.random(n_cells), Y=Y, theta=theta,
                  W_cell=np.full(n_fibers, params.W0), pairs=cr[keep], ell=np.stack([s, t], 1)[keep],
                  phase="homeostasis", t=params.t_homeostasis)


def timeit(fn, reps):
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    a = np.array(out) * 1e3
    return float(np.median(a)), float(np.min(a)), float(np.max(a))


def main():
    params = Params()
    rng = np.random.default_rng(2019)
    T = random_tissue(params, rng)
    L = params.box_length

    t0 = time.perf_counter()
    quantify_regions(T, params)  # JIT warm-up (or load from the numba cache)
    warm = (time.perf_counter() - t0) * 1e3

    Yw = wrap_positions(T.Y, L)
    rows = [
        ("quantify_regions (both regions, clusters once)", timeit(lambda: quantify_regions(T, params), 50)),
        ("quantify wound + quantify domain (clusters twice)",
         timeit(lambda: (quantify(T, params, "wound"), quantify(T, params, "domain")), 30)),
        ("structures() alone", timeit(lambda: structures(T, params), 50)),
        ("cell neighbour graph", timeit(lambda: cell_neighbour_pairs(T.X, T.R, L, params.eps_a_factor), 50)),
        ("fibre neighbour graph", timeit(lambda: fiber_neighbour_pairs(Yw, T.theta, params.L_f, params.tau_f, L), 50)),
        ("fibre components", timeit(lambda: connected_components(
            1600, fiber_neighbour_pairs(Yw, T.theta, params.L_f, params.tau_f, L)), 50)),
        ("crossing pairs (neighbours.crossing_pairs)", timeit(lambda: crossing_pairs(Yw, T.theta, params.L_f, L), 50)),
        ("fibre candidate pairs_within(a)", timeit(lambda: pairs_within(Yw, L, 0.7212), 50)),
        ("brute twin: cell graph", timeit(lambda: cell_neighbour_pairs_brute(T.X, T.R, L, params.eps_a_factor), 5)),
        ("brute twin: fibre graph",
         timeit(lambda: fiber_neighbour_pairs_brute(Yw, T.theta, params.L_f, params.tau_f, L), 3)),
    ]
    qs = quantify_regions(T, params)
    df = quantify_snapshots([T, T.with_phase("reconstruction")], params)

    lines = [
        "# Quantifier benchmark",
        "",
        f"Machine: {platform.machine()} / {platform.processor() or 'cpu'}, Python {platform.python_version()}; "
        "2 shared cores, other jobs running, so timings are noisy (median of repeated calls).",
        "",
        "Snapshot: 1600 random fibres, 190 non-overlapping cells (R = 0.66), crossings linked with p = 0.4, "
        f"|Omega| = {params.domain_area}.",
        "",
        f"First call (JIT compile or numba cache load): {warm:.0f} ms",
        "",
        "| operation | median ms | min ms | max ms |",
        "|---|---:|---:|---:|",
    ]
    for name, (med, lo, hi) in rows:
        lines.append(f"| {name} | {med:.2f} | {lo:.2f} | {hi:.2f} |")
    med = rows[0][1][0]
    lines += [
        "",
        f"Target <= {TARGET_MS:.0f} ms per snapshot (both regions): **{'met' if med <= TARGET_MS else 'MISSED'}** "
        f"({med:.2f} ms).",
        "",
        "Quantifiers of this random snapshot:",
        "",
        "| region | " + " | ".join(qs["wound"]) + " |",
        "|---|" + "---:|" * len(qs["wound"]),
    ]
    for r, q in qs.items():
        cells = (f"{v:.4g}" if isinstance(v, float) else str(v) for v in q.values())
        lines.append(f"| {r} | " + " | ".join(cells) + " |")
    lines += ["", "quantify_snapshots of [snapshot, same snapshot] (Upsilon = 0):", "", "```",
              df.to_string(index=False), "```", ""]
    text = "\n".join(lines)
    print(text)
    out = Path(__file__).resolve().parent / "out"
    out.mkdir(exist_ok=True)
    (out / "quantifiers.md").write_text(text)


if __name__ == "__main__":
    main()
