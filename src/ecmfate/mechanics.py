"""Mechanics: the energy W = W_pot + W_al, its gradient, the cell-fibre strength law and the
constrained minimiser (paper, appendix "Mechanical potential" and "Constraints").

Energy (paper eqs. pot, potpot, potal, Wrep)::

    W(C, F) = sum_i sum_k W(X_i, Y_k, theta_k, d0 + R_i, W~_k)                 cell-fibre
            + sum_{k<f} [W(Y_k, Y_f, theta_f, 2 d0, W~) + W(Y_f, Y_k, theta_k, 2 d0, W~)]   fibre-fibre
            + c1 sum_{(k,m) linked} sin^2(theta_k - theta_m)                   alignment

    W(X, Y, theta, d0, W~) = W~/g(d0) (g(d0) - d(X, Y, theta))  if d <= g(d0), else 0
    d(X, Y, theta) = |X - Y + L_f/2 omega(theta)| + |X - Y - L_f/2 omega(theta)|
    g(d0) = 2 sqrt(L_f^2/4 + d0^2)

with the minimal image for every difference vector (periodic box ``tissue.box_length``).
``params.pair_count == "ordered"`` doubles the fibre-fibre and alignment sums (the paper's
literal double sums, model-notes sec. 3.1); ``params.repel_linked = False`` leaves linked
pairs out of the fibre-fibre repulsion.

Constraints (paper eqs. Phi, P): cells do not overlap, |X_i - X_j| >= R_i + R_j, and every
link keeps its attachment point, Psi_km = Y_k + ell_km omega_k - Y_m - ell_mk omega_m = 0.

Minimiser (:func:`relax`): projected gradient with an Armijo line search. One iteration takes a
gradient step z - T grad W (mobility T = tau for positions, tau_theta = solver_theta_factor tau
for angles; every agent's displacement capped at solver_max_step), projects it back onto the
constraints by nonlinear Gauss-Seidel sweeps (SHAKE / position-based-dynamics style), and accepts
it only if the energy decreased (Armijo); otherwise the step is halved. It stops when the energy
decrease of an accepted step falls below solver_energy_rtol |W| + solver_energy_atol, when no
step length gives a decrease, or after solver_max_iter iterations.

Numba kernels run over Verlet neighbour lists (:class:`NeighbourLists`); every kernel has a
NumPy twin (``*_reference``) over all pairs that the tests compare it with. Pair lists are kept
sorted so that the summation order, hence every result, depends only on the set of interacting
pairs and not on where the agents sit in the box (bit-identical after rebuilds, and translation
invariant up to rounding of the positions themselves).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .neighbours import cross_pairs_within, pairs_within
from .params import Params
from .state import Tissue, minimal_image, wrap_positions

__all__ = [
    "NeighbourLists", "RelaxInfo", "RelaxError",
    "build_neighbour_lists", "update_neighbour_lists",
    "energy", "energy_and_gradient", "energy_terms", "energy_and_gradient_reference",
    "elementary_potential",
    "cell_fiber_strength", "cell_fiber_strength_reference",
    "constraint_violations", "project_constraints", "relax",
]


class RelaxError(RuntimeError):
    """The constrained minimisation failed (constraints still violated, or NaN/inf)."""


# =====================================================================================
# neighbour lists
# =====================================================================================
def _reach_cf(params: Params, R_max_now: float) -> float:
    """Half the major axis of the cell-fibre support, g(d0 + R)/2: no interaction beyond it."""
    return 0.5 * params.g(params.d0 + R_max_now)


def _reach_ff(params: Params) -> float:
    return 0.5 * params.g(2.0 * params.d0)


@njit(cache=True)
def _max_displacement(P, Pref, L):
    """max_i |P_i - Pref_i| (minimal image)."""
    best = 0.0
    for i in range(P.shape[0]):
        dx = P[i, 0] - Pref[i, 0]
        dy = P[i, 1] - Pref[i, 1]
        dx -= L * np.floor(dx / L + 0.5)
        dy -= L * np.floor(dy / L + 0.5)
        d2 = dx * dx + dy * dy
        if d2 > best:
            best = d2
    return math.sqrt(best)


def _sorted_pairs(p: np.ndarray, n_second: int) -> np.ndarray:
    if len(p) == 0:
        return np.zeros((0, 2), np.int64)
    key = p[:, 0] * np.int64(max(n_second, 1)) + p[:, 1]
    return np.ascontiguousarray(p[np.argsort(key, kind="stable")])


@dataclass
class NeighbourLists:
    """Verlet lists of candidate pairs, built with cut-off = support reach + skin.

    * ``cell_fibre`` (p, 2): (i, k) with |X_i - Y_k| <= g(d0 + R_max)/2 + skin;
    * ``fibre_fibre`` (q, 2): (k, f), k < f, with |Y_k - Y_f| <= g(2 d0)/2 + skin;
    * ``cell_cell`` (r, 2): (i, j), i < j, with |X_i - X_j| <= 2 R_max + skin;

    where R_max is the largest radius at build time. Each list is sorted lexicographically.
    The lists stay valid (contain every pair that can interact) while
    ``dX + dY + growth of the cell-fibre reach <= skin``, ``2 dY <= skin`` and
    ``2 dX + 2 growth of R_max <= skin`` (dX, dY the largest cell / fibre displacement since the
    build); :func:`update_neighbour_lists` rebuilds them when that fails.
    """

    cell_fibre: np.ndarray
    fibre_fibre: np.ndarray
    cell_cell: np.ndarray
    X_ref: np.ndarray
    Y_ref: np.ndarray
    R_ref_max: float
    box_length: float
    key: tuple
    rebuilds: int = 1
    _ff_links: np.ndarray = field(default=None, repr=False)
    _ff_on: np.ndarray = field(default=None, repr=False)

    @property
    def n_terms(self) -> int:
        """Elementary potential evaluations per energy call: one per cell-fibre candidate pair,
        two per fibre-fibre candidate pair."""
        return len(self.cell_fibre) + 2 * len(self.fibre_fibre)

    def is_valid(self, X, Y, R, box_length, params: Params) -> bool:
        if (len(X) != len(self.X_ref) or len(Y) != len(self.Y_ref) or box_length != self.box_length
                or _params_key(params) != self.key):
            return False
        skin = params.neighbour_skin
        dx = _max_displacement(X, self.X_ref, box_length) if len(X) else 0.0
        dy = _max_displacement(Y, self.Y_ref, box_length) if len(Y) else 0.0
        r_now = float(R.max()) if len(R) else 0.0
        grow = max(0.0, r_now - self.R_ref_max)
        grow_cf = max(0.0, _reach_cf(params, r_now) - _reach_cf(params, self.R_ref_max))
        return dx + dy + grow_cf <= skin and 2.0 * dy <= skin and 2.0 * (dx + grow) <= skin

    def fibre_fibre_active(self, pairs: np.ndarray, repel_linked: bool) -> np.ndarray:
        """uint8 mask over ``fibre_fibre``: 0 for linked pairs when ``repel_linked`` is False."""
        if repel_linked or len(pairs) == 0:
            if self._ff_on is None or len(self._ff_on) != len(self.fibre_fibre) or self._ff_links is not None:
                self._ff_on = np.ones(len(self.fibre_fibre), np.uint8)
                self._ff_links = None
            return self._ff_on
        if self._ff_links is not None and np.array_equal(self._ff_links, pairs) \
                and len(self._ff_on) == len(self.fibre_fibre):
            return self._ff_on
        n = np.int64(max(len(self.Y_ref), 1))
        lk = pairs[:, 0] * n + pairs[:, 1]
        fk = self.fibre_fibre[:, 0] * n + self.fibre_fibre[:, 1]
        self._ff_on = (~np.isin(fk, lk)).astype(np.uint8)
        self._ff_links = pairs.copy()
        return self._ff_on


def _params_key(params: Params) -> tuple:
    return (params.L_f, params.d0, params.neighbour_skin)


def _build_arrays(X, Y, R, L, params: Params):
    skin = params.neighbour_skin
    r_max = float(R.max()) if len(R) else 0.0
    Xw = wrap_positions(X, L)
    Yw = wrap_positions(Y, L)
    n, m = len(X), len(Y)
    cf = (cross_pairs_within(Xw, Yw, L, _reach_cf(params, r_max) + skin) if n and m
          else np.zeros((0, 2), np.int64))
    ff = pairs_within(Yw, L, _reach_ff(params) + skin) if m > 1 else np.zeros((0, 2), np.int64)
    cc = pairs_within(Xw, L, 2.0 * r_max + skin) if n > 1 else np.zeros((0, 2), np.int64)
    return _sorted_pairs(cf, m), _sorted_pairs(ff, m), _sorted_pairs(cc, n), Xw, Yw, r_max


def build_neighbour_lists(tissue: Tissue, params: Params) -> NeighbourLists:
    """Verlet lists for ``tissue`` (see :class:`NeighbourLists`), from the cell lists of
    :func:`ecmfate.neighbours.pairs_within` / :func:`~ecmfate.neighbours.cross_pairs_within`."""
    cf, ff, cc, Xw, Yw, r_max = _build_arrays(tissue.X, tissue.Y, tissue.R, tissue.box_length, params)
    return NeighbourLists(cf, ff, cc, Xw.copy(), Yw.copy(), r_max, tissue.box_length, _params_key(params))


def _rebuild(nl: NeighbourLists, X, Y, R, L, params: Params) -> None:
    cf, ff, cc, Xw, Yw, r_max = _build_arrays(X, Y, R, L, params)
    nl.cell_fibre, nl.fibre_fibre, nl.cell_cell = cf, ff, cc
    nl.X_ref, nl.Y_ref, nl.R_ref_max = Xw.copy(), Yw.copy(), r_max
    nl.box_length, nl.key = L, _params_key(params)
    nl.rebuilds += 1
    nl._ff_links = None
    nl._ff_on = None


def update_neighbour_lists(nl: NeighbourLists | None, tissue: Tissue, params: Params) -> NeighbourLists:
    """Return ``nl`` if still valid for ``tissue``, else rebuild it in place (or build a new one
    when ``nl`` is None). ``nl.rebuilds`` counts the builds."""
    if nl is None:
        return build_neighbour_lists(tissue, params)
    if not nl.is_valid(tissue.X, tissue.Y, tissue.R, tissue.box_length, params):
        _rebuild(nl, tissue.X, tissue.Y, tissue.R, tissue.box_length, params)
    return nl


# =====================================================================================
# energy and gradient: numba kernel
# =====================================================================================
@njit(cache=True)
def _energy_grad_kernel(X, R, Y, theta, Wk, cf, ff, ff_on, links, L, L_f, d0, W_ff, c1,
                        ff_factor, al_factor, want_grad, gX, gY, gth, out):
    """Energy terms (out[0] cell-fibre, out[1] fibre-fibre, out[2] alignment) and, when
    want_grad, the gradient accumulated into gX, gY, gth (which must be zeroed by the caller).
    out[3] counts the elementary terms inside their support."""
    half = 0.5 * L_f
    m = Y.shape[0]
    n = X.shape[0]
    ox = np.empty(m)
    oy = np.empty(m)
    for k in range(m):
        ox[k] = math.cos(theta[k])
        oy[k] = math.sin(theta[k])
    gc = np.empty(n)
    for i in range(n):
        de = d0 + R[i]
        gc[i] = 2.0 * math.sqrt(half * half + de * de)
    g_ff = 2.0 * math.sqrt(half * half + 4.0 * d0 * d0)
    a2_ff = 0.25 * g_ff * g_ff
    s_ff = ff_factor * W_ff / g_ff
    e_cf = 0.0
    e_ff = 0.0
    e_al = 0.0
    n_in = 0
    # ---- cell-fibre: W(X_i, Y_k, theta_k, d0 + R_i, W~_k)
    for p in range(cf.shape[0]):
        i = cf[p, 0]
        k = cf[p, 1]
        rx = X[i, 0] - Y[k, 0]
        ry = X[i, 1] - Y[k, 1]
        rx -= L * math.floor(rx / L + 0.5)
        ry -= L * math.floor(ry / L + 0.5)
        g = gc[i]
        if rx * rx + ry * ry > 0.25 * g * g:
            continue
        ex = half * ox[k]
        ey = half * oy[k]
        px = rx + ex
        py = ry + ey
        qx = rx - ex
        qy = ry - ey
        npl = math.sqrt(px * px + py * py)
        nmi = math.sqrt(qx * qx + qy * qy)
        d = npl + nmi
        if d > g:
            continue
        s = Wk[k] / g
        e_cf += s * (g - d)
        n_in += 1
        if want_grad:
            upx = px / npl if npl > 0.0 else 0.0
            upy = py / npl if npl > 0.0 else 0.0
            umx = qx / nmi if nmi > 0.0 else 0.0
            umy = qy / nmi if nmi > 0.0 else 0.0
            fx = s * (upx + umx)
            fy = s * (upy + umy)
            gX[i, 0] -= fx
            gX[i, 1] -= fy
            gY[k, 0] += fx
            gY[k, 1] += fy
            gth[k] -= s * half * (-(upx - umx) * oy[k] + (upy - umy) * ox[k])
    # ---- fibre-fibre: W(Y_k; fibre f) + W(Y_f; fibre k)
    for p in range(ff.shape[0]):
        if ff_on[p] == 0:
            continue
        k = ff[p, 0]
        f = ff[p, 1]
        rx = Y[k, 0] - Y[f, 0]
        ry = Y[k, 1] - Y[f, 1]
        rx -= L * math.floor(rx / L + 0.5)
        ry -= L * math.floor(ry / L + 0.5)
        if rx * rx + ry * ry > a2_ff:
            continue
        # term A: point Y_k, fibre f (r = Y_k - Y_f)
        ex = half * ox[f]
        ey = half * oy[f]
        px = rx + ex
        py = ry + ey
        qx = rx - ex
        qy = ry - ey
        npl = math.sqrt(px * px + py * py)
        nmi = math.sqrt(qx * qx + qy * qy)
        d = npl + nmi
        if d <= g_ff:
            e_ff += s_ff * (g_ff - d)
            n_in += 1
            if want_grad:
                upx = px / npl if npl > 0.0 else 0.0
                upy = py / npl if npl > 0.0 else 0.0
                umx = qx / nmi if nmi > 0.0 else 0.0
                umy = qy / nmi if nmi > 0.0 else 0.0
                fx = s_ff * (upx + umx)
                fy = s_ff * (upy + umy)
                gY[k, 0] -= fx
                gY[k, 1] -= fy
                gY[f, 0] += fx
                gY[f, 1] += fy
                gth[f] -= s_ff * half * (-(upx - umx) * oy[f] + (upy - umy) * ox[f])
        # term B: point Y_f, fibre k (r = Y_f - Y_k = -r)
        ex = half * ox[k]
        ey = half * oy[k]
        px = -rx + ex
        py = -ry + ey
        qx = -rx - ex
        qy = -ry - ey
        npl = math.sqrt(px * px + py * py)
        nmi = math.sqrt(qx * qx + qy * qy)
        d = npl + nmi
        if d <= g_ff:
            e_ff += s_ff * (g_ff - d)
            n_in += 1
            if want_grad:
                upx = px / npl if npl > 0.0 else 0.0
                upy = py / npl if npl > 0.0 else 0.0
                umx = qx / nmi if nmi > 0.0 else 0.0
                umy = qy / nmi if nmi > 0.0 else 0.0
                fx = s_ff * (upx + umx)
                fy = s_ff * (upy + umy)
                gY[f, 0] -= fx
                gY[f, 1] -= fy
                gY[k, 0] += fx
                gY[k, 1] += fy
                gth[k] -= s_ff * half * (-(upx - umx) * oy[k] + (upy - umy) * ox[k])
    # ---- alignment: c1 sin^2(theta_k - theta_m) per link
    ca = al_factor * c1
    for p in range(links.shape[0]):
        k = links[p, 0]
        mm = links[p, 1]
        dth = theta[k] - theta[mm]
        sn = math.sin(dth)
        e_al += ca * sn * sn
        if want_grad:
            gd = ca * math.sin(2.0 * dth)
            gth[k] += gd
            gth[mm] -= gd
    out[0] = e_cf
    out[1] = e_ff
    out[2] = e_al
    out[3] = n_in


def _factors(params: Params):
    if params.pair_count == "ordered":
        return 2.0, 2.0
    if params.pair_count == "unordered":
        return 1.0, 1.0
    raise ValueError(f"params.pair_count must be 'unordered' or 'ordered', got {params.pair_count!r}")


def _strengths(tissue: Tissue, params: Params) -> np.ndarray:
    Wk = tissue.W_cell
    if len(Wk) and not np.all(np.isfinite(Wk)):
        return cell_fiber_strength(tissue, params)
    return Wk


def _eval(X, R, Y, theta, Wk, pairs, L, params: Params, nl: NeighbourLists, want_grad: bool):
    ff_factor, al_factor = _factors(params)
    ff_on = nl.fibre_fibre_active(pairs, params.repel_linked)
    gX = np.zeros_like(X)
    gY = np.zeros_like(Y)
    gth = np.zeros_like(theta)
    out = np.zeros(4)
    _energy_grad_kernel(X, R, Y, theta, Wk, nl.cell_fibre, nl.fibre_fibre, ff_on, pairs, L,
                        params.L_f, params.d0, params.W_ff, params.c1, ff_factor, al_factor,
                        want_grad, gX, gY, gth, out)
    return out, gX, gY, gth


def energy_terms(tissue: Tissue, params: Params, nl: NeighbourLists | None = None) -> dict:
    """The three parts of the energy: {'cell_fibre', 'fibre_fibre', 'alignment', 'total',
    'terms_in_support'}."""
    nl = update_neighbour_lists(nl, tissue, params)
    out, *_ = _eval(tissue.X, tissue.R, tissue.Y, tissue.theta, _strengths(tissue, params), tissue.pairs,
                    tissue.box_length, params, nl, False)
    return {"cell_fibre": out[0], "fibre_fibre": out[1], "alignment": out[2],
            "total": out[0] + out[1] + out[2], "terms_in_support": int(out[3])}


def energy(tissue: Tissue, params: Params, nl: NeighbourLists | None = None) -> float:
    """Mechanical energy W(C, F) = W_pot(C, F) + W_al(F) (paper eq. pot).

    ``nl`` is reused when still valid and rebuilt in place otherwise. NaN entries of
    ``tissue.W_cell`` are replaced by :func:`cell_fiber_strength` for this evaluation."""
    nl = update_neighbour_lists(nl, tissue, params)
    out, *_ = _eval(tissue.X, tissue.R, tissue.Y, tissue.theta, _strengths(tissue, params), tissue.pairs,
                    tissue.box_length, params, nl, False)
    return float(out[0] + out[1] + out[2])


def energy_and_gradient(tissue: Tissue, params: Params, nl: NeighbourLists | None = None):
    """(W, dW/dX (n,2), dW/dY (m,2), dW/dtheta (m,)) with, inside each support (model-notes 3.2),
    r = X - Y, u+- = (r +- L_f/2 omega)/|r +- L_f/2 omega|:

        dW/dX = -(W~/g)(u+ + u-),  dW/dY = +(W~/g)(u+ + u-),
        dW/dtheta = -(W~/g)(L_f/2)(u+ - u-) . omega_perp,
        d/dtheta_k [c1 sin^2(theta_k - theta_m)] = c1 sin(2(theta_k - theta_m)).

    At a fibre tip (|r +- L_f/2 omega| = 0) the corresponding unit vector is taken as 0."""
    nl = update_neighbour_lists(nl, tissue, params)
    out, gX, gY, gth = _eval(tissue.X, tissue.R, tissue.Y, tissue.theta, _strengths(tissue, params),
                             tissue.pairs, tissue.box_length, params, nl, True)
    return float(out[0] + out[1] + out[2]), gX, gY, gth


# =====================================================================================
# energy and gradient: NumPy reference over all pairs
# =====================================================================================
def elementary_potential(X, Y, theta, d0, W_tilde, L_f):
    """W(X, Y, theta, d0, W~) of paper eq. (Wrep), vectorised over broadcastable inputs (no
    periodicity): W~/g (g - d) where d = |X-Y+L_f/2 omega| + |X-Y-L_f/2 omega| <= g = 2 sqrt(L_f^2/4+d0^2)."""
    X = np.asarray(X, float)
    Y = np.asarray(Y, float)
    W, *_ = _elementary_reference(X - Y, np.asarray(theta, float), 2.0 * np.sqrt(0.25 * L_f**2 + np.asarray(d0) ** 2),
                                  np.asarray(W_tilde, float), L_f)
    return W


def _elementary_reference(r, theta, g, Wt, L_f):
    """W and its gradients w.r.t. X, Y, theta for difference vectors r = X - Y (..., 2)."""
    e = 0.5 * L_f * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    e = np.broadcast_to(e, r.shape)
    rp = r + e
    rm = r - e
    npl = np.linalg.norm(rp, axis=-1)
    nmi = np.linalg.norm(rm, axis=-1)
    d = npl + nmi
    inside = d <= g
    s = np.where(inside, Wt / g, 0.0)
    W = s * (g - d)
    with np.errstate(invalid="ignore", divide="ignore"):
        up = np.where((npl > 0)[..., None], rp / npl[..., None], 0.0)
        um = np.where((nmi > 0)[..., None], rm / nmi[..., None], 0.0)
    dX = -s[..., None] * (up + um)
    perp = np.stack([-np.sin(theta), np.cos(theta)], axis=-1)
    dth = -s * 0.5 * L_f * np.sum((up - um) * perp, axis=-1)
    return W, dX, -dX, dth


def energy_and_gradient_reference(tissue: Tissue, params: Params, chunk: int = 200_000):
    """Slow NumPy twin of :func:`energy_and_gradient`: every cell-fibre pair and every fibre pair
    k < f, no neighbour lists, no cut-off other than the supports themselves."""
    L = tissue.box_length
    X, R, Y, th = tissue.X, tissue.R, tissue.Y, tissue.theta
    Wk = tissue.W_cell
    if len(Wk) and not np.all(np.isfinite(Wk)):
        Wk = cell_fiber_strength_reference(tissue, params)
    n, m = len(X), len(Y)
    ff_factor, al_factor = _factors(params)
    gX = np.zeros((n, 2))
    gY = np.zeros((m, 2))
    gth = np.zeros(m)
    W = 0.0
    # cell-fibre
    I, K = np.divmod(np.arange(n * m), max(m, 1))
    for sl in range(0, len(I), chunk):
        i, k = I[sl:sl + chunk], K[sl:sl + chunk]
        r = minimal_image(X[i] - Y[k], L)
        g = 2.0 * np.sqrt(0.25 * params.L_f**2 + (params.d0 + R[i]) ** 2)
        w, dX, dY, dth = _elementary_reference(r, th[k], g, Wk[k], params.L_f)
        W += w.sum()
        np.add.at(gX, i, dX)
        np.add.at(gY, k, dY)
        np.add.at(gth, k, dth)
    # fibre-fibre
    kk, ff = np.triu_indices(m, k=1)
    if not params.repel_linked and tissue.n_links:
        linked = set(map(tuple, tissue.pairs.tolist()))
        keep = np.array([(a, b) not in linked for a, b in zip(kk.tolist(), ff.tolist())], bool)
        kk, ff = kk[keep], ff[keep]
    g_ff = 2.0 * np.sqrt(0.25 * params.L_f**2 + (2.0 * params.d0) ** 2)
    Wt = ff_factor * params.W_ff
    for sl in range(0, len(kk), chunk):
        k, f = kk[sl:sl + chunk], ff[sl:sl + chunk]
        r = minimal_image(Y[k] - Y[f], L)
        # W(Y_k; fibre f)
        w, dP, dF, dth = _elementary_reference(r, th[f], g_ff, Wt, params.L_f)
        W += w.sum()
        np.add.at(gY, k, dP)
        np.add.at(gY, f, dF)
        np.add.at(gth, f, dth)
        # W(Y_f; fibre k)
        w, dP, dF, dth = _elementary_reference(-r, th[k], g_ff, Wt, params.L_f)
        W += w.sum()
        np.add.at(gY, f, dP)
        np.add.at(gY, k, dF)
        np.add.at(gth, k, dth)
    # alignment
    if tissue.n_links:
        k, mm = tissue.pairs[:, 0], tissue.pairs[:, 1]
        dth = th[k] - th[mm]
        ca = al_factor * params.c1
        W += np.sum(ca * np.sin(dth) ** 2)
        np.add.at(gth, k, ca * np.sin(2 * dth))
        np.add.at(gth, mm, -ca * np.sin(2 * dth))
    return float(W), gX, gY, gth


# =====================================================================================
# cell-fibre strength law W~_k
# =====================================================================================
@njit(cache=True)
def _nematic_sums(theta, pairs, c, s, cnt):
    m = theta.shape[0]
    c2 = np.empty(m)
    s2 = np.empty(m)
    for k in range(m):
        c2[k] = math.cos(2.0 * theta[k])
        s2[k] = math.sin(2.0 * theta[k])
        c[k] = c2[k]
        s[k] = s2[k]
        cnt[k] = 1
    for p in range(pairs.shape[0]):
        k = pairs[p, 0]
        f = pairs[p, 1]
        c[k] += c2[f]
        s[k] += s2[f]
        cnt[k] += 1
        c[f] += c2[k]
        s[f] += s2[k]
        cnt[f] += 1


def cell_fiber_strength(tissue: Tissue, params: Params) -> np.ndarray:
    """Cell-fibre strength W~_k in [W0, W1] (model-notes sec. 3.3; the paper defers to
    Peurichard2017):

        B_k = {m : |Y_m - Y_k| <= r_al} (k included),
        S_k = |sum_{m in B_k} exp(2 i theta_m)| / |B_k| = 2 lambda+_k - 1,
        W~_k = W0 + (W1 - W0) S_k,   and W~_k = W0 when |B_k| < al_min_neighbours.

    ``params.W_cell_law == "constant"`` gives W~_k = W0. Numba sums over
    :func:`~ecmfate.neighbours.pairs_within`; twin: :func:`cell_fiber_strength_reference`."""
    m = tissue.n_fibers
    if params.W_cell_law == "constant" or m == 0:
        return np.full(m, float(params.W0))
    pairs = pairs_within(wrap_positions(tissue.Y, tissue.box_length), tissue.box_length, params.r_al)
    c = np.empty(m)
    s = np.empty(m)
    cnt = np.empty(m, np.int64)
    _nematic_sums(np.ascontiguousarray(tissue.theta, np.float64), pairs, c, s, cnt)
    S = np.minimum(np.hypot(c, s) / cnt, 1.0)
    return np.where(cnt >= params.al_min_neighbours, params.W0 + (params.W1 - params.W0) * S, float(params.W0))


def cell_fiber_strength_reference(tissue: Tissue, params: Params) -> np.ndarray:
    """NumPy twin of :func:`cell_fiber_strength` from the full distance matrix."""
    m = tissue.n_fibers
    if params.W_cell_law == "constant" or m == 0:
        return np.full(m, float(params.W0))
    d = minimal_image(tissue.Y[:, None, :] - tissue.Y[None, :, :], tissue.box_length)
    B = np.hypot(d[..., 0], d[..., 1]) <= params.r_al
    z = np.exp(2j * tissue.theta)
    cnt = B.sum(1)
    S = np.minimum(np.abs(B @ z) / cnt, 1.0)
    return np.where(cnt >= params.al_min_neighbours, params.W0 + (params.W1 - params.W0) * S, float(params.W0))


# =====================================================================================
# constraints and their projection
# =====================================================================================
@njit(cache=True)
def _cell_overlaps(X, R, cc, L):
    """max over the listed pairs of (R_i + R_j - |X_i - X_j|)^+ / (R_i + R_j)."""
    worst = 0.0
    for p in range(cc.shape[0]):
        i = cc[p, 0]
        j = cc[p, 1]
        dx = X[j, 0] - X[i, 0]
        dy = X[j, 1] - X[i, 1]
        dx -= L * math.floor(dx / L + 0.5)
        dy -= L * math.floor(dy / L + 0.5)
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
            dx -= L * math.floor(dx / L + 0.5)
            dy -= L * math.floor(dy / L + 0.5)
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
def _link_errors_max(Y, theta, links, ell, L):
    worst = 0.0
    for p in range(links.shape[0]):
        k = links[p, 0]
        m = links[p, 1]
        dx = Y[k, 0] - Y[m, 0]
        dy = Y[k, 1] - Y[m, 1]
        dx -= L * math.floor(dx / L + 0.5)
        dy -= L * math.floor(dy / L + 0.5)
        px = dx + ell[p, 0] * math.cos(theta[k]) - ell[p, 1] * math.cos(theta[m])
        py = dy + ell[p, 0] * math.sin(theta[k]) - ell[p, 1] * math.sin(theta[m])
        e = math.sqrt(px * px + py * py)
        if e > worst:
            worst = e
    return worst


@njit(cache=True)
def _project_links_kernel(Y, theta, links, ell, L, w_th, tol, max_sweeps):
    """Nonlinear Gauss-Seidel (SHAKE) on Psi_km = 0. With q = (Y_k, theta_k, Y_m, theta_m),
    J = dPsi/dq = [I, ell_km omega_k_perp, -I, -ell_mk omega_m_perp] and mobility weights
    M = diag(1, 1, w_th, 1, 1, w_th), each link is corrected by dq = -M J^T (J M J^T)^-1 Psi.
    Sweeps until max |Psi| <= tol. Returns (sweeps, final max |Psi|)."""
    sweeps = 0
    worst = _link_errors_max(Y, theta, links, ell, L)
    while worst > tol and sweeps < max_sweeps:
        sweeps += 1
        for p in range(links.shape[0]):
            k = links[p, 0]
            m = links[p, 1]
            a = ell[p, 0]
            b = ell[p, 1]
            ckx = math.cos(theta[k])
            cky = math.sin(theta[k])
            cmx = math.cos(theta[m])
            cmy = math.sin(theta[m])
            dx = Y[k, 0] - Y[m, 0]
            dy = Y[k, 1] - Y[m, 1]
            dx -= L * math.floor(dx / L + 0.5)
            dy -= L * math.floor(dy / L + 0.5)
            px = dx + a * ckx - b * cmx
            py = dy + a * cky - b * cmy
            if px == 0.0 and py == 0.0:
                continue
            # perpendiculars
            pkx, pky = -cky, ckx
            pmx, pmy = -cmy, cmx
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
        worst = _link_errors_max(Y, theta, links, ell, L)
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


def _project(X, R, Y, theta, pairs, ell, L, params: Params, nl: NeighbourLists):
    """Project (in place) onto the constraints, rebuilding the lists when cells moved too far.
    Returns (sweeps, max relative overlap, max |Psi| / L_f)."""
    w_th = params.solver_theta_factor
    sweeps = 0
    if len(pairs):
        s, le = _project_links_kernel(Y, theta, pairs, ell, L, w_th, params.link_tol * params.L_f,
                                      params.solver_projection_iter)
        sweeps += s
    else:
        le = 0.0
    for _ in range(100):
        if not nl.is_valid(X, Y, R, L, params):
            _rebuild(nl, X, Y, R, L, params)
        s, ov = _project_cells_kernel(X, R, nl.cell_cell, L, params.overlap_tol, params.solver_projection_iter)
        sweeps += s
        if nl.is_valid(X, Y, R, L, params):
            break
        # cells moved by more than the skin during the sweeps: rebuild and go on
    else:
        _rebuild(nl, X, Y, R, L, params)
        ov = _cell_overlaps(X, R, nl.cell_cell, L)
    return sweeps, ov, le / params.L_f


def project_constraints(tissue: Tissue, params: Params, nl: NeighbourLists | None = None) -> Tissue:
    """A copy of ``tissue`` projected onto the constraints by the Gauss-Seidel sweeps of
    :func:`relax` (no energy involved)."""
    t = tissue.copy()
    nl = update_neighbour_lists(nl, t, params)
    _project(t.X, t.R, t.Y, t.theta, t.pairs, t.ell, t.box_length, params, nl)
    return t.canonicalise()


# =====================================================================================
# the minimiser
# =====================================================================================
@dataclass
class RelaxInfo:
    """Outcome of :func:`relax`. ``converged`` is True when the energy stalled (or no step length
    decreased it) before ``solver_max_iter``; the constraint tolerances hold in every returned
    state (otherwise :class:`RelaxError` is raised)."""

    iterations: int
    energy_start: float
    energy: float
    max_overlap: float
    max_link_error: float
    neighbour_rebuilds: int
    converged: bool
    backtracks: int = 0
    projection_sweeps: int = 0
    step_scale: float = 1.0
    neighbour_lists: NeighbourLists | None = field(default=None, repr=False, compare=False)


@njit(cache=True)
def _trial_step(X, Y, th, gX, gY, gth, tau, tau_th, max_step, half_Lf, Xt, Yt, tht):
    """Xt = X - tau gX etc., each agent's displacement capped at max_step (for fibres: the
    centre displacement and the tip displacement half_Lf |dtheta| separately)."""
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
    return all(np.all(np.isfinite(a)) for a in arrays)


def relax(tissue: Tissue, params: Params, nl: NeighbourLists | None = None) -> tuple[Tissue, RelaxInfo]:
    """Constrained minimum of W (paper eq. argmin) near the current configuration:

        (C, F) = argmin_{Phi <= 0, Psi = 0} W(C, F).

    Projected gradient with Armijo backtracking (see the module docstring). From an infeasible
    state the first projection restores the constraints; from a feasible one the energy never
    increases. The cell-fibre strengths ``tissue.W_cell`` are kept frozen; if any is NaN all are
    computed by :func:`cell_fiber_strength` first (and returned in the new tissue).

    ``nl`` (optional) is reused and updated in place; the lists used are returned in
    ``info.neighbour_lists`` for the next call. Returns a new, canonicalised tissue and a
    :class:`RelaxInfo`. Raises :class:`RelaxError` on NaN/inf, or when the constraints are
    still violated beyond ``overlap_tol`` / ``link_tol`` at the end."""
    if not _finite(tissue.X, tissue.R, tissue.Y, tissue.theta, tissue.ell):
        raise RelaxError("relax: non-finite (NaN/inf) cell or fibre coordinates, radii or link abscissae in the input")
    t = tissue.copy()
    L = t.box_length
    if t.n_fibers and not np.all(np.isfinite(t.W_cell)):
        t.W_cell = cell_fiber_strength(t, params)
    Wk = t.W_cell
    pairs, ell, R = t.pairs, t.ell, t.R
    rebuilds0 = nl.rebuilds if nl is not None else 0
    nl = update_neighbour_lists(nl, t, params)
    e0, *_ = _eval(t.X, R, t.Y, t.theta, Wk, pairs, L, params, nl, False)
    energy_start = float(e0.sum() - e0[3])
    X, Y, th = t.X, t.Y, t.theta
    sweeps, ov, le = _project(X, R, Y, th, pairs, ell, L, params, nl)
    out, gX, gY, gth = _eval(X, R, Y, th, Wk, pairs, L, params, nl, True)
    E = float(out[0] + out[1] + out[2])
    if not (math.isfinite(E) and _finite(X, Y, th)):
        raise RelaxError(f"relax: energy or positions became non-finite after the initial projection (W = {E})")
    tau0 = params.solver_step
    tau_th_factor = params.solver_theta_factor
    max_step = params.solver_max_step
    half_Lf = 0.5 * params.L_f
    scale_max = getattr(params, "solver_step_max_factor", 1.0)
    scale_min = getattr(params, "solver_min_step_factor", 2.0**-20)
    sigma = 1e-4
    scale = 1.0
    Xt = np.empty_like(X)
    Yt = np.empty_like(Y)
    tht = np.empty_like(th)
    iterations = 0
    backtracks = 0
    converged = False
    while iterations < params.solver_max_iter:
        iterations += 1
        accepted = False
        first = True
        while scale >= scale_min:
            tau = tau0 * scale
            _trial_step(X, Y, th, gX, gY, gth, tau, tau * tau_th_factor, max_step, half_Lf, Xt, Yt, tht)
            s_, ov_t, le_t = _project(Xt, R, Yt, tht, pairs, ell, L, params, nl)
            out_t, gXt, gYt, gtht = _eval(Xt, R, Yt, tht, Wk, pairs, L, params, nl, True)
            Et = float(out_t[0] + out_t[1] + out_t[2])
            if not (math.isfinite(Et) and _finite(Xt, Yt, tht)):
                raise RelaxError(f"relax: energy or positions became non-finite at iteration {iterations} "
                                 f"(W = {Et}, step {tau:.3g})")
            sweeps += s_
            slope = _directional(X, Y, th, Xt, Yt, tht, gX, gY, gth, L)
            if Et < E and Et <= E + sigma * min(slope, 0.0) and ov_t <= params.overlap_tol \
                    and le_t <= params.link_tol:
                accepted = True
                break
            backtracks += 1
            first = False
            scale *= 0.5
        if not accepted:
            converged = True  # no step length decreases the energy: stationary at step resolution
            break
        decrease = E - Et
        X, Xt = Xt, X
        Y, Yt = Yt, Y
        th, tht = tht, th
        gX, gY, gth = gXt, gYt, gtht
        E, ov, le = Et, ov_t, le_t
        if decrease <= params.solver_energy_rtol * abs(E) + params.solver_energy_atol:
            converged = True
            break
        if first:
            scale = min(2.0 * scale, scale_max)
    t.X, t.Y, t.theta = X.copy(), Y.copy(), th.copy()
    ov, le = constraint_violations(t, params)
    if ov > params.overlap_tol or le > params.link_tol:
        raise RelaxError(
            f"relax: constraints still violated after {iterations} iterations: max relative overlap {ov:.3g} "
            f"(tol {params.overlap_tol:.3g}), max link error |Psi|/L_f {le:.3g} (tol {params.link_tol:.3g})")
    t.canonicalise()
    info = RelaxInfo(iterations=iterations, energy_start=energy_start, energy=E, max_overlap=ov,
                     max_link_error=le, neighbour_rebuilds=nl.rebuilds - rebuilds0,
                     converged=converged, backtracks=backtracks, projection_sweeps=sweeps, step_scale=scale,
                     neighbour_lists=nl)
    return t, info
