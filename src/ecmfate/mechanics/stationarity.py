"""The stopping test of the minimiser: a relative KKT (stationarity) residual, and its NumPy twin.

The constrained minimum of W under Phi_ij <= 0 (cells) and Psi_km = 0 (links) satisfies

    0 in dW + J_Psi^T mu + sum_ij lambda_ij grad Phi_ij,   lambda_ij >= 0 on touching cells only,

where dW is the subdifferential of W: an elementary term (paper eq. Wrep) whose d lies on its
support edge g contributes any fraction alpha in [0, 1] of its inside gradient. The residual is

    rho = min_{mu, lambda >= 0, alpha in [0,1]} |grad W + J^T mu + A lambda|_M / max(|grad W_delta|_M, F0),

with the mobility metric |v|_M^2 = |v_X|^2 + |v_Y|^2 + solver_theta_factor |v_theta|^2 (the one the
minimiser steps in), F0 = RESIDUAL_FORCE_FLOOR (below that total force the test is
absolute: a tissue that relaxes to an almost force-free state would otherwise read rho ~ 1 at
round-off), elementary terms with |g - d| < delta = solver_kink_smoothing counted as on
the edge, and cells "touching" when their relative gap (|X_i - X_j| - R_i - R_j)/(R_i + R_j) is
below overlap_tol.

:func:`_residual` (the minimiser's cheap version) takes grad W_delta itself as the subgradient
(for |g - d| < delta its term carries the fraction alpha = (g - d + delta)/(2 delta) of the inside
gradient, so it lies in the set above), removes its link component by the tangent projection
(least squares in the metric M: a dense factorisation per link cluster of at most
DIRECT_MAX_LINKS links, PCG for larger ones; PCG on the normal equations of a nearly singular
linkage, with multipliers of 1e4 and more, stops with an error of order 1 in the reduced
gradient) and its contact component by non-negative least squares (projected Gauss-Seidel over
the touching pairs). It is therefore an upper bound on rho; the twin
:func:`stationarity_reference` solves the whole bounded least-squares problem densely
(scipy ``lsq_linear``) and is the lower, exact value.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..params import Params
from ..state import Tissue, minimal_image
from .energy import _eval, _factors, energy_and_gradient_reference
from .links import _link_clusters
from .neighbour_lists import NeighbourLists, update_neighbour_lists
from .periodic import image
from .strength import cell_fiber_strength_reference
from .tangent import CG_MAX_ITER, CG_RTOL, DIRECT_MAX_LINKS, _tangent_links, _tangent_links_prepared

#: the KKT residual is taken relative to max(|grad W_delta|_M, this force): below it the stop is absolute,
#: |reduced grad|_M <= solver_residual_rtol * RESIDUAL_FORCE_FLOOR (model version 5; a Params option
#: until model version 11). A tissue that relaxes to an almost force-free state (degraded networks of the
#: dynamic tissue, W ~ 10-40 with |grad W_delta|_M -> 1e-6) has a relative residual near 1 at round-off
#: (tests/data/force_free_relax_input.npz); paper-size relaxed states carry |grad W_delta|_M of 200-400
RESIDUAL_FORCE_FLOOR = 1.0

@njit(cache=True)
def _metric_norm2(aX, aY, ath, w):
    """|a|_M^2 = sum aX^2 + sum aY^2 + w sum ath^2 (the metric of the minimiser; each group summed
    in index order, without temporaries; model version 6, before which three np.sum calls over
    squared copies made each norm). Twin: ``np.sum(aX**2) + np.sum(aY**2) + w * np.sum(ath**2)``."""
    sx = 0.0
    for i in range(aX.shape[0]):
        sx += aX[i, 0] * aX[i, 0] + aX[i, 1] * aX[i, 1]
    sy = 0.0
    for k in range(aY.shape[0]):
        sy += aY[k, 0] * aY[k, 0] + aY[k, 1] * aY[k, 1]
    st = 0.0
    for k in range(ath.shape[0]):
        st += ath[k] * ath[k]
    return sx + sy + w * st


@njit(cache=True)
def _contact_nnls(X, R, cc, L, gX, gap_tol, sweeps, rX):
    """rX = gX + sum_p lambda_p grad Phi_p minimised over lambda >= 0 by projected Gauss-Seidel
    (exact coordinate minimisation per touching pair p = (i, j), grad_Xi Phi = -u, grad_Xj Phi = +u,
    u = (X_i - X_j)/|X_i - X_j|). Returns the number of touching pairs."""
    for i in range(X.shape[0]):
        rX[i, 0] = gX[i, 0]
        rX[i, 1] = gX[i, 1]
    np_ = cc.shape[0]
    ux = np.empty(np_)
    uy = np.empty(np_)
    act = np.zeros(np_, np.uint8)
    lam = np.zeros(np_)
    n_act = 0
    for p in range(np_):
        i = cc[p, 0]
        j = cc[p, 1]
        dx = X[i, 0] - X[j, 0]
        dy = X[i, 1] - X[j, 1]
        dx = image(dx, L)
        dy = image(dy, L)
        s = R[i] + R[j]
        dist = math.sqrt(dx * dx + dy * dy)
        if s <= 0.0 or dist <= 0.0 or (dist - s) / s > gap_tol:
            continue
        act[p] = 1
        ux[p] = dx / dist
        uy[p] = dy / dist
        n_act += 1
    if n_act == 0:
        return 0
    for _ in range(sweeps):
        change = 0.0
        for p in range(np_):
            if act[p] == 0:
                continue
            i = cc[p, 0]
            j = cc[p, 1]
            # r . grad Phi_p
            ra = -(rX[i, 0] * ux[p] + rX[i, 1] * uy[p]) + (rX[j, 0] * ux[p] + rX[j, 1] * uy[p])
            new = lam[p] - 0.5 * ra
            if new < 0.0:
                new = 0.0
            dl = new - lam[p]
            if dl != 0.0:
                lam[p] = new
                rX[i, 0] -= dl * ux[p]
                rX[i, 1] -= dl * uy[p]
                rX[j, 0] += dl * ux[p]
                rX[j, 1] += dl * uy[p]
                change = max(change, abs(dl))
        if change == 0.0:
            break
    return n_act


def _residual(X, R, Y, th, gX, gY, gth, pairs, ell, starts, L, params: Params, nl: NeighbourLists, mu,
              max_direct: int = DIRECT_MAX_LINKS, prepared=None):
    """Cheap relative KKT residual at z from g = grad W_delta(z) (see the module docstring).
    Returns (rho, rX, gTY, gTth): the residual and the reduced gradient (contact and link
    components removed). ``mu`` (link multipliers) is the warm start and is updated in place.
    ``nl.cell_cell`` must be valid for X."""
    w = params.solver_theta_factor
    gn2 = _metric_norm2(gX, gY, gth, w)
    if len(pairs):
        gTY, gTth = gY.copy(), gth.copy()
        if prepared is not None:  # geometry and factors of _links_prepare at th
            _tangent_links_prepared(pairs, ell, w, gTY, gTth, mu, CG_RTOL, CG_MAX_ITER, starts, *prepared)
        else:
            _tangent_links(th, pairs, ell, w, gTY, gTth, mu, CG_RTOL, CG_MAX_ITER, starts, max_direct)
    else:
        gTY, gTth = gY, gth
    rX = np.empty_like(gX)
    if len(X) > 1:
        _contact_nnls(X, R, nl.cell_cell, L, gX, params.overlap_tol, 50, rX)
    else:
        rX[:] = gX
    rn2 = _metric_norm2(rX, gTY, gTth, w)
    gn2 = max(gn2, RESIDUAL_FORCE_FLOOR**2)  # near-force-free states: an absolute stop
    rho = math.sqrt(rn2 / gn2) if gn2 > 0.0 else 0.0
    return rho, rX, gTY, gTth


def stationarity_residual(tissue: Tissue, params: Params, nl: NeighbourLists | None = None) -> float:
    """The minimiser's relative KKT residual (an upper bound on :func:`stationarity_reference`) of
    a feasible ``tissue`` (NaN strengths replaced by the strength law)."""
    nl = update_neighbour_lists(nl, tissue, params)
    Wk = tissue.W_cell
    if len(Wk) and not np.all(np.isfinite(Wk)):
        Wk = cell_fiber_strength_reference(tissue, params)
    order, starts = _link_clusters(tissue.pairs, tissue.n_fibers)
    pairs, ell = tissue.pairs[order], tissue.ell[order]
    _, gX, gY, gth = _eval(tissue.X, tissue.R, tissue.Y, tissue.theta, Wk, pairs, tissue.box_length, params, nl,
                           True, params.solver_kink_smoothing)
    rho, *_ = _residual(tissue.X, tissue.R, tissue.Y, tissue.theta, gX, gY, gth, pairs, ell, starts,
                        tissue.box_length, params, nl, np.zeros((len(pairs), 2)))
    return rho


# ---------------------------------------------------------------------------- NumPy twin
def _inside_gradient(r, theta, s, L_f):
    """Gradient of s (g - d) w.r.t. (X, Y, theta) for r = X - Y, whether or not d <= g (paper
    eq. Wrep differentiated; model-notes sec. 3.2)."""
    om = np.stack([np.cos(theta), np.sin(theta)], -1)
    perp = np.stack([-np.sin(theta), np.cos(theta)], -1)
    rp, rm = r + 0.5 * L_f * om, r - 0.5 * L_f * om
    up = rp / np.linalg.norm(rp, axis=-1, keepdims=True)
    um = rm / np.linalg.norm(rm, axis=-1, keepdims=True)
    dX = -s[:, None] * (up + um)
    dth = -s * 0.5 * L_f * np.sum((up - um) * perp, -1)
    return dX, -dX, dth


def stationarity_reference(tissue: Tissue, params: Params, band: float | None = None,
                           gap_tol: float | None = None) -> float:
    """Dense twin of :func:`stationarity_residual`: the exact bounded least-squares KKT residual
    rho (module docstring) over all pairs, every elementary term with |g - d| < ``band``
    (default solver_kink_smoothing) given a free fraction alpha in [0, 1] of its inside gradient,
    least-squares link multipliers mu, and lambda >= 0 for the cell pairs with relative gap
    below ``gap_tol`` (default overlap_tol). Small states only (dense matrices)."""
    from scipy.optimize import lsq_linear

    band = params.solver_kink_smoothing if band is None else band
    gap_tol = params.overlap_tol if gap_tol is None else gap_tol
    L, L_f, w = tissue.box_length, params.L_f, params.solver_theta_factor
    X, R, Y, th = tissue.X, tissue.R, tissue.Y, tissue.theta
    n, m = len(X), len(Y)
    Wk = tissue.W_cell
    if m and not np.all(np.isfinite(Wk)):
        Wk = cell_fiber_strength_reference(tissue, params)
    N = 2 * n + 3 * m
    ff_factor, al_factor = _factors(params)

    def col_index(kind, idx):
        return {"X": lambda i: (2 * i, 2 * i + 1), "Y": lambda k: (2 * n + 2 * k, 2 * n + 2 * k + 1),
                "t": lambda k: 2 * n + 2 * m + k}[kind](idx)

    g_core = np.zeros(N)
    kink_cols = []

    def add_terms(kind_a, ia, kb, r, s, g):
        """Terms W(point a; fibre kb) with r = point - Y_kb."""
        d = np.linalg.norm(r + 0.5 * L_f * np.stack([np.cos(th[kb]), np.sin(th[kb])], -1), axis=-1) \
            + np.linalg.norm(r - 0.5 * L_f * np.stack([np.cos(th[kb]), np.sin(th[kb])], -1), axis=-1)
        x = g - d
        full = x >= band
        kink = np.abs(x) < band
        sel = full | kink
        dP, dF, dth = _inside_gradient(r[sel], th[kb[sel]], s[sel], L_f)
        for q, (a, b, isk) in enumerate(zip(ia[sel], kb[sel], kink[sel])):
            v = np.zeros(N) if isk else None
            tgt = v if isk else g_core
            pa = col_index(kind_a, a)
            tgt[pa[0]] += dP[q, 0]
            tgt[pa[1]] += dP[q, 1]
            pb = col_index("Y", b)
            tgt[pb[0]] += dF[q, 0]
            tgt[pb[1]] += dF[q, 1]
            tgt[col_index("t", b)] += dth[q]
            if isk:
                kink_cols.append(v)

    if n and m:
        I, K = np.divmod(np.arange(n * m), m)
        g = 2.0 * np.sqrt(0.25 * L_f**2 + (params.d0 + R[I]) ** 2)
        add_terms("X", I, K, minimal_image(X[I] - Y[K], L), Wk[K] / g, g)
    if m > 1:
        kk, ff = np.triu_indices(m, k=1)
        if not params.repel_linked and tissue.n_links:
            linked = set(map(tuple, tissue.pairs.tolist()))
            keep = np.array([(a, b) not in linked for a, b in zip(kk.tolist(), ff.tolist())], bool)
            kk, ff = kk[keep], ff[keep]
        g_ff = 2.0 * np.sqrt(0.25 * L_f**2 + 4.0 * params.d0**2)
        s_ff = np.full(len(kk), ff_factor * params.W_ff / g_ff)
        r = minimal_image(Y[kk] - Y[ff], L)
        add_terms("Y", kk, ff, r, s_ff, g_ff)
        add_terms("Y", ff, kk, -r, s_ff, g_ff)
    for (k, f) in tissue.pairs:
        gd = al_factor * params.c1 * np.sin(2 * (th[k] - th[f]))
        g_core[col_index("t", k)] += gd
        g_core[col_index("t", f)] -= gd
    # link constraint columns J^T (free multipliers)
    link_cols = []
    for c, (k, f) in enumerate(tissue.pairs):
        for row in range(2):
            v = np.zeros(N)
            v[col_index("Y", k)[row]] = 1.0
            v[col_index("Y", f)[row]] = -1.0
            v[col_index("t", k)] = tissue.ell[c, 0] * (np.cos(th[k]) if row else -np.sin(th[k]))
            v[col_index("t", f)] = -tissue.ell[c, 1] * (np.cos(th[f]) if row else -np.sin(th[f]))
            link_cols.append(v)
    # contact columns grad Phi_ij (lambda >= 0)
    contact_cols = []
    for i in range(n):
        for j in range(i + 1, n):
            dvec = minimal_image(X[i] - X[j], L)
            dist = float(np.hypot(*dvec))
            s = R[i] + R[j]
            if dist > 0 and (dist - s) / s <= gap_tol:
                u = dvec / dist
                v = np.zeros(N)
                v[list(col_index("X", i))] = -u
                v[list(col_index("X", j))] = u
                contact_cols.append(v)
    cols = kink_cols + link_cols + contact_cols
    sq = np.ones(N)
    sq[2 * n + 2 * m:] = math.sqrt(w)
    _, gdX, gdY, gdth = energy_and_gradient_reference(tissue, params, smoothing=params.solver_kink_smoothing)
    gd = np.concatenate([gdX.ravel(), gdY.ravel(), gdth])
    denom = max(float(np.linalg.norm(sq * gd)), RESIDUAL_FORCE_FLOOR)
    if denom == 0.0:
        return 0.0
    if not cols:
        return float(np.linalg.norm(sq * g_core)) / denom
    A = np.stack(cols, 1) * sq[:, None]
    nk, nlc = len(kink_cols), len(link_cols)
    lo = np.concatenate([np.zeros(nk), np.full(nlc, -np.inf), np.zeros(len(contact_cols))])
    hi = np.concatenate([np.ones(nk), np.full(nlc, np.inf), np.full(len(contact_cols), np.inf)])
    res = lsq_linear(A, -sq * g_core, bounds=(lo, hi), method="bvls", tol=1e-14, max_iter=10000)
    return float(np.linalg.norm(A @ res.x + sq * g_core)) / denom
