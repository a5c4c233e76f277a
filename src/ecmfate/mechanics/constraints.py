"""The constraints (paper eqs. Phi, P) and their projections: cells do not overlap,
|X_i - X_j| >= R_i + R_j, and every link keeps its attachment point,
Psi_km = Y_k + ell_km omega_k - Y_m - ell_mk omega_m = 0. Gauss-Seidel (SHAKE) sweeps, a
Newton-PCG link projection, the tangent-space projection of the gradient, and their NumPy twins."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..neighbours import pairs_within
from ..params import Params
from ..state import Tissue, minimal_image, wrap_positions
from .neighbour_lists import NeighbourLists, _rebuild, update_neighbour_lists
from .periodic import image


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


@njit(cache=True)
def _link_error(Y, theta, links, ell, L, c):
    """Psi_c = Y_k + ell_km omega_k - Y_m - ell_mk omega_m of link c (minimal image), as (x, y)."""
    k = links[c, 0]
    m = links[c, 1]
    return _link_error_at(Y, links, ell, L, c, math.cos(theta[k]), math.sin(theta[k]), math.cos(theta[m]),
                          math.sin(theta[m]))


@njit(cache=True)
def _link_error_at(Y, links, ell, L, c, ckx, cky, cmx, cmy):
    """:func:`_link_error` with omega_k = (ckx, cky) and omega_m = (cmx, cmy) given."""
    k = links[c, 0]
    m = links[c, 1]
    dx = image(Y[k, 0] - Y[m, 0], L)
    dy = image(Y[k, 1] - Y[m, 1], L)
    px = dx + ell[c, 0] * ckx - ell[c, 1] * cmx
    py = dy + ell[c, 0] * cky - ell[c, 1] * cmy
    return px, py


@njit(cache=True)
def _link_errors_max(Y, theta, links, ell, L):
    worst = 0.0
    for p in range(links.shape[0]):
        px, py = _link_error(Y, theta, links, ell, L, p)
        e = math.sqrt(px * px + py * py)
        if e > worst:
            worst = e
    return worst


@njit(cache=True)
def _project_links_gs(Y, theta, links, ell, L, w_th, tol, max_sweeps, starts, trigger=0.0):
    """Nonlinear Gauss-Seidel (SHAKE) on Psi_km = 0, cluster by cluster (links grouped by the
    connected components of the link graph, ``starts`` from :func:`_link_clusters`). With
    q = (Y_k, theta_k, Y_m, theta_m), J = dPsi/dq = [I, ell_km omega_k_perp, -I, -ell_mk omega_m_perp]
    and mobility weights M = diag(1, 1, w_th, 1, 1, w_th), each link in turn is corrected by
    dq = -M J^T (J M J^T)^-1 Psi; a cluster is swept until its max |Psi| <= tol (at most
    max_sweeps times); a cluster whose max |Psi| is at most ``trigger`` is left as it is. Returns
    (total sweeps, max |Psi|)."""
    total = 0
    worst_all = 0.0
    tol2 = tol * tol
    trig2 = trigger * trigger
    for q in range(starts.shape[0] - 1):
        a0 = starts[q]
        e0 = starts[q + 1]
        sweeps = 0
        while True:
            worst = 0.0
            for c in range(a0, e0):
                px, py = _link_error(Y, theta, links, ell, L, c)
                worst = max(worst, px * px + py * py)
            if worst <= tol2 or sweeps >= max_sweeps or (sweeps == 0 and worst <= trig2):
                break
            sweeps += 1
            for c in range(a0, e0):
                k = links[c, 0]
                m = links[c, 1]
                a = ell[c, 0]
                b = ell[c, 1]
                px, py = _link_error(Y, theta, links, ell, L, c)
                if px == 0.0 and py == 0.0:
                    continue
                pkx, pky = -math.sin(theta[k]), math.cos(theta[k])
                pmx, pmy = -math.sin(theta[m]), math.cos(theta[m])
                # A = J M J^T = 2 I + w (a^2 pk pk^T + b^2 pm pm^T)
                a2 = w_th * a * a
                b2 = w_th * b * b
                A11 = 2.0 + a2 * pkx * pkx + b2 * pmx * pmx
                A12 = a2 * pkx * pky + b2 * pmx * pmy
                A22 = 2.0 + a2 * pky * pky + b2 * pmy * pmy
                det = A11 * A22 - A12 * A12
                lx = (A22 * px - A12 * py) / det
                ly = (A11 * py - A12 * px) / det
                Y[k, 0] -= lx
                Y[k, 1] -= ly
                Y[m, 0] += lx
                Y[m, 1] += ly
                theta[k] -= w_th * a * (pkx * lx + pky * ly)
                theta[m] += w_th * b * (pmx * lx + pmy * ly)
        total += sweeps
        worst_all = max(worst_all, worst)
    return total, math.sqrt(worst_all)


#: "no directions at hand" for the ox, oy arguments of :func:`_links_prepare`
NO_DIRS = np.zeros(0)


@njit(cache=True)
def _links_residual_dirs(Y, ox, oy, links, ell, L, psi):
    """:func:`_links_residual` from the fibres' directions ox, oy = cos theta, sin theta (the same
    numbers as :func:`_link_error`'s; 2026-12-17)."""
    worst = 0.0
    for c in range(links.shape[0]):
        k = links[c, 0]
        m = links[c, 1]
        px, py = _link_error_at(Y, links, ell, L, c, ox[k], oy[k], ox[m], oy[m])
        e = _store_link_error(psi, c, px, py)
        if e > worst:
            worst = e
    return worst


@njit(cache=True)
def _store_link_error(psi, c, px, py):
    """psi[c] = (px, py); returns |Psi_c|."""
    psi[c, 0] = px
    psi[c, 1] = py
    return math.sqrt(px * px + py * py)


@njit(cache=True)
def _links_residual(Y, theta, links, ell, L, psi):
    """psi[c] = Psi_c (minimal image); returns max_c |Psi_c|."""
    worst = 0.0
    for c in range(links.shape[0]):
        px, py = _link_error(Y, theta, links, ell, L, c)
        e = _store_link_error(psi, c, px, py)
        if e > worst:
            worst = e
    return worst


@njit(cache=True)
def _links_geometry(theta, links, ell, w_th, pk, pm, P):
    """Perpendiculars omega_perp of both fibres of each link, and the inverse 2x2 diagonal
    blocks P_c = (J M J^T)_cc^-1 (block-Jacobi preconditioner), stored as (P11, P12, P22)."""
    for c in range(links.shape[0]):
        k = links[c, 0]
        m = links[c, 1]
        pk[c, 0] = -math.sin(theta[k])
        pk[c, 1] = math.cos(theta[k])
        pm[c, 0] = -math.sin(theta[m])
        pm[c, 1] = math.cos(theta[m])
    _links_blocks(links, ell, w_th, pk, pm, P)


@njit(cache=True)
def _links_geometry_dirs(ox, oy, links, ell, w_th, pk, pm, P):
    """:func:`_links_geometry` from the fibres' directions ox, oy = cos theta, sin theta (the same
    numbers; 2026-12-17)."""
    for c in range(links.shape[0]):
        k = links[c, 0]
        m = links[c, 1]
        pk[c, 0] = -oy[k]
        pk[c, 1] = ox[k]
        pm[c, 0] = -oy[m]
        pm[c, 1] = ox[m]
    _links_blocks(links, ell, w_th, pk, pm, P)


@njit(cache=True)
def _links_blocks(links, ell, w_th, pk, pm, P):
    """The block-Jacobi P_c of :func:`_links_geometry` from the perpendiculars pk, pm."""
    for c in range(links.shape[0]):
        a2 = w_th * ell[c, 0] * ell[c, 0]
        b2 = w_th * ell[c, 1] * ell[c, 1]
        A11 = 2.0 + a2 * pk[c, 0] * pk[c, 0] + b2 * pm[c, 0] * pm[c, 0]
        A12 = a2 * pk[c, 0] * pk[c, 1] + b2 * pm[c, 0] * pm[c, 1]
        A22 = 2.0 + a2 * pk[c, 1] * pk[c, 1] + b2 * pm[c, 1] * pm[c, 1]
        det = A11 * A22 - A12 * A12
        P[c, 0] = A22 / det
        P[c, 1] = -A12 / det
        P[c, 2] = A11 / det


@njit(cache=True)
def _link_clusters(links, m):
    """Connected components of the link graph (union-find over the m fibres). Returns (order,
    starts): the links of cluster c are order[starts[c]:starts[c+1]], clusters ordered by their
    smallest fibre index, links kept in input order inside a cluster."""
    parent = np.arange(m)
    for c in range(links.shape[0]):
        a = links[c, 0]
        b = links[c, 1]
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a != b:
            if a < b:
                parent[b] = a
            else:
                parent[a] = b
    nl = links.shape[0]
    root = np.empty(nl, np.int64)
    for c in range(nl):
        a = links[c, 0]
        while parent[a] != a:
            a = parent[a]
        root[c] = a
    order = np.argsort(root, kind="mergesort")
    starts = [0]
    for i in range(1, nl):
        if root[order[i]] != root[order[i - 1]]:
            starts.append(i)
    starts.append(nl)
    return order, np.array(starts, np.int64)


@njit(cache=True)
def _links_JT(links, ell, pk, pm, lam, vY, vth, a, e):
    """(vY, vth) = J^T lam for the links a..e-1 (one cluster): only their fibres are written."""
    for c in range(a, e):
        k = links[c, 0]
        m = links[c, 1]
        vY[k, 0] = 0.0
        vY[k, 1] = 0.0
        vth[k] = 0.0
        vY[m, 0] = 0.0
        vY[m, 1] = 0.0
        vth[m] = 0.0
    for c in range(a, e):
        k = links[c, 0]
        m = links[c, 1]
        lx = lam[c, 0]
        ly = lam[c, 1]
        vY[k, 0] += lx
        vY[k, 1] += ly
        vY[m, 0] -= lx
        vY[m, 1] -= ly
        vth[k] += ell[c, 0] * (pk[c, 0] * lx + pk[c, 1] * ly)
        vth[m] -= ell[c, 1] * (pm[c, 0] * lx + pm[c, 1] * ly)


@njit(cache=True)
def _links_JM(links, ell, pk, pm, w_th, vY, vth, out, a, e):
    """out = J M v for v = (vY, vth), links a..e-1: the rate of change of Psi along M v."""
    for c in range(a, e):
        k = links[c, 0]
        m = links[c, 1]
        tk = w_th * vth[k] * ell[c, 0]
        tm = w_th * vth[m] * ell[c, 1]
        out[c, 0] = vY[k, 0] - vY[m, 0] + tk * pk[c, 0] - tm * pm[c, 0]
        out[c, 1] = vY[k, 1] - vY[m, 1] + tk * pk[c, 1] - tm * pm[c, 1]


@njit(cache=True)
def _links_pcg(links, ell, pk, pm, P, w_th, b, lam, tol, max_cg, vY, vth, r, z, d, Ad, a, e, eps):
    """Block-Jacobi preconditioned conjugate gradients for (J M J^T + eps I) lam = b restricted
    to the links a..e-1 of one cluster, from the initial guess in lam, until
    max_c |residual_c| <= tol. r, z, d, Ad are work arrays. Returns the number of iterations."""
    tol2 = tol * tol
    _links_JT(links, ell, pk, pm, lam, vY, vth, a, e)
    _links_JM(links, ell, pk, pm, w_th, vY, vth, Ad, a, e)
    for c in range(a, e):
        Ad[c, 0] += eps * lam[c, 0]
        Ad[c, 1] += eps * lam[c, 1]
    rr = 0.0
    rmax = 0.0
    for c in range(a, e):
        r0 = b[c, 0] - Ad[c, 0]
        r1 = b[c, 1] - Ad[c, 1]
        r[c, 0] = r0
        r[c, 1] = r1
        z0 = P[c, 0] * r0 + P[c, 1] * r1
        z1 = P[c, 1] * r0 + P[c, 2] * r1
        z[c, 0] = z0
        z[c, 1] = z1
        d[c, 0] = z0
        d[c, 1] = z1
        rr += r0 * z0 + r1 * z1
        rmax = max(rmax, r0 * r0 + r1 * r1)
    it = 0
    while it < max_cg and rmax > tol2 and rr > 0.0:
        it += 1
        _links_JT(links, ell, pk, pm, d, vY, vth, a, e)
        _links_JM(links, ell, pk, pm, w_th, vY, vth, Ad, a, e)
        for c in range(a, e):
            Ad[c, 0] += eps * d[c, 0]
            Ad[c, 1] += eps * d[c, 1]
        dAd = 0.0
        for c in range(a, e):
            dAd += d[c, 0] * Ad[c, 0] + d[c, 1] * Ad[c, 1]
        if dAd <= 0.0:
            break
        alpha = rr / dAd
        rr_new = 0.0
        rmax = 0.0
        for c in range(a, e):
            lam[c, 0] += alpha * d[c, 0]
            lam[c, 1] += alpha * d[c, 1]
            r0 = r[c, 0] - alpha * Ad[c, 0]
            r1 = r[c, 1] - alpha * Ad[c, 1]
            r[c, 0] = r0
            r[c, 1] = r1
            z0 = P[c, 0] * r0 + P[c, 1] * r1
            z1 = P[c, 1] * r0 + P[c, 2] * r1
            z[c, 0] = z0
            z[c, 1] = z1
            rr_new += r0 * z0 + r1 * z1
            rmax = max(rmax, r0 * r0 + r1 * r1)
        beta = rr_new / rr
        rr = rr_new
        for c in range(a, e):
            d[c, 0] = z[c, 0] + beta * d[c, 0]
            d[c, 1] = z[c, 1] + beta * d[c, 1]
    return it


#: link clusters of at most this many links get their multipliers by a dense factorisation
#: (:func:`_links_factor`) in the stationarity residual and in the "lbfgs" minimiser, larger ones by
#: CG. Numerics only; the largest cluster of the paper-size states measured has 30 links.
DIRECT_MAX_LINKS = 64

#: the per-cluster Newton projection of the lbfgs method stops when an iteration lowers sum |Psi|^2
#: by less than this fraction (the floor of an inconsistent linkage; :func:`_project_links_newton`)
NEWTON_STALL_RTOL = 1e-3


@njit(cache=True)
def _links_factor(links, ell, pk, pm, w_th, a, e, N, Lc, keep, tau=1e-14):
    """Dense Cholesky factor Lc (and pivot flags keep) of J M J^T (2 n_links square) for the links
    a..e-1 of one cluster, for :func:`_links_chol_solve`: (J M J^T) lam = b. Pivots below ``tau``
    (1e-14) of the largest diagonal entry are dropped (their lam component set to 0: a redundant link loop,
    where the system is singular but consistent).
    Accurate to rounding (~ eps cond(J M J^T)) also on nearly singular linkages, where CG on the
    normal equations stops with a large error in J^T lam. The 2 x 2 block of links c, c' is
    sum over their shared fibres f of s_c s_c' (I + w_th l_cf l_c'f p_f p_f^T) (s = +1 on the
    first fibre of a link, -1 on the second; p_f = omega_perp(theta_f)). N is a work array, Lc
    and keep (2 n_links rows) receive the factor."""
    n = 2 * (e - a)
    for ci in range(a, e):
        ii = 2 * (ci - a)
        for cj in range(ci, e):
            jj = 2 * (cj - a)
            b11 = 0.0
            b12 = 0.0
            b21 = 0.0
            b22 = 0.0
            for u in range(2):
                fi = links[ci, u]
                si = 1.0 if u == 0 else -1.0
                li = ell[ci, u]
                for v in range(2):
                    if links[cj, v] != fi:
                        continue
                    sj = 1.0 if v == 0 else -1.0
                    lj = ell[cj, v]
                    px = pk[ci, 0] if u == 0 else pm[ci, 0]
                    py = pk[ci, 1] if u == 0 else pm[ci, 1]
                    f = si * sj
                    t = f * w_th * li * lj
                    b11 += f + t * px * px
                    b12 += t * px * py
                    b21 += t * py * px
                    b22 += f + t * py * py
            N[ii, jj] = b11
            N[ii, jj + 1] = b12
            N[ii + 1, jj] = b21
            N[ii + 1, jj + 1] = b22
            N[jj, ii] = b11
            N[jj + 1, ii] = b12
            N[jj, ii + 1] = b21
            N[jj + 1, ii + 1] = b22
    dmax = 0.0
    for i in range(n):
        dmax = max(dmax, N[i, i])
    for j in range(n):
        keep[j] = True
        dj = N[j, j]
        for q in range(j):
            dj -= Lc[j, q] * Lc[j, q]
        if dj <= tau * dmax:
            keep[j] = False
            for i in range(j, n):
                Lc[i, j] = 0.0
            continue
        Lc[j, j] = math.sqrt(dj)
        for i in range(j + 1, n):
            acc = N[i, j]
            for q in range(j):
                acc -= Lc[i, q] * Lc[j, q]
            Lc[i, j] = acc / Lc[j, j]


@njit(cache=True)
def _links_chol_solve(b, lam, a, e, Lc, keep, y, x):
    """lam[a:e] from b[a:e] with the factor of :func:`_links_factor` (y, x work arrays)."""
    n = 2 * (e - a)
    for i in range(n):
        y[i] = 0.0
        if not keep[i]:
            continue
        acc = b[a + i // 2, i % 2]
        for q in range(i):
            acc -= Lc[i, q] * y[q]
        y[i] = acc / Lc[i, i]
    for i in range(n - 1, -1, -1):
        x[i] = 0.0
        if not keep[i]:
            continue
        acc = y[i]
        for q in range(i + 1, n):
            acc -= Lc[q, i] * x[q]
        x[i] = acc / Lc[i, i]
    for c in range(a, e):
        lam[c, 0] = x[2 * (c - a)]
        lam[c, 1] = x[2 * (c - a) + 1]


@njit(cache=True)
def _links_solve(links, ell, pk, pm, P, w_th, b, lam, tol, max_cg, starts, vY, vth, eps):
    """(J M J^T) lam = b cluster by cluster (the matrix is block diagonal over the connected
    components of the link graph, so every cluster converges at its own pace and the cost
    stays linear in the number of links). Returns the total number of CG iterations."""
    nl = links.shape[0]
    r = np.empty((nl, 2))
    z = np.empty((nl, 2))
    d = np.empty((nl, 2))
    Ad = np.empty((nl, 2))
    it = 0
    for q in range(starts.shape[0] - 1):
        it += _links_pcg(links, ell, pk, pm, P, w_th, b, lam, tol, max_cg, vY, vth, r, z, d, Ad,
                         starts[q], starts[q + 1], eps)
    return it


@njit(cache=True)
def _links_update(links, ell, pk, pm, lam, vY, vth, Y, theta, w_th, sign):
    """(Y, theta) += sign * M J^T lam, cluster-independent (all links at once)."""
    nl = links.shape[0]
    _links_JT(links, ell, pk, pm, lam, vY, vth, 0, nl)
    for c in range(nl):
        for k in (links[c, 0], links[c, 1]):
            if vth[k] != 0.0 or vY[k, 0] != 0.0 or vY[k, 1] != 0.0:
                Y[k, 0] += sign * vY[k, 0]
                Y[k, 1] += sign * vY[k, 1]
                theta[k] += sign * w_th * vth[k]
                vY[k, 0] = 0.0
                vY[k, 1] = 0.0
                vth[k] = 0.0


@njit(cache=True)
def _links_offset_residual(Y, theta, links, ell, L, psi_ref, r):
    """r[c] = Psi_c - psi_ref[c]; returns (max_c |r_c|, sum_c |r_c|^2)."""
    worst = 0.0
    ss = 0.0
    for c in range(links.shape[0]):
        px, py = _link_error(Y, theta, links, ell, L, c)
        rx = px - psi_ref[c, 0]
        ry = py - psi_ref[c, 1]
        r[c, 0] = rx
        r[c, 1] = ry
        e = rx * rx + ry * ry
        ss += e
        if e > worst:
            worst = e
    return math.sqrt(worst), ss


@njit(cache=True)
def _links_newton(Y, theta, links, ell, L, w_th, psi_ref, tol, max_newton, max_cg, starts, stall_rtol, settle_tol):
    """Damped Gauss-Newton projection onto Psi = psi_ref (per link) in the metric M^-1,
    M = diag(1, 1, w_th) per fibre: dq = -M J^T lam with (J M J^T + eps I) lam = Psi - psi_ref
    (cluster-wise PCG to tol/10, eps = 1e-9 for the singular systems of redundant link loops), and
    the step halved until sum |Psi - psi_ref|^2 decreases; repeated until max |Psi - psi_ref| <= tol.
    The loop of :func:`_project_links_newton` (psi_ref = 0, where r = Psi - 0 is Psi bit for bit)
    and of :func:`_hold_links_newton`; stall_rtol and settle_tol as described there.
    Returns (newton iterations, cg iterations, final max |Psi - psi_ref|)."""
    nl = links.shape[0]
    m = Y.shape[0]
    r = np.empty((nl, 2))
    worst, f0 = _links_offset_residual(Y, theta, links, ell, L, psi_ref, r)
    pk = np.empty((nl, 2))
    pm = np.empty((nl, 2))
    P = np.empty((nl, 3))
    lam = np.empty((nl, 2))
    vY = np.zeros((m, 2))
    vth = np.zeros(m)
    rt = np.empty((nl, 2))
    Y0 = Y.copy()
    th0 = theta.copy()
    newton = 0
    cg = 0
    while worst > tol and newton < max_newton:
        newton += 1
        _links_geometry(theta, links, ell, w_th, pk, pm, P)
        lam[:, :] = 0.0
        cg += _links_solve(links, ell, pk, pm, P, w_th, r, lam, 0.1 * tol, max_cg, starts, vY, vth, 1e-9)
        Y0[:, :] = Y
        th0[:] = theta
        alpha = 1.0
        ok = False
        for _ in range(30):
            _links_update(links, ell, pk, pm, lam, vY, vth, Y, theta, w_th, -alpha)
            w1, f1 = _links_offset_residual(Y, theta, links, ell, L, psi_ref, rt)
            if f1 < f0:
                ok = True
                break
            Y[:, :] = Y0
            theta[:] = th0
            alpha *= 0.5
        if not ok:
            break  # no decrease along the Newton direction: give up (the caller checks the error)
        worst = w1
        r[:, :] = rt
        if stall_rtol > 0.0 and f1 > (1.0 - stall_rtol) * f0:
            break  # at the floor of an inconsistent linkage (the caller checks the error)
        if settle_tol > 0.0 and worst <= settle_tol and f1 > 0.5 * f0:
            break  # below settle_tol and no longer converging fast: creeping along a floor
        f0 = f1
    return newton, cg, worst


@njit(cache=True)
def _project_links_newton(Y, theta, links, ell, L, w_th, tol, max_newton, max_cg, starts, stall_rtol=0.0,
                          settle_tol=0.0):
    """Damped Gauss-Newton projection onto Psi = 0 (:func:`_links_newton` with psi_ref = 0). Links
    must be grouped by cluster (``starts`` from :func:`_link_clusters`). With stall_rtol > 0 it
    also stops when an iteration lowers sum |Psi|^2 by less than that fraction: an inconsistent
    linkage (a loop whose attachment points admit no exact solution) has a least-squares floor
    above tol, which Gauss-Newton reaches in a few iterations and then creeps along for all
    max_newton of them. With settle_tol > 0 it stops as well once max |Psi| <= settle_tol and an
    iteration lowers sum |Psi|^2 by less than half: near a regular solution Gauss-Newton converges
    quadratically; on a nearly inconsistent loop whose floor lies between settle_tol and tol it
    creeps (a captured flattened loop: 200 iterations, fibres moved by 0.9 L_f and W raised by 25,
    where the first iteration had reached 4e-5 with a move of 0.014; solver_newton_settle).
    Returns (newton iterations, cg iterations, final max |Psi|)."""
    return _links_newton(Y, theta, links, ell, L, w_th, np.zeros((links.shape[0], 2)), tol, max_newton, max_cg,
                         starts, stall_rtol, settle_tol)


@njit(cache=True)
def _hold_links_newton(Y, theta, links, ell, L, w_th, psi_ref, tol, max_newton, max_cg, starts):
    """Damped Gauss-Newton projection onto Psi = psi_ref (per link; :func:`_links_newton`). With
    psi_ref the link errors of a configuration, the set Psi = psi_ref passes through it and has the
    same tangent space as Psi = 0 there: a solution exists next to any nearby trial (on a nearly
    inconsistent loop, Psi = 0 has none, only a least-squares floor), and the projection of a trial
    step of length h moves the fibres by O(h^2) (solver_hold_stalled_clusters). Returns (newton
    iterations, cg iterations, final max |Psi - psi_ref|)."""
    return _links_newton(Y, theta, links, ell, L, w_th, psi_ref, tol, max_newton, max_cg, starts, 0.0, 0.0)


def hold_links_newton_reference(Y, theta, pairs, ell, L, w_th, psi_ref, tol, max_newton):
    """Dense twin of :func:`_hold_links_newton`: :func:`project_links_newton_reference` onto
    Psi = psi_ref. Returns (Y, theta, iterations, final max |Psi - psi_ref|)."""
    return project_links_newton_reference(Y, theta, pairs, ell, L, w_th, tol, max_newton, psi_ref=psi_ref)


@njit(cache=True)
def _links_prepare(theta, links, ell, w_th, starts, max_direct, ox, oy):
    """What the tangent projections at one configuration theta share: the link geometry (pk, pm,
    the block-Jacobi P of :func:`_links_geometry`) and the Cholesky factors of J M J^T of every
    cluster of 2..max_direct links (:func:`_links_factor`; flat buffers F, K with offsets fo, ko;
    fo = -2 marks a single link, solved in closed form when max_direct >= 1, and -1 a cluster left to
    PCG). ox, oy: cos theta, sin theta, or empty arrays (then computed here). Returns (pk, pm, P, F,
    fo, K, ko)."""
    nl = links.shape[0]
    pk = np.empty((nl, 2))
    pm = np.empty((nl, 2))
    P = np.empty((nl, 3))
    if ox.shape[0] == theta.shape[0]:
        _links_geometry_dirs(ox, oy, links, ell, w_th, pk, pm, P)
    else:
        _links_geometry(theta, links, ell, w_th, pk, pm, P)
    nq = starts.shape[0] - 1
    fo = np.full(nq, -1, np.int64)
    ko = np.full(nq, -1, np.int64)
    tot_f = 0
    tot_k = 0
    lmax = 0
    for q in range(nq):
        sz = starts[q + 1] - starts[q]
        if sz == 1 and max_direct >= 1:
            fo[q] = -2  # one link: the 2 x 2 block is the whole matrix, P its inverse
        elif 1 < sz <= max_direct:
            fo[q] = tot_f
            ko[q] = tot_k
            tot_f += 4 * sz * sz
            tot_k += 2 * sz
            lmax = max(lmax, sz)
    F = np.zeros(tot_f)
    K = np.ones(tot_k, np.bool_)
    N = np.empty((2 * lmax, 2 * lmax))
    for q in range(nq):
        if fo[q] >= 0:
            n = 2 * (starts[q + 1] - starts[q])
            _links_factor(links, ell, pk, pm, w_th, starts[q], starts[q + 1], N,
                          F[fo[q]:fo[q] + n * n].reshape((n, n)), K[ko[q]:ko[q] + n])
    return pk, pm, P, F, fo, K, ko


@njit(cache=True)
def _cluster_norm2(links, gY, gth, w_th, a, e, stamp, q):
    """|g_q|_M^2 over the fibres of the links a..e-1 of cluster q (each fibre once: marked in
    ``stamp`` with q)."""
    g2 = 0.0
    for c in range(a, e):
        for u in range(2):
            k = links[c, u]
            if stamp[k] != q:
                stamp[k] = q
                g2 += gY[k, 0] * gY[k, 0] + gY[k, 1] * gY[k, 1] + w_th * gth[k] * gth[k]
    return g2


@njit(cache=True)
def _projection_removes_within(b, mu, a, e, g2):
    """The test of solver_projection_guard for the links a..e-1 of one cluster: an exact projection
    g_T = g - J^T mu, (J M J^T) mu = b = J M g, removes |g|_M^2 - |g_T|_M^2 = mu.b, which lies in
    [0, g2], g2 = |g_q|_M^2 on the cluster's fibres (:func:`_cluster_norm2`). True when
    -1e-9 g2 <= mu.b <= (1 + 1e-9) g2."""
    mb = 0.0
    for c in range(a, e):
        mb += mu[c, 0] * b[c, 0] + mu[c, 1] * b[c, 1]
    return -1e-9 * g2 <= mb <= (1.0 + 1e-9) * g2


@njit(cache=True)
def _tangent_links_prepared(links, ell, w_th, gY, gth, mu, rtol, max_cg, starts, pk, pm, P, F, fo, K, ko,
                            guard=False):
    """:func:`_tangent_links` with the geometry and factors of :func:`_links_prepare` (single links
    in closed form, factored clusters by their Cholesky factor, the others by PCG).

    ``guard`` (solver_projection_guard): a factored cluster whose solve fails
    :func:`_projection_removes_within` (impossible for an exact projection; it happens where the
    Cholesky factor kept a pivot at round-off level, on a cluster with nearly dependent links) is
    factored again with pivot thresholds 1e-12, 1e-10, ... (up to 1e-6) and solved again."""
    nl = links.shape[0]
    m = gY.shape[0]
    b = np.empty((nl, 2))
    _links_JM(links, ell, pk, pm, w_th, gY, gth, b, 0, nl)
    bmax = 0.0
    for c in range(nl):
        bmax = max(bmax, math.sqrt(b[c, 0] * b[c, 0] + b[c, 1] * b[c, 1]))
    vY = np.zeros((m, 2))
    vth = np.zeros(m)
    r = np.empty((nl, 2))
    z = np.empty((nl, 2))
    d = np.empty((nl, 2))
    Ad = np.empty((nl, 2))
    nmax = 0
    for q in range(starts.shape[0] - 1):
        nmax = max(nmax, 2 * (starts[q + 1] - starts[q]))
    y = np.empty(nmax)
    x = np.empty(nmax)
    stamp = np.full(m if guard else 0, -1, np.int64)  # fibre marks of _cluster_norm2 (guard only)
    it = 0
    for q in range(starts.shape[0] - 1):
        a0 = starts[q]
        e0 = starts[q + 1]
        if fo[q] == -2:  # one link: the 2 x 2 block is the whole matrix, P its inverse
            mu[a0, 0] = P[a0, 0] * b[a0, 0] + P[a0, 1] * b[a0, 1]
            mu[a0, 1] = P[a0, 1] * b[a0, 0] + P[a0, 2] * b[a0, 1]
        elif fo[q] >= 0:
            n = 2 * (e0 - a0)
            _links_chol_solve(b, mu, a0, e0, F[fo[q]:fo[q] + n * n].reshape((n, n)), K[ko[q]:ko[q] + n], y, x)
            tau = 1e-14
            g2 = _cluster_norm2(links, gY, gth, w_th, a0, e0, stamp, q) if guard else 0.0
            while guard and tau < 1e-6 and not _projection_removes_within(b, mu, a0, e0, g2):
                tau *= 100.0
                Nq = np.empty((n, n))
                Lq = np.zeros((n, n))
                Kq = np.ones(n, np.bool_)
                _links_factor(links, ell, pk, pm, w_th, a0, e0, Nq, Lq, Kq, tau)
                _links_chol_solve(b, mu, a0, e0, Lq, Kq, y, x)
        else:
            it += _links_pcg(links, ell, pk, pm, P, w_th, b, mu, rtol * bmax, max_cg, vY, vth, r, z, d, Ad,
                             a0, e0, 0.0)
    _links_JT(links, ell, pk, pm, mu, vY, vth, 0, nl)
    for c in range(nl):
        for k in (links[c, 0], links[c, 1]):
            if vth[k] != 0.0 or vY[k, 0] != 0.0 or vY[k, 1] != 0.0:
                gY[k, 0] -= vY[k, 0]
                gY[k, 1] -= vY[k, 1]
                gth[k] -= vth[k]
                vY[k, 0] = 0.0
                vY[k, 1] = 0.0
                vth[k] = 0.0
    return it


@njit(cache=True)
def _tangent_links(theta, links, ell, w_th, gY, gth, mu, rtol, max_cg, starts, max_direct=0, guard=False):
    """Project the gradient onto the tangent space of the link constraints (in place):
    g <- g - J^T mu with (J M J^T) mu = J M g, so that the step -M g satisfies J (M g) = 0 up to
    the CG residual (<= rtol max_c |(J M g)_c|). mu (the link multipliers) is the initial guess
    and is returned updated. Links grouped by cluster. With max_direct > 0 the clusters of at most
    that many links are solved exactly (:func:`_links_prepare`); with 0, all by PCG. Returns the
    number of CG iterations. ``guard``: see :func:`_tangent_links_prepared`."""
    pk, pm, P, F, fo, K, ko = _links_prepare(theta, links, ell, w_th, starts, max_direct, NO_DIRS, NO_DIRS)
    return _tangent_links_prepared(links, ell, w_th, gY, gth, mu, rtol, max_cg, starts, pk, pm, P, F, fo, K, ko,
                                   guard)


# ---- NumPy / Python twins of the constraint kernels (slow, obvious; compared in the tests)
def link_clusters_reference(pairs: np.ndarray, n_fibers: int) -> np.ndarray:
    """Cluster label of every link (connected components of the link graph, scipy), twin of
    :func:`_link_clusters`: two links share a label iff they are connected."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    A = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n_fibers, n_fibers))
    _, lab = connected_components(A, directed=False)
    return lab[pairs[:, 0]] if len(pairs) else np.zeros(0, np.int64)


def tangent_projection_reference(theta, pairs, ell, w_th, gY, gth):
    """Dense twin of :func:`_tangent_links`: g_T = g - J^T mu with mu the minimum-norm
    least-squares solution of M^(1/2) J^T mu = M^(1/2) g (SVD, so also exact on nearly singular
    linkages), J = dPsi/d(Y, theta)."""
    m, nl = len(theta), len(pairs)
    J = np.zeros((2 * nl, 3 * m))
    for c, (k, f) in enumerate(pairs):
        for row in range(2):
            J[2 * c + row, 2 * k + row] = 1.0
            J[2 * c + row, 2 * f + row] = -1.0
        J[2 * c:2 * c + 2, 2 * m + k] = ell[c, 0] * np.array([-np.sin(theta[k]), np.cos(theta[k])])
        J[2 * c:2 * c + 2, 2 * m + f] = -ell[c, 1] * np.array([-np.sin(theta[f]), np.cos(theta[f])])
    Mw = np.concatenate([np.ones(2 * m), np.full(m, w_th)])
    g = np.concatenate([np.asarray(gY, float).ravel(), np.asarray(gth, float)])
    sq = np.sqrt(Mw)
    mu = np.linalg.lstsq(sq[:, None] * J.T, sq * g, rcond=1e-12)[0]
    gT = g - J.T @ mu
    return gT[:2 * m].reshape(m, 2), gT[2 * m:], mu.reshape(nl, 2)


def links_residual_reference(Y, theta, pairs, ell, L):
    """NumPy twin of :func:`_links_residual` / :func:`_links_offset_residual`: Psi_c = Y_k - Y_m (minimal image)
    + ell_km omega_k - ell_mk omega_m for every link c = (k, m). Returns Psi (nl, 2)."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    k, f = pairs[:, 0], pairs[:, 1]
    om = np.stack([np.cos(theta), np.sin(theta)], -1)
    return minimal_image(Y[k] - Y[f], L) + ell[:, :1] * om[k] - ell[:, 1:] * om[f]


def links_jacobian_reference(theta, pairs, ell, m):
    """Dense J = dPsi/d(Y, theta) (2 nl x 3 m, columns: Y flattened, then theta)."""
    nl = len(pairs)
    J = np.zeros((2 * nl, 3 * m))
    for c, (k, f) in enumerate(pairs):
        for row in range(2):
            J[2 * c + row, 2 * k + row] += 1.0
            J[2 * c + row, 2 * f + row] -= 1.0
        J[2 * c:2 * c + 2, 2 * m + k] += ell[c, 0] * np.array([-np.sin(theta[k]), np.cos(theta[k])])
        J[2 * c:2 * c + 2, 2 * m + f] -= ell[c, 1] * np.array([-np.sin(theta[f]), np.cos(theta[f])])
    return J


def project_links_newton_reference(Y, theta, pairs, ell, L, w_th, tol, max_newton, stall_rtol=0.0, settle_tol=0.0,
                                   psi_ref=None):
    """Dense twin of :func:`_project_links_newton`: dq = -M J^T lam, (J M J^T + 1e-9 I) lam = Psi
    solved directly, step halved (at most 30 times) until sum |Psi|^2 decreases, repeated until
    max |Psi| <= tol or max_newton iterations, or an iteration lowers sum |Psi|^2 by less than
    the fraction stall_rtol, or by less than half with max |Psi| <= settle_tol. With ``psi_ref``
    ((n_links, 2)), onto Psi = psi_ref instead (Psi - psi_ref in place of Psi throughout).
    Returns (Y, theta, iterations, max |Psi - psi_ref|)."""
    Y = np.array(Y, float)
    theta = np.array(theta, float)
    m = len(theta)
    Mw = np.concatenate([np.ones(2 * m), np.full(m, w_th)])
    ref = 0.0 if psi_ref is None else np.asarray(psi_ref, float).reshape(-1, 2)
    psi = links_residual_reference(Y, theta, pairs, ell, L) - ref
    it = 0
    while np.hypot(psi[:, 0], psi[:, 1]).max(initial=0.0) > tol and it < max_newton:
        it += 1
        J = links_jacobian_reference(theta, pairs, ell, m)
        A = J @ (Mw[:, None] * J.T) + 1e-9 * np.eye(len(J))
        dq = -Mw * (J.T @ np.linalg.solve(A, psi.ravel()))
        f0 = float(np.sum(psi**2))
        alpha = 1.0
        for _ in range(30):
            Yt = Y + alpha * dq[:2 * m].reshape(m, 2)
            tht = theta + alpha * dq[2 * m:]
            pt = links_residual_reference(Yt, tht, pairs, ell, L) - ref
            if float(np.sum(pt**2)) < f0:
                Y, theta, psi = Yt, tht, pt
                break
            alpha *= 0.5
        else:
            break
        f1 = float(np.sum(psi**2))
        if stall_rtol > 0.0 and f1 > (1.0 - stall_rtol) * f0:
            break
        if np.hypot(psi[:, 0], psi[:, 1]).max(initial=0.0) <= settle_tol and f1 > 0.5 * f0:
            break
    return Y, theta, it, float(np.hypot(psi[:, 0], psi[:, 1]).max(initial=0.0))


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


def project_links_gs_reference(Y, theta, pairs, ell, L, w_th, tol, max_sweeps):
    """Python twin of :func:`_project_links_gs` for links given in cluster order: each cluster is
    swept (each link corrected by dq = -M J^T (J M J^T)^-1 Psi, J and Psi re-evaluated link by link)
    until its max |Psi| <= tol. Returns (Y, theta)."""
    Y = np.array(Y, float)
    theta = np.array(theta, float)
    lab = link_clusters_reference(pairs, len(theta))

    def psi(c):
        k, f = pairs[c]
        return minimal_image(Y[k] - Y[f], L) + ell[c, 0] * np.array([np.cos(theta[k]), np.sin(theta[k])]) \
            - ell[c, 1] * np.array([np.cos(theta[f]), np.sin(theta[f])])

    c0 = 0
    while c0 < len(pairs):
        c1 = c0
        while c1 < len(pairs) and lab[c1] == lab[c0]:
            c1 += 1
        for _ in range(max_sweeps):
            if max(np.hypot(*psi(c)) for c in range(c0, c1)) <= tol:
                break
            for c in range(c0, c1):
                k, f = pairs[c]
                P = psi(c)
                pk = np.array([-np.sin(theta[k]), np.cos(theta[k])])
                pf = np.array([-np.sin(theta[f]), np.cos(theta[f])])
                J = np.zeros((2, 6))
                J[:, 0:2] = np.eye(2)
                J[:, 2] = ell[c, 0] * pk
                J[:, 3:5] = -np.eye(2)
                J[:, 5] = -ell[c, 1] * pf
                Mw = np.array([1, 1, w_th, 1, 1, w_th], float)
                dq = -(Mw[:, None] * J.T) @ np.linalg.solve(J @ (Mw[:, None] * J.T), P)
                Y[k] += dq[0:2]
                theta[k] += dq[2]
                Y[f] += dq[3:5]
                theta[f] += dq[5]
        c0 = c1
    return Y, theta


@njit(cache=True)
def _cluster_link_errors(Y, theta, links, ell, L, starts, out):
    """out[q] = max |Psi_c| over the links c of cluster q (links grouped as by _link_clusters)."""
    for q in range(starts.shape[0] - 1):
        w = 0.0
        for c in range(starts[q], starts[q + 1]):
            px, py = _link_error(Y, theta, links, ell, L, c)
            w = max(w, px * px + py * py)
        out[q] = math.sqrt(w)


@njit(cache=True)
def _clusters_above(Y, theta, links, ell, L, starts, tol):
    """The links of the clusters whose max |Psi| exceeds tol: (link indices, cluster starts, the
    clusters' indices q)."""
    err = np.empty(starts.shape[0] - 1)
    _cluster_link_errors(Y, theta, links, ell, L, starts, err)
    idx = np.empty(links.shape[0], np.int64)
    sub_starts = [0]
    ids = []
    n = 0
    for q in range(starts.shape[0] - 1):
        if err[q] > tol:
            for c in range(starts[q], starts[q + 1]):
                idx[n] = c
                n += 1
            sub_starts.append(n)
            ids.append(q)
    return idx[:n], np.array(sub_starts, np.int64), np.array(ids, np.int64)


def _cluster_links(starts, mask):
    """The links of the clusters q with mask[q] (links grouped by cluster): (link indices, cluster
    starts), as :func:`_clusters_above` returns them."""
    sizes = np.diff(starts)
    idx = np.flatnonzero(np.repeat(mask, sizes))
    return idx, np.concatenate(([0], np.cumsum(sizes[mask]))).astype(np.int64)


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
    tol_l = params.solver_projection_tol_factor * params.link_tol * params.L_f
    work = 0
    if le <= trigger:
        return work, le, False
    s, le = _project_links_gs(Y, theta, pairs, ell, L, w_th, tol_l, params.solver_gs_sweeps, starts, trigger)
    work += s
    if le > trigger:
        # Newton-PCG on the clusters that Gauss-Seidel left above the trigger, only them
        idx, sub_starts, ids = _clusters_above(Y, theta, pairs, ell, L, starts, trigger)
        pn, en = pairs[idx], ell[idx]
        nn, cg, worst = _project_links_newton(Y, theta, pn, en, L, w_th, tol_l, params.solver_projection_iter,
                                              params.solver_cg_max_iter, sub_starts, NEWTON_STALL_RTOL, settle_tol)
        work += nn + cg
        if stalled is not None and worst > settle_tol:
            err = np.empty(len(ids))
            _cluster_link_errors(Y, theta, pn, en, L, sub_starts, err)
            stalled[ids[err > settle_tol]] = True
        le = _link_errors_max(Y, theta, pairs, ell, L)
    return work, le, True


def _project(X, R, Y, theta, pairs, ell, L, params: Params, nl: NeighbourLists, starts, initial: bool = False,
             per_cluster: bool = False, psi=None, dirs=None, raised=None, psi_ref=None):
    """Project (in place) onto the constraints, to solver_projection_tol_factor times the
    tolerances: links by Gauss-Seidel sweeps, then Newton-PCG if the sweeps stall (redundant
    link loops); cells by Gauss-Seidel sweeps, rebuilding the lists when cells moved too far.
    The link projection runs when max |Psi| exceeds solver_projection_trigger * link_tol * L_f
    (with ``per_cluster``, on the clusters above that only; their Newton projection stops early below
    solver_newton_settle times the trigger once it converges slower than halving sum |Psi|^2,
    :func:`_project_links_newton`). ``raised`` (bool per cluster, with ``per_cluster``): the clusters
    held at their link errors ``psi_ref`` ((n_links, 2)), projected onto Psi = psi_ref at every trial
    (:func:`_hold_links_newton`); a cluster whose Newton projection ends above its settle level (a
    nearly inconsistent loop whose least-squares floor lies there) is marked in it, in place, and
    the caller sets its psi_ref (solver_hold_stalled_clusters, model version 10). With ``psi`` ((n_links, 2)), also
    psi[c] = Psi_c of the returned configuration (the link errors that decide whether to project
    are those values when no link is projected: one pass over the links instead of two); ``dirs``
    (cos theta, sin theta of the input) spare that pass its trigonometry.
    Returns (GS sweeps + Newton-CG iterations, max relative overlap, max |Psi| / L_f, whether a
    link projection ran: if not, Y and theta are unchanged)."""
    w_th = params.solver_theta_factor
    f = params.solver_projection_tol_factor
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
        settle = params.solver_newton_settle
        if not per_cluster:
            if le > trigger:
                s, le = _project_links_gs(Y, theta, pairs, ell, L, w_th, tol_l, params.solver_gs_sweeps, starts)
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
                                           params.solver_projection_iter, params.solver_cg_max_iter, sub)
            work += nn + cg
            moved = moved or nn > 0
            le = max(le, _link_errors_max(Y, theta, pg, eg, L))
        # Newton only when Gauss-Seidel stalls above the tolerance (or, for the start, the trigger):
        # on a nearly degenerate link loop it may move the fibres far
        if le > (params.solver_projection_trigger if initial else 1.0) * params.link_tol * params.L_f:
            nn, cg, le = _project_links_newton(Y, theta, pairs, ell, L, w_th, tol_l,
                                               params.solver_projection_iter, params.solver_cg_max_iter, starts)
            work += nn + cg
            moved = True
        if psi is not None and moved:
            _links_residual(Y, theta, pairs, ell, L, psi)
    tol_c = f * params.overlap_tol
    ov = 0.0
    for _ in range(100):
        if not nl.is_valid(X, Y, R, L, params):
            _rebuild(nl, X, Y, R, L, params)
        s, ov = _project_cells_kernel(X, R, nl.cell_cell, L, tol_c, params.solver_projection_iter)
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
