"""The constrained minimiser :func:`relax` (paper eq. argmin) and its helpers."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..params import Params
from ..state import Tissue
from .constraints import (
    DIRECT_MAX_LINKS,
    NO_DIRS,
    _cluster_link_errors,
    _cluster_links,
    _link_clusters,
    _links_prepare,
    _links_residual,
    _project,
    _tangent_links,
    _tangent_links_prepared,
    _violations,
    constraint_violations,
)
from .energy import _eval, directions
from .neighbour_lists import NeighbourLists, _rebuild, update_neighbour_lists
from .periodic import image
from .stationarity import _residual
from .strength import cell_fiber_strength


class RelaxError(RuntimeError):
    """The constrained minimisation failed (constraints still violated, or NaN/inf)."""


@dataclass
class RelaxInfo:
    """Outcome of :func:`relax`.

    ``converged`` is True when the stopping test held before solver_max_iter iterations: for
    ``solver_method = "lbfgs"`` (the default; or solver_energy_rtol = 0) the residual <=
    solver_residual_rtol, for the projected gradient the energy stall (decrease of an accepted step
    below solver_energy_rtol |W| + solver_energy_atol); for both, also when no step length lowers the
    merit. The constraint tolerances hold in every returned state
    (otherwise :class:`RelaxError` is raised). ``projection_work`` counts Gauss-Seidel sweeps
    plus Newton/CG iterations of the projections, ``cg_iterations`` the CG iterations of the
    tangent-space projections of the gradient. ``residual`` is the relative KKT residual of the
    returned state (:mod:`.stationarity`; the time series' ``relax_residual``). ``energy_start``
    is W of the input; where the input had to be projected onto the constraints first (every
    growth step) the minimiser never evaluates it, and it is computed on first access (one energy
    evaluation, the same value bit for bit; 2026-12-17: it cost 3 % of a
    homeostasis step)."""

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
    step_scale: float = 1.0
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


@njit(cache=True)
def _trial_step(X, Y, th, gX, gY, gth, tau, tau_th, max_step, half_Lf, Xt, Yt, tht):
    """Xt = X - tau gX, Yt = Y - tau gY, tht = th - tau_th gth, each agent's displacement capped
    at max_step (for fibres: the centre displacement and the tip displacement half_Lf |dtheta|
    separately). Returns False if any coordinate of the trial is not finite."""
    for i in range(X.shape[0]):
        dx = -tau * gX[i, 0]
        dy = -tau * gX[i, 1]
        n = math.sqrt(dx * dx + dy * dy)
        if n > max_step:
            dx *= max_step / n
            dy *= max_step / n
        Xt[i, 0] = X[i, 0] + dx
        Xt[i, 1] = X[i, 1] + dy
    for k in range(Y.shape[0]):
        dx = -tau * gY[k, 0]
        dy = -tau * gY[k, 1]
        n = math.sqrt(dx * dx + dy * dy)
        if n > max_step:
            dx *= max_step / n
            dy *= max_step / n
        Yt[k, 0] = Y[k, 0] + dx
        Yt[k, 1] = Y[k, 1] + dy
        dt = -tau_th * gth[k]
        if abs(dt) * half_Lf > max_step:
            dt = math.copysign(max_step / half_Lf, dt)
        tht[k] = th[k] + dt
    ok = True
    for i in range(X.shape[0]):
        if not (math.isfinite(Xt[i, 0]) and math.isfinite(Xt[i, 1])):
            ok = False
    for k in range(Y.shape[0]):
        if not (math.isfinite(Yt[k, 0]) and math.isfinite(Yt[k, 1]) and math.isfinite(tht[k])):
            ok = False
    return ok


@njit(cache=True)
def _directional(X, Y, th, Xt, Yt, tht, gX, gY, gth, L):
    """grad W . (z_trial - z) (minimal image for positions)."""
    s = 0.0
    for i in range(X.shape[0]):
        for c in range(2):
            d = Xt[i, c] - X[i, c]
            d = image(d, L)
            s += gX[i, c] * d
    for k in range(Y.shape[0]):
        for c in range(2):
            d = Yt[k, c] - Y[k, c]
            d = image(d, L)
            s += gY[k, c] * d
        s += gth[k] * (tht[k] - th[k])
    return s


@njit(cache=True)
def _merit_change(mu, psi_t, psi_cur):
    """mu . (Psi_trial - Psi_current), summed in link order (the Lagrangian merit's link term; twin
    ``np.sum(mu * (psi_t - psi_cur))``)."""
    s = 0.0
    for p in range(mu.shape[0]):
        s += mu[p, 0] * (psi_t[p, 0] - psi_cur[p, 0]) + mu[p, 1] * (psi_t[p, 1] - psi_cur[p, 1])
    return s


def trial_step_reference(X, Y, th, gX, gY, gth, tau, tau_th, max_step, half_Lf):
    """NumPy twin of :func:`_trial_step`: (Xt, Yt, tht, all finite)."""
    def cap(d):
        n = np.hypot(d[:, 0], d[:, 1])
        f = np.where(n > max_step, max_step / np.where(n > 0, n, 1.0), 1.0)
        return d * f[:, None]
    dt = -tau_th * np.asarray(gth, float)
    dt = np.where(np.abs(dt) * half_Lf > max_step, np.sign(dt) * max_step / half_Lf, dt)
    Xt, Yt, tht = X + cap(-tau * gX), Y + cap(-tau * gY), th + dt
    return Xt, Yt, tht, bool(np.all(np.isfinite(Xt)) and np.all(np.isfinite(Yt)) and np.all(np.isfinite(tht)))


def directional_reference(X, Y, th, Xt, Yt, tht, gX, gY, gth, L):
    """NumPy twin of :func:`_directional`: grad W . (z' - z), positions by the minimal image."""
    from ..state import minimal_image

    return float(np.sum(gX * minimal_image(Xt - X, L)) + np.sum(gY * minimal_image(Yt - Y, L))
                 + np.sum(gth * (tht - th)))


@njit(cache=True)
def _scale_fibre_steps(dY, dth, fc, cf, oY, oth):
    """(oY, oth) = (dY, dth) times the step factor cf of each fibre's cluster (1 without links)."""
    for k in range(dY.shape[0]):
        f = cf[fc[k]] if fc[k] >= 0 else 1.0
        oY[k, 0] = f * dY[k, 0]
        oY[k, 1] = f * dY[k, 1]
        oth[k] = f * dth[k]


@njit(cache=True)
def _step_vector(X, Y, th, Xt, Yt, tht, L, out):
    """out = z' - z packed as (X, Y, theta), positions by the minimal image."""
    n = X.shape[0]
    m = Y.shape[0]
    for i in range(n):
        for c in range(2):
            d = Xt[i, c] - X[i, c]
            out[2 * i + c] = image(d, L)
    for k in range(m):
        for c in range(2):
            d = Yt[k, c] - Y[k, c]
            out[2 * n + 2 * k + c] = image(d, L)
        out[2 * n + 2 * m + k] = tht[k] - th[k]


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

    The default, ``solver_method = "lbfgs"``, takes L-BFGS directions on the KKT-reduced gradient
    (see :func:`_loop_lbfgs`), stops when the relative KKT residual <= solver_residual_rtol and
    returns its last iterate. The reference method, ``solver_method = "projected_gradient"``
    (model version 2's default), is described here; both share the trial step, its projection and
    the Armijo test on W_delta, the energy with its kinks at the support boundaries rounded over
    solver_kink_smoothing (see :func:`_term`). One projected-gradient iteration, from a feasible z:

    1. g = grad W_delta(z); its component along the link constraints is removed,
       g_T = g - J^T mu with (J M J^T) mu = J M g (PCG from the previous mu), so that the step
       keeps Psi = 0 to first order (mobility M = diag(1, 1, solver_theta_factor));
    2. trial z' = P(z - tau M g_T), every displacement capped at solver_max_step, P the
       Gauss-Seidel projection onto Psi = 0 (Newton-PCG fallback) and |X_i - X_j| >= R_i + R_j;
    3. accept z' if W_delta(z') < W_delta(z), W_delta(z') <= W_delta(z) + sigma grad W_delta.(z' - z)
       (Armijo, sigma = solver_armijo) and z' lies within the projection targets (relative
       overlap <= solver_projection_tol_factor * overlap_tol, |Psi|/L_f <= solver_projection_trigger
       * link_tol, for lbfgs solver_link_accept_factor * link_tol; the link projection itself runs
       only above the trigger); otherwise tau is halved and the step retried (down to solver_min_step_factor *
       solver_step). After an accepted step tau doubles (up to solver_step_max_factor *
       solver_step) if the decrease reached half the linear prediction at the first try, and
       halves if it was below a quarter of it.

    Stops when an accepted step lowered W_delta by at most solver_energy_rtol |W_delta| +
    solver_energy_atol without exceeding its linear prediction (a larger decrease means negative
    curvature, e.g. a point leaving the ridge of a fibre, not a minimum), when no step length
    lowers W_delta, or after solver_max_iter iterations (converged = False). Returns the
    feasible iterate with the lowest *exact* energy W: from a start within the projection
    targets (e.g. the output of a previous relax) W never increases; any other start is first
    projected onto the constraints (Gauss-Seidel, Newton-PCG for the links). A fixed point
    z = P(z - tau M grad W_delta) is a KKT point of min W_delta under the constraints:
    grad W_delta + J_Psi^T mu + sum lambda_ij grad Phi_ij = 0 with lambda_ij >= 0 on touching
    cells only.

    Both methods record the relative KKT residual of the returned state in ``info.residual``.

    The cell-fibre strengths ``tissue.W_cell`` stay frozen; if any is NaN all are computed by
    :func:`cell_fiber_strength` first (and returned in the new tissue). ``nl`` (optional) is
    reused and updated in place, and returned in ``info.neighbour_lists``; it also carries the
    final step length and link multipliers as the warm start of the next call, so results with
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
    ov_ok = params.solver_projection_tol_factor * params.overlap_tol  # solver targets: accepted
    # iterates stay within them; the projected gradient keeps model version 2's link bound (the
    # trigger): the wider one is for lbfgs, whose per-cluster step control froze a cluster whose
    # projection stalls between the two
    accept = params.solver_link_accept_factor if params.solver_method == "lbfgs" else params.solver_projection_trigger
    le_ok = accept * params.link_tol
    work = 0
    if ov > ov_ok or le > le_ok:
        # project the start within the targets, so that the projection of a short step is a short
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
    best = (X.copy(), Y.copy(), th.copy(), ov, le, float(out[4]))
    E_exact = float(out[0] + out[1] + out[2])  # the kernel's out[0:3] are the exact (unsmoothed) parts of W
    E_best = E_exact if (ov <= params.overlap_tol and le <= params.link_tol) else math.inf
    E = float(out[4])
    if not (math.isfinite(E) and _finite(X, Y, th)):
        raise RelaxError(f"relax: energy or positions are non-finite at the start (W_delta = {E})")
    scale = min(max(nl.solver_scale, params.solver_min_step_factor), params.solver_step_max_factor)
    mu = _warm_mu(nl, pairs)
    ctx = _Ctx(X=X, R=R, Y=Y, th=th, Wk=Wk, pairs=pairs, ell=ell, starts=starts, L=L, params=params, nl=nl,
               mu=mu, ov_ok=ov_ok, le_ok=le_ok, E=E, gX=gX, gY=gY, gth=gth, best=best, E_best=E_best,
               E_exact=E_exact, scale=scale, work=work, dirs=dirs, fc=fc)
    if params.solver_method == "projected_gradient":
        _loop_projected_gradient(ctx)
    elif params.solver_method == "lbfgs":
        _loop_lbfgs(ctx)
    else:
        raise ValueError(f"params.solver_method must be 'projected_gradient' or 'lbfgs', got {params.solver_method!r}")
    best = ctx.best
    if ctx.rho_best is None:  # the residual of the returned iterate was not computed in the loop
        Xb, Yb, thb = best[0], best[1], best[2]
        if not nl.is_valid(Xb, Yb, R, L, params):
            _rebuild(nl, Xb, Yb, R, L, params)
        _, gXb, gYb, gthb = _eval(Xb, R, Yb, thb, Wk, pairs, L, params, nl, True, delta)
        ctx.rho_best, *_ = _residual(Xb, R, Yb, thb, gXb, gYb, gthb, pairs, ell, starts, L, params, nl, mu.copy())
    nl.solver_scale = ctx.scale_out
    nl.solver_mu = (pairs.copy(), ctx.mu)
    t.X, t.Y, t.theta = best[0], best[1], best[2]
    t.canonicalise()
    ov, le = constraint_violations(t, params)
    if ov > params.overlap_tol or le > params.link_tol:
        raise RelaxError(
            f"relax: constraints still violated after {ctx.iterations} iterations: max relative overlap {ov:.3g} "
            f"(tol {params.overlap_tol:.3g}), max link error |Psi|/L_f {le:.3g} (tol {params.link_tol:.3g})")
    info = RelaxInfo(iterations=ctx.iterations, _energy_start=energy_start, energy=ctx.E_best, max_overlap=ov,
                     max_link_error=le, neighbour_rebuilds=nl.rebuilds - rebuilds0, converged=ctx.converged,
                     backtracks=ctx.backtracks, projection_work=ctx.work, cg_iterations=ctx.cg_total,
                     step_scale=ctx.scale, energy_smoothed=best[5], residual=float(ctx.rho_best),
                     neighbour_lists=nl, _input=start_input)
    return t, info


@dataclass
class _Ctx:
    """State shared by relax and its loops (the current iterate, its gradient, the best iterate)."""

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
    E: float
    gX: np.ndarray
    gY: np.ndarray
    gth: np.ndarray
    best: tuple
    E_best: float
    E_exact: float  # exact W of the current iterate (out[0:3] of its evaluation)
    scale: float
    work: int = 0
    iterations: int = 0
    backtracks: int = 0
    cg_total: int = 0
    converged: bool = False
    rho_best: float | None = None
    rho_cur: float | None = None
    best_is_current: bool = True
    scale_out: float = 1.0
    per_cluster: bool = False
    max_direct: int = 0
    prepared: tuple | None = None
    merit_mu: np.ndarray | None = None
    psi_cur: np.ndarray | None = None
    psi_t: np.ndarray | None = None
    psi_cur_valid: bool = False  # psi_cur already holds Psi of the current iterate (the accepted trial's)
    track_best: bool = True      # _accept keeps a copy of the lowest-W iterate (lbfgs returns its last)
    dirs: tuple | None = None  # (cos theta, sin theta) of the current iterate, when at hand
    raised: np.ndarray | None = None  # per cluster: marked by a projection (solver_hold_stalled_clusters)
    held: np.ndarray | None = None    # per cluster: held at its link errors psi_ref (per link)
    psi_ref: np.ndarray | None = None
    long_projection: np.ndarray | None = None  # per cluster: did the last trial's projection move it
    fc: np.ndarray | None = None                # further than its step? (fc: the fibres' clusters, -1: unlinked)


LONG_PROJECTION = 2.0  # a cluster's projection is "long" when it moves a fibre further than this x its step


@njit(cache=True)
def _long_projections(Y, th, Ypre, thpre, Yt, tht, fc, half_Lf, L, factor, out):
    """out[q] = True where the projection (Ypre, thpre) -> (Yt, tht) moved some fibre of cluster q
    further than ``factor`` times the largest step (Y, th) -> (Ypre, thpre) of its fibres; a fibre's
    move is |dY| + half_Lf |dtheta| (its tip's bound), positions by the minimal image."""
    nq = out.shape[0]
    pmax = np.zeros(nq)
    smax = np.zeros(nq)
    for k in range(Y.shape[0]):
        q = fc[k]
        if q < 0:
            continue
        dx = Ypre[k, 0] - Y[k, 0]
        dy = Ypre[k, 1] - Y[k, 1]
        dx = image(dx, L)
        dy = image(dy, L)
        smax[q] = max(smax[q], math.sqrt(dx * dx + dy * dy) + half_Lf * abs(thpre[k] - th[k]))
        dx = Yt[k, 0] - Ypre[k, 0]
        dy = Yt[k, 1] - Ypre[k, 1]
        dx = image(dx, L)
        dy = image(dy, L)
        pmax[q] = max(pmax[q], math.sqrt(dx * dx + dy * dy) + half_Lf * abs(tht[k] - thpre[k]))
    for q in range(nq):
        out[q] = pmax[q] > factor * smax[q]


def long_projections_reference(Y, th, Ypre, thpre, Yt, tht, fc, half_Lf, L, factor, n_clusters):
    """NumPy twin of :func:`_long_projections`."""
    from ..state import minimal_image

    step = np.hypot(*minimal_image(Ypre - Y, L).T) + half_Lf * np.abs(thpre - th)
    proj = np.hypot(*minimal_image(Yt - Ypre, L).T) + half_Lf * np.abs(tht - thpre)
    out = np.zeros(n_clusters, bool)
    for q in range(n_clusters):
        f = fc == q
        if f.any():
            out[q] = proj[f].max() > factor * step[f].max()
    return out


def _try(c: _Ctx, dX, dY, dth, tau, tau_th):
    """Trial z' = P(z - tau dX, ...) (capped, projected); returns (accepted, Xt, Yt, tht, out, grads, slope)."""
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
    return ok, (Xt, Yt, tht, out_t, gXt, gYt, gtht, ov_t, le_t, Et, dirs, slope)


def _accept(c: _Ctx, trial) -> float:
    """Move to the accepted trial; keep the best exact-W iterate. Returns the energy decrease."""
    Xt, Yt, tht, out_t, gXt, gYt, gtht, ov_t, le_t, Et, dirs, _ = trial
    decrease = c.E - Et
    c.rho_cur = None
    c.X, c.Y, c.th = Xt, Yt, tht
    c.dirs = dirs
    c.gX, c.gY, c.gth = gXt, gYt, gtht
    c.E = Et
    Ex = float(out_t[0] + out_t[1] + out_t[2])
    c.E_exact = Ex
    if not c.track_best:
        c.best_is_current = False
    elif Ex < c.E_best:
        c.E_best = Ex
        c.best = (c.X.copy(), c.Y.copy(), c.th.copy(), ov_t, le_t, Et)
        c.best_is_current = True
        c.rho_best = None
    else:
        c.best_is_current = False
    return decrease


def _tangent_gradient(c: _Ctx):
    """The link-tangent projection of the current gradient (the gTY, gTth of :func:`_stationary`,
    without the contact multipliers and norms of the residual); updates the multipliers c.mu."""
    if not len(c.pairs):
        return c.gY, c.gth
    p = c.params
    gTY, gTth = c.gY.copy(), c.gth.copy()
    c.cg_total += _tangent_links(c.th, c.pairs, c.ell, p.solver_theta_factor, gTY, gTth, c.mu, p.solver_cg_rtol,
                                 p.solver_cg_max_iter, c.starts)
    return gTY, gTth


def _stationary(c: _Ctx):
    """Relative KKT residual at the current iterate (:mod:`.stationarity`); the reduced gradient."""
    if c.max_direct and len(c.pairs):  # shared with the direction's tangent projection (same theta)
        ox, oy = c.dirs if c.dirs is not None else (NO_DIRS, NO_DIRS)
        c.prepared = _links_prepare(c.th, c.pairs, c.ell, c.params.solver_theta_factor, c.starts, c.max_direct,
                                    ox, oy)
    rho, rX, gTY, gTth = _residual(c.X, c.R, c.Y, c.th, c.gX, c.gY, c.gth, c.pairs, c.ell, c.starts, c.L,
                                   c.params, c.nl, c.mu, prepared=c.prepared)
    if c.best_is_current:
        c.rho_best = rho
    c.rho_cur = rho
    return rho, rX, gTY, gTth


def _loop_projected_gradient(c: _Ctx) -> None:
    """The reference method: steps along -M g_T (tangent-projected gradient), Armijo backtracking,
    step length adapted from the ratio of actual to predicted decrease (see :func:`relax`)."""
    p = c.params
    tau0, w_th = p.solver_step, p.solver_theta_factor
    scale = c.scale
    last_scale = scale
    while c.iterations < p.solver_max_iter:
        c.iterations += 1
        if p.solver_energy_rtol == 0.0:
            rho, _, gTY, gTth = _stationary(c)
            if rho <= p.solver_residual_rtol:
                c.converged = True  # the stationarity stop, when the historic energy-stall test is off
                break
        else:
            # the energy-stall stop needs only the tangent gradient; relax computes the residual of
            # the returned iterate once, at the end (the same gTY, gTth and mu as _stationary)
            gTY, gTth = _tangent_gradient(c)
        accepted = False
        first = True
        while scale >= p.solver_min_step_factor:
            tau = tau0 * scale
            ok, trial = _try(c, c.gX, gTY, gTth, tau, tau * w_th)
            if ok:
                accepted = True
                break
            c.backtracks += 1
            first = False
            scale *= 0.5
        if not accepted:
            c.converged = True  # no step length lowers the energy: stationary at step resolution
            break
        last_scale = scale
        slope = trial[-1]
        decrease = _accept(c, trial)
        rho_lin = decrease / (-slope) if slope < 0.0 else 0.0  # actual / predicted (linear) decrease
        # stall: a small decrease, unless the energy is concave along the step (rho > 1, e.g. a point
        # leaving the ridge of a fibre segment, where the gradient vanishes but no minimum is near)
        if decrease <= p.solver_energy_rtol * abs(c.E) + p.solver_energy_atol and rho_lin <= 1.0:
            c.converged = True
            break
        if first and rho_lin > 0.5:
            scale = min(2.0 * scale, p.solver_step_max_factor)
        elif rho_lin < 0.25:
            scale *= 0.5
    c.scale = scale
    c.scale_out = max(min(scale, last_scale), last_scale / 2)  # a step length that worked


MAX_QN_TRIALS = 16  # trials of one quasi-Newton direction before the scaled gradient replaces it


def _loop_lbfgs(c: _Ctx) -> None:
    """L-BFGS on the KKT-reduced gradient r = (contact-reduced g_X, tangent-projected g_Y, g_theta)
    (the residual of :mod:`.stationarity`): direction d = -H r by the two-loop recursion over the
    last solver_lbfgs_memory pairs (s = z_{k+1} - z_k after projection, y = r_{k+1} - r_k), kept
    only when s.y > 0, initial matrix H0 = gamma M with gamma = s.y / y.M y (first step: the
    warm-started projected-gradient step tau). Trial z' = P(z + alpha D d) with alpha = 1, 1/2, ...,
    every displacement capped at solver_max_step; a line search that fails within 8 halvings (or
    MAX_QN_TRIALS trials) restarts once from the scaled gradient (memory cleared). Stops when the
    relative residual <= solver_residual_rtol, when no step lowers the merit, or after
    solver_max_iter iterations. The memory is kept in ``nl`` as the warm start of the next relax
    (same agents and link set).

    Three things make it converge on the linked networks of a reconstruction, where the plain
    method stalled (docs/performance.md, issue 12):

    * **exact link multipliers**: the tangent projections (of the gradient, in the residual, and of
      the direction) solve (J M J^T) mu = J M g by a dense factorisation for every link cluster of at
      most ``DIRECT_MAX_LINKS`` links (:func:`~.constraints._links_factor`), CG only for larger
      ones. Nearly singular linkages (flattened loops, sigma_min(J) ~ 1e-6) need multipliers of
      1e4-1e5; CG on the normal equations stops there with an error of order 1 in the reduced
      gradient, which the minimiser then chases and the residual reports;
    * **per-cluster step control** D: the link constraints are separable by cluster, so a trial whose
      projection leaves some clusters above the target shortens the step of those clusters only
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
      captured regular-tissue step stopped after 4 iterations at residual 0.18).
    """
    p = c.params
    c.track_best = False  # the result is the last iterate (see the end of the loop)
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
    gamma = c.nl.solver_gamma if c.nl.solver_history[0] == key and c.nl.solver_gamma > 0 else p.solver_step * c.scale
    r_prev = None
    s_prev = None
    L = c.L
    mu_d = np.zeros((len(c.pairs), 2))
    linked = len(c.pairs) > 0
    if linked:
        c.per_cluster = True
        c.max_direct = DIRECT_MAX_LINKS
        fc = c.fc
        sdY = np.empty((m, 2))
        sdth = np.empty(m)
        cf = np.ones(len(c.starts) - 1)  # per-cluster step factors
        cerr = np.empty(len(c.starts) - 1)
        c.psi_cur = np.zeros((len(c.pairs), 2))
        c.psi_t = np.zeros((len(c.pairs), 2))
        c.long_projection = np.zeros(len(c.starts) - 1, np.bool_)
        if p.solver_hold_stalled_clusters:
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
                d = (p.solver_step * c.scale) * Mw * r
            dX = d[:2 * n].reshape(n, 2)
            dY = d[2 * n:2 * n + 2 * m].reshape(m, 2)
            dth = d[2 * n + 2 * m:]
            if linked:  # keep the step in the tangent space of the links: d <- M P_T M^-1 d
                dth /= w_th
                c.cg_total += _tangent_links_prepared(c.pairs, c.ell, w_th, dY, dth, mu_d, p.solver_cg_rtol,
                                                      p.solver_cg_max_iter, c.starts, *c.prepared,
                                                      p.solver_projection_guard)
                dth *= w_th
            alpha = 1.0
            # the quasi-Newton step gets 8 halvings (and at most MAX_QN_TRIALS trials, the per-cluster
            # shortenings included), then the scaled gradient takes over (attempt 1)
            quasi_newton = attempt == 0 and hist.count > 0
            alpha_min = 2.0**-8 if quasi_newton else p.solver_min_step_factor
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
                if linked and trial[8] > c.le_ok:
                    # shorten the step of the clusters whose projection missed the target only
                    _cluster_link_errors(trial[1], trial[2], c.pairs, c.ell, c.L, c.starts, cerr)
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
        _step_vector(c.X, c.Y, c.th, trial[0], trial[1], trial[2], L, s_prev)
        r_prev = r
        _accept(c, trial)
        if linked:  # the accepted trial's Psi (computed by _try for the merit) is the new iterate's
            c.psi_cur, c.psi_t = c.psi_t, c.psi_cur
            c.psi_cur_valid = True
    # the stationary point of W_delta is the result (not the lowest exact W met on the way: that
    # iterate may be far from stationary; the two differ by at most W~ delta / (4 g) per shell term)
    c.best = (c.X.copy(), c.Y.copy(), c.th.copy(), 0.0, 0.0, c.E)
    c.E_best = c.E_exact
    c.best_is_current = True
    c.rho_best = c.rho_cur
    c.nl.solver_history = (key, hist)
    c.nl.solver_gamma = gamma
    c.scale_out = c.scale


@njit(cache=True)
def _row_dot(A, i, x):
    """A[i] . x with four interleaved partial sums (a fixed summation order, which the compiler can
    vectorise without reassociating: deterministic)."""
    n = x.shape[0]
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    a3 = 0.0
    n4 = n - n % 4
    for v in range(0, n4, 4):
        a0 += A[i, v] * x[v]
        a1 += A[i, v + 1] * x[v + 1]
        a2 += A[i, v + 2] * x[v + 2]
        a3 += A[i, v + 3] * x[v + 3]
    for v in range(n4, n):
        a0 += A[i, v] * x[v]
    return (a0 + a1) + (a2 + a3)


@njit(cache=True)
def _two_loop(r, S, Yh, rh, count, head, gamma, Mw):
    """d = H r by the L-BFGS two-loop recursion with H0 = gamma M over the ``count`` pairs of the
    ring buffers S, Yh, rh (oldest at row ``head``); returns the step to subtract."""
    mem = S.shape[0]
    n = r.shape[0]
    q = r.copy()
    a = np.empty(count)
    for j in range(count - 1, -1, -1):  # newest to oldest
        i = (head + j) % mem
        ai = rh[i] * _row_dot(S, i, q)
        for v in range(n):
            q[v] -= ai * Yh[i, v]
        a[j] = ai
    d = np.empty(n)
    for v in range(n):
        d[v] = gamma * Mw[v] * q[v]
    for j in range(count):  # oldest to newest
        i = (head + j) % mem
        cj = a[j] - rh[i] * _row_dot(Yh, i, d)
        for v in range(n):
            d[v] += cj * S[i, v]
    return d


def two_loop_reference(r, hist, gamma, Mw):
    """NumPy twin of :func:`_two_loop` with the pairs as a list [(s, y, 1 / s.y), ...], oldest first."""
    q = np.array(r, float)
    a = []
    for s, y, rh in reversed(hist):
        ai = rh * float(s @ q)
        q -= ai * y
        a.append(ai)
    d = gamma * Mw * q
    for (s, y, rh), ai in zip(hist, reversed(a)):
        b = rh * float(y @ d)
        d += (ai - b) * s
    return d


class _History:
    """The L-BFGS pairs (s, y, 1 / s.y) in ring buffers of solver_lbfgs_memory rows."""

    def __init__(self, mem: int, n: int):
        self.S = np.zeros((mem, n))
        self.Yh = np.zeros((mem, n))
        self.rh = np.zeros(mem)
        self.count = 0
        self.head = 0

    def fits(self, mem: int, n: int) -> bool:
        return self.S.shape == (mem, n)

    def append(self, s, y, rh) -> None:
        mem = self.S.shape[0]
        if self.count < mem:
            i = (self.head + self.count) % mem
            self.count += 1
        else:
            i = self.head
            self.head = (self.head + 1) % mem
        self.S[i] = s
        self.Yh[i] = y
        self.rh[i] = rh

    def clear(self) -> None:
        self.count = 0
        self.head = 0

    def direction(self, r, gamma, Mw):
        return _two_loop(r, self.S, self.Yh, self.rh, self.count, self.head, gamma, Mw)
