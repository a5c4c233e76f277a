"""Do other ways of relaxing a step lower its iterations? (docs/performance.md, "Where an iteration's
time goes").

    python benchmarks/relax_variants.py RUN.h5 --snapshot 42 --steps 40 [--variant h0:C,A] [--variant smooth:D]
        [--variant newton:K,ETA[,lbfgs][,fixed][,cheapS]] [--variant plateau:K,EPS,RHO] [--variant tight:RHO]
        [--reference VARIANT]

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
* ``newton:K,ETA``: a truncated-Newton direction instead of the two-loop recursion's (:class:`Newton`:
  at most K Hessian products by forward differences of the reduced gradient, CG stopped at
  |res| <= ETA |r|); ``lbfgs``: the L-BFGS recursion as CG's preconditioner instead of gamma M;
  ``fixed``: the products reuse the links' tangent projector of the current iterate instead of
  preparing one at z + eps p; ``cheapS``: products at about the cost of one gradient
  (:class:`CheapProducts`: the projector of z, the contacts' touching set and multipliers of z, S
  warm Gauss-Seidel sweeps instead of the 50-sweep contact solve). The line search, the
  projections and the stopping test are the loop's.
* ``plateau:K,EPS,RHO``: the default, with one more exit (:class:`Plateau`): stop when the exact W
  changed by at most EPS (relative) over the last K iterations and the residual is at most RHO.
* ``tight:RHO``: the default with solver_residual_rtol = RHO and up to 5000 iterations (a reference).

The protocol's own relax, which drives the trajectory, is the unpatched default. Prints per
variant: total and median iterations, steps ending above solver_residual_rtol, CPU seconds (process
time of this single-threaded process, so that other jobs beside it do not enter), and the median and
largest energy difference (W_delta of the run's own smoothing, and the exact W) from the default's
result (or ``--reference``'s), for each Newton variant its Hessian products, CG exits at negative
curvature and L-BFGS fallbacks, and for each plateau variant the relaxes its test ended.
"""

from __future__ import annotations

import argparse
import copy
import inspect
import math
import os
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from link_events import _clear  # noqa: E402 (benchmarks/, the script's folder)
from numba import njit  # noqa: E402

from ecmfate import io, mechanics, protocols, rng  # noqa: E402
from ecmfate.mechanics import minimiser  # noqa: E402
from ecmfate.mechanics.periodic import image  # noqa: E402

PATCH = (
    ("    Mw = np.concatenate([np.ones(2 * n + 2 * m), np.full(m, w_th)])\n",
     "    Mw = np.concatenate([np.ones(2 * n + 2 * m), np.full(m, w_th)])\n    Pw = Mw.copy()\n"
     "    Pw[:2 * n] *= H0_CELL_SCALE\n    Pw[2 * n + 2 * m:] *= H0_ANGLE_SCALE\n"),
    ("hist.direction(r, gamma, Mw)", "hist.direction(r, gamma, Pw)"),
    ("gamma = sy / float(y @ (Mw * y))", "gamma = sy / float(y @ (Pw * y))"),
)


NEWTON_PATCH = (("d = hist.direction(r, gamma, Mw)", "d = NEWTON_DIRECTION(c, r, gamma, Mw, hist)"),)
PLATEAU_PATCH = (("        if rho <= p.solver_residual_rtol:\n",
                  "        if rho <= p.solver_residual_rtol or PLATEAU(c, rho):\n"),)


class Plateau:
    """An energy-plateau exit for the patched loop (``--variant plateau:K,EPS,RHO``): the relax also
    stops when its exact W changed by at most EPS (relative) over the last K iterations while the
    residual is at most RHO. Counts the relaxes it ended."""

    def __init__(self, k: int, eps: float, rho_max: float):
        self.k, self.eps, self.rho_max = int(k), float(eps), float(rho_max)
        self.exits = 0
        self.history: list[float] = []

    def __call__(self, c, rho) -> bool:
        if c.iterations == 1:
            self.history = []
        self.history.append(c.E_exact)
        if len(self.history) <= self.k or rho > self.rho_max:
            return False
        old = self.history[-1 - self.k]
        if abs(old - c.E_exact) <= self.eps * abs(c.E_exact):
            self.exits += 1
            return True
        return False


def _patched_loop(patches=PATCH, **names):
    src = inspect.getsource(minimiser._loop_lbfgs)
    for old, new in patches:
        if old not in src:
            raise SystemExit(f"relax_variants: minimiser._loop_lbfgs no longer contains {old.strip()!r}")
        src = src.replace(old, new)
    namespace = dict(minimiser.__dict__, H0_CELL_SCALE=1.0, H0_ANGLE_SCALE=1.0, **names)
    exec(compile(src, minimiser.__file__, "exec"), namespace)  # noqa: S102 - a benchmark's own patch
    return namespace


@njit(cache=True)
def _contact_face(X, R, cc, L, gap_tol, act):
    """The touching pairs of :func:`ecmfate.mechanics.stationarity._contact_nnls` at X (act[p] = 1)."""
    for p in range(cc.shape[0]):
        i, j = cc[p, 0], cc[p, 1]
        dx = image(X[i, 0] - X[j, 0], L)
        dy = image(X[i, 1] - X[j, 1], L)
        s = R[i] + R[j]
        dist = math.sqrt(dx * dx + dy * dy)
        act[p] = 0 if s <= 0.0 or dist <= 0.0 or (dist - s) / s > gap_tol else 1


@njit(cache=True)
def _contact_nnls_from(X, cc, L, gX, act, lam, sweeps, rX):
    """_contact_nnls's projected Gauss-Seidel on the touching pairs ``act``, started from the
    multipliers ``lam`` (updated in place) for exactly ``sweeps`` sweeps: the same map at z and at
    z + eps p, so that a difference of its results is a derivative."""
    np_ = cc.shape[0]
    ux = np.zeros(np_)
    uy = np.zeros(np_)
    for i in range(X.shape[0]):
        rX[i, 0] = gX[i, 0]
        rX[i, 1] = gX[i, 1]
    for p in range(np_):
        if act[p] == 0:
            continue
        i, j = cc[p, 0], cc[p, 1]
        dx = image(X[i, 0] - X[j, 0], L)
        dy = image(X[i, 1] - X[j, 1], L)
        dist = math.sqrt(dx * dx + dy * dy)
        ux[p] = dx / dist
        uy[p] = dy / dist
        rX[i, 0] -= lam[p] * ux[p]
        rX[i, 1] -= lam[p] * uy[p]
        rX[j, 0] += lam[p] * ux[p]
        rX[j, 1] += lam[p] * uy[p]
    for _ in range(sweeps):
        for p in range(np_):
            if act[p] == 0:
                continue
            i, j = cc[p, 0], cc[p, 1]
            ra = -(rX[i, 0] * ux[p] + rX[i, 1] * uy[p]) + (rX[j, 0] * ux[p] + rX[j, 1] * uy[p])
            new = max(lam[p] - 0.5 * ra, 0.0)
            dl = new - lam[p]
            lam[p] = new
            rX[i, 0] -= dl * ux[p]
            rX[i, 1] -= dl * uy[p]
            rX[j, 0] += dl * ux[p]
            rX[j, 1] += dl * uy[p]


class CheapProducts:
    """Hessian products at about the cost of one gradient: the links' tangent projector of z (its
    factors reused), the contacts' touching set of z and their multipliers from a 50-sweep solve at
    z, then at z and z + eps p the same ``sweeps`` warm sweeps; r(z) recomputed that way once per
    direction, so that each product is a difference of one smooth map."""

    def __init__(self, sweeps: int = 5):
        self.sweeps = sweeps

    def start(self, c):
        p = c.params
        cc = c.nl.cell_cell
        self.act = np.zeros(len(cc), np.uint8)
        _contact_face(c.X, c.R, cc, c.L, p.overlap_tol, self.act)
        self.lam0 = np.zeros(len(cc))
        rX = np.empty_like(c.gX)
        _contact_nnls_from(c.X, cc, c.L, c.gX, self.act, self.lam0, 50, rX)
        self.r0 = self.reduced(c, c.X, c.th, c.gX, c.gY, c.gth)

    def reduced(self, c, X, th, gX, gY, gth):
        p = c.params
        rX = np.empty_like(gX)
        _contact_nnls_from(X, c.nl.cell_cell, c.L, gX, self.act, self.lam0.copy(), self.sweeps, rX)
        gTY, gTth = gY.copy(), gth.copy()
        if len(c.pairs):
            minimiser._tangent_links_prepared(c.pairs, c.ell, p.solver_theta_factor, gTY, gTth, c.mu.copy(),
                                              minimiser.CG_RTOL, minimiser.CG_MAX_ITER, c.starts, *c.prepared)
        return np.concatenate([rX.ravel(), gTY.ravel(), gTth])

    def product(self, c, Xp, Yp, thp):
        p = c.params
        _, gX, gY, gth = minimiser._eval(Xp, c.R, Yp, thp, c.Wk, c.pairs, c.L, p, c.nl, True,
                                         p.solver_kink_smoothing, minimiser.directions(thp))
        return self.reduced(c, Xp, thp, gX, gY, gth)


class Newton:
    """A truncated-Newton direction for the patched loop (``--variant newton:K,ETA``): preconditioned
    CG on H d = r over the links' tangent space, H the Hessian of the reduced gradient r (the
    residual's, :func:`ecmfate.mechanics.stationarity._residual`), each product H p by a forward
    difference of r (one energy, gradient and residual evaluation at z + eps p, the largest
    displacement of eps p 1e-6 length units, far below the kink smoothing), preconditioner gamma M
    (the L-BFGS scaling), every preconditioned residual projected onto the tangent space as the loop
    projects its directions. At most K products; stops when |res| <= ETA |r| or at a direction of
    negative curvature (then the CG iterate so far, or the L-BFGS direction if there is none)."""

    def __init__(self, max_products: int, eta: float, lbfgs_preconditioner: bool = False,
                 fixed_projector: bool = False, cheap: CheapProducts | None = None):
        self.K, self.eta = int(max_products), float(eta)
        self.cheap = cheap
        self.lbfgs_preconditioner, self.fixed_projector = lbfgs_preconditioner, fixed_projector
        self.products = self.negative = self.fallbacks = 0

    def _precondition(self, c, res, gamma, Mw, hist, n, m):
        if self.lbfgs_preconditioner and hist.count:
            return self._tangent(c, hist.direction(res, gamma, Mw), n, m)
        return self._tangent(c, gamma * Mw * res, n, m)

    def _reduced_gradient(self, c, X, Y, th):
        p = c.params
        dirs = minimiser.directions(th)
        _, gX, gY, gth = minimiser._eval(X, c.R, Y, th, c.Wk, c.pairs, c.L, p, c.nl, True, p.solver_kink_smoothing,
                                         dirs)
        prepared = c.prepared if self.fixed_projector else None
        if len(c.pairs) and not self.fixed_projector:
            prepared = minimiser._links_prepare(th, c.pairs, c.ell, p.solver_theta_factor, c.starts,
                                                minimiser.DIRECT_MAX_LINKS, *dirs)
        _, rX, gTY, gTth = minimiser._residual(X, c.R, Y, th, gX, gY, gth, c.pairs, c.ell, c.starts, c.L, p, c.nl,
                                               c.mu.copy(), prepared=prepared)
        return np.concatenate([rX.ravel(), gTY.ravel(), gTth])

    def _tangent(self, c, v, n, m):
        if len(c.pairs):
            w = c.params.solver_theta_factor
            vY = v[2 * n:2 * n + 2 * m].reshape(m, 2)
            vth = v[2 * n + 2 * m:]
            vth /= w
            minimiser._tangent_links_prepared(c.pairs, c.ell, w, vY, vth, np.zeros((len(c.pairs), 2)),
                                              minimiser.CG_RTOL, minimiser.CG_MAX_ITER, c.starts, *c.prepared)
            vth *= w
        return v

    def __call__(self, c, r, gamma, Mw, hist):
        n, m = len(c.X), len(c.Y)
        d = np.zeros_like(r)
        res = r.copy()
        z = self._precondition(c, res, gamma, Mw, hist, n, m)
        pdir = z.copy()
        rz = float(res @ z)
        r_norm = math.sqrt(float(r @ r))
        if self.cheap is not None:
            self.cheap.start(c)
        for _ in range(self.K):
            eps = 1e-6 / max(float(np.max(np.abs(pdir))), 1e-300)
            Xp = c.X + eps * pdir[:2 * n].reshape(n, 2)
            Yp = c.Y + eps * pdir[2 * n:2 * n + 2 * m].reshape(m, 2)
            thp = c.th + eps * pdir[2 * n + 2 * m:]
            if self.cheap is not None:
                Hp = (self.cheap.product(c, Xp, Yp, thp) - self.cheap.r0) / eps
            else:
                Hp = (self._reduced_gradient(c, Xp, Yp, thp) - r) / eps
            self.products += 1
            curv = float(pdir @ Hp)
            if curv <= 0.0:
                self.negative += 1
                break
            a = rz / curv
            d += a * pdir
            res -= a * Hp
            if math.sqrt(float(res @ res)) <= self.eta * r_norm:
                break
            z = self._precondition(c, res, gamma, Mw, hist, n, m)
            rz_new = float(res @ z)
            pdir = z + (rz_new / rz) * pdir
            rz = rz_new
        if not np.any(d):
            self.fallbacks += 1
            return hist.direction(r, gamma, Mw)
        return d


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="a reconstruction file")
    ap.add_argument("--snapshot", type=int, default=-1)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--variant", action="append", default=[], metavar="KIND:VALUE")
    ap.add_argument("--seed", type=int, default=101, help="seed of the continuation's random stream")
    ap.add_argument("--reference", default="default", metavar="VARIANT",
                    help="the variant the energy differences are taken from (default: the default minimiser)")
    a = ap.parse_args(argv)
    variants = {}
    for v in a.variant or ["h0:0.25,1", "h0:4,1", "h0:1,0.25", "h0:1,4"]:
        kind, _, value = v.partition(":")
        if kind == "h0":
            variants[v] = (kind, tuple(float(x) for x in value.split(",")))
        elif kind == "smooth":
            variants[v] = (kind, float(value))
        elif kind == "tight":
            variants[v] = (kind, float(value))
        elif kind == "plateau":
            k_, eps_, rho_ = value.split(",")
            variants[v] = (kind, Plateau(int(k_), float(eps_), float(rho_)))
        elif kind == "newton":
            k_, eta_, *flags = value.split(",")
            cheap = next((CheapProducts(int(f[5:])) for f in flags if f.startswith("cheap")), None)
            variants[v] = (kind, Newton(int(k_), float(eta_), "lbfgs" in flags, "fixed" in flags, cheap))
        else:
            ap.error(f"--variant {v}: expected h0:C,A, smooth:D, newton:K,ETA, plateau:K,EPS,RHO or tight:RHO")
    run = io.read_run(a.run)
    params = run.params
    tissue = run.snapshots[a.snapshot].copy()
    print(f"t = {tissue.t:g}: {tissue.n_cells} cells, {tissue.n_fibers} fibres, {tissue.n_links} links")
    patched = _patched_loop()
    patched_loops = {name: _patched_loop(NEWTON_PATCH, NEWTON_DIRECTION=value)["_loop_lbfgs"] if kind == "newton"
                     else _patched_loop(PLATEAU_PATCH, PLATEAU=value)["_loop_lbfgs"]
                     for name, (kind, value) in variants.items() if kind in ("newton", "plateau")}
    default_loop = minimiser._loop_lbfgs
    real_relax = mechanics.relax
    rows = []

    def replay(name, kind, value, t, p, nl):
        if kind == "tight":
            out, info = real_relax(t.copy(), p.replace(solver_residual_rtol=value, solver_max_iter=5000),
                                   copy.deepcopy(nl))
            return out, info.iterations, info.residual
        if kind in ("newton", "plateau"):
            minimiser._loop_lbfgs = patched_loops[name]
            try:
                out, info = real_relax(t.copy(), p, copy.deepcopy(nl))
            finally:
                minimiser._loop_lbfgs = default_loop
            return out, info.iterations, info.residual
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
                t0 = time.process_time()
                out, its, rho = replay(name, kind, value, t, p, nl)
                row.update({f"it {name}": its, f"rho {name}": rho, f"s {name}": time.process_time() - t0,
                            f"E {name}": mechanics.energy(out, p, smoothing=p.solver_kink_smoothing),
                            f"W {name}": mechanics.energy(out, p)})
        t0 = time.process_time()
        out, info = real_relax(t, p, nl)
        row.update({"it default": info.iterations, "rho default": info.residual, "s default": time.process_time() - t0,
                    "E default": mechanics.energy(out, p, smoothing=p.solver_kink_smoothing),
                    "W default": mechanics.energy(out, p)})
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
    if a.reference not in keys:
        ap.error(f"--reference {a.reference}: not one of {keys}")
    diff = {k: 100 * (df[f"E {k}"] / df[f"E {a.reference}"] - 1) for k in keys}
    wdiff = {k: 100 * (df[f"W {k}"] / df[f"W {a.reference}"] - 1) for k in keys}
    print(pd.DataFrame({k: [df[f"it {k}"].sum(), df[f"it {k}"].median(), int((df[f"rho {k}"] > rtol).sum()),
                            df[f"s {k}"].sum(), np.median(diff[k]), np.max(np.abs(diff[k])), np.median(wdiff[k]),
                            np.max(np.abs(wdiff[k]))] for k in keys},
                       index=["total iterations", "median iterations", f"steps above rho {rtol:g}", "CPU seconds",
                              "median energy diff. %", "largest |energy diff.| %", "median exact-W diff. %",
                              "largest |exact-W diff.| %"]).round(4).to_string())
    for name, (kind, value) in variants.items():
        if kind == "plateau":
            print(f"{name}: {value.exits} relaxes ended by the plateau test")
        if kind == "newton":
            print(f"{name}: {value.products} Hessian products, {value.negative} CG exits at negative curvature, "
                  f"{value.fallbacks} L-BFGS fallbacks")
    return 0


if __name__ == "__main__":
    sys.exit(main())
