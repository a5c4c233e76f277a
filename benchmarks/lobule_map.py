"""Where does this model make lobules before the injury? A map over two mechanical axes.

    python benchmarks/lobule_map.py [--fibres 200 400 800 1600] [--ratio 0.3 1 3 10 30]
                                    [--seeds 1 2 3] [--set NAME=VALUE ...] [--jobs 2] [--out DIR]
    python benchmarks/lobule_map.py --random-reference     # the same cells placed at random

The regular tissue's homeostasis (paper size, 40 t_ref, today's defaults otherwise) on a grid of

* the number of fibres N_f (Table 1: 1600), and
* the ratio of the cell-fibre strength (W0, W1) to the fibre-fibre strength W~, as a factor f on
  the paper's ratio (W0/W~ = 2): W0, W1 multiplied by sqrt(f) and W~ divided by sqrt(f), so that the
  ratio moves by f and their geometric mean (the energy scale against the bending stiffness c1)
  stays;

with the 190 cells present from t = 0 (``homeostasis_start = seeded``, radius R_new, growing): with
fewer than ~800 fibres nu_a(X) cannot inseminate cells at all (its density factor needs
rho >= rho_s / 2 = 0.25, and 200 fibres make rho = 0.03), so one way of arriving is used on the whole
map, and the population is held there (``cell_population_cap = always``: the default since model
version 11, nu_a(X) alone, would add births above ~800 fibres only), so that every map cell has
Table 1's 190 cells and differs from the others only in its mechanics;
``--set homeostasis_start=inseminate --set cell_population_cap=never`` runs the paper's births instead.

At the end of each homeostasis it measures, over the whole domain, E and N_C (lobules: E <~ 0.7 and
N_C >= 5, docs/model.md sec. 6.7), the mean number of cell neighbours per cell, the largest cell
cluster, and the cell count. Writes DIR/runs.csv (one row per run), DIR/map.csv and DIR/map.md
(mean +- s.d. over the seeds per map cell) and DIR/map.png (the end state of the first seed in every
map cell, with its E and N_C). Each run is one process (``--jobs`` at a time) and keeps its end state
in DIR/states/ so that a rerun only runs what is missing.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
REGULAR = {"chi_l": 0.1, "nu_d": 1.0e-3}


def overrides(n_fibres: int, ratio: float, extra: dict) -> dict:
    """The Params overrides of one map cell (see the module docstring)."""
    from ecmfate.params import Params

    p = Params()
    r = math.sqrt(ratio)
    return {**REGULAR, "homeostasis_start": "seeded", "cell_population_cap": "always", **extra,
            "n_fibers": int(n_fibres),
            "W0": p.W0 * r, "W1": p.W1 * r, "W_ff": p.W_ff / r}


def _run(job):
    """One homeostasis; returns its row (and writes its end state)."""
    from ecmfate import io, protocols, quantifiers
    from ecmfate.params import Params

    n_fibres, ratio, seed, extra, states = job
    path = Path(states) / f"nf{n_fibres}_ratio{ratio:g}_seed{seed}.h5"
    over = overrides(n_fibres, ratio, extra)
    params = Params.from_dict(over).replace(snapshot_every=0.0, snapshot_times=())
    t0 = time.perf_counter()
    if path.is_file():
        tissue, _ = io.read_snapshot(path)
        seconds = float("nan")
    else:
        run = protocols.homeostasis(params, seed)
        tissue = run.snapshots[-1]
        io.write_run(path, params, [tissue], prov=io.provenance(seed=seed))
        seconds = time.perf_counter() - t0
    q = quantifiers.quantify(tissue, params, region="domain")
    nb = quantifiers.cell_neighbour_pairs(tissue.X, tissue.R, tissue.box_length, params.eps_a_factor)
    labels, n_cl = quantifiers.connected_components(tissue.n_cells, nb)
    sizes = np.bincount(labels, minlength=n_cl) if tissue.n_cells else np.zeros(1, int)
    return {"n_fibers": n_fibres, "ratio": ratio, "seed": seed, "n_cells": tissue.n_cells, "E": q["E"],
            "N_C": q["N_C"], "neighbours_per_cell": 2 * len(nb) / max(tissue.n_cells, 1),
            "largest_cluster": int(sizes.max()), "link_fraction": q["link_fraction"], "A": q["A"],
            "seconds": seconds, "overrides": json.dumps(over, sort_keys=True), "state": str(path)}


def random_reference(state: Path, draws: int = 5) -> str:
    """E, N_C and neighbours per cell of the same cells placed uniformly at random without overlap
    (random sequential adsorption, no fibres): the structure of no structure (docs/model.md sec. 6.7)."""
    from ecmfate import io, quantifiers

    tissue, params = io.read_snapshot(state)
    L = tissue.box_length
    rows = []
    for seed in range(draws):
        rng = np.random.default_rng(seed)
        X = np.zeros((tissue.n_cells, 2))
        k = 0
        while k < tissue.n_cells:
            x = rng.uniform(-L / 2, L / 2, 2)
            d = X[:k] - x
            d -= L * np.round(d / L)
            if np.all(np.hypot(d[:, 0], d[:, 1]) >= tissue.R[:k] + tissue.R[k]):
                X[k] = x
                k += 1
        tissue.X = X
        q = quantifiers.quantify(tissue, params, region="domain")
        nb = quantifiers.cell_neighbour_pairs(tissue.X, tissue.R, L, params.eps_a_factor)
        rows.append((q["E"], q["N_C"], 2 * len(nb) / tissue.n_cells))
    r = np.array(rows)
    return (f"random placement of the {tissue.n_cells} cells of {state} ({draws} draws): E {r[:, 0].mean():.2f}, "
            f"N_C {r[:, 1].mean():.1f} +- {r[:, 1].std():.1f}, neighbours per cell {r[:, 2].mean():.2f} +- "
            f"{r[:, 2].std():.2f}")


def _pm(s: pd.Series, fmt: str) -> str:
    return (fmt.format(s.mean()) + " ± " + fmt.format(s.std(ddof=1))) if len(s) > 1 else fmt.format(s.mean())


def summarise(runs: pd.DataFrame) -> tuple[pd.DataFrame, str]:
    g = runs.groupby(["n_fibers", "ratio"], sort=True)
    table = g.agg(seeds=("seed", "count"), cells=("n_cells", "mean"), E=("E", "mean"), E_sd=("E", "std"),
                  N_C=("N_C", "mean"), N_C_sd=("N_C", "std"), neighbours=("neighbours_per_cell", "mean"),
                  largest=("largest_cluster", "mean"), link_fraction=("link_fraction", "mean")).reset_index()
    table["lobules"] = (table["E"] <= 0.7) & (table["N_C"] >= 5.0)
    lines = ["| N_f | f (W0/W~ = 2f) | seeds | cells | E | N_C | neighbours per cell | largest cluster | lobules |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (nf, ratio), grp in g:
        row = table[(table["n_fibers"] == nf) & (table["ratio"] == ratio)].iloc[0]
        lines.append(f"| {nf} | {ratio:g} | {len(grp)} | {grp['n_cells'].mean():.0f} | {_pm(grp['E'], '{:.2f}')} | "
                     f"{_pm(grp['N_C'], '{:.1f}')} | {_pm(grp['neighbours_per_cell'], '{:.2f}')} | "
                     f"{grp['largest_cluster'].mean():.0f} | {'yes' if row['lobules'] else 'no'} |")
    return table, "\n".join(lines) + "\n"


def figure(runs: pd.DataFrame, path: Path) -> None:
    from matplotlib.figure import Figure

    from ecmfate import io
    from ecmfate.plotting.snapshots import draw_tissue

    first = runs[runs["seed"] == runs["seed"].min()]
    nfs, ratios = sorted(first["n_fibers"].unique()), sorted(first["ratio"].unique())
    fig = Figure(figsize=(2.4 * len(ratios), 2.5 * len(nfs)), layout="constrained")
    axes = fig.subplots(len(nfs), len(ratios), squeeze=False)
    for r in first.itertuples():
        ax = axes[nfs.index(r.n_fibers), ratios.index(r.ratio)]
        tissue, params = io.read_snapshot(r.state)
        draw_tissue(ax, tissue, params, wound=False)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"N_f {r.n_fibers}, f {r.ratio:g}\nE {r.E:.2f}, N_C {r.N_C:.1f}, nb {r.neighbours_per_cell:.1f}",
                     fontsize=7)
    fig.suptitle(f"Regular tissue, end of the homeostasis (seed {int(first['seed'].iloc[0])}):\nfibre count "
                 "(rows) x cell-fibre / fibre-fibre strength factor f (columns)", fontsize=8)
    fig.savefig(path, dpi=130)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fibres", type=int, nargs="+", default=[200, 400, 800, 1600])
    ap.add_argument("--ratio", type=float, nargs="+", default=[0.3, 1.0, 3.0, 10.0, 30.0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="applied to every run")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "out" / "lobule_map")
    ap.add_argument("--random-reference", action="store_true",
                    help="instead of the map: the cells of the map's first state (N_f 200, f 1, seed 1; run the "
                         "map first) placed at random, for comparison")
    a = ap.parse_args(argv)
    if a.random_reference:
        print(random_reference(a.out / "states" / "nf200_ratio1_seed1.h5"))
        return 0
    extra = {}
    for s in a.set:
        k, _, v = s.partition("=")
        extra[k] = v
    states = a.out / "states"
    states.mkdir(parents=True, exist_ok=True)
    jobs = [(nf, r, s, extra, str(states)) for nf, r, s in itertools.product(a.fibres, a.ratio, a.seeds)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=a.jobs) as ex:
        rows = list(ex.map(_run, jobs))
    runs = pd.DataFrame(rows)
    runs.to_csv(a.out / "runs.csv", index=False)
    table, md = summarise(runs)
    table.to_csv(a.out / "map.csv", index=False)
    (a.out / "map.md").write_text(md)
    figure(runs, a.out / "map.png")
    print(md)
    print(f"{len(runs)} runs in {time.perf_counter() - t0:.0f} s ({a.jobs} processes); {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
