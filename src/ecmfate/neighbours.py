"""Neighbour search in the periodic square box: numba cell lists with the minimal image,
plus segment-segment intersection of fibre elements.

Every fast kernel has a slow, obvious twin (``*_brute``) that the tests compare it with.
Positions are expected in [-L/2, L/2) (see :func:`ecmfate.state.wrap_positions`); the
cut-off must be below L/2 so that the minimal image is unique.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "pairs_within", "pairs_within_brute", "cross_pairs_within", "cross_pairs_within_brute",
    "segment_intersections", "segment_intersections_brute", "crossing_pairs", "crossing_pairs_brute",
    "pairs_in",
]


@njit(cache=True)
def _mi(d, L):
    """Minimal image of one coordinate difference."""
    return d - L * np.floor(d / L + 0.5)


@njit(cache=True)
def _bin_points(P, L, nb):
    """Counting sort of points into nb x nb bins. Returns (order, start) with the points of
    bin b at order[start[b]:start[b+1]]."""
    n = P.shape[0]
    half = 0.5 * L
    cell = np.empty(n, np.int64)
    counts = np.zeros(nb * nb + 1, np.int64)
    for i in range(n):
        cx = int((P[i, 0] + half) / L * nb)
        cy = int((P[i, 1] + half) / L * nb)
        cx = min(max(cx, 0), nb - 1)
        cy = min(max(cy, 0), nb - 1)
        c = cx * nb + cy
        cell[i] = c
        counts[c + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        c = cell[i]
        order[fill[c]] = i
        fill[c] += 1
    return order, start


@njit(cache=True)
def _fold(d, L, half):
    """Minimal image of a coordinate difference of two points inside the box, |d| < L."""
    if d > half:
        return d - L
    if d < -half:
        return d + L
    return d


@njit(cache=True)
def _pairs_cells(P, L, cutoff, nb, write, out):
    """One pass over each bin and its 4 "forward" neighbour bins (a half shell: every pair of
    neighbouring bins is visited once). Counts every pair and writes the first len(out) of them
    as (min, max) when ``write`` (so one pass suffices when ``out`` is large enough; see
    :func:`_collect`). Needs nb >= 3 and points inside [-L/2, L/2)."""
    order, start = _bin_points(P, L, nb)
    n = P.shape[0]
    Q = np.empty((n, 2))  # coordinates in bin order, for locality
    for k in range(n):
        Q[k, 0] = P[order[k], 0]
        Q[k, 1] = P[order[k], 1]
    cap = out.shape[0]
    half = 0.5 * L
    c2 = cutoff * cutoff
    npairs = 0
    for cx in range(nb):
        for cy in range(nb):
            b = cx * nb + cy
            for ii in range(start[b], start[b + 1]):
                xi = Q[ii, 0]
                yi = Q[ii, 1]
                i = order[ii]
                for q in range(5):  # (0, 0) then (0, 1), (1, -1), (1, 0), (1, 1)
                    nx = cx if q < 2 else cx + 1
                    ny = cy + (0 if q == 0 else (1 if q == 1 else q - 3))
                    if nx >= nb:
                        nx -= nb
                    if ny >= nb:
                        ny -= nb
                    elif ny < 0:
                        ny += nb
                    b2 = nx * nb + ny
                    j0 = ii + 1 if q == 0 else start[b2]
                    for jj in range(j0, start[b2 + 1]):
                        ddx = _fold(Q[jj, 0] - xi, L, half)
                        ddy = _fold(Q[jj, 1] - yi, L, half)
                        if ddx * ddx + ddy * ddy <= c2:
                            if write and npairs < cap:
                                j = order[jj]
                                out[npairs, 0] = min(i, j)
                                out[npairs, 1] = max(i, j)
                            npairs += 1
    return npairs


@njit(cache=True)
def _cross_cells(A, B, L, cutoff, nb, write, out):
    order, start = _bin_points(B, L, nb)
    cap = out.shape[0]
    half = 0.5 * L
    c2 = cutoff * cutoff
    npairs = 0
    for i in range(A.shape[0]):
        cx = min(max(int((A[i, 0] + half) / L * nb), 0), nb - 1)
        cy = min(max(int((A[i, 1] + half) / L * nb), 0), nb - 1)
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                b2 = ((cx + dx) % nb) * nb + (cy + dy) % nb
                for jj in range(start[b2], start[b2 + 1]):
                    j = order[jj]
                    ddx = _mi(B[j, 0] - A[i, 0], L)
                    ddy = _mi(B[j, 1] - A[i, 1], L)
                    if ddx * ddx + ddy * ddy <= c2:
                        if write and npairs < cap:
                            out[npairs, 0] = i
                            out[npairs, 1] = j
                        npairs += 1
    return npairs


@njit(cache=True)
def _pairs_brute(P, L, cutoff, write, out):
    c2 = cutoff * cutoff
    cap = out.shape[0]
    npairs = 0
    for i in range(P.shape[0]):
        for j in range(i + 1, P.shape[0]):
            ddx = _mi(P[j, 0] - P[i, 0], L)
            ddy = _mi(P[j, 1] - P[i, 1], L)
            if ddx * ddx + ddy * ddy <= c2:
                if write and npairs < cap:
                    out[npairs, 0] = i
                    out[npairs, 1] = j
                npairs += 1
    return npairs


def _collect(kernel, args, expected):
    """Run a pair kernel ``kernel(*args, write, out)`` once into a buffer of about 1.5x the
    expected pair count, and once more with the exact size only if that was too small.
    Returns the (n, 2) pairs in the kernel's order."""
    out = np.empty((int(1.5 * expected) + 64, 2), np.int64)
    n = kernel(*args, True, out)
    if n > len(out):
        out = np.empty((n, 2), np.int64)
        kernel(*args, True, out)
    return out[:n].copy() if n < len(out) else out


def _expected_pairs(n_a, n_b, L, cutoff):
    """Mean number of pairs within ``cutoff`` for n_a x n_b uniform points in the L x L box."""
    return n_a * n_b * np.pi * cutoff * cutoff / (L * L)


def _n_bins(L, cutoff):
    return int(np.floor(L / cutoff)) if cutoff > 0 else 0


def _check(L, cutoff):
    if not cutoff < 0.5 * L:
        raise ValueError(f"cut-off {cutoff} must be below half the box side {0.5 * L}")


def pairs_within(P: np.ndarray, L: float, cutoff: float) -> np.ndarray:
    """All pairs (i, j), i < j, with minimal-image distance |P_j - P_i| <= cutoff.

    Cell lists with bins of side >= cutoff, each pair of neighbouring bins visited once; O(n) for a
    fixed density. Pairs come out in a deterministic order (by bin of the first point found, then
    by position in the bin)."""
    _check(L, cutoff)
    P = np.ascontiguousarray(P, np.float64).reshape(-1, 2)
    nb = _n_bins(L, cutoff)
    expected = 0.5 * _expected_pairs(len(P), len(P), L, cutoff)
    if nb < 3:
        return _collect(_pairs_brute, (P, L, cutoff), expected)
    return _collect(_pairs_cells, (P, L, cutoff, nb), expected)


def cross_pairs_within(A: np.ndarray, B: np.ndarray, L: float, cutoff: float) -> np.ndarray:
    """All pairs (i, j), i indexing A and j indexing B, with |B_j - A_i| <= cutoff (minimal image)."""
    _check(L, cutoff)
    A = np.ascontiguousarray(A, np.float64).reshape(-1, 2)
    B = np.ascontiguousarray(B, np.float64).reshape(-1, 2)
    nb = max(_n_bins(L, cutoff), 1)
    if nb < 3:
        # a single bin visited 9 times would duplicate pairs: use one bin and one visit
        return cross_pairs_within_brute(A, B, L, cutoff)
    return _collect(_cross_cells, (A, B, L, cutoff, nb), _expected_pairs(len(A), len(B), L, cutoff))


def pairs_within_brute(P, L, cutoff):
    """Slow reference of :func:`pairs_within`: all n(n-1)/2 pairs in NumPy."""
    P = np.asarray(P, float).reshape(-1, 2)
    i, j = np.triu_indices(len(P), k=1)
    d = P[j] - P[i]
    d -= L * np.round(d / L)
    keep = (d**2).sum(1) <= cutoff**2
    return np.stack([i[keep], j[keep]], axis=1).astype(np.int64)


def cross_pairs_within_brute(A, B, L, cutoff):
    """Slow reference of :func:`cross_pairs_within`."""
    A = np.asarray(A, float).reshape(-1, 2)
    B = np.asarray(B, float).reshape(-1, 2)
    d = B[None, :, :] - A[:, None, :]
    d -= L * np.round(d / L)
    i, j = np.nonzero((d**2).sum(2) <= cutoff**2)
    return np.stack([i, j], axis=1).astype(np.int64)


# --------------------------------------------------------------- segment crossings
@njit(cache=True)
def _intersections(Y, theta, L_f, L, pairs, hit, s_out, t_out):
    half = 0.5 * L_f
    for p in range(pairs.shape[0]):
        k = pairs[p, 0]
        m = pairs[p, 1]
        wkx, wky = np.cos(theta[k]), np.sin(theta[k])
        wmx, wmy = np.cos(theta[m]), np.sin(theta[m])
        dx = _mi(Y[m, 0] - Y[k, 0], L)
        dy = _mi(Y[m, 1] - Y[k, 1], L)
        den = wkx * wmy - wky * wmx
        if abs(den) < 1e-8:
            hit[p] = False
            s_out[p] = 0.0
            t_out[p] = 0.0
            continue
        s = (dx * wmy - dy * wmx) / den
        t = (dx * wky - dy * wkx) / den
        s_out[p] = s
        t_out[p] = t
        hit[p] = abs(s) <= half and abs(t) <= half


def segment_intersections(Y, theta, L_f, L, pairs):
    """For each candidate pair (k, m), whether segments k and m cross, and where.

    Solves Y_k + s omega_k = Y_m + t omega_m (minimal image d = Y_m - Y_k):
    s = (d x omega_m)/(omega_k x omega_m), t = (d x omega_k)/(omega_k x omega_m);
    they cross iff |s|, |t| <= L_f/2 (near-parallel pairs, |omega_k x omega_m| < 1e-8,
    never cross). Returns (hit, s, t): a link at the crossing has ell_km = s, ell_mk = t.
    """
    pairs = np.ascontiguousarray(pairs, np.int64).reshape(-1, 2)
    n = len(pairs)
    hit = np.empty(n, np.bool_)
    s = np.empty(n)
    t = np.empty(n)
    _intersections(np.ascontiguousarray(Y, np.float64), np.ascontiguousarray(theta, np.float64),
                   float(L_f), float(L), pairs, hit, s, t)
    return hit, s, t


def segment_intersections_brute(Y, theta, L_f, L, pairs):
    """NumPy reference of :func:`segment_intersections` (same formulas, vectorised)."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    k, m = pairs[:, 0], pairs[:, 1]
    wk = np.stack([np.cos(theta[k]), np.sin(theta[k])], 1)
    wm = np.stack([np.cos(theta[m]), np.sin(theta[m])], 1)
    d = Y[m] - Y[k]
    d -= L * np.round(d / L)
    cross = lambda a, b: a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]  # noqa: E731
    den = cross(wk, wm)
    par = np.abs(den) < 1e-8
    den_safe = np.where(par, 1.0, den)
    s = np.where(par, 0.0, cross(d, wm) / den_safe)
    t = np.where(par, 0.0, cross(d, wk) / den_safe)
    hit = ~par & (np.abs(s) <= L_f / 2) & (np.abs(t) <= L_f / 2)
    return hit, s, t


def crossing_pairs(Y, theta, L_f, L):
    """All crossing fibre pairs (k < m) with their crossing abscissae (s, t).

    Two segments of length L_f can only cross when their centres are within L_f."""
    cand = pairs_within(Y, L, L_f)
    hit, s, t = segment_intersections(Y, theta, L_f, L, cand)
    return cand[hit], s[hit], t[hit]


def crossing_pairs_brute(Y, theta, L_f, L):
    """Reference of :func:`crossing_pairs` from all pairs."""
    cand = pairs_within_brute(Y, L, L_f)
    hit, s, t = segment_intersections_brute(np.asarray(Y, float), np.asarray(theta, float), L_f, L, cand)
    return cand[hit], s[hit], t[hit]


def pairs_in(pairs: np.ndarray, table: np.ndarray, n: int) -> np.ndarray:
    """Mask of the rows (k, m) of ``pairs`` that are rows of ``table`` (both (., 2) int, entries < n):
    ``np.isin`` of the keys k n + m, by binary search in the sorted table keys."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    table = np.asarray(table, np.int64).reshape(-1, 2)
    if len(table) == 0 or len(pairs) == 0:
        return np.zeros(len(pairs), bool)
    n = max(int(n), 1)
    keys = pairs[:, 0] * n + pairs[:, 1]
    tk = np.sort(table[:, 0] * n + table[:, 1])
    idx = np.minimum(np.searchsorted(tk, keys), len(tk) - 1)
    return tk[idx] == keys
