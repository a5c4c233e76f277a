"""Where one relax iteration's time goes (docs/performance.md, "Where an iteration's time goes").

    python benchmarks/iteration_profile.py INJURED.h5 [--nu-f 0.25] [--p-f 0.2] [--nu-death 0.5]
        [--seed 1] [--t 4] [--top 16] [--timers]

Runs ``ecmfate reconstruct`` on an injured tissue for ``--t`` reference times under cProfile (the
numba kernels appear as their own entries: a call into a compiled dispatcher is profiled as a C
call) and prints the relax iterations, the time per iteration, and, for the ``--top`` most expensive
functions reached from ``mechanics.minimiser.relax`` (kernels and Python alike), their own time
(``tottime``) as a share of the relaxes' cumulative time. A function also called outside the relax
(a NumPy reduction, say) counts with all its calls, so its share is an upper bound. Run it on a quiet machine: the
shares are the figures to compare (cProfile adds about the same overhead to every call).

With ``--timers`` it runs without cProfile and times instead every call from Python into a compiled
kernel (every numba dispatcher bound in a module of the package, each replaced by a timing wrapper)
made within a relax, and each relax as a whole: the kernels' share of the relaxes' wall time, and
the rest (the Python around the kernels and the NumPy calls it makes), with the wrappers' own cost,
measured on an empty kernel, taken off. The relaxes' time over the kernels' is the most that
compiling the whole iteration (the same kernels, no Python between them) could gain.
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
    ap.add_argument("--timers", action="store_true", help="time the kernels' calls instead of profiling")
    args = ap.parse_args(argv)
    if args.timers:
        return kernel_timers(args)

    from ecmfate import cli
    from ecmfate.mechanics import minimiser

    with tempfile.TemporaryDirectory() as tmp:
        cli.main(["warmup"])  # compile / load every kernel outside the profile
        prof = cProfile.Profile()
        prof.enable()
        rc = _reconstruct(args, tmp)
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


def _reconstruct(args, tmp) -> int:
    from ecmfate import cli

    return cli.main(["reconstruct", str(args.injured), "--nu-f", args.nu_f, "--p-f", args.p_f, "--nu-death",
                     args.nu_death, "--seed", args.seed, "--set", f"t_reconstruction={args.t:g}", "-o",
                     str(Path(tmp) / "run.h5"), "-q"])


def kernel_timers(args) -> int:
    """The ``--timers`` mode (module docstring)."""
    import time
    from collections import defaultdict

    from numba import njit
    from numba.core.dispatcher import Dispatcher

    import ecmfate.mechanics
    from ecmfate import cli

    cli.main(["warmup"])
    seconds, calls = defaultdict(float), defaultdict(int)
    inside = [False]
    clock = time.perf_counter

    def timed(name, kernel):
        def wrapper(*a, **k):
            if not inside[0]:
                return kernel(*a, **k)
            t0 = clock()
            try:
                return kernel(*a, **k)
            finally:
                seconds[name] += clock() - t0
                calls[name] += 1
        return wrapper

    wrappers, originals = {}, []
    for mod in [m for n, m in sys.modules.items() if n.startswith("ecmfate") and m is not None]:
        for name, obj in list(vars(mod).items()):
            if isinstance(obj, Dispatcher):
                key = f"{obj.py_func.__module__.removeprefix('ecmfate.')}.{obj.__name__}"
                wrappers.setdefault(id(obj), timed(key, obj))
                originals.append((mod, name, obj))
                setattr(mod, name, wrappers[id(obj)])

    relax = ecmfate.mechanics.relax
    originals.append((ecmfate.mechanics, "relax", relax))
    totals = {"seconds": 0.0, "calls": 0, "iterations": 0}

    def timed_relax(*a, **k):
        inside[0] = True
        t0 = clock()
        try:
            out = relax(*a, **k)
        finally:
            totals["seconds"] += clock() - t0
            inside[0] = False
        totals["calls"] += 1
        totals["iterations"] += out[1].iterations
        return out

    ecmfate.mechanics.relax = timed_relax

    @njit
    def empty():
        return 0

    bare, wrapped = empty, timed("empty", empty)
    bare()
    inside[0] = True
    best = []
    for fn in (bare, wrapped):
        t0 = clock()
        for _ in range(200_000):
            fn()
        best.append((clock() - t0) / 200_000)
    inside[0] = False
    overhead = best[1] - best[0]  # the wrapper's own cost per call
    del seconds["empty"], calls["empty"]

    try:
        with tempfile.TemporaryDirectory() as tmp:
            rc = _reconstruct(args, tmp)
    finally:  # the package as it was
        for mod, name, obj in originals:
            setattr(mod, name, obj)
    if rc:
        return rc
    n_calls = sum(calls.values())
    relax_s, kernels_s = totals["seconds"] - n_calls * overhead, sum(seconds.values())
    n_iter = totals["iterations"]
    print(f"relax: {totals['calls']} calls, {relax_s:.2f} s (the wrappers' {n_calls} calls x "
          f"{1e6 * overhead:.2f} us taken off), {n_iter} iterations, {1e3 * relax_s / n_iter:.3f} ms per iteration")
    print(f"kernels: {kernels_s:.2f} s ({100 * kernels_s / relax_s:.1f} %), {n_calls / n_iter:.1f} calls per "
          f"iteration; the rest (Python and NumPy) {relax_s - kernels_s:.2f} s; relax / kernels = "
          f"{relax_s / kernels_s:.2f}")
    print(f"{'share':>6}  {'s':>7}  {'calls':>7}  kernel")
    for name, sec in sorted(seconds.items(), key=lambda kv: -kv[1])[:args.top]:
        print(f"{100 * sec / relax_s:5.1f}%  {sec:7.3f}  {calls[name]:7d}  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
