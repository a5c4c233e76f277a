"""Sensitivity checks behind docs/model.md sec. 6 (paper size; each run takes ~0.5-1 min).

    python benchmarks/calibration.py run --tissue regular --seed 1 --dt 0.05 --nu-f 2 --P-f 0.5 \
        [--set cell_population_cap=never ...]

prints one JSON line: the wound quantifiers of the last snapshot of homeostasis -> injury ->
reconstruction, plus the homeostatic cell number. The tables in docs/model.md sec. 6 are one such
line per row (Delta t vs Delta t/2 over seeds; the three cell_population_cap variants).
"""

from __future__ import annotations

import argparse
import json
import time

from ecmfate import protocols, quantifiers
from ecmfate.params import Params

TISSUES = {"regular": (0.1, 1e-3), "moderate": (0.35, 1e-2), "dynamic": (0.35, 1e-1)}


def run(args) -> dict:
    chi, nud = TISSUES[args.tissue]
    sets = dict(s.split("=", 1) for s in args.set)
    p = Params.from_dict({"chi_l": chi, "nu_d": nud, "dt": args.dt, **sets})
    t0 = time.time()
    hom = protocols.homeostasis(p, args.seed)
    pre, inj = protocols.injure(hom.snapshots[-1], p)
    q = p.replace(nu_f=args.nu_f, P_f=args.P_f, nu_D=args.nu_D)
    rec = protocols.reconstruct(pre, inj, q, args.seed)
    df = quantifiers.quantify_snapshots(rec.snapshots, q)
    w = df[df.region == "wound"]
    first, last = w.iloc[0], w.iloc[-1]
    out = dict(tissue=args.tissue, seed=args.seed, dt=args.dt, nu_f=args.nu_f, P_f=args.P_f, nu_D=args.nu_D,
               sets=sets, wall_s=round(time.time() - t0, 1), cells_homeostasis=hom.snapshots[-1].n_cells,
               wound_cells_pre=int(first.n_cells))
    for k in ("n_cells", "n_fibers", "E", "N_C", "A", "N_E", "link_fraction", "upsilon"):
        out[k] = round(float(last[k]), 3)
    return out


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--tissue", default="regular", choices=sorted(TISSUES))
    r.add_argument("--seed", type=int, default=1)
    r.add_argument("--dt", type=float, default=0.05)
    r.add_argument("--nu-f", type=float, default=2.0)
    r.add_argument("--P-f", type=float, default=0.5)
    r.add_argument("--nu-D", type=float, default=0.5)
    r.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    args = ap.parse_args()
    print(json.dumps(run(args)), flush=True)


if __name__ == "__main__":
    main()
