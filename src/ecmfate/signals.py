"""Transport of the injury-signalling particles by SPH (paper, Appendix "Injury signaling
chemicals"; model-notes sec. 8.5).

Continuum model: d_t rho_R = div(rho_R D(X) grad rho_R / (rho_R + rho_R*)), discretised by
particles Z_j of mass m_j moving with

    dZ_j/dt = - D_j grad rho_R(Z_j) / (rho_j + rho_R*),

* poly6 kernel in 2D: W(X, h) = 4/(pi h^8) (h^2 - |X|^2)^3 for |X| <= h, 0 otherwise;
  grad W(X, h) = -24/(pi h^8) (h^2 - |X|^2)^2 X;
* rho_j = sum_k m_k W(Z_j - Z_k, h) (k = j included), grad rho_R(Z_j) = sum_k m_k grad W(Z_j - Z_k, h);
* D(X) = d0_sph sum_{f : |Y_f - X| <= D_radius} omega_f (x) omega_f (fibres frozen during transport);
* explicit Euler, Z^{n+1} = Z^n + dt^n v^n with the CFL sub-step
  dt^n = min(remaining, C h / max_j |v_j^n|), so no particle moves more than C h per sub-step;
  sub-steps fill one mechanical time step.

Boundary (``params.sph_boundary_x``):

* ``"periodic"`` (default): periodic in x and y, like the mechanics. The tissue is periodic and
  x = +-x_max lies in intact tissue, so a wall there would be an artificial interface;
* ``"neumann"``: the paper's choice, zero flux at x = +-x_max and periodic in y. Pairs are not
  wrapped in x; particles within h of a wall get mirror ghosts (x -> +-2 x_max - x) in the
  density and gradient sums, so d rho_R/dx = 0 at the wall; a particle crossing a wall is
  reflected. D(X) still uses the periodic fibre network (D is a property of the tissue).

Every numba kernel has a NumPy all-pairs twin (``*_reference``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from numba import njit

from .neighbours import cross_pairs_within, pairs_within
from .params import Params
from .state import wrap_positions

__all__ = [
    "poly6_W", "poly6_gradW", "sph_density", "sph_density_reference", "diffusion_tensors",
    "diffusion_tensors_reference", "SignalFlow", "signal_velocities", "signal_velocities_reference",
    "sph_substep", "transport_signals", "apply_boundary",
]


# ------------------------------------------------------------------ kernel
def poly6_W(d, h: float) -> np.ndarray:
    """W(X, h) = 4/(pi h^8) (h^2 - |X|^2)^3 if |X| <= h else 0, for X = d (..., 2)."""
    d = np.asarray(d, float)
    r2 = (d**2).sum(-1)
    q = np.clip(h * h - r2, 0.0, None)
    return 4.0 / (math.pi * h**8) * q**3


def poly6_gradW(d, h: float) -> np.ndarray:
    """grad W(X, h) = -24/(pi h^8) (h^2 - |X|^2)^2 X if |X| <= h else 0, for X = d (..., 2)."""
    d = np.asarray(d, float)
    r2 = (d**2).sum(-1)
    q = np.clip(h * h - r2, 0.0, None)
    return (-24.0 / (math.pi * h**8) * q**2)[..., None] * d


# ------------------------------------------------------------------ numba kernels
@njit(cache=True)
def _mi(d, L):
    return d - L * np.floor(d / L + 0.5)


@njit(cache=True)
def _sph_pairs(Z, L, periodic_x, pairs, h, m, rho, grad):
    """Accumulate pair terms of rho_j and grad rho_R(Z_j) over the pairs (i < j)."""
    h2 = h * h
    c6 = 4.0 / (math.pi * h**8)
    c24 = 24.0 / (math.pi * h**8)
    for p in range(pairs.shape[0]):
        i = pairs[p, 0]
        j = pairs[p, 1]
        dx = Z[i, 0] - Z[j, 0]
        if periodic_x:
            dx = _mi(dx, L)
        dy = _mi(Z[i, 1] - Z[j, 1], L)
        r2 = dx * dx + dy * dy
        if r2 >= h2:
            continue
        q = h2 - r2
        w = m * c6 * q * q * q
        gw = -m * c24 * q * q
        rho[i] += w
        rho[j] += w
        grad[i, 0] += gw * dx
        grad[i, 1] += gw * dy
        grad[j, 0] -= gw * dx
        grad[j, 1] -= gw * dy


@njit(cache=True)
def _sph_ghosts(Z, G, L, pairs, h, m, rho, grad):
    """Terms of the mirror ghosts G (unwrapped x) on the real particles Z (x not wrapped)."""
    h2 = h * h
    c6 = 4.0 / (math.pi * h**8)
    c24 = 24.0 / (math.pi * h**8)
    for p in range(pairs.shape[0]):
        i = pairs[p, 0]
        g = pairs[p, 1]
        dx = Z[i, 0] - G[g, 0]
        dy = _mi(Z[i, 1] - G[g, 1], L)
        r2 = dx * dx + dy * dy
        if r2 >= h2:
            continue
        q = h2 - r2
        rho[i] += m * c6 * q * q * q
        gw = -m * c24 * q * q
        grad[i, 0] += gw * dx
        grad[i, 1] += gw * dy


@njit(cache=True)
def _diffusion(theta, pairs, d0, D):
    for p in range(pairs.shape[0]):
        j = pairs[p, 0]
        f = pairs[p, 1]
        c = math.cos(theta[f])
        s = math.sin(theta[f])
        D[j, 0, 0] += d0 * c * c
        D[j, 0, 1] += d0 * c * s
        D[j, 1, 0] += d0 * c * s
        D[j, 1, 1] += d0 * s * s


@njit(cache=True)
def _velocity(D, grad, rho, rho_star, v):
    for j in range(v.shape[0]):
        a = 1.0 / (rho[j] + rho_star)
        v[j, 0] = -(D[j, 0, 0] * grad[j, 0] + D[j, 0, 1] * grad[j, 1]) * a
        v[j, 1] = -(D[j, 1, 0] * grad[j, 0] + D[j, 1, 1] * grad[j, 1]) * a


# ------------------------------------------------------------------ SPH sums
def _ghosts(Z, L, h):
    """Mirror images (unwrapped x) of the particles within h of x = +-L/2; (G, source index)."""
    half = 0.5 * L
    right = Z[:, 0] > half - h
    left = Z[:, 0] < -half + h
    G = np.concatenate([np.stack([L - Z[right, 0], Z[right, 1]], 1),
                        np.stack([-L - Z[left, 0], Z[left, 1]], 1)])
    return G, np.concatenate([np.nonzero(right)[0], np.nonzero(left)[0]])


def sph_density(Z, L: float, h: float, m: float = 1.0, periodic_x: bool = True):
    """SPH density rho_j = sum_k m W(Z_j - Z_k, h) (k = j included) and gradient
    grad rho_R(Z_j) = sum_k m grad W(Z_j - Z_k, h), with cell lists (numba).
    Positions must lie in [-L/2, L/2)^2 (see :func:`apply_boundary`).

    ``periodic_x=False``: no wrapping in x, plus mirror ghosts at x = +-L/2 (Neumann)."""
    Z = np.ascontiguousarray(Z, np.float64).reshape(-1, 2)
    n = len(Z)
    rho = np.full(n, m * 4.0 / (math.pi * h * h))  # self term m W(0, h)
    grad = np.zeros((n, 2))
    if n == 0:
        return rho, grad
    pairs = pairs_within(Z, L, h)
    _sph_pairs(Z, float(L), bool(periodic_x), pairs, float(h), float(m), rho, grad)
    if not periodic_x:
        G, _ = _ghosts(Z, L, h)
        if len(G):
            gp = cross_pairs_within(Z, wrap_positions(G, L), L, h)
            _sph_ghosts(Z, G, float(L), gp, float(h), float(m), rho, grad)
    return rho, grad


def sph_density_reference(Z, L: float, h: float, m: float = 1.0, periodic_x: bool = True):
    """All-pairs NumPy twin of :func:`sph_density`."""
    Z = np.asarray(Z, float).reshape(-1, 2)
    src = Z
    if not periodic_x:
        G, _ = _ghosts(Z, L, h)
        src = np.concatenate([Z, G])
    d = Z[:, None, :] - src[None, :, :]
    if periodic_x:
        d = d - L * np.round(d / L)
    else:
        d[..., 1] -= L * np.round(d[..., 1] / L)
    rho = m * poly6_W(d, h).sum(1)
    grad = m * poly6_gradW(d, h).sum(1)
    return rho, grad


def diffusion_tensors(Z, Y, theta, L: float, radius: float, d0: float) -> np.ndarray:
    """D(Z_j) = d0 sum_{f : |Y_f - Z_j| <= radius} omega_f (x) omega_f, (N, 2, 2) (numba)."""
    Z = np.ascontiguousarray(Z, np.float64).reshape(-1, 2)
    D = np.zeros((len(Z), 2, 2))
    if len(Z) == 0 or len(Y) == 0:
        return D
    pairs = cross_pairs_within(wrap_positions(Z, L), wrap_positions(np.asarray(Y, float).reshape(-1, 2), L), L,
                               radius)
    _diffusion(np.ascontiguousarray(theta, np.float64), pairs, float(d0), D)
    return D


def diffusion_tensors_reference(Z, Y, theta, L: float, radius: float, d0: float) -> np.ndarray:
    """All-pairs NumPy twin of :func:`diffusion_tensors`."""
    Z = np.asarray(Z, float).reshape(-1, 2)
    Y = np.asarray(Y, float).reshape(-1, 2)
    d = Y[None, :, :] - Z[:, None, :]
    d -= L * np.round(d / L)
    near = ((d**2).sum(2) <= radius**2).astype(float)
    w = np.stack([np.cos(theta), np.sin(theta)], 1)
    P = w[:, :, None] * w[:, None, :]
    return d0 * np.einsum("jf,fab->jab", near, P)


# ------------------------------------------------------------------ velocities
@dataclass(frozen=True)
class SignalFlow:
    """SPH quantities of one sub-step: velocity v (N, 2), density rho (N,), gradient grad (N, 2), D (N, 2, 2)."""

    v: np.ndarray
    rho: np.ndarray
    grad: np.ndarray
    D: np.ndarray


def signal_velocities(Z, Y, theta, params: Params, box_length: float | None = None) -> SignalFlow:
    """v_j = - D_j grad rho_R(Z_j) / (rho_j + rho_R*) (numba kernels, cell lists)."""
    L = params.box_length if box_length is None else float(box_length)
    periodic_x = params.sph_boundary_x == "periodic"
    rho, grad = sph_density(Z, L, params.h_sph, params.m_sph, periodic_x)
    D = diffusion_tensors(Z, Y, theta, L, params.D_radius, params.d0_sph)
    v = np.zeros_like(grad)
    if len(v):
        _velocity(D, grad, rho, float(params.rho_R_star), v)
    return SignalFlow(v, rho, grad, D)


def signal_velocities_reference(Z, Y, theta, params: Params, box_length: float | None = None) -> SignalFlow:
    """All-pairs NumPy twin of :func:`signal_velocities`."""
    L = params.box_length if box_length is None else float(box_length)
    periodic_x = params.sph_boundary_x == "periodic"
    rho, grad = sph_density_reference(Z, L, params.h_sph, params.m_sph, periodic_x)
    D = diffusion_tensors_reference(Z, Y, theta, L, params.D_radius, params.d0_sph)
    v = -np.einsum("jab,jb->ja", D, grad) / (rho + params.rho_R_star)[:, None]
    return SignalFlow(v, rho, grad, D)


# ------------------------------------------------------------------ time stepping
def apply_boundary(Z, L: float, boundary_x: str = "periodic") -> np.ndarray:
    """Wrap positions into [-L/2, L/2)^2; with ``"neumann"`` reflect x at +-L/2 first
    (a sub-step moves a particle by at most C h < L/2, so one reflection suffices)."""
    Z = np.array(Z, float).reshape(-1, 2)
    if boundary_x == "neumann":
        half = 0.5 * L
        x = Z[:, 0]
        x = np.where(x > half, L - x, x)
        x = np.where(x < -half, -L - x, x)
        Z[:, 0] = np.minimum(x, np.nextafter(half, -np.inf))
    # wrap only what is outside, so that positions inside are kept bit for bit
    out = (Z < -0.5 * L) | (Z >= 0.5 * L)
    if out.any():
        rows = out.any(1)
        Z[rows] = wrap_positions(Z[rows], L)
    return Z


def sph_substep(Z, Y, theta, params: Params, dt_max: float, box_length: float | None = None):
    """One explicit Euler sub-step Z + dt v with dt = min(dt_max, C h / max_j |v_j|).

    Returns (Z_new, dt). No particle moves by more than C h."""
    L = params.box_length if box_length is None else float(box_length)
    Z = np.ascontiguousarray(Z, np.float64).reshape(-1, 2)
    if len(Z) == 0:
        return Z.copy(), float(dt_max)
    flow = signal_velocities(Z, Y, theta, params, L)
    vmax = float(np.sqrt((flow.v**2).sum(1)).max())
    dt = float(dt_max)
    if vmax > 0.0:
        dt = min(dt, params.cfl * params.h_sph / vmax)
    return apply_boundary(Z + dt * flow.v, L, params.sph_boundary_x), dt


def transport_signals(Z, Y, theta, params: Params, duration: float, box_length: float | None = None):
    """Move the signal particles for ``duration`` (one mechanical dt) with CFL sub-steps.

    Fibres (Y, theta) are frozen during the transport. Returns (Z_new, n_substeps); with no
    particle the result is (Z, 0), with zero velocities one full-length sub-step is taken.
    At most ``params.sph_max_substeps`` sub-steps (then a RuntimeWarning, rest dropped)."""
    L = params.box_length if box_length is None else float(box_length)
    Z = np.ascontiguousarray(Z, np.float64).reshape(-1, 2).copy()
    if len(Z) == 0 or duration <= 0:
        return Z, 0
    Z = apply_boundary(Z, L, params.sph_boundary_x)
    remaining = float(duration)
    n = 0
    while remaining > 0.0:
        if n >= params.sph_max_substeps:
            warnings.warn(f"SPH transport stopped after {n} sub-steps with {remaining:.3g} of {duration:.3g} "
                          "left (sph_max_substeps)", RuntimeWarning, stacklevel=2)
            break
        Z, dt = sph_substep(Z, Y, theta, params, remaining, box_length)
        n += 1
        if dt >= remaining:
            break
        remaining -= dt
    return Z, n
