"""Run diagnostics: what happens in the wound band and in the intact band, step by step.

For every recorded time step the protocols (:mod:`ecmfate.protocols`) add to the run's time
series, for each band ``b`` in :data:`BANDS`:

* ``b_n_cells``, ``b_n_fibers``, ``b_n_links``, ``b_n_signals``: agents of the band (cells and
  fibres by their centre, links by their attachment point, as the quantifiers count them);
* ``b_link_fraction``: links / (links + unlinked crossing pairs) in the band, the quantifiers'
  link fraction (:func:`ecmfate.quantifiers.crossing_points`);
* ``b_psi_rho_l``, ``b_psi_rho_R``, ``b_psi_rho``: the three gating factors of nu_a(X)
  (:func:`ecmfate.fields.nu_a_factors`: psi((1 - 2 rho_l/rho_s)/h_s), psi((1 - 2 rho_R/rho_s)/h_s),
  psi((2 rho/rho_s - 1)/h_s)) averaged over the PIC nodes of the band, and ``b_nu_a`` the mean of
  nu_a(X) itself (the product, times nu_a*, averaged node by node).

The wound band is the injured band |x| <= x_max/2 of :func:`ecmfate.quantifiers.region_mask`
(region "wound", the same set :func:`ecmfate.events.injure` empties); the intact band is the
rest of Omega. The gating factors are read from the fields the time step already computed
(at the start of the step, the ones the insemination used); the counts from the state at the
end of the step. Nothing is computed on steps that are not recorded.
"""

from __future__ import annotations

import numpy as np

from .fields import Fields, cell_fields, compute_fields, nu_a_factors, psi
from .params import Params
from .quantifiers import crossing_points, region_mask
from .state import Tissue

__all__ = ["BANDS", "DIAGNOSTIC_COLUMNS", "INT_COLUMNS", "band_row", "node_band_masks", "band_masks",
           "nu_a_maps", "diagnostic_series", "link_excess", "nu_a_link_bound"]

BANDS = ("wound", "intact")
_QUANTITIES = ("n_cells", "n_fibers", "n_links", "n_signals", "link_fraction", "psi_rho_l", "psi_rho_R", "psi_rho",
               "nu_a")
#: Time-series columns added by :func:`band_row`, in order.
DIAGNOSTIC_COLUMNS = tuple(f"{b}_{q}" for b in BANDS for q in _QUANTITIES)
#: The integer-valued ones.
INT_COLUMNS = tuple(f"{b}_{q}" for b in BANDS for q in ("n_cells", "n_fibers", "n_links", "n_signals"))


def band_masks(P, box_length: float) -> dict[str, np.ndarray]:
    """{band: mask} of points: "wound" = region "wound" of the quantifiers, "intact" = the rest."""
    w = region_mask(P, box_length, "wound")
    return {"wound": w, "intact": ~w}


def node_band_masks(fields: Fields) -> dict[str, np.ndarray]:
    """{band: (n, n) mask} of the PIC nodes (x_i, y_j) in each band."""
    x = fields.node_coordinates()
    nodes = np.stack(np.meshgrid(x, x, indexing="ij"), axis=-1).reshape(-1, 2)
    return {b: m.reshape(fields.n, fields.n) for b, m in band_masks(nodes, fields.box_length).items()}


def nu_a_maps(fields: Fields, params: Params) -> dict[str, np.ndarray]:
    """Nodal maps of nu_a(X) and its three factors from the fields nu_a reads (:func:`cell_fields`):
    keys psi_rho_l, psi_rho_R, psi_rho, nu_a; arrays (n, n) indexed [i, j] at (x_i, y_j)."""
    cf = cell_fields(fields, params)
    f_l, f_R, f_rho = nu_a_factors(cf.rho, cf.rho_l, cf.rho_R, params)
    return {"psi_rho_l": f_l, "psi_rho_R": f_R, "psi_rho": f_rho, "nu_a": params.nu_a * f_l * f_R * f_rho}


def band_row(tissue: Tissue, fields: Fields | None, params: Params) -> dict:
    """The :data:`DIAGNOSTIC_COLUMNS` of one recorded step (``fields`` None: computed from ``tissue``)."""
    if fields is None:
        fields = compute_fields(tissue, params)
    L = tissue.box_length
    maps = nu_a_maps(fields, params)
    nodes = node_band_masks(fields)
    cells = band_masks(tissue.X, L)
    fibres = band_masks(tissue.Y, L)
    links = band_masks(tissue.link_points(), L)
    signals = band_masks(tissue.Z, L)
    cross = band_masks(crossing_points(tissue, params), L)
    out = {}
    for b in BANDS:
        nl, nx = int(links[b].sum()), int(cross[b].sum())
        out[f"{b}_n_cells"] = int(cells[b].sum())
        out[f"{b}_n_fibers"] = int(fibres[b].sum())
        out[f"{b}_n_links"] = nl
        out[f"{b}_n_signals"] = int(signals[b].sum())
        out[f"{b}_link_fraction"] = nl / (nl + nx) if nl + nx else 0.0
        m = nodes[b]
        for q in ("psi_rho_l", "psi_rho_R", "psi_rho", "nu_a"):
            out[f"{b}_{q}"] = float(maps[q][m].mean()) if m.any() else float("nan")
    return out


def diagnostic_series(timeseries: dict) -> dict[str, np.ndarray]:
    """The diagnostic columns (and t) of a run's time series; ValueError naming the missing ones
    (a file written before the diagnostics existed)."""
    missing = [c for c in ("t", *DIAGNOSTIC_COLUMNS) if c not in timeseries]
    if missing:
        raise ValueError(f"the time series lack the diagnostic column(s) {missing[:4]}"
                         f"{' ...' if len(missing) > 4 else ''}: rerun the simulation with this ecmfate version")
    return {c: np.asarray(timeseries[c]) for c in ("t", *DIAGNOSTIC_COLUMNS)}


def link_excess(n_fibers, n_links, area: float):
    """Delta = rho_l - rho of a region from its fibres' links alone (paper, "PIC method": a cell
    weighs 1 in rho and in rho_l, fibre k weighs 1/5 in rho and N_k/5 in rho_l, N_k its number of
    links, and sum_k N_k = 2 n_links): Delta = (2 n_links - n_fibers) / (5 area), whatever the cells.
    Arrays are accepted (time series)."""
    if area <= 0:
        raise ValueError(f"link_excess: the region's area must be > 0, got {area}")
    return (2.0 * np.asarray(n_links, float) - np.asarray(n_fibers, float)) / (5.0 * area)


def nu_a_link_bound(delta, params: Params):
    """Upper bound on nu_a(X) / nu_a* where rho_l - rho = delta (:func:`link_excess`):

        psi((1 - 2 rho_l/rho_s)/h_s) psi((1 - 2 rho_R/rho_s)/h_s) psi((2 rho/rho_s - 1)/h_s)
            <= psi(-delta / (rho_s h_s))^2 .

    The first and last arguments a, b sum to -2 delta/(rho_s h_s) for every rho; log psi is concave,
    so psi(a) psi(b) is largest at a = b; the rho_R factor is at most 1. The bound holds point by
    point with the local excess delta(X) = rho_l(X) - rho(X); from a region's counts
    (:func:`link_excess`) it is the value at the region's mean densities, which the nodes see when
    the fields are smooth on the region's scale. Where diamonds fill space uniformly (every element
    has two links: delta = n_fibers/(5 area) > 0) it is tiny, e.g. delta = 0.17 gives 1.2e-6 at
    rho_s = 0.5, h_s = 0.1 (docs/model.md sec. 6.5)."""
    return psi(-np.asarray(delta, float) / (params.rho_s * params.h_s)) ** 2
