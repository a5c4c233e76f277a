"""The diagnostic figure of one run: why a run ends where it does.

Rows 1-2: time series of the wound band (solid) and the intact band (dashed) from the run's
HDF5 time series (:mod:`ecmfate.diagnostics`): cells, fibres, links, signals, link fraction,
the three gating factors of nu_a(X) and nu_a(X) itself, averaged over the band's PIC nodes.
Row 3: maps of nu_a(X) and its factors, and rho, at the end of the homeostasis (the pre-injury
snapshot of a reconstruction file, the last snapshot of a homeostasis file), computed from the
stored tissue with the run's parameters.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from matplotlib.figure import Figure

from ..diagnostics import BANDS, diagnostic_series, link_excess, nu_a_link_bound, nu_a_maps
from ..fields import compute_fields
from ..params import Params
from ..state import Tissue
from .style import use_style

__all__ = ["diagnostic_figure", "homeostasis_end"]

_BAND_STYLE = {"wound": dict(color="tab:red", ls="-"), "intact": dict(color="tab:blue", ls="--")}
_SERIES = [
    ("n_cells", "cells"), ("n_fibers", "fibres"), ("n_links", "links"), ("n_signals", "signal particles"),
    ("link_fraction", "link fraction"),
    ("psi_rho_l", r"$\psi((1-2\rho_\ell/\rho_s)/h_s)$"), ("psi_rho_R", r"$\psi((1-2\rho_R/\rho_s)/h_s)$"),
    ("psi_rho", r"$\psi((2\rho/\rho_s-1)/h_s)$"), ("nu_a", r"mean $\nu_a(X)$"),
]
_MAPS = [("nu_a", r"$\nu_a(X)$"), ("psi_rho_l", r"$\psi$ of $\rho_\ell$"), ("psi_rho_R", r"$\psi$ of $\rho_R$"),
         ("psi_rho", r"$\psi$ of $\rho$"), ("rho", r"$\rho$")]


def homeostasis_end(snapshots: Sequence[Tissue]) -> Tissue | None:
    """The tissue at the end of the homeostasis: the last snapshot with phase "homeostasis"."""
    hom = [s for s in snapshots if s.phase == "homeostasis"]
    return hom[-1] if hom else None


def _injury_time(snapshots: Sequence[Tissue]) -> float | None:
    inj = [s.t for s in snapshots if s.phase == "injured"]
    return inj[0] if inj else None


def diagnostic_figure(timeseries: dict, snapshots: Sequence[Tissue], params: Params, title: str = "") -> Figure:
    """The figure described in the module docstring. ``timeseries``: the run's time series (with
    the diagnostic columns); ``snapshots``: its snapshots; ``params``: its parameters."""
    use_style()
    ts = diagnostic_series(timeseries)
    t_inj = _injury_time(snapshots)
    t = ts["t"] - (t_inj or 0.0)
    fig = Figure(figsize=(16, 9.6), layout="constrained")
    axes = fig.subplots(3, 5)
    ts_axes = list(axes[0]) + list(axes[1])
    for ax, (q, label) in zip(ts_axes, _SERIES):
        for b in BANDS:
            ax.plot(t, ts[f"{b}_{q}"], lw=1.2, label=f"{b} band", **_BAND_STYLE[b])
        ax.set_title(label, fontsize="medium")
        ax.set_xlabel(r"$t - t_{inj}$ ($t_{ref}$)" if t_inj is not None else r"$t$ ($t_{ref}$)")
        if q.startswith("psi"):
            ax.set_ylim(-0.03, 1.03)
        if t_inj is not None:
            ax.axvline(0.0, color="0.5", lw=0.8, ls=":")
        ax.grid(True, alpha=0.3)
    ts_axes[0].legend(fontsize="small")
    # the last panel of row 2: a text summary of the final values
    info = ts_axes[-1]
    info.axis("off")
    lines = [f"final (t = {ts['t'][-1]:.3g})"]
    for b in BANDS:
        lines.append(f"{b}: {int(ts[f'{b}_n_cells'][-1])} cells, {int(ts[f'{b}_n_links'][-1])} links, "
                     f"link fraction {ts[f'{b}_link_fraction'][-1]:.2f}")
    lines.append(rf"$\nu_f^*$ = {params.nu_f:g}, $P_f$ = {params.P_f:g}, $\chi_\ell$ = {params.chi_l:g}, "
                 rf"$\nu_d$ = {params.nu_d:g}")
    lines.append(f"cap: {params.cell_population_cap}, smoothing {params.density_smoothing_length:g}, "
                 f"start: {params.homeostasis_start}")
    for b in BANDS:  # each band is half of Omega
        d = float(link_excess(ts[f"{b}_n_fibers"][-1], ts[f"{b}_n_links"][-1], 0.5 * params.domain_area))
        lines.append(rf"{b}: links make $\rho_\ell - \rho$ = {d:+.3f} on average ($\nu_a/\nu_a^* \leq$ "
                     f"{float(nu_a_link_bound(d, params)):.2g} where the excess is that)")
    info.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", fontsize="small", transform=info.transAxes)

    end = homeostasis_end(snapshots)
    if end is None:
        for ax in axes[2]:
            ax.axis("off")
        axes[2][0].text(0, 0.5, "no homeostasis snapshot in this file", transform=axes[2][0].transAxes)
    else:
        f = compute_fields(end, params)
        maps = nu_a_maps(f, params)
        maps["rho"] = f.rho
        half = 0.5 * f.box_length
        ext = (-half, half - f.spacing, -half, half - f.spacing)
        for ax, (q, label) in zip(axes[2], _MAPS):
            vmax = params.nu_a if q == "nu_a" else (1.0 if q.startswith("psi") else None)
            im = ax.imshow(np.asarray(maps[q]).T, origin="lower", extent=ext, vmin=0, vmax=vmax, cmap="viridis")
            for x in (-0.5 * half, 0.5 * half):
                ax.axvline(x, color="white", lw=0.8, ls="--")
            ax.set_title(f"{label}\nend of the homeostasis (t = {end.t:.3g})", fontsize="small")
            ax.set_xticks([])
            ax.set_yticks([])
            fig.colorbar(im, ax=ax, shrink=0.8)
    if title:
        fig.suptitle(title)
    return fig
