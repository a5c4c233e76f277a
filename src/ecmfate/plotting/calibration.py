"""The calibration study at a glance: results/calibration/summary.{pdf,png}.

Left: a variant x case map of the mean Upsilon, each cell annotated with Upsilon and the outcome
(:func:`ecmfate.outcomes.classify_outcome`, the phase figure's rule). Right: the homeostasis of each
variant, per tissue: E, N_C and link fraction in the region just before the cut and the cell count
of the whole domain (mean +- s.d. over the seeds), with the paper's targets as grey lines (E 0.6 and
N_C 10 from the normalisations E0 and N_C0, link fraction 0.40 regular / 0.35 dynamic, N_a 190).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from .style import use_style

__all__ = ["calibration_figure"]

_HOM = [("E_pre", "E before the cut", [0.6]), ("N_C_pre", r"$N_C$ before the cut", [10.0]),
        ("link_fraction_pre", "link fraction before the cut", [0.35, 0.40]),
        ("n_cells_pre_domain", r"cells before the cut ($N_a$, domain)", [190.0])]
_MARKERS = ("o", "s", "^", "D", "v")


def calibration_figure(summary: pd.DataFrame, title: str = "") -> Figure:
    """The figure of the module docstring from :func:`ecmfate.calibration.summary_table`."""
    use_style()
    if summary.empty:
        raise ValueError("calibration_figure: the summary has no rows")
    variants = list(dict.fromkeys(summary["variant"]))
    cases = list(dict.fromkeys(summary["case"]))
    tissues = list(dict.fromkeys(summary["tissue"]))
    h = 1.2 + 0.42 * len(variants)
    fig = Figure(figsize=(9.5 + 1.1 * len(cases), max(h, 5.0)), layout="constrained")
    grid = fig.add_gridspec(4, 2, width_ratios=[1.2 * len(cases), 5.0])
    ax = fig.add_subplot(grid[:, 0])
    M = np.full((len(variants), len(cases)), np.nan)
    for r in summary.itertuples():
        M[variants.index(r.variant), cases.index(r.case)] = r.upsilon
    vmax = max(2.0, float(np.nanmax(M))) if np.isfinite(M).any() else 2.0
    im = ax.imshow(np.ma.masked_invalid(M), cmap="viridis", vmin=0, vmax=vmax, aspect="auto")
    for r in summary.itertuples():
        i, j = variants.index(r.variant), cases.index(r.case)
        dark = np.isfinite(r.upsilon) and r.upsilon > 0.6 * vmax
        ax.text(j, i, f"{r.upsilon:.2f}\n{r.outcome}", ha="center", va="center", fontsize=6.5,
                color="black" if dark else "white")
    ax.set_xticks(range(len(cases)), cases, rotation=30, ha="right")
    ax.set_yticks(range(len(variants)), [f"{v} (n={int(summary[summary.variant == v]['n_seeds'].max())})"
                                         for v in variants])
    region = summary["region"].iloc[0] if "region" in summary.columns else "wound"
    ax.set_title(rf"mean $\Upsilon$ ({region}) and outcome", fontsize="medium")
    fig.colorbar(im, ax=ax, shrink=0.6, label=r"mean $\Upsilon$")
    hom = summary.drop_duplicates(["variant", "tissue"])
    y = np.arange(len(variants))
    for k, (col, label, targets) in enumerate(_HOM):
        a = fig.add_subplot(grid[k, 1])
        for t_i, tissue in enumerate(tissues):
            sub = hom[hom["tissue"] == tissue].set_index("variant").reindex(variants)
            a.errorbar(sub[col], y + 0.12 * (t_i - (len(tissues) - 1) / 2), xerr=sub[f"{col}_sd"], ls="none",
                       marker=_MARKERS[t_i % len(_MARKERS)], ms=3.5, capsize=1.5, label=tissue)
        for tv in targets:
            a.axvline(tv, color="0.6", lw=0.8, ls="--")
        a.set_yticks(y, variants if k == 0 else [""] * len(variants), fontsize="x-small")
        a.invert_yaxis()
        a.set_title(label, fontsize="small")
        a.grid(True, axis="x", alpha=0.3)
        if k == 0:
            a.legend(fontsize="x-small", ncols=len(tissues), loc="lower right")
    if title:
        fig.suptitle(title)
    return fig
