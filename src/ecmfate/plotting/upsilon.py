"""Figs. 5-8: the global error Upsilon vs P_f, and a map of the outcomes over (nu_f*, P_f).

Upsilon = sqrt((dE/E0)^2 + (dA/A0)^2 + (dN_C/N_C0)^2 + (dN_E/N_E0)^2), dX = X(t_inj + 80 t_ref) - X(t_inj^-)
(paper Sec. 3.3), one value per run, read from the upsilon table (:func:`ecmfate.tables.upsilon_table`:
one row per run and region with columns tissue, chi_l, nu_d, nu_f, P_f, nu_D, seed, region,
upsilon, N_E, n_links, n_links_pre, ...).

Outcome reading of :func:`phase_map`: :func:`ecmfate.outcomes.classify_outcome` on the means over
the seeds of one (tissue, nu_D*, nu_f*, P_f) (:func:`ecmfate.outcomes.outcome_table`), the one rule
shared with the claims report (:mod:`ecmfate.claims`) and the calibration study; the rule and its
reasons are in the docstring of :mod:`ecmfate.outcomes`.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from ..outcomes import (
    OUTCOMES,
    OVERFILL_CELL_RATIO,
    REGENERATION_MAX,
    SCAR_CELL_RATIO,
    SCAR_LINK_RATIO,
    classify_outcome,
    outcome_table,
)
from ..outcomes import _check as _check_table
from .style import fmt_number, nu_f_colours, use_style

__all__ = ["upsilon_vs_Pf", "upsilon_panels", "phase_map", "classify_outcome", "outcome_table", "summarise",
           "REGENERATION_MAX", "SCAR_CELL_RATIO", "SCAR_LINK_RATIO", "OVERFILL_CELL_RATIO", "OUTCOMES"]

_NEEDED = ("nu_f", "P_f", "seed", "upsilon")


# ---------------------------------------------------------------------- data helpers
def _check(df: pd.DataFrame, needed=_NEEDED, region: str | None = None, what="upsilon_vs_Pf") -> pd.DataFrame:
    """The table's rows of ``region`` after checking its columns (:func:`ecmfate.outcomes._check`)."""
    return _check_table(df, needed, region, what)


def summarise(df: pd.DataFrame, by=("nu_f", "P_f")) -> pd.DataFrame:
    """Mean, s.d. (ddof=1, 0 for one seed) and count of non-missing Upsilon over the seeds, per
    ``by`` group (columns ``by`` + mean, sd, n)."""
    by = list(by)
    g = df.groupby(by, sort=True)["upsilon"]
    out = g.agg(mean="mean", sd="std", n="count").reset_index()
    out["sd"] = out["sd"].fillna(0.0)
    return out


def _draw_upsilon(ax, df: pd.DataFrame, legend=True):
    colours = nu_f_colours(df["nu_f"].unique())
    stats = summarise(df)
    for nu_f, colour in colours.items():
        runs = df[np.isclose(df["nu_f"], nu_f)]
        for _, seed_runs in runs.groupby("seed", sort=True):
            s = seed_runs.sort_values("P_f")
            ax.plot(s["P_f"], s["upsilon"], color=colour, lw=0.7, alpha=0.25, marker=".", ms=3, zorder=1)
        st = stats[np.isclose(stats["nu_f"], nu_f)].sort_values("P_f")
        n = int(st["n"].max()) if len(st) else 0
        ax.errorbar(st["P_f"], st["mean"], yerr=st["sd"], color=colour, lw=1.8, marker="o", ms=4.5, capsize=2.5,
                    zorder=3, label=rf"$\nu_f^*={fmt_number(nu_f)}$ ($n={n}$)")
    ax.set_xlabel(r"linking probability of new fibres $P_f$")
    ax.set_ylabel(r"global error $\Upsilon$")
    if legend:
        ax.legend(loc="best", fontsize="small")
    ax.grid(True, alpha=0.3)
    return _top(df, stats)


def _top(df, stats) -> float:
    """Upper end of the Upsilon axis: above every seed and every mean + s.d."""
    vals = np.concatenate([np.asarray(df["upsilon"], float), np.asarray(stats["mean"] + stats["sd"], float)])
    vals = vals[np.isfinite(vals)]
    return 1.08 * float(vals.max()) if vals.size and vals.max() > 0 else 1.0


# -------------------------------------------------------------------------- figures
def upsilon_vs_Pf(df: pd.DataFrame, title: str = "", region: str | None = None) -> Figure:
    """Figs. 5-7: Upsilon vs P_f, one curve per nu_f* (0.25 blue, 1 red, 2 green, others further
    colours), mean +- s.d. over the seeds (error bars) with each seed as a faint line.

    ``df``: one row per run with columns nu_f, P_f, seed, upsilon (and region: filtered to
    ``region``, which is required if the table holds several)."""
    use_style()
    df = _check(df, region=region)
    if "tissue" in df.columns and df["tissue"].nunique() > 1:
        raise ValueError(f"upsilon_vs_Pf: one tissue per figure, got {sorted(df['tissue'].unique())} "
                         "(use upsilon_panels)")
    fig = Figure(figsize=(5.2, 3.9), layout="constrained")
    ax = fig.add_subplot()
    ax.set_ylim(0, _draw_upsilon(ax, df))
    if title:
        ax.set_title(title)
    return fig


def upsilon_panels(df_by_panel: Mapping[str, pd.DataFrame], suptitle: str = "", region: str | None = None) -> Figure:
    """Fig. 8: one Upsilon-vs-P_f panel (as :func:`upsilon_vs_Pf`) per entry, titled by its key
    (e.g. "(A) chi_l = 0.1, nu_d = 1e-3"), sharing the Upsilon axis."""
    use_style()
    if not df_by_panel:
        raise ValueError("upsilon_panels needs at least one panel")
    n = len(df_by_panel)
    fig = Figure(figsize=(4.4 * n, 3.9), layout="constrained")
    axes = fig.subplots(1, n, sharey=True, squeeze=False)[0]
    top = 0.0
    for i, (ax, (name, df)) in enumerate(zip(axes, df_by_panel.items())):
        top = max(top, _draw_upsilon(ax, _check(df, region=region, what="upsilon_panels"), legend=(i == 0)))
        ax.set_title(name)
        if i:
            ax.set_ylabel("")
    axes[0].set_ylim(0, top)  # shared: one scale for every panel, set once all data are known
    if suptitle:
        fig.suptitle(suptitle)
    return fig


# ------------------------------------------------------------------ outcome reading
# classify_outcome and outcome_table live in ecmfate.outcomes (one rule for the phase map and the
# claims report); imported above and re-exported here.


_SHORT = {"regeneration": "regeneration", "unstructured": "unstructured", "overfilled": "overfilled", "scar": "scar",
          "n/a": "n/a"}


def phase_map(table: pd.DataFrame, region: str | None = None, **rule) -> Figure:
    """Beyond the paper: heat maps of the mean Upsilon over (nu_f*, P_f), one per tissue
    (columns) and nu_D* (rows), each cell annotated with its mean Upsilon and its reading
    "regeneration" / "unstructured" / "overfilled" / "scar" (:func:`classify_outcome`, rule in the module
    docstring; ``rule`` overrides its thresholds). ``table``: the upsilon table."""
    use_style()
    out = outcome_table(table, region=region, **rule)
    if out.empty:
        raise ValueError("phase_map: the table has no runs")
    tissues = list(dict.fromkeys(out["tissue"]))
    nu_Ds = sorted(out["nu_D"].unique())
    vmax = max(2.0, float(np.nanmax(out["upsilon"]))) if np.isfinite(out["upsilon"]).any() else 2.0
    nf_all = sorted(out["nu_f"].unique())
    pf_all = sorted(out["P_f"].unique())
    w = 1.0 + 0.62 * len(pf_all)
    h = 0.9 + 0.5 * len(nf_all)
    fig = Figure(figsize=(w * len(tissues) + 1.2, h * len(nu_Ds) + 1.2), layout="constrained")
    axes = fig.subplots(len(nu_Ds), len(tissues), squeeze=False)
    import matplotlib as mpl

    cmap = mpl.colormaps["viridis"].with_extremes(bad="#bbbbbb")
    im = None
    for r, nu_D in enumerate(nu_Ds):
        for c, tissue in enumerate(tissues):
            ax = axes[r, c]
            sub = out[(out["tissue"] == tissue) & np.isclose(out["nu_D"], nu_D)]
            M = np.full((len(nf_all), len(pf_all)), np.nan)
            lab = np.full(M.shape, "", dtype=object)
            for _, row in sub.iterrows():
                i = nf_all.index(row["nu_f"])
                j = pf_all.index(row["P_f"])
                M[i, j] = row["upsilon"]
                lab[i, j] = row["outcome"]
            im = ax.imshow(np.ma.masked_invalid(M), origin="lower", cmap=cmap, vmin=0, vmax=vmax, aspect="auto")
            for i in range(M.shape[0]):
                for j in range(M.shape[1]):
                    if not lab[i, j]:
                        continue
                    val = "" if not np.isfinite(M[i, j]) else f"{M[i, j]:.2f}\n"
                    dark = np.isfinite(M[i, j]) and M[i, j] > 0.6 * vmax
                    ax.text(j, i, val + _SHORT[lab[i, j]], ha="center", va="center", fontsize=6.5,
                            color="black" if dark else "white", fontweight="bold" if lab[i, j] == "scar" else None)
            ax.set_xticks(range(len(pf_all)), [f"{v:g}" for v in pf_all])
            ax.set_yticks(range(len(nf_all)), [f"{v:g}" for v in nf_all])
            if r == len(nu_Ds) - 1:
                ax.set_xlabel(r"$P_f$")
            if c == 0:
                ax.set_ylabel(r"$\nu_f^*$")
            head = str(tissue)
            if "chi_l" in table.columns and "nu_d" in table.columns:
                ref = table[table["tissue"] == tissue].iloc[0]
                head += rf" ($\chi_\ell={fmt_number(ref['chi_l'])}$, $\nu_d={fmt_number(ref['nu_d'])}$)"
            ax.set_title(head + "\n" + rf"$\nu_D^*={fmt_number(nu_D)}$", fontsize="small")
    fig.colorbar(im, ax=axes, shrink=0.8, label=r"mean $\Upsilon$ over the seeds")
    rm = rule.get("regeneration_max", REGENERATION_MAX)
    sc = rule.get("scar_cell_ratio", SCAR_CELL_RATIO)
    sl = rule.get("scar_link_ratio", SCAR_LINK_RATIO)
    ov = rule.get("overfill_cell_ratio", OVERFILL_CELL_RATIO)
    fig.suptitle(rf"Outcome map: regeneration if $\Upsilon<{rm:g}$; scar if $\Upsilon\geq{rm:g}$, "
                 rf"$N_E\leq{sc:g}$ and links/links$_{{pre}}\geq{sl:g}$; overfilled if $N_E\geq{ov:g}$; "
                 "otherwise unstructured", fontsize="small")
    return fig
