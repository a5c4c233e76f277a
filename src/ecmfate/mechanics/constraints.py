"""The constraints (paper eqs. Phi, P) and their projection: cells do not overlap,
|X_i - X_j| >= R_i + R_j (Gauss-Seidel sweeps here), and every link keeps its attachment point
(:mod:`.links`, :mod:`.tangent`). :func:`_project` is the projection of the minimiser's trials,
:func:`project_constraints` the public one; the NumPy twin of the cell sweeps is at the end."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..neighbours import pairs_within
from ..params import Params
from ..state import Tissue, minimal_image, wrap_positions
from .links import (
    NEWTON_STALL_RTOL,
    _cluster_link_errors,
    _cluster_links,
    _clusters_above,
    _hold_links_newton,
    _link_clusters,
    _link_errors_max,
    _links_residual,
    _links_residual_dirs,
    _project_links_gs,
    _project_links_newton,
)
from .neighbour_lists import NeighbourLists, _rebuild, update_neighbour_lists
from .periodic import image
from .tangent import CG_MAX_ITER

#: projections aim at this fraction of overlap_tol and link_tol: accepted iterates then satisfy the
#: tolerances with margin
PROJECTION_TOL_FACTOR = 0.01


#: cap on the Gauss-Seidel sweeps of one cell projection (per neighbour-list round) and on the
#: Newton iterations of one link projection: they converge in a few; a cap as a safety
PROJECTION_ITER = 200


#: Gauss-Seidel sweeps on the links before the Newton projection takes over: the sweeps stall on
#: redundant link loops (triangles of mutually linked fibres), Newton with CG does not
GS_SWEEPS = 50


#: the per-cluster Newton projection of the links above the trigger stops once max |Psi| <= this
#: fraction of the trigger and an iteration lowers sum |Psi|^2 by less than half (model version 8; until
#: then only at the target PROJECTION_TOL_FACTOR * link_tol * L_f): on a nearly inconsistent flattened
#: loop Newton crept along a least-squares floor above the target for all its iterations, moving fibres
#: by up to a fibre length and raising W by 25, so every trial that moved such a cluster failed and
#: every step of the version 7 grid's two slow windows took 400 iterations (docs/performance.md, "The
#: slow windows were a Newton creep"). Half the trigger keeps the hysteresis below it
NEWTON_SETTLE = 0.5


@njit(cache=True)
def _cell_overlaps(X, R, cc, L):
    """max over the listed pairs of (R_i + R_j - |X_i - X_j|)^+ / (R_i + R_j)."""
    worst = 0.0
    for p in range(cc.shape[0]):
        i = cc[p, 0]
        j = cc[p, 1]
        dx = X[j, 0] - X[i, 0]
        dy = X[j, 1] - X[i, 1]
        dx = image(dx, L)
        dy = image(dy, L)
        s = R[i] + R[j]
        if s <= 0.0:
            continue
        ov = (s - math.sqrt(dx * dx + dy * dy)) / s
        if ov > worst:
            worst = ov
    return worst


@njit(cache=True)
def _project_cells_kernel(X, R, cc, L, tol, max_sweeps):
    """Nonlinear Gauss-Seidel on Phi_ij <= 0: each overlapping pair is pushed apart symmetrically
    (equal mobilities) along X_j - X_i until it touches. Sweeps until the relative overlap
    <= tol. Returns (sweeps, final relative overlap)."""
    sweeps = 0
    worst = _cell_overlaps(X, R, cc, L)
    while worst > tol and sweeps < max_sweeps:
        sweeps += 1
        for p in range(cc.shape[0]):
            i = cc[p, 0]
            j = cc[p, 1]
            dx = X[j, 0] - X[i, 0]
            dy = X[j, 1] - X[i, 1]
            dx = image(dx, L)
            dy = image(dy, L)
            s = R[i] + R[j]
            dist = math.sqrt(dx * dx + dy * dy)
            ov = s - dist
            if ov <= 0.0:
                continue
            if dist > 0.0:
                nx = dx / dist
                ny = dy / dist
            else:  # coincident centres: a deterministic direction
                nx = 1.0
                ny = 0.0
            h = 0.5 * ov
            X[i, 0] -= h * nx
            X[i, 1] -= h * ny
            X[j, 0] += h * nx
            X[j, 1] += h * ny
        worst = _cell_overlaps(X, R, cc, L)
    return sweeps, worst


def constraint_violations(tissue: Tissue, params: Params | None = None) -> tuple[float, float]:
    """(max_ij (R_i+R_j-|X_i-X_j|)^+/(R_i+R_j), max_km |Psi_km|/L_f), cells paired by cell lists."""
    L_f = (params or Params()).L_f
    ov = 0.0
    if tissue.n_cells > 1:
        cut = 2.0 * float(tissue.R.max())
        if cut > 0:
            cc = pairs_within(wrap_positions(tissue.X, tissue.box_length), tissue.box_length, cut)
            ov = float(_cell_overlaps(tissue.X, tissue.R, cc, tissue.box_length))
    le = 0.0
    if tissue.n_links:
        le = float(_link_errors_max(tissue.Y, tissue.theta, tissue.pairs, tissue.ell, tissue.box_length)) / L_f
    return ov, le


def _violations(X, R, Y, theta, pairs, ell, L, params: Params, nl: NeighbourLists, dirs=None):
    """(max relative overlap, max |Psi| / L_f) with the current lists (valid for X); ``dirs``
    (cos theta, sin theta), when at hand, spare the link errors their trigonometry (the same numbers)."""
    if not nl.is_valid(X, Y, R, L, params):
        _rebuild(nl, X, Y, R, L, params)
    ov = float(_cell_overlaps(X, R, nl.cell_cell, L)) if len(X) > 1 else 0.0
    if not len(pairs):
        return ov, 0.0
    if dirs is None:
        return ov, float(_link_errors_max(Y, theta, pairs, ell, L)) / params.L_f
    return ov, float(_links_residual_dirs(Y, dirs[0], dirs[1], pairs, ell, L, np.empty((len(pairs), 2)))) / params.L_f


def _project_cluster_group(Y, theta, pairs, ell, L, params: Params, starts, le, trigger, settle_tol, stalled):
    """The per-cluster link projection of :func:`_project` on one group of clusters (links
    ``pairs``, ``ell`` grouped by ``starts``; ``le`` their max |Psi|): Gauss-Seidel sweeps on the
    clusters above ``trigger``, then Newton-PCG on those the sweeps left above it, stopping early
    below ``settle_tol`` (:func:`_project_links_newton`). With ``stalled`` (bool per cluster of the
    group), marks the clusters whose Newton projection ended above ``settle_tol``. Returns (work,
    max |Psi|, whether anything was projected)."""
    w_th = params.solver_theta_factor
    tol_l = PROJECTION_TOL_FACTOR * params.link_tol * params.L_f
    work = 0
    if le <= trigger:
        return work, le, False
    s, le = _project_links_gs(Y, theta, pairs, ell, L, w_th, tol_l, GS_SWEEPS, starts, trigger)
    work += s
    if le > trigger:
        # Newton-PCG on the clusters that Gauss-Seidel left above the trigger, only them
        idx, sub_starts, ids = _clusters_above(Y, theta, pairs, ell, L, starts, trigger)
        pn, en = pairs[idx], ell[idx]
        nn, cg, worst = _project_links_newton(Y, theta, pn, en, L, w_th, tol_l, PROJECTION_ITER, CG_MAX_ITER,
                                              sub_starts, NEWTON_STALL_RTOL, settle_tol)
        work += nn + cg
        if stalled is not None and worst > settle_tol:
            err = np.empty(len(ids))
            _cluster_link_errors(Y, theta, pn, en, L, sub_starts, err)
            stalled[ids[err > settle_tol]] = True
        le = _link_errors_max(Y, theta, pairs, ell, L)
    return work, le, True


def _project(X, R, Y, theta, pairs, ell, L, params: Params, nl: NeighbourLists, starts, initial: bool = False,
             per_cluster: bool = False, psi=None, dirs=None, raised=None, psi_ref=None):
    """Project (in place) onto the constraints, to PROJECTION_TOL_FACTOR times the
    tolerances: links by Gauss-Seidel sweeps, then Newton-PCG if the sweeps stall (redundant
    link loops); cells by Gauss-Seidel sweeps, rebuilding the lists when cells moved too far.
    The link projection runs when max |Psi| exceeds solver_projection_trigger * link_tol * L_f
    (with ``per_cluster``, on the clusters above that only; their Newton projection stops early below
    NEWTON_SETTLE times the trigger once it converges slower than halving sum |Psi|^2,
    :func:`_project_links_newton`). ``raised`` (bool per cluster, with ``per_cluster``): the clusters
    held at their link errors ``psi_ref`` ((n_links, 2)), projected onto Psi = psi_ref at every trial
    (:func:`_hold_links_newton`); a cluster whose Newton projection ends above its settle level (a
    nearly inconsistent loop whose least-squares floor lies there) is marked in it, in place, and
    the caller sets its psi_ref (model version 10). With ``psi`` ((n_links, 2)), also
    psi[c] = Psi_c of the returned configuration (the link errors that decide whether to project
    are those values when no link is projected: one pass over the links instead of two); ``dirs``
    (cos theta, sin theta of the input) spare that pass its trigonometry.
    Returns (GS sweeps + Newton-CG iterations, max relative overlap, max |Psi| / L_f, whether a
    link projection ran: if not, Y and theta are unchanged)."""
    w_th = params.solver_theta_factor
    f = PROJECTION_TOL_FACTOR
    work = 0
    le = 0.0
    moved = False  # did a link projection run (then Psi is computed anew for psi)
    if len(pairs):
        tol_l = f * params.link_tol * params.L_f
        # max |Psi_c|: the same numbers either way (_links_residual also stores each Psi_c)
        if psi is None:
            le = _link_errors_max(Y, theta, pairs, ell, L)
        elif dirs is None:
            le = _links_residual(Y, theta, pairs, ell, L, psi)
        else:
            le = _links_residual_dirs(Y, dirs[0], dirs[1], pairs, ell, L, psi)
        trigger = params.solver_projection_trigger * params.link_tol * params.L_f
        settle = NEWTON_SETTLE
        if not per_cluster:
            if le > trigger:
                s, le = _project_links_gs(Y, theta, pairs, ell, L, w_th, tol_l, GS_SWEEPS, starts)
                work += s
                moved = True
        elif raised is None or not raised.any():
            work, le, moved = _project_cluster_group(Y, theta, pairs, ell, L, params, starts, le, trigger,
                                                     settle * trigger, raised)
        else:
            # the clusters held at their link errors psi_ref: projected back onto Psi = psi_ref at every
            # trial (a trial that did not move them costs one pass over their links); the others as
            # without marks
            held = raised.copy()
            free = np.flatnonzero(~held)
            idx, sub = _cluster_links(starts, ~held)
            le = 0.0
            if len(idx):
                pg, eg = pairs[idx], ell[idx]
                stalled = np.zeros(len(free), np.bool_)
                work, le, moved = _project_cluster_group(Y, theta, pg, eg, L, params, sub,
                                                         _link_errors_max(Y, theta, pg, eg, L), trigger,
                                                         settle * trigger, stalled)
                raised[free[stalled]] = True
            idx, sub = _cluster_links(starts, held)
            pg, eg = pairs[idx], ell[idx]
            nn, cg, _ = _hold_links_newton(Y, theta, pg, eg, L, w_th, psi_ref[idx], tol_l,
                                           PROJECTION_ITER, CG_MAX_ITER, sub)
            work += nn + cg
            moved = moved or nn > 0
            le = max(le, _link_errors_max(Y, theta, pg, eg, L))
        # Newton only when Gauss-Seidel stalls above the tolerance (or, for the start, the trigger):
        # on a nearly degenerate link loop it may move the fibres far
        if le > (params.solver_projection_trigger if initial else 1.0) * params.link_tol * params.L_f:
            nn, cg, le = _project_links_newton(Y, theta, pairs, ell, L, w_th, tol_l,
                                               PROJECTION_ITER, CG_MAX_ITER, starts)
            work += nn + cg
            moved = True
        if psi is not None and moved:
            _links_residual(Y, theta, pairs, ell, L, psi)
    tol_c = f * params.overlap_tol
    ov = 0.0
    for _ in range(100):
        if not nl.is_valid(X, Y, R, L, params):
            _rebuild(nl, X, Y, R, L, params)
        s, ov = _project_cells_kernel(X, R, nl.cell_cell, L, tol_c, PROJECTION_ITER)
        work += s
        if s == 0 or nl.is_valid(X, Y, R, L, params):  # no sweep: X as just checked
            break
        # cells moved by more than the skin during the sweeps: rebuild and go on
    else:
        _rebuild(nl, X, Y, R, L, params)
        ov = _cell_overlaps(X, R, nl.cell_cell, L)
    return work, ov, le / params.L_f, moved


def project_constraints(tissue: Tissue, params: Params, nl: NeighbourLists | None = None) -> Tissue:
    """A copy of ``tissue`` projected onto the constraints by the sweeps of :func:`relax`
    (no energy involved), canonicalised."""
    t = tissue.copy()
    nl = update_neighbour_lists(nl, t, params)
    order, starts = _link_clusters(t.pairs, t.n_fibers)
    pairs, ell = t.pairs[order], t.ell[order]
    _project(t.X, t.R, t.Y, t.theta, pairs, ell, t.box_length, params, nl, starts, initial=True)
    return t.canonicalise()


# ---------------------------------------------------------------- NumPy / Python twins
# (slow, obvious; the tests compare each kernel with its twin)
def project_cells_reference(X, R, L, tol, max_sweeps):
    """Python twin of :func:`_project_cells_kernel` over all pairs i < j in lexicographic order
    (the order of the sorted cell-cell list). Returns (X, sweeps, final relative overlap)."""
    X = np.array(X, float)
    n = len(X)

    def worst():
        w = 0.0
        for i in range(n):
            for j in range(i + 1, n):
                d = minimal_image(X[j] - X[i], L)
                w = max(w, (R[i] + R[j] - math.hypot(d[0], d[1])) / (R[i] + R[j]))
        return w

    sweeps = 0
    w = worst()
    while w > tol and sweeps < max_sweeps:
        sweeps += 1
        for i in range(n):
            for j in range(i + 1, n):
                d = minimal_image(X[j] - X[i], L)
                dist = math.hypot(d[0], d[1])
                ov = R[i] + R[j] - dist
                if ov <= 0:
                    continue
                u = d / dist if dist > 0 else np.array([1.0, 0.0])
                X[i] -= 0.5 * ov * u
                X[j] += 0.5 * ov * u
        w = worst()
    return X, sweeps, w
