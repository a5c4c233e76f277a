"""The cell-fibre strength law W~_k in [W0, W1] (model-notes sec. 3.3): numba kernel and NumPy twin."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..neighbours import pairs_within
from ..params import Params
from ..state import Tissue, minimal_image, wrap_positions


@njit(cache=True)
def _nematic_sums(theta, pairs, c, s, cnt):
    m = theta.shape[0]
    c2 = np.empty(m)
    s2 = np.empty(m)
    for k in range(m):
        c2[k] = math.cos(2.0 * theta[k])
        s2[k] = math.sin(2.0 * theta[k])
        c[k] = c2[k]
        s[k] = s2[k]
        cnt[k] = 1
    for p in range(pairs.shape[0]):
        k = pairs[p, 0]
        f = pairs[p, 1]
        c[k] += c2[f]
        s[k] += s2[f]
        cnt[k] += 1
        c[f] += c2[k]
        s[f] += s2[k]
        cnt[f] += 1


def cell_fiber_strength(tissue: Tissue, params: Params) -> np.ndarray:
    """Cell-fibre strength W~_k in [W0, W1] (model-notes sec. 3.3; the paper defers to
    Peurichard2017):

        B_k = {m : |Y_m - Y_k| <= r_al} (k included),
        S_k = |sum_{m in B_k} exp(2 i theta_m)| / |B_k| = 2 lambda+_k - 1,
        W~_k = W0 + (W1 - W0) S_k,   and W~_k = W0 when |B_k| < al_min_neighbours.

    ``params.W_cell_law == "constant"`` gives W~_k = W0. Numba sums over
    :func:`~ecmfate.neighbours.pairs_within`; twin: :func:`cell_fiber_strength_reference`."""
    m = tissue.n_fibers
    if params.W_cell_law == "constant" or m == 0:
        return np.full(m, float(params.W0))
    pairs = pairs_within(wrap_positions(tissue.Y, tissue.box_length), tissue.box_length, params.r_al)
    c = np.empty(m)
    s = np.empty(m)
    cnt = np.empty(m, np.int64)
    _nematic_sums(np.ascontiguousarray(tissue.theta, np.float64), pairs, c, s, cnt)
    S = np.minimum(np.hypot(c, s) / cnt, 1.0)
    return np.where(cnt >= params.al_min_neighbours, params.W0 + (params.W1 - params.W0) * S, float(params.W0))


def cell_fiber_strength_reference(tissue: Tissue, params: Params) -> np.ndarray:
    """NumPy twin of :func:`cell_fiber_strength` from the full distance matrix."""
    m = tissue.n_fibers
    if params.W_cell_law == "constant" or m == 0:
        return np.full(m, float(params.W0))
    d = minimal_image(tissue.Y[:, None, :] - tissue.Y[None, :, :], tissue.box_length)
    B = np.hypot(d[..., 0], d[..., 1]) <= params.r_al
    z = np.exp(2j * tissue.theta)
    cnt = B.sum(1)
    S = np.minimum(np.abs(B @ z) / cnt, 1.0)
    return np.where(cnt >= params.al_min_neighbours, params.W0 + (params.W1 - params.W0) * S, float(params.W0))
