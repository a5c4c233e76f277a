"""The link constraints Psi_km = Y_k + ell_km omega_k - Y_m - ell_mk omega_m = 0 (paper eq. P):
the link errors, the clusters of linked fibres (connected components of the link graph), and the
projections onto Psi = 0 (Gauss-Seidel / SHAKE sweeps, and a damped Gauss-Newton projection where the
sweeps stall on redundant or nearly inconsistent loops), with their NumPy twins (end of the module)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..state import minimal_image
from .periodic import image
from .tangent import _links_geometry, _links_solve, _links_update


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


#: the per-cluster Newton projection stops when an iteration lowers sum |Psi|^2 by less than this
#: fraction (the floor of an inconsistent linkage; :func:`_project_links_newton`)
NEWTON_STALL_RTOL = 1e-3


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
    where the first iteration had reached 4e-5 with a move of 0.014; NEWTON_SETTLE).
    Returns (newton iterations, cg iterations, final max |Psi|)."""
    return _links_newton(Y, theta, links, ell, L, w_th, np.zeros((links.shape[0], 2)), tol, max_newton, max_cg,
                         starts, stall_rtol, settle_tol)


@njit(cache=True)
def _hold_links_newton(Y, theta, links, ell, L, w_th, psi_ref, tol, max_newton, max_cg, starts):
    """Damped Gauss-Newton projection onto Psi = psi_ref (per link; :func:`_links_newton`). With
    psi_ref the link errors of a configuration, the set Psi = psi_ref passes through it and has the
    same tangent space as Psi = 0 there: a solution exists next to any nearby trial (on a nearly
    inconsistent loop, Psi = 0 has none, only a least-squares floor), and the projection of a trial
    step of length h moves the fibres by O(h^2) (the stalled clusters of :func:`_project`). Returns (newton
    iterations, cg iterations, final max |Psi - psi_ref|)."""
    return _links_newton(Y, theta, links, ell, L, w_th, psi_ref, tol, max_newton, max_cg, starts, 0.0, 0.0)


# ---------------------------------------------------------------- NumPy / Python twins
# (slow, obvious; the tests compare each kernel with its twin)
def link_clusters_reference(pairs: np.ndarray, n_fibers: int) -> np.ndarray:
    """Cluster label of every link (connected components of the link graph, scipy), twin of
    :func:`_link_clusters`: two links share a label iff they are connected."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    A = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n_fibers, n_fibers))
    _, lab = connected_components(A, directed=False)
    return lab[pairs[:, 0]] if len(pairs) else np.zeros(0, np.int64)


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


def hold_links_newton_reference(Y, theta, pairs, ell, L, w_th, psi_ref, tol, max_newton):
    """Dense twin of :func:`_hold_links_newton`: :func:`project_links_newton_reference` onto
    Psi = psi_ref. Returns (Y, theta, iterations, final max |Psi - psi_ref|)."""
    return project_links_newton_reference(Y, theta, pairs, ell, L, w_th, tol, max_newton, psi_ref=psi_ref)
