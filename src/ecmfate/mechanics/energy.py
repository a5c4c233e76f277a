"""The energy W = W_pot + W_al and its gradient (paper eqs. pot, potpot, potal, Wrep): the numba
kernel over the neighbour lists and its NumPy twin over all pairs.

    W(X, Y, theta, d0, W~) = W~/g(d0) (g(d0) - d(X, Y, theta))  if d <= g(d0), else 0
    d(X, Y, theta) = |X - Y + L_f/2 omega(theta)| + |X - Y - L_f/2 omega(theta)|
    g(d0) = 2 sqrt(L_f^2/4 + d0^2)
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..params import Params
from ..state import Tissue, minimal_image
from .neighbour_lists import NeighbourLists, update_neighbour_lists
from .periodic import image_scaled
from .strength import cell_fiber_strength, cell_fiber_strength_reference


@njit(cache=True, error_model="numpy")
def _term(rx, ry, ox, oy, half, g, s, delta):
    """One elementary potential W(X, Y, theta, d0, W~) (paper eq. Wrep) with r = X - Y,
    omega = (ox, oy), g = g(d0), s = W~/g. Returns (W, W_delta, c, ux, uy, vt): W the paper's
    value s (g - d)^+, W_delta its smoothing (below), and the gradient of W_delta as
    dW/dX = -c (ux, uy), dW/dY = +c (ux, uy), dW/dtheta = -c vt, with (ux, uy) = u+ + u- and
    vt = (L_f/2)(u+ - u-).omega_perp (model-notes sec. 3.2).

    W_delta = s h_delta(g - d), h_delta the Huber rounding of the positive part:
    h(x) = 0 for x <= -delta, (x + delta)^2 / (4 delta) for |x| < delta, x for x >= delta.
    It equals W except within delta of the support boundary, where 0 <= W_delta - W <= s delta/4;
    delta = 0 gives W and its (one-sided, d <= g) gradient.

    Written without early exits (every branch a select, divisions in NumPy's error model, whose
    quotients are the same; a quotient that would have raised is never selected), so that the
    loop of :func:`_terms_block` over many terms compiles to SIMD code; each returned number is
    the same, bit for bit, as the branching form's (tests/test_kernel_shortcuts.py)."""
    ex = half * ox
    ey = half * oy
    px = rx + ex
    py = ry + ey
    qx = rx - ex
    qy = ry - ey
    npl = math.sqrt(px * px + py * py)
    nmi = math.sqrt(qx * qx + qy * qy)
    x = g - (npl + nmi)
    outside = x < -delta or (delta == 0.0 and x < 0.0)
    band = x < delta
    w = s * x if x > 0.0 else 0.0
    wd = s * (x + delta) * (x + delta) / (4.0 * delta) if band else s * x
    c = s * (x + delta) / (2.0 * delta) if band else s
    ip = 1.0 / npl if npl > 0.0 else 0.0
    im = 1.0 / nmi if nmi > 0.0 else 0.0
    upx = px * ip
    upy = py * ip
    umx = qx * im
    umy = qy * im
    vt = half * ((upy - umy) * ox - (upx - umx) * oy)
    if outside:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return w, wd, c, upx + umx, upy + umy, vt


#: candidate terms per block of the energy kernel (:func:`_energy_grad_kernel`)
TERM_BLOCK = 256


@njit(cache=True, error_model="numpy")
def _terms_block(nb, rx, ry, ox, oy, g, sw, half, delta, w, wd, c, ux, uy, vt):
    """:func:`_term` of the first ``nb`` candidates of a block (r = (rx, ry), omega = (ox, oy),
    g, s = sw / g per candidate) into w, wd, c, ux, uy, vt: a loop without branches or scatter,
    which the compiler vectorises (4 terms per instruction with AVX2)."""
    for j in range(nb):
        w[j], wd[j], c[j], ux[j], uy[j], vt[j] = _term(rx[j], ry[j], ox[j], oy[j], half, g[j], sw[j] / g[j], delta)


@njit(cache=True, inline="always")
def _push(nb, rx, ry, ox, oy, a, b, brx, bry, box, boy, ia, ib):
    """Put a candidate term (r, omega, its point a and fibre b) at row nb of a block; returns nb + 1."""
    brx[nb] = rx
    bry[nb] = ry
    box[nb] = ox
    boy[nb] = oy
    ia[nb] = a
    ib[nb] = b
    return nb + 1


@njit(cache=True)
def _accumulate_block(nb, w, wd, c, ux, uy, vt, ia, ib, gP, gY, gth, want_grad, e, e_sm, n_in):
    """Add the block's terms inside their support (c != 0), in block order, to the energies
    e (W) and e_sm (W_delta), the count n_in and, when want_grad, the gradient: the point ia[j]
    (a row of gP: gX for cells, gY for fibre centres) and the fibre ib[j]. Returns (e, e_sm, n_in)."""
    for j in range(nb):
        cj = c[j]
        if cj == 0.0:
            continue
        e += w[j]
        e_sm += wd[j]
        n_in += 1
        if want_grad:
            a = ia[j]
            b = ib[j]
            gP[a, 0] -= cj * ux[j]
            gP[a, 1] -= cj * uy[j]
            gY[b, 0] += cj * ux[j]
            gY[b, 1] += cj * uy[j]
            gth[b] -= cj * vt[j]
    return e, e_sm, n_in


#: relative margin of :func:`_outside_support`: a point it rejects has d - (g + delta) of at least
#: about 1e-9 (g + delta), a million times the round-off of d itself
ELLIPSE_MARGIN = 1e-8


@njit(cache=True)
def _outside_support(rx, ry, ox, oy, a2, b2):
    """True when r = X - Y lies outside the ellipse d(r) = |r + L_f/2 omega| + |r - L_f/2 omega| =
    g + delta (foci at the fibre tips, semi-axes a = (g + delta)/2 along omega and b,
    b^2 = a^2 - L_f^2/4) by more than ELLIPSE_MARGIN: u^2/a^2 + v^2/b^2 > 1 + margin with
    u = r.omega, v = r.omega_perp. Such a term is 0 (it lies beyond the smoothed support), so the
    kernel skips it without the two square roots of :func:`_term`; the margin keeps every term
    that :func:`_term` itself could count, so the energy and gradient are the same bit for bit
    (2026-12-17; the same numbers, hence no new model version)."""
    u = rx * ox + ry * oy
    v = ry * ox - rx * oy
    return u * u * b2 + v * v * a2 > a2 * b2 * (1.0 + ELLIPSE_MARGIN)


@njit(cache=True)
def _directions(theta, ox, oy):
    """ox, oy = cos theta, sin theta (each fibre's omega): computed once per configuration and shared
    by the energy kernel and the link kernels (the same numbers as their own cos / sin;
    2026-12-17)."""
    for k in range(theta.shape[0]):
        ox[k] = math.cos(theta[k])
        oy[k] = math.sin(theta[k])


def directions(theta):
    """(cos theta, sin theta) of :func:`_directions`."""
    ox = np.empty(theta.shape[0])
    oy = np.empty(theta.shape[0])
    _directions(theta, ox, oy)
    return ox, oy


@njit(cache=True, error_model="numpy")
def _energy_grad_kernel(X, R, Y, theta, ox, oy, Wk, cf, ff, ff_on, links, L, L_f, d0, W_ff, c1,
                        ff_factor, al_factor, delta, want_grad, gX, gY, gth, out):
    """Serial loops over the candidate pairs (fixed order: bit-identical for any thread count).

    out[0], out[1], out[2]: cell-fibre, fibre-fibre and alignment parts of W; out[3]: number of
    elementary terms inside their support; out[4]: the smoothed total W_delta (= W for delta = 0).
    When want_grad, grad W_delta is accumulated into gX, gY, gth (zeroed by the caller). ox, oy:
    cos theta, sin theta (:func:`_directions`).

    The pairs are taken in blocks of TERM_BLOCK candidate terms: a first loop gathers the
    difference vectors of the pairs that pass the two prefilters (the circle |r| <= (g + delta)/2
    and :func:`_outside_support`), a second evaluates their terms (:func:`_terms_block`, SIMD),
    a third adds them up in the order of the pairs (:func:`_accumulate_block`). Each sum receives
    the same terms in the same order as in a loop that evaluates every term where it finds it, so
    the numbers are the same bit for bit (tests/test_kernel_shortcuts.py); the kernel is 12-22 %
    faster on its own and about 8 % inside the minimiser's loop (2026-12-22, no new model version;
    docs/performance.md). Fibre positions and directions are read from one table
    F = (Y, cos theta, sin theta) per fibre (one 32-byte read per random access instead of four)."""
    half = 0.5 * L_f
    invL = 1.0 / L
    n = X.shape[0]
    m = Y.shape[0]
    gc = np.empty(n)
    a2c = np.empty(n)  # the squared semi-axes of each cell's (smoothed) support ellipse
    b2c = np.empty(n)
    for i in range(n):
        de = d0 + R[i]
        gc[i] = 2.0 * math.sqrt(half * half + de * de)
        a2c[i] = 0.25 * (gc[i] + delta) * (gc[i] + delta)
        b2c[i] = a2c[i] - half * half
    g_ff = 2.0 * math.sqrt(half * half + 4.0 * d0 * d0)
    a2_ff = 0.25 * (g_ff + delta) * (g_ff + delta)
    b2_ff = a2_ff - half * half
    sw_ff = ff_factor * W_ff  # s = sw / g: the strength over g of every fibre-fibre term
    F = np.empty((m, 4))
    for k in range(m):
        F[k, 0] = Y[k, 0]
        F[k, 1] = Y[k, 1]
        F[k, 2] = ox[k]
        F[k, 3] = oy[k]
    B = TERM_BLOCK
    brx = np.empty(B)  # a block: r, omega, g, sw of each candidate term, its point and fibre
    bry = np.empty(B)
    box = np.empty(B)
    boy = np.empty(B)
    bg = np.empty(B)
    bsw = np.empty(B)
    ia = np.empty(B, np.int64)
    ib = np.empty(B, np.int64)
    w = np.empty(B)  # the block's terms (:func:`_term`)
    wd = np.empty(B)
    c = np.empty(B)
    ux = np.empty(B)
    uy = np.empty(B)
    vt = np.empty(B)
    e_cf = 0.0
    e_ff = 0.0
    e_al = 0.0
    e_sm = 0.0
    n_in = 0
    # ---- cell-fibre: W(X_i, Y_k, theta_k, d0 + R_i, W~_k)
    p = 0
    while p < cf.shape[0]:
        nb = 0
        while p < cf.shape[0] and nb < B:
            i = cf[p, 0]
            k = cf[p, 1]
            p += 1
            rx = image_scaled(X[i, 0] - F[k, 0], L, invL)
            ry = image_scaled(X[i, 1] - F[k, 1], L, invL)
            if rx * rx + ry * ry > a2c[i]:  # support within |r| <= (g + delta)/2
                continue
            oxk = F[k, 2]
            oyk = F[k, 3]
            if _outside_support(rx, ry, oxk, oyk, a2c[i], b2c[i]):
                continue
            bg[nb] = gc[i]
            bsw[nb] = Wk[k]
            nb = _push(nb, rx, ry, oxk, oyk, i, k, brx, bry, box, boy, ia, ib)
        _terms_block(nb, brx, bry, box, boy, bg, bsw, half, delta, w, wd, c, ux, uy, vt)
        e_cf, e_sm, n_in = _accumulate_block(nb, w, wd, c, ux, uy, vt, ia, ib, gX, gY, gth, want_grad,
                                             e_cf, e_sm, n_in)
    # ---- fibre-fibre: W(Y_k; fibre f) + W(Y_f; fibre k), reach 2 d0, strength W~
    bg[:] = g_ff
    bsw[:] = sw_ff
    p = 0
    while p < ff.shape[0]:
        nb = 0
        while p < ff.shape[0] and nb < B - 1:  # room for both terms of a pair
            if ff_on[p] == 0:
                p += 1
                continue
            k = ff[p, 0]
            f = ff[p, 1]
            p += 1
            rx = image_scaled(F[k, 0] - F[f, 0], L, invL)
            ry = image_scaled(F[k, 1] - F[f, 1], L, invL)
            if rx * rx + ry * ry > a2_ff:
                continue
            oxf = F[f, 2]
            oyf = F[f, 3]
            oxk = F[k, 2]
            oyk = F[k, 3]
            if not _outside_support(rx, ry, oxf, oyf, a2_ff, b2_ff):  # term A: point Y_k, fibre f
                nb = _push(nb, rx, ry, oxf, oyf, k, f, brx, bry, box, boy, ia, ib)
            if not _outside_support(rx, ry, oxk, oyk, a2_ff, b2_ff):  # term B: point Y_f, fibre k
                nb = _push(nb, -rx, -ry, oxk, oyk, f, k, brx, bry, box, boy, ia, ib)
        _terms_block(nb, brx, bry, box, boy, bg, bsw, half, delta, w, wd, c, ux, uy, vt)
        e_ff, e_sm, n_in = _accumulate_block(nb, w, wd, c, ux, uy, vt, ia, ib, gY, gY, gth, want_grad,
                                             e_ff, e_sm, n_in)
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


def _eval(X, R, Y, theta, Wk, pairs, L, params: Params, nl: NeighbourLists, want_grad: bool, delta: float = 0.0,
          dirs=None):
    """Kernel call. Returns (out, gX, gY, gth) with out as in :func:`_energy_grad_kernel`. ``dirs``:
    (cos theta, sin theta) if already at hand (:func:`directions`)."""
    ff_factor, al_factor = _factors(params)
    ff_on = nl.fibre_fibre_active(pairs, params.repel_linked)
    gX = np.zeros(X.shape)
    gY = np.zeros(Y.shape)
    gth = np.zeros(theta.shape)
    out = np.zeros(5)
    ox, oy = directions(theta) if dirs is None else dirs
    _energy_grad_kernel(X, R, Y, theta, ox, oy, Wk, nl.cell_fibre, nl.fibre_fibre, ff_on, pairs, L,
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
