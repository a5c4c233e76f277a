"""Structural quantifiers E, N_C, A, N_E and the global error Upsilon (paper sec. 3.3 and
Appendix "Statistical quantifiers"; model-notes sec. 10).

Cells (paper Eq. (ni), without the square, model-notes sec. 15.4)::

    N_i = { j != i : |X_i - X_j| <= R_i + R_j + eps_a },   eps_a = eps_a_factor * max(R_i, R_j)

Cell clusters are the connected components of this graph (the equivalence ~_A). With
R = { i : Card(N_i) <= 5 } the boundary cells and n_c the size of cluster C_c::

    N_C = 100 * #{c : n_c > 5} / N_cells          (clusters of more than 5 cells per 100 cells)
    E   = sum_{c: n_c>5} Card(R & C_c) / sum_{c: n_c>5} n_c      (E = 0 if no cluster has n_c > 5)

Fibres: m in M_k iff min(d_f(Y_k, Y_m), d_f(Y_m, Y_k)) <= 0 and |sin(theta_k - theta_m)| < sin(pi/4),
with d_f(Y_k, Y_m) = |Y_k - Y_m^-| + |Y_k - Y_m^+| - 2 sqrt((L_f/2)^2 + (tau_f L_f)^2) and
Y_m^+- = Y_m +- (L_f/2) omega_m. Fibre clusters are the connected components (~_F) and::

    A = (1/N_F) sum_c lambda+_c n_c,   lambda+_c = top eigenvalue of (1/n_c) sum_{m in c} omega_m (x) omega_m
                                        = (1 + |(1/n_c) sum_{m in c} exp(2 i theta_m)|) / 2      (2D closed form)

Singletons have lambda+ = 1 and count (as written in the paper; ``Params.A_min_cluster_size``
can drop small clusters).

Global error (paper Eq. for Upsilon)::

    Upsilon = sqrt((dE/E0)^2 + (dA/A0)^2 + (dN_C/N_C0)^2 + (dN_E/N_E0)^2),   dX = X - X_ref,

with N_E = N_cells / N_cells(reference) (model-notes sec. 10), so N_E(reference) = 1.

Regions. Clusters and neighbour counts are always built from *all* agents of the periodic
domain; a region (``"wound"``: centres with |x| <= x_max/2, the injured band; ``"domain"``:
everything) only selects which agents are counted. Each quantifier is then the region average
of a per-agent quantity of the agent's whole cluster:

* E: among the region's cells that belong to a cluster with n_c > 5, the fraction with
  Card(N_i) <= 5 (neighbours counted among all cells);
* N_C: 100 * sum_{c: n_c>5} Card(C_c & region)/n_c / N_cells(region), i.e. a cluster straddling the
  wound edge counts for the wound with the fraction of its members inside;
* A: sum_c lambda+_c Card(c & region) / N_F(region), with lambda+_c of the whole cluster;
* links and crossings count for the region where their attachment / crossing point lies; the link
  fraction is links / (pairs that cross or are linked): a linked pair counts once, at its link
  point, even after the alignment torque turned it (nearly) parallel so that it no longer crosses.

For ``"domain"`` these are exactly the paper's formulas. Empty regions give 0 for E, N_C, A and
the link fraction (no division by zero, no warnings).

Every numba kernel has a NumPy twin (``*_brute``) that the tests compare it with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from numba import njit

from .neighbours import crossing_pairs, pairs_in, pairs_within
from .params import Params
from .state import Tissue, wrap_positions

__all__ = [
    "REGIONS", "SNAPSHOT_COLUMNS", "Structures",
    "cell_neighbour_pairs", "cell_neighbour_pairs_brute",
    "fiber_neighbour_pairs", "fiber_neighbour_pairs_brute",
    "connected_components", "connected_components_brute",
    "cluster_alignment", "region_mask", "structures", "quantify_structures",
    "quantify", "quantify_regions", "upsilon", "quantify_snapshots", "crossing_points",
]

#: Regions reported for every snapshot, in this order.
REGIONS = ("wound", "domain")
#: Columns of :func:`quantify_snapshots`, in this order.
SNAPSHOT_COLUMNS = ["t", "phase", "region", "n_cells", "n_fibers", "n_links", "link_fraction",
                    "E", "N_C", "A", "N_E", "upsilon"]

#: Paper constants: clusters "with more than 5 adipocytes" and boundary cells "with less than
#: 5 neighbours" (the formula says Card(N_i) <= 5); fibre quasi-alignment |sin| < sin(pi/4).
CLUSTER_MIN_SIZE = 5
BOUNDARY_MAX_NEIGHBOURS = 5
SIN_ALIGN = math.sin(math.pi / 4)

# relative padding of the cell-list cut-offs so that pairs exactly at the exact-test
# threshold are never lost to rounding in the squared-distance test of pairs_within
_PAD = 1e-9


# ------------------------------------------------------------------ cell neighbour graph
@njit(cache=True)
def _cell_neighbour_mask(X, R, L, eps_factor, cand):
    """Exact test |X_i - X_j| <= R_i + R_j + eps_factor * max(R_i, R_j) on candidate pairs."""
    n = cand.shape[0]
    keep = np.empty(n, np.bool_)
    for p in range(n):
        i = cand[p, 0]
        j = cand[p, 1]
        dx = X[j, 0] - X[i, 0]
        dy = X[j, 1] - X[i, 1]
        dx -= L * np.floor(dx / L + 0.5)
        dy -= L * np.floor(dy / L + 0.5)
        reach = R[i] + R[j] + eps_factor * max(R[i], R[j])
        keep[p] = dx * dx + dy * dy <= reach * reach
    return keep


def _as_points(P, L):
    return wrap_positions(np.ascontiguousarray(P, np.float64).reshape(-1, 2), L)


def cell_neighbour_pairs(X: np.ndarray, R: np.ndarray, L: float, eps_a_factor: float) -> np.ndarray:
    """Pairs (i, j), i < j, of neighbouring cells: j in N_i iff
    |X_i - X_j| <= R_i + R_j + eps_a, eps_a = eps_a_factor * max(R_i, R_j) (minimal image).

    Candidates come from :func:`ecmfate.neighbours.pairs_within` with the cut-off
    (2 + eps_a_factor) * max(R), the largest possible reach; the exact test is a numba kernel.
    Pairs are sorted lexicographically."""
    X = _as_points(X, L)
    R = np.ascontiguousarray(R, np.float64).reshape(-1)
    if len(X) < 2:
        return np.zeros((0, 2), np.int64)
    cutoff = (2.0 + eps_a_factor) * float(R.max()) * (1.0 + _PAD) + 1e-12
    cand = pairs_within(X, L, cutoff)
    out = cand[_cell_neighbour_mask(X, R, float(L), float(eps_a_factor), cand)]
    return _sorted_pairs(out)


def cell_neighbour_pairs_brute(X, R, L, eps_a_factor):
    """NumPy reference of :func:`cell_neighbour_pairs`: the exact test on all n(n-1)/2 pairs."""
    X = _as_points(X, L)
    R = np.asarray(R, float).reshape(-1)
    i, j = np.triu_indices(len(X), k=1)
    d = X[j] - X[i]
    d -= L * np.round(d / L)
    reach = R[i] + R[j] + eps_a_factor * np.maximum(R[i], R[j])
    keep = (d**2).sum(1) <= reach**2
    return np.stack([i[keep], j[keep]], axis=1).astype(np.int64)


def _sorted_pairs(p):
    p = np.ascontiguousarray(p, np.int64).reshape(-1, 2)
    return p[np.lexsort((p[:, 1], p[:, 0]))]


# ----------------------------------------------------------------- fibre neighbour graph
@njit(cache=True)
def _fiber_neighbour_mask(Y, theta, half, two_a, sin_max, L, cand):
    """Exact test min(d_f(Y_k, Y_m), d_f(Y_m, Y_k)) <= 0 and |sin(theta_k - theta_m)| < sin_max."""
    n = cand.shape[0]
    keep = np.empty(n, np.bool_)
    for p in range(n):
        k = cand[p, 0]
        m = cand[p, 1]
        if not abs(math.sin(theta[k] - theta[m])) < sin_max:
            keep[p] = False
            continue
        dx = Y[k, 0] - Y[m, 0]
        dy = Y[k, 1] - Y[m, 1]
        dx -= L * np.floor(dx / L + 0.5)
        dy -= L * np.floor(dy / L + 0.5)
        # d_f(Y_k, Y_m): centre of k against the foci Y_m +- half omega_m
        wx, wy = math.cos(theta[m]), math.sin(theta[m])
        d_km = math.sqrt((dx - half * wx) ** 2 + (dy - half * wy) ** 2) + \
            math.sqrt((dx + half * wx) ** 2 + (dy + half * wy) ** 2) - two_a
        # d_f(Y_m, Y_k): centre of m (offset -d) against the foci Y_k +- half omega_k
        wx, wy = math.cos(theta[k]), math.sin(theta[k])
        d_mk = math.sqrt((dx + half * wx) ** 2 + (dy + half * wy) ** 2) + \
            math.sqrt((dx - half * wx) ** 2 + (dy - half * wy) ** 2) - two_a
        keep[p] = min(d_km, d_mk) <= 0.0
    return keep


def _ellipse(L_f, tau_f):
    half = 0.5 * L_f
    a = math.sqrt(half**2 + (tau_f * L_f) ** 2)  # semi-major axis; semi-minor tau_f L_f
    return half, a


def fiber_neighbour_pairs(Y: np.ndarray, theta: np.ndarray, L_f: float, tau_f: float, L: float) -> np.ndarray:
    """Pairs (k, m), k < m, with m in M_k (paper, Appendix "Statistical quantifiers")::

        min(d_f(Y_k, Y_m), d_f(Y_m, Y_k)) <= 0  and  |sin(theta_k - theta_m)| < sin(pi/4),
        d_f(Y_k, Y_m) = |Y_k - Y_m^-| + |Y_k - Y_m^+| - 2 sqrt((L_f/2)^2 + (tau_f L_f)^2).

    d_f <= 0 puts a centre inside the other fibre's ellipse of semi-major axis
    a = sqrt((L_f/2)^2 + (tau_f L_f)^2), so candidates are centres within a. Sorted pairs."""
    Y = _as_points(Y, L)
    theta = np.ascontiguousarray(theta, np.float64).reshape(-1)
    if len(Y) < 2:
        return np.zeros((0, 2), np.int64)
    half, a = _ellipse(L_f, tau_f)
    cand = pairs_within(Y, L, a * (1.0 + _PAD) + 1e-12)
    out = cand[_fiber_neighbour_mask(Y, theta, half, 2.0 * a, SIN_ALIGN, float(L), cand)]
    return _sorted_pairs(out)


def fiber_neighbour_pairs_brute(Y, theta, L_f, tau_f, L):
    """NumPy reference of :func:`fiber_neighbour_pairs` on all pairs."""
    Y = _as_points(Y, L)
    theta = np.asarray(theta, float).reshape(-1)
    half, a = _ellipse(L_f, tau_f)
    k, m = np.triu_indices(len(Y), k=1)
    d = Y[k] - Y[m]
    d -= L * np.round(d / L)
    w = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    tips = lambda c, ww: np.linalg.norm(c - half * ww, axis=1) + np.linalg.norm(c + half * ww, axis=1)  # noqa: E731
    d_km = tips(d, w[m]) - 2 * a
    d_mk = tips(-d, w[k]) - 2 * a
    keep = (np.minimum(d_km, d_mk) <= 0) & (np.abs(np.sin(theta[k] - theta[m])) < SIN_ALIGN)
    return np.stack([k[keep], m[keep]], axis=1).astype(np.int64)


# -------------------------------------------------------------- connected components
@njit(cache=True)
def _union_find(n, pairs):
    parent = np.arange(n)
    for p in range(pairs.shape[0]):
        a = pairs[p, 0]
        b = pairs[p, 1]
        while parent[a] != a:  # find with path halving
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a < b:
            parent[b] = a
        elif b < a:
            parent[a] = b
    # roots are the smallest members; label clusters in order of their smallest member
    labels = np.empty(n, np.int64)
    n_clusters = 0
    for i in range(n):
        r = i
        while parent[r] != r:
            r = parent[r]
        parent[i] = r
        if r == i:
            labels[i] = n_clusters
            n_clusters += 1
        else:
            labels[i] = labels[r]  # r < i already labelled
    return labels, n_clusters


def connected_components(n: int, pairs: np.ndarray) -> tuple[np.ndarray, int]:
    """Connected components of the graph on n nodes with edges ``pairs`` (the equivalence
    relations ~_A and ~_F of the paper). Returns (labels, n_clusters); clusters are numbered
    0, 1, ... in the order of their smallest member (numba union-find)."""
    pairs = np.ascontiguousarray(pairs, np.int64).reshape(-1, 2)
    return _union_find(int(n), pairs)


def connected_components_brute(n, pairs):
    """Reference of :func:`connected_components` with scipy.sparse.csgraph, relabelled in the
    order of the smallest member of each component."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as cc

    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if n == 0:
        return np.zeros(0, np.int64), 0
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    nc, lab = cc(g, directed=False)
    first = np.full(nc, n, np.int64)
    np.minimum.at(first, lab, np.arange(n))
    rank = np.empty(nc, np.int64)
    rank[np.argsort(first)] = np.arange(nc)
    return rank[lab].astype(np.int64), int(nc)


def cluster_alignment(theta: np.ndarray, labels: np.ndarray, n_clusters: int) -> np.ndarray:
    """lambda+_c, the top eigenvalue of P_c = (1/n_c) sum_{m in c} omega_m (x) omega_m, per cluster.

    In 2D, trace P_c = 1 and P_c11 - P_c22 = <cos 2 theta>, 2 P_c12 = <sin 2 theta>, so
    lambda+_c = (1 + |<exp(2 i theta)>_c|) / 2 (1 for a singleton, 1/2 for an isotropic cluster)."""
    n_c = np.bincount(labels, minlength=n_clusters).astype(float)
    C = np.bincount(labels, weights=np.cos(2.0 * theta), minlength=n_clusters)
    S = np.bincount(labels, weights=np.sin(2.0 * theta), minlength=n_clusters)
    with np.errstate(invalid="ignore", divide="ignore"):
        lam = 0.5 * (1.0 + np.hypot(C, S) / n_c)
    return np.minimum(lam, 1.0)


# ---------------------------------------------------------------------- structures
@dataclass(frozen=True)
class Structures:
    """Region-independent cluster data of one tissue (built from all agents).

    Per cell: ``cell_degree`` Card(N_i), ``cell_cluster`` label, ``cell_cluster_size`` n_c of its
    cluster. Per fibre: ``fiber_cluster`` label, ``fiber_cluster_size``, ``fiber_lambda`` lambda+
    of its cluster. ``crossing_points`` and ``link_points`` (wrapped) decide the region of
    crossings and links. Positions ``X``, ``Y`` are wrapped into Omega."""

    X: np.ndarray
    Y: np.ndarray
    cell_pairs: np.ndarray
    cell_degree: np.ndarray
    cell_cluster: np.ndarray
    cell_cluster_size: np.ndarray
    n_cell_clusters: int
    fiber_pairs: np.ndarray
    fiber_cluster: np.ndarray
    fiber_cluster_size: np.ndarray
    fiber_lambda: np.ndarray
    n_fiber_clusters: int
    crossing_points: np.ndarray
    link_points: np.ndarray


def structures(tissue: Tissue, params: Params) -> Structures:
    """Neighbour graphs, clusters, lambda+ and crossing/link points of ``tissue`` (all agents)."""
    L = tissue.box_length
    X = _as_points(tissue.X, L)
    Y = _as_points(tissue.Y, L)
    n, m = len(X), len(Y)

    cp = cell_neighbour_pairs(X, tissue.R, L, params.eps_a_factor)
    degree = np.bincount(cp.ravel(), minlength=n).astype(np.int64)
    clab, ncc = connected_components(n, cp)
    csize = np.bincount(clab, minlength=ncc)[clab].astype(np.int64)

    theta = np.ascontiguousarray(tissue.theta, np.float64)
    fp = fiber_neighbour_pairs(Y, theta, params.L_f, params.tau_f, L)
    flab, nfc = connected_components(m, fp)
    fsize_c = np.bincount(flab, minlength=nfc)
    lam_c = cluster_alignment(theta, flab, nfc)

    cpts = _crossing_points(Y, theta, tissue.pairs, tissue.n_links, params, L)
    lpts = tissue.link_points()
    return Structures(
        X=X, Y=Y, cell_pairs=cp, cell_degree=degree, cell_cluster=clab, cell_cluster_size=csize,
        n_cell_clusters=int(ncc), fiber_pairs=fp, fiber_cluster=flab,
        fiber_cluster_size=fsize_c[flab].astype(np.int64), fiber_lambda=lam_c[flab],
        n_fiber_clusters=int(nfc), crossing_points=cpts, link_points=lpts,
    )


def _crossing_points(Y, theta, pairs, n_links, params: Params, L: float) -> np.ndarray:
    m = len(Y)
    if not m:
        return np.zeros((0, 2))
    cr, s, _ = crossing_pairs(Y, theta, params.L_f, L)
    # crossings of *unlinked* pairs: a linked pair counts once, at its link point, even when
    # the alignment torque has turned it (nearly) parallel so that the segments no longer cross
    if n_links and len(cr):
        linked = pairs_in(cr, pairs, m)
        cr, s = cr[~linked], s[~linked]
    k = cr[:, 0]
    return wrap_positions(Y[k] + s[:, None] * np.stack([np.cos(theta[k]), np.sin(theta[k])], 1), L)


def crossing_points(tissue: Tissue, params: Params) -> np.ndarray:
    """Intersection points (wrapped) of the crossing fibre pairs that are not linked: with the
    link points, what the link fraction counts (links / (links + these crossings))."""
    L = tissue.box_length
    Y = _as_points(tissue.Y, L)
    theta = np.ascontiguousarray(tissue.theta, np.float64)
    return _crossing_points(Y, theta, tissue.pairs, tissue.n_links, params, L)


def region_mask(P: np.ndarray, box_length: float, region: str) -> np.ndarray:
    """Which points (wrapped into Omega) lie in ``region``: ``"wound"`` is the injured band
    |x| <= x_max/2 (x_max = box_length/2), ``"domain"`` is everything."""
    P = np.asarray(P, float).reshape(-1, 2)
    if region == "domain":
        return np.ones(len(P), bool)
    if region == "wound":
        return np.abs(P[:, 0]) <= 0.25 * box_length
    raise ValueError(f"unknown region {region!r}; expected one of {REGIONS}")


def _ratio(num, den):
    return float(num) / float(den) if den else 0.0


def quantify_structures(tissue: Tissue, s: Structures, params: Params, region: str) -> dict:
    """Quantifiers of ``region`` from precomputed :class:`Structures` (see :func:`quantify`)."""
    L = tissue.box_length
    cmask = region_mask(s.X, L, region)
    fmask = region_mask(s.Y, L, region)
    n_cells = int(cmask.sum())
    n_fibers = int(fmask.sum())
    n_links = int(region_mask(s.link_points, L, region).sum())
    n_cross = int(region_mask(s.crossing_points, L, region).sum()) + n_links  # crossed or linked pairs

    # cells: clusters with n_c > 5, in-region members
    big = s.cell_cluster_size > CLUSTER_MIN_SIZE
    counted = big & cmask
    boundary = s.cell_degree <= BOUNDARY_MAX_NEIGHBOURS
    E = _ratio(np.count_nonzero(counted & boundary), np.count_nonzero(counted))
    # N_C: sum over clusters n_c > 5 of (in-region members / n_c), per 100 in-region cells
    if n_cells:
        in_c = np.bincount(s.cell_cluster, weights=cmask.astype(float), minlength=s.n_cell_clusters)
        n_c = np.bincount(s.cell_cluster, minlength=s.n_cell_clusters)
        sel = n_c > CLUSTER_MIN_SIZE
        N_C = 100.0 * float(np.sum(in_c[sel] / n_c[sel])) / n_cells
    else:
        N_C = 0.0

    # fibres: A = sum_c lambda+_c Card(c & region) / N_F(region)
    keepf = fmask & (s.fiber_cluster_size >= params.A_min_cluster_size)
    nf = int(keepf.sum())
    A = float(s.fiber_lambda[keepf].sum()) / nf if nf else 0.0
    return {
        "n_cells": n_cells, "n_fibers": n_fibers, "n_links": n_links,
        "link_fraction": _ratio(n_links, n_cross), "E": float(E), "N_C": float(N_C), "A": float(A),
    }


def quantify(tissue: Tissue, params: Params, region: str = "wound") -> dict:
    """Structural quantifiers of ``tissue`` in ``region`` (``"wound"`` or ``"domain"``).

    Returns a dict with keys n_cells, n_fibers, n_links (agents of the region), link_fraction
    (links / pairs that cross or are linked, 0 without any), E, N_C and A (see the module docstring for
    the formulas and the region rule). Clusters are always built from all agents."""
    if region not in REGIONS:
        raise ValueError(f"unknown region {region!r}; expected one of {REGIONS}")
    return quantify_structures(tissue, structures(tissue, params), params, region)


def quantify_regions(tissue: Tissue, params: Params) -> dict[str, dict]:
    """{region: quantify(tissue, params, region)} for both regions, building the clusters once."""
    s = structures(tissue, params)
    return {r: quantify_structures(tissue, s, params, r) for r in REGIONS}


def _n_E(q, q_ref):
    if "N_E" in q and q["N_E"] is not None:
        return float(q["N_E"])
    ref = q_ref["n_cells"]
    return float(q["n_cells"]) / float(ref) if ref else float("nan")


def upsilon(q: dict, q_ref: dict, params: Params) -> float:
    """Global error Upsilon = sqrt((dE/E0)^2 + (dA/A0)^2 + (dN_C/N_C0)^2 + (dN_E/N_E0)^2).

    dX = q[X] - q_ref[X]. N_E is q["N_E"] if given, else q["n_cells"] / q_ref["n_cells"]
    (NaN when the reference has no cells); the reference's N_E is q_ref.get("N_E", 1)."""
    n_e = _n_E(q, q_ref)
    n_e_ref = q_ref.get("N_E")
    n_e_ref = 1.0 if n_e_ref is None else float(n_e_ref)
    terms = ((q["E"] - q_ref["E"]) / params.E0, (q["A"] - q_ref["A"]) / params.A0,
             (q["N_C"] - q_ref["N_C"]) / params.N_C0, (n_e - n_e_ref) / params.N_E0)
    if any(math.isnan(x) for x in terms):
        return float("nan")
    return math.sqrt(sum(x * x for x in terms))


def quantify_snapshots(tissues: list[Tissue], params: Params) -> pd.DataFrame:
    """One row per snapshot and region ("wound" then "domain"), in snapshot order, with the
    columns :data:`SNAPSHOT_COLUMNS`.

    If the first snapshot's phase is "homeostasis" it is the reference (the tissue just before
    the cut): N_E = n_cells / n_cells(reference, same region) and upsilon against the reference
    are filled for every row (the reference rows get N_E = 1, upsilon = 0). Otherwise N_E and
    upsilon are NaN (written empty by ``DataFrame.to_csv``)."""
    rows = []
    ref = None
    for i, tissue in enumerate(tissues):
        qs = quantify_regions(tissue, params)
        if i == 0 and tissue.phase == "homeostasis":
            ref = qs
        for r in REGIONS:
            q = qs[r]
            if ref is not None:
                n_ref = ref[r]["n_cells"]
                n_e = q["n_cells"] / n_ref if n_ref else float("nan")
                ups = upsilon({**q, "N_E": n_e}, {**ref[r], "N_E": 1.0}, params)
            else:
                n_e = ups = float("nan")
            rows.append({"t": float(tissue.t), "phase": tissue.phase, "region": r, **q, "N_E": n_e, "upsilon": ups})
    df = pd.DataFrame(rows, columns=SNAPSHOT_COLUMNS)
    if not rows:
        df = df.astype({"t": float, "n_cells": np.int64, "n_fibers": np.int64, "n_links": np.int64,
                        "link_fraction": float, "E": float, "N_C": float, "A": float, "N_E": float,
                        "upsilon": float})
    return df
