"""Biological events of one time step (paper, Appendix "Biological Phenomena" and sec. 2;
model-notes sec. 6, 8, 9.2).

Every function takes the tissue, modifies it **in place** and returns it first, followed by
event counts; random functions take an explicit ``numpy.random.Generator``. The random
stream consumed by each call has a fixed layout given the state (documented per function),
so a run is reproducible from its seed.

Per step, the protocol calls (model-notes sec. 5): fields -> :func:`inseminate_cells` ->
:func:`inseminate_fibers` -> :func:`inseminate_signals`, :func:`kill_signals` ->
:func:`grow_cells` -> :func:`update_links`. :func:`injure` is the cut.

Poisson discretisation (paper, "Fiber insemination"; model-notes sec. 8.1): draw N_Omega
uniform points X in Omega and create an agent at X with probability 1 - exp(-nu(X) S dt),
S = |Omega| / N_Omega (drawn by exact thinning, :func:`poisson_points`). Per-agent processes
(unlinking, linking, signal death) happen with probability 1 - exp(-nu dt).
"""

from __future__ import annotations

import math

import numpy as np

from .fields import Fields, nu_a, nu_f, nu_R
from .neighbours import cross_pairs_within, crossing_pairs, pairs_in, pairs_within, segment_intersections
from .params import Params
from .state import Tissue, minimal_image, wrap_angles, wrap_positions

__all__ = [
    "event_probability", "growth_increment", "refinement", "sample_points", "poisson_accept", "poisson_points",
    "update_links",
    "grow_cells",
    "inseminate_cells", "diamond", "diamonds", "inseminate_fibers", "inseminate_signals",
    "kill_signals", "injure", "in_injury_band",
]


# ------------------------------------------------------------------ Poisson helpers
def event_probability(rate, dt: float) -> np.ndarray:
    """P(at least one event in dt) = 1 - exp(-rate dt) for a Poisson process of frequency rate."""
    return -np.expm1(-np.asarray(rate, float) * dt)


def refinement(nu_star: float, params: Params) -> int:
    """Number k of sample points per PIC box for a process of maximal rate ``nu_star``.

    The paper draws N_Omega points per step and accepts each with probability
    1 - exp(-nu(X) S dt): at most one event per point and step, so the realised rate
    saturates when nu S dt is not small (nu_R* = 20, S = 0.9, dt = 0.05: 59 % per point,
    an effective rate of 13 instead of 20). Drawing k N_Omega points of area S/k keeps the
    paper's rule and makes every acceptance probability <= ``poisson_max_probability``;
    k = 1 whenever the paper's plain rule already satisfies it."""
    p_max = params.poisson_max_probability
    x = nu_star * params.sample_area * params.dt
    return max(1, int(math.ceil(x / p_max - 1e-12))) if p_max > 0 else 1


def sample_points(params: Params, rng: np.random.Generator, k: int = 1) -> np.ndarray:
    """k N_Omega points uniform in Omega = [-x_max, x_max)^2, shape (k N_Omega, 2)."""
    L = params.box_length
    return wrap_positions(rng.uniform(-0.5 * L, 0.5 * L, size=(k * params.N_omega, 2)), L)


def poisson_accept(rate, params: Params, rng: np.random.Generator, k: int = 1) -> np.ndarray:
    """Mask: True with probability 1 - exp(-nu(X) (S/k) dt) per sample point, S = params.sample_area
    (k sample points per PIC box, see :func:`refinement`).

    Draws exactly len(rate) uniforms."""
    rate = np.asarray(rate, float).reshape(-1)
    return rng.random(len(rate)) < event_probability(rate * (params.sample_area / k), params.dt)


def poisson_points(rate, nu_star: float, params: Params, rng: np.random.Generator, k: int = 1) -> np.ndarray:
    """The accepted points of the Poisson discretisation above (k N_Omega uniform points, each
    kept with probability p(X) = 1 - exp(-nu(X) (S/k) dt)), drawn by thinning: since
    nu(X) <= nu_star, p(X) <= p* = 1 - exp(-nu_star (S/k) dt), so draw the number of candidates
    M ~ Binomial(k N_Omega, p*), M uniform points, and keep each with probability p(X)/p*. The
    kept points have exactly the law of :func:`sample_points` + :func:`poisson_accept` (each of
    the k N_Omega points independently with p(X), in uniform random order), and ``rate`` (a
    callable X -> nu(X)) is evaluated at p* k N_Omega points only (~10 % of them).

    Random stream: one binomial, M x 2 positions, M uniforms. Returns (n, 2) points."""
    L = params.box_length
    p_bar = float(event_probability(nu_star * params.sample_area / k, params.dt))
    n = int(rng.binomial(k * params.N_omega, p_bar)) if p_bar > 0 else 0
    X = wrap_positions(rng.uniform(-0.5 * L, 0.5 * L, size=(n, 2)), L)
    u = rng.random(n)
    if n == 0:
        return X
    p = event_probability(np.asarray(rate(X), float).reshape(-1) * (params.sample_area / k), params.dt)
    if np.any(p > p_bar * (1.0 + 1e-12)):
        raise ValueError(f"a rate exceeds its bound nu* = {nu_star:g} (thinning needs nu(X) <= nu*)")
    return X[u * p_bar < p]


# ------------------------------------------------------------------ links
def update_links(tissue: Tissue, params: Params, rng: np.random.Generator):
    """Unlink and link fibre pairs (paper sec. 2 (iii); model-notes sec. 6).

    * every link breaks with probability 1 - exp(-nu_d dt);
    * every crossing unlinked pair (:func:`neighbours.crossing_pairs`) links with probability
      1 - exp(-nu_l dt), nu_l = chi_l/(1 - chi_l) nu_d, the link at the intersection
      (ell_km = s, ell_mk = t).

    With ``params.relink_same_step = False`` (default) "unlinked" means unlinked at the start
    of the step, so a pair makes at most one transition per step. Random stream: n_links
    uniforms, then one per crossing candidate pair. Returns (tissue, n_broken, n_formed)."""
    n_f = tissue.n_fibers
    p_d = float(event_probability(params.nu_d, params.dt))
    p_l = float(event_probability(params.nu_l, params.dt))
    old_pairs = tissue.pairs.copy()
    broken = rng.random(tissue.n_links) < p_d
    n_broken = int(broken.sum())
    tissue.remove_links(broken)
    if n_f < 2:
        return tissue, n_broken, 0
    cand, s, t = crossing_pairs(wrap_positions(tissue.Y, tissue.box_length), tissue.theta, params.L_f,
                                tissue.box_length)
    linked = tissue.pairs if params.relink_same_step else old_pairs
    free = ~pairs_in(cand, linked, n_f)
    cand, s, t = cand[free], s[free], t[free]
    formed = rng.random(len(cand)) < p_l
    if formed.any():
        tissue.add_links(cand[formed], np.stack([s[formed], t[formed]], 1))
    return tissue, n_broken, int(formed.sum())


# ------------------------------------------------------------------ growth
def growth_increment(eta, params: Params) -> np.ndarray:
    """Volume increment K (1 + eta rho_g) per step, K = K_g / (1 + rho_g/2) when
    ``params.growth_mean_normalised`` (mean increment K_g, mean growth time t_g), else K = K_g."""
    K = params.K_g / (1.0 + 0.5 * params.rho_g) if params.growth_mean_normalised else params.K_g
    return K * (1.0 + np.asarray(eta, float) * params.rho_g)


def grow_cells(tissue: Tissue, params: Params, rng: np.random.Generator):
    """R_i^3(t + dt) = R_i^3(t) + K_g (1 + eta rho_g), capped at R_max (paper, "Cell growth").

    eta = tissue.eta (drawn at birth) for ``growth_noise = "per_cell"``; redrawn U[0, 1] for
    every cell each step for ``"per_step"`` (then n_cells uniforms are drawn; none otherwise).
    Returns (tissue, n_growing): the number of cells below R_max before the step."""
    if tissue.n_cells == 0:
        return tissue, 0
    eta = tissue.eta if params.growth_noise == "per_cell" else rng.random(tissue.n_cells)
    growing = tissue.R < params.R_max
    R3 = tissue.R**3 + growth_increment(eta, params)
    tissue.R = np.where(growing, np.minimum(np.cbrt(R3), params.R_max), tissue.R)
    return tissue, int(growing.sum())


# ------------------------------------------------------------------ cells
def inseminate_cells(tissue: Tissue, fields: Fields, params: Params, rng: np.random.Generator):
    """New cells of radius R_new at the accepted points of the nu_a(X) Poisson process
    (paper, "Cell insemination"), eta ~ U[0, 1].

    With ``params.reject_inside_cells`` a point with |X - X_j| < R_j + R_new for an existing
    cell j is rejected (model-notes sec. 8.2), and of two new cells closer than 2 R_new the
    one with the larger sample index is rejected. Random stream: that of :func:`poisson_points`,
    then one eta per new cell. Returns (tissue, n_new)."""
    k = refinement(params.nu_a, params)
    X = poisson_points(lambda P: nu_a(fields, P, params), params.nu_a, params, rng, k)
    L = tissue.box_length
    if params.reject_inside_cells and len(X):
        ok = np.ones(len(X), bool)
        if tissue.n_cells:
            pr = cross_pairs_within(X, wrap_positions(tissue.X, L), L, float(tissue.R.max()) + params.R_new)
            if len(pr):
                d = minimal_image(tissue.X[pr[:, 1]] - X[pr[:, 0]], L)
                inside = np.hypot(d[:, 0], d[:, 1]) < tissue.R[pr[:, 1]] + params.R_new
                ok[pr[inside, 0]] = False
        pn = pairs_within(X, L, 2.0 * params.R_new)
        if len(pn):
            d = minimal_image(X[pn[:, 1]] - X[pn[:, 0]], L)
            close = np.hypot(d[:, 0], d[:, 1]) < 2.0 * params.R_new
            ok[pn[close, 1]] = False
        X = X[ok]
    eta = rng.random(len(X))
    if len(X):
        tissue.add_cells(X, np.full(len(X), params.R_new), eta)
    return tissue, len(X)


# ------------------------------------------------------------------ fibre diamonds
# side k joins V_k to V_{k+1}; internal links (k, m) at their common vertex
_DIAMOND_PAIRS = np.array([[0, 1], [1, 2], [2, 3], [0, 3]], np.int64)


def diamonds(centers, phis, params: Params):
    """Vectorised :func:`diamond` for n centres: Y (4n, 2), theta (4n,), pairs (4n, 2)
    indices into these 4n fibres, ell (4n, 2)."""
    C = np.asarray(centers, float).reshape(-1, 2)
    phi = np.asarray(phis, float).reshape(-1)
    s_r, alpha, L_f = params.diamond_side, params.diamond_half_angle, params.L_f
    if s_r > L_f:
        raise ValueError(f"diamond side {s_r} exceeds the fibre length {L_f}: the vertices would lie off the fibres")
    a, b = s_r * math.cos(alpha), s_r * math.sin(alpha)
    u = np.stack([np.cos(phi), np.sin(phi)], 1)
    v = np.stack([-np.sin(phi), np.cos(phi)], 1)
    V = np.stack([C + a * u, C + b * v, C - a * u, C - b * v], 1)  # (n, 4, 2) vertices V1..V4
    Vn = np.roll(V, -1, axis=1)  # V_{k+1}
    Y = 0.5 * (V + Vn)
    dvec = Vn - V
    ang = np.arctan2(dvec[..., 1], dvec[..., 0])
    theta, flipped = wrap_angles(ang.reshape(-1))
    sign = np.where(flipped, -1.0, 1.0).reshape(-1, 4)  # omega_k = sign * (V_{k+1} - V_k)/s_r
    # side k: V_{k+1} at ell = +s_r/2 along (V_{k+1} - V_k), V_k at -s_r/2
    half = 0.5 * s_r
    n = len(C)
    ell = np.empty((n, 4, 2))
    # link (0,1) at V2: end of side 0, start of side 1
    ell[:, 0] = np.stack([half * sign[:, 0], -half * sign[:, 1]], 1)
    # link (1,2) at V3
    ell[:, 1] = np.stack([half * sign[:, 1], -half * sign[:, 2]], 1)
    # link (2,3) at V4
    ell[:, 2] = np.stack([half * sign[:, 2], -half * sign[:, 3]], 1)
    # link (0,3) at V1: start of side 0, end of side 3
    ell[:, 3] = np.stack([-half * sign[:, 0], half * sign[:, 3]], 1)
    pairs = (_DIAMOND_PAIRS[None, :, :] + 4 * np.arange(n)[:, None, None]).reshape(-1, 2)
    return Y.reshape(-1, 2), theta, pairs, ell.reshape(-1, 2)


def diamond(center, phi: float, params: Params):
    """A linked rhombus of 4 fibre elements (model-notes sec. 8.4).

    Vertices V1 = X + a u, V2 = X + b v, V3 = X - a u, V4 = X - b v with u = omega(phi),
    v = omega_perp(phi), a = s_r cos alpha, b = s_r sin alpha (s_r = params.diamond_side,
    alpha = params.diamond_half_angle). Fibre k is the side V_k V_{k+1} extended to length L_f
    (centre its midpoint, theta its direction wrapped to [-pi/2, pi/2)). The 4 internal links
    sit at the vertices, ell = +-s_r/2, which is where the extended sides intersect.

    Returns (Y (4, 2), theta (4,), pairs (4, 2) local k < m, ell (4, 2)); Y is not wrapped."""
    return diamonds(np.asarray(center, float).reshape(1, 2), np.array([phi], float), params)


def inseminate_fibers(tissue: Tissue, fields: Fields, params: Params, rng: np.random.Generator):
    """Fibre diamonds at the accepted points of the nu_f(X) Poisson process (paper sec. 2 (i)).

    Each accepted point gets a diamond of major-axis angle phi ~ U[0, 2 pi); new fibres
    have is_new = True. The paper: "the insemination of a new fiber is modeled by the
    insemination of a group of 4 fiber elements organized in linked 'diamond' configurations
    [...] we suppose that newly inseminated fibers can link with their neighbors when they
    intersect with a fixed probability P_f, at the time they are created". Its four vertex
    crossings are linked

    * ``diamond_links = "always"``: all four, at birth (the first sentence read as a rule);
    * ``diamond_links = "P_f"``: each independently with probability P_f (the sides are new
      fibres that intersect each other, so the second sentence applies to them as to every
      other crossing; at P_f = 0 a diamond is four free elements).

    Each crossing between a new fibre and any other fibre (old, or new from another diamond;
    not the diamond's own vertex pairs) is linked independently with probability P_f at
    creation, ell at the intersection. Random stream: that of :func:`poisson_points`, one phi
    per diamond, [``"P_f"`` only: one uniform per vertex link, 4 per diamond,] one uniform per
    crossing. Returns (tissue, n_diamonds, n_external_links)."""
    k = refinement(params.nu_f, params)
    X = poisson_points(lambda P: nu_f(fields, P, params), params.nu_f, params, rng, k)
    phi = rng.uniform(0.0, 2.0 * math.pi, size=len(X))
    if len(X) == 0:
        return tissue, 0, 0
    L = tissue.box_length
    Yd, thd, pd, elld = diamonds(X, phi, params)
    new = tissue.add_fibers(wrap_positions(Yd, L), thd, is_new=True)
    start = int(new[0])
    if params.diamond_links == "P_f":
        vertex = rng.random(len(pd)) < params.P_f
        pd, elld = pd[vertex], elld[vertex]
    tissue.add_links(pd + start, elld)
    # crossings of the new fibres with every fibre
    Yw = wrap_positions(tissue.Y, L)  # the cell lists want positions in [-L/2, L/2)
    cand = cross_pairs_within(Yw[new], Yw, L, params.L_f)
    k = cand[:, 0] + start
    m = cand[:, 1]
    other_new = m >= start
    keep = (m != k) & ~(other_new & (m < k))  # each new-new pair once
    keep &= ~(other_new & ((m - start) // 4 == (k - start) // 4))  # not the diamond's own pairs
    pairs = np.stack([k[keep], m[keep]], 1)
    hit, s, t = segment_intersections(tissue.Y, tissue.theta, params.L_f, L, pairs)
    pairs, s, t = pairs[hit], s[hit], t[hit]
    link = rng.random(len(pairs)) < params.P_f
    if link.any():
        tissue.add_links(pairs[link], np.stack([s[link], t[link]], 1))
    return tissue, len(X), int(link.sum())


# ------------------------------------------------------------------ signals
def inseminate_signals(tissue: Tissue, fields: Fields, params: Params, rng: np.random.Generator):
    """One signal particle at each accepted point of the nu_R(X) Poisson process.

    Random stream: that of :func:`poisson_points`. Returns (tissue, n_new)."""
    k = refinement(params.nu_R, params)
    X = poisson_points(lambda P: nu_R(fields, P, params), params.nu_R, params, rng, k)
    if len(X):
        tissue.add_signals(X)
    return tissue, len(X)


def kill_signals(tissue: Tissue, params: Params, rng: np.random.Generator):
    """Each signal particle dies with probability 1 - exp(-nu_D dt) (lifetime 1/nu_D).

    Random stream: n_signals uniforms. Returns (tissue, n_killed)."""
    dead = rng.random(tissue.n_signals) < event_probability(params.nu_D, params.dt)
    tissue.remove_signals(dead)
    return tissue, int(dead.sum())


# ------------------------------------------------------------------ injury
def in_injury_band(P, box_length: float) -> np.ndarray:
    """Mask of the positions with x in [-x_max/2, x_max/2] (any y), x_max = box_length/2."""
    P = wrap_positions(np.asarray(P, float).reshape(-1, 2), box_length)
    return np.abs(P[:, 0]) <= 0.25 * box_length


def injure(tissue: Tissue, params: Params) -> Tissue:
    """The cut (paper sec. 2): remove every cell and fibre whose centre lies in
    [-x_max/2, x_max/2] x [-y_max, y_max], and every link touching a removed fibre (the
    remaining links are re-indexed). Signals are kept. Returns a new tissue, phase "injured"."""
    out = tissue.with_phase("injured")
    L = out.box_length
    out.remove_cells(in_injury_band(out.X, L))
    out.remove_fibers(in_injury_band(out.Y, L))
    return out
