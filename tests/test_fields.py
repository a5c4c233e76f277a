"""PIC densities, gradients, interpolation and insemination rates (ecmfate.fields)."""

import math

import numpy as np
import pytest
from conftest import random_tissue

from ecmfate.fields import (
    Fields,
    compute_fields,
    grid_gradient,
    interpolate,
    interpolate_reference,
    inverse_gradient_length,
    nu_a,
    nu_a_values,
    nu_f,
    nu_f_values,
    nu_R,
    nu_R_values,
    pic_deposit,
    pic_deposit_reference,
    psi,
)
from ecmfate.params import Params
from ecmfate.state import Tissue

DEPOSITS = [pic_deposit, pic_deposit_reference]


# ------------------------------------------------------------------ psi and g
def test_psi_values():
    assert psi(0.0) == 0.5
    assert psi(math.atanh(0.5)) == pytest.approx(0.75, abs=1e-15)
    assert psi(-math.atanh(0.5)) == pytest.approx(0.25, abs=1e-15)
    assert psi(50.0) == 1.0 and 0 < psi(-50.0) < 1e-40
    # the lower tail keeps its relative precision: psi(-8) = e^-16 / (1 + e^-16)
    assert psi(-8.0) == pytest.approx(math.exp(-16) / (1 + math.exp(-16)), rel=1e-14)
    z = np.linspace(-3, 3, 13)
    np.testing.assert_allclose(psi(z), 0.5 * (1 + np.tanh(z)), rtol=1e-14, atol=1e-16)
    np.testing.assert_allclose(psi(z) + psi(-z), 1.0, rtol=0, atol=1e-15)
    assert np.all(np.diff(psi(z)) > 0)


def test_inverse_gradient_length_values():
    # model-notes sec. 7: at the wound edge rho ~ 0.05, |grad rho| ~ 0.2, rho0 = 0.01 -> L_c0 g ~ 2
    g = inverse_gradient_length(0.05, 0.2, 0.01)
    assert g == pytest.approx(0.2 / 0.06, rel=1e-15)
    assert 0.6 * g == pytest.approx(2.0, rel=1e-14)
    np.testing.assert_allclose(inverse_gradient_length(np.array([0.0, 1.0]), np.array([1.0, 3.0]), 0.5),
                               [2.0, 2.0], rtol=1e-15)


# ------------------------------------------------------------------ PIC deposit
@pytest.mark.parametrize("deposit", DEPOSITS)
def test_pic_hand_example(deposit):
    # box L = 6 with n = 4 nodes per side: dx = 1.5, nodes at -3, -1.5, 0, 1.5.
    # Point (0.3, 0.9) lies in the box [x1, x3] x [y1, y3] = [0, 1.5]^2 (nodes i, j = 2, 3).
    c = 2.0
    rho = deposit(np.array([[0.3, 0.9]]), np.array([c]), 6.0, 4)
    dx = 1.5
    w1 = (1.5 - 0.3) * (1.5 - 0.9)  # node 1 (x1, y1), omega_1 = (x3 - x)(y3 - y)
    w2 = (0.3 - 0.0) * (1.5 - 0.9)  # node 2 (x3, y1), omega_2 = (x - x4)(y4 - y)
    w3 = (0.3 - 0.0) * (0.9 - 0.0)  # node 3 (x3, y3), omega_3 = (x - x1)(y - y1)
    w4 = (1.5 - 0.3) * (0.9 - 0.0)  # node 4 (x1, y3), omega_4 = (x2 - x)(y - y2)
    expected = np.zeros((4, 4))
    expected[2, 2], expected[3, 2], expected[3, 3], expected[2, 3] = (c * w / dx**4 for w in (w1, w2, w3, w4))
    np.testing.assert_allclose(rho, expected, rtol=1e-14, atol=1e-15)
    assert (w1 + w2 + w3 + w4) == pytest.approx(dx * dx, rel=1e-14)
    assert rho.sum() * dx * dx == pytest.approx(c, rel=1e-14)


@pytest.mark.parametrize("deposit", DEPOSITS)
def test_pic_on_a_node_goes_to_that_node(deposit):
    rho = deposit(np.array([[0.0, -1.5]]), 1.0, 6.0, 4)  # node (2, 1)
    expected = np.zeros((4, 4))
    expected[2, 1] = 1.0 / 1.5**2
    np.testing.assert_allclose(rho, expected, atol=1e-15)


@pytest.mark.parametrize("seed", [0, 1])
def test_pic_conserves_mass_and_twins_agree(seed):
    rng = np.random.default_rng(seed)
    p = Params()
    L, n = p.box_length, p.pic_n
    P = rng.uniform(-L / 2, L / 2, (3000, 2))
    c = rng.uniform(0, 2, 3000)
    a = pic_deposit(P, c, L, n)
    b = pic_deposit_reference(P, c, L, n)
    assert a.shape == (38, 38)
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    dx = L / n
    assert a.sum() * dx * dx == pytest.approx(c.sum(), rel=1e-12)
    assert a.min() >= 0


@pytest.mark.parametrize("deposit", DEPOSITS)
def test_pic_periodic_wrap(deposit):
    L, n = 6.0, 4
    dx = L / n
    # in the last box in x and y: between node 3 (x = 1.5) and node 0 (x = 3 = -3)
    x, y = 2.0, 2.6
    rho = deposit(np.array([[x, y]]), 1.0, L, n)
    ax, ay = (x - 1.5) / dx, (y - 1.5) / dx
    expected = np.zeros((n, n))
    expected[3, 3] = (1 - ax) * (1 - ay)
    expected[0, 3] = ax * (1 - ay)
    expected[0, 0] = ax * ay
    expected[3, 0] = (1 - ax) * ay
    np.testing.assert_allclose(rho, expected / dx**2, rtol=1e-13, atol=1e-15)
    # a periodic image gives the same deposit
    np.testing.assert_allclose(deposit(np.array([[x - L, y + L]]), 1.0, L, n), rho, rtol=1e-12, atol=1e-14)


# ------------------------------------------------------------------ gradient
def test_gradient_of_sinusoid():
    L, n = 10.0, 20
    dx = L / n
    x = -L / 2 + dx * np.arange(n)
    Xg, Yg = np.meshgrid(x, x, indexing="ij")
    k = 2 * np.pi / L
    f = np.sin(k * Xg) + 2 * np.cos(2 * k * Yg)
    gx, gy = grid_gradient(f, L)
    # centred differences of a sinusoid are exact up to the factor sin(k dx)/(k dx)
    np.testing.assert_allclose(gx, np.sin(k * dx) / dx * np.cos(k * Xg), atol=1e-12)
    np.testing.assert_allclose(gy, -2 * np.sin(2 * k * dx) / dx * np.sin(2 * k * Yg), atol=1e-12)
    # and second-order accurate
    assert np.abs(gx - k * np.cos(k * Xg)).max() < (k * dx) ** 2 / 6 * k * 1.01


def test_gradient_of_linear_field_interior():
    L, n = 8.0, 16
    dx = L / n
    x = -L / 2 + dx * np.arange(n)
    Xg, Yg = np.meshgrid(x, x, indexing="ij")
    f = 0.3 * Xg - 1.7 * Yg + 4.0
    gx, gy = grid_gradient(f, L)
    np.testing.assert_allclose(gx[1:-1, :], 0.3, atol=1e-12)
    np.testing.assert_allclose(gy[:, 1:-1], -1.7, atol=1e-12)
    # at the periodic seam the jump of the linear field shows up
    assert abs(gx[0, 0] - 0.3) > 1.0


# ------------------------------------------------------------------ interpolation
def test_interpolation_exact_at_nodes_and_bilinear():
    rng = np.random.default_rng(3)
    L, n = 6.0, 8
    dx = L / n
    G = rng.normal(size=(n, n))
    x = -L / 2 + dx * np.arange(n)
    Xg, Yg = np.meshgrid(x, x, indexing="ij")
    nodes = np.stack([Xg.ravel(), Yg.ravel()], 1)
    for f in (interpolate, interpolate_reference):
        np.testing.assert_allclose(f(G, nodes, L), G.ravel(), atol=1e-14)
    # a bilinear function is reproduced inside the boxes away from the seam
    bil = lambda X, Y: 1.0 + 2.0 * X - 3.0 * Y + 0.5 * X * Y  # noqa: E731
    H = bil(Xg, Yg)
    P = rng.uniform(-L / 2, x[-1], (200, 2))
    np.testing.assert_allclose(interpolate(H, P, L), bil(P[:, 0], P[:, 1]), atol=1e-12)


def test_interpolation_twins_periodic_and_stacked():
    rng = np.random.default_rng(4)
    L, n = 6.0, 8
    G = rng.normal(size=(3, n, n))
    P = rng.uniform(-L / 2, L / 2, (500, 2))
    a = interpolate(G, P, L)
    assert a.shape == (500, 3)
    np.testing.assert_allclose(a, interpolate_reference(G, P, L), atol=1e-13)
    np.testing.assert_allclose(interpolate(G[1], P + np.array([L, -2 * L]), L), a[:, 1], atol=1e-12)
    # between node n-1 and the seam the value blends node n-1 with node 0
    dx = L / n
    q = np.array([[L / 2 - 0.25 * dx, -L / 2]])
    assert interpolate(G[0], q, L)[0] == pytest.approx(0.25 * G[0, n - 1, 0] + 0.75 * G[0, 0, 0], abs=1e-13)


# ------------------------------------------------------------------ compute_fields
def test_compute_fields_weights():
    p = Params()
    t = random_tissue(p, seed=1, n_cells=40, link_prob=0.4, n_signals=25)
    f = compute_fields(t, p)
    dx2 = p.pic_spacing**2
    assert f.rho.sum() * dx2 == pytest.approx(t.n_cells + t.n_fibers / 5, rel=1e-12)
    assert f.rho_l.sum() * dx2 == pytest.approx(t.n_cells + 2 * t.n_links / 5, rel=1e-12)
    assert f.rho_R.sum() * dx2 == pytest.approx(t.n_signals, rel=1e-12)
    gx, gy = grid_gradient(f.rho, t.box_length)
    np.testing.assert_array_equal(f.grad_x, gx)
    np.testing.assert_array_equal(f.grad_y, gy)
    # ρ_l is the deposit with weights N_{k,l}/5
    P = np.concatenate([t.X, t.Y])
    w = np.concatenate([np.ones(t.n_cells), t.links_per_fiber() / 5])
    np.testing.assert_allclose(f.rho_l, pic_deposit_reference(P, w, t.box_length, p.pic_n), rtol=1e-12, atol=1e-14)


def test_unlinked_fibres_do_not_count_in_rho_l():
    p = Params()
    L = p.box_length
    t = Tissue(L, Y=np.array([[0.1, 0.2], [5.0, 5.0]]), theta=np.array([0.0, 0.3]))
    f = compute_fields(t, p)
    assert f.rho_l.max() == 0.0 and f.rho_R.max() == 0.0
    assert f.rho.sum() * p.pic_spacing**2 == pytest.approx(0.4, rel=1e-13)


# ------------------------------------------------------------------ rates
def _psi(z):
    return 0.5 * (1 + math.tanh(z))


def test_rates_hand_values():
    p = Params(nu_a=0.2, nu_f=2.0, nu_R=20.0, rho_s=0.5, h_s=0.1, L_c0=0.6, rho0=0.01)
    # nu_a: rho_l at the threshold rho_s/2 halves the rate
    assert nu_a_values(0.5, 0.25, 0.0, p) == pytest.approx(0.2 * 0.5 * _psi(10) * _psi(10), rel=1e-14)
    assert nu_a_values(0.4, 0.1, 0.05, p) == pytest.approx(
        0.2 * _psi((1 - 0.4) / 0.1) * _psi((1 - 0.2) / 0.1) * _psi((1.6 - 1) / 0.1), rel=1e-14)
    assert nu_a_values(0.0, 0.0, 0.0, p) < 1e-8  # no agents: no cells
    # nu_f, nu_R at the wound edge: rho = 0.05, |grad rho| = 0.2 -> L_c0 g = 2
    edge = _psi((2.0 - 1) / 0.1) * _psi((1 - 0.1) / 0.1)
    assert nu_f_values(0.05, 0.2, p) == pytest.approx(2.0 * edge, rel=1e-14)
    assert nu_R_values(0.05, 0.2, p) == pytest.approx(20.0 * edge, rel=1e-14)
    assert nu_f_values(0.4, 0.0, p) < 1e-8  # flat tissue: no fibres


def test_rates_at_points_use_interpolated_fields():
    p = Params(nu_f=2.0)
    n, L = p.pic_n, p.box_length
    f = Fields.constant(n, L, rho=0.05, rho_l=0.1, rho_R=0.02, grad_x=0.12, grad_y=-0.16)
    X = np.random.default_rng(0).uniform(-L / 2, L / 2, (50, 2))
    v = f.at(X)
    np.testing.assert_allclose(v.rho, 0.05, rtol=1e-13)
    np.testing.assert_allclose(v.grad_norm, 0.2, rtol=1e-13)
    np.testing.assert_allclose(nu_f(f, X, p), nu_f_values(0.05, 0.2, p), rtol=1e-12)
    np.testing.assert_allclose(nu_R(f, X, p), nu_R_values(0.05, 0.2, p), rtol=1e-12)
    np.testing.assert_allclose(nu_a(f, X, p), nu_a_values(0.05, 0.1, 0.02, p), rtol=1e-12)
    assert np.allclose(f.node_coordinates()[[0, -1]], [-L / 2, L / 2 - L / n])
