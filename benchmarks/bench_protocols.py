"""Benchmark of the protocols at paper size (1600 fibres, |Omega| = 1300), one core.

Reports the wall time of one homeostasis run and of one 80 t_ref reconstruction, steps per
second, and the share of the time spent in the constrained minimiser (``mechanics.relax``) and
in the SPH transport; then a profile of the reconstruction job: every process of the time step
(timed by wrapping the functions ``protocols._run_phase`` calls) and the job's other costs
(interpreter start-up and imports, numba cache loading, the HDF5 file, the quantifiers).
Usage: ``python benchmarks/bench_protocols.py [--tissue regular] [--seed 1]``;
writes benchmarks/out/protocols.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # one core: NumPy's BLAS too
    os.environ.setdefault(_v, "1")

from ecmfate import events, fields, io, mechanics, protocols, quantifiers, signals  # noqa: E402
from ecmfate.params import Params  # noqa: E402

#: (label, module, function) of every part of a time step, in the step's order
STEP_PARTS = [
    ("PIC fields (rho, rho_l, rho_R, grad rho)", fields, "compute_fields"),
    ("cell insemination (nu_a)", events, "inseminate_cells"),
    ("fibre diamonds (nu_f, P_f links)", events, "inseminate_fibers"),
    ("signal insemination (nu_R)", events, "inseminate_signals"),
    ("signal death", events, "kill_signals"),
    ("cell growth", events, "grow_cells"),
    ("link update (unlink, crossings, link)", events, "update_links"),
    ("W~_k (local alignment)", mechanics, "cell_fiber_strength"),
    ("constrained minimisation (relax)", mechanics, "relax"),
    ("SPH transport", signals, "transport_signals"),
    ("time-series row", protocols, "_row"),
    ("band diagnostics (recorded steps)", protocols, "_diag_row"),
]

_STARTUP = ("import time; t0 = time.perf_counter(); import ecmfate.cli, ecmfate.protocols, ecmfate.io, "
            "ecmfate.quantifiers; print(time.perf_counter() - t0)")

TISSUES = {"regular": (0.1, 1e-3), "moderate": (0.35, 1e-2), "dynamic": (0.35, 1e-1)}


class Timer:
    """Wraps a module function and accumulates its wall time."""

    def __init__(self, module, name):
        self.module, self.name, self.total, self.calls = module, name, 0.0, 0
        self.inner = getattr(module, name)

        def wrapped(*a, **k):
            t0 = time.perf_counter()
            try:
                return self.inner(*a, **k)
            finally:
                self.total += time.perf_counter() - t0
                self.calls += 1

        setattr(module, name, wrapped)

    def reset(self):
        self.total, self.calls = 0.0, 0

    def restore(self):
        setattr(self.module, self.name, self.inner)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tissue", default="regular", choices=sorted(TISSUES))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--nu-f", type=float, default=2.0)
    ap.add_argument("--P-f", type=float, default=0.5)
    args = ap.parse_args()
    chi, nud = TISSUES[args.tissue]
    p = Params(chi_l=chi, nu_d=nud)
    # warm the JIT (and its cache) on a tiny run so compile time is not measured
    tiny = p.replace(domain_area=144.0, n_fibers=177, N_omega=144, n_cells_target=21, t_homeostasis=0.1,
                     t_reconstruction=0.1)
    h = protocols.homeostasis(tiny, 0)
    protocols.reconstruct(*protocols.injure(h.snapshots[-1], tiny), tiny, 0)

    relax_t = Timer(mechanics, "relax")
    sph_t = Timer(signals, "transport_signals")
    rows = []
    t0 = time.perf_counter()
    hom = protocols.homeostasis(p, args.seed)
    t_h = time.perf_counter() - t0
    n_h = round(p.t_homeostasis / p.dt)
    rows.append(("homeostasis", p.t_homeostasis, n_h, t_h, relax_t.total, sph_t.total, hom.snapshots[-1]))
    relax_t.reset()
    sph_t.reset()
    pre, inj = protocols.injure(hom.snapshots[-1], p)
    q = p.replace(nu_f=args.nu_f, P_f=args.P_f)
    t0 = time.perf_counter()
    rec = protocols.reconstruct(pre, inj, q, args.seed)
    t_r = time.perf_counter() - t0
    n_r = round(q.t_reconstruction / q.dt)
    rows.append((f"reconstruction (nu_f* {args.nu_f:g}, P_f {args.P_f:g})", q.t_reconstruction, n_r, t_r,
                 relax_t.total, sph_t.total, rec.snapshots[-1]))
    relax_t.restore()
    sph_t.restore()

    # the reconstruction job, part by part
    timers = [(label, Timer(m, name)) for label, m, name in STEP_PARTS]
    t0 = time.perf_counter()
    rec = protocols.reconstruct(pre, inj, q, args.seed)
    t_loop = time.perf_counter() - t0
    for _, t in timers:
        t.restore()
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        io.write_run(Path(d) / "rec.h5", q, rec.snapshots, rec.timeseries, io.provenance(seed=args.seed))
        t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    quantifiers.quantify_snapshots(rec.snapshots, q)
    t_quant = time.perf_counter() - t0
    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    t0 = time.perf_counter()
    imports = float(subprocess.run([sys.executable, "-c", _STARTUP], capture_output=True, text=True, env=env,
                                   check=True).stdout)
    t_proc = time.perf_counter() - t0
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "ecmfate", "warmup"], capture_output=True, env=env, check=True)
    t_warm = time.perf_counter() - t0  # start-up + cache loading + a tiny run of every stage
    parts = [(label, t.total, t.calls) for label, t in timers]
    rest = t_loop - sum(x for _, x, _ in parts)
    job = t_loop + t_write + t_quant + t_proc
    prof = [
        "",
        f"## Where a reconstruction job's time goes (nu_f* {args.nu_f:g}, P_f {args.P_f:g}, {n_r} steps)",
        "",
        "| part | calls | s | share of the job | ms per step |",
        "|---|---|---|---|---|",
    ]
    for label, x, calls in parts + [("rest of the step loop (snapshot copies, bookkeeping)", rest, "")]:
        prof.append(f"| {label} | {calls} | {x:.2f} | {100 * x / job:.0f} % | {1e3 * x / n_r:.2f} |")
    prof += [
        f"| HDF5 file ({len(rec.snapshots)} snapshots, time series) | 1 | {t_write:.2f} | "
        f"{100 * t_write / job:.0f} % | |",
        f"| quantifiers of every snapshot (CSV) | 1 | {t_quant:.2f} | {100 * t_quant / job:.0f} % | |",
        f"| process start-up (interpreter, imports {imports:.2f} s) | 1 | {t_proc:.2f} | "
        f"{100 * t_proc / job:.0f} % | |",
        f"| **job** | | **{job:.1f}** | 100 % | |",
        "",
        f"`ecmfate warmup` in a fresh process (start-up, numba cache loading, one tiny step of every stage): "
        f"{t_warm:.2f} s.",
    ]

    lines = [
        "# Protocol benchmark",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, one numba thread; tissue {args.tissue} "
        f"(chi_l {chi}, nu_d {nud}), seed {args.seed}, dt {p.dt}. JIT warm-up excluded.",
        "",
        "| run | t_ref | steps | wall (s) | steps/s | in relax | in SPH | final cells / fibres / links / signals |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, T, n, wall, tr, ts, s in rows:
        lines.append(f"| {name} | {T:g} | {n} | {wall:.1f} | {n / wall:.0f} | {100 * tr / wall:.0f} % | "
                     f"{100 * ts / wall:.0f} % | {s.n_cells} / {s.n_fibers} / {s.n_links} / {s.n_signals} |")
    text = "\n".join(lines + prof) + "\n"
    print(text)
    out = Path(__file__).parent / "out"
    out.mkdir(exist_ok=True)
    (out / "protocols.md").write_text(text)


if __name__ == "__main__":
    main()
