"""The tangent space of the link constraints: the linear algebra of J M J^T per link cluster.

J = dPsi/d(Y, theta) of the links, M = diag(1, 1, w_th) per fibre (w_th = solver_theta_factor). The
tangent projection g_T = g - J^T mu, (J M J^T) mu = J M g, removes the link component of a gradient
or a direction (:func:`_tangent_links`, :func:`_tangent_links_prepared`): a dense Cholesky factor per
cluster of at most DIRECT_MAX_LINKS links (re-factored where a pivot is kept at round-off level, the
guard), block-Jacobi preconditioned CG for larger clusters. The Newton projection of :mod:`.links`
shares the geometry, the CG solve and the update. Each kernel has a NumPy twin (end of the module,
and :func:`~.links.links_jacobian_reference`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: "no directions at hand" for the ox, oy arguments of :func:`_links_prepare`
NO_DIRS = np.zeros(0)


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
#: (:func:`_links_factor`) in the stationarity residual and in the minimiser, larger ones by
#: CG. Numerics only; the largest cluster of the paper-size states measured has 30 links.
DIRECT_MAX_LINKS = 64


#: relative residual of the CG solves of the tangent projections (link clusters of more than
#: DIRECT_MAX_LINKS links; the smaller ones are factored)
CG_RTOL = 1e-5


#: cap on the CG iterations of one linear solve of the link projections (a safety)
CG_MAX_ITER = 1000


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
    """The guard's test (:func:`_tangent_links_prepared`) for the links a..e-1 of one cluster: an exact projection
    g_T = g - J^T mu, (J M J^T) mu = b = J M g, removes |g|_M^2 - |g_T|_M^2 = mu.b, which lies in
    [0, g2], g2 = |g_q|_M^2 on the cluster's fibres (:func:`_cluster_norm2`). True when
    -1e-9 g2 <= mu.b <= (1 + 1e-9) g2."""
    mb = 0.0
    for c in range(a, e):
        mb += mu[c, 0] * b[c, 0] + mu[c, 1] * b[c, 1]
    return -1e-9 * g2 <= mb <= (1.0 + 1e-9) * g2


@njit(cache=True)
def _tangent_links_prepared(links, ell, w_th, gY, gth, mu, rtol, max_cg, starts, pk, pm, P, F, fo, K, ko):
    """:func:`_tangent_links` with the geometry and factors of :func:`_links_prepare` (single links
    in closed form, factored clusters by their Cholesky factor, the others by PCG).

    The guard (model version 8): a factored cluster whose solve fails :func:`_projection_removes_within`
    (impossible for an exact projection; it happens where the Cholesky factor kept a pivot at round-off
    level, on a cluster with nearly dependent links) is factored again with pivot thresholds 1e-12,
    1e-10, ... (up to 1e-6) and solved again. The version 6 grid found a step stopped at residual 257
    by such a pivot (tests/data/round_off_pivot_state.npz); docs/performance.md."""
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
    stamp = np.full(m, -1, np.int64)  # fibre marks of _cluster_norm2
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
            g2 = _cluster_norm2(links, gY, gth, w_th, a0, e0, stamp, q)
            while tau < 1e-6 and not _projection_removes_within(b, mu, a0, e0, g2):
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
def _tangent_links(theta, links, ell, w_th, gY, gth, mu, rtol, max_cg, starts, max_direct=0):
    """Project the gradient onto the tangent space of the link constraints (in place):
    g <- g - J^T mu with (J M J^T) mu = J M g, so that the step -M g satisfies J (M g) = 0 up to
    the CG residual (<= rtol max_c |(J M g)_c|). mu (the link multipliers) is the initial guess
    and is returned updated. Links grouped by cluster. With max_direct > 0 the clusters of at most
    that many links are solved exactly (:func:`_links_prepare`); with 0, all by PCG. Returns the
    number of CG iterations. Factored clusters are guarded (:func:`_tangent_links_prepared`)."""
    pk, pm, P, F, fo, K, ko = _links_prepare(theta, links, ell, w_th, starts, max_direct, NO_DIRS, NO_DIRS)
    return _tangent_links_prepared(links, ell, w_th, gY, gth, mu, rtol, max_cg, starts, pk, pm, P, F, fo, K, ko)


# ---------------------------------------------------------------- NumPy / Python twins
# (slow, obvious; the tests compare each kernel with its twin)
def tangent_projection_reference(theta, pairs, ell, w_th, gY, gth, rcond=1e-12):
    """Dense twin of :func:`_tangent_links`: g_T = g - J^T mu with mu the minimum-norm
    least-squares solution of M^(1/2) J^T mu = M^(1/2) g (SVD, so also exact on nearly singular
    linkages; singular values below ``rcond`` times the largest are dropped), J = dPsi/d(Y, theta)."""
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
    mu = np.linalg.lstsq(sq[:, None] * J.T, sq * g, rcond=rcond)[0]
    gT = g - J.T @ mu
    return gT[:2 * m].reshape(m, 2), gT[2 * m:], mu.reshape(nl, 2)
