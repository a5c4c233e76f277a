"""Do other ways of relaxing a step lower its iterations? (docs/performance.md, "Where an iteration's
time goes").

    python benchmarks/relax_variants.py RUN.h5 --snapshot 42 --steps 40 [--variant h0:C,A] [--variant smooth:D]

Continues a reconstruction from one of its snapshots for ``--steps`` steps of the protocol's own loop
(``protocols._run_phase``) and at every step replays the step's relax from the same warm start (a
copy of its input and of the neighbour lists with their memory), one replay per ``--variant``
(repeatable; default h0:0.25,1 h0:4,1 h0:1,0.25 h0:1,4):

* ``h0:C,A``: H0 = gamma P instead of gamma M in the two-loop recursion and in gamma = s.y / y.P y,
  P = M with the cells' block scaled by C and the angles' block by A; the stopping test keeps M. It
  runs a copy of ``minimiser._loop_lbfgs`` whose source is patched here (three lines, each asserted
  present, so the script fails loudly when the loop changes); C = A = 1 is the default's arithmetic.
* ``smooth:D``: a continuation in the kink smoothing: relax at solver_kink_smoothing = D, then at the
  run's own value from there (the L-BFGS memory cleared before each, as it belongs to another
  objective); iterations of both stages counted.

The protocol's own relax, which drives the trajectory, is the unpatched default. Prints per
variant: total and median iterations, steps ending above solver_residual_rtol, seconds, and the
median and largest energy difference (W_delta of the run's own smoothing) from the default's result.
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
from link_events import _clear  # noqa: E402 (benchmarks/, the script's folder)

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
            raise SystemExit(f"relax_variants: minimiser._loop_lbfgs no longer contains {old.strip()!r}")
        src = src.replace(old, new)
    namespace = dict(minimiser.__dict__, H0_CELL_SCALE=1.0, H0_ANGLE_SCALE=1.0)
    exec(compile(src, minimiser.__file__, "exec"), namespace)  # noqa: S102 - a benchmark's own patch
    return namespace


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="a reconstruction file")
    ap.add_argument("--snapshot", type=int, default=-1)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--variant", action="append", default=[], metavar="KIND:VALUE")
    ap.add_argument("--seed", type=int, default=101, help="seed of the continuation's random stream")
    a = ap.parse_args(argv)
    variants = {}
    for v in a.variant or ["h0:0.25,1", "h0:4,1", "h0:1,0.25", "h0:1,4"]:
        kind, _, value = v.partition(":")
        if kind == "h0":
            variants[v] = (kind, tuple(float(x) for x in value.split(",")))
        elif kind == "smooth":
            variants[v] = (kind, float(value))
        else:
            ap.error(f"--variant {v}: expected h0:C,A or smooth:D")
    run = io.read_run(a.run)
    params = run.params
    tissue = run.snapshots[a.snapshot].copy()
    print(f"t = {tissue.t:g}: {tissue.n_cells} cells, {tissue.n_fibers} fibres, {tissue.n_links} links")
    patched = _patched_loop()
    default_loop = minimiser._loop_lbfgs
    real_relax = mechanics.relax
    rows = []

    def replay(kind, value, t, p, nl):
        if kind == "h0":
            minimiser._loop_lbfgs = patched["_loop_lbfgs"]
            patched["H0_CELL_SCALE"], patched["H0_ANGLE_SCALE"] = value
            try:
                out, info = real_relax(t.copy(), p, copy.deepcopy(nl))
            finally:
                minimiser._loop_lbfgs = default_loop
            return out, info.iterations, info.residual
        nl = copy.deepcopy(nl)
        _clear(nl)
        mid, first = real_relax(t.copy(), p.replace(solver_kink_smoothing=value), nl)
        _clear(nl)
        out, info = real_relax(mid, p, nl)
        return out, first.iterations + info.iterations, info.residual

    def relax(t, p, nl=None):
        row = {}
        if nl is not None:
            for name, (kind, value) in variants.items():
                t0 = time.perf_counter()
                out, its, rho = replay(kind, value, t, p, nl)
                row.update({f"it {name}": its, f"rho {name}": rho, f"s {name}": time.perf_counter() - t0,
                            f"E {name}": mechanics.energy(out, p, smoothing=p.solver_kink_smoothing)})
        t0 = time.perf_counter()
        out, info = real_relax(t, p, nl)
        row.update({"it default": info.iterations, "rho default": info.residual, "s default": time.perf_counter() - t0,
                    "E default": mechanics.energy(out, p, smoothing=p.solver_kink_smoothing)})
        rows.append(row)
        return out, info

    mechanics.relax = relax
    try:
        gen = rng.stream(a.seed, "h0_scaling_benchmark", params.stream_key())  # the name the table was made with
        protocols._run_phase(tissue, params.replace(snapshot_every=0.0, snapshot_times=()), gen,
                             a.steps * params.dt, tissue.phase, tissue.phase == "reconstruction", None, "variants",
                             False)
    finally:
        mechanics.relax = real_relax
    df = pd.DataFrame(rows[1:])  # the first step has no warm start to replay
    keys = ["default", *variants]
    rtol = params.solver_residual_rtol
    diff = {k: 100 * (df[f"E {k}"] / df["E default"] - 1) for k in keys}
    print(pd.DataFrame({k: [df[f"it {k}"].sum(), df[f"it {k}"].median(), int((df[f"rho {k}"] > rtol).sum()),
                            df[f"s {k}"].sum(), np.median(diff[k]), np.max(np.abs(diff[k]))] for k in keys},
                       index=["total iterations", "median iterations", f"steps above rho {rtol:g}", "seconds",
                              "median energy diff. %", "largest |energy diff.| %"]).round(3).to_string())
    return 0


if __name__ == "__main__":
    sys.exit(main())
