"""End-to-end science checks of the time-step loop (protocols._run_phase), small and fast.

Each test is about one process of the loop and fails when that process is dropped from it
(docs/reliability.md lists the mutations): cells appear, and the homeostasis settles at the
cell number of the population rule in force (nu_a(X) alone by default, the cap n_cells_target
where it is on); cells grow by the
growth law, and return and grow after the cut; links break at nu_d and form at nu_l; after the
cut, fibre diamonds and signals appear at the wound edges; signals die at nu_D and move along
the fibres; W~_k follows the local alignment. The checks compare with closed forms (growth
law, link transition probabilities, exponential death) or with geometry, never with the
kernels that the loop calls.

The paper-size homeostasis (its births follow nu_a(X) and die down by themselves, about 30 s) is
marked ``paper`` and ``slow``: the default ``pytest`` (``make test``) deselects it
(tests/conftest.py); run it with ``pytest -m paper tests/test_science.py``.
"""

import math
import re

import numpy as np
import pytest

from ecmfate import protocols
from ecmfate.neighbours import crossing_pairs
from ecmfate.params import Params
from ecmfate.state import Tissue, wrap_positions

#: side 12 (the smoke tissue): 177 fibres, 21 cells (the paper's densities)
SMALL = dict(domain_area=144.0, n_fibers=177, N_omega=144, n_cells_target=21)
#: side 24, wound |x| <= 6: wide enough for the edges to differ from the wound's centre
WIDE = dict(domain_area=576.0, n_fibers=708, N_omega=576, n_cells_target=84)


def _binomial_ok(k, n, p, z=5.0):
    """|k - n p| within z binomial standard deviations (and at least 1)."""
    return abs(k - n * p) <= max(z * math.sqrt(n * p * (1 - p)), 1.0)


# ====================================================================== homeostasis
@pytest.fixture(scope="module")
def hom():
    # the cap on (model versions 1-10's rule): the homeostasis then ends at a known number
    params = Params(**SMALL, cell_population_cap="always", t_homeostasis=6.0, snapshot_every=0.5, snapshot_times=())
    return params, protocols.homeostasis(params, seed=1)


def test_cells_appear_and_the_homeostasis_settles_at_the_regulated_number(hom):
    """nu_a(X) inseminates cells into the empty network; the regulation (insemination off while
    the tissue holds n_cells_target cells) stops them there, and cells never die."""
    params, run = hom
    n = run.timeseries["n_cells"]
    assert n[0] == 0 and run.snapshots[0].n_cells == 0
    assert np.all(np.diff(n) >= 0)
    first = int(np.argmax(n == params.n_cells_target))
    assert n[first] == params.n_cells_target and run.timeseries["t"][first] <= 5.0, n
    assert np.all(n[first:] == params.n_cells_target), n
    # the births were spread over several steps (a Poisson process, not one burst)
    assert len(np.unique(n[: first + 1])) >= 4, n
    last = run.snapshots[-1]
    assert last.phase == "homeostasis" and last.n_cells == params.n_cells_target


def test_cells_grow_by_the_growth_law(hom):
    """R^3 += K_g (1 + eta rho_g)/(1 + rho_g/2) per step, K_g = R_max^3 dt/t_g, capped at R_max
    (paper, "Cell growth"), checked between two snapshots for the cells present in both."""
    params, run = hom
    a, b = run.snapshots[-2], run.snapshots[-1]
    steps = round((b.t - a.t) / params.dt)
    n = a.n_cells
    assert n > 0 and steps > 0
    K = params.R_max**3 * params.dt / params.t_g / (1 + params.rho_g / 2)
    expected = np.minimum(np.cbrt(a.R**3 + steps * K * (1 + a.eta * params.rho_g)), params.R_max)
    assert np.array_equal(b.eta[:n], a.eta)
    np.testing.assert_allclose(b.R[:n], expected, rtol=1e-12, atol=0)
    assert np.all(b.R[:n] > params.R_new)  # they all grew from R_new
    # from birth at R_new: the volume grows linearly with the age
    born = run.snapshots[1]
    assert born.n_cells > 0 and np.all(born.R >= params.R_new) and np.any(born.R > params.R_new)


def _link_table(tissue: Tissue, params: Params):
    """{(k, m): linked?} for every crossing pair of fibres."""
    cand, _, _ = crossing_pairs(wrap_positions(tissue.Y, tissue.box_length), tissue.theta, params.L_f,
                                tissue.box_length)
    linked = {tuple(p) for p in np.sort(tissue.pairs, axis=1).tolist()}
    return {tuple(p): tuple(p) in linked for p in np.sort(cand, axis=1).tolist()}


def test_links_break_at_nu_d_and_form_at_nu_l():
    """One step of the homeostasis from the relaxed initial network (no cell, nu_a = 0): every link
    breaks with p_d = 1 - exp(-nu_d dt) and every crossing pair unlinked at the start links with
    p_l = 1 - exp(-nu_l dt), nu_l = chi_l/(1 - chi_l) nu_d (paper sec. 2 (iii)); no other pair links."""
    broken = kept_n = formed = free_n = 0
    for seed in (2, 3, 4):  # three networks: at least 100 unlinked crossing pairs for the p_l test
        params = Params(**WIDE, nu_a=0.0, chi_l=0.8, nu_d=4.0, t_homeostasis=0.05, snapshot_every=0.05,
                        snapshot_times=())
        run = protocols.homeostasis(params, seed=seed)
        start, end = run.snapshots[0], run.snapshots[-1]
        assert end.t == pytest.approx(params.dt) and end.n_fibers == start.n_fibers  # fibre indices kept
        crossing = _link_table(start, params)
        before = {tuple(p) for p in np.sort(start.pairs, axis=1).tolist()}
        after = {tuple(p) for p in np.sort(end.pairs, axis=1).tolist()}
        new = after - before
        free = {p for p, linked in crossing.items() if not linked}
        assert new <= free, sorted(new - free)[:5]
        broken += len(before - after)
        kept_n += len(before)
        formed += len(new)
        free_n += len(free)
    p_d = -math.expm1(-params.nu_d * params.dt)
    p_l = -math.expm1(-params.nu_l * params.dt)
    assert params.nu_l == pytest.approx(4.0 * params.nu_d)  # p_l = 0.55, p_d = 0.18: a swap of the rates shows
    assert kept_n >= 200 and free_n >= 100, (kept_n, free_n)
    assert _binomial_ok(broken, kept_n, p_d), (broken, kept_n, p_d)
    assert _binomial_ok(formed, free_n, p_l), (formed, free_n, p_l)
    print(f"links: {broken}/{kept_n} broken (p_d {p_d:.3f}), {formed}/{free_n} formed (p_l {p_l:.3f})")


# ====================================================================== the wound
@pytest.fixture(scope="module")
def wound():
    """A side-24 tissue (84 cells), cut, and 0.25 t_ref of reconstruction (snapshot after 1 step)."""
    params = Params(**WIDE, t_homeostasis=4.0, t_reconstruction=0.25, snapshot_every=0.25,
                    snapshot_times=(0.05,), nu_f=2.0, P_f=0.5, nu_D=0.5)
    hom = protocols.homeostasis(params, seed=1)
    pre, injured = protocols.injure(hom.snapshots[-1], params)
    return params, injured, protocols.reconstruct(pre, injured, params, seed=3)


def _edge_distance(P, params):
    """Distance in x of each point to the nearest wound edge |x| = x_max/2, negative outside the wound."""
    x = np.abs(wrap_positions(P, params.box_length)[:, 0])
    return 0.25 * params.box_length - x


def test_after_the_cut_fibre_diamonds_appear_at_the_wound_edges(wound):
    """nu_f(X) needs a steep density gradient and a low density: the new fibres (linked diamonds)
    lie in the wound, near its edges (paper sec. 2 (i), Fig. 3) -- not spread over the wound."""
    params, injured, run = wound
    half = 0.25 * params.box_length  # half width of the wound: 6
    # uniform points in the wound have a median distance half/2 = 3 to its edge; the first step's
    # diamonds lie much closer (measured 0.9-1.6 over 6 seeds), later ones move inwards (<= 2.3)
    for snap, limit in zip(run.snapshots[2:], (0.35 * half, 0.45 * half)):
        new = snap.is_new
        assert new.sum() >= 8 and new.sum() % 4 == 0, new.sum()
        d = _edge_distance(snap.Y[new], params)
        assert np.mean(d > -1.5) >= 0.95, d.min()  # inside the wound (or within a PIC box of its edge)
        assert np.median(d) < limit, np.median(d)
    assert run.snapshots[-1].n_links > injured.n_links


def test_after_the_cut_signals_appear_at_the_wound_edges(wound):
    """nu_R(X) has the edge factor of nu_f: the injury signals appear near the wound edges."""
    params, injured, run = wound
    assert injured.n_signals == 0
    half = 0.25 * params.box_length
    first = run.snapshots[2]
    assert first.t == pytest.approx(injured.t + params.dt)
    # median distance to the edge: measured 1.0-1.2 after one step and <= 2.2 after 5 (6 seeds);
    # uniform in the wound: 3
    for snap, limit, count in ((first, 0.35 * half, 20), (run.snapshots[-1], 0.45 * half, 100)):
        assert snap.n_signals >= count, snap.n_signals  # measured 54-70 and 268-322
        d = _edge_distance(snap.Z, params)
        assert np.mean(d > -1.5) >= 0.95, np.sort(d)[:10]
        assert np.median(d) < limit, np.median(d)


def test_after_the_cut_cells_return_and_grow(wound):
    """The cut removes the wound's cells; insemination resumes below the cap (n_cells_target) and
    the newborn cells grow from R_new, the surviving ones keep their radii' growth law."""
    params, injured, run = wound
    n = run.timeseries["n_cells"]
    assert n[0] == injured.n_cells < params.n_cells_target
    assert n[-1] > n[0] and np.all(np.diff(n) >= 0) and n[-1] <= params.n_cells_target, n
    last = run.snapshots[-1]
    born = last.R[injured.n_cells:]
    assert len(born) == n[-1] - n[0] and np.all(born > params.R_new) and np.all(born < 0.5 * params.R_max)
    assert np.all(last.R[: injured.n_cells] >= injured.R)


# ====================================================================== the population rules
@pytest.mark.parametrize("cap", ["always", "homeostasis", "never"])
def test_the_cell_population_rules(cap):
    """cell_population_cap: 'always' holds n_cells_target in both phases; 'homeostasis' holds it
    before the cut only, after which nu_a(X) alone refills the tissue beyond it; 'never' is nu_a(X)
    alone in both phases (measured at this size: 48 cells before the cut, n_cells_target 21)."""
    # model version 10's fields and diamonds (the numbers above were measured with them): on this
    # 12 x 12 domain the default smoothing over 2 units averages the densities over a sixth of the
    # domain, and nu_a(X) then stops below n_cells_target (15 cells), which would leave the caps
    # nothing to hold
    params = Params(**SMALL, t_homeostasis=6.0, t_reconstruction=6.0, snapshot_every=0.0, snapshot_times=(),
                    nu_f=0.25, P_f=0.2, cell_population_cap=cap, density_smoothing_length=0.0,
                    diamond_links="always")
    hom = protocols.homeostasis(params, seed=1)
    pre, injured = protocols.injure(hom.snapshots[-1], params)
    rec = protocols.reconstruct(pre, injured, params, seed=1)
    n_hom, n_rec = hom.timeseries["n_cells"], rec.timeseries["n_cells"]
    target = params.n_cells_target
    if cap == "never":
        assert n_hom[-1] > 1.5 * target, n_hom[-1]
    else:
        assert n_hom.max() == n_hom[-1] == target, n_hom
    assert injured.n_cells < pre.n_cells and n_rec[-1] > injured.n_cells
    if cap == "always":
        assert n_rec.max() == target, n_rec
    elif cap == "homeostasis":
        assert n_rec[-1] > target, n_rec  # measured 28


def test_injury_signals_hold_births_down():
    """nu_a(X) has the factor psi((1 - 2 rho_R/rho_s)/h_s): where the injury signals are dense no
    cell is born. Signals fill one half of a fibre network (frozen: no transport, no death, no new
    ones); after 3 t_ref of reconstruction no cell lies deeper than 1.5 PIC boxes inside that half,
    while the other half has cells, and without the signals both halves do (measured 0 / 8, 9 / 9)."""
    # raw PIC fields: smoothed over 2 units, the signals' rho_R would reach across this 12 x 12 domain's
    # halves (measured: no cell in either half with the signals)
    params = Params(**SMALL, cell_population_cap="never", nu_f=0.0, nu_R=0.0, nu_D=0.0, d0_sph=0.0,
                    t_reconstruction=3.0, snapshot_every=0.0, snapshot_times=(), density_smoothing_length=0.0)
    net = protocols.initial_network(params, seed=5)
    L = params.box_length
    margin = 1.5 * params.pic_spacing
    counts = {}
    for n_signals in (400, 0):
        pre, injured = net.with_phase("homeostasis"), net.with_phase("injured")
        rng = np.random.default_rng(1)
        Z = np.stack([rng.uniform(-L / 2, 0.0, n_signals), rng.uniform(-L / 2, L / 2, n_signals)], 1)
        injured.Z = wrap_positions(Z, L)
        last = protocols.reconstruct(pre, injured, params, seed=2).snapshots[-1]
        assert last.n_signals == n_signals
        x = wrap_positions(last.X, L)[:, 0]
        counts[n_signals] = (int(((x < -margin) & (x > -L / 2 + margin)).sum()),
                             int(((x > margin) & (x < L / 2 - margin)).sum()))
    assert counts[400][0] == 0 and counts[400][1] >= 4, counts
    assert counts[0][0] >= 4 and counts[0][1] >= 4, counts


# ====================================================================== signals on a lattice
def _lattice(phase: str, n_signals: int = 0, rng=None, blob=None) -> tuple[Tissue, Params]:
    """Side 12, 72 horizontal fibres (theta = 0) on a 6 x 12 lattice (spacing 2 in x, 1 in y: no
    fibre touches another), no cell; W~_k = W0; ``blob``: signals N(0, blob^2) around the fibre at
    the origin, else ``n_signals`` uniform ones."""
    params = Params(domain_area=144.0, n_fibers=72, N_omega=144, nu_a=0.0, nu_f=0.0, nu_R=0.0,
                    t_reconstruction=0.25, snapshot_every=0.05, snapshot_times=())
    L = params.box_length
    gx, gy = np.meshgrid(np.arange(-6.0, 6.0, 2.0), np.arange(-6.0, 6.0, 1.0))
    Y = np.stack([gx.ravel(), gy.ravel()], 1)
    rng = rng or np.random.default_rng(0)
    if blob is not None:
        Z = rng.normal(0.0, blob, (n_signals, 2))
    else:
        Z = rng.uniform(-L / 2, L / 2, (n_signals, 2))
    t = Tissue(box_length=L, Y=Y, theta=np.zeros(len(Y)), is_new=np.zeros(len(Y), bool),
               W_cell=np.full(len(Y), params.W0), Z=Z, t=10.0, phase=phase)
    return t, params


def _reconstruct_lattice(n_signals, blob=None, **over):
    pre, params = _lattice("homeostasis")
    injured, _ = _lattice("injured", n_signals, blob=blob)
    params = params.replace(**over)
    return params, injured, protocols.reconstruct(pre, injured, params, seed=4)


def test_signals_die_at_nu_D():
    """Each signal dies with probability 1 - exp(-nu_D dt) per step: after T the survivors are
    Binomial(N, exp(-nu_D T)), at every snapshot; none is born (nu_R* = 0)."""
    nu_D, N = 2.0, 600
    params, injured, run = _reconstruct_lattice(N, nu_D=nu_D, t_reconstruction=0.5)
    ts = run.timeseries
    assert ts["n_signals"][0] == N and np.all(np.diff(ts["n_signals"]) <= 0)
    for t, k in zip(ts["t"][1:], ts["n_signals"][1:]):
        assert _binomial_ok(k, N, math.exp(-nu_D * (t - injured.t))), (t, k)
    assert ts["n_signals"][-1] < 0.5 * N
    # and a zero rate keeps them all
    _, _, still = _reconstruct_lattice(50, nu_D=0.0)
    assert still.snapshots[-1].n_signals == 50


def test_signals_move_along_the_fibres():
    """D(X) = d0 sum omega (x) omega over the fibres near X: a blob of signals on a horizontal fibre
    spreads along it (x) and not across it (y); no signal dies (nu_D* = 0), so the order is kept."""
    params, injured, run = _reconstruct_lattice(200, blob=0.08, nu_D=0.0)
    Z0 = injured.Z
    Z1 = run.snapshots[-1].Z
    assert len(Z1) == len(Z0)
    dx = Z1[:, 0] - Z0[:, 0]
    dy = Z1[:, 1] - Z0[:, 1]
    np.testing.assert_allclose(dy, 0.0, atol=1e-12)
    assert np.abs(dx).max() > 0.05 and np.var(Z1[:, 0]) > 1.5 * np.var(Z0[:, 0]), (np.abs(dx).max(),
                                                                                   np.var(Z1[:, 0]), np.var(Z0[:, 0]))
    # the blob spreads outwards: signals right of the centre move right, left ones left
    moved = np.abs(dx) > 1e-6
    outwards = np.sign(dx[moved]) == np.sign(Z0[moved, 0] - Z0[:, 0].mean())
    assert moved.sum() > 0.5 * len(dx) and outwards.mean() > 0.9, (moved.sum(), outwards.mean())


def test_cell_fibre_strength_follows_the_local_alignment():
    """W~_k = W0 + (W1 - W0) S_k: every lattice fibre has 2 parallel neighbours within r_al, so
    S_k = 1 and W~_k = W1 after a step, although the tissue started with W0 everywhere."""
    params, injured, run = _reconstruct_lattice(0)
    assert np.all(injured.W_cell == params.W0)
    for snap in run.snapshots[2:]:
        np.testing.assert_allclose(snap.W_cell, params.W1, rtol=1e-9)


# ====================================================================== the mechanics
def test_every_step_ends_at_the_constrained_minimum_it_records():
    """mechanics.relax in the loop: a small homeostasis and reconstruction (every step recorded, a
    snapshot every 0.5 t_ref). Every recorded relax_residual is <= solver_residual_rtol, or the step is
    recorded at the iteration cap (rare: here none may be); and, computed here from the saved states
    rather than read from the record: they satisfy the constraints (all pairs, NumPy), their
    stationarity residual is the recorded one (and at most the tolerance), their energy is the
    recorded one, and a further relax of each lowers W by less than 1e-4 of it (docs/reliability.md
    sec. 7: dropping the relax from protocols._run_phase, or keeping its info but not its state, or
    capping it at a few iterations, fails this test)."""
    from conftest import independent_violations

    from ecmfate import mechanics

    params = Params(**SMALL, t_homeostasis=2.0, t_reconstruction=2.0, nu_f=2.0, P_f=0.5, record_every=1,
                    snapshot_every=0.5, snapshot_times=())
    hom = protocols.homeostasis(params, seed=4)
    pre, injured = protocols.injure(hom.snapshots[-1], params)
    rec = protocols.reconstruct(pre, injured, params, seed=4)
    rtol, cap = params.solver_residual_rtol, params.solver_max_iter
    for run, first in ((hom, 0), (rec, 1)):  # the reconstruction's row 0 is the injured state (not relaxed)
        ts = run.timeseries
        res, its = np.asarray(ts["relax_residual"])[first:], np.asarray(ts["relax_iterations"])[first:]
        assert len(res) == (1 if first == 0 else 0) + 40 and np.all(its >= 1)
        at_cap = its == cap
        assert np.all((res <= rtol) | at_cap), res[~at_cap].max()
        assert at_cap.sum() == 0
        for snap in run.snapshots:
            rows = np.flatnonzero(np.isclose(ts["t"], snap.t, rtol=0, atol=1e-9))
            if snap.phase not in ("initial", "homeostasis", "reconstruction") or len(rows) != 1 \
                    or (run is rec and snap.phase == "homeostasis"):
                continue
            row = int(rows[0])
            ov, le = independent_violations(snap, params)
            assert ov <= params.overlap_tol and le <= params.link_tol
            rho = mechanics.stationarity_residual(snap, params)
            assert rho == pytest.approx(ts["relax_residual"][row], rel=0.05, abs=1e-6) and rho <= rtol * 1.05
            E = mechanics.energy(snap, params)
            assert E == pytest.approx(ts["energy"][row], rel=1e-12)
            again = mechanics.relax(snap, params)[1]
            assert again.energy >= E - 1e-4 * abs(E)


# ====================================================================== paper size
@pytest.mark.slow
@pytest.mark.paper
def _expected_birth_rate(tissue: Tissue, params: Params, n_points: int = 40000) -> float:
    """Births per t_ref that the paper's rule predicts for a state: the intensity nu_a(X) of the
    cell insemination (on the fields nu_a reads, smoothed over density_smoothing_length) integrated
    over the domain by Monte Carlo, where a new cell would not sit inside an existing one
    (reject_inside_cells)."""
    from ecmfate import fields

    L = tissue.box_length
    P = np.random.default_rng(0).uniform(-L / 2, L / 2, (n_points, 2))
    f = fields.compute_fields(tissue, params)
    nu = fields.nu_a(f, P, params)
    if tissue.n_cells:
        X = wrap_positions(tissue.X, L)
        d = P[:, None, :] - X[None, :, :]
        d -= L * np.round(d / L)
        inside = (np.hypot(d[..., 0], d[..., 1]) < tissue.R[None, :] + params.R_new).any(axis=1)
        nu = np.where(inside, 0.0, nu)
    return float(nu.mean() * L * L)


@pytest.mark.slow
@pytest.mark.paper
def test_paper_size_homeostasis_cell_count_is_set_by_nu_a():
    """The paper's tissue (|Omega| = 1300, 1600 fibres, 40 t_ref) under the default population rule
    (nu_a(X) alone, model version 11): N_a is what nu_a(X) makes it. The births of t = 10 ... 40 are
    the number the rule predicts from the states that bound each 5 t_ref window (the trapezoid of
    _expected_birth_rate, within 4 Poisson s.d. and 25 %); they die down by themselves (the last
    10 t_ref bring under a tenth of the first 10's), and the count ends above Table 1's 190 (the
    mean-field midpoint of nu_a's link factor, docs/model.md sec. 6.1; psi's soft tail keeps births
    going past it) and far below the ~650 of the unsmoothed rule. A cap (N stuck at 190 while the
    rule predicts births) or another intensity fails it."""
    params = Params(snapshot_every=5.0, snapshot_times=())
    assert params.cell_population_cap == "never"
    run = protocols.homeostasis(params, seed=1)
    t, n = np.asarray(run.timeseries["t"]), np.asarray(run.timeseries["n_cells"])
    assert np.all(np.diff(n) >= 0)  # no cell dies in the homeostasis
    snaps = {round(s.t, 6): s for s in run.snapshots}
    rates = {tt: _expected_birth_rate(snaps[tt], params) for tt in np.arange(10.0, 40.1, 5.0)}
    predicted = sum(2.5 * (rates[a] + rates[a + 5.0]) for a in np.arange(10.0, 35.1, 5.0))
    observed = snaps[40.0].n_cells - snaps[10.0].n_cells
    assert predicted > 5.0, rates  # births are still expected: the test can tell a cap from the rule
    assert abs(observed - predicted) <= 4.0 * math.sqrt(predicted) + 0.25 * predicted, (observed, predicted, rates)
    early = n[t <= 10.0 + 1e-9].max() - n[0]
    late = n[-1] - n[t <= 30.0 + 1e-9].max()
    assert late < 0.1 * early, (early, late)
    assert 190 < n[-1] < 450, n[-1]


# ====================================================================== a small tissue
def test_a_small_dynamic_tissue_keeps_the_papers_resolution_and_density():
    """The moderate-density, fast-unlinking chain on 150 units (homeostasis 8 t_ref, injury,
    reconstruction 4 t_ref at nu_f* 2, P_f 0.5): with the PIC grid derived from Table 1's box size
    (13 x 13 boxes here; a fixed 1444 made boxes 10x finer than the paper's, densities spikes, and the
    fibres ran away to 7x the paper's density in 8 t_ref), the fibre density stays near Table 1's,
    nu_f's density stop engages, and every step ends at rho <= solver_residual_rtol."""
    p = Params(chi_l=0.35, nu_d=0.1, domain_area=150.0, t_homeostasis=8.0, t_reconstruction=4.0,
               nu_f=2.0, P_f=0.5, nu_D=0.5)
    assert (p.N_omega, p.n_fibers) == (169, 185)
    hom = protocols.homeostasis(p, 3)
    pre, inj = protocols.injure(hom.snapshots[-1], p)
    rec = protocols.reconstruct(pre, inj, p, 3)
    for run, first in ((hom, 0), (rec, 1)):  # the reconstruction's row 0 is the injured state (not relaxed)
        rho = np.asarray(run.timeseries["relax_residual"])[first:]
        assert np.all(rho <= p.solver_residual_rtol), rho.max()
    end = rec.snapshots[-1]
    assert end.t == pytest.approx(12.0)
    # the paper's density is 185 fibres here; the runaway reached 1275, with 2700 links
    assert inj.n_fibers < end.n_fibers <= 2 * p.n_fibers, (inj.n_fibers, end.n_fibers)
    assert end.n_links <= 2 * end.n_fibers


def test_a_pic_grid_much_finer_than_the_papers_stops_the_fibre_runaway_in_bounded_time():
    """The same chain with N_Omega forced to 1444 (boxes of 0.10 units instead of Table 1's 0.90): the
    densities are spikes with gaps between agents, nu_f's density stop never engages and the fibres
    run away (earlier: 185 -> 1275 fibres and 2700 links within 8 t_ref, one step per 10-220 s by the
    end). The reconstruction now stops with a SimulationError that names the count, the limit and the
    grid as soon as the fibres exceed FIBER_DENSITY_LIMIT x n_fibers: at step 8 of 12 here (20 s with
    the homeostasis). The guard dropped, this test fails: the 12 steps finish (about 10 s more, 432
    fibres and 455 links at the end) and nothing is raised."""
    p = Params(chi_l=0.35, nu_d=0.1, domain_area=150.0, t_homeostasis=8.0, t_reconstruction=0.6,
               nu_f=2.0, P_f=0.5, nu_D=0.5, N_omega=1444)
    assert (p.N_omega, p.n_fibers) == (1444, 185)
    hom = protocols.homeostasis(p, 3)
    end = hom.snapshots[-1]
    assert end.n_fibers == 185 and end.t == pytest.approx(8.0)  # no fibre insemination before the cut
    pre, inj = protocols.injure(end, p)
    assert inj.n_fibers < 185
    with pytest.raises(protocols.SimulationError) as err:
        protocols.reconstruct(pre, inj, p, 3)
    msg = str(err.value)
    m = re.search(r"reconstruction failed at t = ([\d.]+) t_ref \(step (\d+)\): (\d+) fibre elements in 150 units "
                  r"of area, more than 2 x n_fibers = 370: nu_f's density stop did not hold \(PIC boxes of 0.104 "
                  r"units each, N_omega = 1444; Table 1's are 0.9; N_omega = 0 derives", msg)
    assert m, msg
    assert 8.0 < float(m.group(1)) < 8.6 and 370 < int(m.group(3)) < 470, msg  # one step past the limit
