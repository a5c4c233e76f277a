"""The augmented-Lagrangian minimiser (``solver_method = "augmented_lagrangian"``) and its kernels.

The constrained problem of :func:`~ecmfate.mechanics.relax`, min W_delta(z) under Psi = 0 (links)
and phi_ij = R_i + R_j - |X_i - X_j| <= 0 (cells; the same feasible set as the paper's Phi_ij <= 0,
better scaled), is solved through the augmented Lagrangian (Hestenes-Powell-Rockafellar)

    F(z; mu, lambda) = W_delta(z) + sum_links [mu_c . Psi_c + kappa/2 |Psi_c|^2]
                     + sum_cells max(0, lambda_ij + kappa phi_ij)^2 / (2 kappa)

(the usual - lambda_ij^2 / (2 kappa) of each contact is left out: it does not depend on z, and
without it a pair that leaves the lists contributes exactly 0),

which is C^1 in z (W_delta rounds the kinks of W). Its gradient is the KKT residual with the
method's own multipliers,

    grad F = grad W_delta + J_Psi^T mu~ + sum_ij lambda~_ij grad phi_ij,
    mu~ = mu + kappa Psi,   lambda~ = max(0, lambda + kappa phi) >= 0,

so one inner minimisation of F by L-BFGS (no projections, no linear solves) followed by the
first-order multiplier update (mu, lambda) <- (mu~, lambda~) is one outer iteration. It stops when
|grad F|_M / |grad W_delta|_M <= solver_residual_rtol and every constraint is within
solver_alm_feasibility times overlap_tol / link_tol. The multipliers of the surviving links and
contacts are kept in the neighbour lists as the warm start of the next time step, so a growth
step usually needs a single outer iteration.

Every kernel has a NumPy twin (``*_reference``) compared in the tests.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

import os
_DEBUG = int(os.environ.get("ECMFATE_ALM_DEBUG", "0"))
_GROWTH = float(os.environ.get("ECMFATE_ALM_GROWTH", "2"))


@njit(cache=True)
def _alm_terms(X, R, Y, th, cc, links, ell, L, mu, lam, kl, kc, want_grad, gX, gY, gth, out):
    """Augmented-Lagrangian part of F (module docstring) over the listed cell pairs ``cc`` and
    ``links``; its gradient is added to gX, gY, gth when want_grad. out[0] = value, out[1] =
    max |Psi|, out[2] = max relative overlap (R_i + R_j - |X_i - X_j|)^+ / (R_i + R_j) over cc.
    Multipliers: mu (n_links, 2), lam (n_cc,); penalties kl (n_links,), kc (n_cc,)."""
    val = 0.0
    pmax = 0.0
    omax = 0.0
    for c in range(links.shape[0]):
        k = links[c, 0]
        m = links[c, 1]
        dx = Y[k, 0] - Y[m, 0]
        dy = Y[k, 1] - Y[m, 1]
        dx -= L * math.floor(dx / L + 0.5)
        dy -= L * math.floor(dy / L + 0.5)
        ck = math.cos(th[k])
        sk = math.sin(th[k])
        cm = math.cos(th[m])
        sm = math.sin(th[m])
        px = dx + ell[c, 0] * ck - ell[c, 1] * cm
        py = dy + ell[c, 0] * sk - ell[c, 1] * sm
        e = math.sqrt(px * px + py * py)
        if e > pmax:
            pmax = e
        val += mu[c, 0] * px + mu[c, 1] * py + 0.5 * kl[c] * (px * px + py * py)
        if want_grad:
            fx = mu[c, 0] + kl[c] * px
            fy = mu[c, 1] + kl[c] * py
            gY[k, 0] += fx
            gY[k, 1] += fy
            gY[m, 0] -= fx
            gY[m, 1] -= fy
            # dPsi/dtheta_k = ell_km (-sin, cos)_k, dPsi/dtheta_m = -ell_mk (-sin, cos)_m
            gth[k] += ell[c, 0] * (-sk * fx + ck * fy)
            gth[m] -= ell[c, 1] * (-sm * fx + cm * fy)
    for p in range(cc.shape[0]):
        i = cc[p, 0]
        j = cc[p, 1]
        dx = X[i, 0] - X[j, 0]
        dy = X[i, 1] - X[j, 1]
        dx -= L * math.floor(dx / L + 0.5)
        dy -= L * math.floor(dy / L + 0.5)
        s = R[i] + R[j]
        dist = math.sqrt(dx * dx + dy * dy)
        phi = s - dist
        if s > 0.0 and phi / s > omax:
            omax = phi / s
        a = lam[p] + kc[p] * phi
        if a <= 0.0:
            continue
        val += a * a * 0.5 / kc[p]
        if want_grad:
            if dist > 0.0:
                ux = dx / dist
                uy = dy / dist
            else:  # coincident centres: a deterministic direction
                ux = 1.0
                uy = 0.0
            # d phi / d X_i = -u, d phi / d X_j = +u
            gX[i, 0] -= a * ux
            gX[i, 1] -= a * uy
            gX[j, 0] += a * ux
            gX[j, 1] += a * uy
    out[0] = val
    out[1] = pmax
    out[2] = omax


@njit(cache=True)
def _alm_update(X, R, Y, th, cc, links, ell, L, mu, lam, kl, kc, tol_link, tol_ov, growth, kmax):
    """First-order multiplier update in place, mu <- mu + kl Psi, lam <- max(0, lam + kc phi); the
    penalty of a constraint still violated beyond its target (|Psi| > tol_link, relative overlap >
    tol_ov) grows by the factor ``growth`` (up to kmax). Returns the number of penalties raised."""
    raised = 0
    for c in range(links.shape[0]):
        k = links[c, 0]
        m = links[c, 1]
        dx = Y[k, 0] - Y[m, 0]
        dy = Y[k, 1] - Y[m, 1]
        dx -= L * math.floor(dx / L + 0.5)
        dy -= L * math.floor(dy / L + 0.5)
        px = dx + ell[c, 0] * math.cos(th[k]) - ell[c, 1] * math.cos(th[m])
        py = dy + ell[c, 0] * math.sin(th[k]) - ell[c, 1] * math.sin(th[m])
        mu[c, 0] += kl[c] * px
        mu[c, 1] += kl[c] * py
        if px * px + py * py > tol_link * tol_link and kl[c] < kmax:
            kl[c] = min(kl[c] * growth, kmax)
            raised += 1
    for p in range(cc.shape[0]):
        i = cc[p, 0]
        j = cc[p, 1]
        dx = X[i, 0] - X[j, 0]
        dy = X[i, 1] - X[j, 1]
        dx -= L * math.floor(dx / L + 0.5)
        dy -= L * math.floor(dy / L + 0.5)
        s = R[i] + R[j]
        phi = s - math.sqrt(dx * dx + dy * dy)
        a = lam[p] + kc[p] * phi
        lam[p] = a if a > 0.0 else 0.0
        if s > 0.0 and phi > tol_ov * s and kc[p] < kmax:
            kc[p] = min(kc[p] * growth, kmax)
            raised += 1
    return raised


@njit(cache=True)
def _two_loop(r, S, Yh, rho, n_hist, head, gamma, Mw, d):
    """d = H r by the L-BFGS two-loop recursion over the n_hist most recent pairs stored in the
    ring buffers S, Yh (rows), rho = 1/(s.y), newest at index head - 1; H0 = gamma M."""
    mem = S.shape[0]
    nz = r.shape[0]
    a = np.empty(mem)
    for t in range(nz):
        d[t] = r[t]
    for q in range(n_hist):
        h = (head - 1 - q) % mem
        s = 0.0
        for t in range(nz):
            s += S[h, t] * d[t]
        a[h] = rho[h] * s
        for t in range(nz):
            d[t] -= a[h] * Yh[h, t]
    for t in range(nz):
        d[t] *= gamma * Mw[t]
    for q in range(n_hist - 1, -1, -1):
        h = (head - 1 - q) % mem
        b = 0.0
        for t in range(nz):
            b += Yh[h, t] * d[t]
        b *= rho[h]
        for t in range(nz):
            d[t] += (a[h] - b) * S[h, t]


@njit(cache=True)
def _trial(z, d, alpha, n, m, max_step, half_Lf, zt):
    """zt = z - alpha d, each agent's displacement capped at max_step (for fibres: the centre and
    the tip displacement half_Lf |dtheta| separately). Layout z = (X.ravel, Y.ravel, theta).
    Returns False if a coordinate is not finite."""
    ok = True
    for i in range(n + m):
        dx = -alpha * d[2 * i]
        dy = -alpha * d[2 * i + 1]
        nn = math.sqrt(dx * dx + dy * dy)
        if nn > max_step:
            dx *= max_step / nn
            dy *= max_step / nn
        zt[2 * i] = z[2 * i] + dx
        zt[2 * i + 1] = z[2 * i + 1] + dy
        if not (math.isfinite(zt[2 * i]) and math.isfinite(zt[2 * i + 1])):
            ok = False
    o = 2 * (n + m)
    for k in range(m):
        dt = -alpha * d[o + k]
        if abs(dt) * half_Lf > max_step:
            dt = math.copysign(max_step / half_Lf, dt)
        zt[o + k] = z[o + k] + dt
        if not math.isfinite(zt[o + k]):
            ok = False
    return ok


# ---- NumPy twins ---------------------------------------------------------------------------------

def alm_terms_reference(X, R, Y, th, cc, links, ell, L, mu, lam, kl, kc):
    """NumPy twin of :func:`_alm_terms`: (value, max |Psi|, max relative overlap, gX, gY, gth)."""
    from ..state import minimal_image

    gX, gY, gth = np.zeros_like(X), np.zeros_like(Y), np.zeros_like(th)
    val, pmax, omax = 0.0, 0.0, 0.0
    if len(links):
        k, m = links[:, 0], links[:, 1]
        wk = np.stack([np.cos(th[k]), np.sin(th[k])], 1)
        wm = np.stack([np.cos(th[m]), np.sin(th[m])], 1)
        psi = minimal_image(Y[k] - Y[m], L) + ell[:, :1] * wk - ell[:, 1:] * wm
        pmax = float(np.max(np.hypot(psi[:, 0], psi[:, 1])))
        val += float(np.sum(mu * psi) + 0.5 * np.sum(kl * np.sum(psi * psi, 1)))
        f = mu + kl[:, None] * psi
        np.add.at(gY, k, f)
        np.add.at(gY, m, -f)
        perp_k = np.stack([-wk[:, 1], wk[:, 0]], 1)
        perp_m = np.stack([-wm[:, 1], wm[:, 0]], 1)
        np.add.at(gth, k, ell[:, 0] * np.sum(perp_k * f, 1))
        np.add.at(gth, m, -ell[:, 1] * np.sum(perp_m * f, 1))
    if len(cc):
        i, j = cc[:, 0], cc[:, 1]
        r = minimal_image(X[i] - X[j], L)
        dist = np.hypot(r[:, 0], r[:, 1])
        s = R[i] + R[j]
        phi = s - dist
        omax = float(max(0.0, np.max(phi / s)))
        a = np.maximum(lam + kc * phi, 0.0)
        val += float(np.sum(a * a / (2.0 * kc)))
        u = r / np.where(dist > 0, dist, 1.0)[:, None]
        u[dist == 0] = (1.0, 0.0)
        np.add.at(gX, i, -a[:, None] * u)
        np.add.at(gX, j, a[:, None] * u)
    return val, pmax, omax, gX, gY, gth


def two_loop_reference(r, hist, gamma, Mw):
    """NumPy twin of :func:`_two_loop` with hist a list of (s, y) pairs, oldest first."""
    q = np.array(r, float)
    a = []
    for s, y in reversed(hist):
        ai = float(s @ q) / float(s @ y)
        q -= ai * y
        a.append(ai)
    d = gamma * Mw * q
    for (s, y), ai in zip(hist, reversed(a)):
        b = float(y @ d) / float(s @ y)
        d += (ai - b) * s
    return d


# ---- the minimiser loop --------------------------------------------------------------------------

def remap_by_pair(old_pairs: np.ndarray, old_values: np.ndarray, new_pairs: np.ndarray) -> np.ndarray:
    """Values carried from ``old_pairs`` to the same (i, j) pairs in ``new_pairs`` (0 for new pairs);
    the warm start of multipliers across time steps and neighbour-list rebuilds."""
    out = np.zeros((len(new_pairs),) + old_values.shape[1:])
    if len(new_pairs) and len(old_pairs):
        if old_pairs.shape == new_pairs.shape and np.array_equal(old_pairs, new_pairs):
            return old_values.copy()
        n = np.int64(max(int(new_pairs.max()), int(old_pairs.max())) + 1)
        ko = old_pairs[:, 0] * n + old_pairs[:, 1]
        kn = new_pairs[:, 0] * n + new_pairs[:, 1]
        order = np.argsort(ko, kind="stable")
        pos = np.minimum(np.searchsorted(ko[order], kn), len(ko) - 1)
        hit = ko[order][pos] == kn
        out[hit] = old_values[order[pos[hit]]]
    return out


class _Objective:
    """F(z; mu, lambda) of the module docstring at a flattened z = (X.ravel, Y.ravel, theta), with the
    neighbour lists kept valid (rebuilt, and the contact multipliers and penalties remapped, when
    agents moved past the skin)."""

    def __init__(self, c, mu, kl, contacts):
        from .energy import _eval

        self._eval = _eval
        self.c = c
        self.n, self.m = len(c.X), len(c.Y)
        self.mu, self.kl = mu, kl
        self.contacts = contacts  # (n_cc, 2): lambda, kappa per pair of nl.cell_cell
        self.out = np.zeros(3)

    def split(self, z):
        n, m = self.n, self.m
        return z[:2 * n].reshape(n, 2), z[2 * n:2 * n + 2 * m].reshape(m, 2), z[2 * n + 2 * m:]

    def __call__(self, z):
        """(F, grad F, grad W_delta, W_delta, exact W, max |Psi|, max relative overlap)."""
        from .neighbour_lists import _rebuild

        c, p = self.c, self.c.params
        X, Y, th = self.split(z)
        nl = c.nl
        if not nl.is_valid(X, Y, c.R, c.L, p):
            old = nl.cell_cell
            _rebuild(nl, X, Y, c.R, c.L, p)
            self.contacts = _remap_contacts(old, self.contacts, nl.cell_cell, p.solver_alm_penalty)
        out, gX, gY, gth = self._eval(X, c.R, Y, th, c.Wk, c.pairs, c.L, p, nl, True, p.solver_kink_smoothing)
        gW = np.concatenate([gX.ravel(), gY.ravel(), gth])
        lam, kc = self.contacts[:, 0].copy(), self.contacts[:, 1].copy()
        _alm_terms(X, c.R, Y, th, nl.cell_cell, c.pairs, c.ell, c.L, self.mu, lam, self.kl, kc, True,
                   gX, gY, gth, self.out)
        gF = np.concatenate([gX.ravel(), gY.ravel(), gth])
        Wd = float(out[4])
        return (Wd + float(self.out[0]), gF, gW, Wd, float(out[0] + out[1] + out[2]), float(self.out[1]),
                float(self.out[2]))

    def update_multipliers(self, z) -> int:
        """The first-order update; returns the number of penalties raised."""
        X, Y, th = self.split(z)
        c, p = self.c, self.c.params
        lam, kc = self.contacts[:, 0].copy(), self.contacts[:, 1].copy()
        raised = _alm_update(X, c.R, Y, th, c.nl.cell_cell, c.pairs, c.ell, c.L, self.mu, lam, self.kl, kc,
                             p.solver_alm_feasibility * p.link_tol * p.L_f, p.solver_alm_feasibility * p.overlap_tol,
                             _GROWTH, 1e3 * p.solver_alm_penalty)
        self.contacts = np.stack([lam, kc], 1)
        return int(raised)


def _remap_contacts(old_pairs, old, new_pairs, kappa0):
    """(lambda, kappa) of the contacts carried to a new cell-cell list; new pairs get (0, kappa0)."""
    out = remap_by_pair(old_pairs, old, new_pairs)
    out[out[:, 1] == 0.0, 1] = kappa0
    return out


def loop_augmented_lagrangian(c) -> None:
    """Inner L-BFGS on F(z; mu, lambda), outer first-order multiplier updates (module docstring).

    Inner iteration: d = H grad F (two-loop recursion over the last solver_lbfgs_memory pairs,
    H0 = gamma M, gamma = s.y / y.M y; a pair is kept only when s.y > 0), trial z' = z - alpha d with
    every displacement capped at solver_max_step, alpha = 1, 1/2, ... until the Armijo test
    F(z') <= F(z) + sigma grad F.(z' - z) holds; a failed line search restarts once from the scaled
    gradient with the memory cleared. The multipliers are updated when |grad F|_M <=
    solver_residual_rtol |grad W_delta|_M and a constraint lies outside solver_alm_feasibility times
    its tolerance, and also, while a constraint lies outside, every solver_alm_update_every
    iterations once the residual is below 10 solver_residual_rtol; each constraint still outside at
    an update has its own penalty doubled (the memory is then cleared). Converged when the residual
    is below solver_residual_rtol with every constraint inside; stops unconverged after
    solver_max_iter inner iterations or when no step lowers F. The last iterate is returned; the
    multipliers, the penalties (halved towards solver_alm_penalty at each call) and gamma stay in the
    lists as the warm start of the next call."""
    p = c.params
    nl = c.nl
    n, m = len(c.X), len(c.Y)
    nz = 2 * n + 3 * m
    w_th = p.solver_theta_factor
    k0 = p.solver_alm_penalty
    Mw = np.concatenate([np.ones(2 * n + 2 * m), np.full(m, w_th)])
    old_cc, old_contacts = nl.solver_lam
    old_links, old_kl = nl.solver_alm_links
    kl = np.maximum(remap_by_pair(old_links, old_kl, c.pairs) * 0.5, k0)
    if len(old_cc) == 0 and not np.any(c.mu):
        # no warm start: least-squares multipliers of the start (the tangent projection of the
        # links, non-negative least squares of the touching contacts), as the stationarity test
        mu, lam = _initial_multipliers(c)
        contacts = np.stack([lam, np.full(len(lam), k0)], 1)
    else:
        contacts = _remap_contacts(old_cc, old_contacts, nl.cell_cell, k0)
        contacts[:, 1] = np.maximum(0.5 * contacts[:, 1], k0)
        mu = -c.mu  # relax keeps the multipliers in the projected-gradient convention g_T = g - J^T mu
    obj = _Objective(c, mu, kl, contacts)
    z = np.concatenate([c.X.ravel(), c.Y.ravel(), c.th])
    F, gF, gW, Wd, Wx, pmax, omax = obj(z)
    mem = max(int(p.solver_lbfgs_memory), 1)
    S = np.zeros((mem, nz))
    Yh = np.zeros((mem, nz))
    rh = np.zeros(mem)
    n_hist, head = 0, 0
    gamma = nl.solver_gamma if (nl.solver_gamma > 0 and nl.solver_history[0] == (n, m)) else p.solver_step * c.scale
    d = np.empty(nz)
    zt = np.empty(nz)
    tol_link = p.solver_alm_feasibility * p.link_tol * p.L_f
    tol_ov = p.solver_alm_feasibility * p.overlap_tol
    outer = 0
    last_update = 0
    rho = math.inf
    while True:
        gn = math.sqrt(float(np.sum(Mw * gW * gW)))
        rho = math.sqrt(float(np.sum(Mw * gF * gF))) / gn if gn > 0 else 0.0
        feasible = pmax <= tol_link and omax <= tol_ov
        if rho <= p.solver_residual_rtol and feasible:
            c.converged = True
            break
        if not feasible and (rho <= p.solver_residual_rtol or (
                rho <= 10.0 * p.solver_residual_rtol and c.iterations - last_update >= p.solver_alm_update_every)):
            if obj.update_multipliers(z):
                n_hist, head = 0, 0
            outer += 1
            last_update = c.iterations
            F, gF, gW, Wd, Wx, pmax, omax = obj(z)
            continue
        if c.iterations >= p.solver_max_iter:
            break
        if _DEBUG and c.iterations % _DEBUG == 0:
            print(f"it {c.iterations} outer {outer} F {F:.4f} Wd {Wd:.4f} rho {rho:.3g} pmax {pmax:.3g} omax {omax:.3g} "
                  f"gamma {gamma:.3g} nh {n_hist} bt {c.backtracks} kmax {obj.kl.max() if len(obj.kl) else 0:.3g}")
        c.iterations += 1
        accepted = False
        for attempt in range(2):
            if attempt == 1:
                n_hist, head = 0, 0
            _two_loop(gF, S, Yh, rh, n_hist, head, gamma, Mw, d)
            if float(gF @ d) <= 0.0:  # not a descent direction: the scaled gradient
                n_hist, head = 0, 0
                d[:] = gamma * Mw * gF
            alpha = 1.0
            for _ in range(40):
                if not _trial(z, d, alpha, n, m, p.solver_max_step, 0.5 * p.L_f, zt):
                    raise _nonfinite(c, alpha)
                Ft, gFt, gWt, Wdt, Wxt, pmaxt, omaxt = obj(zt)
                if not math.isfinite(Ft):
                    raise _nonfinite(c, alpha)
                slope = float(gF @ (zt - z))
                if Ft <= F + p.solver_armijo * min(slope, 0.0) and Ft < F:
                    accepted = True
                    break
                c.backtracks += 1
                alpha *= 0.5
            if accepted or n_hist == 0:
                break
        if not accepted:
            break  # no step lowers F: stationary at the resolution of the line search
        s = zt - z
        y = gFt - gF
        sy = float(s @ y)
        if sy > 1e-12 * math.sqrt(float(s @ s) * float(y @ y)):
            S[head] = s
            Yh[head] = y
            rh[head] = 1.0 / sy
            head = (head + 1) % mem
            n_hist = min(n_hist + 1, mem)
            gamma = sy / float(y @ (Mw * y))
        z, zt = zt, z
        F, gF, gW, Wd, Wx, pmax, omax = Ft, gFt, gWt, Wdt, Wxt, pmaxt, omaxt
    X, Y, th = obj.split(z)
    c.X, c.Y, c.th = X.copy(), Y.copy(), th.copy()
    c.E = Wd
    c.E_best = Wx
    c.best = (c.X.copy(), c.Y.copy(), c.th.copy(), omax, pmax / p.L_f, Wd)
    c.best_is_current = True
    c.rho_best = rho
    c.rho_cur = rho
    c.mu = -obj.mu
    c.outer = outer
    nl.solver_lam = (nl.cell_cell.copy(), obj.contacts.copy())
    nl.solver_alm_links = (c.pairs.copy(), obj.kl.copy())
    nl.solver_history = ((n, m), ())
    nl.solver_gamma = gamma
    c.scale_out = c.scale


def _initial_multipliers(c):
    """(mu, lambda) of the augmented Lagrangian from least squares at the start: -mu_T of the
    tangent projection g_T = g - J^T mu_T of the links, and the NNLS contact multipliers."""
    from .constraints import _tangent_links
    from .stationarity import _contact_nnls

    p = c.params
    mu_t = np.zeros((len(c.pairs), 2))
    if len(c.pairs):
        _tangent_links(c.th, c.pairs, c.ell, p.solver_theta_factor, c.gY.copy(), c.gth.copy(), mu_t,
                       p.solver_cg_rtol, p.solver_cg_max_iter, c.starts)
    cc = c.nl.cell_cell
    lam = np.zeros(len(cc))
    if len(c.X) > 1 and len(cc):
        _contact_nnls(c.X, c.R, cc, c.L, c.gX, p.overlap_tol, 50, np.empty_like(c.gX), lam)
    return -mu_t, lam


def _nonfinite(c, alpha):
    from .minimiser import RelaxError

    return RelaxError(f"relax: positions or energy became non-finite at iteration {c.iterations} (step {alpha:.3g})")
