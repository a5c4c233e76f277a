"""Tables of the calibration study (config/calibration.yaml, workflow/rules/calibration.smk).

:func:`runs_table` gathers the quantifier CSVs of the study into one row per run and region (the
columns of :func:`ecmfate.tables.upsilon_table` plus ``variant`` and ``case``); :func:`summary_table`
reduces it to one row per variant and case: the outcome read by :func:`ecmfate.outcomes.outcome_table`
(the rule of the phase figure and the claims), Upsilon, N_E and the link ratio (mean and s.d. over the
seeds, in the study's region), and the homeostasis the case started from: E, N_C and link fraction
in the region just before the cut, and the cell count of the whole domain (N_a), mean and s.d. over
the seeds.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from .outcomes import outcome_table
from .tables import upsilon_table

__all__ = ["runs_table", "summary_table", "SUMMARY_COLUMNS"]

SUMMARY_COLUMNS = [
    "variant", "case", "tissue", "nu_f", "P_f", "nu_D", "n_seeds", "outcome", "upsilon", "upsilon_sd", "N_E", "N_E_sd",
    "link_ratio", "link_ratio_sd", "E_pre", "E_pre_sd", "N_C_pre", "N_C_pre_sd", "link_fraction_pre",
    "link_fraction_pre_sd", "n_cells_pre_domain", "n_cells_pre_domain_sd", "region", "overrides", "note",
]


def runs_table(runs: Sequence[Mapping]) -> pd.DataFrame:
    """One row per run and region: ``variant``, ``case`` and the upsilon-table columns. Each run is
    a mapping with the keys of :func:`ecmfate.tables.upsilon_table` plus ``variant`` and ``case``."""
    frames = []
    for r in runs:
        missing = [k for k in ("variant", "case") if k not in r]
        if missing:
            raise ValueError(f"calibration run {dict(r)!r} lacks key(s) {missing}")
        t = upsilon_table([r])
        t.insert(0, "case", str(r["case"]))
        t.insert(0, "variant", str(r["variant"]))
        frames.append(t)
    if not frames:
        raise ValueError("the calibration study has no runs")
    return pd.concat(frames, ignore_index=True)


def _sd(s: pd.Series) -> float:
    return float(s.std(ddof=1)) if s.count() > 1 else 0.0


def summary_table(runs: pd.DataFrame, region: str = "wound", overrides: Mapping | None = None,
                  notes: Mapping | None = None) -> pd.DataFrame:
    """One row per (variant, case), in the order of ``runs`` (columns :data:`SUMMARY_COLUMNS`)."""
    overrides, notes = overrides or {}, notes or {}
    reg = runs[runs["region"] == region]
    dom = runs[runs["region"] == "domain"]
    if reg.empty:
        raise ValueError(f"the calibration runs have no rows for region {region!r}")
    rows = []
    for (variant, case), grp in reg.groupby(["variant", "case"], sort=False):
        o = outcome_table(grp).iloc[0]
        d = dom[(dom["variant"] == variant) & (dom["case"] == case)]["n_cells_pre"]
        first = grp.iloc[0]
        rows.append({
            "variant": variant, "case": case, "tissue": first["tissue"], "nu_f": first["nu_f"], "P_f": first["P_f"],
            "nu_D": first["nu_D"], "n_seeds": int(grp["seed"].nunique()), "outcome": o["outcome"],
            "upsilon": o["upsilon"], "upsilon_sd": o["upsilon_sd"], "N_E": o["N_E"], "N_E_sd": o["N_E_sd"],
            "link_ratio": o["link_ratio"], "link_ratio_sd": o["link_ratio_sd"],
            "E_pre": float(grp["E_pre"].mean()), "E_pre_sd": _sd(grp["E_pre"]),
            "N_C_pre": float(grp["N_C_pre"].mean()), "N_C_pre_sd": _sd(grp["N_C_pre"]),
            "link_fraction_pre": float(grp["link_fraction_pre"].mean()),
            "link_fraction_pre_sd": _sd(grp["link_fraction_pre"]),
            "n_cells_pre_domain": float(d.mean()) if len(d) else np.nan,
            "n_cells_pre_domain_sd": _sd(d) if len(d) else np.nan,
            "region": region,
            "overrides": " ".join(f"{k}={v}" for k, v in sorted((overrides.get(variant) or {}).items())),
            "note": notes.get(variant, ""),
        })
    return pd.DataFrame(rows, columns=SUMMARY_COLUMNS)
