"""Where the relaxes that end at the iteration cap are, and whether their residual is genuine
(docs/performance.md, "Where the steps at the iteration cap are").

    python benchmarks/capped_steps.py ROOT [--nu-death 0.5] [--window 5 25]
    python benchmarks/capped_steps.py ROOT --replay RUN.h5 --snapshot 17 --steps 30

The first form reads every reconstruction file under ROOT/results/reconstruction at that ν_D* and
counts, per tissue, the recorded steps that end at the iteration cap (``solver_max_iter``) above
``solver_residual_rtol``, over the whole run and within ``--window`` reference times after the
injury, and prints the time of each seed-1 run's first capped step.

The second continues RUN.h5 from one of its snapshots for ``--steps`` steps of the protocol's loop
(continuation seed 101) and, at every step whose relax ends above the tolerance, recomputes the
stopping test's residual at the returned state twice: with the residual's own 50-sweep contact NNLS
and with the NNLS swept to convergence (200 000 sweeps); equal values mean that the stall is the
minimiser's, not an unconverged stopping test. Prints both, with the residual's parts (cells, fibre
centres, angles).
"""

from __future__ import annotations

import argparse
import glob
import math
import os
import re
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import h5py  # noqa: E402
import numpy as np  # noqa: E402
from grid_stats import CAP, RHO  # noqa: E402 (benchmarks/, the script's folder: the cap and the tolerance)

from ecmfate import io, mechanics, protocols, rng  # noqa: E402
from ecmfate.mechanics import minimiser  # noqa: E402
from ecmfate.mechanics import stationarity as st  # noqa: E402
from ecmfate.mechanics.energy import _eval  # noqa: E402
from ecmfate.mechanics.neighbour_lists import update_neighbour_lists  # noqa: E402
from ecmfate.mechanics.tangent import CG_MAX_ITER, CG_RTOL, DIRECT_MAX_LINKS  # noqa: E402
from ecmfate.params import Params  # noqa: E402


def capped_table(root: Path, nu_death: str, window: tuple[float, float]) -> None:
    for tissue in ("regular", "moderate", "dynamic"):
        files = sorted(glob.glob(str(root / f"results/reconstruction/{tissue}/*_nuD~{nu_death}/seed~*.h5")))
        if not files:
            continue
        total = inside = steps = steps_inside = 0
        first = []
        for f in files:
            with h5py.File(f, "r") as h:
                it, rho, t = (h[f"timeseries/{k}"][()] for k in ("relax_iterations", "relax_residual", "t"))
                t_inj = float(t[0])  # the first record is the injured state
            capped = (it >= CAP) & (rho > RHO + 1e-12)
            w = (t >= t_inj + window[0]) & (t <= t_inj + window[1])
            total, inside = total + capped.sum(), inside + (capped & w).sum()
            steps, steps_inside = steps + len(t), steps_inside + w.sum()
            if f.endswith("seed~1.h5") and capped.any():
                first.append(float(t[capped][0] - t_inj))
        print(f"{tissue}: {len(files)} runs, capped {total} of {steps} recorded steps ({100 * total / steps:.1f} %); "
              f"within t_inj + {window[0]:g}..{window[1]:g}: {inside} of {steps_inside} "
              f"({100 * inside / max(steps_inside, 1):.1f} %, {100 * inside / max(total, 1):.0f} % of the capped)")
        if first:
            print(f"  seed 1: first capped step at t_inj + {min(first):.2f} .. {max(first):.2f}")


def residual_parts(tissue, params: Params, sweeps: int):
    """The stopping test's residual (stationarity._residual) at ``tissue`` with a contact NNLS of
    ``sweeps`` sweeps; returns (rho, (cells, fibre centres, angles))."""
    nl = update_neighbour_lists(None, tissue, params)
    order, starts, _ = minimiser._clusters(nl, tissue.pairs, tissue.n_fibers)
    pairs, ell = tissue.pairs[order], tissue.ell[order]
    _, gX, gY, gth = _eval(tissue.X, tissue.R, tissue.Y, tissue.theta, tissue.W_cell, pairs, tissue.box_length,
                           params, nl, True, params.solver_kink_smoothing)
    w = params.solver_theta_factor
    gn2 = max(st._metric_norm2(gX, gY, gth, w), st.RESIDUAL_FORCE_FLOOR**2)
    gTY, gTth = gY.copy(), gth.copy()
    if len(pairs):
        st._tangent_links(tissue.theta, pairs, ell, w, gTY, gTth, np.zeros((len(pairs), 2)), CG_RTOL, CG_MAX_ITER,
                          starts, DIRECT_MAX_LINKS)
    rX = np.empty_like(gX)
    st._contact_nnls(tissue.X, tissue.R, nl.cell_cell, tissue.box_length, gX, params.overlap_tol, sweeps, rX)
    parts = (float(np.sum(rX**2)), float(np.sum(gTY**2)), float(w * np.sum(gTth**2)))
    return math.sqrt(sum(parts) / gn2), tuple(math.sqrt(x / gn2) for x in parts)


def replay(run_file: str, snapshot: int, n_steps: int) -> None:
    run = io.read_run(run_file)
    params = run.params
    snap = run.snapshots[snapshot]
    print(f"t = {snap.t:g}: {snap.n_cells} cells, {snap.n_fibers} fibres, {snap.n_links} links")
    real = mechanics.relax

    def relax(t, p, nl=None):
        out, info = real(t, p, nl)
        if info.residual > p.solver_residual_rtol:
            r50, p50 = residual_parts(out, p, 50)
            rc, pc = residual_parts(out, p, 200_000)
            print(f"t {t.t:.2f}: {info.iterations} iterations, rho {info.residual:.4f}; 50 sweeps {r50:.4f} "
                  f"{np.round(p50, 4)}, converged NNLS {rc:.4f} {np.round(pc, 4)}", flush=True)
        return out, info

    mechanics.relax = relax
    try:
        gen = rng.stream(101, "h0_scaling_benchmark", params.stream_key())  # relax_variants.py's stream
        protocols._run_phase(snap.copy(), params.replace(snapshot_every=0.0, snapshot_times=()), gen,
                             n_steps * params.dt, snap.phase, snap.phase == "reconstruction", None, "capped", False)
    finally:
        mechanics.relax = real


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("root", type=Path, help="the clone that ran the study")
    ap.add_argument("--nu-death", default="0.5")
    ap.add_argument("--window", nargs=2, type=float, default=(5.0, 25.0), metavar=("FROM", "TO"))
    ap.add_argument("--replay", metavar="RUN.h5", help="a reconstruction file to continue (second form)")
    ap.add_argument("--snapshot", type=int, default=17)
    ap.add_argument("--steps", type=int, default=30)
    a = ap.parse_args(argv)
    if a.replay:
        replay(a.replay, a.snapshot, a.steps)
    else:
        if not re.fullmatch(r"[0-9.e+-]+", a.nu_death):
            ap.error(f"--nu-death {a.nu_death!r}: a number as the paths write it (0.5, 1)")
        capped_table(a.root, a.nu_death, tuple(a.window))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
