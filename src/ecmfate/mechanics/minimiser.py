"""The constrained minimiser :func:`relax` (paper eq. argmin): L-BFGS (:func:`_loop_lbfgs`); the kernels
of one iteration are in :mod:`.steps`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numba import njit

from ..params import Params
from ..state import Tissue
from .constraints import PROJECTION_TOL_FACTOR, _project, _violations, constraint_violations
from .energy import _eval, directions
from .links import _cluster_link_errors, _cluster_links, _link_clusters, _links_residual
from .neighbour_lists import NeighbourLists, _rebuild, update_neighbour_lists
from .stationarity import _residual
from .steps import (
    LONG_PROJECTION,
    _directional,
    _History,
    _long_projections,
    _merit_change,
    _scale_fibre_steps,
    _step_vector,
    _trial_step,
)
from .strength import cell_fiber_strength
from .tangent import CG_MAX_ITER, CG_RTOL, DIRECT_MAX_LINKS, NO_DIRS, _links_prepare, _tangent_links_prepared


class RelaxError(RuntimeError):
    """The constrained minimisation failed (constraints still violated, or NaN/inf)."""


@dataclass
class RelaxInfo:
    """Outcome of :func:`relax`.

    ``converged`` is True when the stopping test held before solver_max_iter iterations: the
    residual <= solver_residual_rtol, or no step length lowers the merit. The constraint tolerances
    hold in every returned state (otherwise :class:`RelaxError` is raised). ``energy`` is the exact
    W of the returned state, ``energy_smoothed`` its W_delta. ``projection_work`` counts
    Gauss-Seidel sweeps plus Newton/CG iterations of the projections, ``cg_iterations`` the CG
    iterations of the tangent-space projections of the directions. ``residual`` is the relative KKT
    residual of the returned state (:mod:`.stationarity`; the time series' ``relax_residual``).
    ``energy_start`` is W of the input; where the input had to be projected onto the constraints
    first (every growth step) the minimiser never evaluates it, and it is computed on first access
    (one energy evaluation, the same value bit for bit; 2026-12-17: it cost 3 % of a homeostasis
    step)."""

    iterations: int
    _energy_start: float | None = field(repr=False)  # None: computed by energy_start on demand
    energy: float
    max_overlap: float
    max_link_error: float
    neighbour_rebuilds: int
    converged: bool
    backtracks: int = 0
    projection_work: int = 0
    cg_iterations: int = 0
    energy_smoothed: float = float("nan")
    residual: float = float("nan")
    neighbour_lists: NeighbourLists | None = field(default=None, repr=False, compare=False)
    _input: tuple | None = field(default=None, repr=False, compare=False)  # (tissue, params) for energy_start

    @property
    def energy_start(self) -> float:
        """W of the relax input (exact, unsmoothed)."""
        if self._energy_start is None:
            from .energy import energy  # the lists are sorted, so a fresh build sums the same terms in the same order

            tissue, params = self._input
            self._energy_start = energy(tissue, params)
            self._input = None
        return self._energy_start


def _fibre_clusters(pairs: np.ndarray, starts: np.ndarray, m: int) -> np.ndarray:
    """Cluster index of every fibre (-1 for a fibre without links)."""
    fc = np.full(m, -1, np.int64)
    if len(pairs):
        q = np.repeat(np.arange(len(starts) - 1), np.diff(starts))
        fc[pairs[:, 0]] = q
        fc[pairs[:, 1]] = q
    return fc


@njit(cache=True)
def _all_finite(a):
    for x in a:
        if not math.isfinite(x):
            return False
    return True


def _finite(*arrays) -> bool:
    """True when every element of every (float) array is finite (NaN and +-inf are not)."""
    return all(_all_finite(a.reshape(-1)) for a in arrays)


def _clusters(nl: NeighbourLists, pairs: np.ndarray, m: int):
    """(order, starts, fc) of the link clusters (:func:`_link_clusters`, :func:`_fibre_clusters`),
    kept in ``nl`` while the link pairs and the number of fibres stay the same (most relax calls of
    a protocol: a step that makes or breaks no link), so that each call does not recompute them."""
    key = (m, pairs.tobytes())
    got = nl.solver_clusters
    if got[0] != key:
        order, starts = _link_clusters(pairs, m)
        got = (key, order, starts, _fibre_clusters(pairs[order], starts, m))
        nl.solver_clusters = got
    return got[1], got[2], got[3]


def _warm_mu(nl: NeighbourLists, pairs: np.ndarray) -> np.ndarray:
    """Link multipliers of the previous relax for the links that still exist (0 for new ones)."""
    mu = np.zeros((len(pairs), 2))
    old_pairs, old_mu = nl.solver_mu
    if len(pairs) and len(old_pairs):
        if np.array_equal(old_pairs, pairs):
            return old_mu.copy()
        n = np.int64(max(int(pairs.max()), int(old_pairs.max())) + 1)
        ko = old_pairs[:, 0] * n + old_pairs[:, 1]
        kn = pairs[:, 0] * n + pairs[:, 1]
        order = np.argsort(ko, kind="stable")
        pos = np.searchsorted(ko[order], kn)
        pos = np.minimum(pos, len(ko) - 1)
        hit = ko[order][pos] == kn
        mu[hit] = old_mu[order[pos[hit]]]
    return mu


def relax(tissue: Tissue, params: Params, nl: NeighbourLists | None = None) -> tuple[Tissue, RelaxInfo]:
    """Constrained minimum of W (paper eq. argmin) near the current configuration:

        (C, F) = argmin_{Phi <= 0, Psi = 0} W(C, F).

    L-BFGS on the KKT-reduced gradient of W_delta, the energy with the kink of every elementary
    term at its support boundary rounded over solver_kink_smoothing (see :func:`_term`), from the
    current configuration (:func:`_loop_lbfgs`). Each trial z' = P(z + alpha D d) is capped (every
    displacement at most solver_max_step), projected back onto the constraints (P: Gauss-Seidel
    sweeps and a Newton projection for the link clusters above the trigger
    solver_projection_trigger * link_tol * L_f, Gauss-Seidel sweeps for the cells) and accepted on
    an Armijo test (sigma = solver_armijo) when it stays within the bounds of accepted iterates
    (relative overlap <= PROJECTION_TOL_FACTOR * overlap_tol, |Psi| / L_f <= solver_link_accept_factor
    * link_tol). A start outside those bounds (every growth step) is first projected onto them.
    Stops when the relative KKT residual (:mod:`.stationarity`) is <= solver_residual_rtol, when no
    step length lowers the merit, or after solver_max_iter iterations (converged = False), and
    returns its last iterate, a stationary point of W_delta: a KKT point of min W_delta under the
    constraints, grad W_delta + J_Psi^T mu + sum lambda_ij grad Phi_ij = 0 with lambda_ij >= 0 on
    touching cells only. ``info.residual`` is that state's residual.

    The cell-fibre strengths ``tissue.W_cell`` stay frozen; if any is NaN all are computed by
    :func:`cell_fiber_strength` first (and returned in the new tissue). ``nl`` (optional) is
    reused and updated in place, and returned in ``info.neighbour_lists``; it also carries the
    link multipliers and the L-BFGS memory as the warm start of the next call, so results with
    a reused ``nl`` depend on its history at the level of the stopping tolerance (pass ``nl=None``
    for a history-free result). Returns a new, canonicalised tissue and a :class:`RelaxInfo`.
    Raises :class:`RelaxError` on NaN/inf input or iterates, or when the constraints are still
    violated beyond ``overlap_tol`` / ``link_tol``."""
    if not _finite(tissue.X, tissue.R, tissue.Y, tissue.theta, tissue.ell):
        raise RelaxError("relax: non-finite (NaN/inf) cell or fibre coordinates, radii or link abscissae in the input")
    t = tissue.copy()
    L = t.box_length
    if t.n_fibers and not np.all(np.isfinite(t.W_cell)):
        t.W_cell = cell_fiber_strength(t, params)
    if not _finite(t.W_cell):
        raise RelaxError("relax: non-finite cell-fibre strengths W_cell")
    Wk, R = t.W_cell, t.R
    rebuilds0 = nl.rebuilds if nl is not None else 0
    nl = update_neighbour_lists(nl, t, params)
    order, starts, fc = _clusters(nl, t.pairs, t.n_fibers)  # links grouped by cluster (fixed during relax)
    pairs, ell = t.pairs[order], t.ell[order]
    delta = params.solver_kink_smoothing
    X, Y, th = t.X, t.Y, t.theta
    dirs = directions(th)
    ov, le = _violations(X, R, Y, th, pairs, ell, L, params, nl, dirs)
    # the bounds of accepted iterates; the links' is wider than the projection trigger, so that a
    # cluster whose projection stalls between the two can still move (model version 5)
    ov_ok = PROJECTION_TOL_FACTOR * params.overlap_tol
    le_ok = params.solver_link_accept_factor * params.link_tol
    work = 0
    if ov > ov_ok or le > le_ok:
        # project the start within the bounds, so that the projection of a short step is a short
        # move (otherwise no step length can pass the Armijo test); the input's energy is left to
        # RelaxInfo.energy_start, on demand
        start_input = (t.copy(), params)
        energy_start = None
        w_, ov, le, links_moved = _project(X, R, Y, th, pairs, ell, L, params, nl, starts, initial=True)
        work += w_
        if links_moved:  # otherwise Y and theta are as they were
            dirs = directions(th)
        out, gX, gY, gth = _eval(X, R, Y, th, Wk, pairs, L, params, nl, True, delta, dirs)
    else:
        out, gX, gY, gth = _eval(X, R, Y, th, Wk, pairs, L, params, nl, True, delta, dirs)
        energy_start = float(out[0] + out[1] + out[2])
        start_input = None
    E = float(out[4])
    if not (math.isfinite(E) and _finite(X, Y, th)):
        raise RelaxError(f"relax: energy or positions are non-finite at the start (W_delta = {E})")
    ctx = _Ctx(X=X, R=R, Y=Y, th=th, Wk=Wk, pairs=pairs, ell=ell, starts=starts, L=L, params=params, nl=nl,
               mu=_warm_mu(nl, pairs), ov_ok=ov_ok, le_ok=le_ok, E=E, gX=gX, gY=gY, gth=gth,
               E_exact=float(out[0] + out[1] + out[2]),  # the kernel's out[0:3]: the exact parts of W
               work=work, dirs=dirs, fc=fc)
    _loop_lbfgs(ctx)
    if ctx.rho_cur is None:  # the residual of the returned iterate was not computed in the loop
        if not nl.is_valid(ctx.X, ctx.Y, R, L, params):
            _rebuild(nl, ctx.X, ctx.Y, R, L, params)
        _, gXb, gYb, gthb = _eval(ctx.X, R, ctx.Y, ctx.th, Wk, pairs, L, params, nl, True, delta)
        ctx.rho_cur, *_ = _residual(ctx.X, R, ctx.Y, ctx.th, gXb, gYb, gthb, pairs, ell, starts, L, params, nl,
                                    ctx.mu.copy())
    nl.solver_mu = (pairs.copy(), ctx.mu)
    t.X, t.Y, t.theta = ctx.X.copy(), ctx.Y.copy(), ctx.th.copy()
    t.canonicalise()
    ov, le = constraint_violations(t, params)
    if ov > params.overlap_tol or le > params.link_tol:
        raise RelaxError(
            f"relax: constraints still violated after {ctx.iterations} iterations: max relative overlap {ov:.3g} "
            f"(tol {params.overlap_tol:.3g}), max link error |Psi|/L_f {le:.3g} (tol {params.link_tol:.3g})")
    info = RelaxInfo(iterations=ctx.iterations, _energy_start=energy_start, energy=ctx.E_exact, max_overlap=ov,
                     max_link_error=le, neighbour_rebuilds=nl.rebuilds - rebuilds0, converged=ctx.converged,
                     backtracks=ctx.backtracks, projection_work=ctx.work, cg_iterations=ctx.cg_total,
                     energy_smoothed=ctx.E, residual=float(ctx.rho_cur), neighbour_lists=nl, _input=start_input)
    return t, info


@dataclass
class _Ctx:
    """State shared by relax and its loop (the current iterate and its gradient)."""

    X: np.ndarray
    R: np.ndarray
    Y: np.ndarray
    th: np.ndarray
    Wk: np.ndarray
    pairs: np.ndarray
    ell: np.ndarray
    starts: np.ndarray
    L: float
    params: Params
    nl: NeighbourLists
    mu: np.ndarray
    ov_ok: float
    le_ok: float
    E: float         # W_delta of the current iterate (out[4] of its evaluation)
    gX: np.ndarray
    gY: np.ndarray
    gth: np.ndarray
    E_exact: float  # exact W of the current iterate (out[0:3] of its evaluation)
    work: int = 0
    iterations: int = 0
    backtracks: int = 0
    cg_total: int = 0
    converged: bool = False
    rho_cur: float | None = None  # the residual of the current iterate, once computed
    per_cluster: bool = False
    prepared: tuple | None = None
    merit_mu: np.ndarray | None = None
    psi_cur: np.ndarray | None = None
    psi_t: np.ndarray | None = None
    psi_cur_valid: bool = False  # psi_cur already holds Psi of the current iterate (the accepted trial's)
    dirs: tuple | None = None  # (cos theta, sin theta) of the current iterate, when at hand
    raised: np.ndarray | None = None  # per cluster: marked by a projection (a stalled cluster, to be held)
    held: np.ndarray | None = None    # per cluster: held at its link errors psi_ref (per link)
    psi_ref: np.ndarray | None = None
    long_projection: np.ndarray | None = None  # per cluster: did the last trial's projection move it
    fc: np.ndarray | None = None                # further than its step? (fc: the fibres' clusters, -1: unlinked)


class _Trial(NamedTuple):
    """A projected trial of :func:`_try`."""

    X: np.ndarray
    Y: np.ndarray
    th: np.ndarray
    out: np.ndarray  # the energy kernel's out (exact parts, W_delta)
    gX: np.ndarray
    gY: np.ndarray
    gth: np.ndarray
    link_error: float  # max |Psi| / L_f
    E: float           # W_delta
    dirs: tuple


def _try(c: _Ctx, dX, dY, dth, tau, tau_th):
    """Trial z' = P(z - tau dX, ...) (capped, projected); returns (accepted, :class:`_Trial`)."""
    p = c.params
    Xt = np.empty_like(c.X)
    Yt = np.empty_like(c.Y)
    tht = np.empty_like(c.th)
    finite = _trial_step(c.X, c.Y, c.th, dX, dY, dth, tau, tau_th, p.solver_max_step, 0.5 * p.L_f, Xt, Yt, tht)
    if not finite:
        raise RelaxError(f"relax: positions became non-finite at iteration {c.iterations} (step {tau:.3g})")
    if c.long_projection is not None:
        Ypre, thpre = Yt.copy(), tht.copy()
    # with the merit, the projection also leaves Psi of the trial in c.psi_t
    dirs = directions(tht)  # cos, sin of the trial's angles, shared by the kernels below
    if c.raised is not None:
        # clusters marked by an earlier trial's projection are held from now on at the link errors of
        # the current iterate (c.psi_cur), whether or not that trial was accepted
        pending = c.raised & ~c.held
        if pending.any():
            idx, _ = _cluster_links(c.starts, pending)
            c.psi_ref[idx] = c.psi_cur[idx]
            c.held |= pending
    w_, ov_t, le_t, links_moved = _project(Xt, c.R, Yt, tht, c.pairs, c.ell, c.L, p, c.nl, c.starts,
                                           per_cluster=c.per_cluster, psi=c.psi_t if c.merit_mu is not None else None,
                                           dirs=dirs, raised=c.raised, psi_ref=c.psi_ref)
    if links_moved:
        dirs = directions(tht)
    if c.long_projection is not None:
        if links_moved:
            _long_projections(c.Y, c.th, Ypre, thpre, Yt, tht, c.fc, 0.5 * p.L_f, c.L, LONG_PROJECTION,
                              c.long_projection)
        else:  # no fibre moved in the projection, so none moved further than its step
            c.long_projection[:] = False
    c.work += w_
    out_t, gXt, gYt, gtht = _eval(Xt, c.R, Yt, tht, c.Wk, c.pairs, c.L, p, c.nl, True, p.solver_kink_smoothing, dirs)
    Et = float(out_t[4])
    if not math.isfinite(Et):
        raise RelaxError(f"relax: energy or positions became non-finite at iteration {c.iterations} "
                         f"(W = {Et}, step {tau:.3g})")
    # Armijo with the true directional derivative grad W_delta . (z' - z)
    slope = _directional(c.X, c.Y, c.th, Xt, Yt, tht, c.gX, c.gY, c.gth, c.L)
    if c.merit_mu is not None:
        # the Lagrangian merit W_delta - mu.Psi (mu the multipliers of the current iterate): a link
        # error left within the target is worth mu.Psi of energy, which a projection back onto Psi = 0
        # must not be charged for (c.psi_t: Psi of the trial, from the projection)
        dpsi = _merit_change(c.merit_mu, c.psi_t, c.psi_cur)
        Mt, Mc, sl = Et - dpsi, c.E, slope - dpsi
        ok = Mt < Mc and Mt <= Mc + p.solver_armijo * min(sl, 0.0)
        # or the plain Armijo test on W_delta (model version 5): on a nearly singular linkage the
        # multipliers reach 1e9, and mu.Psi of a tangent step is then the tangent projection's
        # round-off, of either sign and larger than the decrease of W_delta, at every step length
        ok = ok or (Et < c.E and Et <= c.E + p.solver_armijo * min(slope, 0.0))
    else:
        ok = Et < c.E and Et <= c.E + p.solver_armijo * min(slope, 0.0)
    ok = ok and ov_t <= c.ov_ok and le_t <= c.le_ok
    return ok, _Trial(Xt, Yt, tht, out_t, gXt, gYt, gtht, le_t, Et, dirs)


def _accept(c: _Ctx, trial: _Trial) -> None:
    """Move to the accepted trial."""
    c.rho_cur = None
    c.X, c.Y, c.th = trial.X, trial.Y, trial.th
    c.dirs = trial.dirs
    c.gX, c.gY, c.gth = trial.gX, trial.gY, trial.gth
    c.E = trial.E
    c.E_exact = float(trial.out[0] + trial.out[1] + trial.out[2])


def _stationary(c: _Ctx):
    """Relative KKT residual at the current iterate (:mod:`.stationarity`); the reduced gradient."""
    if len(c.pairs):  # shared with the direction's tangent projection (same theta)
        ox, oy = c.dirs if c.dirs is not None else (NO_DIRS, NO_DIRS)
        c.prepared = _links_prepare(c.th, c.pairs, c.ell, c.params.solver_theta_factor, c.starts, DIRECT_MAX_LINKS,
                                    ox, oy)
    rho, rX, gTY, gTth = _residual(c.X, c.R, c.Y, c.th, c.gX, c.gY, c.gth, c.pairs, c.ell, c.starts, c.L,
                                   c.params, c.nl, c.mu, prepared=c.prepared)
    c.rho_cur = rho
    return rho, rX, gTY, gTth


MAX_QN_TRIALS = 16  # trials of one quasi-Newton direction before the scaled gradient replaces it


#: backtracking of the scaled-gradient direction stops (no step lowers the merit: stationary at step
#: resolution) when its step factor alpha falls below this (the quasi-Newton direction gets 8 halvings)
MIN_STEP_FACTOR = 2.0**-20


def _loop_lbfgs(c: _Ctx) -> None:
    """L-BFGS on the KKT-reduced gradient r = (contact-reduced g_X, tangent-projected g_Y, g_theta)
    (the residual of :mod:`.stationarity`): direction d = -H r by the two-loop recursion over the
    last solver_lbfgs_memory pairs (s = z_{k+1} - z_k after projection, y = r_{k+1} - r_k), kept
    only when s.y > 0, initial matrix H0 = gamma M with gamma = s.y / y.M y (first step:
    gamma = solver_step; M = diag(1, 1, solver_theta_factor) per fibre, 1 per cell coordinate).
    Trial z' = P(z + alpha D d) with alpha = 1, 1/2, ..., every displacement capped at
    solver_max_step; a line search that fails within 8 halvings (or MAX_QN_TRIALS trials) restarts
    once from the scaled gradient d = solver_step M r (memory cleared), whose line search goes down to
    alpha = MIN_STEP_FACTOR. Stops when the relative residual <= solver_residual_rtol, when no step
    lowers the merit, or after solver_max_iter iterations. The memory is kept in ``nl`` as the warm
    start of the next relax (same agents and link set).

    Four things make it converge on the linked networks of a reconstruction (docs/performance.md,
    model versions 4-10):

    * **exact link multipliers**: the tangent projections (of the gradient, in the residual, and of
      the direction) solve (J M J^T) mu = J M g by a dense factorisation for every link cluster of at
      most ``DIRECT_MAX_LINKS`` links (:func:`~.tangent._links_factor`, re-factored where a pivot is
      kept at round-off level), CG only for larger ones. Nearly singular linkages (flattened loops,
      sigma_min(J) ~ 1e-6) need multipliers of 1e4-1e5; CG on the normal equations stops there with
      an error of order 1 in the reduced gradient, which the minimiser then chases;
    * **per-cluster step control** D: the link constraints are separable by cluster, so a trial whose
      projection leaves some clusters above the bound shortens the step of those clusters only
      (factor 1/4, down to 0; growing back x2 after each accepted step), not the whole step; the
      projection sweeps (and, where they stall, Newton-projects) only the clusters above the trigger.
      A trial that fails the merit test shortens first the steps of the clusters whose projection
      moved some fibre further than LONG_PROJECTION times the cluster's step (model version 4):
      near a singular linkage that projection is a long move that raises the energy at any step
      length, so halving the whole step stalled the relax (a captured step: 400 iterations, 8927
      backtracks; now 81 iterations);
    * **Lagrangian merit** W_delta - mu.Psi in the Armijo test (mu of the current iterate): a link
      error left within the target is worth mu.Psi of energy, and a projection back to Psi = 0 is
      not charged for it. A trial that passes the plain Armijo test on W_delta is accepted too
      (model version 5): where a linkage is nearly singular (multipliers of 1e9) the merit's
      mu.Psi is round-off of the tangent projection, which made every step length fail (a
      captured regular-tissue step stopped after 4 iterations at residual 0.18);
    * **stalled clusters held**: a cluster whose Newton projection ends above its settle level (a
      nearly inconsistent loop) is projected, for the rest of the relax, back onto the link errors
      it had (model version 10; :func:`~.constraints._project`).
    """
    p = c.params
    n, m = len(c.X), len(c.Y)
    # the memory approximates the reduced Hessian on the tangent space of *these* links: it is
    # carried to the next relax only while the agents and the link set (pairs and abscissae) stay
    # the same; a link made or broken between the steps starts a fresh memory (a carried one made
    # one reconstruction step take 332 iterations and 6601 backtracks instead of 51 and 5). The
    # abscissae enter as |l|: canonicalisation turns a fibre whose theta leaves [-pi/2, pi/2) by pi
    # and flips the sign of its l, the same configuration, on which the memory stays valid
    key = (n, m, c.pairs.tobytes(), np.abs(c.ell).tobytes())
    w_th = p.solver_theta_factor
    Mw = np.concatenate([np.ones(2 * n + 2 * m), np.full(m, w_th)])
    nvar = 2 * n + 3 * m
    hist = c.nl.solver_history[1] if c.nl.solver_history[0] == key else None
    if not isinstance(hist, _History) or not hist.fits(p.solver_lbfgs_memory, nvar):
        hist = _History(p.solver_lbfgs_memory, nvar)
    gamma = c.nl.solver_gamma if c.nl.solver_history[0] == key and c.nl.solver_gamma > 0 else p.solver_step
    r_prev = None
    s_prev = None
    L = c.L
    mu_d = np.zeros((len(c.pairs), 2))
    linked = len(c.pairs) > 0
    if linked:
        c.per_cluster = True
        fc = c.fc
        sdY = np.empty((m, 2))
        sdth = np.empty(m)
        cf = np.ones(len(c.starts) - 1)  # per-cluster step factors
        cerr = np.empty(len(c.starts) - 1)
        c.psi_cur = np.zeros((len(c.pairs), 2))
        c.psi_t = np.zeros((len(c.pairs), 2))
        c.long_projection = np.zeros(len(c.starts) - 1, np.bool_)
        c.raised = np.zeros(len(c.starts) - 1, np.bool_)
        c.held = np.zeros(len(c.starts) - 1, np.bool_)
        c.psi_ref = np.zeros((len(c.pairs), 2))
    while c.iterations < p.solver_max_iter:
        c.iterations += 1
        rho, rX, gTY, gTth = _stationary(c)
        if rho <= p.solver_residual_rtol:
            c.converged = True
            break
        r = np.concatenate([rX.ravel(), gTY.ravel(), gTth])
        if linked:  # the merit's multipliers and link errors at the current iterate
            c.merit_mu = c.mu.copy()
            if not c.psi_cur_valid:
                _links_residual(c.Y, c.th, c.pairs, c.ell, c.L, c.psi_cur)
        if r_prev is not None:
            y = r - r_prev
            sy = float(s_prev @ y)
            if sy > 1e-12 * math.sqrt(float(s_prev @ s_prev) * float(y @ y)):
                hist.append(s_prev, y, 1.0 / sy)
                gamma = sy / float(y @ (Mw * y))
        accepted = False
        for attempt in range(2):
            d = hist.direction(r, gamma, Mw)
            if attempt == 1 or float(r @ d) <= 0.0:
                hist.clear()
                d = p.solver_step * Mw * r
            dX = d[:2 * n].reshape(n, 2)
            dY = d[2 * n:2 * n + 2 * m].reshape(m, 2)
            dth = d[2 * n + 2 * m:]
            if linked:  # keep the step in the tangent space of the links: d <- M P_T M^-1 d
                dth /= w_th
                c.cg_total += _tangent_links_prepared(c.pairs, c.ell, w_th, dY, dth, mu_d, CG_RTOL, CG_MAX_ITER,
                                                      c.starts, *c.prepared)
                dth *= w_th
            alpha = 1.0
            # the quasi-Newton step gets 8 halvings (and at most MAX_QN_TRIALS trials, the per-cluster
            # shortenings included), then the scaled gradient takes over (attempt 1)
            quasi_newton = attempt == 0 and hist.count > 0
            alpha_min = 2.0**-8 if quasi_newton else MIN_STEP_FACTOR
            trials = 0
            while alpha >= alpha_min and not (quasi_newton and trials >= MAX_QN_TRIALS):
                trials += 1
                if linked:  # uniform per cluster: D d stays tangent
                    _scale_fibre_steps(dY, dth, fc, cf, sdY, sdth)
                    ok, trial = _try(c, dX, sdY, sdth, alpha, alpha)
                else:
                    ok, trial = _try(c, dX, dY, dth, alpha, alpha)
                if ok:
                    accepted = True
                    break
                c.backtracks += 1
                if linked and trial.link_error > c.le_ok:
                    # shorten the step of the clusters whose projection missed the bound only
                    _cluster_link_errors(trial.Y, trial.th, c.pairs, c.ell, c.L, c.starts, cerr)
                    bad = cerr > c.le_ok * p.L_f
                    if bad.any() and np.any(cf[bad] > 0.0):
                        cf[bad] *= 0.25
                        cf[cf < 1e-3] = 0.0
                        continue
                elif linked and np.any(cf[c.long_projection] > 0.0):
                    # the merit test failed on a trial whose projection moved some clusters further than
                    # their step (a nearly singular loop): that move, not the step length, is the likely
                    # culprit, so shorten their steps first, the whole step only when none is left
                    cf[c.long_projection] *= 0.25
                    cf[cf < 1e-3] = 0.0
                    continue
                alpha *= 0.5
            if accepted or not hist.count:
                break
        if not accepted:
            c.converged = True  # no step length lowers the merit: stationary at step resolution
            break
        if linked:
            cf = np.minimum(1.0, np.maximum(2.0 * cf, 1e-3))
        s_prev = np.empty(nvar)
        _step_vector(c.X, c.Y, c.th, trial.X, trial.Y, trial.th, L, s_prev)
        r_prev = r
        _accept(c, trial)
        if linked:  # the accepted trial's Psi (computed by _try for the merit) is the new iterate's
            c.psi_cur, c.psi_t = c.psi_t, c.psi_cur
            c.psi_cur_valid = True
    # the result is the last iterate, the stationary point of W_delta (not the lowest exact W met on
    # the way: that iterate may be far from stationary; the two differ by at most W~ delta / (4 g) per
    # shell term)
    c.nl.solver_history = (key, hist)
    c.nl.solver_gamma = gamma
