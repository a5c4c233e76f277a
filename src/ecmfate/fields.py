"""Agent densities on the periodic PIC grid and the insemination rates built from them.

Paper, Appendix "Biological Phenomena", "Computation of the agent density" and
model-notes sec. 7:

* the grid has n x n nodes (n = ``params.pic_n`` = 38) at x_i = -x_max + i dx,
  y_j = -x_max + j dx, i, j = 0..n-1, dx = dy = box/n (periodic: node n is node 0).
  Arrays are indexed ``grid[i, j]`` = value at node (x_i, y_j);
* an agent of weight c at (x, y) in the box [x1, x3] x [y1, y3] gives its four nodes
  (1 bottom-left, 2 bottom-right, 3 top-right, 4 top-left, trigonometric order)
  rho(x_k, y_k) += c omega_k(x, y) / (dx dy)^2 with the cloud-in-cell weights
  omega_1 = (x3 - x)(y3 - y), omega_2 = (x - x4)(y4 - y), omega_3 = (x - x1)(y - y1),
  omega_4 = (x2 - x)(y - y2): the area of the opposite sub-rectangle. The agent deposits
  c/(dx dy) in total, so rho is a number of agents per unit area;
* weights: rho: 1 per cell and 1/5 per fibre; rho_l: 1 per cell and N_{k,l}/5 per fibre
  (N_{k,l} its number of links); rho_R: 1 per signal particle (model-notes sec. 7 default);
* grad rho by centred periodic finite differences (rho_{i+1} - rho_{i-1}) / (2 dx)
  (the paper's one-sided formulas at the wound boundary are for a non-periodic grid;
  model-notes sec. 7);
* values at arbitrary points by periodic bilinear interpolation of the nodal values.

Rates (per unit area per t_ref), with psi(z) = (1 + tanh z)/2 and
g(rho, grad rho) = |grad rho| / (rho + rho0):

* nu_a(X) = nu_a* psi((1 - 2 rho_l/rho_s)/h_s) psi((1 - 2 rho_R/rho_s)/h_s) psi((2 rho/rho_s - 1)/h_s)
* nu_f(X) = nu_f* psi((L_c0 g - 1)/h_s) psi((1 - rho/rho_s)/h_s)
* nu_R(X) = nu_R* psi((L_c0 g - 1)/h_s) psi((1 - rho/rho_s)/h_s)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .params import Params
from .state import Tissue

__all__ = [
    "psi", "inverse_gradient_length", "pic_deposit", "pic_deposit_reference", "grid_gradient",
    "interpolate", "interpolate_reference", "Fields", "compute_fields", "FieldValues",
    "nu_a_values", "nu_f_values", "nu_R_values", "nu_a", "nu_f", "nu_R", "edge_rate", "edge_rate_reference",
    "nu_a_factors", "gaussian_smooth", "gaussian_smooth_reference", "cell_fields",
]


# ------------------------------------------------------------------ scalar functions
def psi(z):
    """Smoothing function psi(z) = (1 + tanh z) / 2 (paper, "Fiber insemination").

    Evaluated as the identical logistic 1 / (1 + exp(-2 z)), written with e = exp(-2 |z|) <= 1 as
    1 / (1 + e) for z >= 0 and e / (1 + e) for z < 0: no overflow, and full relative precision in
    the lower tail where 1 + tanh z cancels (the same values as ``scipy.special.expit(2 z)`` to a
    few ulp, without importing scipy.special, which costs each job ~0.4 s)."""
    z = np.asarray(z, float)
    e = np.exp(-2.0 * np.abs(z))
    return np.where(z >= 0.0, 1.0 / (1.0 + e), e / (1.0 + e))


def inverse_gradient_length(rho, grad_norm, rho0):
    """Inverse gradient length g(rho, grad rho) = |grad rho| / (rho + rho0) (paper's g)."""
    return np.asarray(grad_norm, float) / (np.asarray(rho, float) + rho0)


# ------------------------------------------------------------------ PIC deposit
@njit(cache=True)
def _deposit(points, weights, L, n, out):
    half = 0.5 * L
    dx = L / n
    inv_area2 = 1.0 / (dx * dx * dx * dx)
    for p in range(points.shape[0]):
        fx = (points[p, 0] + half) / dx
        fy = (points[p, 1] + half) / dx
        i0 = int(np.floor(fx))
        j0 = int(np.floor(fy))
        ax = (fx - i0) * dx  # x - x1
        ay = (fy - j0) * dx  # y - y1
        bx = dx - ax  # x3 - x
        by = dx - ay  # y3 - y
        i0 = i0 % n
        j0 = j0 % n
        i1 = (i0 + 1) % n
        j1 = (j0 + 1) % n
        c = weights[p] * inv_area2
        out[i0, j0] += c * bx * by  # node 1, omega_1 = (x3 - x)(y3 - y)
        out[i1, j0] += c * ax * by  # node 2, omega_2 = (x - x4)(y4 - y)
        out[i1, j1] += c * ax * ay  # node 3, omega_3 = (x - x1)(y - y1)
        out[i0, j1] += c * bx * ay  # node 4, omega_4 = (x2 - x)(y - y2)


def _as_points(points):
    return np.ascontiguousarray(points, np.float64).reshape(-1, 2)


def _as_weights(weights, npts):
    w = np.asarray(weights, np.float64)
    if w.ndim == 0:
        w = np.full(npts, float(w))
    w = np.ascontiguousarray(w).reshape(-1)
    if len(w) != npts:
        raise ValueError(f"{len(w)} weights for {npts} points")
    return w


def pic_deposit(points, weights, box_length: float, n: int) -> np.ndarray:
    """Cloud-in-cell density on the periodic n x n grid (numba kernel).

    rho(x_k, y_k) = sum_i c_i omega_k(x_i, y_i) / (dx dy)^2 over the agents i of the four
    boxes around node k, omega_k the area of the sub-rectangle opposite node k. The sum
    over the grid times dx dy equals sum_i c_i. ``weights`` is an array or a scalar.
    Points outside [-L/2, L/2) are folded in periodically."""
    P = _as_points(points)
    w = _as_weights(weights, len(P))
    out = np.zeros((int(n), int(n)))
    if len(P):
        _deposit(P, w, float(box_length), int(n), out)
    return out


def pic_deposit_reference(points, weights, box_length: float, n: int) -> np.ndarray:
    """Slow NumPy twin of :func:`pic_deposit` (``np.add.at`` on the 4 corner nodes)."""
    P = _as_points(points)
    w = _as_weights(weights, len(P))
    L = float(box_length)
    dx = L / n
    out = np.zeros((n, n))
    f = (P + 0.5 * L) / dx
    ij = np.floor(f).astype(np.int64)
    a = (f - ij) * dx
    b = dx - a
    i0, j0 = ij[:, 0] % n, ij[:, 1] % n
    i1, j1 = (i0 + 1) % n, (j0 + 1) % n
    c = w / dx**4
    np.add.at(out, (i0, j0), c * b[:, 0] * b[:, 1])
    np.add.at(out, (i1, j0), c * a[:, 0] * b[:, 1])
    np.add.at(out, (i1, j1), c * a[:, 0] * a[:, 1])
    np.add.at(out, (i0, j1), c * b[:, 0] * a[:, 1])
    return out


# ------------------------------------------------------------------ gradient
def grid_gradient(grid: np.ndarray, box_length: float):
    """Centred periodic finite differences: (d rho/dx)_i = (rho_{i+1} - rho_{i-1}) / (2 dx),
    same in y. Returns (grad_x, grad_y), both (n, n)."""
    grid = np.asarray(grid, float)
    dx = box_length / grid.shape[0]
    gx = (np.roll(grid, -1, axis=0) - np.roll(grid, 1, axis=0)) / (2.0 * dx)
    gy = (np.roll(grid, -1, axis=1) - np.roll(grid, 1, axis=1)) / (2.0 * dx)
    return gx, gy


# ------------------------------------------------------------------ interpolation
@njit(cache=True)
def _bilinear(x, y, half, dx, n):
    """The 4 periodic nodes around (x, y) and their bilinear weights:
    (i0, j0, i1, j1, w00, w10, w11, w01)."""
    fx = (x + half) / dx
    fy = (y + half) / dx
    i0 = int(np.floor(fx))
    j0 = int(np.floor(fy))
    ax = fx - i0
    ay = fy - j0
    i0 = i0 % n
    j0 = j0 % n
    return (i0, j0, (i0 + 1) % n, (j0 + 1) % n,
            (1.0 - ax) * (1.0 - ay), ax * (1.0 - ay), ax * ay, (1.0 - ax) * ay)


@njit(cache=True)
def _interp(grids, points, L, out):
    n = grids.shape[1]
    half = 0.5 * L
    dx = L / n
    for p in range(points.shape[0]):
        i0, j0, i1, j1, w00, w10, w11, w01 = _bilinear(points[p, 0], points[p, 1], half, dx, n)
        for g in range(grids.shape[0]):
            out[p, g] = (w00 * grids[g, i0, j0] + w10 * grids[g, i1, j0]
                         + w11 * grids[g, i1, j1] + w01 * grids[g, i0, j1])


def interpolate(grid: np.ndarray, points, box_length: float) -> np.ndarray:
    """Periodic bilinear interpolation of nodal values at points (numba kernel).

    ``grid`` is (n, n) -> result (N,), or a stack (k, n, n) -> result (N, k). Exact at the
    nodes and for fields bilinear inside a box."""
    G = np.ascontiguousarray(grid, np.float64)
    single = G.ndim == 2
    if single:
        G = G[None]
    P = _as_points(points)
    out = np.empty((len(P), G.shape[0]))
    if len(P):
        _interp(G, P, float(box_length), out)
    return out[:, 0] if single else out


def interpolate_reference(grid: np.ndarray, points, box_length: float) -> np.ndarray:
    """Slow NumPy twin of :func:`interpolate` (one grid at a time)."""
    G = np.asarray(grid, float)
    if G.ndim == 3:
        return np.stack([interpolate_reference(g, points, box_length) for g in G], axis=1)
    P = _as_points(points)
    n = G.shape[0]
    dx = box_length / n
    f = (P + 0.5 * box_length) / dx
    ij = np.floor(f).astype(np.int64)
    a = f - ij
    i0, j0 = ij[:, 0] % n, ij[:, 1] % n
    i1, j1 = (i0 + 1) % n, (j0 + 1) % n
    return ((1 - a[:, 0]) * (1 - a[:, 1]) * G[i0, j0] + a[:, 0] * (1 - a[:, 1]) * G[i1, j0]
            + a[:, 0] * a[:, 1] * G[i1, j1] + (1 - a[:, 0]) * a[:, 1] * G[i0, j1])


# ------------------------------------------------------------------ fields
@dataclass(frozen=True)
class FieldValues:
    """Field values at a set of points (all arrays of length N)."""

    rho: np.ndarray
    rho_l: np.ndarray
    rho_R: np.ndarray
    grad_x: np.ndarray
    grad_y: np.ndarray

    @property
    def grad_norm(self) -> np.ndarray:
        return np.hypot(self.grad_x, self.grad_y)


@dataclass(frozen=True)
class Fields:
    """PIC densities (n, n) on the periodic grid, ``grid[i, j]`` at (-x_max + i dx, -x_max + j dx).

    rho: agent density (cells 1, fibres 1/5); rho_l: link-biased density (cells 1,
    fibres N_{k,l}/5); rho_R: signal density (1 per particle); grad_x, grad_y: centred
    differences of rho."""

    rho: np.ndarray
    rho_l: np.ndarray
    rho_R: np.ndarray
    grad_x: np.ndarray
    grad_y: np.ndarray
    box_length: float

    @property
    def n(self) -> int:
        return self.rho.shape[0]

    @property
    def spacing(self) -> float:
        return self.box_length / self.n

    def node_coordinates(self) -> np.ndarray:
        """1D coordinates -x_max + i dx of the nodes (same in x and y)."""
        return -0.5 * self.box_length + self.spacing * np.arange(self.n)

    def at(self, points) -> FieldValues:
        """Bilinear interpolation of the five fields at points (N, 2)."""
        v = interpolate(np.stack([self.rho, self.rho_l, self.rho_R, self.grad_x, self.grad_y]),
                        points, self.box_length)
        return FieldValues(v[:, 0], v[:, 1], v[:, 2], v[:, 3], v[:, 4])

    @classmethod
    def constant(cls, n: int, box_length: float, rho=0.0, rho_l=0.0, rho_R=0.0, grad_x=0.0, grad_y=0.0):
        """Spatially uniform fields (for tests and controlled experiments)."""
        f = lambda v: np.full((n, n), float(v))  # noqa: E731
        return cls(f(rho), f(rho_l), f(rho_R), f(grad_x), f(grad_y), float(box_length))


def compute_fields(tissue: Tissue, params: Params) -> Fields:
    """PIC densities rho, rho_l, rho_R and grad rho of the current tissue (model-notes sec. 7)."""
    n, L = params.pic_n, tissue.box_length
    nc, nf = tissue.n_cells, tissue.n_fibers
    P = np.concatenate([tissue.X, tissue.Y]) if nf else tissue.X
    w_rho = np.concatenate([np.ones(nc), np.full(nf, 0.2)])
    w_l = np.concatenate([np.ones(nc), tissue.links_per_fiber().astype(float) / 5.0])
    rho = pic_deposit(P, w_rho, L, n)
    rho_l = pic_deposit(P, w_l, L, n)
    rho_R = pic_deposit(tissue.Z, 1.0, L, n)
    gx, gy = grid_gradient(rho, L)
    return Fields(rho, rho_l, rho_R, gx, gy, L)


# ------------------------------------------------------------------ rates
def nu_a_factors(rho, rho_l, rho_R, params: Params):
    """The three gating factors of nu_a(X): (psi((1 - 2 rho_l/rho_s)/h_s), psi((1 - 2 rho_R/rho_s)/h_s),
    psi((2 rho/rho_s - 1)/h_s)), i.e. (not too many links, no injury signal, enough agents)."""
    rs, hs = params.rho_s, params.h_s
    return (psi((1.0 - 2.0 * np.asarray(rho_l) / rs) / hs), psi((1.0 - 2.0 * np.asarray(rho_R) / rs) / hs),
            psi((2.0 * np.asarray(rho) / rs - 1.0) / hs))


def nu_a_values(rho, rho_l, rho_R, params: Params) -> np.ndarray:
    """nu_a = nu_a* psi((1 - 2 rho_l/rho_s)/h_s) psi((1 - 2 rho_R/rho_s)/h_s) psi((2 rho/rho_s - 1)/h_s)."""
    f_l, f_R, f_rho = nu_a_factors(rho, rho_l, rho_R, params)
    return params.nu_a * f_l * f_R * f_rho


def gaussian_smooth(grid: np.ndarray, length: float, box_length: float) -> np.ndarray:
    """Periodic Gaussian smoothing exp(-|x|^2 / (2 l^2)) / (2 pi l^2) of a nodal field (by FFT);
    keeps the integral (sum times dx dy). ``length`` 0 returns the grid unchanged."""
    grid = np.asarray(grid, float)
    if length <= 0:
        return grid
    n = grid.shape[0]
    k = 2.0 * np.pi * np.fft.fftfreq(n, d=box_length / n)
    kernel = np.exp(-0.5 * length**2 * (k[:, None] ** 2 + k[None, :] ** 2))
    return np.fft.ifft2(np.fft.fft2(grid) * kernel).real


def gaussian_smooth_reference(grid: np.ndarray, length: float, box_length: float) -> np.ndarray:
    """Slow twin of :func:`gaussian_smooth`: direct periodic convolution with the sampled Gaussian
    (summed over the nearest periodic images), normalised to keep the integral; equal to the FFT
    version to ~1e-6 once the Gaussian is resolved (length >~ 1.5 grid spacings)."""
    grid = np.asarray(grid, float)
    if length <= 0:
        return grid
    n = grid.shape[0]
    dx = box_length / n
    d = np.arange(n) * dx
    d = np.minimum(d, box_length - d)  # periodic distance of node offsets
    w1 = sum(np.exp(-0.5 * ((d + m * box_length) / length) ** 2) for m in (-2, -1, 0, 1, 2))
    w1 = w1 / w1.sum()
    out = np.zeros_like(grid)
    for a in range(n):
        for b in range(n):
            out += grid[a, b] * np.outer(np.roll(w1, a), np.roll(w1, b))
    return out


def cell_fields(fields: Fields, params: Params) -> Fields:
    """The fields nu_a(X) reads: the PIC fields, or with ``density_smoothing_length`` > 0 their
    Gaussian smoothing over that length (gradient recomputed). nu_f and nu_R always read the PIC fields."""
    ls = params.density_smoothing_length
    if ls <= 0:
        return fields
    L = fields.box_length
    rho = gaussian_smooth(fields.rho, ls, L)
    gx, gy = grid_gradient(rho, L)
    return Fields(rho, gaussian_smooth(fields.rho_l, ls, L), gaussian_smooth(fields.rho_R, ls, L), gx, gy, L)


def _edge_factor(rho, grad_norm, params: Params):
    """psi((L_c0 g(rho, grad rho) - 1)/h_s) psi((1 - rho/rho_s)/h_s), shared by nu_f and nu_R."""
    g = inverse_gradient_length(rho, grad_norm, params.rho0)
    return psi((params.L_c0 * g - 1.0) / params.h_s) * psi((1.0 - np.asarray(rho) / params.rho_s) / params.h_s)


def nu_f_values(rho, grad_norm, params: Params) -> np.ndarray:
    """nu_f = nu_f* psi((L_c0 g - 1)/h_s) psi((1 - rho/rho_s)/h_s), g = |grad rho|/(rho + rho0)."""
    return params.nu_f * _edge_factor(rho, grad_norm, params)


def nu_R_values(rho, grad_norm, params: Params) -> np.ndarray:
    """nu_R = nu_R* psi((L_c0 g - 1)/h_s) psi((1 - rho/rho_s)/h_s)."""
    return params.nu_R * _edge_factor(rho, grad_norm, params)


def nu_a(fields: Fields, X, params: Params) -> np.ndarray:
    """Cell insemination rate nu_a(X) at points X (N, 2) (from :func:`cell_fields` of ``fields``)."""
    v = cell_fields(fields, params).at(X)
    return nu_a_values(v.rho, v.rho_l, v.rho_R, params)


@njit(cache=True)
def _edge_rate_kernel(rho, gx, gy, points, L, nu_star, rho0, L_c0, h_s, rho_s, out):
    """Fused bilinear interpolation of rho and grad rho at each point and the edge rate
    nu* psi((L_c0 g - 1)/h_s) psi((1 - rho/rho_s)/h_s), psi(z) = 1/(1 + exp(-2 z))."""
    n = rho.shape[0]
    half = 0.5 * L
    dx = L / n
    for p in range(points.shape[0]):
        i0, j0, i1, j1, w00, w10, w11, w01 = _bilinear(points[p, 0], points[p, 1], half, dx, n)
        r = w00 * rho[i0, j0] + w10 * rho[i1, j0] + w11 * rho[i1, j1] + w01 * rho[i0, j1]
        vx = w00 * gx[i0, j0] + w10 * gx[i1, j0] + w11 * gx[i1, j1] + w01 * gx[i0, j1]
        vy = w00 * gy[i0, j0] + w10 * gy[i1, j0] + w11 * gy[i1, j1] + w01 * gy[i0, j1]
        g = np.sqrt(vx * vx + vy * vy) / (r + rho0)
        z1 = (L_c0 * g - 1.0) / h_s
        z2 = (1.0 - r / rho_s) / h_s
        out[p] = nu_star / ((1.0 + np.exp(-2.0 * z1)) * (1.0 + np.exp(-2.0 * z2)))


def edge_rate(fields: Fields, X, nu_star: float, params: Params) -> np.ndarray:
    """nu* psi((L_c0 g(rho, grad rho) - 1)/h_s) psi((1 - rho/rho_s)/h_s) at points X (N, 2): the
    law shared by nu_f and nu_R (paper, "Fiber insemination"), as one fused numba kernel (the
    signals' refined sampling evaluates it at ~10^4 points per step). Twin: :func:`edge_rate_reference`."""
    P = _as_points(X)
    out = np.empty(len(P))
    if len(P):
        _edge_rate_kernel(np.ascontiguousarray(fields.rho), np.ascontiguousarray(fields.grad_x),
                          np.ascontiguousarray(fields.grad_y), P, float(fields.box_length), float(nu_star),
                          float(params.rho0), float(params.L_c0), float(params.h_s), float(params.rho_s), out)
    return out


def edge_rate_reference(fields: Fields, X, nu_star: float, params: Params) -> np.ndarray:
    """Slow twin of :func:`edge_rate`: :meth:`Fields.at` then :func:`_edge_factor`."""
    v = fields.at(X)
    return nu_star * _edge_factor(v.rho, v.grad_norm, params)


def nu_f(fields: Fields, X, params: Params) -> np.ndarray:
    """Fibre (diamond) insemination rate nu_f(X) at points X (N, 2)."""
    return edge_rate(fields, X, params.nu_f, params)


def nu_R(fields: Fields, X, params: Params) -> np.ndarray:
    """Signal insemination rate nu_R(X) at points X (N, 2)."""
    return edge_rate(fields, X, params.nu_R, params)
