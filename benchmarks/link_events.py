"""Where the relax iterations go after a link event (docs/performance.md, "Link events").

    python benchmarks/link_events.py RUN.h5 [--snapshot -1] [--steps 60] [--set NAME=VALUE ...] [-o out.csv]

Continues a homeostasis or a reconstruction from one of its snapshots (``--snapshot``, default the
last; with its parameters, and after the injury with every injury process on; the default dynamic
tissue makes a few link events per step) for ``--steps`` steps of the protocol's own loop
(``protocols._run_phase``) and, at every step, replays the step's relax on copies of its input in
four ways, each from the same warm start (the neighbour lists with their L-BFGS memory, step factor
and multipliers):

* ``as_run``: the protocol's relax (a link made or broken since the last step clears the memory);
* ``carried``: the same input, the memory carried across the change of the link set;
* ``no_events``: the step without its link update (the state before ``update_links``), memory carried:
  what the step costs when no link changes;
* ``no_events_fresh``: the same, the memory cleared: what a cleared memory alone costs.

Writes one row per step (links broken / formed, iterations, backtracks, the residual of the input,
wall time of each replay) and prints the medians. The protocol itself runs ``as_run``.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from ecmfate import events, io, mechanics, protocols, rng  # noqa: E402
from ecmfate.mechanics import minimiser  # noqa: E402
from ecmfate.mechanics.stationarity import _residual  # noqa: E402,F401  (kept for interactive use)
from ecmfate.params import Params  # noqa: E402


def _carry_key(nl, tissue):
    """Make the memory in ``nl`` count as valid for ``tissue``'s link set (the key _loop_lbfgs checks)."""
    order, _, _ = minimiser._clusters(nl, tissue.pairs, tissue.n_fibers)
    pairs, ell = tissue.pairs[order], tissue.ell[order]
    key = (tissue.n_cells, tissue.n_fibers, pairs.tobytes(), np.abs(ell).tobytes())
    nl.solver_history = (key, nl.solver_history[1])


def _clear(nl):
    nl.solver_history = ((0, 0, b"", b""), ())


def _timed(tissue, params, nl):
    t0 = time.perf_counter()
    _, info = minimiser.relax(tissue, params, nl)
    return info, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="a homeostasis or reconstruction file")
    ap.add_argument("--snapshot", type=int, default=-1, help="index of the snapshot to continue from")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--seed", type=int, default=101, help="seed of the continuation's random stream")
    ap.add_argument("-o", "--output", default=None, help="CSV of the per-step rows")
    a = ap.parse_args(argv)
    run = io.read_run(a.run)
    over = dict(s.split("=", 1) for s in a.set)
    params = Params.from_dict({**run.params.to_dict(), **over})
    tissue = run.snapshots[a.snapshot].copy()
    injured = tissue.phase == "reconstruction"
    cap = params.n_cells_target if (params.cell_population_cap == "always" or
                                    (params.cell_population_cap == "homeostasis" and not injured)) else None
    before_links = {}
    real_update = events.update_links

    def update_links(t, p, g):
        before_links["t"] = t.copy()
        out = real_update(t, p, g)
        before_links["broken"], before_links["formed"] = out[1], out[2]
        return out

    rows = []
    real_relax = mechanics.relax

    prev = {"n_fibers": tissue.n_fibers, "n_cells": tissue.n_cells}

    def relax(t, p, nl=None):
        row = {"t": t.t, "broken": before_links.get("broken", 0), "formed": before_links.get("formed", 0),
               "new_fibres": t.n_fibers - prev["n_fibers"], "new_cells": t.n_cells - prev["n_cells"]}
        prev.update(n_fibers=t.n_fibers, n_cells=t.n_cells)
        if nl is not None:
            pre = before_links["t"]
            pre.W_cell = mechanics.cell_fiber_strength(pre, p)
            nl_c = copy.deepcopy(nl)
            _carry_key(nl_c, t)
            info, sec = _timed(t, p, nl_c)
            row.update(carried_it=info.iterations, carried_bt=info.backtracks, carried_s=sec,
                       carried_rho=info.residual)
            nl_n = copy.deepcopy(nl)
            info, sec = _timed(pre, p, nl_n)
            row.update(no_events_it=info.iterations, no_events_bt=info.backtracks, no_events_s=sec)
            nl_f = copy.deepcopy(nl)
            _clear(nl_f)
            info, sec = _timed(pre, p, nl_f)
            row.update(no_events_fresh_it=info.iterations, no_events_fresh_bt=info.backtracks,
                       no_events_fresh_s=sec)
        t0 = time.perf_counter()
        out, info = real_relax(t, p, nl)
        row.update(as_run_it=info.iterations, as_run_bt=info.backtracks, as_run_s=time.perf_counter() - t0,
                   as_run_rho=info.residual, n_links=t.n_links)
        rows.append(row)
        return out, info

    events.update_links = update_links
    mechanics.relax = relax
    try:
        gen = rng.stream(a.seed, "link_events_benchmark", params.stream_key())
        protocols._run_phase(tissue, params.replace(snapshot_every=0.0, snapshot_times=()), gen,
                             a.steps * params.dt, tissue.phase, injured, cap, "link events", False)
    finally:
        events.update_links = real_update
        mechanics.relax = real_relax
    df = pd.DataFrame(rows[1:])  # the first step has no warm start to replay
    if a.output:
        df.to_csv(a.output, index=False)
    ev = df["broken"] + df["formed"] > 0
    print(f"{len(df)} steps, {int(ev.sum())} with link events (median {df['broken'].median():g} broken, "
          f"{df['formed'].median():g} formed per step), {int((df['new_fibres'] > 0).sum())} with new fibres, "
          f"{int((df['new_cells'] > 0).sum())} with new cells")
    for label, sel in (("no event of any kind", ~ev & (df["new_fibres"] == 0) & (df["new_cells"] == 0)),
                       ("link events only", ev & (df["new_fibres"] == 0) & (df["new_cells"] == 0)),
                       ("new fibres", df["new_fibres"] > 0), ("new cells", df["new_cells"] > 0)):
        if sel.any():
            print(f"  {label}: {int(sel.sum())} steps, as-run iterations median {df.loc[sel, 'as_run_it'].median():g}, "
                  f"mean {df.loc[sel, 'as_run_it'].mean():.1f}")
    cols = ["as_run", "carried", "no_events", "no_events_fresh"]
    summ = pd.DataFrame({c: [df[f"{c}_it"].median(), df[f"{c}_it"].mean(), df[f"{c}_bt"].mean(),
                             1e3 * df[f"{c}_s"].median()] for c in cols},
                        index=["median iterations", "mean iterations", "mean backtracks", "median ms"])
    print(summ.round(1).to_string())
    return 0


if __name__ == "__main__":
    sys.exit(main())
