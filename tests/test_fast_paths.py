"""The per-step fast paths outside the minimiser, each against its slow, obvious twin:
periodic wrapping, single-pass pair search (including the buffer-overflow retry), the fused
edge-rate kernel of nu_f / nu_R, and link membership by sorted search."""

import numpy as np
import pytest

from ecmfate.events import poisson_accept, poisson_points, sample_points
from ecmfate.fields import Fields, edge_rate, edge_rate_reference, grid_gradient, pic_deposit
from ecmfate.neighbours import (
    cross_pairs_within,
    cross_pairs_within_brute,
    pairs_in,
    pairs_within,
    pairs_within_brute,
)
from ecmfate.params import Params
from ecmfate.state import wrap_angles, wrap_angles_reference, wrap_positions, wrap_positions_reference


def _sorted_pairs(p):
    p = np.asarray(p).reshape(-1, 2)
    return p[np.lexsort((p[:, 1], p[:, 0]))]


def test_wrap_angles_equals_its_numpy_twin_bit_for_bit():
    """Angles of every size, the edges +-pi/2 and their neighbours, odd and even multiples of pi, and
    (through the twin itself) NaN and +-inf: wrapped angles and flips equal, bit for bit."""
    rng = np.random.default_rng(3)
    h = 0.5 * np.pi
    edges = [h, -h, np.nextafter(h, 0), np.nextafter(h, 4), np.nextafter(-h, 0), np.nextafter(-h, -4), 0.0, -0.0,
             np.pi, -np.pi, 3 * h, -3 * h, 1e-300, 1e6 * np.pi + h]
    for theta in (rng.uniform(-h, h, 3000), rng.uniform(-40, 40, 3000), np.array(edges),
                  rng.normal(0, 1e3, (50, 4)), np.array([0.3, np.nan, np.inf, -np.inf])):
        with np.errstate(invalid="ignore"):  # NaN / inf (the last case): NumPy's warnings, as before
            w, f = wrap_angles(theta)
            wr, fr = wrap_angles_reference(np.array(theta, float))
        assert w.shape == theta.shape and f.shape == theta.shape
        assert np.array_equal(w.view(np.int64), wr.view(np.int64)) and np.array_equal(f, fr)
        ok = np.isfinite(theta)
        assert np.all((w[ok] >= -h) & (w[ok] < h))


@pytest.mark.parametrize("L", [10.0, 36.05551275463989])
def test_wrap_positions_matches_reference_and_is_idempotent(L):
    rng = np.random.default_rng(7)
    P = rng.uniform(-3 * L, 3 * L, (4000, 2))
    P[:500] = rng.uniform(-L / 2, L / 2, (500, 2))
    P[500] = [-L / 2, L / 2]            # the lower edge stays, the upper edge folds to -L/2
    P[501] = [-1e-17, -L / 2 - 1e-17]   # tiny negatives: no +L/2 from rounding
    P[502] = [1.5 * L, -2.5 * L]        # exact multiples
    a = wrap_positions(P, L)
    assert np.array_equal(a, wrap_positions_reference(P, L))
    assert a.min() >= -L / 2 and a.max() < L / 2
    assert np.array_equal(wrap_positions(a, L), a)  # already inside: unchanged, bit for bit
    assert np.array_equal(a[:500], P[:500])
    assert a[500, 1] == -L / 2
    # same point modulo L
    k = (P - a) / L
    assert np.allclose(k, np.round(k), atol=1e-9)


def test_wrap_positions_shapes():
    assert wrap_positions(np.zeros((0, 2)), 3.0).shape == (0, 2)
    assert np.array_equal(wrap_positions(np.array([1.0, 7.0, -2.5]), 4.0), [1.0, -1.0, 1.5])


@pytest.mark.parametrize("clustered", [False, True])
def test_single_pass_pairs_match_brute_force_even_past_the_buffer(clustered):
    """The pair kernels write into a buffer sized from the uniform-density estimate; a clustered
    state has many times that many pairs and must take the exact-size second pass."""
    rng = np.random.default_rng(3)
    L, cutoff = 30.0, 1.0
    if clustered:  # everything within a few cut-offs: ~50x the uniform estimate
        P = wrap_positions(rng.normal(0.0, 1.5, (600, 2)), L)
    else:
        P = rng.uniform(-L / 2, L / 2, (600, 2))
    fast = pairs_within(P, L, cutoff)
    ref = pairs_within_brute(P, L, cutoff)
    assert len(fast) == len(ref) > 0
    assert np.array_equal(_sorted_pairs(fast), _sorted_pairs(ref))
    expected = 0.5 * len(P) ** 2 * np.pi * cutoff**2 / L**2
    assert (len(ref) > 1.5 * expected + 64) == clustered  # the case really exercises the retry
    A = P[:200]
    fast = cross_pairs_within(A, P, L, cutoff)
    assert np.array_equal(_sorted_pairs(fast), _sorted_pairs(cross_pairs_within_brute(A, P, L, cutoff)))


def test_edge_rate_matches_interpolate_then_formula():
    p = Params()
    rng = np.random.default_rng(5)
    L, n = p.box_length, p.pic_n
    # a wound-like density: full on one side, empty on the other, so g and both psi factors vary
    pts = rng.uniform(-L / 2, L / 2, (3000, 2))
    pts = pts[(pts[:, 0] < 0) | (rng.random(len(pts)) < 0.1)]
    rho = pic_deposit(pts, 0.2, L, n)
    gx, gy = grid_gradient(rho, L)
    f = Fields(rho, rho, np.zeros_like(rho), gx, gy, L)
    X = rng.uniform(-L, L, (5000, 2))  # outside the box too: periodic
    for nu_star in (2.0, 20.0):
        a = edge_rate(f, X, nu_star, p)
        b = edge_rate_reference(f, X, nu_star, p)
        assert np.allclose(a, b, rtol=1e-12, atol=1e-300)
        assert b.max() > 0.1 * nu_star and b.min() < 1e-3 * nu_star  # both tails exercised
    assert edge_rate(f, np.zeros((0, 2)), 1.0, p).shape == (0,)


def test_pairs_in_matches_isin_of_keys():
    rng = np.random.default_rng(11)
    n = 40
    for n_table, n_pairs in [(0, 5), (5, 0), (1, 50), (300, 2000), (3000, 40)]:
        table = rng.integers(0, n, (n_table, 2))
        pairs = rng.integers(0, n, (n_pairs, 2))
        pairs[: n_pairs // 3] = table[rng.integers(0, max(n_table, 1), n_pairs // 3)] if n_table else 0
        ref = np.isin(pairs[:, 0] * n + pairs[:, 1], table[:, 0] * n + table[:, 1])
        assert np.array_equal(pairs_in(pairs, table, n), ref)
    # (k, m) and (m, k) are different rows
    assert not pairs_in(np.array([[2, 1]]), np.array([[1, 2]]), n)[0]


def test_thinned_poisson_points_have_the_plain_law():
    """poisson_points (thinning by the bound nu*) against the plain rule (k N_Omega uniform points,
    each kept with 1 - exp(-nu(X) S/k dt)): the same mean count overall and in a sub-region, with a
    rate that varies across the domain, within 4 sigma over many draws; and the bound is enforced."""
    p = Params()
    L, nu_star, k = p.box_length, 20.0, 3

    def rate(X):
        return nu_star * (0.5 + 0.5 * np.sin(2 * np.pi * X[:, 0] / L)) ** 2

    # the exact expectation: K times the mean of p(X) over Omega (fine midpoint grid)
    g = (np.arange(400) + 0.5) / 400 * L - L / 2
    G = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    pg = -np.expm1(-rate(G) * p.sample_area / k * p.dt)
    K = k * p.N_omega
    mean_all, mean_left = K * pg.mean(), K * (pg * (G[:, 0] < 0)).mean()
    var_all = K * (pg * (1 - pg)).mean()
    draws = 300
    for method in ("thinned", "plain"):
        rng = np.random.default_rng(17)
        tot = left = 0
        for _ in range(draws):
            if method == "thinned":
                X = poisson_points(rate, nu_star, p, rng, k)
            else:
                S = sample_points(p, rng, k)
                X = S[poisson_accept(rate(S), p, rng, k)]
            tot += len(X)
            left += int((X[:, 0] < 0).sum())
            assert np.all((X >= -L / 2) & (X < L / 2))
        sd = np.sqrt(draws * var_all)
        assert abs(tot - draws * mean_all) < 4 * sd, (method, tot, draws * mean_all)
        assert abs(left - draws * mean_left) < 4 * sd, (method, left, draws * mean_left)
    with pytest.raises(ValueError, match="exceeds its bound"):
        poisson_points(lambda X: np.full(len(X), 2 * nu_star), nu_star, p, np.random.default_rng(0), k)
