"""SPH transport of the injury-signalling particles (ecmfate.signals)."""

import math

import numpy as np
import pytest
from scipy.integrate import quad

from ecmfate.params import Params
from ecmfate.signals import (
    apply_boundary,
    diffusion_tensors,
    diffusion_tensors_reference,
    poly6_gradW,
    poly6_W,
    signal_velocities,
    signal_velocities_reference,
    sph_density,
    sph_density_reference,
    sph_substep,
    transport_signals,
)

P = Params()
L = P.box_length
H = P.h_sph


def _cluster(rng, n, centre=(0.0, 0.0), spread=0.6):
    Z = np.asarray(centre) + rng.normal(scale=spread, size=(n, 2))
    return apply_boundary(Z, L)


def _fibres(rng, n, theta=None):
    Y = rng.uniform(-L / 2, L / 2, (n, 2))
    th = rng.uniform(-np.pi / 2, np.pi / 2, n) if theta is None else np.full(n, float(theta))
    return Y, th


# ------------------------------------------------------------------ kernel
@pytest.mark.parametrize("h", [0.4, 1.3])
def test_poly6_integrates_to_one(h):
    radial, _ = quad(lambda r: 2 * np.pi * r * poly6_W(np.array([r, 0.0]), h), 0, h, epsabs=1e-14, epsrel=1e-13)
    assert radial == pytest.approx(1.0, abs=1e-11)
    # and on a Cartesian midpoint grid (no radial symmetry used)
    m = 1200
    x = (np.arange(m) + 0.5) / m * 2 * h - h
    Xg, Yg = np.meshgrid(x, x, indexing="ij")
    val = poly6_W(np.stack([Xg, Yg], -1), h).sum() * (2 * h / m) ** 2
    assert val == pytest.approx(1.0, abs=1e-5)


def test_poly6_values_and_support():
    h = 0.4
    assert poly6_W(np.zeros(2), h) == pytest.approx(4 / (math.pi * h**2), rel=1e-15)
    assert poly6_W(np.array([h, 0.0]), h) == 0.0
    assert poly6_W(np.array([0.3, 0.3]), h) == 0.0
    np.testing.assert_array_equal(poly6_gradW(np.array([[0.5, 0.0], [0.0, 0.0]]), h), 0.0)


def test_poly6_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    h, eps = 0.4, 1e-6
    for _ in range(30):
        r = rng.uniform(0.02, 0.97) * h
        a = rng.uniform(0, 2 * np.pi)
        d = r * np.array([math.cos(a), math.sin(a)])
        fd = np.array([(poly6_W(d + eps * e, h) - poly6_W(d - eps * e, h)) / (2 * eps) for e in np.eye(2)])
        np.testing.assert_allclose(poly6_gradW(d, h), fd, rtol=1e-6, atol=1e-6)


# ------------------------------------------------------------------ SPH sums
def test_two_particle_hand_case():
    Z = np.array([[1.0, 2.0], [1.25, 2.1]])
    rho, grad = sph_density(Z, L, H, 2.0)
    d = Z[0] - Z[1]
    q = H**2 - d @ d
    w0, w = 4 / (math.pi * H**8) * H**6, 4 / (math.pi * H**8) * q**3
    np.testing.assert_allclose(rho, 2.0 * (w0 + w), rtol=1e-14)
    g = -24 / (math.pi * H**8) * q**2 * d * 2.0
    np.testing.assert_allclose(grad[0], g, rtol=1e-13)
    np.testing.assert_allclose(grad[1], -g, rtol=1e-13)


@pytest.mark.parametrize("periodic_x", [True, False])
def test_sph_density_numba_vs_reference(periodic_x):
    rng = np.random.default_rng(1)
    # clusters at the seams x = +-L/2 and y = +-L/2 and in the middle
    Z = np.concatenate([_cluster(rng, 150, (L / 2, 0.3), 0.3), _cluster(rng, 150, (1.0, L / 2), 0.3),
                        _cluster(rng, 100, (0.0, 0.0), 0.5)])
    a = sph_density(Z, L, H, 1.5, periodic_x)
    b = sph_density_reference(Z, L, H, 1.5, periodic_x)
    np.testing.assert_allclose(a[0], b[0], rtol=1e-12)
    np.testing.assert_allclose(a[1], b[1], rtol=1e-10, atol=1e-9 * np.abs(b[1]).max())
    assert a[0].min() >= 1.5 * 4 / (math.pi * H**2) * (1 - 1e-15)


def test_neumann_ghosts_kill_the_normal_gradient_at_the_wall():
    # a particle exactly on the wall sees its own mirror at zero distance -> density doubled,
    # and a symmetric pair about the wall has zero x-gradient sum
    Z = np.array([[L / 2 - 0.1, 0.0]])
    rho_p, grad_p = sph_density(Z, L, H, 1.0, True)
    rho_n, grad_n = sph_density(Z, L, H, 1.0, False)
    assert grad_p[0, 0] == 0.0
    # the mirror at distance 0.2 pushes the gradient towards the wall: the particle moves away
    assert grad_n[0, 0] > 0 and rho_n[0] > rho_p[0]
    w = poly6_W(np.array([0.2, 0.0]), H)
    assert rho_n[0] - rho_p[0] == pytest.approx(w, rel=1e-13)
    # without ghosts, non-periodic x would see nothing across the seam either
    Z2 = np.array([[L / 2 - 0.05, 0.0], [-L / 2 + 0.05, 0.0]])
    r_per, _ = sph_density(Z2, L, H, 1.0, True)
    r_neu, _ = sph_density(Z2, L, H, 1.0, False)
    assert r_per[0] > poly6_W(np.zeros(2), H) and r_neu[0] == pytest.approx(
        poly6_W(np.zeros(2), H) + poly6_W(np.array([0.1, 0.0]), H), rel=1e-13)


def test_diffusion_tensor_numba_vs_reference_and_hand_case():
    rng = np.random.default_rng(2)
    Y, th = _fibres(rng, 2000)
    Z = rng.uniform(-L / 2, L / 2, (400, 2))
    a = diffusion_tensors(Z, Y, th, L, 0.3, 1.7)
    b = diffusion_tensors_reference(Z, Y, th, L, 0.3, 1.7)
    np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
    assert (np.trace(a, axis1=1, axis2=2) > 0).mean() > 0.2  # some balls contain fibres
    # hand case: two fibres across the seam from Z, one outside the ball
    Z1 = np.array([[L / 2 - 0.05, 0.0]])
    Y1 = np.array([[-L / 2 + 0.1, 0.1], [L / 2 - 0.2, -0.1], [0.0, 0.0]])
    th1 = np.array([0.0, np.pi / 4, 0.3])
    D = diffusion_tensors(Z1, Y1, th1, L, 0.3, 2.0)[0]
    np.testing.assert_allclose(D, 2.0 * (np.array([[1, 0], [0, 0]]) + 0.5 * np.ones((2, 2))), atol=1e-14)


def test_velocities_numba_vs_reference():
    rng = np.random.default_rng(3)
    Y, th = _fibres(rng, 3000)
    Z = np.concatenate([_cluster(rng, 300, (L / 2, 0.0), 0.5), _cluster(rng, 200, (2.0, 3.0), 0.4)])
    for bc in ("periodic", "neumann"):
        p = P.replace(sph_boundary_x=bc, d0_sph=1.3, rho_R_star=0.7, m_sph=1.2)
        a = signal_velocities(Z, Y, th, p)
        b = signal_velocities_reference(Z, Y, th, p)
        scale = np.abs(b.v).max()
        assert scale > 0
        np.testing.assert_allclose(a.v, b.v, rtol=1e-9, atol=1e-11 * scale)
        # v = -D grad / (rho + rho_R*)
        v = -np.einsum("jab,jb->ja", a.D, a.grad) / (a.rho + 0.7)[:, None]
        np.testing.assert_allclose(a.v, v, rtol=1e-12, atol=1e-14 * scale)


# ------------------------------------------------------------------ transport
def test_cfl_substep_moves_at_most_C_h():
    rng = np.random.default_rng(4)
    Y, th = _fibres(rng, 4000)
    Z = _cluster(rng, 400, (0.0, 0.0), 0.25)  # dense: fast flow
    p = P.replace(d0_sph=5.0)
    Zn, dt = sph_substep(Z, Y, th, p, dt_max=1.0)
    assert dt < 1.0  # the CFL limit binds
    disp = np.hypot(*(Zn - Z).T)
    assert disp.max() <= p.cfl * p.h_sph * (1 + 1e-12)
    assert disp.max() == pytest.approx(p.cfl * p.h_sph, rel=1e-9)  # the fastest particle moves exactly C h
    # a whole transport over 1.0 t_ref takes several sub-steps, each bounded
    Zt, n = transport_signals(Z, Y, th, p, 1.0)
    assert n > 1
    d = Zt - Z
    d -= L * np.round(d / L)
    assert np.hypot(*d.T).max() <= n * p.cfl * p.h_sph * (1 + 1e-12)
    # the sub-step cap stops the transport with a warning
    with pytest.warns(RuntimeWarning, match="sph_max_substeps"):
        Zc, nc = transport_signals(Z, Y, th, p.replace(sph_max_substeps=2), 1.0)
    assert nc == 2


def test_no_fibres_no_motion():
    rng = np.random.default_rng(5)
    Z = np.concatenate([_cluster(rng, 200, (1.0, -1.0), 0.3), rng.uniform(-L / 2, L / 2, (100, 2))])
    Zt, n = transport_signals(Z, np.zeros((0, 2)), np.zeros(0), P, 0.05)
    np.testing.assert_array_equal(Zt, Z)
    assert n == 1
    Z0, n0 = transport_signals(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), P, 0.05)
    assert Z0.shape == (0, 2) and n0 == 0


def test_aligned_fibres_transport_along_them_only_and_spread():
    rng = np.random.default_rng(6)
    # a dense carpet of fibres at theta = 0: D = d0 N [[1, 0], [0, 0]]
    Y, th = _fibres(rng, 20000, theta=0.0)
    Z = _cluster(rng, 300, (0.0, 0.0), 0.3)
    Zt, n = transport_signals(Z, Y, th, P.replace(d0_sph=2.0), 0.5)
    np.testing.assert_array_equal(Zt[:, 1], Z[:, 1])
    assert np.abs(Zt[:, 0] - Z[:, 0]).max() > 1e-3
    assert Zt[:, 0].var() > 1.05 * Z[:, 0].var()  # the flux goes down the density gradient
    assert n >= 1


def test_neumann_transport_stays_inside_and_reflects():
    np.testing.assert_allclose(apply_boundary(np.array([[L / 2 + 0.1, 0.0], [-L / 2 - 0.2, 0.5]]), L, "neumann"),
                               [[L / 2 - 0.1, 0.0], [-L / 2 + 0.2, 0.5]], atol=1e-12)
    np.testing.assert_allclose(apply_boundary(np.array([[L / 2 + 0.1, L / 2 + 0.3]]), L, "periodic"),
                               [[-L / 2 + 0.1, -L / 2 + 0.3]], atol=1e-12)
    rng = np.random.default_rng(7)
    Y, th = _fibres(rng, 20000)
    Z = _cluster(rng, 300, (L / 2 - 0.2, 0.0), 0.15)
    Z = Z[Z[:, 0] > 0]  # all on the right side of the wall
    p = P.replace(sph_boundary_x="neumann", d0_sph=3.0)
    Zt, n = transport_signals(Z, Y, th, p, 0.5)
    assert np.all(Zt[:, 0] > 0)  # nobody crossed the wall to the other side
    assert np.all(np.abs(Zt) < L / 2)
    # in periodic mode some of them do cross the seam
    Zp, _ = transport_signals(Z, Y, th, P.replace(d0_sph=3.0), 0.5)
    assert np.any(Zp[:, 0] < 0)
