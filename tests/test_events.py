"""Biological events: links, growth, insemination, diamonds, signals, injury (ecmfate.events)."""

import math

import numpy as np
import pytest
from conftest import random_tissue

from ecmfate.events import (
    diamond,
    diamonds,
    event_probability,
    grow_cells,
    in_injury_band,
    injure,
    inseminate_cells,
    inseminate_fibers,
    inseminate_signals,
    kill_signals,
    poisson_accept,
    refinement,
    sample_points,
    update_links,
)
from ecmfate.fields import Fields, nu_a_values, nu_R_values
from ecmfate.neighbours import crossing_pairs, segment_intersections
from ecmfate.params import Params
from ecmfate.state import Tissue, minimal_image


def within_3_sigma(count, n, p):
    """|count - n p| <= 3 sqrt(n p (1 - p)) for a Binomial(n, p) count."""
    mean, sd = n * p, math.sqrt(n * p * (1 - p))
    assert sd > 3, "sample too small for the test to mean anything"
    assert abs(count - mean) <= 3 * sd, f"count {count}, expected {mean:.1f} +- {sd:.1f}"


def network(p, seed, link_prob):
    t = random_tissue(p, seed=seed, n_cells=0, link_prob=link_prob)
    t.is_new[:] = False
    return t


def pair_set(pairs):
    return {tuple(map(int, q)) for q in pairs}


# ------------------------------------------------------------------ Poisson helpers
def test_event_probability_and_sampling():
    assert event_probability(0.0, 0.1) == 0.0
    assert event_probability(2.0, 0.05) == pytest.approx(1 - math.exp(-0.1), rel=1e-14)
    p = Params()
    rng = np.random.default_rng(0)
    X = sample_points(p, rng)
    assert X.shape == (p.N_omega, 2)
    assert np.all(X >= -p.x_max) and np.all(X < p.x_max)
    assert abs(X.mean()) < 4 * p.x_max / math.sqrt(3 * 2 * p.N_omega)
    rate = np.full(20 * p.N_omega, 3.0)
    within_3_sigma(poisson_accept(rate, p, rng).sum(), len(rate), 1 - math.exp(-3.0 * p.sample_area * p.dt))


# ------------------------------------------------------------------ links
def test_unlinking_statistics():
    p = Params(nu_d=-math.log(0.8) / 0.05, chi_l=0.0, dt=0.05)  # p_d = 0.2, no linking
    rng = np.random.default_rng(1)
    n_links = broken = 0
    for seed in range(4):
        t = network(p, seed, 1.0)
        n_links += t.n_links
        before = pair_set(t.pairs)
        t, nb, nf = update_links(t, p, rng)
        broken += nb
        assert nf == 0 and t.n_links == len(before) - nb and pair_set(t.pairs) <= before
    within_3_sigma(broken, n_links, 0.2)


def test_linking_statistics_at_the_crossings():
    p = Params(nu_d=1.0, chi_l=0.5, dt=0.05)  # nu_l = 1, p_l = 1 - e^-0.05 (no links to break)
    pl = 1 - math.exp(-0.05)
    rng = np.random.default_rng(2)
    n_cross = formed = 0
    for seed in range(30):
        t = network(p, seed, 0.0)
        cand, s, tt = crossing_pairs(t.Y, t.theta, p.L_f, t.box_length)
        n_cross += len(cand)
        t, nb, nf = update_links(t, p, rng)
        formed += nf
        assert nb == 0 and t.n_links == nf
        assert pair_set(t.pairs) <= pair_set(cand)
        assert t.n_links == 0 or t.link_errors().max() < 1e-12  # links sit at the intersections
    within_3_sigma(formed, n_cross, pl)


def test_linking_ell_is_the_intersection():
    p = Params(nu_d=1e4, chi_l=0.5, dt=1.0)  # every crossing links
    t = network(p, 3, 0.0)
    cand, s, tt = crossing_pairs(t.Y, t.theta, p.L_f, t.box_length)
    t, _, nf = update_links(t, p, np.random.default_rng(0))
    assert nf == len(cand)
    order = np.lexsort((t.pairs[:, 1], t.pairs[:, 0]))
    ref = np.lexsort((cand[:, 1], cand[:, 0]))
    np.testing.assert_array_equal(t.pairs[order], cand[ref])
    np.testing.assert_allclose(t.ell[order], np.stack([s, tt], 1)[ref], atol=0)


@pytest.mark.parametrize("relink", [False, True])
def test_a_pair_that_broke_relinks_only_if_allowed(relink):
    p = Params(nu_d=1e4, chi_l=0.5, dt=1.0, relink_same_step=relink)  # p_d = p_l = 1
    t = network(p, 4, 1.0)
    n0 = t.n_links
    cand, _, _ = crossing_pairs(t.Y, t.theta, p.L_f, t.box_length)
    assert n0 == len(cand) > 100
    t, nb, nf = update_links(t, p, np.random.default_rng(0))
    assert nb == n0
    assert nf == (n0 if relink else 0)


# ------------------------------------------------------------------ growth
def test_growth_caps_at_R_max():
    p = Params(dt=0.5)
    t = Tissue(p.box_length, X=np.zeros((3, 2)), R=np.array([0.1, 0.659, 0.66]), eta=np.array([0.0, 1.0, 0.5]))
    t, ng = grow_cells(t, p, np.random.default_rng(0))
    assert ng == 2
    assert t.R[1] == p.R_max and t.R[2] == p.R_max
    K = p.K_g / (1 + p.rho_g / 2)
    assert t.R[0] == pytest.approx((0.1**3 + K) ** (1 / 3), rel=1e-14)
    for _ in range(200):
        t, _ = grow_cells(t, p, np.random.default_rng(0))
    np.testing.assert_array_equal(t.R, p.R_max)


def test_growth_literal_rule():
    p = Params(growth_mean_normalised=False, rho_g=0.5)
    t = Tissue(p.box_length, X=np.zeros((2, 2)), R=np.array([0.2, 0.3]), eta=np.array([0.0, 0.8]))
    t, _ = grow_cells(t, p, np.random.default_rng(0))
    np.testing.assert_allclose(t.R**3, [0.2**3 + p.K_g, 0.3**3 + p.K_g * 1.4], rtol=1e-13)


def test_mean_growth_time_is_t_g_per_step_noise():
    p = Params(growth_noise="per_step", dt=0.05)
    rng = np.random.default_rng(5)
    n = 2000
    t = Tissue(p.box_length, X=np.zeros((n, 2)), R=np.full(n, p.R_new), eta=np.zeros(n))
    reached = np.full(n, np.nan)
    for step in range(1, 600):
        t, _ = grow_cells(t, p, rng)
        newly = np.isnan(reached) & (t.R >= p.R_max)
        reached[newly] = step * p.dt
    assert not np.isnan(reached).any()
    # time from R_new to R_max: t_g (1 - (R_new/R_max)^3), to within one step
    expected = p.t_g * (1 - (p.R_new / p.R_max) ** 3)
    assert abs(reached.mean() - expected) < p.dt
    assert reached.std() < 0.5  # per-step noise averages out


def test_mean_growth_rate_is_R_max3_over_t_g_per_cell_noise():
    p = Params(growth_noise="per_cell", dt=0.05)
    rng = np.random.default_rng(6)
    n = 4000
    eta = rng.random(n)
    t = Tissue(p.box_length, X=np.zeros((n, 2)), R=np.full(n, p.R_new), eta=eta)
    R3 = t.R**3
    t, _ = grow_cells(t, p, rng)
    rate = (t.R**3 - R3) / p.dt
    # mean volumetric growth R_max^3 / t_g: the mean growth time is t_g; 3 sigma of the eta mean
    sd = p.R_max**3 / p.t_g * p.rho_g / (1 + p.rho_g / 2) / math.sqrt(12 * n)
    assert abs(rate.mean() - p.R_max**3 / p.t_g) < 3 * sd
    # per-cell noise: each cell keeps its own speed
    t2, _ = grow_cells(t.copy(), p, rng)
    np.testing.assert_allclose(t2.R**3 - t.R**3, rate * p.dt, rtol=1e-9)


# ------------------------------------------------------------------ cells
def test_cell_insemination_statistics():
    p = Params(nu_a=5.0, reject_inside_cells=False)
    f = Fields.constant(p.pic_n, p.box_length, rho=0.4, rho_l=0.1, rho_R=0.05)
    nu = float(nu_a_values(0.4, 0.1, 0.05, p))
    assert 0.5 * p.nu_a < nu < p.nu_a
    rng = np.random.default_rng(7)
    t = Tissue(p.box_length)
    steps = 8
    for _ in range(steps):
        t, _ = inseminate_cells(t, f, p, rng)
    within_3_sigma(t.n_cells, steps * p.N_omega, 1 - math.exp(-nu * p.sample_area * p.dt))
    np.testing.assert_array_equal(t.R, p.R_new)
    assert 0.4 < t.eta.mean() < 0.6 and t.eta.min() >= 0 and t.eta.max() < 1
    # a strongly linked ECM (rho_l >> rho_s/2) forbids insemination
    t2, n2 = inseminate_cells(Tissue(p.box_length), Fields.constant(p.pic_n, p.box_length, rho=0.5, rho_l=0.6),
                              p, rng)
    assert n2 == 0


def test_cell_insemination_rejects_points_inside_cells():
    p = Params(nu_a=50.0)
    L = p.box_length
    f = Fields.constant(p.pic_n, L, rho=0.5)
    big = np.array([[0.0, 0.0], [L / 2 - 0.1, L / 2 - 0.2], [5.0, -3.0]])
    t = Tissue(L, X=big, R=np.full(3, 3.0 / 2), eta=np.zeros(3))  # R_j > R_max also works
    rng = np.random.default_rng(8)
    t, n = inseminate_cells(t, f, p.replace(R_max=1.5), rng)
    assert n > 200
    new = t.X[3:]
    d = minimal_image(new[:, None, :] - big[None, :, :], L)
    assert np.all(np.hypot(d[..., 0], d[..., 1]) >= 1.5 + p.R_new)
    dn = minimal_image(new[:, None, :] - new[None, :, :], L)
    dist = np.hypot(dn[..., 0], dn[..., 1]) + np.eye(len(new)) * 10
    assert dist.min() >= 2 * p.R_new
    # and without the rule, points land inside the cells
    t3, _ = inseminate_cells(Tissue(L, X=big, R=np.full(3, 1.5), eta=np.zeros(3)), f,
                             p.replace(R_max=1.5, reject_inside_cells=False), np.random.default_rng(8))
    d3 = minimal_image(t3.X[3:, None, :] - big[None, :, :], L)
    assert np.any(np.hypot(d3[..., 0], d3[..., 1]) < 1.5)


# ------------------------------------------------------------------ diamonds
def test_diamond_geometry():
    p = Params()
    c, phi = np.array([1.0, -2.0]), 0.7
    Y, th, pairs, ell = diamond(c, phi, p)
    assert Y.shape == (4, 2) and th.shape == (4,) and pairs.shape == (4, 2) and ell.shape == (4, 2)
    assert np.all(th >= -np.pi / 2) and np.all(th < np.pi / 2)
    a, b = p.diamond_side * math.cos(p.diamond_half_angle), p.diamond_side * math.sin(p.diamond_half_angle)
    u, v = np.array([math.cos(phi), math.sin(phi)]), np.array([-math.sin(phi), math.cos(phi)])
    V = np.array([c + a * u, c + b * v, c - a * u, c - b * v])
    t = Tissue(100.0, Y=Y, theta=th, pairs=pairs, ell=ell)
    assert t.link_errors().max() < 1e-12
    # the links sit at the rhombus vertices V2, V3, V4, V1
    np.testing.assert_allclose(t.link_points(), V[[1, 2, 3, 0]], atol=1e-12)
    np.testing.assert_allclose(np.abs(ell), p.diamond_side / 2, rtol=1e-14)
    # each fibre is its side extended by e = (L_f - s_r)/2 at both ends: length L_f
    w = np.stack([np.cos(th), np.sin(th)], 1)
    e = 0.5 * (p.L_f - p.diamond_side)
    for k in range(4):
        side = V[(k + 1) % 4] - V[k]
        assert np.linalg.norm(side) == pytest.approx(p.diamond_side, rel=1e-14)
        tips = {tuple(np.round(Y[k] + sgn * p.L_f / 2 * w[k], 12)) for sgn in (-1, 1)}
        ends = {tuple(np.round(V[k] - e * side / p.diamond_side, 12)),
                tuple(np.round(V[(k + 1) % 4] + e * side / p.diamond_side, 12))}
        assert tips == ends


def test_diamond_links_match_segment_intersections():
    p = Params()
    rng = np.random.default_rng(9)
    n = 200
    Y, th, pairs, ell = diamonds(rng.uniform(-5, 5, (n, 2)), rng.uniform(0, 2 * np.pi, n), p)
    hit, s, t = segment_intersections(Y, th, p.L_f, 100.0, pairs)
    assert hit.all()
    np.testing.assert_allclose(np.stack([s, t], 1), ell, atol=1e-12)
    tis = Tissue(100.0, Y=Y, theta=th, pairs=pairs, ell=ell)
    assert tis.link_errors().max() < 1e-12
    # within one diamond only the 4 adjacent sides cross (opposite sides are parallel)
    one = crossing_pairs(Y[:4], th[:4], p.L_f, 100.0)[0]
    assert pair_set(one) == pair_set(pairs[:4])


def _edge_fields(p):
    # rho = 0, |grad rho| = 1: L_c0 g = 60 and rho < rho_s -> nu_f = nu_f*, nu_R = nu_R* (to 1e-8)
    return Fields.constant(p.pic_n, p.box_length, rho=0.0, grad_x=0.6, grad_y=0.8)


@pytest.mark.parametrize("P_f", [0.0, 1.0])
def test_fibre_insemination_P_f_extremes(P_f):
    """diamond_links = "always" (model versions 1-10): the four vertices are linked at birth, every
    other crossing of a new fibre at P_f."""
    p = Params(nu_f=2.0, P_f=P_f, diamond_links="always")
    t = network(p, 10, 0.4)
    n0, l0 = t.n_fibers, t.n_links
    old_pairs = pair_set(t.pairs)
    t, nd, ne = inseminate_fibers(t, _edge_fields(p), p, np.random.default_rng(10))
    assert nd > 50
    assert t.n_fibers == n0 + 4 * nd
    assert not t.is_new[:n0].any() and t.is_new[n0:].all()
    assert t.n_links == l0 + 4 * nd + ne
    assert t.link_errors().max() < 1e-12
    cand, _, _ = crossing_pairs(t.Y, t.theta, p.L_f, t.box_length)
    involving_new = {q for q in pair_set(cand) if max(q) >= n0}
    internal = {(n0 + 4 * d + i, n0 + 4 * d + j) for d in range(nd) for i, j in [(0, 1), (1, 2), (2, 3), (0, 3)]}
    links = pair_set(t.pairs)
    assert internal <= links and old_pairs <= links
    if P_f == 0.0:
        assert ne == 0 and links == old_pairs | internal
    else:
        assert ne > 20
        assert involving_new <= links  # every crossing with a new fibre is linked
        assert links == old_pairs | internal | involving_new


def _vertex_pairs(n0, nd):
    return {(n0 + 4 * d + i, n0 + 4 * d + j) for d in range(nd) for i, j in [(0, 1), (1, 2), (2, 3), (0, 3)]}


def _linked_counts(p, seeds=range(3)):
    """Insemination at P_f on random networks: per kind of crossing of a new fibre (its diamond's
    vertices; an old fibre; another diamond's fibre), (number linked, number of crossings); and the
    largest |ell - the intersection's abscissae| over the new links."""
    rng = np.random.default_rng(11)
    counts = {"vertex": [0, 0], "old": [0, 0], "other_new": [0, 0]}
    nd_tot, ell_err = 0, 0.0
    for seed in seeds:
        t = network(p, 20 + seed, 0.4)
        n0 = t.n_fibers
        old_links = pair_set(t.pairs)
        t, nd, ne = inseminate_fibers(t, _edge_fields(p), p, rng)
        nd_tot += nd
        cand, s, u = crossing_pairs(t.Y, t.theta, p.L_f, t.box_length)
        cross = {q: (a, b) for q, a, b in zip(map(tuple, cand.tolist()), s, u)}
        links = {tuple(map(int, q)): e for q, e in zip(t.pairs, t.ell)}
        new_links = set(links) - old_links
        assert new_links <= set(cross)  # every new link sits at a crossing
        for q in new_links:
            ell_err = max(ell_err, float(np.abs(np.asarray(cross[q]) - links[q]).max()))
        vertex = _vertex_pairs(n0, nd)
        for q in cross:
            if max(q) < n0:
                continue
            kind = "vertex" if q in vertex else ("old" if min(q) < n0 else "other_new")
            counts[kind][1] += 1
            counts[kind][0] += q in new_links
    return counts, nd_tot, ell_err


def test_fibre_insemination_statistics():
    """Diamonds are born at nu_f(X) (here nu_f*); every crossing of a new fibre with an old fibre,
    and with another diamond's fibre, is linked with probability P_f, at the intersection."""
    p = Params(nu_f=2.0, P_f=0.3, diamond_links="always")
    counts, nd_tot, ell_err = _linked_counts(p)
    within_3_sigma(nd_tot, 3 * p.N_omega, 1 - math.exp(-2.0 * p.sample_area * p.dt))
    within_3_sigma(*counts["old"], 0.3)
    within_3_sigma(*counts["other_new"], 0.3)
    assert counts["vertex"][0] == counts["vertex"][1] == 4 * nd_tot  # diamond_links = "always"
    assert ell_err < 1e-9


@pytest.mark.parametrize("P_f", [0.0, 1.0])
def test_diamond_vertex_links_at_P_f_extremes(P_f):
    """diamond_links = "P_f": at P_f = 0 a diamond is four free elements (no new link at all), at
    P_f = 1 its four vertices and every other crossing of its fibres are linked."""
    p = Params(nu_f=2.0, P_f=P_f, diamond_links="P_f")
    t = network(p, 10, 0.4)
    n0, old = t.n_fibers, pair_set(t.pairs)
    t, nd, ne = inseminate_fibers(t, _edge_fields(p), p, np.random.default_rng(10))
    assert nd > 50 and t.n_fibers == n0 + 4 * nd
    links = pair_set(t.pairs)
    assert t.link_errors().max() < 1e-12
    if P_f == 0.0:
        assert links == old and ne == 0
    else:
        cand, _, _ = crossing_pairs(t.Y, t.theta, p.L_f, t.box_length)
        involving_new = {q for q in pair_set(cand) if max(q) >= n0}
        assert _vertex_pairs(n0, nd) <= links and involving_new <= links
        assert links == old | involving_new
        assert t.n_links == len(old) + 4 * nd + ne


def test_diamond_vertex_links_are_drawn_with_probability_P_f():
    """diamond_links = "P_f", P_f = 0.3: the fraction of vertex crossings linked is 0.3 (a rule
    that linked them always, never, or with another probability fails), independently of the
    other crossings, which keep P_f."""
    p = Params(nu_f=2.0, P_f=0.3, diamond_links="P_f")
    counts, nd_tot, ell_err = _linked_counts(p)
    assert counts["vertex"][1] == 4 * nd_tot and nd_tot > 150
    within_3_sigma(*counts["vertex"], 0.3)
    within_3_sigma(*counts["old"], 0.3)
    within_3_sigma(*counts["other_new"], 0.3)
    assert ell_err < 1e-9


def test_diamond_links_is_a_checked_reconstruction_option():
    from ecmfate.params import ParameterError

    with pytest.raises(ParameterError, match="diamond_links"):
        Params(diamond_links="sometimes")
    assert Params.stage_of("diamond_links") == "reconstruction"
    # at its default it stays out of the random streams' key (today's runs draw the same numbers)
    assert Params().diamond_links == "P_f"  # model version 11
    assert "diamond_links" not in Params(diamond_links="always").stream_key()  # version 10's streams
    assert "diamond_links" in Params().stream_key()


def test_no_fibres_where_the_tissue_is_flat():
    p = Params(nu_f=2.0)
    f = Fields.constant(p.pic_n, p.box_length, rho=0.3)  # no gradient
    t, nd, ne = inseminate_fibers(Tissue(p.box_length), f, p, np.random.default_rng(0))
    assert nd == ne == t.n_fibers == 0


# ------------------------------------------------------------------ signals
def test_signal_insemination_and_death_statistics():
    p = Params(nu_R=20.0, nu_D=0.5, dt=0.05)
    f = _edge_fields(p)
    nu = float(nu_R_values(0.0, 1.0, p))
    assert nu == pytest.approx(20.0, rel=1e-7)
    rng = np.random.default_rng(12)
    t = Tissue(p.box_length)
    total = 0
    for _ in range(10):
        t, n = inseminate_signals(t, f, p, rng)
        total += n
    # nu S dt = 0.9: the sample is refined to k points per box so that each acceptance
    # probability stays <= poisson_max_probability, and the count approaches the Poisson mean
    k = refinement(p.nu_R, p)
    assert k == 10 and 1 - math.exp(-nu * p.sample_area / k * p.dt) <= p.poisson_max_probability
    within_3_sigma(total, 10 * k * p.N_omega, 1 - math.exp(-nu * p.sample_area / k * p.dt))
    assert abs(total / 10 - nu * p.domain_area * p.dt) < 0.06 * nu * p.domain_area * p.dt
    assert t.n_signals == total
    # the paper's plain rule (no refinement) saturates: far fewer events than the Poisson mean
    p0 = p.replace(poisson_max_probability=0.0)
    assert refinement(p0.nu_R, p0) == 1
    t0, n0 = inseminate_signals(Tissue(p.box_length), f, p0, np.random.default_rng(3))
    within_3_sigma(n0, p.N_omega, 1 - math.exp(-nu * p.sample_area * p.dt))
    pk = Params(nu_D=2.0, dt=0.1)
    t = Tissue(p.box_length, Z=rng.uniform(-p.x_max, p.x_max, (5000, 2)))
    Z0 = t.Z.copy()
    t, nk = kill_signals(t, pk, rng)
    within_3_sigma(nk, 5000, 1 - math.exp(-0.2))
    assert t.n_signals == 5000 - nk
    assert pair_set(np.round(t.Z * 1e9)) <= pair_set(np.round(Z0 * 1e9))


# ------------------------------------------------------------------ injury
def test_injury_removes_the_band_and_its_links():
    p = Params()
    t = random_tissue(p, seed=13, n_cells=150, link_prob=0.5, n_signals=7)
    t.phase = "homeostasis"
    L, xm = t.box_length, p.x_max
    # agents exactly on the band edges are removed too (closed interval)
    t.add_cells([[xm / 2, 1.0], [-xm / 2, -3.0]], [0.1, 0.1], [0.5, 0.5])
    edge = t.add_fibers([[xm / 2, 4.0]], [0.2], is_new=False)
    assert in_injury_band(t.Y[edge], L).all()
    before = t.copy()
    out = injure(t, p)
    assert out.phase == "injured" and t.identical_to(before)  # the input is not modified
    cell_band = np.abs(before.X[:, 0]) <= xm / 2
    fib_band = np.abs(before.Y[:, 0]) <= xm / 2
    assert cell_band.sum() > 30 and fib_band.sum() > 400
    np.testing.assert_array_equal(out.X, before.X[~cell_band])
    np.testing.assert_array_equal(out.R, before.R[~cell_band])
    np.testing.assert_array_equal(out.Y, before.Y[~fib_band])
    np.testing.assert_array_equal(out.theta, before.theta[~fib_band])
    np.testing.assert_array_equal(out.is_new, before.is_new[~fib_band])
    assert np.all(np.abs(out.X[:, 0]) > xm / 2) and np.all(np.abs(out.Y[:, 0]) > xm / 2)
    np.testing.assert_array_equal(out.Z, before.Z)
    # links: exactly those with both fibres kept, re-indexed onto the same fibres
    kept = ~fib_band[before.pairs].any(1)
    assert out.n_links == kept.sum() < before.n_links
    old_index = np.nonzero(~fib_band)[0]
    np.testing.assert_array_equal(old_index[out.pairs], before.pairs[kept])
    np.testing.assert_array_equal(out.ell, before.ell[kept])
    assert out.link_errors().max() < 1e-12
    out.check_shapes()
