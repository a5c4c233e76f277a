"""Minimiser statistics of a finished grid run, per tissue (the counts of docs/performance-history.md,
"Version 10 on the whole grid").

For every reconstruction file under ROOT/results/reconstruction: the sum of ``relax_iterations``
over its time-series records (one row every ``record_every`` steps, 5 by default: a sample of about
a fifth of the job's relax iterations, the same fraction in every job), the steps at the iteration
cap (``solver_max_iter``), the steps whose ``relax_residual`` ρ ends above ``solver_residual_rtol``,
the largest ρ, and the job's wall time from ROOT/logs/benchmarks (quantifiers included). Then the
six slowest jobs and the other jobs' times.

Run:  .venv/bin/python benchmarks/grid_stats.py ROOT   (ROOT: the clone that ran `make figures`)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import h5py
import numpy as np
import pandas as pd

from ecmfate.params import Params

CAP = Params().solver_max_iter  # a step that used every iteration
RHO = Params().solver_residual_rtol  # the stopping test's tolerance


def job_seconds(tsv: Path) -> float:
    return float(pd.read_csv(tsv, sep="\t")["s"].iloc[0]) if tsv.exists() else float("nan")


def reconstruction_rows(root: Path) -> pd.DataFrame:
    rows = []
    for f in sorted((root / "results" / "reconstruction").glob("*/*/seed~*.h5")):
        tissue, point, seed = f.parts[-3:]
        with h5py.File(f, "r") as h:
            it = h["timeseries/relax_iterations"][()]
            rho = h["timeseries/relax_residual"][()]
        tsv = root / "logs" / "benchmarks" / "reconstruction" / tissue / point / seed.replace(".h5", ".tsv")
        rows.append(dict(tissue=tissue, point=point, seed=seed.removesuffix(".h5"), iterations=int(it.sum()),
                         at_cap=int((it >= CAP).sum()), above=int((rho > RHO + 1e-12).sum()),
                         max_rho=float(np.nanmax(rho)), steps=len(it), seconds=job_seconds(tsv)))
    return pd.DataFrame(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    root = ap.parse_args().root
    d = reconstruction_rows(root)
    if d.empty:
        raise SystemExit(f"no reconstruction files under {root / 'results' / 'reconstruction'}")
    g = d.groupby("tissue").agg(jobs=("iterations", "size"), iterations=("iterations", "sum"),
                                at_cap=("at_cap", "sum"), above=("above", "sum"), max_rho=("max_rho", "max"),
                                steps=("steps", "sum"), seconds=("seconds", "sum"), mean_s=("seconds", "mean"),
                                slowest_s=("seconds", "max"))
    print(g.to_string())
    print(f"all: {len(d)} jobs, {d.iterations.sum()} iterations, {d.at_cap.sum()} steps at the cap, "
          f"{d.above.sum()} above rho {RHO}, {d.steps.sum()} steps, {d.seconds.sum():.1f} job-seconds")
    print(d.sort_values("seconds", ascending=False).head(6).to_string(index=False))
    other = [(p.relative_to(root / "logs" / "benchmarks"), job_seconds(p))
             for p in (root / "logs" / "benchmarks").rglob("*.tsv") if "reconstruction" not in p.parts]
    print(f"other jobs: {len(other)}, {sum(s for _, s in other):.1f} s")
    for p, s in sorted(other, key=lambda x: -x[1])[:12]:
        print(f"  {p}  {s:.1f}")


if __name__ == "__main__":
    main()
