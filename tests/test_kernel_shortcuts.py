"""Shortcuts in the mechanics kernels that must leave every number unchanged, bit for bit
(2026-12-17, no new model version): the minimal image skipped for short differences, the
support-ellipse prefilter of the energy kernel, its terms evaluated in blocks without branches
(2026-12-22), the energy of the input computed on demand, the directions shared by the kernels,
and the link errors that the projection passes on to the merit."""

import math

import numpy as np
import pytest
from conftest import random_tissue

from ecmfate import mechanics as M
from ecmfate.mechanics.constraints import PROJECTION_TOL_FACTOR, _project
from ecmfate.mechanics.energy import (
    ELLIPSE_MARGIN,
    TERM_BLOCK,
    _energy_grad_kernel,
    _factors,
    _outside_support,
    _term,
    directions,
)
from ecmfate.mechanics.links import _link_clusters, _links_residual
from ecmfate.mechanics.neighbour_lists import update_neighbour_lists
from ecmfate.mechanics.periodic import image, image_scaled
from ecmfate.params import Params


def _image_reference(d, L):
    """The kernels' former expression, d - L floor(d / L + 1/2), elementwise."""
    return d - L * np.floor(d / L + 0.5)


@pytest.mark.parametrize("L", [12.0, 36.05551275463989, 0.7])
def test_periodic_image_equals_the_full_expression_bit_for_bit(L):
    rng = np.random.default_rng(5)
    q = 0.25 * L
    d = np.concatenate([rng.uniform(-2.5 * L, 2.5 * L, 4000), rng.uniform(-q, q, 2000),
                        [0.0, -0.0, q, -q, np.nextafter(q, 0), -np.nextafter(q, 0), 0.5 * L, -0.5 * L, L, -L,
                         1e-300, -1e-300]])
    want = _image_reference(d, L)
    got = np.array([image(x, L) for x in d])
    got_s = np.array([image_scaled(x, L, 1.0 / L) for x in d])
    assert np.array_equal(got.view(np.int64), want.view(np.int64))  # signed zeros included
    want_s = d - L * np.floor(d * (1.0 / L) + 0.5)
    assert np.array_equal(got_s.view(np.int64), want_s.view(np.int64))
    assert np.isnan(image(math.nan, L)) and np.isnan(image_scaled(math.nan, L, 1.0 / L))


def test_support_prefilter_rejects_only_terms_that_are_zero():
    """Points around the support ellipse d = g + delta of a fibre: wherever the prefilter rejects,
    the elementary term (value, smoothed value and gradient factor) is exactly 0; and it does
    reject most points outside (it is not a no-op)."""
    rng = np.random.default_rng(2)
    half = 0.6
    rejected_outside = outside = 0
    for g, delta in [(2 * math.sqrt(half**2 + 0.3**2), 0.02), (2 * math.sqrt(half**2 + 0.05**2), 0.02),
                     (2 * math.sqrt(half**2 + 0.9**2), 0.0), (2 * math.sqrt(half**2 + 0.2**2), 0.1)]:
        a2 = 0.25 * (g + delta) ** 2
        b2 = a2 - half * half
        for _ in range(20000):
            th = rng.uniform(-math.pi, math.pi)
            ox, oy = math.cos(th), math.sin(th)
            # on a ray from the centre, at a scale s of the ellipse (s = 1 on it)
            phi = rng.uniform(0, 2 * math.pi)
            s = 1.0 + rng.choice([rng.normal(0, 1e-7), rng.normal(0, 1e-3), rng.uniform(-0.3, 0.3)])
            u, v = s * math.sqrt(a2) * math.cos(phi), s * math.sqrt(b2) * math.sin(phi)
            rx, ry = u * ox - v * oy, u * oy + v * ox
            w, wd, c, *_ = _term(rx, ry, ox, oy, half, g, 3.0 / g, delta)
            if _outside_support(rx, ry, ox, oy, a2, b2):
                assert w == 0.0 and wd == 0.0 and c == 0.0, (g, delta, s)
            if s > 1.0 + 10 * ELLIPSE_MARGIN:
                outside += 1
                rejected_outside += _outside_support(rx, ry, ox, oy, a2, b2)
    assert rejected_outside == outside > 1000


def _term_branching(rx, ry, ox, oy, half, g, s, delta):
    """The elementary term as the kernel computed it until 2026-12-22 (early exits, branches), in
    Python floats (IEEE doubles, the same operations: the same bits as compiled code)."""
    ex, ey = half * ox, half * oy
    px, py, qx, qy = rx + ex, ry + ey, rx - ex, ry - ey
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
        wd, c = s * x, s
    ip = 1.0 / npl if npl > 0.0 else 0.0
    im = 1.0 / nmi if nmi > 0.0 else 0.0
    upx, upy, umx, umy = px * ip, py * ip, qx * im, qy * im
    vt = half * ((upy - umy) * ox - (upx - umx) * oy)
    return w, wd, c, upx + umx, upy + umy, vt


def _bits(values):
    return np.asarray(values, np.float64).view(np.int64)


def test_select_form_of_the_elementary_term_equals_the_branching_form_bit_for_bit():
    """Points across the support boundary and the smoothing band, on the fibre's axis, at its tips
    (|r -+ L_f/2 omega| = 0) and exactly at x = 0 and x = +-delta: every returned number equal."""
    rng = np.random.default_rng(11)
    half = 0.6
    cases = []
    for g, delta in [(2 * math.sqrt(half**2 + 0.3**2), 0.02), (2 * math.sqrt(half**2 + 0.9**2), 0.0),
                     (2 * math.sqrt(half**2 + 0.2**2), 0.1)]:
        for _ in range(4000):
            th = rng.uniform(-math.pi, math.pi)
            ox, oy = math.cos(th), math.sin(th)
            rx, ry = rng.uniform(-1.5, 1.5, 2)
            cases.append((rx, ry, ox, oy, g, delta))
        ox, oy = math.cos(0.3), math.sin(0.3)
        cases += [(half * ox, half * oy, ox, oy, g, delta), (-half * ox, -half * oy, ox, oy, g, delta),
                  (0.0, 0.0, ox, oy, g, delta)]
        for target in (0.0, delta, -delta):  # x = g - d at 0 and +-delta (up to the last bits): on
            d = g - target                      # the minor axis r = b omega_perp, d = 2 sqrt(half^2 + b^2)
            if d <= 2 * half:
                continue
            b = math.sqrt(d * d / 4 - half * half)
            for bb in (b, np.nextafter(b, 0), np.nextafter(b, 1)):
                cases.append((-bb * oy, bb * ox, ox, oy, g, delta))
    kinds = set()
    for rx, ry, ox, oy, g, delta in cases:
        s = 3.0 / g
        got = _term(rx, ry, ox, oy, half, g, s, delta)
        want = _term_branching(rx, ry, ox, oy, half, g, s, delta)
        assert np.array_equal(_bits(got), _bits(want)), (rx, ry, ox, oy, g, delta, got, want)
        kinds.add("outside" if want[2] == 0.0 else "inside" if want[2] == s else "band")
    assert kinds == {"outside", "band", "inside"}


def _kernel_per_pair(X, R, Y, theta, Wk, cf, ff, ff_on, links, L, L_f, d0, W_ff, c1, ff_factor, al_factor,
                     delta):
    """The energy kernel as it was until 2026-12-22: every term evaluated where its pair is met, in
    Python floats (the same operations, so the same bits)."""
    from ecmfate.mechanics.periodic import image_scaled

    half, invL = 0.5 * L_f, 1.0 / L
    gX, gY, gth = np.zeros_like(X), np.zeros_like(Y), np.zeros_like(theta)
    ox, oy = [math.cos(x) for x in theta], [math.sin(x) for x in theta]  # libm, as the kernels (not NumPy's SIMD)
    e = [0.0, 0.0, 0.0]
    e_sm, n_in = 0.0, 0

    def add(part, w, wd, c, ux, uy, vt, gP, a, b):
        nonlocal e_sm, n_in
        e[part] += w
        e_sm += wd
        n_in += 1
        gP[a, 0] -= c * ux
        gP[a, 1] -= c * uy
        gY[b, 0] += c * ux
        gY[b, 1] += c * uy
        gth[b] -= c * vt

    for i, k in cf:
        de = d0 + R[i]
        g = 2.0 * math.sqrt(half * half + de * de)
        a2 = 0.25 * (g + delta) * (g + delta)
        rx, ry = image_scaled(X[i, 0] - Y[k, 0], L, invL), image_scaled(X[i, 1] - Y[k, 1], L, invL)
        if rx * rx + ry * ry > a2 or _outside_support(rx, ry, ox[k], oy[k], a2, a2 - half * half):
            continue
        t = _term_branching(rx, ry, ox[k], oy[k], half, g, Wk[k] / g, delta)
        if t[2] != 0.0:
            add(0, *t, gX, i, k)
    g = 2.0 * math.sqrt(half * half + 4.0 * d0 * d0)
    a2 = 0.25 * (g + delta) * (g + delta)
    b2 = a2 - half * half
    s = ff_factor * W_ff / g
    for p, (k, f) in enumerate(ff):
        rx, ry = image_scaled(Y[k, 0] - Y[f, 0], L, invL), image_scaled(Y[k, 1] - Y[f, 1], L, invL)
        if not ff_on[p] or rx * rx + ry * ry > a2:
            continue
        for sign, a, b in ((1.0, k, f), (-1.0, f, k)):
            if _outside_support(rx, ry, ox[b], oy[b], a2, b2):
                continue
            t = _term_branching(sign * rx, sign * ry, ox[b], oy[b], half, g, s, delta)
            if t[2] != 0.0:
                add(1, *t, gY, a, b)
    ca = al_factor * c1
    for k, mm in links:
        sn = math.sin(theta[k] - theta[mm])
        e[2] += ca * sn * sn
        gd = ca * math.sin(2.0 * (theta[k] - theta[mm]))
        gth[k] += gd
        gth[mm] -= gd
    return np.array([e[0], e[1], e[2], n_in, e_sm + e[2]]), gX, gY, gth


@pytest.mark.parametrize("variant", [{}, {"pair_count": "ordered", "repel_linked": False}])
@pytest.mark.parametrize("smoothing", [0.0, 0.02])
def test_blocked_energy_kernel_equals_the_per_pair_loop_bit_for_bit(variant, smoothing):
    """A paper-size random tissue (thousands of candidate terms: many blocks of TERM_BLOCK, both
    pair loops ending inside a block) and a small one: the energies, the count and every gradient
    component of the blocked kernel equal those of the per-pair loop, bit for bit."""
    for p, n_cells in ((Params(**variant), 160), (Params(domain_area=144.0, n_fibers=177, N_omega=169, **variant),
                                                 10)):
        t = random_tissue(p, seed=3, n_cells=n_cells)
        nl = update_neighbour_lists(None, t, p)
        ff_on = nl.fibre_fibre_active(t.pairs, p.repel_linked)
        ff_factor, al_factor = _factors(p)
        args = (t.X, t.R, t.Y, t.theta)
        tail = (t.W_cell, nl.cell_fibre, nl.fibre_fibre, ff_on, t.pairs, t.box_length, p.L_f, p.d0, p.W_ff,
                p.c1, ff_factor, al_factor, smoothing)
        want = _kernel_per_pair(*args, *tail)
        got = (np.zeros(5), np.zeros_like(t.X), np.zeros_like(t.Y), np.zeros_like(t.theta))
        _energy_grad_kernel(*args, *directions(t.theta), *tail, True, got[1], got[2], got[3], got[0])
        assert want[0][3] > (4 * TERM_BLOCK if n_cells > 100 else 50)  # terms in support
        for a, b in zip(got, want):
            assert np.array_equal(_bits(a), _bits(b))


def _linked(seed=1):
    p = Params(domain_area=100.0, n_fibers=60, N_omega=100)
    t = random_tissue(p, seed=seed, n_cells=6, link_prob=0.8)
    assert t.n_links > 5
    return p, t


def test_energy_start_on_demand_equals_the_input_energy_exactly():
    p, t = _linked()
    out, info = M.relax(t, p)  # a feasible start: its energy comes with the first gradient
    assert info._energy_start is not None
    assert info.energy_start == pytest.approx(M.energy(t, p), rel=1e-12)
    grown = out.copy()  # two cells pushed into each other: the start is projected first
    grown.X[1] = grown.X[0] + [0.95 * (grown.R[0] + grown.R[1]), 0.0]
    assert M.constraint_violations(grown, p)[0] > PROJECTION_TOL_FACTOR * p.overlap_tol
    _, info2 = M.relax(grown, p)
    assert info2._energy_start is None  # not computed by the minimiser
    E = M.energy(grown, p)
    grown.Y += 0.1  # the input kept for it is a copy: changing the caller's tissue changes nothing
    assert info2.energy_start == E
    assert info2._input is None  # released once computed


@pytest.mark.parametrize("per_cluster", [False, True])
@pytest.mark.parametrize("kick", [0.0, 1e-3, 3e-2])
def test_projection_passes_on_the_link_errors_of_its_result(per_cluster, kick):
    """_project(..., psi=...) moves the agents exactly as without psi and leaves in psi the link
    errors Psi_c of the configuration it returns; its fourth value says whether a link projection
    ran (with no kick the links stay below the trigger and are not projected; with kicks they are)."""
    p, t = _linked(2)
    t, _ = M.relax(t, p)
    rng = np.random.default_rng(3)
    t.theta = t.theta + kick * rng.normal(size=t.n_fibers)
    order, starts = _link_clusters(t.pairs, t.n_fibers)
    pairs, ell = t.pairs[order], t.ell[order]
    runs = []
    for with_psi in (False, True):
        X, Y, th = t.X.copy(), t.Y.copy(), t.theta.copy()
        nl = update_neighbour_lists(None, t, p)
        psi = np.full((len(pairs), 2), np.nan) if with_psi else None
        res = _project(X, t.R, Y, th, pairs, ell, t.box_length, p, nl, starts, per_cluster=per_cluster, psi=psi)
        runs.append((res, X, Y, th, psi))
    (r0, X0, Y0, th0, _), (r1, X1, Y1, th1, psi) = runs
    assert r0 == r1
    assert np.array_equal(X0, X1) and np.array_equal(Y0, Y1) and np.array_equal(th0, th1)
    want = np.empty_like(psi)
    _links_residual(Y1, th1, pairs, ell, t.box_length, want)
    assert np.array_equal(psi, want)
    moved = r1[3]
    assert moved == bool(kick)  # no kick: the links stay below the trigger and are not projected
    if moved:
        assert not np.array_equal(th1, t.theta)
    else:  # "not moved" promises the fibres untouched (the minimiser then skips _long_projections)
        assert np.array_equal(Y1, t.Y) and np.array_equal(th1, t.theta)


def test_link_kernels_from_shared_directions_equal_their_own_trigonometry():
    """The link errors and the link geometry computed from cos / sin shared with the energy kernel
    (mechanics.energy.directions) equal those computed from theta, bit for bit."""
    from ecmfate.mechanics.energy import directions
    from ecmfate.mechanics.links import _links_residual_dirs
    from ecmfate.mechanics.tangent import NO_DIRS, _links_geometry, _links_geometry_dirs, _links_prepare

    p, t = _linked(4)
    rng = np.random.default_rng(1)
    th = t.theta + rng.normal(0, 0.3, t.n_fibers)  # off the links' manifold: errors of every size
    Y = t.Y + rng.normal(0, 0.1, t.Y.shape)
    order, starts = _link_clusters(t.pairs, t.n_fibers)
    pairs, ell = t.pairs[order], t.ell[order]
    ox, oy = directions(th)
    assert np.array_equal(ox, np.cos(th)) and np.array_equal(oy, np.sin(th))
    a, b = np.empty((len(pairs), 2)), np.empty((len(pairs), 2))
    wa = _links_residual(Y, th, pairs, ell, t.box_length, a)
    wb = _links_residual_dirs(Y, ox, oy, pairs, ell, t.box_length, b)
    assert wa == wb and np.array_equal(a, b) and wa > 0.0
    geo = [tuple(np.empty(s) for s in ((len(pairs), 2), (len(pairs), 2), (len(pairs), 3))) for _ in range(2)]
    _links_geometry(th, pairs, ell, p.solver_theta_factor, *geo[0])
    _links_geometry_dirs(ox, oy, pairs, ell, p.solver_theta_factor, *geo[1])
    assert all(np.array_equal(x, y) for x, y in zip(*geo))
    prep_own = _links_prepare(th, pairs, ell, p.solver_theta_factor, starts, 64, NO_DIRS, NO_DIRS)
    prep_dirs = _links_prepare(th, pairs, ell, p.solver_theta_factor, starts, 64, ox, oy)
    assert all(np.array_equal(x, y) for x, y in zip(prep_own, prep_dirs))


def test_finite_check_equals_numpy():
    """mechanics.minimiser._finite (a numba loop) against np.isfinite on 1-D and 2-D arrays, with a
    NaN, +inf or -inf in any position, and on empty arrays."""
    from ecmfate.mechanics.minimiser import _finite

    rng = np.random.default_rng(4)
    arrays = [rng.normal(size=n) for n in (0, 1, 7)] + [rng.normal(size=(5, 2)), np.zeros((0, 2))]
    assert _finite(*arrays)
    for bad in (np.nan, np.inf, -np.inf):
        for shape in ((6,), (4, 2)):
            for pos in range(int(np.prod(shape))):
                a = rng.normal(size=shape)
                a.reshape(-1)[pos] = bad
                assert _finite(a) is False and not np.all(np.isfinite(a))
                assert not _finite(arrays[2], a)


def test_link_clusters_kept_in_the_lists_follow_the_link_set():
    """The clusters that relax keeps in its neighbour lists (minimiser._clusters) equal those
    computed afresh, also after links are made or broken and the same lists are passed on."""
    from ecmfate.mechanics.minimiser import _clusters, _fibre_clusters

    p, t = _linked(5)
    nl = update_neighbour_lists(None, t, p)
    rng = np.random.default_rng(6)
    for _step in range(4):
        for _ in range(2):  # the second call is served from the lists
            order, starts, fc = _clusters(nl, t.pairs, t.n_fibers)
            o2, s2 = _link_clusters(t.pairs, t.n_fibers)
            assert np.array_equal(order, o2) and np.array_equal(starts, s2)
            assert np.array_equal(fc, _fibre_clusters(t.pairs[o2], s2, t.n_fibers))
        key = nl.solver_clusters[0]
        keep = rng.random(t.n_links) < 0.8  # break about a fifth of the links
        t.pairs, t.ell = t.pairs[keep], t.ell[keep]
        _clusters(nl, t.pairs, t.n_fibers)
        assert nl.solver_clusters[0] != key  # the lists hold the new link set's clusters
