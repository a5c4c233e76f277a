"""A floor under the study's time at the current model: its relax iterations times the cost of the
least work any iteration must do (docs/performance.md, "A floor under the study's time").

    python benchmarks/study_floor.py ROOT [--snapshots 5] [--repeats 20] [--cores 2]

ROOT is a clone that ran the study (`make figures`). For every reconstruction file under
ROOT/results/reconstruction this reads the relax iterations of its recorded steps (one in
``record_every``, and the step of each snapshot) and estimates the job's iterations as their sum
times (steps / recorded steps).
At ``--snapshots`` of its saved snapshots, evenly spaced from the injury to the end, it times, on
this machine, the fastest of ``--repeats`` calls of

* the energy and gradient kernel with the minimiser's smoothing (``_eval``), the least that any
  gradient-based iteration has to compute once; and
* that plus the stopping test's residual (``_residual``: the contact NNLS and the links' tangent
  projection), the least work of an iteration of the method as it stands;

and charges every recorded step with the cost at the snapshot nearest in time. A job's floor is the
sum over its steps of (iterations x cost): what the job would take if an iteration did nothing but
that one evaluation, with no projection, no line search, no trial that fails, no neighbour-list
rebuild, no Python, and nothing outside the relaxes (sampling, fields, output). The homeostases
are left out. Prints the floors per tissue, the study's floor over ``--cores`` cores, and the jobs'
measured times (ROOT/logs/benchmarks) beside them.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from grid_stats import job_seconds  # noqa: E402 (benchmarks/, the script's folder)

from ecmfate import io  # noqa: E402
from ecmfate.mechanics.energy import _eval, _strengths  # noqa: E402
from ecmfate.mechanics.links import _link_clusters  # noqa: E402
from ecmfate.mechanics.neighbour_lists import build_neighbour_lists  # noqa: E402
from ecmfate.mechanics.stationarity import _residual  # noqa: E402


def fastest(fn, repeats: int) -> float:
    """The fastest of ``repeats`` timed calls of fn(), in seconds."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def evaluation_costs(path: Path, index: int, repeats: int) -> tuple[float, float, float, int, int]:
    """(t, seconds of one gradient, seconds of one gradient plus residual, cells, fibres) at snapshot
    ``index`` of ``path``."""
    tissue, params = io.read_snapshot(path, index)
    nl = build_neighbour_lists(tissue, params)
    Wk = _strengths(tissue, params)
    order, starts = _link_clusters(tissue.pairs, tissue.n_fibers)
    pairs, ell = tissue.pairs[order], tissue.ell[order]
    L, delta = tissue.box_length, params.solver_kink_smoothing
    X, R, Y, th = tissue.X, tissue.R, tissue.Y, tissue.theta

    def gradient():
        return _eval(X, R, Y, th, Wk, pairs, L, params, nl, True, delta)

    def gradient_and_residual():
        _, gX, gY, gth = gradient()
        _residual(X, R, Y, th, gX, gY, gth, pairs, ell, starts, L, params, nl, np.zeros((len(pairs), 2)))

    gradient_and_residual()  # compile / load the kernels outside the timing
    return (tissue.t, fastest(gradient, repeats), fastest(gradient_and_residual, repeats), tissue.n_cells,
            tissue.n_fibers)


def job_row(root: Path, path: Path, n_snapshots: int, repeats: int) -> dict:
    tissue, point, seed = path.parts[-3:]
    params = io.read_params(path)
    with h5py.File(path, "r") as f:
        t_rec = f["timeseries/t"][()]
        it = f["timeseries/relax_iterations"][()].astype(float)
    count = io.snapshot_count(path)
    picks = np.unique(np.linspace(0, count - 1, n_snapshots).round().astype(int))
    costs = np.array([evaluation_costs(path, int(i), repeats) for i in picks])
    # the rows after the injured state's: one every record_every steps, and one at each snapshot time besides
    steps = round(params.t_reconstruction / params.dt)
    after = t_rec > t_rec[0]
    per_record = steps / max(int(after.sum()), 1)
    nearest = np.abs(t_rec[after][:, None] - costs[None, :, 0]).argmin(axis=1)
    its = it[after] * per_record
    tsv = root / "logs" / "benchmarks" / "reconstruction" / tissue / point / seed.replace(".h5", ".tsv")
    return dict(tissue=tissue, point=point, seed=seed.removesuffix(".h5"), iterations=float(its.sum()),
                gradient_ms=1e3 * float(np.median(costs[:, 1])), with_residual_ms=1e3 * float(np.median(costs[:, 2])),
                floor_gradient_s=float(its @ costs[nearest, 1]), floor_residual_s=float(its @ costs[nearest, 2]),
                cells=int(costs[-1, 3]), fibres=int(costs[-1, 4]), measured_s=job_seconds(tsv))


def study_rows(root: Path, n_snapshots: int, repeats: int) -> pd.DataFrame:
    """One :func:`job_row` per reconstruction file under ROOT/results/reconstruction."""
    files = sorted((root / "results" / "reconstruction").glob("*/*/seed~*.h5"))
    if not files:
        raise SystemExit(f"no reconstruction files under {root / 'results' / 'reconstruction'}")
    return pd.DataFrame([job_row(root, f, n_snapshots, repeats) for f in files])


def report(d: pd.DataFrame, cores: int) -> str:
    """The floors per tissue and of the whole study on ``cores`` cores, the measured times beside them."""
    g = d.groupby("tissue").agg(jobs=("iterations", "size"), iterations_per_job=("iterations", "mean"),
                                gradient_ms=("gradient_ms", "median"), with_residual_ms=("with_residual_ms", "median"),
                                floor_gradient_s=("floor_gradient_s", "mean"),
                                floor_residual_s=("floor_residual_s", "mean"), measured_s=("measured_s", "mean"))
    ratio = g.loc["dynamic", "floor_gradient_s"] / g.loc["regular", "floor_gradient_s"] \
        if {"dynamic", "regular"} <= set(g.index) else float("nan")
    total_g, total_r = d.floor_gradient_s.sum(), d.floor_residual_s.sum()
    timed = d.measured_s.dropna()
    return "\n".join([
        "per job (means over the tissue's jobs; the kernels' costs are medians):",
        g.round(3).to_string(),
        f"{len(d)} reconstructions, {d.iterations.sum():.4g} relax iterations (estimated from the records)",
        f"floor, one gradient per iteration: {total_g:.0f} job-seconds, "
        f"{total_g / cores / 60:.1f} min on {cores} cores",
        f"floor, one gradient and the residual per iteration: {total_r:.0f} job-seconds, "
        f"{total_r / cores / 60:.1f} min on {cores} cores",
        f"dynamic / regular floor per job: {ratio:.2f}",
        f"measured job times ({len(timed)} of {len(d)} jobs have one): {timed.sum():.0f} job-seconds "
        f"({timed.sum() / cores / 60:.1f} min on {cores} cores; jobs that ran beside other work count with their "
        "longer times)"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--snapshots", type=int, default=5, help="snapshots timed per job (default 5)")
    ap.add_argument("--repeats", type=int, default=20, help="timed calls per snapshot, the fastest kept (default 20)")
    ap.add_argument("--cores", type=int, default=2, help="cores the study runs on (default 2)")
    a = ap.parse_args(argv)
    pd.set_option("display.width", 200)
    print(report(study_rows(a.root, a.snapshots, a.repeats), a.cores))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
