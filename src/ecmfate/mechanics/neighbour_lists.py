"""Verlet neighbour lists shared by the energy, the constraint projections and the minimiser
(cell-fibre, fibre-fibre and cell-cell candidate pairs; see :class:`NeighbourLists`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..neighbours import cross_pairs_within, pairs_within
from ..params import Params
from ..state import Tissue, wrap_positions
from .periodic import image


def _reach_cf(params: Params, R_max_now: float) -> float:
    """Half the major axis of the (smoothed) cell-fibre support, (g(d0 + R) + delta)/2: no
    interaction beyond it."""
    return 0.5 * (params.g(params.d0 + R_max_now) + params.solver_kink_smoothing)


def _reach_ff(params: Params) -> float:
    return 0.5 * (params.g(2.0 * params.d0) + params.solver_kink_smoothing)


@njit(cache=True)
def _max_displacement(P, Pref, L):
    """max_i |P_i - Pref_i| (minimal image)."""
    best = 0.0
    for i in range(P.shape[0]):
        dx = P[i, 0] - Pref[i, 0]
        dy = P[i, 1] - Pref[i, 1]
        dx = image(dx, L)
        dy = image(dy, L)
        d2 = dx * dx + dy * dy
        if d2 > best:
            best = d2
    return math.sqrt(best)


@njit(cache=True)
def _drift(X, X_ref, Y, Y_ref, R, L):
    """(max cell displacement, max fibre displacement, max radius): what :meth:`NeighbourLists.is_valid`
    tests, in one call."""
    r_max = 0.0
    for i in range(R.shape[0]):
        r_max = max(r_max, R[i])
    return _max_displacement(X, X_ref, L), _max_displacement(Y, Y_ref, L), r_max


def max_displacement_reference(P, Pref, L):
    """NumPy twin of :func:`_max_displacement`."""
    from ..state import minimal_image

    d = minimal_image(np.asarray(P, float) - Pref, L)
    return float(np.hypot(d[:, 0], d[:, 1]).max(initial=0.0))


def _sorted_pairs(p: np.ndarray, n_second: int) -> np.ndarray:
    if len(p) == 0:
        return np.zeros((0, 2), np.int64)
    key = p[:, 0] * np.int64(max(n_second, 1)) + p[:, 1]
    return np.ascontiguousarray(p[np.argsort(key, kind="stable")])


@dataclass
class NeighbourLists:
    """Verlet lists of candidate pairs, built with cut-off = support reach + skin.

    * ``cell_fibre`` (p, 2): (i, k) with |X_i - Y_k| <= (g(d0 + R_max) + delta)/2 + skin;
    * ``fibre_fibre`` (q, 2): (k, f), k < f, with |Y_k - Y_f| <= (g(2 d0) + delta)/2 + skin;
    * ``cell_cell`` (r, 2): (i, j), i < j, with |X_i - X_j| <= 2 R_max + skin;

    where R_max is the largest radius at build time and delta = params.solver_kink_smoothing
    (the support of the smoothed terms is at most delta larger in d). Each list is sorted
    lexicographically. The lists stay valid (contain every pair that can interact) while
    ``dX + dY + growth of the cell-fibre reach <= skin``, ``2 dY <= skin`` and
    ``2 dX + 2 growth of R_max <= skin`` (dX, dY the largest cell / fibre displacement since the
    build); :func:`update_neighbour_lists` rebuilds them when that fails. ``rebuilds`` counts
    the builds.

    The object also carries the warm start of :func:`relax`: the link multipliers (``solver_mu``,
    keyed by the link pairs), the L-BFGS memory and its scale (``solver_history``, ``solver_gamma``)
    and the link clusters (``solver_clusters``).
    """

    cell_fibre: np.ndarray
    fibre_fibre: np.ndarray
    cell_cell: np.ndarray
    X_ref: np.ndarray
    Y_ref: np.ndarray
    R_ref_max: float
    box_length: float
    key: tuple
    rebuilds: int = 1
    solver_mu: tuple = field(default_factory=lambda: (np.zeros((0, 2), np.int64), np.zeros((0, 2))), repr=False)
    solver_history: tuple = field(default=((0, 0, b"", b""), ()), repr=False)
    solver_gamma: float = 0.0
    solver_clusters: tuple = field(default=(None,), repr=False)  # (key, order, starts, fc): minimiser._clusters
    _ff_links: np.ndarray = field(default=None, repr=False)
    _ff_on: np.ndarray = field(default=None, repr=False)

    @property
    def n_terms(self) -> int:
        """Elementary potential evaluations per energy call: one per cell-fibre candidate pair,
        two per fibre-fibre candidate pair."""
        return len(self.cell_fibre) + 2 * len(self.fibre_fibre)

    def is_valid(self, X, Y, R, box_length, params: Params) -> bool:
        if (len(X) != len(self.X_ref) or len(Y) != len(self.Y_ref) or box_length != self.box_length
                or _params_key(params) != self.key):
            return False
        skin = params.neighbour_skin
        dx, dy, r_now = _drift(X, self.X_ref, Y, self.Y_ref, R, box_length)
        grow = max(0.0, r_now - self.R_ref_max)
        grow_cf = max(0.0, _reach_cf(params, r_now) - _reach_cf(params, self.R_ref_max))
        return dx + dy + grow_cf <= skin and 2.0 * dy <= skin and 2.0 * (dx + grow) <= skin

    def fibre_fibre_active(self, pairs: np.ndarray, repel_linked: bool) -> np.ndarray:
        """uint8 mask over ``fibre_fibre``: 0 for linked pairs when ``repel_linked`` is False."""
        if repel_linked or len(pairs) == 0:
            if self._ff_on is None or len(self._ff_on) != len(self.fibre_fibre) or self._ff_links is not None:
                self._ff_on = np.ones(len(self.fibre_fibre), np.uint8)
                self._ff_links = None
            return self._ff_on
        if self._ff_links is not None and np.array_equal(self._ff_links, pairs) \
                and len(self._ff_on) == len(self.fibre_fibre):
            return self._ff_on
        n = np.int64(max(len(self.Y_ref), 1))
        lk = pairs[:, 0] * n + pairs[:, 1]
        fk = self.fibre_fibre[:, 0] * n + self.fibre_fibre[:, 1]
        self._ff_on = (~np.isin(fk, lk)).astype(np.uint8)
        self._ff_links = pairs.copy()
        return self._ff_on


def _params_key(params: Params) -> tuple:
    return (params.L_f, params.d0, params.neighbour_skin, params.solver_kink_smoothing)


def _build_arrays(X, Y, R, L, params: Params):
    skin = params.neighbour_skin
    r_max = float(R.max()) if len(R) else 0.0
    Xw = wrap_positions(X, L)
    Yw = wrap_positions(Y, L)
    n, m = len(X), len(Y)
    cf = (cross_pairs_within(Xw, Yw, L, _reach_cf(params, r_max) + skin) if n and m
          else np.zeros((0, 2), np.int64))
    ff = pairs_within(Yw, L, _reach_ff(params) + skin) if m > 1 else np.zeros((0, 2), np.int64)
    cc = pairs_within(Xw, L, 2.0 * r_max + skin) if n > 1 else np.zeros((0, 2), np.int64)
    return _sorted_pairs(cf, m), _sorted_pairs(ff, m), _sorted_pairs(cc, n), Xw, Yw, r_max


def build_neighbour_lists(tissue: Tissue, params: Params) -> NeighbourLists:
    """Verlet lists for ``tissue`` (see :class:`NeighbourLists`), from the cell lists of
    :func:`ecmfate.neighbours.pairs_within` / :func:`~ecmfate.neighbours.cross_pairs_within`."""
    cf, ff, cc, Xw, Yw, r_max = _build_arrays(tissue.X, tissue.Y, tissue.R, tissue.box_length, params)
    return NeighbourLists(cf, ff, cc, Xw.copy(), Yw.copy(), r_max, tissue.box_length, _params_key(params))


def _rebuild(nl: NeighbourLists, X, Y, R, L, params: Params) -> None:
    cf, ff, cc, Xw, Yw, r_max = _build_arrays(X, Y, R, L, params)
    nl.cell_fibre, nl.fibre_fibre, nl.cell_cell = cf, ff, cc
    nl.X_ref, nl.Y_ref, nl.R_ref_max = Xw.copy(), Yw.copy(), r_max
    nl.box_length, nl.key = L, _params_key(params)
    nl.rebuilds += 1
    nl._ff_links = None
    nl._ff_on = None


def update_neighbour_lists(nl: NeighbourLists | None, tissue: Tissue, params: Params) -> NeighbourLists:
    """Return ``nl`` if still valid for ``tissue``, else rebuild it in place (or build a new one
    when ``nl`` is None). ``nl.rebuilds`` counts the builds."""
    if nl is None:
        return build_neighbour_lists(tissue, params)
    if not nl.is_valid(tissue.X, tissue.Y, tissue.R, tissue.box_length, params):
        _rebuild(nl, tissue.X, tissue.Y, tissue.R, tissue.box_length, params)
    return nl
