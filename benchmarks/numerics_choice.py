"""What the minimiser's numerical settings cost and change: whole reconstructions side by side.

    python benchmarks/numerics_choice.py INJURED.h5 [INJURED.h5 ...] --nu-f 1 --P-f 0.2 --nu-D 0.5 \
        --candidate NAME:solver_kink_smoothing=0.1,solver_residual_rtol=0.01 [--candidate ...] \
        [--tight-every 100] [--t-reconstruction 80] [-o out.csv]

A candidate may also hold ``plateau=K/EPS/RHO``: the minimiser with relax_variants.py's energy-plateau
exit (stop also when the exact W changed by at most EPS over the last K iterations at a residual of
at most RHO), or ``newton=K/ETA``: with relax_variants.py's truncated-Newton direction (at most K
Hessian products, CG to ETA); patched loops rather than options.

For every injured file (one per tissue, say) and every candidate (a set of solver overrides; the
first candidate is the reference), runs the reconstruction (the protocol's own loop, seed 1) and
records its wall and CPU time, the relax iterations and residuals of every step, and, at every
``--tight-every``-th step, the exact energy W of the step's result against a tight relax of the same
input (residual <= 1e-4 at the reference's kink smoothing, up to 5000 iterations): the lag that the
stopping rule leaves. The minimiser's options are outside the random streams' key, so the candidates
draw the same random numbers; the runs differ only by the minimiser. Prints one row per (file,
candidate) and writes them to ``-o``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from ecmfate import io, mechanics, protocols, quantifiers  # noqa: E402
from ecmfate.mechanics import minimiser  # noqa: E402
from ecmfate.params import Params  # noqa: E402


def _parse_candidate(text: str) -> tuple[str, dict]:
    name, _, rest = text.partition(":")
    over = {}
    for item in filter(None, rest.split(",")):
        k, _, v = item.partition("=")
        over[k] = v
    return name, over


def _patched(key: str, spec: str):
    """minimiser._loop_lbfgs with relax_variants.py's energy-plateau exit (``plateau``, ``K/EPS/RHO``) or
    truncated-Newton direction (``newton``, ``K/ETA``), and the object that counts what it did."""
    import relax_variants  # benchmarks/, the script's folder

    if key == "plateau":
        k, eps, rho = spec.split("/")
        obj = relax_variants.Plateau(int(k), float(eps), float(rho))
        return relax_variants._patched_loop(relax_variants.PLATEAU_PATCH, PLATEAU=obj)["_loop_lbfgs"], obj
    k, eta = spec.split("/")
    obj = relax_variants.Newton(int(k), float(eta))
    return relax_variants._patched_loop(relax_variants.NEWTON_PATCH, NEWTON_DIRECTION=obj)["_loop_lbfgs"], obj


def run_one(path: str, over: dict, args, tight_params: Params | None):
    over = dict(over)
    patch = next(((k, over.pop(k)) for k in ("plateau", "newton") if k in over), None)
    pre, params0 = io.read_snapshot(path, 0)
    injured, _ = io.read_snapshot(path, -1)
    params = Params.from_dict({**params0.to_dict(), "nu_f": args.nu_f, "P_f": args.P_f, "nu_D": args.nu_D,
                               "t_reconstruction": args.t_reconstruction, "snapshot_every": 0.0,
                               "snapshot_times": (), **over})
    tight = (tight_params or params).replace(
        nu_f=args.nu_f, P_f=args.P_f, nu_D=args.nu_D, solver_residual_rtol=1e-4, solver_max_iter=5000)
    lags, steps, relax_s, tight_s, tight_cpu, steps_iterations = [], [0], [0.0], [0.0], [0.0], [0]
    real = mechanics.relax
    default_loop = minimiser._loop_lbfgs

    def relax(t, p, nl=None):
        t0 = time.perf_counter()
        out, info = real(t, p, nl)
        t1 = time.perf_counter()
        relax_s[0] += t1 - t0
        steps[0] += 1
        steps_iterations[0] += info.iterations
        if args.tight_every and steps[0] % args.tight_every == 0:
            c1 = time.process_time()
            patched, minimiser._loop_lbfgs = minimiser._loop_lbfgs, default_loop  # the reference: the default loop
            try:
                _, ti = minimiser.relax(t, tight, None)
            finally:
                minimiser._loop_lbfgs = patched
            lags.append((info.energy - ti.energy) / abs(ti.energy))
            tight_s[0] += time.perf_counter() - t1
            tight_cpu[0] += time.process_time() - c1
        return out, info

    counter = None
    mechanics.relax = relax
    try:
        if patch:
            minimiser._loop_lbfgs, counter = _patched(*patch)
        t0, c0 = time.perf_counter(), time.process_time()
        run = protocols.reconstruct(pre, injured, params, seed=1)
        wall = time.perf_counter() - t0 - tight_s[0]  # the run's own time, without the tight relaxes
        cpu = time.process_time() - c0 - tight_cpu[0]  # CPU time, without the tight relaxes
    finally:
        mechanics.relax = real
        minimiser._loop_lbfgs = default_loop
    ts = run.timeseries
    it, rho = np.asarray(ts["relax_iterations"][1:]), np.asarray(ts["relax_residual"][1:])
    q = quantifiers.quantify_snapshots(run.snapshots, params)
    last = q[(q["region"] == "wound")].iloc[-1] if "region" in q.columns else q.iloc[-1]
    return {"wall_s": wall, "cpu_s": cpu, "relax_s": relax_s[0], "iterations": int(steps_iterations[0]),
            "plateau_exits": getattr(counter, "exits", 0), "hessian_products": getattr(counter, "products", 0),
            "iter_median": float(np.median(it)), "iter_mean": float(np.mean(it)),
            "at_cap": float(np.mean(it >= params.solver_max_iter)), "rho_max": float(np.nanmax(rho)),
            "rho_above_0.01": float(np.mean(rho > 0.01)),
            "lag_median_pct": 100 * float(np.median(lags)) if lags else np.nan,
            "lag_max_pct": 100 * float(np.max(lags)) if lags else np.nan, "n_lags": len(lags),
            "upsilon": float(last.get("upsilon", np.nan)), "N_E": float(last.get("N_E", np.nan)),
            "n_cells": int(run.snapshots[-1].n_cells), "n_links": int(run.snapshots[-1].n_links)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("injured", nargs="+")
    ap.add_argument("--nu-f", type=float, default=1.0)
    ap.add_argument("--P-f", type=float, default=0.2)
    ap.add_argument("--nu-D", type=float, default=0.5)
    ap.add_argument("--t-reconstruction", type=float, default=80.0)
    ap.add_argument("--candidate", action="append", required=True, metavar="NAME:K=V,K=V")
    ap.add_argument("--tight-every", type=int, default=0, help="a tight relax every this many steps (0: none)")
    ap.add_argument("-o", "--output", default=None)
    a = ap.parse_args(argv)
    cands = [_parse_candidate(c) for c in a.candidate]
    rows = []
    for path in a.injured:
        ref_params = None
        for name, over in cands:
            if ref_params is None:
                _, p0 = io.read_snapshot(path, 0)
                solver = {k: v for k, v in over.items() if k not in ("plateau", "newton")}
                ref_params = Params.from_dict({**p0.to_dict(), **solver})
            r = run_one(path, over, a, ref_params)
            r = {"file": path, "candidate": name, **r}
            rows.append(r)
            print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in r.items()), flush=True)
    df = pd.DataFrame(rows)
    if a.output:
        df.to_csv(a.output, index=False)
    print(df.drop(columns=["file"]).round(4).to_string())
    return 0


if __name__ == "__main__":
    sys.exit(main())
