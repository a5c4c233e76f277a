"""Where one relax iteration's time goes (docs/performance.md, "Where an iteration's time goes").

    python benchmarks/iteration_profile.py INJURED.h5 [--nu-f 0.25] [--p-f 0.2] [--nu-death 0.5]
        [--seed 1] [--t 4] [--top 16]

Runs ``ecmfate reconstruct`` on an injured tissue for ``--t`` reference times under cProfile (the
numba kernels appear as their own entries: a call into a compiled dispatcher is profiled as a C
call) and prints the relax iterations, the time per iteration, and, for the ``--top`` most expensive
functions reached from ``mechanics.minimiser.relax`` (kernels and Python alike), their own time
(``tottime``) as a share of the relaxes' cumulative time. A function also called outside the relax
(a NumPy reduction, say) counts with all its calls, so its share is an upper bound. Run it on a quiet machine: the
shares are the figures to compare (cProfile adds about the same overhead to every call).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("injured", type=Path)
    ap.add_argument("--nu-f", default="0.25")
    ap.add_argument("--p-f", default="0.2")
    ap.add_argument("--nu-death", default="0.5")
    ap.add_argument("--seed", default="1")
    ap.add_argument("--t", type=float, default=4.0, help="t_reconstruction (reference times)")
    ap.add_argument("--top", type=int, default=16)
    args = ap.parse_args(argv)

    from ecmfate import cli
    from ecmfate.mechanics import minimiser

    with tempfile.TemporaryDirectory() as tmp:
        cli.main(["warmup"])  # compile / load every kernel outside the profile
        prof = cProfile.Profile()
        prof.enable()
        rc = cli.main(["reconstruct", str(args.injured), "--nu-f", args.nu_f, "--p-f", args.p_f,
                       "--nu-death", args.nu_death, "--seed", args.seed, "--set", f"t_reconstruction={args.t:g}",
                       "-o", str(Path(tmp) / "run.h5"), "-q"])
        prof.disable()
    if rc:
        return rc

    stats = pstats.Stats(prof)
    relax_key = next(k for k in stats.stats if k[2] == "relax" and k[0] == minimiser.__file__)
    relax_time = stats.stats[relax_key][3]
    calls = stats.stats[relax_key][1]
    # every function called (directly or not) from relax: walk the callers graph downwards
    below, todo = set(), [relax_key]
    callees = {}
    for key, (_, _, _, _, callers) in stats.stats.items():
        for caller in callers:
            callees.setdefault(caller, set()).add(key)
    while todo:
        for key in callees.get(todo.pop(), ()):
            if key not in below:
                below.add(key)
                todo.append(key)
    rows = sorted(((stats.stats[k][2], k) for k in below | {relax_key}), reverse=True)[:args.top]
    n_iter = next(v[1] for k, v in stats.stats.items() if k[2] == "_stationary")  # one residual per iteration
    print(f"relax: {calls} calls, {relax_time:.2f} s, {n_iter} iterations, "
          f"{1e3 * relax_time / n_iter:.2f} ms per iteration")
    print(f"{'share':>6}  {'own s':>7}  {'calls':>7}  function")
    for tottime, k in rows:
        ncalls = stats.stats[k][1]
        name = f"{Path(k[0]).name}:{k[1]}({k[2]})" if k[0] != "~" else k[2]
        print(f"{100 * tottime / relax_time:5.1f}%  {tottime:7.3f}  {ncalls:7d}  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
