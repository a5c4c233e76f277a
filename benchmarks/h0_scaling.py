"""Does a rescaled initial matrix of the L-BFGS recursion lower the iterations per step?
(docs/performance.md, "Where an iteration's time goes").

    python benchmarks/h0_scaling.py RUN.h5 --snapshot 42 --steps 40 [--variant C,A ...]

Continues a reconstruction from one of its snapshots for ``--steps`` steps of the protocol's own loop
(``protocols._run_phase``) and at every step replays the step's relax from the same warm start (a
copy of its input and of the neighbour lists with their memory) with H0 = gamma P instead of
gamma M in the two-loop recursion and in gamma = s.y / y.P y: P = M with the cells' block scaled by
C and the angles' block by A (``--variant C,A``, repeatable; default 0.25,1 4,1 1,0.25 1,4). The
stopping test keeps M. The variants run a copy of ``minimiser._loop_lbfgs`` whose source is patched
here (three lines, each asserted present, so the script fails loudly when the loop changes); the
protocol's own relax, which drives the trajectory, is the unpatched default (C = A = 1 gives the
default's arithmetic). Prints per variant: total and median iterations, steps ending above
solver_residual_rtol, seconds, and the median energy difference from the default's result.
"""

from __future__ import annotations

import argparse
import copy
import inspect
import os
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from ecmfate import io, mechanics, protocols, rng  # noqa: E402
from ecmfate.mechanics import minimiser  # noqa: E402

PATCH = (
    ("    Mw = np.concatenate([np.ones(2 * n + 2 * m), np.full(m, w_th)])\n",
     "    Mw = np.concatenate([np.ones(2 * n + 2 * m), np.full(m, w_th)])\n    Pw = Mw.copy()\n"
     "    Pw[:2 * n] *= H0_CELL_SCALE\n    Pw[2 * n + 2 * m:] *= H0_ANGLE_SCALE\n"),
    ("hist.direction(r, gamma, Mw)", "hist.direction(r, gamma, Pw)"),
    ("gamma = sy / float(y @ (Mw * y))", "gamma = sy / float(y @ (Pw * y))"),
)


def _patched_loop():
    src = inspect.getsource(minimiser._loop_lbfgs)
    for old, new in PATCH:
        if old not in src:
            raise SystemExit(f"h0_scaling: minimiser._loop_lbfgs no longer contains {old.strip()!r}")
        src = src.replace(old, new)
    namespace = dict(minimiser.__dict__, H0_CELL_SCALE=1.0, H0_ANGLE_SCALE=1.0)
    exec(compile(src, minimiser.__file__, "exec"), namespace)  # noqa: S102 - a benchmark's own patch
    return namespace


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="a reconstruction file")
    ap.add_argument("--snapshot", type=int, default=-1)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--variant", action="append", default=[], metavar="C,A")
    ap.add_argument("--seed", type=int, default=101, help="seed of the continuation's random stream")
    a = ap.parse_args(argv)
    variants = [tuple(map(float, v.split(","))) for v in a.variant] or [(0.25, 1), (4, 1), (1, 0.25), (1, 4)]
    run = io.read_run(a.run)
    params = run.params
    tissue = run.snapshots[a.snapshot].copy()
    print(f"t = {tissue.t:g}: {tissue.n_cells} cells, {tissue.n_fibers} fibres, {tissue.n_links} links")
    patched = _patched_loop()
    default_loop = minimiser._loop_lbfgs
    real_relax = mechanics.relax
    rows = []

    def relax(t, p, nl=None):
        row = {}
        if nl is not None:
            minimiser._loop_lbfgs = patched["_loop_lbfgs"]
            try:
                for c, ang in variants:
                    patched["H0_CELL_SCALE"], patched["H0_ANGLE_SCALE"] = c, ang
                    t0 = time.perf_counter()
                    out, info = real_relax(t.copy(), p, copy.deepcopy(nl))
                    k = f"{c:g},{ang:g}"
                    row.update({f"it {k}": info.iterations, f"rho {k}": info.residual,
                                f"s {k}": time.perf_counter() - t0, f"E {k}": mechanics.energy(out, p)})
            finally:
                minimiser._loop_lbfgs = default_loop
        t0 = time.perf_counter()
        out, info = real_relax(t, p, nl)
        row.update({"it 1,1": info.iterations, "rho 1,1": info.residual, "s 1,1": time.perf_counter() - t0,
                    "E 1,1": mechanics.energy(out, p)})
        rows.append(row)
        return out, info

    mechanics.relax = relax
    try:
        gen = rng.stream(a.seed, "h0_scaling_benchmark", params.stream_key())
        protocols._run_phase(tissue, params.replace(snapshot_every=0.0, snapshot_times=()), gen,
                             a.steps * params.dt, tissue.phase, tissue.phase == "reconstruction", None, "h0", False)
    finally:
        mechanics.relax = real_relax
    df = pd.DataFrame(rows[1:])  # the first step has no warm start to replay
    keys = ["1,1"] + [f"{c:g},{ang:g}" for c, ang in variants]
    rtol = params.solver_residual_rtol
    print(pd.DataFrame({k: [df[f"it {k}"].sum(), df[f"it {k}"].median(), int((df[f"rho {k}"] > rtol).sum()),
                            df[f"s {k}"].sum(), np.median(100 * (df[f"E {k}"] / df["E 1,1"] - 1))] for k in keys},
                       index=["total iterations", "median iterations", f"steps above rho {rtol:g}", "seconds",
                              "median energy diff. %"]).round(3).to_string())
    return 0


if __name__ == "__main__":
    sys.exit(main())
