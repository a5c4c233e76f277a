"""The constrained minimiser :func:`relax` (paper eq. argmin) and its helpers."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..params import Params
from ..state import Tissue
from .constraints import _link_clusters, _project, _tangent_links, _violations, constraint_violations
from .energy import _eval
from .neighbour_lists import NeighbourLists, update_neighbour_lists
from .strength import cell_fiber_strength


class RelaxError(RuntimeError):
    """The constrained minimisation failed (constraints still violated, or NaN/inf)."""


@dataclass
class RelaxInfo:
    """Outcome of :func:`relax`.

    ``converged`` is True when the energy stalled (decrease of an accepted step below
    solver_energy_rtol |W| + solver_energy_atol) or no step length decreased it, before
    solver_max_iter iterations. The constraint tolerances hold in every returned state
    (otherwise :class:`RelaxError` is raised). ``projection_work`` counts Gauss-Seidel sweeps
    plus Newton/CG iterations of the projections, ``cg_iterations`` the CG iterations of the
    tangent-space projections of the gradient."""

    iterations: int
    energy_start: float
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
    neighbour_lists: NeighbourLists | None = field(default=None, repr=False, compare=False)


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
            d -= L * math.floor(d / L + 0.5)
            s += gX[i, c] * d
    for k in range(Y.shape[0]):
        for c in range(2):
            d = Yt[k, c] - Y[k, c]
            d -= L * math.floor(d / L + 0.5)
            s += gY[k, c] * d
        s += gth[k] * (tht[k] - th[k])
    return s


def _finite(*arrays) -> bool:
    return all(bool(np.all(np.isfinite(a))) for a in arrays)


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

    Projected gradient with Armijo backtracking on W_delta, the energy with its kinks at the
    support boundaries rounded over solver_kink_smoothing (see :func:`_term`). One iteration,
    from a feasible z:

    1. g = grad W_delta(z); its component along the link constraints is removed,
       g_T = g - J^T mu with (J M J^T) mu = J M g (PCG from the previous mu), so that the step
       keeps Psi = 0 to first order (mobility M = diag(1, 1, solver_theta_factor));
    2. trial z' = P(z - tau M g_T), every displacement capped at solver_max_step, P the
       Gauss-Seidel projection onto Psi = 0 (Newton-PCG fallback) and |X_i - X_j| >= R_i + R_j;
    3. accept z' if W_delta(z') < W_delta(z), W_delta(z') <= W_delta(z) + sigma grad W_delta.(z' - z)
       (Armijo, sigma = solver_armijo) and z' lies within the projection targets (relative
       overlap <= solver_projection_tol_factor * overlap_tol, |Psi|/L_f <= solver_projection_trigger
       * link_tol); otherwise tau is halved and the step retried (down to solver_min_step_factor *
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
    order, starts = _link_clusters(t.pairs, t.n_fibers)  # links grouped by cluster (fixed during relax)
    pairs, ell = t.pairs[order], t.ell[order]
    rebuilds0 = nl.rebuilds if nl is not None else 0
    nl = update_neighbour_lists(nl, t, params)
    delta = params.solver_kink_smoothing
    X, Y, th = t.X, t.Y, t.theta
    out, gX, gY, gth = _eval(X, R, Y, th, Wk, pairs, L, params, nl, True, delta)
    energy_start = float(out[0] + out[1] + out[2])
    ov, le = _violations(X, R, Y, th, pairs, ell, L, params, nl)
    ov_ok = params.solver_projection_tol_factor * params.overlap_tol  # solver targets: accepted
    le_ok = params.solver_projection_trigger * params.link_tol        # iterates stay within them
    work = 0
    if ov > ov_ok or le > le_ok:
        # project the start within the targets, so that the projection of a short step is a short
        # move (otherwise no step length can pass the Armijo test)
        w_, ov, le = _project(X, R, Y, th, pairs, ell, L, params, nl, starts, initial=True)
        work += w_
        out, gX, gY, gth = _eval(X, R, Y, th, Wk, pairs, L, params, nl, True, delta)
    best = (X.copy(), Y.copy(), th.copy(), ov, le, float(out[4]))
    E_best = float(out[0] + out[1] + out[2]) if (ov <= params.overlap_tol and le <= params.link_tol) else math.inf
    E = float(out[4])
    if not (math.isfinite(E) and _finite(X, Y, th)):
        raise RelaxError(f"relax: energy or positions are non-finite at the start (W = {energy_start})")
    tau0 = params.solver_step
    w_th = params.solver_theta_factor
    max_step = params.solver_max_step
    half_Lf = 0.5 * params.L_f
    sigma = params.solver_armijo
    scale = min(max(nl.solver_scale, params.solver_min_step_factor), params.solver_step_max_factor)
    has_links = len(pairs) > 0
    mu = _warm_mu(nl, pairs)
    Xt = np.empty_like(X)
    Yt = np.empty_like(Y)
    tht = np.empty_like(th)
    iterations = backtracks = cg_total = 0
    converged = False
    last_scale = scale
    while iterations < params.solver_max_iter:
        iterations += 1
        gYr, gthr = gY, gth
        if has_links:
            gY, gth = gY.copy(), gth.copy()
            cg_total += _tangent_links(th, pairs, ell, w_th, gY, gth, mu, params.solver_cg_rtol,
                                       params.solver_cg_max_iter, starts)
        accepted = False
        first = True
        while scale >= params.solver_min_step_factor:
            tau = tau0 * scale
            finite = _trial_step(X, Y, th, gX, gY, gth, tau, tau * w_th, max_step, half_Lf, Xt, Yt, tht)
            if not finite:
                raise RelaxError(f"relax: positions became non-finite at iteration {iterations} (step {tau:.3g})")
            w_, ov_t, le_t = _project(Xt, R, Yt, tht, pairs, ell, L, params, nl, starts)
            work += w_
            out_t, gXt, gYt, gtht = _eval(Xt, R, Yt, tht, Wk, pairs, L, params, nl, True, delta)
            Et = float(out_t[4])
            if not math.isfinite(Et):
                raise RelaxError(f"relax: energy or positions became non-finite at iteration {iterations} "
                                 f"(W = {Et}, step {tau:.3g})")
            # Armijo with the true directional derivative grad W_delta . (z' - z)
            slope = _directional(X, Y, th, Xt, Yt, tht, gX, gYr, gthr, L)
            if Et < E and Et <= E + sigma * min(slope, 0.0) and ov_t <= ov_ok and le_t <= le_ok:
                accepted = True
                break
            backtracks += 1
            first = False
            scale *= 0.5
        if not accepted:
            gY, gth = gYr, gthr
            converged = True  # no step length lowers the energy: stationary at step resolution
            break
        last_scale = scale
        decrease = E - Et
        X, Xt = Xt, X
        Y, Yt = Yt, Y
        th, tht = tht, th
        gX, gY, gth = gXt, gYt, gtht
        E = Et
        Ex = float(out_t[0] + out_t[1] + out_t[2])
        if Ex < E_best:
            E_best = Ex
            best = (X.copy(), Y.copy(), th.copy(), ov_t, le_t, Et)
        # ratio of the actual to the predicted (linear) decrease
        rho = decrease / (-slope) if slope < 0.0 else 0.0
        # stall: a small decrease, unless the energy is concave along the step (rho > 1, e.g. a point
        # leaving the ridge of a fibre segment, where the gradient vanishes but no minimum is near)
        if decrease <= params.solver_energy_rtol * abs(E) + params.solver_energy_atol and rho <= 1.0:
            converged = True
            break
        if first and rho > 0.5:
            scale = min(2.0 * scale, params.solver_step_max_factor)
        elif rho < 0.25:
            scale *= 0.5
    nl.solver_scale = max(min(scale, last_scale), last_scale / 2)  # a step length that worked
    nl.solver_mu = (pairs.copy(), mu)
    t.X, t.Y, t.theta = best[0], best[1], best[2]
    t.canonicalise()
    ov, le = constraint_violations(t, params)
    if ov > params.overlap_tol or le > params.link_tol:
        raise RelaxError(
            f"relax: constraints still violated after {iterations} iterations: max relative overlap {ov:.3g} "
            f"(tol {params.overlap_tol:.3g}), max link error |Psi|/L_f {le:.3g} (tol {params.link_tol:.3g})")
    info = RelaxInfo(iterations=iterations, energy_start=energy_start, energy=E_best, max_overlap=ov,
                     max_link_error=le, neighbour_rebuilds=nl.rebuilds - rebuilds0, converged=converged,
                     backtracks=backtracks, projection_work=work, cg_iterations=cg_total, step_scale=scale,
                     energy_smoothed=best[5], neighbour_lists=nl)
    return t, info
