"""Shortcuts in the mechanics kernels that must leave every number unchanged, bit for bit
(2026-12-17, no new model version): the minimal image skipped for short differences, the
support-ellipse prefilter of the energy kernel, the energy of the input computed on demand, the
directions shared by the kernels, and the link errors
that the projection passes on to the merit."""

import math

import numpy as np
import pytest
from conftest import random_tissue

from ecmfate import mechanics as M
from ecmfate.mechanics.constraints import _link_clusters, _links_residual, _project
from ecmfate.mechanics.energy import ELLIPSE_MARGIN, _outside_support, _term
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
    assert M.constraint_violations(grown, p)[0] > p.solver_projection_tol_factor * p.overlap_tol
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
    from ecmfate.mechanics.constraints import (
        NO_DIRS,
        _links_geometry,
        _links_geometry_dirs,
        _links_prepare,
        _links_residual_dirs,
    )
    from ecmfate.mechanics.energy import directions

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
