"""The kernels of one iteration of the minimiser (:func:`~.minimiser._loop_lbfgs`): the capped trial
step and its directional derivative, the merit's link term, the per-cluster step factors, the step
vector of the L-BFGS memory, the long-projection test, and the L-BFGS two-loop recursion over its ring
buffers; the NumPy twins at the end."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .periodic import image


@njit(cache=True)
def _trial_step(X, Y, th, gX, gY, gth, tau, tau_th, max_step, half_Lf, Xt, Yt, tht):
    """Xt = X - tau gX, Yt = Y - tau gY, tht = th - tau_th gth, each agent's displacement capped
    at max_step (for fibres: the centre displacement and the tip displacement half_Lf |dtheta|
    separately). Returns False if any coordinate of the trial is not finite."""
    for i in range(X.shape[0]):
        dx = -tau * gX[i, 0]
        dy = -tau * gX[i, 1]
        n = math.sqrt(dx * dx + dy * dy)
        if n > max_step:
            dx *= max_step / n
            dy *= max_step / n
        Xt[i, 0] = X[i, 0] + dx
        Xt[i, 1] = X[i, 1] + dy
    for k in range(Y.shape[0]):
        dx = -tau * gY[k, 0]
        dy = -tau * gY[k, 1]
        n = math.sqrt(dx * dx + dy * dy)
        if n > max_step:
            dx *= max_step / n
            dy *= max_step / n
        Yt[k, 0] = Y[k, 0] + dx
        Yt[k, 1] = Y[k, 1] + dy
        dt = -tau_th * gth[k]
        if abs(dt) * half_Lf > max_step:
            dt = math.copysign(max_step / half_Lf, dt)
        tht[k] = th[k] + dt
    ok = True
    for i in range(X.shape[0]):
        if not (math.isfinite(Xt[i, 0]) and math.isfinite(Xt[i, 1])):
            ok = False
    for k in range(Y.shape[0]):
        if not (math.isfinite(Yt[k, 0]) and math.isfinite(Yt[k, 1]) and math.isfinite(tht[k])):
            ok = False
    return ok


@njit(cache=True)
def _directional(X, Y, th, Xt, Yt, tht, gX, gY, gth, L):
    """grad W . (z_trial - z) (minimal image for positions)."""
    s = 0.0
    for i in range(X.shape[0]):
        for c in range(2):
            d = Xt[i, c] - X[i, c]
            d = image(d, L)
            s += gX[i, c] * d
    for k in range(Y.shape[0]):
        for c in range(2):
            d = Yt[k, c] - Y[k, c]
            d = image(d, L)
            s += gY[k, c] * d
        s += gth[k] * (tht[k] - th[k])
    return s


@njit(cache=True)
def _merit_change(mu, psi_t, psi_cur):
    """mu . (Psi_trial - Psi_current), summed in link order (the Lagrangian merit's link term; twin
    ``np.sum(mu * (psi_t - psi_cur))``)."""
    s = 0.0
    for p in range(mu.shape[0]):
        s += mu[p, 0] * (psi_t[p, 0] - psi_cur[p, 0]) + mu[p, 1] * (psi_t[p, 1] - psi_cur[p, 1])
    return s


@njit(cache=True)
def _scale_fibre_steps(dY, dth, fc, cf, oY, oth):
    """(oY, oth) = (dY, dth) times the step factor cf of each fibre's cluster (1 without links)."""
    for k in range(dY.shape[0]):
        f = cf[fc[k]] if fc[k] >= 0 else 1.0
        oY[k, 0] = f * dY[k, 0]
        oY[k, 1] = f * dY[k, 1]
        oth[k] = f * dth[k]


@njit(cache=True)
def _step_vector(X, Y, th, Xt, Yt, tht, L, out):
    """out = z' - z packed as (X, Y, theta), positions by the minimal image."""
    n = X.shape[0]
    m = Y.shape[0]
    for i in range(n):
        for c in range(2):
            d = Xt[i, c] - X[i, c]
            out[2 * i + c] = image(d, L)
    for k in range(m):
        for c in range(2):
            d = Yt[k, c] - Y[k, c]
            out[2 * n + 2 * k + c] = image(d, L)
        out[2 * n + 2 * m + k] = tht[k] - th[k]


LONG_PROJECTION = 2.0  # a cluster's projection is "long" when it moves a fibre further than this x its step


@njit(cache=True)
def _long_projections(Y, th, Ypre, thpre, Yt, tht, fc, half_Lf, L, factor, out):
    """out[q] = True where the projection (Ypre, thpre) -> (Yt, tht) moved some fibre of cluster q
    further than ``factor`` times the largest step (Y, th) -> (Ypre, thpre) of its fibres; a fibre's
    move is |dY| + half_Lf |dtheta| (its tip's bound), positions by the minimal image."""
    nq = out.shape[0]
    pmax = np.zeros(nq)
    smax = np.zeros(nq)
    for k in range(Y.shape[0]):
        q = fc[k]
        if q < 0:
            continue
        dx = Ypre[k, 0] - Y[k, 0]
        dy = Ypre[k, 1] - Y[k, 1]
        dx = image(dx, L)
        dy = image(dy, L)
        smax[q] = max(smax[q], math.sqrt(dx * dx + dy * dy) + half_Lf * abs(thpre[k] - th[k]))
        dx = Yt[k, 0] - Ypre[k, 0]
        dy = Yt[k, 1] - Ypre[k, 1]
        dx = image(dx, L)
        dy = image(dy, L)
        pmax[q] = max(pmax[q], math.sqrt(dx * dx + dy * dy) + half_Lf * abs(tht[k] - thpre[k]))
    for q in range(nq):
        out[q] = pmax[q] > factor * smax[q]


@njit(cache=True)
def _row_dot(A, i, x):
    """A[i] . x with four interleaved partial sums (a fixed summation order, which the compiler can
    vectorise without reassociating: deterministic)."""
    n = x.shape[0]
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    a3 = 0.0
    n4 = n - n % 4
    for v in range(0, n4, 4):
        a0 += A[i, v] * x[v]
        a1 += A[i, v + 1] * x[v + 1]
        a2 += A[i, v + 2] * x[v + 2]
        a3 += A[i, v + 3] * x[v + 3]
    for v in range(n4, n):
        a0 += A[i, v] * x[v]
    return (a0 + a1) + (a2 + a3)


@njit(cache=True)
def _two_loop(r, S, Yh, rh, count, head, gamma, Mw):
    """d = H r by the L-BFGS two-loop recursion with H0 = gamma M over the ``count`` pairs of the
    ring buffers S, Yh, rh (oldest at row ``head``); returns the step to subtract."""
    mem = S.shape[0]
    n = r.shape[0]
    q = r.copy()
    a = np.empty(count)
    for j in range(count - 1, -1, -1):  # newest to oldest
        i = (head + j) % mem
        ai = rh[i] * _row_dot(S, i, q)
        for v in range(n):
            q[v] -= ai * Yh[i, v]
        a[j] = ai
    d = np.empty(n)
    for v in range(n):
        d[v] = gamma * Mw[v] * q[v]
    for j in range(count):  # oldest to newest
        i = (head + j) % mem
        cj = a[j] - rh[i] * _row_dot(Yh, i, d)
        for v in range(n):
            d[v] += cj * S[i, v]
    return d


class _History:
    """The L-BFGS pairs (s, y, 1 / s.y) in ring buffers of solver_lbfgs_memory rows."""

    def __init__(self, mem: int, n: int):
        self.S = np.zeros((mem, n))
        self.Yh = np.zeros((mem, n))
        self.rh = np.zeros(mem)
        self.count = 0
        self.head = 0

    def fits(self, mem: int, n: int) -> bool:
        return self.S.shape == (mem, n)

    def append(self, s, y, rh) -> None:
        mem = self.S.shape[0]
        if self.count < mem:
            i = (self.head + self.count) % mem
            self.count += 1
        else:
            i = self.head
            self.head = (self.head + 1) % mem
        self.S[i] = s
        self.Yh[i] = y
        self.rh[i] = rh

    def clear(self) -> None:
        self.count = 0
        self.head = 0

    def direction(self, r, gamma, Mw):
        return _two_loop(r, self.S, self.Yh, self.rh, self.count, self.head, gamma, Mw)


# ---------------------------------------------------------------- NumPy / Python twins
# (slow, obvious; the tests compare each kernel with its twin)
def trial_step_reference(X, Y, th, gX, gY, gth, tau, tau_th, max_step, half_Lf):
    """NumPy twin of :func:`_trial_step`: (Xt, Yt, tht, all finite)."""
    def cap(d):
        n = np.hypot(d[:, 0], d[:, 1])
        f = np.where(n > max_step, max_step / np.where(n > 0, n, 1.0), 1.0)
        return d * f[:, None]
    dt = -tau_th * np.asarray(gth, float)
    dt = np.where(np.abs(dt) * half_Lf > max_step, np.sign(dt) * max_step / half_Lf, dt)
    Xt, Yt, tht = X + cap(-tau * gX), Y + cap(-tau * gY), th + dt
    return Xt, Yt, tht, bool(np.all(np.isfinite(Xt)) and np.all(np.isfinite(Yt)) and np.all(np.isfinite(tht)))


def directional_reference(X, Y, th, Xt, Yt, tht, gX, gY, gth, L):
    """NumPy twin of :func:`_directional`: grad W . (z' - z), positions by the minimal image."""
    from ..state import minimal_image

    return float(np.sum(gX * minimal_image(Xt - X, L)) + np.sum(gY * minimal_image(Yt - Y, L))
                 + np.sum(gth * (tht - th)))


def long_projections_reference(Y, th, Ypre, thpre, Yt, tht, fc, half_Lf, L, factor, n_clusters):
    """NumPy twin of :func:`_long_projections`."""
    from ..state import minimal_image

    step = np.hypot(*minimal_image(Ypre - Y, L).T) + half_Lf * np.abs(thpre - th)
    proj = np.hypot(*minimal_image(Yt - Ypre, L).T) + half_Lf * np.abs(tht - thpre)
    out = np.zeros(n_clusters, bool)
    for q in range(n_clusters):
        f = fc == q
        if f.any():
            out[q] = proj[f].max() > factor * step[f].max()
    return out


def two_loop_reference(r, hist, gamma, Mw):
    """NumPy twin of :func:`_two_loop` with the pairs as a list [(s, y, 1 / s.y), ...], oldest first."""
    q = np.array(r, float)
    a = []
    for s, y, rh in reversed(hist):
        ai = rh * float(s @ q)
        q -= ai * y
        a.append(ai)
    d = gamma * Mw * q
    for (s, y, rh), ai in zip(hist, reversed(a)):
        b = rh * float(y @ d)
        d += (ai - b) * s
    return d
