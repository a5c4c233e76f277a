"""The minimiser's options, each with a test that fails when relax ignores it, and the kernels of
the stopping test and of the link projections that had no twin (issue 29). docs/reliability.md
sec. 8 names the mutation each test catches.

Every option test runs ``mechanics.relax`` and checks what the option is for against a number
computed here (a displacement, the gradient, an energy), not against another run of the same code
path alone."""

import math

import numpy as np
import pytest
from conftest import random_tissue

from ecmfate import mechanics as M
from ecmfate.neighbours import pairs_within
from ecmfate.params import Params
from ecmfate.state import minimal_image, wrap_positions

#: side 10, 60 fibres (the paper's fibre density is 74 here), 6 cells
SMALL = dict(domain_area=100.0, n_fibers=60, N_omega=100)


@pytest.fixture(scope="module")
def p():
    return Params(**SMALL)


@pytest.fixture(scope="module")
def strained(p):
    """A random state (linked crossings, separated cells): far from its minimum."""
    return random_tissue(p, seed=3, n_cells=6)


@pytest.fixture(scope="module")
def free(p):
    """A random state without links whose cells are far apart (no contact within overlap_tol): the
    KKT-reduced gradient is the gradient itself."""
    t = random_tissue(p, seed=1, n_cells=6, link_prob=0.0)
    L = t.box_length
    gaps = [(np.hypot(*minimal_image(t.X[i] - t.X[j], L)) - t.R[i] - t.R[j]) / (t.R[i] + t.R[j])
            for i in range(t.n_cells) for j in range(i)]
    assert t.n_links == 0 and min(gaps) > 1.0
    return t


@pytest.fixture(scope="module")
def minimum(p, strained):
    """``strained`` relaxed to residual 1e-4."""
    out, info = M.relax(strained, p.replace(solver_max_iter=3000, solver_residual_rtol=1e-4))
    assert info.converged and info.residual <= 1e-4 and out.n_links >= 4
    return out


def _displacements(a, b):
    """(cells' |dX|, fibres' |dY|, fibres' tip displacement L_f/2 |dtheta|), minimal image, theta mod pi."""
    L = a.box_length
    dth = (a.theta - b.theta + np.pi / 2) % np.pi - np.pi / 2
    return (np.hypot(*minimal_image(a.X - b.X, L).T), np.hypot(*minimal_image(a.Y - b.Y, L).T), 0.6 * np.abs(dth))


def _step(a, b):
    """z(a) - z(b) as (dX, dY, dtheta) (minimal image, theta mod pi)."""
    L = a.box_length
    return minimal_image(a.X - b.X, L), minimal_image(a.Y - b.Y, L), (a.theta - b.theta + np.pi / 2) % np.pi - np.pi / 2


def _with_link_error(t, p, frac):
    """``t`` with one linked fibre shifted until the largest link error is ``frac`` link_tol (bisection)."""
    s = t.copy()
    k = int(t.pairs[0, 0])
    v = np.array([1.0, 0.3]) / math.hypot(1.0, 0.3)
    lo, hi = 0.0, 0.01
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        s.Y[k] = t.Y[k] + mid * v
        if M.constraint_violations(s, p)[1] < frac * p.link_tol:
            lo = mid
        else:
            hi = mid
    assert M.constraint_violations(s, p)[1] == pytest.approx(frac * p.link_tol, rel=1e-6)
    return s


# ------------------------------------------------------------------------------ the options
def test_solver_max_iter_caps_the_iterations(p, strained):
    for k in (1, 7):
        _, info = M.relax(strained, p.replace(solver_max_iter=k))
        assert info.iterations == k and not info.converged
    _, info = M.relax(strained, p)
    assert info.converged and info.iterations > 7


def test_solver_residual_rtol_is_where_it_stops(p, strained):
    """Each relax stops at the first iterate whose residual is below its tolerance: a loose one
    earlier, above the tight one's; an independent evaluation of the returned state agrees."""
    loose, il = M.relax(strained, p.replace(solver_residual_rtol=0.1))
    tight, it = M.relax(strained, p.replace(solver_residual_rtol=1e-3))
    assert il.converged and it.converged
    assert 1e-3 < il.residual <= 0.1 and it.residual <= 1e-3
    assert il.iterations < it.iterations
    assert M.stationarity_residual(loose, p) == pytest.approx(il.residual, rel=1e-6)
    assert M.stationarity_residual(tight, p) == pytest.approx(it.residual, rel=1e-6)


def test_solver_lbfgs_memory_is_the_number_of_pairs_kept(p, strained):
    """The memory holds solver_lbfgs_memory pairs, and it changes the iterates (each run still converges)."""
    runs = []
    for mem in (1, 3, 8):
        out, info = M.relax(strained, p.replace(solver_lbfgs_memory=mem, solver_residual_rtol=1e-3))
        hist = info.neighbour_lists.solver_history[1]
        assert info.converged and info.residual <= 1e-3
        assert hist.S.shape[0] == mem and 0 < hist.count <= mem
        runs.append(out)
    assert not runs[0].identical_to(runs[1]) and not runs[1].identical_to(runs[2])


def test_solver_kink_smoothing_is_the_width_of_the_rounded_energy(p, strained):
    """relax descends on W_delta with delta = solver_kink_smoothing and reports it in energy_smoothed:
    W itself for delta = 0, the rounded energy of the returned state (evaluated here with that delta)
    otherwise, above W by at most W~ delta / (4 g) per elementary term."""
    ends = []
    for delta in (0.0, 0.01, 0.02):
        q = p.replace(solver_kink_smoothing=delta, solver_max_iter=10)
        out, info = M.relax(strained, q)
        assert info.energy == pytest.approx(M.energy(out, q), rel=1e-12)
        if delta == 0.0:
            assert info.energy_smoothed == pytest.approx(info.energy, rel=1e-13)
        else:
            assert info.energy_smoothed == pytest.approx(M.energy(out, q, smoothing=delta), rel=1e-12)
            terms = M.energy_terms(out, q)["terms_in_support"]
            g_min = q.g(q.d0)  # the smallest support size (fibre-fibre: g(2 d0) is larger)
            assert 0.0 < info.energy_smoothed - info.energy <= terms * q.W1 * delta / (4 * g_min)
        ends.append(info.energy)
    assert len(set(ends)) == 3  # three objectives, three paths


def test_solver_max_step_caps_every_displacement(p, free):
    """A first step far longer than the cap (solver_step 1): every agent moves by at most
    solver_max_step (fibres: the centre and the tip separately), and the cap is reached."""
    for cap in (0.01, 0.04):
        out, info = M.relax(free, p.replace(solver_step=1.0, solver_max_step=cap, solver_max_iter=1,
                                            solver_residual_rtol=1e-9))
        assert info.iterations == 1 and info.energy < info.energy_start  # the step was taken
        moves = _displacements(out, free)
        assert max(m.max() for m in moves) <= cap * (1 + 1e-9)
        assert max(m.max() for m in moves) >= cap * (1 - 1e-9)


@pytest.mark.parametrize("tau, w, delta", [(1e-4, 12.0 / 1.44, 0.02), (5e-5, 2.0, 0.005)])
def test_the_first_step_is_solver_step_times_the_metric_times_the_gradient(p, free, tau, w, delta):
    """Before the memory holds a pair, the step is -solver_step M grad W_delta with the metric
    M = diag(1, 1, solver_theta_factor) per fibre and delta = solver_kink_smoothing (a short step:
    accepted at once, not capped, and nothing to project): dX = -tau g_X, dY = -tau g_Y,
    dtheta = -tau w g_theta, to rounding (the two deltas' gradients differ here by up to 3.5)."""
    q = p.replace(solver_step=tau, solver_theta_factor=w, solver_kink_smoothing=delta, solver_max_iter=1,
                  solver_residual_rtol=1e-9)
    _, gX, gY, gth = M.energy_and_gradient(free, q, smoothing=delta)
    out, info = M.relax(free, q)
    assert info.iterations == 1 and info.backtracks == 0
    dX, dY, dth = _step(out, free)
    scale = tau * max(np.abs(gX).max(), np.abs(gY).max(), w * np.abs(gth).max())
    assert scale < q.solver_max_step
    np.testing.assert_allclose(dX, -tau * gX, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(dY, -tau * gY, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(dth, -tau * w * gth, rtol=0, atol=1e-12 * scale)


def test_solver_theta_factor_is_the_metric_of_the_residual(p, free):
    """The relative KKT residual is measured in |v|_M^2 = |v_X|^2 + |v_Y|^2 + w |v_theta|^2 (w =
    solver_theta_factor): two cells pressed into contact by a force along their axis, and a free fibre
    turning, so that the contact removes the cells' part only and the residual depends on w."""
    L = 10.0
    from ecmfate.state import Tissue

    t = Tissue(box_length=L, X=np.array([[-0.5, 0.0], [0.5, 0.0]]), R=np.array([0.5, 0.5]), eta=np.zeros(2),
               Y=np.array([[-1.2, 0.0], [1.2, 0.0]]), theta=np.array([1.0, 1.0]), W_cell=np.full(2, 12.0))
    got = []
    for w in (12.0 / 1.44, 2.0, 20.0):
        q = Params(**SMALL, solver_theta_factor=w)
        _, gX, gY, gth = M.energy_and_gradient(t, q, smoothing=q.solver_kink_smoothing)
        # the contact multiplier takes the cells' push along their axis (exact NNLS of the two-column problem)
        u = np.array([1.0, 0.0])
        lam = max(0.0, (gX[1] - gX[0]) @ u / 2.0)
        rX = gX + lam * np.array([u, -u])
        want = math.sqrt((np.sum(rX**2) + np.sum(gY**2) + w * np.sum(gth**2))
                         / max(np.sum(gX**2) + np.sum(gY**2) + w * np.sum(gth**2), 1.0))
        assert lam > 0 and np.abs(gth).max() > 0.1 * np.abs(gX).max()
        got.append(M.stationarity_residual(t, q))
        assert got[-1] == pytest.approx(want, rel=1e-9)
    assert len(set(got)) == 3


def test_solver_theta_factor_is_the_metric_of_the_link_projection(p):
    """One displaced link projected by project_constraints (the relax's projection, Gauss-Seidel
    sweeps in the metric M^-1) equals the NumPy twin of the sweeps with w = solver_theta_factor, and
    two metrics give two projections."""
    from ecmfate.mechanics.constraints import GS_SWEEPS, PROJECTION_TOL_FACTOR
    from ecmfate.state import Tissue

    L = 10.0
    Y = np.array([[0.0, 0.0], [0.35, 0.3]])
    th = np.array([0.2, 1.4])
    ell = np.array([[0.3, -0.2]])
    t = Tissue(box_length=L, X=np.zeros((0, 2)), R=np.zeros(0), eta=np.zeros(0), Y=Y, theta=th,
               W_cell=np.full(2, 10.0), pairs=np.array([[0, 1]]), ell=ell)
    psi = M.links_residual_reference(Y, th, t.pairs, ell, L)
    t.Y[1] += psi[0] + [0.004, -0.003]  # a link error of 5e-3 (above the trigger)
    ends = []
    for w in (2.0, 20.0):
        q = p.replace(solver_theta_factor=w)
        out = M.project_constraints(t, q)
        tol = PROJECTION_TOL_FACTOR * q.link_tol * q.L_f
        rY, rth = M.project_links_gs_reference(t.Y, t.theta, t.pairs, t.ell, L, w, tol, GS_SWEEPS)
        np.testing.assert_allclose(minimal_image(out.Y - rY, L), 0.0, atol=1e-12)
        np.testing.assert_allclose(out.theta, rth, atol=1e-12)
        ends.append(out.theta.copy())
    assert np.abs(ends[0] - ends[1]).max() > 1e-4


def test_solver_armijo_decides_which_step_is_accepted(p, free):
    """One iteration with a long first step: with sigma = 0.1 it is taken at once; sigma = 0.9 asks for
    90 % of the linear decrease, so the step is halved first. Either accepted step satisfies
    W_delta(z') <= W_delta(z) + sigma grad W_delta . (z' - z), computed here for its own sigma."""
    E0 = M.energy(free, p, smoothing=p.solver_kink_smoothing)
    _, gX, gY, gth = M.energy_and_gradient(free, p, smoothing=p.solver_kink_smoothing)
    backtracks = {}
    for sigma in (0.1, 0.9):
        q = p.replace(solver_step=1e-2, solver_armijo=sigma, solver_max_iter=1, solver_residual_rtol=1e-9)
        out, info = M.relax(free, q)
        dX, dY, dth = _step(out, free)
        slope = float(np.sum(gX * dX) + np.sum(gY * dY) + np.sum(gth * dth))
        assert slope < 0.0 and info.energy_smoothed <= E0 + sigma * slope
        backtracks[sigma] = info.backtracks
    assert backtracks[0.1] == 0 < backtracks[0.9]


def test_solver_projection_trigger_decides_when_the_links_are_projected(p, minimum):
    """A minimum with one link error at 0.6 link_tol: with the trigger at 0.5 link_tol the first
    trial projects that cluster (projection work, the error below the trigger), with the trigger at
    0.7 nothing is projected and the error stays."""
    s = _with_link_error(minimum, p, 0.6)
    runs = {}
    for trig in (0.5, 0.7):
        _, info = M.relax(s, p.replace(solver_projection_trigger=trig, solver_max_iter=1, solver_residual_rtol=1e-9))
        runs[trig] = info
    assert runs[0.5].projection_work > 0 and runs[0.5].max_link_error < 0.5 * p.link_tol
    assert runs[0.7].projection_work == 0 and runs[0.7].max_link_error == pytest.approx(0.6 * p.link_tol, rel=1e-4)


def test_solver_link_accept_factor_is_the_bound_of_accepted_iterates(p, minimum):
    """A start with a link error at 0.7 link_tol lies within the bound 0.9 link_tol (relax leaves it
    as it is: no iteration here) and outside 0.6 link_tol (relax first projects it within the bound)."""
    s = _with_link_error(minimum, p, 0.7)
    out, info = M.relax(s, p.replace(solver_link_accept_factor=0.9, solver_max_iter=0))
    assert info.projection_work == 0 and out.identical_to(s.copy().canonicalise())
    out, info = M.relax(s, p.replace(solver_link_accept_factor=0.6, solver_max_iter=0))
    assert info.projection_work > 0 and info.max_link_error <= 0.6 * p.link_tol


# ---------------------------------------------------------------- L-BFGS against a plain descent
def _projected_gradient(t, p, target, max_iter):
    """A plain projected-gradient descent written here: z <- P(z - tau M g_T) with g_T the gradient of
    W_delta projected onto the tangent space of the links (the dense twin), P = project_constraints,
    the Armijo test on W_delta with sigma = solver_armijo, tau halved until it passes and doubled after
    a step accepted at the first try. Returns the number of residual evaluations until the relative
    KKT residual <= target, as relax counts its iterations (None if max_iter is reached)."""
    delta, w, L = p.solver_kink_smoothing, p.solver_theta_factor, t.box_length
    z, tau = t, p.solver_step
    E = M.energy(z, p, smoothing=delta)
    for it in range(1, max_iter + 1):
        if M.stationarity_residual(z, p) <= target:
            return it
        _, gX, gY, gth = M.energy_and_gradient(z, p, smoothing=delta)
        gTY, gTth, _ = M.tangent_projection_reference(z.theta, z.pairs, z.ell, w, gY, gth)
        first = True
        while True:
            trial = z.copy()
            trial.X = wrap_positions(z.X - tau * gX, L)
            trial.Y = wrap_positions(z.Y - tau * gTY, L)
            trial.theta = z.theta - tau * w * gTth
            trial = M.project_constraints(trial, p)
            Et = M.energy(trial, p, smoothing=delta)
            dX, dY, dth = _step(trial, z)
            if Et <= E + p.solver_armijo * float(np.sum(gX * dX) + np.sum(gY * dY) + np.sum(gth * dth)):
                break
            tau *= 0.5
            first = False
            assert tau > 1e-12
        z, E = trial, Et
        if first:
            tau *= 2.0
    return None


def test_lbfgs_reaches_its_residual_in_fewer_iterations_than_a_plain_projected_gradient():
    """The end of a small homeostasis (side 12: 21 cells grown for 6 t_ref among 177 fibres) after one
    more growth step (R^3 += 7e-4), projected onto the constraints: relax reaches the residual 1e-3 it
    reports; the plain projected gradient of this test, from the same start to the same residual,
    needs more than three times its iterations (stopped there; measured 37 against 456)."""
    from ecmfate import protocols

    # model version 10's population rule and draws (the state the iteration counts were measured on)
    p = Params(domain_area=144.0, n_fibers=177, N_omega=144, n_cells_target=21, t_homeostasis=6.0,
               snapshot_every=0.0, snapshot_times=(), diamond_links="always", cell_population_cap="always",
               density_smoothing_length=0.0)
    start = protocols.homeostasis(p, 1).snapshots[-1]
    assert start.n_cells == 21 and start.n_links > 20
    start.R = np.cbrt(start.R**3 + 7e-4)
    start = M.project_constraints(start, p)
    q = p.replace(solver_residual_rtol=1e-3)
    out, info = M.relax(start, q)
    assert info.converged and info.residual <= 1e-3 and info.iterations >= 10
    assert M.stationarity_residual(out, q) <= 1e-3 * (1 + 1e-6)
    assert _projected_gradient(start, q, 1e-3, 3 * info.iterations) is None


# ----------------------------------------------------- kernels without a twin until issue 29
def _contact_columns(X, R, L, gap_tol):
    """grad_X Phi_ij of every pair with relative gap <= gap_tol (all pairs, NumPy)."""
    cols = []
    for i in range(len(X)):
        for j in range(i + 1, len(X)):
            d = minimal_image(X[i] - X[j], L)
            dist = float(np.hypot(*d))
            s = R[i] + R[j]
            if (dist - s) / s <= gap_tol:
                v = np.zeros(X.size)
                v[2 * i:2 * i + 2], v[2 * j:2 * j + 2] = -d / dist, d / dist
                cols.append(v)
    return np.stack(cols, 1)


def _hexagonal_patch(L):
    """19 touching discs of radius 0.4 on a hexagonal lattice (many contact loops) across the periodic
    corner, one disc at a relative gap of 5e-4 (within the tolerance 1e-3) and one at 2e-3 (outside)."""
    r = 0.4
    pts = [a * np.array([2 * r, 0.0]) + b * np.array([r, r * math.sqrt(3)])
           for a in range(-2, 3) for b in range(-2, 3) if abs(a + b) <= 2]
    pts.append(pts[-1] + [2 * r * (1 + 5e-4), 0.0])  # right of the last lattice disc, (1.6, 0)
    pts.append(pts[0] - [2 * r * (1 + 2e-3), 0.0])   # left of the first, (-1.6, 0)
    return wrap_positions(np.array(pts) + [L / 2 - 0.2, -L / 2 + 0.3], L), np.full(len(pts), r)


def test_contact_nnls_reaches_the_exact_nonnegative_least_squares_minimum():
    """The contact part of the stopping test, min over lambda >= 0 of |g_X + sum_p lambda_p grad Phi_p|,
    by projected Gauss-Seidel (_contact_nnls, 50 sweeps as in the residual) against scipy's exact NNLS
    over the pairs within the gap tolerance: the same minimum to 1e-8 of |g| (and, swept to
    convergence, the same residual vector, which is unique), for forces that press the patch together
    (every contact active), that pull it apart (none), and random ones; the disc outside the tolerance
    takes no contact force."""
    from scipy.optimize import nnls

    from ecmfate.mechanics.stationarity import _contact_nnls

    L = 10.0
    X, R = _hexagonal_patch(L)
    cc = pairs_within(X, L, 2 * R.max() + 0.1)
    A = _contact_columns(X, R, L, 1e-3)
    centre = minimal_image(X - X[9], L)
    rng = np.random.default_rng(0)
    forces = {"pressed": centre / (np.hypot(*centre.T)[:, None] + 1e-12), "pulled": -centre,
              "random 1": rng.normal(0, 1, X.shape), "random 2": rng.normal(0, 1, X.shape)}
    for name, g in forces.items():
        g[-1] = [-1.0, 0.0]  # the disc beyond the tolerance is pushed into its neighbour (descent -g)
        lam, res = nnls(A, -g.ravel(), maxiter=10000)
        rX = np.empty_like(g)
        n_active = _contact_nnls(X, R, cc, L, g, 1e-3, 50, rX)
        assert n_active == A.shape[1], name
        gnorm = float(np.linalg.norm(g))
        assert abs(float(np.linalg.norm(rX)) - res) <= 1e-8 * gnorm, name
        # swept to convergence, the residual vector itself (unique: the projection onto a convex cone)
        r_conv = np.empty_like(g)
        _contact_nnls(X, R, cc, L, g, 1e-3, 100000, r_conv)
        np.testing.assert_allclose(r_conv.ravel(), g.ravel() + A @ lam, rtol=0, atol=1e-9 * gnorm, err_msg=name)
        np.testing.assert_array_equal(rX[-1], g[-1])
        if name == "pulled":
            assert np.array_equal(rX, g)  # no contact pulls
        else:
            assert res < 0.9 * gnorm  # the contacts act (a solve that does nothing misses by >= 10 %)
        if name == "pressed":  # the contacts hold most of the push
            assert res < 0.25 * gnorm
    # a chain of contacts (no loops)
    Xt = wrap_positions(np.array([[0.0, 0.0], [0.9, 0.0], [0.9, 0.9], [-0.45 - 0.45, 0.0]]), L)
    Rt = np.array([0.45, 0.45, 0.45, 0.45])
    At = _contact_columns(Xt, Rt, L, 1e-3)
    g = rng.normal(0, 1, Xt.shape)
    rX = np.empty_like(g)
    _contact_nnls(Xt, Rt, pairs_within(Xt, L, 1.0), L, g, 1e-3, 50, rX)
    np.testing.assert_allclose(np.linalg.norm(rX), nnls(At, -g.ravel())[1], rtol=1e-12)


def test_benchmark_warm_contact_solve_matches_scipy_nnls(monkeypatch):
    """benchmarks/relax_variants.py's cheap Hessian products use their own contact kernels: the
    touching set (_contact_face) must be the pairs within the gap tolerance (the NumPy columns), and
    the warm-started Gauss-Seidel (_contact_nnls_from), swept from zero to convergence, must reach
    scipy's exact NNLS residual vector; from that solution, further sweeps leave it where it is
    (a fixed point, so that the warm map at z is the converged residual)."""
    from pathlib import Path

    import numba
    from scipy.optimize import nnls

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    # The benchmark scripts set NUMBA_NUM_THREADS=1 when it is unset. Pin it to the value numba already
    # runs with: on a cold cache numba re-reads the environment at every compile and refuses a changed
    # thread count once its pool is up (an earlier test launches it); monkeypatch restores it afterwards.
    monkeypatch.setenv("NUMBA_NUM_THREADS", str(numba.config.NUMBA_NUM_THREADS))
    import relax_variants as rv

    L = 10.0
    X, R = _hexagonal_patch(L)
    cc = pairs_within(X, L, 2 * R.max() + 0.1)
    A = _contact_columns(X, R, L, 1e-3)
    act = np.zeros(len(cc), np.uint8)
    rv._contact_face(X, R, cc, L, 1e-3, act)
    assert int(act.sum()) == A.shape[1]
    gaps = [(np.hypot(*minimal_image(X[i] - X[j], L)) - R[i] - R[j]) / (R[i] + R[j]) for i, j in cc]
    np.testing.assert_array_equal(act, (np.array(gaps) <= 1e-3).astype(np.uint8))
    rng = np.random.default_rng(3)
    for g in (rng.normal(0, 1, X.shape), -minimal_image(X - X[9], L)):
        lam_ref, _ = nnls(A, -g.ravel(), maxiter=10000)
        lam = np.zeros(len(cc))
        rX = np.empty_like(g)
        rv._contact_nnls_from(X, cc, L, g, act, lam, 100000, rX)
        gnorm = float(np.linalg.norm(g))
        np.testing.assert_allclose(rX.ravel(), g.ravel() + A @ lam_ref, rtol=0, atol=1e-9 * gnorm)
        assert np.all(lam >= 0.0)
        again = np.empty_like(g)
        rv._contact_nnls_from(X, cc, L, g, act, lam.copy(), 5, again)
        np.testing.assert_allclose(again, rX, rtol=0, atol=1e-12 * gnorm)


def test_links_blocks_are_the_inverse_diagonal_blocks_of_J_M_JT():
    """The block-Jacobi preconditioner of the link CG, P_c = ((J M J^T)_cc)^-1, against the 2 x 2
    diagonal blocks of the dense J M J^T (links_jacobian_reference), for random links and metrics. A
    wrong preconditioner still lets CG converge (slower), so only this twin notices it."""
    from ecmfate.mechanics.tangent import _links_blocks, _links_geometry

    rng = np.random.default_rng(4)
    m, n_links = 12, 20
    pairs = np.array(sorted({tuple(sorted(rng.choice(m, 2, replace=False))) for _ in range(40)}))[:n_links]
    ell = rng.uniform(-0.6, 0.6, (len(pairs), 2))
    theta = rng.uniform(-np.pi / 2, np.pi / 2, m)
    for w in (12.0 / 1.44, 0.5, 30.0):
        J = M.links_jacobian_reference(theta, pairs, ell, m)
        Mw = np.concatenate([np.ones(2 * m), np.full(m, w)])
        A = J @ (Mw[:, None] * J.T)
        pk, pm, P = np.empty((len(pairs), 2)), np.empty((len(pairs), 2)), np.empty((len(pairs), 3))
        _links_geometry(theta, pairs, ell, w, pk, pm, P)
        P2 = np.empty_like(P)
        _links_blocks(pairs, ell, w, pk, pm, P2)
        assert np.array_equal(P, P2)
        for c in range(len(pairs)):
            inv = np.linalg.inv(A[2 * c:2 * c + 2, 2 * c:2 * c + 2])
            np.testing.assert_allclose([P[c, 0], P[c, 1], P[c, 2]], [inv[0, 0], inv[0, 1], inv[1, 1]], rtol=1e-12,
                                       atol=1e-14)
        np.testing.assert_allclose(pk, np.stack([-np.sin(theta[pairs[:, 0]]), np.cos(theta[pairs[:, 0]])], 1),
                                   rtol=0, atol=1e-15)
        np.testing.assert_allclose(pm, np.stack([-np.sin(theta[pairs[:, 1]]), np.cos(theta[pairs[:, 1]])], 1),
                                   rtol=0, atol=1e-15)
