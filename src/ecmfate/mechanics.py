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

Minimiser (:func:`relax`): projected gradient with an Armijo line search. One iteration takes
a step z - tau M g (mobility M = 1 for positions, solver_theta_factor for angles; every agent's
displacement capped at solver_max_step), where g is the gradient with its component along the
link constraints removed (tangent-space projection, block-diagonal PCG over the clusters of
linked fibres), projects the trial back onto the constraints by nonlinear Gauss-Seidel sweeps
(SHAKE / position-based-dynamics style; Newton-PCG when a nearly degenerate loop of links makes
the sweeps stall), and accepts it only on sufficient decrease; otherwise tau is halved. The
descent runs on W_delta, W with the kink of every elementary term at its support boundary
rounded over a width delta = solver_kink_smoothing (a Huber function, see :func:`_term`): at
equilibrium hundreds of pairs sit exactly on a support boundary, where descent on W itself
stalls with a vanishing step. The iterate with the lowest exact W is returned. See
:func:`relax` for the stopping rule and the fixed-point (KKT) property.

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
    "link_clusters_reference", "tangent_projection_reference", "project_cells_reference",
    "project_links_gs_reference",
]


class RelaxError(RuntimeError):
    """The constrained minimisation failed (constraints still violated, or NaN/inf)."""


# =====================================================================================
# neighbour lists
# =====================================================================================
def _reach_cf(params: Params, R_max_now: float) -> float:
    """Half the major axis of the (smoothed) cell-fibre support, (g(d0 + R) + delta)/2: no
    interaction beyond it."""
    return 0.5 * (params.g(params.d0 + R_max_now) + params.solver_kink_smoothing)


def _reach_ff(params: Params) -> float:
    return 0.5 * (params.g(2.0 * params.d0) + params.solver_kink_smoothing)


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

    * ``cell_fibre`` (p, 2): (i, k) with |X_i - Y_k| <= (g(d0 + R_max) + delta)/2 + skin;
    * ``fibre_fibre`` (q, 2): (k, f), k < f, with |Y_k - Y_f| <= (g(2 d0) + delta)/2 + skin;
    * ``cell_cell`` (r, 2): (i, j), i < j, with |X_i - X_j| <= 2 R_max + skin;

    where R_max is the largest radius at build time and delta = params.solver_kink_smoothing
    (the support of the smoothed terms is at most delta larger in d). Each list is sorted
    lexicographically. The lists stay valid (contain every pair that can interact) while
    ``dX + dY + growth of the cell-fibre reach <= skin``, ``2 dY <= skin`` and
    ``2 dX + 2 growth of R_max <= skin`` (dX, dY the largest cell / fibre displacement since the
    build); :func:`update_neighbour_lists` rebuilds them when that fails. ``rebuilds`` counts
    the builds.

    The object also carries the warm start of :func:`relax`: the last step scale
    (``solver_scale``) and link multipliers (``solver_mu``, keyed by the link pairs).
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
    solver_scale: float = 1.0
    solver_mu: tuple = field(default_factory=lambda: (np.zeros((0, 2), np.int64), np.zeros((0, 2))), repr=False)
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
        dx = _max_displacement(X, self.X_ref, box_length)
        dy = _max_displacement(Y, self.Y_ref, box_length)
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
    return (params.L_f, params.d0, params.neighbour_skin, params.solver_kink_smoothing)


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
def _term(rx, ry, ox, oy, half, g, s, delta):
    """One elementary potential W(X, Y, theta, d0, W~) (paper eq. Wrep) with r = X - Y,
    omega = (ox, oy), g = g(d0), s = W~/g. Returns (W, W_delta, c, ux, uy, vt): W the paper's
    value s (g - d)^+, W_delta its smoothing (below), and the gradient of W_delta as
    dW/dX = -c (ux, uy), dW/dY = +c (ux, uy), dW/dtheta = -c vt, with (ux, uy) = u+ + u- and
    vt = (L_f/2)(u+ - u-).omega_perp (model-notes sec. 3.2).

    W_delta = s h_delta(g - d), h_delta the Huber rounding of the positive part:
    h(x) = 0 for x <= -delta, (x + delta)^2 / (4 delta) for |x| < delta, x for x >= delta.
    It equals W except within delta of the support boundary, where 0 <= W_delta - W <= s delta/4;
    delta = 0 gives W and its (one-sided, d <= g) gradient."""
    ex = half * ox
    ey = half * oy
    px = rx + ex
    py = ry + ey
    qx = rx - ex
    qy = ry - ey
    npl = math.sqrt(px * px + py * py)
    nmi = math.sqrt(qx * qx + qy * qy)
    x = g - (npl + nmi)
    if x < -delta or (delta == 0.0 and x < 0.0):
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    w = s * x if x > 0.0 else 0.0
    if x < delta:
        wd = s * (x + delta) * (x + delta) / (4.0 * delta)
        c = s * (x + delta) / (2.0 * delta)
    else:
        wd = s * x
        c = s
    ip = 1.0 / npl if npl > 0.0 else 0.0
    im = 1.0 / nmi if nmi > 0.0 else 0.0
    upx = px * ip
    upy = py * ip
    umx = qx * im
    umy = qy * im
    vt = half * ((upy - umy) * ox - (upx - umx) * oy)
    return w, wd, c, upx + umx, upy + umy, vt


@njit(cache=True)
def _energy_grad_kernel(X, R, Y, theta, Wk, cf, ff, ff_on, links, L, L_f, d0, W_ff, c1,
                        ff_factor, al_factor, delta, want_grad, gX, gY, gth, out):
    """Serial loops over the candidate pairs (fixed order: bit-identical for any thread count).

    out[0], out[1], out[2]: cell-fibre, fibre-fibre and alignment parts of W; out[3]: number of
    elementary terms inside their support; out[4]: the smoothed total W_delta (= W for delta = 0).
    When want_grad, grad W_delta is accumulated into gX, gY, gth (zeroed by the caller)."""
    half = 0.5 * L_f
    invL = 1.0 / L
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
    a2_ff = 0.25 * (g_ff + delta) * (g_ff + delta)
    s_ff = ff_factor * W_ff / g_ff
    e_cf = 0.0
    e_ff = 0.0
    e_al = 0.0
    e_sm = 0.0
    n_in = 0
    # ---- cell-fibre: W(X_i, Y_k, theta_k, d0 + R_i, W~_k)
    for p in range(cf.shape[0]):
        i = cf[p, 0]
        k = cf[p, 1]
        rx = X[i, 0] - Y[k, 0]
        ry = X[i, 1] - Y[k, 1]
        rx -= L * math.floor(rx * invL + 0.5)
        ry -= L * math.floor(ry * invL + 0.5)
        g = gc[i]
        if rx * rx + ry * ry > 0.25 * (g + delta) * (g + delta):  # support within |r| <= (g + delta)/2
            continue
        w, wd, c, ux, uy, vt = _term(rx, ry, ox[k], oy[k], half, g, Wk[k] / g, delta)
        if c == 0.0:
            continue
        e_cf += w
        e_sm += wd
        n_in += 1
        if want_grad:
            gX[i, 0] -= c * ux
            gX[i, 1] -= c * uy
            gY[k, 0] += c * ux
            gY[k, 1] += c * uy
            gth[k] -= c * vt
    # ---- fibre-fibre: W(Y_k; fibre f) + W(Y_f; fibre k), reach 2 d0, strength W~
    for p in range(ff.shape[0]):
        if ff_on[p] == 0:
            continue
        k = ff[p, 0]
        f = ff[p, 1]
        rx = Y[k, 0] - Y[f, 0]
        ry = Y[k, 1] - Y[f, 1]
        rx -= L * math.floor(rx * invL + 0.5)
        ry -= L * math.floor(ry * invL + 0.5)
        if rx * rx + ry * ry > a2_ff:
            continue
        # term A: point Y_k, fibre f (r = Y_k - Y_f)
        w, wd, c, ux, uy, vt = _term(rx, ry, ox[f], oy[f], half, g_ff, s_ff, delta)
        if c != 0.0:
            e_ff += w
            e_sm += wd
            n_in += 1
            if want_grad:
                gY[k, 0] -= c * ux
                gY[k, 1] -= c * uy
                gY[f, 0] += c * ux
                gY[f, 1] += c * uy
                gth[f] -= c * vt
        # term B: point Y_f, fibre k (r = Y_f - Y_k)
        w, wd, c, ux, uy, vt = _term(-rx, -ry, ox[k], oy[k], half, g_ff, s_ff, delta)
        if c != 0.0:
            e_ff += w
            e_sm += wd
            n_in += 1
            if want_grad:
                gY[f, 0] -= c * ux
                gY[f, 1] -= c * uy
                gY[k, 0] += c * ux
                gY[k, 1] += c * uy
                gth[k] -= c * vt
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
    out[4] = e_sm + e_al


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


def _eval(X, R, Y, theta, Wk, pairs, L, params: Params, nl: NeighbourLists, want_grad: bool, delta: float = 0.0):
    """Kernel call. Returns (out, gX, gY, gth) with out as in :func:`_energy_grad_kernel`."""
    ff_factor, al_factor = _factors(params)
    ff_on = nl.fibre_fibre_active(pairs, params.repel_linked)
    gX = np.zeros_like(X)
    gY = np.zeros_like(Y)
    gth = np.zeros_like(theta)
    out = np.zeros(5)
    _energy_grad_kernel(X, R, Y, theta, Wk, nl.cell_fibre, nl.fibre_fibre, ff_on, pairs, L,
                        params.L_f, params.d0, params.W_ff, params.c1, ff_factor, al_factor, float(delta),
                        want_grad, gX, gY, gth, out)
    return out, gX, gY, gth


def energy_terms(tissue: Tissue, params: Params, nl: NeighbourLists | None = None) -> dict:
    """The parts of the energy: {'cell_fibre', 'fibre_fibre', 'alignment', 'total' (= W),
    'smoothed' (= W_delta with delta = params.solver_kink_smoothing, the minimiser's objective),
    'terms_in_support'}."""
    nl = update_neighbour_lists(nl, tissue, params)
    out, *_ = _eval(tissue.X, tissue.R, tissue.Y, tissue.theta, _strengths(tissue, params), tissue.pairs,
                    tissue.box_length, params, nl, False, params.solver_kink_smoothing)
    return {"cell_fibre": float(out[0]), "fibre_fibre": float(out[1]), "alignment": float(out[2]),
            "total": float(out[0] + out[1] + out[2]), "smoothed": float(out[4]),
            "terms_in_support": int(out[3])}


def energy(tissue: Tissue, params: Params, nl: NeighbourLists | None = None, smoothing: float = 0.0) -> float:
    """Mechanical energy W(C, F) = W_pot(C, F) + W_al(F) (paper eqs. pot, potpot, potal, Wrep);
    with ``smoothing`` = delta > 0 the rounded W_delta of :func:`_term` instead.

    ``nl`` is reused when still valid and rebuilt in place otherwise (it must have been built
    with a reach covering ``smoothing``: use the default delta = 0 or params.solver_kink_smoothing).
    NaN entries of ``tissue.W_cell`` are replaced by :func:`cell_fiber_strength` for this evaluation."""
    _check_smoothing(smoothing, params)
    nl = update_neighbour_lists(nl, tissue, params)
    out, *_ = _eval(tissue.X, tissue.R, tissue.Y, tissue.theta, _strengths(tissue, params), tissue.pairs,
                    tissue.box_length, params, nl, False, smoothing)
    return float(out[4]) if smoothing > 0 else float(out[0] + out[1] + out[2])


def energy_and_gradient(tissue: Tissue, params: Params, nl: NeighbourLists | None = None, smoothing: float = 0.0):
    """(W, dW/dX (n,2), dW/dY (m,2), dW/dtheta (m,)) with, inside each support (model-notes 3.2),
    r = X - Y, u+- = (r +- L_f/2 omega)/|r +- L_f/2 omega|:

        dW/dX = -(W~/g)(u+ + u-),  dW/dY = +(W~/g)(u+ + u-),
        dW/dtheta = -(W~/g)(L_f/2)(u+ - u-) . omega_perp,
        d/dtheta_k [c1 sin^2(theta_k - theta_m)] = c1 sin(2(theta_k - theta_m)),

    and 0 outside (d > g). At a fibre tip (|r +- L_f/2 omega| = 0) that unit vector is taken as 0.
    With ``smoothing`` = delta > 0: W_delta and its gradient (the minimiser's objective)."""
    _check_smoothing(smoothing, params)
    nl = update_neighbour_lists(nl, tissue, params)
    out, gX, gY, gth = _eval(tissue.X, tissue.R, tissue.Y, tissue.theta, _strengths(tissue, params),
                             tissue.pairs, tissue.box_length, params, nl, True, smoothing)
    return (float(out[4]) if smoothing > 0 else float(out[0] + out[1] + out[2])), gX, gY, gth


def _check_smoothing(smoothing: float, params: Params) -> None:
    if not 0.0 <= smoothing <= params.solver_kink_smoothing and smoothing != 0.0:
        raise ValueError(f"smoothing {smoothing} must be 0 or <= params.solver_kink_smoothing "
                         f"({params.solver_kink_smoothing}), which sets the neighbour-list reach")


# =====================================================================================
# energy and gradient: NumPy reference over all pairs
# =====================================================================================
def elementary_potential(X, Y, theta, d0, W_tilde, L_f):
    """W(X, Y, theta, d0, W~) of paper eq. (Wrep), vectorised over broadcastable inputs (no
    periodicity): W~/g (g - d) if d = |X-Y+L_f/2 omega| + |X-Y-L_f/2 omega| <= g = 2 sqrt(L_f^2/4+d0^2),
    else 0."""
    X = np.asarray(X, float)
    Y = np.asarray(Y, float)
    W, *_ = _elementary_reference(X - Y, np.asarray(theta, float), 2.0 * np.sqrt(0.25 * L_f**2 + np.asarray(d0) ** 2),
                                  np.asarray(W_tilde, float), L_f)
    return W


def _elementary_reference(r, theta, g, Wt, L_f, delta=0.0):
    """(W or W_delta, dW/dX, dW/dY, dW/dtheta) for difference vectors r = X - Y (..., 2), straight
    from the formulas (NumPy)."""
    e = 0.5 * L_f * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    e = np.broadcast_to(e, r.shape)
    rp = r + e
    rm = r - e
    npl = np.linalg.norm(rp, axis=-1)
    nmi = np.linalg.norm(rm, axis=-1)
    x = g - (npl + nmi)
    s = Wt / g
    if delta == 0.0:
        W = np.where(x >= 0, s * x, 0.0)
        c = np.where(x >= 0, s, 0.0)
    else:
        shell = np.abs(x) < delta
        W = np.where(x >= delta, s * x, np.where(shell, s * (x + delta) ** 2 / (4 * delta), 0.0))
        c = np.where(x >= delta, s, np.where(shell, s * (x + delta) / (2 * delta), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        up = np.where((npl > 0)[..., None], rp / npl[..., None], 0.0)
        um = np.where((nmi > 0)[..., None], rm / nmi[..., None], 0.0)
    dX = -c[..., None] * (up + um)
    perp = np.stack([-np.sin(theta), np.cos(theta)], axis=-1)
    dth = -c * 0.5 * L_f * np.sum((up - um) * perp, axis=-1)
    return W, dX, -dX, dth


def energy_and_gradient_reference(tissue: Tissue, params: Params, smoothing: float = 0.0, chunk: int = 200_000):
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
    # cell-fibre: W(X_i, Y_k, theta_k, d0 + R_i, W~_k) for all (i, k)
    I, K = np.divmod(np.arange(n * m), max(m, 1))
    for sl in range(0, len(I), chunk):
        i, k = I[sl:sl + chunk], K[sl:sl + chunk]
        r = minimal_image(X[i] - Y[k], L)
        g = 2.0 * np.sqrt(0.25 * params.L_f**2 + (params.d0 + R[i]) ** 2)
        w, dX, dY, dth = _elementary_reference(r, th[k], g, Wk[k], params.L_f, smoothing)
        W += w.sum()
        np.add.at(gX, i, dX)
        np.add.at(gY, k, dY)
        np.add.at(gth, k, dth)
    # fibre-fibre: W(Y_k; f) + W(Y_f; k) for all k < f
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
        w, dP, dF, dth = _elementary_reference(r, th[f], g_ff, Wt, params.L_f, smoothing)
        W += w.sum()
        np.add.at(gY, k, dP)
        np.add.at(gY, f, dF)
        np.add.at(gth, f, dth)
        w, dP, dF, dth = _elementary_reference(-r, th[k], g_ff, Wt, params.L_f, smoothing)
        W += w.sum()
        np.add.at(gY, f, dP)
        np.add.at(gY, k, dF)
        np.add.at(gth, k, dth)
    # alignment: c1 sin^2(theta_k - theta_m) per link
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
def _link_error(Y, theta, links, ell, L, c):
    k = links[c, 0]
    m = links[c, 1]
    dx = Y[k, 0] - Y[m, 0]
    dy = Y[k, 1] - Y[m, 1]
    dx -= L * math.floor(dx / L + 0.5)
    dy -= L * math.floor(dy / L + 0.5)
    px = dx + ell[c, 0] * math.cos(theta[k]) - ell[c, 1] * math.cos(theta[m])
    py = dy + ell[c, 0] * math.sin(theta[k]) - ell[c, 1] * math.sin(theta[m])
    return px, py


@njit(cache=True)
def _project_links_gs(Y, theta, links, ell, L, w_th, tol, max_sweeps, starts):
    """Nonlinear Gauss-Seidel (SHAKE) on Psi_km = 0, cluster by cluster (links grouped by the
    connected components of the link graph, ``starts`` from :func:`_link_clusters`). With
    q = (Y_k, theta_k, Y_m, theta_m), J = dPsi/dq = [I, ell_km omega_k_perp, -I, -ell_mk omega_m_perp]
    and mobility weights M = diag(1, 1, w_th, 1, 1, w_th), each link in turn is corrected by
    dq = -M J^T (J M J^T)^-1 Psi; a cluster is swept until its max |Psi| <= tol (at most
    max_sweeps times). Returns (total sweeps, max |Psi|)."""
    total = 0
    worst_all = 0.0
    tol2 = tol * tol
    for q in range(starts.shape[0] - 1):
        a0 = starts[q]
        e0 = starts[q + 1]
        sweeps = 0
        while True:
            worst = 0.0
            for c in range(a0, e0):
                px, py = _link_error(Y, theta, links, ell, L, c)
                worst = max(worst, px * px + py * py)
            if worst <= tol2 or sweeps >= max_sweeps:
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


@njit(cache=True)
def _links_residual(Y, theta, links, ell, L, psi):
    """psi[c] = Psi_c (minimal image); returns max_c |Psi_c|."""
    worst = 0.0
    for c in range(links.shape[0]):
        k = links[c, 0]
        m = links[c, 1]
        dx = Y[k, 0] - Y[m, 0]
        dy = Y[k, 1] - Y[m, 1]
        dx -= L * math.floor(dx / L + 0.5)
        dy -= L * math.floor(dy / L + 0.5)
        px = dx + ell[c, 0] * math.cos(theta[k]) - ell[c, 1] * math.cos(theta[m])
        py = dy + ell[c, 0] * math.sin(theta[k]) - ell[c, 1] * math.sin(theta[m])
        psi[c, 0] = px
        psi[c, 1] = py
        e = math.sqrt(px * px + py * py)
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
def _links_sumsq(Y, theta, links, ell, L):
    s = 0.0
    for c in range(links.shape[0]):
        px, py = _link_error(Y, theta, links, ell, L, c)
        s += px * px + py * py
    return s


@njit(cache=True)
def _project_links_newton(Y, theta, links, ell, L, w_th, tol, max_newton, max_cg, starts):
    """Damped Gauss-Newton projection onto Psi = 0 in the metric M^-1, M = diag(1, 1, w_th) per
    fibre: dq = -M J^T lam with (J M J^T + eps I) lam = Psi (cluster-wise PCG to tol/10,
    eps = 1e-9 for the singular systems of redundant link loops), and the step halved until
    sum |Psi|^2 decreases; repeated until max |Psi| <= tol. Links must be grouped by cluster
    (``starts`` from :func:`_link_clusters`). Returns (newton iterations, cg iterations,
    final max |Psi|)."""
    nl = links.shape[0]
    m = Y.shape[0]
    psi = np.empty((nl, 2))
    worst = _links_residual(Y, theta, links, ell, L, psi)
    pk = np.empty((nl, 2))
    pm = np.empty((nl, 2))
    P = np.empty((nl, 3))
    lam = np.empty((nl, 2))
    vY = np.zeros((m, 2))
    vth = np.zeros(m)
    Y0 = Y.copy()
    th0 = theta.copy()
    newton = 0
    cg = 0
    while worst > tol and newton < max_newton:
        newton += 1
        _links_geometry(theta, links, ell, w_th, pk, pm, P)
        lam[:, :] = 0.0
        cg += _links_solve(links, ell, pk, pm, P, w_th, psi, lam, 0.1 * tol, max_cg, starts, vY, vth, 1e-9)
        f0 = _links_sumsq(Y, theta, links, ell, L)
        Y0[:, :] = Y
        th0[:] = theta
        alpha = 1.0
        for _ in range(30):
            _links_update(links, ell, pk, pm, lam, vY, vth, Y, theta, w_th, -alpha)
            if _links_sumsq(Y, theta, links, ell, L) < f0:
                break
            Y[:, :] = Y0
            theta[:] = th0
            alpha *= 0.5
        else:
            break  # no decrease along the Newton direction: give up (the caller checks the error)
        worst = _links_residual(Y, theta, links, ell, L, psi)
    return newton, cg, worst


@njit(cache=True)
def _tangent_links(theta, links, ell, w_th, gY, gth, mu, rtol, max_cg, starts):
    """Project the gradient onto the tangent space of the link constraints (in place):
    g <- g - J^T mu with (J M J^T) mu = J M g, so that the step -M g satisfies J (M g) = 0 up to
    the CG residual (<= rtol max_c |(J M g)_c|). mu (the link multipliers) is the initial guess
    and is returned updated. Links grouped by cluster. Returns the number of CG iterations."""
    nl = links.shape[0]
    m = gY.shape[0]
    pk = np.empty((nl, 2))
    pm = np.empty((nl, 2))
    P = np.empty((nl, 3))
    b = np.empty((nl, 2))
    _links_geometry(theta, links, ell, w_th, pk, pm, P)
    _links_JM(links, ell, pk, pm, w_th, gY, gth, b, 0, nl)
    bmax = 0.0
    for c in range(nl):
        bmax = max(bmax, math.sqrt(b[c, 0] * b[c, 0] + b[c, 1] * b[c, 1]))
    vY = np.zeros((m, 2))
    vth = np.zeros(m)
    it = _links_solve(links, ell, pk, pm, P, w_th, b, mu, rtol * bmax, max_cg, starts, vY, vth, 0.0)
    # g -= J^T mu  (the update with M = identity on g: scale theta by 1 / w_th)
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
    """Dense twin of :func:`_tangent_links`: g_T = g - J^T mu with mu the minimum-norm solution
    of (J M J^T) mu = J M g (pseudo-inverse), J = dPsi/d(Y, theta)."""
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
    mu = np.linalg.pinv(J @ (Mw[:, None] * J.T), rcond=1e-12) @ (J @ (Mw * g))
    gT = g - J.T @ mu
    return gT[:2 * m].reshape(m, 2), gT[2 * m:], mu.reshape(nl, 2)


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


def _violations(X, R, Y, theta, pairs, ell, L, params: Params, nl: NeighbourLists):
    """(max relative overlap, max |Psi| / L_f) with the current lists (valid for X)."""
    if not nl.is_valid(X, Y, R, L, params):
        _rebuild(nl, X, Y, R, L, params)
    ov = float(_cell_overlaps(X, R, nl.cell_cell, L)) if len(X) > 1 else 0.0
    le = float(_link_errors_max(Y, theta, pairs, ell, L)) / params.L_f if len(pairs) else 0.0
    return ov, le


def _project(X, R, Y, theta, pairs, ell, L, params: Params, nl: NeighbourLists, starts, initial: bool = False):
    """Project (in place) onto the constraints, to solver_projection_tol_factor times the
    tolerances: links by Gauss-Seidel sweeps, then Newton-PCG if the sweeps stall (redundant
    link loops); cells by Gauss-Seidel sweeps, rebuilding the lists when cells moved too far.
    Returns (GS sweeps + Newton-CG iterations, max relative overlap, max |Psi| / L_f)."""
    w_th = params.solver_theta_factor
    f = params.solver_projection_tol_factor
    work = 0
    le = 0.0
    if len(pairs):
        tol_l = f * params.link_tol * params.L_f
        le = _link_errors_max(Y, theta, pairs, ell, L)
        if le > params.solver_projection_trigger * params.link_tol * params.L_f:
            s, le = _project_links_gs(Y, theta, pairs, ell, L, w_th, tol_l, params.solver_gs_sweeps, starts)
            work += s
        # Newton only when Gauss-Seidel stalls above the tolerance (or, for the start, the trigger):
        # on a nearly degenerate link loop it may move the fibres far
        if le > (params.solver_projection_trigger if initial else 1.0) * params.link_tol * params.L_f:
            nn, cg, le = _project_links_newton(Y, theta, pairs, ell, L, w_th, tol_l,
                                               params.solver_projection_iter, params.solver_cg_max_iter, starts)
            work += nn + cg
    tol_c = f * params.overlap_tol
    ov = 0.0
    for _ in range(100):
        if not nl.is_valid(X, Y, R, L, params):
            _rebuild(nl, X, Y, R, L, params)
        s, ov = _project_cells_kernel(X, R, nl.cell_cell, L, tol_c, params.solver_projection_iter)
        work += s
        if nl.is_valid(X, Y, R, L, params):
            break
        # cells moved by more than the skin during the sweeps: rebuild and go on
    else:
        _rebuild(nl, X, Y, R, L, params)
        ov = _cell_overlaps(X, R, nl.cell_cell, L)
    return work, ov, le / params.L_f


def project_constraints(tissue: Tissue, params: Params, nl: NeighbourLists | None = None) -> Tissue:
    """A copy of ``tissue`` projected onto the constraints by the sweeps of :func:`relax`
    (no energy involved), canonicalised."""
    t = tissue.copy()
    nl = update_neighbour_lists(nl, t, params)
    order, starts = _link_clusters(t.pairs, t.n_fibers)
    pairs, ell = t.pairs[order], t.ell[order]
    _project(t.X, t.R, t.Y, t.theta, pairs, ell, t.box_length, params, nl, starts, initial=True)
    return t.canonicalise()


# =====================================================================================
# the minimiser
# =====================================================================================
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

