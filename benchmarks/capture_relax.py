"""Capture the relax input of a slow step of a reconstruction job, to study it in isolation.

    python benchmarks/capture_relax.py results/injured/moderate/seed~1.h5 --nu-f 0.25 --P-f 0.4 \
        --nu-D 0.5 --seed 1 --after 58.5 --min-iterations 400 -o slow.pkl

Reruns ``ecmfate reconstruct`` on that input (the same random streams as the workflow job), wraps
``mechanics.relax`` and, at the first step after ``--after`` (t_ref) whose relax took at least
``--min-iterations`` iterations or ``--min-seconds`` seconds or ended with a relative residual of at
least ``--min-residual``, pickles the step's input tissue, a
copy of the neighbour-list object passed in (it carries the warm start: L-BFGS memory, step factor,
multipliers), the parameters, the RelaxInfo and the per-step log so far, then exits. Replay with::

    d = pickle.load(open("slow.pkl", "rb"))
    out, info = mechanics.relax(d["t_in"], d["params"], copy.deepcopy(d["nl_in"]))

(docs/performance-history.md uses such captures to diagnose the minimiser's slow windows.)
"""

from __future__ import annotations

import argparse
import copy
import os
import pickle
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

from ecmfate import mechanics  # noqa: E402
from ecmfate.cli import main as cli_main  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("injured", help="file written by 'ecmfate injure'")
    ap.add_argument("--nu-f", required=True)
    ap.add_argument("--P-f", required=True)
    ap.add_argument("--nu-D", required=True)
    ap.add_argument("--seed", required=True)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--after", type=float, default=0.0, help="only steps with t above this (t_ref)")
    ap.add_argument("--min-iterations", type=int, default=None)
    ap.add_argument("--min-seconds", type=float, default=None)
    ap.add_argument("--min-residual", type=float, default=None)
    ap.add_argument("-o", "--output", required=True, help="pickle to write")
    a = ap.parse_args(argv)
    if a.min_iterations is None and a.min_seconds is None and a.min_residual is None:
        ap.error("give --min-iterations, --min-seconds and/or --min-residual")
    inner = mechanics.relax
    log = []

    def wrapped(tissue, params, nl=None):
        watch = tissue.t > a.after
        t_in = tissue.copy() if watch else None
        nl_in = copy.deepcopy(nl) if watch else None
        t0 = time.perf_counter()
        out, info = inner(tissue, params, nl)
        dt = time.perf_counter() - t0
        log.append((tissue.t, dt, info.iterations, info.residual, info.backtracks))
        slow = ((a.min_iterations is not None and info.iterations >= a.min_iterations)
                or (a.min_seconds is not None and dt >= a.min_seconds)
                or (a.min_residual is not None and info.residual >= a.min_residual))
        if watch and slow:
            with open(a.output, "wb") as f:
                pickle.dump(dict(t_in=t_in, nl_in=nl_in, params=params, info=info, log=log), f)
            print(f"captured the step at t = {tissue.t:.3f}: {dt:.2f} s, {info.iterations} iterations, "
                  f"{info.backtracks} backtracks, residual {info.residual:.4f} -> {a.output}", flush=True)
            sys.stdout.flush()
            os._exit(0)
        return out, info

    mechanics.relax = wrapped
    args = ["reconstruct", a.injured, "--nu-f", a.nu_f, "--p-f", a.P_f, "--nu-death", a.nu_D,
            "--seed", a.seed, "-o", a.output + ".run.h5"]
    for s in a.set:
        args += ["--set", s]
    cli_main(args)
    print("no step matched; the job ran to its end", flush=True)
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
