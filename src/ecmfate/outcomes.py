"""How an outcome is read: regeneration, unstructured or scar (one rule, used by the phase map
:func:`ecmfate.plotting.upsilon.phase_map` and the claims report :mod:`ecmfate.claims`).

After the three final states of the paper's Sec. 3.3 / Discussion: (i) regeneration: "same number
of adipocytes and lobule-like clusters" = low Upsilon; (iii) scar: "the injured zone is filled with
highly interconnected ... fibers with very few adipocytes" = large Upsilon with a cell deficit and a
dense linked network; (ii) unstructured: the remaining large-Upsilon states ("same number of
cells, no organisation"). On the means over the seeds of one (tissue, nu_D*, nu_f*, P_f):

* **regeneration** if Upsilon < ``regeneration_max`` (default 1: the normalisations E0, A0, N_C0,
  N_E0 are "the difference of the quantifiers between a regular tissue and a scar", so Upsilon < 1
  means the final tissue is closer to the pre-injury one than one regular-to-scar difference in
  any single quantifier; it also implies |N_E - 1| < N_E0 = 0.2, the same number of cells to 20 %);
* otherwise **scar** if N_E <= ``scar_cell_ratio`` (default 0.8 = 1 - N_E0: at least a 20 % cell
  deficit) and n_links / n_links_pre >= ``scar_link_ratio`` (default 1: at least as many links
  in the region as before the injury, i.e. a network at least as interconnected);
* otherwise **overfilled** if N_E >= ``overfill_cell_ratio`` (default 1.2 = 1 + N_E0: at least a
  20 % cell excess, the mirror of the scar's deficit). The paper's unstructured tissue has "the same
  number of cells as before injury"; a wound that refills to 1.5 or 2 times its old cell count is
  neither that nor a scar, and the paper has no word for it, so it gets its own class rather than
  being counted as unstructured;
* otherwise **unstructured**.
"""

from __future__ import annotations

import math

import pandas as pd

__all__ = ["classify_outcome", "outcome_table", "rule_text", "REGENERATION_MAX", "SCAR_CELL_RATIO",
           "SCAR_LINK_RATIO", "OVERFILL_CELL_RATIO", "OUTCOMES"]

REGENERATION_MAX = 1.0
SCAR_CELL_RATIO = 0.8
SCAR_LINK_RATIO = 1.0
OVERFILL_CELL_RATIO = 1.2
OUTCOMES = ("regeneration", "unstructured", "overfilled", "scar")


def _check(df: pd.DataFrame, needed, region: str | None = None, what="outcome_table") -> pd.DataFrame:
    missing = [c for c in needed if c not in df.columns]
    if missing:
        raise ValueError(f"{what}: the table lacks column(s) {missing} (has {list(df.columns)})")
    if "region" in df.columns:
        if region is not None:
            df = df[df["region"] == region]
        elif df["region"].nunique() > 1:
            raise ValueError(f"{what}: the table mixes regions {sorted(df['region'].unique())}; pass region=")
    return df


def rule_text(regeneration_max: float = REGENERATION_MAX, scar_cell_ratio: float = SCAR_CELL_RATIO,
              scar_link_ratio: float = SCAR_LINK_RATIO, overfill_cell_ratio: float = OVERFILL_CELL_RATIO) -> str:
    """The rule in one plain-text line (for tables and reports)."""
    return (f"regeneration if mean Upsilon < {regeneration_max:g}; otherwise scar if mean N_E <= {scar_cell_ratio:g} "
            f"and mean links/links_pre >= {scar_link_ratio:g}; otherwise overfilled if mean N_E >= "
            f"{overfill_cell_ratio:g}; otherwise unstructured")


def classify_outcome(upsilon: float, N_E: float, link_ratio: float, regeneration_max: float = REGENERATION_MAX,
                     scar_cell_ratio: float = SCAR_CELL_RATIO, scar_link_ratio: float = SCAR_LINK_RATIO,
                     overfill_cell_ratio: float = OVERFILL_CELL_RATIO) -> str:
    """The reading of one (mean) outcome: "regeneration", "scar", "overfilled", "unstructured", or
    "n/a" when Upsilon is missing (rule in the module docstring). ``N_E`` = n_cells / n_cells_pre and
    ``link_ratio`` = n_links / n_links_pre in the region; a missing value fails its test."""
    if upsilon is None or not math.isfinite(upsilon):
        return "n/a"
    if upsilon < regeneration_max:
        return "regeneration"
    known = N_E is not None and math.isfinite(N_E)
    cells_lost = known and N_E <= scar_cell_ratio
    linked = link_ratio is not None and math.isfinite(link_ratio) and link_ratio >= scar_link_ratio
    if cells_lost and linked:
        return "scar"
    return "overfilled" if known and N_E >= overfill_cell_ratio else "unstructured"


def outcome_table(table: pd.DataFrame, region: str | None = None, **rule) -> pd.DataFrame:
    """Means over the seeds per (tissue, nu_D, nu_f, P_f) of Upsilon, N_E and the link ratio
    n_links/n_links_pre, with the reading of :func:`classify_outcome` (column ``outcome``)."""
    needed = ("tissue", "nu_D", "nu_f", "P_f", "seed", "upsilon", "N_E", "n_links", "n_links_pre")
    table = _check(table, needed=needed, region=region, what="outcome_table")
    t = table.copy()
    # pandas division: x/0 = inf, 0/0 = NaN (no pre-injury links in the region)
    t["link_ratio"] = t["n_links"].astype(float) / t["n_links_pre"].astype(float)
    keys = ["tissue", "nu_D", "nu_f", "P_f"]
    order = {name: i for i, name in enumerate(dict.fromkeys(t["tissue"]))}
    g = t.groupby(keys, sort=False).agg(upsilon=("upsilon", "mean"), upsilon_sd=("upsilon", "std"),
                                        N_E=("N_E", "mean"), N_E_sd=("N_E", "std"),
                                        link_ratio=("link_ratio", "mean"), link_ratio_sd=("link_ratio", "std"),
                                        n=("upsilon", "count")).reset_index()
    for c in ("upsilon_sd", "N_E_sd", "link_ratio_sd"):  # one seed: s.d. 0
        g[c] = g[c].fillna(0.0)
    g["outcome"] = [classify_outcome(u, ne, lr, **rule) for u, ne, lr in zip(g["upsilon"], g["N_E"], g["link_ratio"])]
    g["_o"] = g["tissue"].map(order)
    return g.sort_values(["_o", "nu_D", "nu_f", "P_f"]).drop(columns="_o").reset_index(drop=True)
