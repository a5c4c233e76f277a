"""Mechanics: energy and gradient (numba vs NumPy reference, hand values, finite differences),
the cell-fibre strength law, the constraint projections and the constrained minimiser."""

import math

import numpy as np
import pytest
from conftest import random_tissue

from ecmfate import mechanics as M
from ecmfate.mechanics.constraints import NEWTON_SETTLE, PROJECTION_TOL_FACTOR
from ecmfate.params import Params
from ecmfate.state import Tissue, minimal_image, wrap_positions

L_F = 1.2


@pytest.fixture(scope="module")
def params():
    """Side 12, paper densities (177 fibres)."""
    return Params(domain_area=144.0, n_fibers=177, N_omega=169)


def _tissue(params, seed=0, n_cells=10):
    return random_tissue(params, seed=seed, n_cells=n_cells)


def _one_fibre_tissue(L, X, R, Y, theta, W_cell=12.0):
    return Tissue(box_length=L, X=np.reshape(X, (-1, 2)), R=np.atleast_1d(R), eta=np.zeros(np.size(R)),
                  Y=np.reshape(Y, (-1, 2)), theta=np.atleast_1d(theta),
                  W_cell=np.full(np.size(theta), W_cell))


def _max_move(a: Tissue, b: Tissue) -> float:
    L = a.box_length
    return max(np.abs(minimal_image(a.X - b.X, L)).max(initial=0.0),
               np.abs(minimal_image(a.Y - b.Y, L)).max(initial=0.0),
               np.abs(a.theta - b.theta).max(initial=0.0))


# ---------------------------------------------------------------------------- energy: hand values
def test_cell_fibre_hand_values(params):
    L = params.box_length
    R, W = 0.5, 12.0
    g = 2 * math.sqrt(L_F**2 / 4 + (params.d0 + R) ** 2)
    # cell on the fibre centre: d = L_f
    t = _one_fibre_tissue(L, [0.0, 0.0], R, [0.0, 0.0], 0.3, W)
    assert M.energy(t, params) == pytest.approx(W / g * (g - L_F), rel=1e-14)
    # on the fibre axis at distance a > L_f/2, across the periodic boundary: d = 2a
    a = 0.9
    Y = np.array([L / 2 - 0.2, 1.0])
    X = wrap_positions((Y + a * np.array([1.0, 0.0]))[None], L)[0]
    assert X[0] < 0  # the pair straddles the boundary
    t = _one_fibre_tissue(L, X, R, Y, 0.0, W)
    assert M.energy(t, params) == pytest.approx(W / g * (g - 2 * a), rel=1e-13)
    Wr, *_ = M.energy_and_gradient_reference(t, params)
    assert Wr == pytest.approx(W / g * (g - 2 * a), rel=1e-13)
    # outside the support: nothing
    t = _one_fibre_tissue(L, [0.0, params.d0 + R + 0.01], R, [0.0, 0.0], 0.0, W)
    assert M.energy(t, params) == 0.0
    # just inside on the minor axis (orthogonal reach d0 + R_i)
    t = _one_fibre_tissue(L, [0.0, params.d0 + R - 0.01], R, [0.0, 0.0], 0.0, W)
    assert M.energy(t, params) > 0.0


def test_fibre_fibre_and_alignment_hand_values(params):
    L = params.box_length
    h = 0.5  # two parallel fibres side by side
    Y = np.array([[0.0, L / 2 - 0.2], [0.0, L / 2 - 0.2 + h]])
    Y = wrap_positions(Y, L)
    t = Tissue(box_length=L, Y=Y, theta=np.array([0.0, 0.0]), W_cell=np.full(2, 10.0))
    g = 2.0  # g(2 d0) with d0 = 0.4, L_f = 1.2
    one = params.W_ff / g * (g - 2 * math.sqrt(0.36 + h * h))
    assert M.energy(t, params) == pytest.approx(2 * one, rel=1e-13)
    assert M.energy(t, params.replace(pair_count="ordered")) == pytest.approx(4 * one, rel=1e-13)
    # a crossing linked pair at angle phi: alignment c1 sin^2 phi (twice when 'ordered')
    phi = 0.7
    t = Tissue(box_length=L, Y=np.zeros((2, 2)) + [[0, 0], [0, 0]], theta=np.array([0.0, phi]),
               W_cell=np.full(2, 10.0))
    t.add_links([[0, 1]], [[0.0, 0.0]])
    terms = M.energy_terms(t, params)
    assert terms["alignment"] == pytest.approx(params.c1 * math.sin(phi) ** 2, rel=1e-14)
    assert terms["fibre_fibre"] > 0
    # linked pairs excluded from repulsion
    t_ex = M.energy_terms(t, params.replace(repel_linked=False))
    assert t_ex["fibre_fibre"] == 0.0
    assert t_ex["alignment"] == terms["alignment"]
    o = M.energy_terms(t, params.replace(pair_count="ordered"))
    assert o["alignment"] == pytest.approx(2 * terms["alignment"], rel=1e-14)
    assert o["fibre_fibre"] == pytest.approx(2 * terms["fibre_fibre"], rel=1e-14)


def test_elementary_potential_isolines():
    """d is the sum of the distances to the tips: W is constant on ellipses with foci at the tips,
    W = W~/g (g - 2A) on the ellipse of semi-major axis A, and 0 beyond the support (2A > g)."""
    g = 2 * math.sqrt(0.36 + 0.8**2)  # = 2: fibre-fibre support, reach 2 d0 = 0.8
    ang = np.linspace(0, 2 * np.pi, 7)
    for A in (0.65, 0.9, 1.05):
        B = math.sqrt(A * A - 0.36)
        P = np.stack([A * np.cos(ang), B * np.sin(ang)], 1)
        W = M.elementary_potential(P, np.zeros(2), 0.0, 0.8, 5.0, L_F)
        np.testing.assert_allclose(W, max(0.0, 5.0 / g * (g - 2 * A)), rtol=1e-12, atol=1e-15)
    # rotating the fibre rotates the isolines
    W = M.elementary_potential([0.0, 0.9], np.zeros(2), np.pi / 2, 0.8, 5.0, L_F)
    assert W == pytest.approx(5.0 / g * (g - 1.8), rel=1e-12)


# ----------------------------------------------------------------- energy: numba vs NumPy reference
@pytest.mark.parametrize("variant", [{}, {"pair_count": "ordered"}, {"repel_linked": False}])
@pytest.mark.parametrize("smoothing", [0.0, 0.02])
def test_energy_and_gradient_match_reference(params, variant, smoothing):
    p = params.replace(**variant)
    for seed in (0, 1):
        t = _tissue(p, seed=seed)
        half = p.box_length / 2
        t.add_cells([[-half + 0.05, 0.3], [0.2, half - 0.1]], [0.3, 0.6], [0.0, 0.0])  # on the boundary
        assert t.n_links > 5
        nl = M.build_neighbour_lists(t, p)
        # the state has interacting pairs across the periodic boundary
        for P, Q, pairs in ((t.X, t.Y, nl.cell_fibre), (t.Y, t.Y, nl.fibre_fibre)):
            assert np.any(np.abs(P[pairs[:, 0]] - Q[pairs[:, 1]]) > half)
        W, gX, gY, gth = M.energy_and_gradient(t, p, nl, smoothing=smoothing)
        Wr, rX, rY, rth = M.energy_and_gradient_reference(t, p, smoothing=smoothing)
        assert W > 0
        assert W == pytest.approx(Wr, rel=1e-10)
        assert M.energy(t, p, nl, smoothing=smoothing) == pytest.approx(W, rel=1e-14)
        scale = max(np.abs(rX).max(), np.abs(rY).max(), np.abs(rth).max())
        for a, b in ((gX, rX), (gY, rY), (gth, rth)):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * scale)


def test_reference_differs_between_variants(params):
    """The switches must change the energy (guards against a variant being silently ignored)."""
    t = _tissue(params, seed=2)
    base = M.energy(t, params)
    assert M.energy(t, params.replace(pair_count="ordered")) > base
    assert M.energy(t, params.replace(repel_linked=False)) < base


def _kink_distance(t, params):
    """Smallest |g - d| over all elementary terms and smallest distance of a point to a fibre tip."""
    L = t.box_length
    e = 0.5 * L_F * np.stack([np.cos(t.theta), np.sin(t.theta)], 1)
    worst, tip = np.inf, np.inf
    for P, g in [(t.X[i], 2 * math.sqrt(0.36 + (params.d0 + t.R[i]) ** 2)) for i in range(t.n_cells)] + \
            [(t.Y[k], 2.0) for k in range(t.n_fibers)]:
        r = minimal_image(P - t.Y, L)
        dp = np.hypot(*(r + e).T)
        dm = np.hypot(*(r - e).T)
        near = (dp > 1e-12) & (dm > 1e-12)  # skip the fibre itself
        worst = min(worst, np.abs(g - dp - dm)[near].min())
        tip = min(tip, np.minimum(dp, dm)[near].min())
    return worst, tip


@pytest.mark.parametrize("smoothing", [0.0, 0.02])
def test_gradient_finite_differences(params, smoothing):
    t = _tissue(params, seed=4, n_cells=8)
    kink, tip = _kink_distance(t, params)
    assert kink > 1e-6 and tip > 1e-3  # central differences with h = 1e-7 stay on one side of every kink
    W, gX, gY, gth = M.energy_and_gradient(t, params, smoothing=smoothing)
    h = 1e-7
    rng = np.random.default_rng(0)

    def fd(arr_name, idx):
        tp, tm = t.copy(), t.copy()
        getattr(tp, arr_name)[idx] += h
        getattr(tm, arr_name)[idx] -= h
        return (M.energy(tp, params, smoothing=smoothing) - M.energy(tm, params, smoothing=smoothing)) / (2 * h)

    checked = 0
    for i in range(t.n_cells):
        for c in range(2):
            assert fd("X", (i, c)) == pytest.approx(gX[i, c], abs=2e-5 * (1 + abs(gX[i, c])))
            checked += 1
    for k in rng.choice(t.n_fibers, 40, replace=False):
        for c in range(2):
            assert fd("Y", (k, c)) == pytest.approx(gY[k, c], abs=2e-5 * (1 + abs(gY[k, c])))
        assert fd("theta", k) == pytest.approx(gth[k], abs=2e-5 * (1 + abs(gth[k])))
        checked += 3
    assert np.abs(gY).max() > 1.0 and checked > 100


def test_smoothed_energy_bounds(params):
    """0 <= W_delta - W <= (#terms in a shell) * max(s) * delta / 4."""
    t = _tissue(params, seed=5)
    terms = M.energy_terms(t, params)
    W, Wd = terms["total"], terms["smoothed"]
    delta = params.solver_kink_smoothing
    assert 0.0 <= Wd - W <= terms["terms_in_support"] * params.W1 / 1.5 * delta / 4 + 1e-12
    assert M.energy(t, params, smoothing=delta) == pytest.approx(Wd, rel=1e-14)


# ------------------------------------------------------------------------- neighbour lists
def test_neighbour_lists_reuse_and_rebuild(params):
    t = _tissue(params, seed=6)
    nl = M.build_neighbour_lists(t, params)
    assert nl.rebuilds == 1
    W0 = M.energy(t, params, nl)
    # a small move keeps the lists and gives the same energy as fresh lists
    t2 = t.copy()
    t2.Y[:5] += 0.05
    t2.R *= 1.01
    W2 = M.energy(t2, params, nl)
    assert nl.rebuilds == 1
    assert W2 == M.energy(t2, params)  # bit-identical: sorted lists, zero terms add nothing
    assert W2 != W0
    # a fibre moved by more than skin/2 forces a rebuild
    t3 = t.copy()
    t3.Y[0] += params.neighbour_skin
    M.energy(t3, params, nl)
    assert nl.rebuilds == 2
    # a grown cell eats the skin too
    t4 = t.copy()
    t4.R[0] += params.neighbour_skin
    M.energy(t4, params, nl)
    assert nl.rebuilds == 3
    # lists contain every interacting pair: compare with brute-force candidate sets
    X, Y = wrap_positions(t.X, t.box_length), wrap_positions(t.Y, t.box_length)
    d = minimal_image(X[:, None] - Y[None], t.box_length)
    reach = 0.5 * (2 * np.sqrt(0.36 + (params.d0 + t.R.max()) ** 2) + params.solver_kink_smoothing)
    need = set(map(tuple, np.argwhere(np.hypot(d[..., 0], d[..., 1]) <= reach).tolist()))
    nl = M.build_neighbour_lists(t, params)
    assert need <= set(map(tuple, nl.cell_fibre.tolist()))


# --------------------------------------------------------------------------- strength law
def test_cell_fiber_strength_matches_reference(params):
    for seed in (0, 7):
        t = _tissue(params, seed=seed)
        a = M.cell_fiber_strength(t, params)
        b = M.cell_fiber_strength_reference(t, params)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
        assert a.min() >= params.W0 and a.max() <= params.W1
        assert a.std() > 0.1
    assert np.all(M.cell_fiber_strength(t, params.replace(W_cell_law="constant")) == params.W0)


def test_cell_fiber_strength_hand_cases(params):
    L = params.box_length
    W0, W1 = params.W0, params.W1
    # three parallel fibres close together (across the boundary) -> W1; an isolated one -> W0
    Y = wrap_positions(np.array([[L / 2 - 0.1, 0.0], [L / 2 + 0.2, 0.3], [L / 2 + 0.1, -0.3], [0.0, 3.0]]), L)
    t = Tissue(box_length=L, Y=Y, theta=np.array([0.4, 0.4, 0.4 - np.pi, 1.0]))
    w = M.cell_fiber_strength(t, params)
    np.testing.assert_allclose(w, [W1, W1, W1, W0], rtol=1e-12)
    # two parallel fibres only: fewer than al_min_neighbours -> W0
    t = Tissue(box_length=L, Y=Y[:2], theta=np.array([0.4, 0.4]))
    np.testing.assert_allclose(M.cell_fiber_strength(t, params), [W0, W0])
    # 3 along x, 1 along y: S = |3 - 1| / 4 = 1/2
    Yc = np.array([[0.0, 0.0], [0.1, 0.1], [0.2, 0.0], [0.0, 0.2]])
    t = Tissue(box_length=L, Y=Yc, theta=np.array([0.0, 0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(M.cell_fiber_strength(t, params), W0 + 0.5 * (W1 - W0), rtol=1e-12)
    # 2 along x, 2 along y: isotropic -> W0
    t = Tissue(box_length=L, Y=Yc, theta=np.array([0.0, 0.0, np.pi / 2, -np.pi / 2]))
    np.testing.assert_allclose(M.cell_fiber_strength(t, params), W0, atol=1e-12)


# ---------------------------------------------------------------------------- constraints
def test_constraint_violations_and_projection(params):
    t = _tissue(params, seed=8)
    ov, le = M.constraint_violations(t, params)
    assert ov == 0.0 and le < 1e-12  # random_tissue: separated cells, links at the crossings
    bad = t.copy()
    bad.X[1] = wrap_positions((bad.X[0] + [0.5 * (bad.R[0] + bad.R[1]), 0.0])[None], t.box_length)[0]
    k = bad.pairs[0, 0]
    bad.Y[k] += [0.05, -0.03]
    ov, le = M.constraint_violations(bad, params)
    assert ov == pytest.approx(0.5, abs=1e-9) or ov > 0.5
    assert le == pytest.approx(np.hypot(0.05, 0.03) / L_F, rel=1e-9)
    # brute-force check of the overlap measure
    d = minimal_image(bad.X[:, None] - bad.X[None], bad.box_length)
    s = bad.R[:, None] + bad.R[None]
    rel = (s - np.hypot(d[..., 0], d[..., 1])) / s
    np.fill_diagonal(rel, 0)
    assert ov == pytest.approx(rel.max(), rel=1e-12)
    fixed = M.project_constraints(bad, params)
    ov2, le2 = M.constraint_violations(fixed, params)
    assert ov2 <= PROJECTION_TOL_FACTOR * params.overlap_tol + 1e-12
    assert le2 <= params.link_tol


# ---------------------------------------------------------------------------------- relax
@pytest.fixture(scope="module")
def relaxed(params):
    """A relaxed state: smaller tissue (side 10, 60 fibres, 6 cells) relaxed to stationarity (with 4
    cells the converged minimum leaves the cells clear of every fibre, and the perturbation tests
    below would perturb nothing)."""
    p = Params(domain_area=100.0, n_fibers=60, N_omega=100, solver_max_iter=3000, solver_residual_rtol=1e-4)
    t = random_tissue(p, seed=3, n_cells=6)
    out, info = M.relax(t, p)
    return p, t, out, info


def test_relax_from_random_state(relaxed):
    p, t0, t, info = relaxed
    assert info.converged
    assert info.energy < 0.5 * info.energy_start
    assert info.energy == pytest.approx(M.energy(t, p), rel=1e-12)
    # a real constrained minimum: the independent KKT twin (bounded least squares over all pairs)
    # finds the gradient balanced by link and contact forces and support-edge subgradients
    assert M.stationarity_reference(t, p) <= 1e-2
    assert M.stationarity_reference(t0, p) > 0.3
    ov, le = M.constraint_violations(t, p)
    assert ov <= p.overlap_tol and le <= p.link_tol
    assert ov == pytest.approx(info.max_overlap, abs=1e-15) and le == pytest.approx(info.max_link_error, abs=1e-15)
    # canonical form: wrapped positions, theta in [-pi/2, pi/2), attachment points preserved
    half = t.box_length / 2
    assert np.all((t.X >= -half) & (t.X < half)) and np.all((t.Y >= -half) & (t.Y < half))
    assert np.all((t.theta >= -np.pi / 2) & (t.theta < np.pi / 2))
    assert np.array_equal(t.pairs, t0.pairs) and np.abs(t.ell).max() <= L_F / 2 + 1e-12


def test_relax_from_perturbed_feasible_state(relaxed):
    p, _, t, _ = relaxed
    rng = np.random.default_rng(1)
    pert = t.copy()
    linked = np.zeros(t.n_fibers, bool)
    linked[t.pairs.ravel()] = True
    free = np.flatnonzero(~linked)
    pert.Y[free] += rng.normal(0, 3e-2, (len(free), 2))  # at the converged minimum many free fibres sit
    pert.theta[free] += rng.normal(0, 3e-2, len(free))     # just clear of every support: move them into some
    ov, le = M.constraint_violations(pert, p)
    assert ov <= PROJECTION_TOL_FACTOR * p.overlap_tol and le <= p.solver_projection_trigger * p.link_tol
    out, info = M.relax(pert, p)
    assert info.energy_start == pytest.approx(M.energy(pert, p), rel=1e-12)
    assert info.energy <= info.energy_start
    ov, le = M.constraint_violations(out, p)
    assert ov <= p.overlap_tol and le <= p.link_tol
    # back to the minimum: the energy the perturbation added is removed (to 2 % of it), stationary
    E_eq = M.energy(t, p)
    assert info.energy_start - E_eq > 1e-3 * abs(E_eq)
    assert info.energy - E_eq <= 1e-3 * (info.energy_start - E_eq)
    assert M.stationarity_reference(out, p) <= 1e-2
    # a second relax changes almost nothing
    again, info2 = M.relax(out, p)
    assert _max_move(again, out) < 1e-3
    assert info2.energy <= info.energy


def test_relax_grown_cells(relaxed):
    """Cells grown by 10 % (overlaps beyond the tolerance, fibres inside the new supports) and
    jittered: constraints restored, and the minimum found again."""
    p, _, t, _ = relaxed
    rng = np.random.default_rng(2)
    pert = t.copy()
    pert.R *= 1.1
    pert.X += rng.normal(0, 1e-3, pert.X.shape)
    out, info = M.relax(pert, p)
    ov, le = M.constraint_violations(out, p)
    assert ov <= p.overlap_tol and le <= p.link_tol
    assert info.iterations >= 1 and math.isfinite(info.energy)
    # not only feasible: the energy the growth added is relaxed away (to 1 %), and the state is
    # stationary by the independent KKT twin (the merely projected state is not)
    projected = M.project_constraints(pert, p)
    E_eq, E_proj = M.energy(t, p), M.energy(projected, p)
    assert E_proj - E_eq > 0.05 * abs(E_eq)
    assert info.energy - E_eq <= 0.01 * (E_proj - E_eq)
    assert M.stationarity_reference(projected, p) > 0.3
    assert M.stationarity_reference(out, p) <= 1e-2


def test_relax_restores_constraints_from_infeasible_state(params):
    t = _tissue(params, seed=9)
    L = t.box_length
    # a new small cell inside an existing one, a pair of strongly overlapping cells, a displaced link
    t.add_cells([t.X[0] + [0.05, 0.02]], [0.1], [0.5])
    t.X[2] = wrap_positions((t.X[1] + [0.3 * (t.R[1] + t.R[2]), 0.1])[None], L)[0]
    k, m = t.pairs[0]
    t.Y[m] += [0.08, 0.05]
    t.theta[m] += 0.05
    ov, le = M.constraint_violations(t, params)
    assert ov > 0.5 and le > 0.05
    out, info = M.relax(t, params)
    ov, le = M.constraint_violations(out, params)
    assert ov <= params.overlap_tol and le <= params.link_tol
    assert info.max_overlap == ov and info.max_link_error == le  # measured on the returned state
    assert np.isfinite(out.X).all() and np.isfinite(out.Y).all()


def test_relax_computes_missing_strengths(params):
    t = _tissue(params, seed=10)
    t.W_cell[:] = np.nan
    out, _ = M.relax(t, params.replace(solver_max_iter=3))
    np.testing.assert_allclose(out.W_cell, M.cell_fiber_strength_reference(t, params), rtol=1e-12)
    assert out.W_cell.min() < out.W_cell.max()  # the local-alignment law, not a constant


def _shifted(t, shift):
    s = t.copy()
    s.X = wrap_positions(s.X + shift, t.box_length)
    s.Y = wrap_positions(s.Y + shift, t.box_length)
    return s


def _assert_shifted(a, b, shift, tol):
    L = a.box_length
    assert np.abs(minimal_image(b.X - a.X - shift, L)).max(initial=0.0) < tol
    assert np.abs(minimal_image(b.Y - a.Y - shift, L)).max() < tol
    assert np.abs(b.theta - a.theta).max() < tol
    np.testing.assert_allclose(b.ell, a.ell, atol=tol)


def test_relax_translation_invariance(params, relaxed):
    t = _tissue(params, seed=11)
    L = t.box_length
    shift = np.array([0.5 * L + 0.3, -L / 3])
    s = _shifted(t, shift)
    assert M.energy(s, params) == pytest.approx(M.energy(t, params), rel=1e-12)
    # a few iterations from a random state (far from equilibrium the descent amplifies rounding
    # differences, e.g. near the repelling tips of the potential: keep it short)
    p = params.replace(solver_max_iter=8)
    a, ia = M.relax(t, p)
    b, ib = M.relax(s, p)
    assert ia.iterations == ib.iterations == 8
    assert ia.energy == pytest.approx(ib.energy, rel=1e-12)
    _assert_shifted(a, b, shift, 1e-9)
    # the warm path to convergence: a perturbed equilibrium (grown, jittered cells)
    p, _, eq, _ = relaxed
    pert = eq.copy()
    pert.R *= 1.02
    pert.X += np.random.default_rng(3).normal(0, 1e-3, pert.X.shape)
    shift = np.array([-0.4 * eq.box_length, 0.5 * eq.box_length + 0.01])
    a, ia = M.relax(pert, p)
    b, ib = M.relax(_shifted(pert, shift), p)
    assert ia.iterations == ib.iterations and ia.iterations > 1
    _assert_shifted(a, b, shift, 1e-9)


def test_relax_is_deterministic(params):
    t = _tissue(params, seed=12)
    p = params.replace(solver_max_iter=40)
    a, ia = M.relax(t, p)
    b, ib = M.relax(t.copy(), p)
    assert a.identical_to(b)
    assert ia == ib
    # reusing neighbour lists built elsewhere does not change the result
    nl = M.build_neighbour_lists(t, p)
    c, _ = M.relax(t, p, nl)
    assert a.identical_to(c)


def test_relax_reuses_neighbour_lists(relaxed):
    p, _, t, _ = relaxed
    out, info = M.relax(t, p)
    nl = info.neighbour_lists
    grown = out.copy()
    grown.R = np.cbrt(grown.R**3 + 7e-4)
    _, info2 = M.relax(grown, p, nl)
    assert info2.neighbour_lists is nl
    assert info2.neighbour_rebuilds == 0


def test_relax_errors(params, monkeypatch):
    t = _tissue(params, seed=13)
    bad = t.copy()
    bad.X[0, 0] = np.nan
    with pytest.raises(M.RelaxError, match="non-finite"):
        M.relax(bad, params)
    bad = t.copy()
    bad.theta[3] = np.inf
    with pytest.raises(M.RelaxError):
        M.relax(bad, params)
    # three mutually overlapping cells, zero tolerance, one iteration and one sweep
    cl = t.copy()
    cl.X[:3] = cl.X[0] + np.array([[0.0, 0.0], [0.2, 0.0], [0.1, 0.15]])
    p0 = params.replace(overlap_tol=0.0, link_tol=0.0, solver_max_iter=1)
    with monkeypatch.context() as mp:
        mp.setattr(M.constraints, "PROJECTION_ITER", 1)
        with pytest.raises(M.RelaxError, match="constraints still violated"):
            M.relax(cl, p0)
    # an impossible packing: 12 discs of radius 1.6 cover 96.5 > 90.7, the densest packing of a box of side 10
    rng = np.random.default_rng(0)
    L = 10.0
    packed = Tissue(box_length=L, X=rng.uniform(-5, 5, (12, 2)), R=np.full(12, 1.6), eta=np.zeros(12),
                    Y=rng.uniform(-5, 5, (20, 2)), theta=rng.uniform(-1.5, 1.5, 20), W_cell=np.full(20, 10.0))
    with pytest.raises(M.RelaxError, match="overlap"):
        M.relax(packed, Params(domain_area=100.0, solver_max_iter=5))


def test_relax_pushes_fibre_out_of_cell(params):
    """A fibre lying across a cell (near the ridge of the potential, where the gradient almost
    vanishes) is pushed out of the support: W = 0 at the end."""
    L = params.box_length
    t = _one_fibre_tissue(L, [L / 2 - 0.05, 0.0], 0.5, [-L / 2 + 0.05, 0.02], 0.3)  # across the boundary
    assert M.energy(t, params) > 3.0
    out, info = M.relax(t, params)
    assert info.converged and info.energy == 0.0
    r = minimal_image(out.X[0] - out.Y[0], L)
    e = 0.6 * np.array([np.cos(out.theta[0]), np.sin(out.theta[0])])
    g = 2 * math.sqrt(0.36 + 0.9**2)
    assert np.hypot(*(r + e)) + np.hypot(*(r - e)) >= g


@pytest.mark.parametrize("variant", [{"pair_count": "ordered"}, {"repel_linked": False},
                                     {"solver_kink_smoothing": 0.0}, {"W_cell_law": "constant"}])
def test_relax_variants(params, variant):
    p = params.replace(solver_max_iter=30, **variant)
    t = _tissue(p, seed=14)
    out, info = M.relax(t, p)
    assert info.energy < info.energy_start
    assert info.energy == pytest.approx(M.energy(out, p), rel=1e-12)
    ov, le = M.constraint_violations(out, p)
    assert ov <= p.overlap_tol and le <= p.link_tol


# ------------------------------------------------------------- constraint kernels vs their twins
def _linked_tissue(params, seed):
    """Dense links (every crossing linked) so that clusters with loops occur."""
    t = random_tissue(params, seed=seed, n_cells=12, link_prob=1.0)
    assert t.n_links > 60
    return t


def test_link_clusters_match_reference(params):
    t = _linked_tissue(params, 20)
    order, starts = M._link_clusters(t.pairs, t.n_fibers)
    lab = M.link_clusters_reference(t.pairs, t.n_fibers)[order]
    assert sorted(order.tolist()) == list(range(t.n_links))
    for a, b in zip(starts[:-1], starts[1:]):
        assert len(set(lab[a:b])) == 1
    assert len(set(lab)) == len(starts) - 1 > 5
    assert np.diff(starts).max() > 3  # some clusters are not single links


def test_tangent_projection_matches_dense_reference(params):
    t = _linked_tissue(params, 21)
    order, starts = M._link_clusters(t.pairs, t.n_fibers)
    pairs, ell = t.pairs[order], t.ell[order]
    _, gX, gY, gth = M.energy_and_gradient(t, params)
    w = params.solver_theta_factor
    rY, rth, _ = M.tangent_projection_reference(t.theta, pairs, ell, w, gY, gth)
    gY2, gth2 = gY.copy(), gth.copy()
    mu = np.zeros((len(pairs), 2))
    its = M._tangent_links(t.theta, pairs, ell, w, gY2, gth2, mu, 1e-12, 5000, starts)
    assert its > 0
    np.testing.assert_allclose(gY2, rY, atol=1e-7 * np.abs(gY).max())
    np.testing.assert_allclose(gth2, rth, atol=1e-7 * np.abs(gth).max())
    # the projected step does not change Psi to first order: d/de Psi(z - e M g_T) = 0 at e = 0,
    # by central differences of Psi itself (evaluated in NumPy), not with the kernel's Jacobian
    h = 1e-5

    def psi_along(e):
        return M.links_residual_reference(t.Y - e * gY2, t.theta - e * w * gth2, pairs, ell, t.box_length)

    rate = (psi_along(h) - psi_along(-h)) / (2 * h)
    rate_raw = (M.links_residual_reference(t.Y - h * gY, t.theta - h * w * gth, pairs, ell, t.box_length)
                - M.links_residual_reference(t.Y + h * gY, t.theta + h * w * gth, pairs, ell, t.box_length)) / (2 * h)
    assert np.abs(rate).max() < 1e-6 * np.abs(rate_raw).max()
    assert np.abs(gY2 - gY).max() > 1e-3  # the projection did something


def test_link_projections_match_reference(params):
    t = _linked_tissue(params, 22)
    order, starts = M._link_clusters(t.pairs, t.n_fibers)
    pairs, ell = t.pairs[order], t.ell[order]
    rng = np.random.default_rng(0)
    Y0 = t.Y + rng.normal(0, 0.01, t.Y.shape)
    th0 = t.theta + rng.normal(0, 0.01, t.n_fibers)
    tol = 1e-4
    Y, th = Y0.copy(), th0.copy()
    M._project_links_gs(Y, th, pairs, ell, t.box_length, params.solver_theta_factor, tol, 5, starts)
    rY, rth = M.project_links_gs_reference(Y0, th0, pairs, ell, t.box_length, params.solver_theta_factor, tol, 5)
    np.testing.assert_allclose(Y, rY, atol=1e-12)
    np.testing.assert_allclose(th, rth, atol=1e-12)
    # Newton reaches the target on every cluster, loops included
    Y, th = Y0.copy(), th0.copy()
    nn, cg, worst = M._project_links_newton(Y, th, pairs, ell, t.box_length, params.solver_theta_factor,
                                            1e-10, 50, 5000, starts)
    assert worst <= 1e-10 and 1 <= nn <= 10
    s = t.copy()
    s.Y, s.theta = Y, th
    assert s.link_errors().max() <= 1e-10
    assert M._link_errors_max(Y, th, pairs, ell, t.box_length) == pytest.approx(s.link_errors().max(), abs=1e-15)


def test_cell_projection_matches_reference(params):
    rng = np.random.default_rng(5)
    L = params.box_length
    X0 = wrap_positions(rng.normal(0, 0.3, (8, 2)) + [L / 2, 0.0], L)  # a jammed clump on the boundary
    R = rng.uniform(0.15, 0.3, 8)
    t = Tissue(box_length=L, X=X0, R=R, eta=np.zeros(8))
    nl = M.build_neighbour_lists(t, params)
    X = X0.copy()
    sweeps, w = M._project_cells_kernel(X, R, nl.cell_cell, L, 1e-6, 300)
    rX, rs, rw = M.project_cells_reference(X0, R, L, 1e-6, 300)
    assert sweeps == rs > 1 and w <= 1e-6
    np.testing.assert_allclose(minimal_image(X - rX, L), 0.0, atol=1e-12)


# ------------------------------------------------------------------ twins of the remaining kernels
def test_max_displacement_matches_reference():
    rng = np.random.default_rng(30)
    L = 7.0
    P = rng.uniform(-L / 2, L / 2, (50, 2))
    Q = wrap_positions(P + rng.normal(0, 0.4, P.shape), L)
    Q[7] = wrap_positions((P[7] + [L / 2 - 0.01, 0.3])[None], L)[0]  # a move across the boundary
    got = M._max_displacement(Q, P, L)
    assert got == pytest.approx(M.max_displacement_reference(Q, P, L), rel=1e-14)
    assert got == pytest.approx(max(np.hypot(*minimal_image(Q[i] - P[i], L)) for i in range(50)), rel=1e-14)
    assert M._max_displacement(P, P, L) == 0.0


def test_drift_matches_reference():
    """The one-call validity test of the lists: both largest displacements and the largest radius."""
    from ecmfate.mechanics.neighbour_lists import _drift

    rng = np.random.default_rng(31)
    L = 9.0
    X = rng.uniform(-L / 2, L / 2, (20, 2))
    Y = rng.uniform(-L / 2, L / 2, (60, 2))
    R = rng.uniform(0.2, 1.0, 20)
    X2 = wrap_positions(X + rng.normal(0, 0.3, X.shape), L)
    Y2 = wrap_positions(Y + rng.normal(0, 0.3, Y.shape), L)
    dx, dy, r = _drift(X2, X, Y2, Y, R, L)
    assert dx == M.max_displacement_reference(X2, X, L)
    assert dy == M.max_displacement_reference(Y2, Y, L)
    assert r == R.max()
    assert _drift(X, X, Y, Y, np.zeros(0), L) == (0.0, 0.0, 0.0)


def test_trial_step_and_directional_match_reference():
    rng = np.random.default_rng(31)
    L, n, m = 6.0, 9, 20
    X, Y, th = rng.uniform(-3, 3, (n, 2)), rng.uniform(-3, 3, (m, 2)), rng.uniform(-1.5, 1.5, m)
    gX, gY, gth = rng.normal(0, 30, (n, 2)), rng.normal(0, 30, (m, 2)), rng.normal(0, 30, m)
    gX[0] = [1e-3, 0.0]  # some below the cap, some above
    Xt, Yt, tht = np.empty_like(X), np.empty_like(Y), np.empty_like(th)
    ok = M._trial_step(X, Y, th, gX, gY, gth, 2e-3, 2e-2, 0.05, 0.6, Xt, Yt, tht)
    rX, rY, rth, rok = M.trial_step_reference(X, Y, th, gX, gY, gth, 2e-3, 2e-2, 0.05, 0.6)
    assert ok and rok
    np.testing.assert_allclose(Xt, rX, rtol=0, atol=1e-15)
    np.testing.assert_allclose(Yt, rY, rtol=0, atol=1e-15)
    np.testing.assert_allclose(tht, rth, rtol=0, atol=1e-15)
    assert np.hypot(*(Yt - Y).T).max() == pytest.approx(0.05) and np.abs(tht - th).max() * 0.6 == pytest.approx(0.05)
    # the trial given in other periodic images: the same displacement (minimal image)
    img = np.zeros_like(Xt)
    img[::2, 0] = L
    imgY = np.zeros_like(Yt)
    imgY[1::3, 1] = -L
    s = M._directional(X, Y, th, Xt + img, Yt + imgY, tht, gX, gY, gth, L)
    direct = float(np.sum(gX * (Xt - X)) + np.sum(gY * (Yt - Y)) + np.sum(gth * (tht - th)))
    assert s == pytest.approx(direct, rel=1e-12)
    ref = M.directional_reference(X, Y, th, Xt + img, Yt + imgY, tht, gX, gY, gth, L)
    assert ref == pytest.approx(direct, rel=1e-12)
    gY[3, 0] = np.nan
    assert not M._trial_step(X, Y, th, gX, gY, gth, 2e-3, 2e-2, 0.05, 0.6, Xt, Yt, tht)
    assert not M.trial_step_reference(X, Y, th, gX, gY, gth, 2e-3, 2e-2, 0.05, 0.6)[3]


def test_metric_norm_and_merit_change_match_numpy():
    from ecmfate.mechanics.stationarity import _metric_norm2
    from ecmfate.mechanics.steps import _merit_change

    rng = np.random.default_rng(7)
    for n, m, p in ((0, 0, 0), (1, 3, 1), (190, 1600, 315), (37, 5, 1201)):
        aX, aY, ath = rng.normal(0, 30, (n, 2)), rng.normal(0, 30, (m, 2)), rng.normal(0, 30, m)
        w = 8.33
        ref = float(np.sum(aX**2) + np.sum(aY**2) + w * np.sum(ath**2))
        assert _metric_norm2(aX, aY, ath, w) == pytest.approx(ref, rel=1e-13, abs=1e-300)
        mu, pt, pc = rng.normal(0, 1e4, (p, 2)), rng.normal(0, 1e-4, (p, 2)), rng.normal(0, 1e-4, (p, 2))
        ref = float(np.sum(mu * (pt - pc)))
        assert _merit_change(mu, pt, pc) == pytest.approx(ref, rel=1e-9, abs=1e-12 * max(1, p))


def test_links_residual_and_newton_match_reference(params):
    t = _linked_tissue(params, 23)
    order, starts = M._link_clusters(t.pairs, t.n_fibers)
    pairs, ell = t.pairs[order], t.ell[order]
    rng = np.random.default_rng(1)
    Y0 = t.Y + rng.normal(0, 0.01, t.Y.shape)
    th0 = t.theta + rng.normal(0, 0.01, t.n_fibers)
    L, w = t.box_length, params.solver_theta_factor
    psi = np.empty((len(pairs), 2))
    worst = M._links_residual(Y0, th0, pairs, ell, L, psi)
    ref = M.links_residual_reference(Y0, th0, pairs, ell, L)
    np.testing.assert_allclose(psi, ref, atol=1e-14)
    assert worst == pytest.approx(np.hypot(*ref.T).max(), rel=1e-14)
    # the offset residual Psi - psi_ref (the Gauss-Newton kernel's), and with psi_ref = 0 Psi itself bit for bit
    r = np.empty_like(psi)
    w0, ss0 = M._links_offset_residual(Y0, th0, pairs, ell, L, np.zeros_like(psi), r)
    assert np.array_equal(r, psi) and w0 == worst
    assert ss0 == pytest.approx(np.sum(ref**2), rel=1e-12)
    psi_ref = rng.normal(0, 0.01, psi.shape)
    w1, ss1 = M._links_offset_residual(Y0, th0, pairs, ell, L, psi_ref, r)
    np.testing.assert_allclose(r, ref - psi_ref, atol=1e-14)
    assert w1 == pytest.approx(np.hypot(*(ref - psi_ref).T).max(), rel=1e-14)
    assert ss1 == pytest.approx(np.sum((ref - psi_ref) ** 2), rel=1e-12)
    # the Jacobian of the twin is the derivative of Psi (central differences)
    J = M.links_jacobian_reference(th0, pairs, ell, t.n_fibers)
    q = rng.normal(0, 1, 3 * t.n_fibers)
    h = 1e-6
    fd = (M.links_residual_reference(Y0 + h * q[:2 * t.n_fibers].reshape(-1, 2), th0 + h * q[2 * t.n_fibers:],
                                     pairs, ell, L)
          - M.links_residual_reference(Y0 - h * q[:2 * t.n_fibers].reshape(-1, 2), th0 - h * q[2 * t.n_fibers:],
                                       pairs, ell, L)) / (2 * h)
    np.testing.assert_allclose(J @ q, fd.ravel(), atol=1e-7)
    # _links_update: (Y, theta) += sign M J^T lam
    lam = rng.normal(0, 1, (len(pairs), 2))
    pk, pm, P = np.empty((len(pairs), 2)), np.empty((len(pairs), 2)), np.empty((len(pairs), 3))
    M._links_geometry(th0, pairs, ell, w, pk, pm, P)
    Y, th = Y0.copy(), th0.copy()
    M._links_update(pairs, ell, pk, pm, lam, np.zeros_like(Y), np.zeros_like(th), Y, th, w, -0.5)
    Mw = np.concatenate([np.ones(2 * t.n_fibers), np.full(t.n_fibers, w)])
    dq = -0.5 * Mw * (J.T @ lam.ravel())
    np.testing.assert_allclose(Y, Y0 + dq[:2 * t.n_fibers].reshape(-1, 2), atol=1e-13)
    np.testing.assert_allclose(th, th0 + dq[2 * t.n_fibers:], atol=1e-13)
    # one Newton iteration, and the full projection, against the dense twin; from a far start (0.3)
    # the full Gauss-Newton step overshoots on some clusters and the step-halving line search acts
    Y_far = t.Y + rng.normal(0, 0.3, t.Y.shape)
    th_far = t.theta + rng.normal(0, 0.3, t.n_fibers)
    for (Ys, ths), max_newton, atol in (((Y0, th0), 1, 1e-9), ((Y0, th0), 50, 1e-8), ((Y_far, th_far), 1, 1e-8),
                                       ((Y_far, th_far), 3, 1e-7)):
        Y, th = Ys.copy(), ths.copy()
        nn, _, worst = M._project_links_newton(Y, th, pairs, ell, L, w, 1e-10, max_newton, 5000, starts)
        rY, rth, rn, rworst = M.project_links_newton_reference(Ys, ths, pairs, ell, L, w, 1e-10, max_newton)
        assert nn == rn
        np.testing.assert_allclose(Y, rY, atol=atol)
        np.testing.assert_allclose(th, rth, atol=atol)
        if max_newton == 50:
            assert worst <= 1e-10 and rworst <= 1e-10


def test_newton_stall_exit_on_an_inconsistent_loop():
    """Three fibres linked in a triangle whose attachment distances (0.1, 0.1, 0.5 along the rods)
    violate the triangle inequality: no configuration satisfies Psi = 0. Without the stall exit the
    projection runs all its Newton iterations at the least-squares floor; with it (the lbfgs
    method's per-cluster projection) it stops within a few, at the same floor. On a consistent
    triangle (0.1, 0.1, 0.15) the exit changes nothing: both reach the tolerance identically."""
    from ecmfate.mechanics.links import NEWTON_STALL_RTOL, _link_clusters, _links_offset_residual

    L, w = 10.0, 12.0 / 1.44
    pairs = np.array([[0, 1], [1, 2], [0, 2]])
    rng = np.random.default_rng(5)
    Y0 = np.array([[0.0, 0.0], [0.3, 0.2], [0.1, 0.5]]) + rng.normal(0, 0.05, (3, 2))
    th0 = np.array([0.0, 1.0, 2.0])
    for far_end, consistent in ((0.5, False), (0.15, True)):
        ell = np.array([[-0.05, 0.0], [0.1, far_end], [0.05, 0.0]])
        order, starts = _link_clusters(pairs, 3)
        pr, el = pairs[order], ell[order]
        got = []
        for stall in (0.0, NEWTON_STALL_RTOL):
            Y, th = Y0.copy(), th0.copy()
            nn, _, worst = M._project_links_newton(Y, th, pr, el, L, w, 1e-8, 200, 1000, starts, stall)
            sumsq = _links_offset_residual(Y, th, pr, el, L, np.zeros((3, 2)), np.empty((3, 2)))[1]
            got.append((nn, worst, sumsq, Y, th))
        (n0, w0, f0, Y0_, th0_), (n1, w1, f1, Y1_, th1_) = got
        if consistent:
            assert w0 <= 1e-8 and n0 == n1 and np.array_equal(Y0_, Y1_) and np.array_equal(th0_, th1_)
        else:
            assert w0 > 0.1 and n0 == 200  # the floor: |Psi| stays large, every iteration is spent
            assert n1 <= 10 and f1 <= (1 + 1e-4) * f0 and abs(w1 - w0) <= 1e-4 * w0


# ------------------------------------------------------------------ the stopping test (KKT residual)
def test_stationarity_twin_hand_cases(params):
    L = params.box_length
    R = 0.5
    g = 2 * math.sqrt(L_F**2 / 4 + (params.d0 + R) ** 2)
    # one cell and one fibre well inside the support, no constraints: nothing cancels the gradient
    t = _one_fibre_tissue(L, [0.0, 0.3], R, [0.0, 0.0], 0.0)
    assert M.stationarity_reference(t, params) == pytest.approx(1.0, rel=1e-12)
    assert M.stationarity_residual(t, params) == pytest.approx(1.0, rel=1e-12)
    # on the fibre axis with d = g - delta/2 (inside the kink band): alpha = 0 is allowed, rho = 0,
    # while grad W_delta itself (alpha = 1/4) is not zero: the cheap residual is an upper bound
    a = 0.5 * (g - 0.5 * params.solver_kink_smoothing)
    t = _one_fibre_tissue(L, [a, 0.0], R, [0.0, 0.0], 0.0)
    assert M.stationarity_reference(t, params) == pytest.approx(0.0, abs=1e-12)
    assert M.stationarity_residual(t, params) == pytest.approx(1.0, rel=1e-12)
    # two touching cells pushed together by a fibre each: the contact multiplier takes the normal push
    t = Tissue(box_length=L, X=np.array([[-0.5, 0.0], [0.5, 0.0]]), R=np.array([0.5, 0.5]), eta=np.zeros(2),
               Y=np.array([[-1.2, 0.0], [1.2, 0.0]]), theta=np.array([np.pi / 2 - 1e-3, np.pi / 2 - 1e-3]),
               W_cell=np.full(2, 12.0))
    assert M.energy(t, params) > 0
    assert M.stationarity_reference(t, params, gap_tol=-1.0) > 0.5  # without the contact: not stationary
    rho_ref = M.stationarity_reference(t, params)
    assert M.stationarity_residual(t, params) >= rho_ref - 1e-12
    # a fibre over the contact pushes the two cells apart: a contact cannot pull (lambda >= 0), so
    # nothing balances the push and both residuals see it
    t = Tissue(box_length=L, X=np.array([[-0.5, 0.0], [0.5, 0.0]]), R=np.array([0.5, 0.5]), eta=np.zeros(2),
               Y=np.array([[0.0, 0.55]]), theta=np.array([0.0]), W_cell=np.full(1, 12.0))
    _, gX, gY, gth = M.energy_and_gradient(t, params)
    assert gX[0, 0] > 0 > gX[1, 0]  # descent (-g) separates the cells
    gn = math.sqrt(np.sum(gX**2) + np.sum(gY**2) + params.solver_theta_factor * np.sum(gth**2))
    assert M.stationarity_reference(t, params) == pytest.approx(1.0, rel=1e-9)
    assert M.stationarity_residual(t, params) == pytest.approx(1.0, rel=1e-9)
    assert gn > 0


def test_stationarity_residual_bounds_the_lsq_twin(relaxed):
    """The minimiser's residual is an upper bound of the exact bounded least-squares KKT residual
    of the twin, small at a converged state and large away from it; relax reports it."""
    p, t0, _, _ = relaxed
    q = p.replace(solver_residual_rtol=1e-4)
    start = M.project_constraints(t0, q)
    rho_s, ref_s = M.stationarity_residual(start, q), M.stationarity_reference(start, q)
    assert ref_s <= rho_s * (1 + 1e-9) + 1e-12
    assert ref_s > 0.3
    loose, _ = M.relax(t0, q.replace(solver_max_iter=15))
    assert M.stationarity_reference(loose, q) <= M.stationarity_residual(loose, q) * (1 + 1e-9) + 1e-12
    out, info = M.relax(t0, q)
    rho, ref = M.stationarity_residual(out, q), M.stationarity_reference(out, q)
    assert ref <= rho * (1 + 1e-9) + 1e-12
    assert info.residual == pytest.approx(rho, rel=0.05, abs=5e-6)  # up to the CG tolerance (CG_RTOL)
    assert ref <= 1e-2 and rho <= 1e-4


def test_lbfgs_relax_converges_and_is_deterministic(relaxed):
    p, t0, ref_out, ref_info = relaxed
    q = p.replace(solver_residual_rtol=1e-3)
    a, ia = M.relax(t0, q)
    b, ib = M.relax(t0.copy(), q)
    assert a.identical_to(b) and ia == ib
    assert ia.converged and ia.residual <= 1e-3
    assert M.stationarity_reference(a, q) <= 1e-3
    assert abs(ia.energy - ref_info.energy) <= 1e-3 * abs(ref_info.energy)  # the fixture's relax to 1e-4
    ov, le = M.constraint_violations(a, q)
    assert ov <= q.overlap_tol and le <= q.link_tol
    # warm path: a growth step with the lists (and the L-BFGS memory) carried over
    g = a.copy()
    g.R = np.cbrt(g.R**3 + 7e-4)
    c, ic = M.relax(g, q, ia.neighbour_lists)
    assert ic.residual <= 1e-3 and ic.neighbour_lists is ia.neighbour_lists


def test_lbfgs_memory_is_carried_only_while_the_link_set_stays(relaxed):
    """The L-BFGS memory kept in the neighbour lists approximates the reduced Hessian on the tangent
    space of the links it was built with: a growth step with the same links reuses it, a step after a
    link was broken starts afresh (the same result as a history-free neighbour list)."""
    import copy

    p, t0, _, _ = relaxed
    assert t0.n_links >= 2
    q = p.replace(solver_residual_rtol=1e-3)
    a, ia = M.relax(t0, q.replace(solver_residual_rtol=1e-2))
    nl = ia.neighbour_lists
    assert nl.solver_history[1].count > 0
    g = a.copy()
    g.R = np.cbrt(g.R**3 + 7e-4)

    def fresh(lists):
        lists = copy.deepcopy(lists)
        lists.solver_history, lists.solver_gamma = ((0, 0, b"", b""), ()), 0.0
        return lists

    same, i_same = M.relax(g, q, copy.deepcopy(nl))
    same_fresh, i_same_fresh = M.relax(g, q, fresh(nl))
    assert i_same.iterations > 1 and not same.identical_to(same_fresh)  # the memory was used
    cut = g.copy()
    cut.pairs, cut.ell = cut.pairs[1:], cut.ell[1:]
    cut_warm, i_warm = M.relax(cut, q, copy.deepcopy(nl))
    cut_fresh, i_fresh = M.relax(cut, q, fresh(nl))
    assert cut_warm.identical_to(cut_fresh) and i_warm.iterations == i_fresh.iterations
    # a fibre turned by pi with the signs of its abscissae flipped (what canonicalisation does to a
    # fibre whose theta leaves [-pi/2, pi/2)) is the same configuration: the memory is kept
    flip = g.copy()
    k = int(flip.pairs[0, 0])
    flip.theta[k] += np.pi
    flip.ell[flip.pairs == k] *= -1.0
    flip_warm, i_flip = M.relax(flip, q, copy.deepcopy(nl))
    flip_fresh, _ = M.relax(flip, q, fresh(nl))
    assert not flip_warm.identical_to(flip_fresh)  # the memory was used
    assert i_flip.energy == pytest.approx(i_same.energy, rel=1e-9)


def test_lbfgs_falls_back_to_the_gradient_when_a_direction_runs_out_of_trials(relaxed, monkeypatch):
    """With MAX_QN_TRIALS = 1 every quasi-Newton direction that fails its first trial is replaced
    by the scaled gradient (memory cleared): the warm growth step still reaches the residual it
    reports, within the constraint tolerances, and takes another path than with the usual bound."""
    import copy

    from ecmfate.mechanics import minimiser

    p, t0, _, _ = relaxed
    q = p.replace(solver_residual_rtol=1e-3)
    a, ia = M.relax(t0, q.replace(solver_residual_rtol=1e-2))
    for growth in (5e-3, 1e-2, 2e-2, 5e-2, 1e-1):  # the first growth at which the usual warm step backtracks
        g = a.copy()
        g.R = np.cbrt(g.R**3 + growth)
        usual, i_usual = M.relax(g, q, copy.deepcopy(ia.neighbour_lists))
        if i_usual.backtracks:
            break
    monkeypatch.setattr(minimiser, "MAX_QN_TRIALS", 1)
    out, info = M.relax(g, q, copy.deepcopy(ia.neighbour_lists))
    assert info.converged and info.residual <= 1e-3
    assert M.stationarity_residual(out, q) <= 1e-3 * (1 + 0.05)
    ov, le = M.constraint_violations(out, q)
    assert ov <= q.overlap_tol and le <= q.link_tol
    assert i_usual.backtracks > 0 and not out.identical_to(usual)  # the bound was reached and acted


# ------------------------------------------------ exact link multipliers and per-cluster projection
def _rhombus(phi, L=20.0):
    """A closed loop of 4 linked fibres (sides of length 1, links at the vertices, l = +-0.5) with
    half opening angle phi: phi -> 0 is the flat diamond, a singular configuration of the linkage."""
    a, b = math.cos(phi), math.sin(phi)
    V = np.array([[-a, 0.0], [0.0, b], [a, 0.0], [0.0, -b]])
    Y = np.array([(V[k] + V[(k + 1) % 4]) / 2 for k in range(4)])
    th = np.array([math.atan2(*(V[(k + 1) % 4] - V[k])[::-1]) for k in range(4)])
    pairs = np.array([[0, 1], [1, 2], [2, 3], [0, 3]])
    ell = np.array([[0.5, -0.5], [0.5, -0.5], [0.5, -0.5], [-0.5, 0.5]])
    return Y, th, pairs, ell


@pytest.mark.parametrize("phi", [0.4, 1e-3, 1e-6, 0.0])
def test_direct_link_multipliers_match_lstsq_twin_on_singular_loops(params, phi):
    """The dense per-cluster solve of (J M J^T) mu = J M g gives the least-squares reduced
    gradient also when the loop is (nearly) flat, where J M J^T is (nearly) singular."""
    Y, th, pairs, ell = _rhombus(phi)
    assert np.abs(M.links_residual_reference(Y, th, pairs, ell, 20.0)).max() < 1e-12
    order, starts = M._link_clusters(pairs, 4)
    assert len(starts) == 2
    w = params.solver_theta_factor
    rng = np.random.default_rng(3)
    gY, gth = rng.normal(size=(4, 2)), rng.normal(size=4)
    rY, rth, _ = M.tangent_projection_reference(th, pairs, ell, w, gY, gth)
    gY2, gth2, mu = gY.copy(), gth.copy(), np.zeros((4, 2))
    assert M._tangent_links(th, pairs, ell, w, gY2, gth2, mu, 1e-5, 1000, starts, M.DIRECT_MAX_LINKS) == 0  # no CG
    scale = math.sqrt(np.sum(gY**2) + w * np.sum(gth**2))
    err = math.sqrt(np.sum((gY2 - rY)**2) + w * np.sum((gth2 - rth)**2))
    # Cholesky of the normal equations: accurate to ~ eps cond(J M J^T) ~ 1e-16 / sigma_min^2
    assert err <= (1e-4 if phi == 1e-6 else 1e-7) * scale
    # the reduced gradient is orthogonal (in M) to every constraint gradient: no link component left
    J = M.links_jacobian_reference(th, pairs, ell, 4)
    Mw = np.concatenate([np.ones(8), np.full(4, w)])
    assert np.abs(J @ (Mw * np.concatenate([gY2.ravel(), gth2]))).max() <= 1e-9 * scale


def test_direct_link_multipliers_match_cg_on_random_clusters(params):
    """On a well-conditioned random network the dense solve and PCG agree (CG to a tight tolerance)."""
    t = _linked_tissue(params, 21)
    order, starts = M._link_clusters(t.pairs, t.n_fibers)
    pairs, ell = t.pairs[order], t.ell[order]
    _, _, gY, gth = M.energy_and_gradient(t, params)
    w = params.solver_theta_factor
    a = (gY.copy(), gth.copy(), np.zeros((len(pairs), 2)))
    b = (gY.copy(), gth.copy(), np.zeros((len(pairs), 2)))
    M._tangent_links(t.theta, pairs, ell, w, *a, 1e-12, 100000, starts, M.DIRECT_MAX_LINKS)
    M._tangent_links(t.theta, pairs, ell, w, *b, 1e-12, 100000, starts, 0)
    rY, rth, _ = M.tangent_projection_reference(t.theta, pairs, ell, w, gY, gth)
    np.testing.assert_allclose(a[0], rY, atol=1e-8)
    np.testing.assert_allclose(a[1], rth, atol=1e-8)
    np.testing.assert_allclose(a[0], b[0], atol=1e-6)


def test_cluster_link_errors_and_clusters_above_match_brute_force(params):
    t = _linked_tissue(params, 22)
    order, starts = M._link_clusters(t.pairs, t.n_fibers)
    pairs, ell = t.pairs[order], t.ell[order]
    rng = np.random.default_rng(1)
    Y = t.Y + rng.normal(0, 2e-3, t.Y.shape)
    th = t.theta + rng.normal(0, 2e-3, t.n_fibers)
    per_link = np.hypot(*M.links_residual_reference(Y, th, pairs, ell, t.box_length).reshape(-1, 2).T)
    want = np.array([per_link[a:b].max() for a, b in zip(starts[:-1], starts[1:])])
    got = np.empty(len(starts) - 1)
    M._cluster_link_errors(Y, th, pairs, ell, t.box_length, starts, got)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    tol = float(np.median(want))
    idx, sub, ids = M._clusters_above(Y, th, pairs, ell, t.box_length, starts, tol)
    above = [q for q in range(len(want)) if want[q] > tol]
    assert 0 < len(above) < len(want)
    assert ids.tolist() == above
    idx2, sub2 = M._cluster_links(starts, want > tol)
    assert np.array_equal(idx2, idx) and np.array_equal(sub2, sub)
    assert idx.tolist() == [c for q in above for c in range(starts[q], starts[q + 1])]
    assert np.diff(sub).tolist() == [int(starts[q + 1] - starts[q]) for q in above]
    fc = M._fibre_clusters(pairs, starts, t.n_fibers)
    for q in range(len(want)):
        assert set(np.flatnonzero(fc == q)) == set(pairs[starts[q]:starts[q + 1]].ravel())
    assert np.all(fc[np.setdiff1d(np.arange(t.n_fibers), pairs.ravel())] == -1)


def test_gauss_seidel_trigger_leaves_clusters_within_it_untouched(params):
    """With a trigger, the sweeps project only the clusters whose error exceeds it."""
    t = _linked_tissue(params, 22)
    order, starts = M._link_clusters(t.pairs, t.n_fibers)
    pairs, ell = t.pairs[order], t.ell[order]
    rng = np.random.default_rng(2)
    Y0 = t.Y + rng.normal(0, 2e-3, t.Y.shape)
    th0 = t.theta + rng.normal(0, 2e-3, t.n_fibers)
    err = np.empty(len(starts) - 1)
    M._cluster_link_errors(Y0, th0, pairs, ell, t.box_length, starts, err)
    es = np.sort(err)
    trig = float(0.5 * (es[len(es) // 2] + es[len(es) // 2 + 1]))  # between two clusters' errors
    Y, th = Y0.copy(), th0.copy()
    M._project_links_gs(Y, th, pairs, ell, t.box_length, params.solver_theta_factor, 1e-9, 200, starts, trig)
    after = np.empty_like(err)
    M._cluster_link_errors(Y, th, pairs, ell, t.box_length, starts, after)
    fc = M._fibre_clusters(pairs, starts, t.n_fibers)
    for q in range(len(err)):
        f = fc == q
        if err[q] <= trig:
            assert after[q] == err[q] and np.array_equal(Y[f], Y0[f]) and np.array_equal(th[f], th0[f])
        else:
            assert after[q] < 0.5 * err[q]  # swept (a loop may need the Newton projection to finish)
    assert np.sum(after[err > trig] <= 1e-9) >= 0.5 * np.sum(err > trig)
    # trigger 0 is the historic behaviour (every cluster above the tolerance is swept)
    Ya, tha, Yb, thb = Y0.copy(), th0.copy(), Y0.copy(), th0.copy()
    M._project_links_gs(Ya, tha, pairs, ell, t.box_length, params.solver_theta_factor, 1e-9, 200, starts)
    M._project_links_gs(Yb, thb, pairs, ell, t.box_length, params.solver_theta_factor, 1e-9, 200, starts, 0.0)
    assert np.array_equal(Ya, Yb) and np.array_equal(tha, thb)


def test_two_loop_kernel_matches_reference():
    """The numba L-BFGS two-loop recursion over ring buffers equals the list-based NumPy twin,
    also after the ring has wrapped around."""
    from ecmfate.mechanics.steps import _History, two_loop_reference

    rng = np.random.default_rng(8)
    n, mem = 37, 4
    Mw = rng.uniform(0.5, 9.0, n)
    h, pairs = _History(mem, n), []
    for _ in range(7):
        s = rng.normal(size=n)
        y = s * rng.uniform(0.5, 2.0, n) + 0.1 * rng.normal(size=n)
        rh = 1.0 / float(s @ y)
        h.append(s, y, rh)
        pairs = (pairs + [(s, y, rh)])[-mem:]
        r = rng.normal(size=n)
        np.testing.assert_allclose(h.direction(r, 0.7, Mw), two_loop_reference(r, pairs, 0.7, Mw),
                                   rtol=1e-12, atol=1e-12)
    h.clear()
    np.testing.assert_allclose(h.direction(r, 0.7, Mw), 0.7 * Mw * r, rtol=1e-15)


def test_long_projection_kernel_matches_reference():
    """Which clusters a trial's projection moved further than LONG_PROJECTION x their step: the
    numba kernel against its NumPy twin, across the periodic boundary, with unlinked fibres (-1)."""
    from ecmfate.mechanics.steps import _long_projections, long_projections_reference

    rng = np.random.default_rng(12)
    L, m, nq = 6.0, 40, 9
    fc = rng.integers(-1, nq, m)
    fc[:nq] = np.arange(nq)  # every cluster has a fibre
    Y = rng.uniform(-3, 3, (m, 2))
    th = rng.normal(size=m)
    step = rng.normal(0, 1e-2, (m, 2)) * rng.uniform(0, 1, m)[:, None]
    Ypre = wrap_positions(Y + step, L)
    thpre = th + rng.normal(0, 1e-2, m)
    Yt = wrap_positions(Ypre + rng.normal(0, 1e-2, (m, 2)) * rng.uniform(0, 3, m)[:, None], L)
    tht = thpre + rng.normal(0, 1e-2, m)
    counts = []
    for factor in (0.5, 2.0, 5.0):
        out = np.zeros(nq, np.bool_)
        _long_projections(Y, th, Ypre, thpre, Yt, tht, fc, 0.6, L, factor, out)
        want = long_projections_reference(Y, th, Ypre, thpre, Yt, tht, fc, 0.6, L, factor, nq)
        assert np.array_equal(out, want)
        counts.append(int(out.sum()))
    assert counts[0] >= counts[1] >= counts[2] and any(0 < k < nq for k in counts)  # both outcomes occur
    out = np.zeros(nq, np.bool_)
    _long_projections(Y, th, Ypre, thpre, Ypre, thpre, fc, 0.6, L, 2.0, out)  # no projection move
    assert not out.any()


def test_lbfgs_step_helpers_match_numpy():
    from ecmfate.mechanics.steps import _scale_fibre_steps, _step_vector

    rng = np.random.default_rng(9)
    L, n, m = 6.0, 5, 7
    X, Y, th = rng.uniform(-3, 3, (n, 2)), rng.uniform(-3, 3, (m, 2)), rng.normal(size=m)
    Xt = wrap_positions(X + rng.normal(0, 0.5, X.shape), L)
    Yt = wrap_positions(Y + rng.normal(0, 0.5, Y.shape), L)
    tht = th + rng.normal(size=m)
    out = np.empty(2 * n + 3 * m)
    _step_vector(X, Y, th, Xt, Yt, tht, L, out)
    want = np.concatenate([minimal_image(Xt - X, L).ravel(), minimal_image(Yt - Y, L).ravel(), tht - th])
    np.testing.assert_allclose(out, want, atol=1e-14)
    fc = np.array([-1, 0, 0, 2, 1, -1, 2])
    cf = np.array([0.25, 0.0, 1.0])
    dY, dth = rng.normal(size=(m, 2)), rng.normal(size=m)
    oY, oth = np.empty_like(dY), np.empty_like(dth)
    _scale_fibre_steps(dY, dth, fc, cf, oY, oth)
    f = np.where(fc >= 0, cf[np.maximum(fc, 0)], 1.0)
    np.testing.assert_array_equal(oY, dY * f[:, None])
    np.testing.assert_array_equal(oth, dth * f)


def _captured_relax_input(name: str) -> Tissue:
    """A relax input captured from a paper-grid job by benchmarks/capture_relax.py (tests/data)."""
    from pathlib import Path

    z = np.load(Path(__file__).parent / "data" / f"{name}.npz")
    return Tissue(box_length=float(z["box_length"]), X=z["X"], R=z["R"], eta=z["eta"], Y=z["Y"], theta=z["theta"],
                  is_new=z["is_new"], W_cell=z["W_cell"], pairs=z["pairs"], ell=z["ell"], Z=np.zeros((0, 2)),
                  t=float(z["t"]), phase="reconstruction")


def test_lbfgs_accepts_link_errors_above_the_trigger_where_a_projection_stalls():
    """Regression (model version 5): moderate tissue, nu_f* 0.25, P_f 0.4, nu_D* 0.5, seed 1,
    t = 58.55 of the v4 grid (190 cells, 1531 fibres, 634 links; that job took 560 s). A small
    nearly singular cluster sits at the link errors accepted until version 4 (the trigger, 0.5
    link_tol), and its projection stalls just above them: every trial that moved it missed the
    target, the cluster was frozen and the step ran to the cap. Accepting iterates up to
    solver_link_accept_factor = 0.9 link_tol (the projection still triggers at 0.5) lets it move."""
    t = _captured_relax_input("stalled_projection_relax_input")
    p = Params(solver_max_iter=150)
    ov, le = M.constraint_violations(t, p)
    assert 0.99 * p.solver_projection_trigger * p.link_tol <= le <= p.solver_projection_trigger * p.link_tol
    out, info = M.relax(t, p)
    assert info.converged and info.residual <= p.solver_residual_rtol and info.iterations < 150
    assert info.max_link_error <= p.solver_link_accept_factor * p.link_tol and info.max_overlap <= p.overlap_tol
    assert info.max_link_error > p.solver_projection_trigger * p.link_tol  # it used the wider bound
    # version 4's bound: the step does not converge within the cap
    _, old = M.relax(t, p.replace(solver_link_accept_factor=p.solver_projection_trigger))
    assert not old.converged and old.residual > 0.05 and info.energy < old.energy


def test_lbfgs_accepts_a_plain_armijo_decrease_where_the_merit_is_round_off():
    """Regression (model version 5): regular tissue, nu_f* 1, P_f 0.5, nu_D* 1, seed 1, t = 80.05 of
    the v4 grid (190 cells, 1597 fibres, 997 links). A nearly singular 35-link cluster carries
    multipliers of about 1e9, so the merit's mu.(Psi' - Psi) along a tangent step is the tangent
    projection's round-off, larger than the decrease of W_delta and of either sign at every step
    length: version 4 stopped after 4 iterations at residual 0.18 ("no step lowers the merit")
    with W 0.9 % above the minimum reached here. A trial that passes the plain Armijo test on
    W_delta is now accepted too (checked to fail without that rule)."""
    t = _captured_relax_input("singular_merit_relax_input")
    p = Params(solver_max_iter=200)
    out, info = M.relax(t, p)
    assert info.converged and info.residual <= p.solver_residual_rtol
    assert info.iterations > 10 and info.energy < 3090.0 < info.energy_start
    assert info.max_link_error <= p.link_tol and info.max_overlap <= p.overlap_tol
    assert M.stationarity_residual(out, p) <= 1.5 * p.solver_residual_rtol


def test_residual_is_absolute_below_the_force_floor(monkeypatch):
    """Regression (model version 5): dynamic tissue, nu_f* 0.25, P_f 0.2, nu_D* 1, seed 2, t = 104.55
    of the v4 grid: a degraded network (1280 fibres, 59 links, W = 40) that relaxes to an almost
    force-free state, |grad W_delta|_M from 6.9 to 1e-6. The relative residual stays near 1 there
    (round-off over round-off), and version 4 recorded it for every later step of the job. Relative
    to max(|grad W_delta|_M, RESIDUAL_FORCE_FLOOR) the test is absolute below the floor."""
    from ecmfate.mechanics import stationarity

    t = _captured_relax_input("force_free_relax_input")
    p = Params()
    out, info = M.relax(t, p)
    assert info.converged and info.residual <= p.solver_residual_rtol and info.iterations < 150
    _, gX, gY, gth = M.energy_and_gradient(out, p)
    gnorm = math.sqrt(np.sum(gX**2) + np.sum(gY**2) + p.solver_theta_factor * np.sum(gth**2))
    assert gnorm < stationarity.RESIDUAL_FORCE_FLOOR == 1.0  # the stop was absolute
    # the twin agrees: the residual relative to the floor, and without it a relative residual ~ 1
    assert M.stationarity_residual(out, p) <= p.solver_residual_rtol
    monkeypatch.setattr(stationarity, "RESIDUAL_FORCE_FLOOR", 0.0)
    assert M.stationarity_residual(out, p) > 0.3
    _, old = M.relax(t, p)
    assert old.residual > 0.3


def test_lbfgs_relaxes_a_captured_input_whose_cluster_sits_at_the_trigger():
    """Regression (model version 4): the relax input of one reconstruction step of the paper grid
    (moderate tissue, nu_f* 1, P_f 0.5, nu_D* 0.5, seed 3, t = 47.65; tests/data, 190 cells, 1509
    fibres, 857 links), where a nearly singular 30-link cluster sits exactly at the projection
    trigger. Every trial that moved it crossed the trigger; its projection, a long move, raised
    W_delta by about 5 and failed the merit test, and the whole step was halved each time: model
    version 3 took 400 iterations, 8927 backtracks and 60 s there and stopped at residual 0.05. A
    failed merit test now shortens first the steps of the clusters whose projection moved further
    than their step."""
    t = _captured_relax_input("parked_cluster_relax_input")
    p = Params(solver_max_iter=150)
    order, starts = M._link_clusters(t.pairs, t.n_fibers)
    err = np.empty(len(starts) - 1)
    M._cluster_link_errors(t.Y, t.theta, t.pairs[order], t.ell[order], t.box_length, starts, err)
    trigger = p.solver_projection_trigger * p.link_tol * p.L_f
    assert 0.99999 * trigger <= err.max() <= trigger and np.diff(starts)[err.argmax()] == 30
    out, info = M.relax(t, p)
    assert info.converged and info.residual <= p.solver_residual_rtol
    assert info.iterations < 150 and info.backtracks < 100
    assert info.max_link_error <= p.link_tol and info.max_overlap <= p.overlap_tol


def test_projection_guard_refactors_a_cluster_whose_pivot_is_round_off(params):
    """Regression (found by the model version 6 grid): regular tissue, nu_f* 1, P_f 0.4, nu_D* 1, seed
    1, the step at t = 43.7 stopped after 3 iterations at residual 257. tests/data/round_off_pivot_state
    is that step's output (190 cells, 1465 fibres, 850 links). A cluster of 22 links on 16 fibres has
    three exactly redundant links and a nearly singular direction (singular values of M^1/2 J^T down
    to 3e-7 of the largest); its first Cholesky factor keeps a pivot at round-off level, and the
    "projected" gradient has an M-norm 1000 times the gradient's, which no exact projection can
    produce. The guard of the tangent projection (always on since issue 29; the option
    solver_projection_guard from model version 8) factors the cluster again with a larger pivot
    threshold: its result is checked here against a dense twin, the SVD projection that drops the
    singular directions below 1e-6 of the largest (the ones the re-factored Cholesky drops)."""
    from ecmfate.mechanics.tangent import NO_DIRS, _links_chol_solve, _links_JM, _links_prepare

    t = _captured_relax_input("round_off_pivot_state")
    p = Params()
    w = p.solver_theta_factor
    order, starts = M._link_clusters(t.pairs, t.n_fibers)
    pairs, ell = t.pairs[order], t.ell[order]
    _, _, gY, gth = M.energy_and_gradient(t, p, smoothing=p.solver_kink_smoothing)
    fc = M._fibre_clusters(pairs, starts, t.n_fibers)

    def mnorm(vY, vth):
        return math.sqrt(np.sum(vY**2) + w * np.sum(vth**2))

    # the kernels' first factorisation, cluster by cluster: which projection removes more than the gradient?
    pk, pm, P, F, fo, K, ko = _links_prepare(t.theta, pairs, ell, w, starts, M.DIRECT_MAX_LINKS, NO_DIRS, NO_DIRS)
    b = np.empty((len(pairs), 2))
    _links_JM(pairs, ell, pk, pm, w, gY, gth, b, 0, len(pairs))
    bad = []
    for q in np.flatnonzero(fo >= 0):
        a0, e0 = starts[q], starts[q + 1]
        n = 2 * (e0 - a0)
        mu0 = np.zeros((len(pairs), 2))
        _links_chol_solve(b, mu0, a0, e0, F[fo[q]:fo[q] + n * n].reshape(n, n), K[ko[q]:ko[q] + n], np.empty(n),
                          np.empty(n))
        f = np.flatnonzero(fc == q)
        if np.sum(mu0[a0:e0] * b[a0:e0]) > (1 + 1e-9) * mnorm(gY[f], gth[f]) ** 2:  # |g|^2 - |g_T|^2 = mu.b > |g|^2
            bad.append((q, mu0[a0:e0]))
    assert len(bad) == 1
    q, mu0 = bad[0]
    a0, e0 = starts[q], starts[q + 1]
    f = np.flatnonzero(fc == q)
    assert (e0 - a0, len(f)) == (22, 16)
    local = {int(k): i for i, k in enumerate(f)}  # the cluster alone, its fibres renumbered, links in order
    sub = np.array([[local[int(k)], local[int(m)]] for k, m in pairs[a0:e0]])
    th, el, g_Y, g_th = t.theta[f], ell[a0:e0], gY[f], gth[f]
    J = M.links_jacobian_reference(th, sub, el, len(f))
    g = np.concatenate([g_Y.ravel(), g_th])
    unguarded = g - J.T @ mu0.ravel()
    assert mnorm(unguarded[:32].reshape(-1, 2), unguarded[32:]) > 100.0 * mnorm(g_Y, g_th)  # the garbage
    # the guarded kernel on the cluster against the dense twin
    s_order, s_starts = M._link_clusters(sub, len(f))
    assert np.array_equal(s_order, np.arange(22)) and len(s_starts) == 2
    gY2, gth2, mu = g_Y.copy(), g_th.copy(), np.zeros((22, 2))
    assert M._tangent_links(th, sub, el, w, gY2, gth2, mu, 1e-5, 1000, s_starts, M.DIRECT_MAX_LINKS) == 0  # no CG
    rY, rth, _ = M.tangent_projection_reference(th, sub, el, w, g_Y, g_th, rcond=1e-6)
    assert mnorm(gY2 - rY, gth2 - rth) <= 1e-4 * mnorm(g_Y, g_th)
    assert mnorm(gY2, gth2) <= mnorm(g_Y, g_th)  # a projection
    Mw = np.concatenate([np.ones(32), np.full(16, w)])
    assert np.abs(J @ (Mw * np.concatenate([gY2.ravel(), gth2]))).max() <= 1e-7 * mnorm(g_Y, g_th)  # tangent
    # and the minimiser from that state: the residual is small, the relax converges
    assert M.stationarity_residual(t, p) < 0.1
    out, info = M.relax(t, p)
    assert info.converged and info.residual <= p.solver_residual_rtol and info.iterations < 50


def test_newton_settle_exit_on_a_flattened_loop():
    """A link cluster captured from a reconstruction step (20 fibres, 26 links: five fibre diamonds
    flattened by the mechanics, sigma_min(J) ~ 4e-6), as Gauss-Seidel left it after a small tangent
    step: its least-squares floor (max |Psi| ~ 4e-5) lies above the projection target (1.2e-5),
    so Newton without the settle exit creeps along the floor for all 200 iterations and moves
    fibres by almost a fibre length (in the run, raising W by 25 at every trial: 400 iterations
    per step). With the settle exit (NEWTON_SETTLE: max |Psi| <= half the trigger and an iteration
    lowering sum |Psi|^2 by less than half) it stops within a few iterations, moves the fibres by
    a few hundredths, and leaves the cluster below the trigger; the dense twin agrees."""
    from pathlib import Path

    from ecmfate.mechanics.links import NEWTON_STALL_RTOL, _link_clusters

    d = np.load(Path(__file__).parent / "data" / "flattened_loop_newton_input.npz")
    Y0, th0, L, w, tol = d["Y"], d["theta"], float(d["L"]), float(d["w_th"]), float(d["tol"])
    settle = 0.5 * float(d["trigger"])
    order, starts = _link_clusters(d["pairs"], len(th0))
    pairs, ell = d["pairs"][order], d["ell"][order]

    def move(Y, th):
        return float(np.max(np.hypot(*(Y - Y0).T) + 0.5 * float(d["L_f"]) * np.abs(th - th0)))

    Y, th = Y0.copy(), th0.copy()
    nn, _, worst = M._project_links_newton(Y, th, pairs, ell, L, w, tol, 200, 1000, starts, NEWTON_STALL_RTOL)
    assert nn == 200 and worst > tol and move(Y, th) > 0.5  # the creep
    Y, th = Y0.copy(), th0.copy()
    nn, _, worst = M._project_links_newton(Y, th, pairs, ell, L, w, tol, 200, 1000, starts, NEWTON_STALL_RTOL,
                                           settle)
    assert nn <= 10 and worst <= settle and move(Y, th) < 0.1
    rY, rth, rn, rworst = M.project_links_newton_reference(Y0, th0, pairs, ell, L, w, tol, 200, NEWTON_STALL_RTOL,
                                                           settle)
    assert rn == nn and rworst <= settle
    # the kernel solves each Newton system by PCG to tol / 10, the twin densely: on this nearly
    # singular system their steps differ by ~1e-6 (of moves ~0.05)
    np.testing.assert_allclose(Y, rY, atol=1e-5)
    np.testing.assert_allclose(th, rth, atol=1e-5)


def _inconsistent_loop():
    """A link cluster captured from the third kind of slow window of the version 8 grid (regular
    tissue, nu_f* 2, P_f 0.4, nu_D* 1, seed 1, the step at t = 57.05): 12 fibres, 17 links, two thin
    four-fibre loops and a fibre linked to all four fibres of one of them; J is rank-deficient and the
    loops are nearly inconsistent (least-squares floor of max |Psi| ~ 4.2e-4, between the settle
    level 3e-4 and the trigger 6e-4). ``Y``, ``theta``: after a tangent step of 1e-4 from its rest
    state ``Y_rest``, ``theta_rest`` (max |Psi| exactly at the trigger there, just above it after the
    step)."""
    from pathlib import Path

    from ecmfate.mechanics.links import _link_clusters

    d = dict(np.load(Path(__file__).parent / "data" / "inconsistent_loop_cluster.npz"))
    order, starts = _link_clusters(d["pairs"], len(d["theta"]))
    d["pairs"], d["ell"], d["starts"] = d["pairs"][order], d["ell"][order], starts
    return d


def test_an_inconsistent_loop_is_marked_and_then_held_at_its_link_errors():
    """With the default trigger, the per-cluster projection of the captured loop after a tangent
    step ends in a Newton creep along its floor (above the settle level): fibres move by ~0.2 (in the
    run, +2.2 in W at every trial that moved the cluster: every step from t = 57 to 63 took 400
    iterations), and the cluster is marked. Held at the link errors of its rest state instead, the
    same trial projects back onto them with a move of O(h^2) for a step of length h; the kernel and
    its dense twin agree."""
    d = _inconsistent_loop()
    p = Params()
    L, pairs, ell, starts = float(d["L"]), d["pairs"], d["ell"], d["starts"]
    w, tol = float(d["w_th"]), float(d["tol"])
    trig = float(d["trigger"])
    assert trig == pytest.approx(p.solver_projection_trigger * p.link_tol * p.L_f)
    assert tol == pytest.approx(PROJECTION_TOL_FACTOR * p.link_tol * p.L_f)

    def move(Y, th, Y0, th0):
        return float(np.max(np.hypot(*(Y - Y0).T) + 0.5 * p.L_f * np.abs(th - th0)))

    Y0, th0 = d["Y"], d["theta"]
    Y, th = Y0.copy(), th0.copy()
    stalled = np.zeros(len(starts) - 1, np.bool_)
    le = M._link_errors_max(Y, th, pairs, ell, L)
    work, le_after, moved = M.constraints._project_cluster_group(Y, th, pairs, ell, L, p, starts, le, trig,
                                                                NEWTON_SETTLE * trig, stalled)
    assert trig < le < 1.01 * trig
    assert moved and stalled[0] and le_after > NEWTON_SETTLE * trig and work > 1000
    assert move(Y, th, Y0, th0) > 0.1  # the creep
    # held at the rest state's Psi: steps of length h (along the captured one) come back by O(h^2)
    Yr, thr = d["Y_rest"], d["theta_rest"]
    psi_ref = M.links_residual_reference(Yr, thr, pairs, ell, L)
    step = move(Y0, th0, Yr, thr)  # the captured tangent step (1.2e-3)
    moves = []
    for h in (10.0, 30.0, 100.0):  # x the captured step
        Ys, ths = Yr + h * (Y0 - Yr), thr + h * (th0 - thr)
        Y, th = Ys.copy(), ths.copy()
        nn, _, worst = M.links._hold_links_newton(Y, th, pairs, ell, L, w, psi_ref, tol, 200, 1000, starts)
        assert 1 <= nn <= 3 and worst <= tol
        rY, rth, rn, rworst = M.links.hold_links_newton_reference(Ys, ths, pairs, ell, L, w, psi_ref, tol, 200)
        assert rn == nn and rworst <= tol
        moves.append(move(Y, th, Ys, ths))
        # PCG to tol / 10 against the dense solve: J is rank-deficient, so the two corrections may
        # differ along its near-null space (by ~10 % of the move), not in size
        assert move(rY, rth, Ys, ths) == pytest.approx(moves[-1], rel=0.05)
        assert move(Y, th, rY, rth) <= 0.2 * moves[-1]
    assert moves[2] < 0.05 * 100.0 * step  # a short move back, where Psi = 0 needed 0.2 after a step of 1.2e-3
    assert 7 < moves[1] / moves[0] < 11 and 9 < moves[2] / moves[1] < 13  # O(h^2): 9 and 11.1


def test_projection_with_held_clusters(params):
    """_project with a mask of held clusters: an empty mask is the plain per-cluster projection bit
    for bit; a held cluster is projected back onto its psi_ref (here its displaced link errors
    themselves: untouched, and another psi_ref: reached); the other clusters are projected as
    without the mask (Gauss-Seidel here, which is cluster by cluster)."""
    t = _linked_tissue(params, 22)
    order, starts = M._link_clusters(t.pairs, t.n_fibers)
    pairs, ell = t.pairs[order], t.ell[order]
    L = t.box_length
    p = params
    rng = np.random.default_rng(4)
    Y0 = t.Y + rng.normal(0, 6e-4, t.Y.shape)
    th0 = t.theta.copy()
    err = np.empty(len(starts) - 1)
    M._cluster_link_errors(Y0, th0, pairs, ell, L, starts, err)
    trig = p.solver_projection_trigger * p.link_tol * p.L_f
    tol = PROJECTION_TOL_FACTOR * p.link_tol * p.L_f
    assert (err > trig).sum() >= 4
    fc = M._fibre_clusters(pairs, starts, t.n_fibers)
    nl = M.update_neighbour_lists(None, t, p)

    def project(raised, psi_ref=None):
        X, Y, th = t.X.copy(), Y0.copy(), th0.copy()
        out = M.constraints._project(X, t.R, Y, th, pairs, ell, L, p, nl, starts, per_cluster=True, raised=raised,
                                     psi_ref=psi_ref)
        return Y, th, out

    Ya, tha, a = project(None)
    Yb, thb, b = project(np.zeros(len(err), np.bool_))
    assert np.array_equal(Ya, Yb) and np.array_equal(tha, thb) and a == b
    # held clusters lie within the acceptance bound in a relax (accepted iterates do)
    above = np.flatnonzero((err > trig) & (err <= p.solver_link_accept_factor * p.link_tol * p.L_f))
    assert len(above) >= 2
    held = np.zeros(len(err), np.bool_)
    held[above[:2]] = True
    psi0 = M.links_residual_reference(Y0, th0, pairs, ell, L)
    psi_ref = psi0.copy()
    q1 = above[1]
    psi_ref[starts[q1]:starts[q1 + 1]] *= 0.5  # the second held cluster is asked to halve its errors
    Yr, thr, r = project(held.copy(), psi_ref)
    psi = M.links_residual_reference(Yr, thr, pairs, ell, L)
    for q in range(len(err)):
        f = fc == q
        if q == above[0]:
            assert np.array_equal(Yr[f], Y0[f]) and np.array_equal(thr[f], th0[f])
        elif q == q1:
            sl = slice(starts[q], starts[q + 1])
            assert np.max(np.hypot(*(psi[sl] - psi_ref[sl]).T)) <= tol and not np.array_equal(Yr[f], Y0[f])
        else:
            assert np.array_equal(Yr[f], Ya[f]) and np.array_equal(thr[f], tha[f])
