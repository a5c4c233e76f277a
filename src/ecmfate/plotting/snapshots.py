"""Tissue panels: Fig. 1 (right, model components), Figs. 3 and 4 (reconstruction snapshots).

A panel shows the periodic square Omega = [-x_max, x_max)^2 (or a window of it) on a dark
background:

* cells as red disks of radius R_i centred at X_i;
* fibre elements as segments [Y_k - L_f/2 omega_k, Y_k + L_f/2 omega_k], omega = (cos theta, sin theta),
  dark blue if present before the injury, cyan if inseminated after it (``Tissue.is_new``);
* links as green dots at the attachment point Y_k + ell_km omega_k (= Y_m + ell_mk omega_m,
  the constraint Psi_km = 0 of the paper);
* injury-signalling particles Z_j as magenta dots;
* the wound limits x = -x_max/2 and x = +x_max/2 as white dashed lines (the injury removes the
  band |x| <= x_max/2).

Agents that stick out of the view across the periodic boundary are drawn again at their
periodic images, so the panel shows the periodic tissue without gaps at the edges.

Snapshot times (model-notes sec. 12): the paper's labels "t = 0.2 t_ref (before injury), 0.4, 10,
20, 80 t_ref" conflict with the cut at t = 1 of the videos, so the columns are "just before the
cut" and the times *after the injury* t_inj + 0.2, 10, 20, 80 t_ref, where t_inj is the time of
the file's "injured" snapshot; :func:`nearest_snapshots` picks the stored snapshot nearest to
each requested time.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from matplotlib.collections import EllipseCollection, LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from ..params import Params
from ..state import Tissue, wrap_positions
from .style import COLOURS, fmt_number, style_tissue_axes, use_style

__all__ = ["draw_tissue", "nearest_snapshots", "injury_time", "pre_injury", "snapshot_figure", "model_figure",
           "legend_handles", "row_label", "periodic_images"]

#: drawn widths in length units (about 45 um each), converted to points per panel
FIBRE_WIDTH = 0.12
LINK_DIAMETER = 0.24
SIGNAL_DIAMETER = 0.22
ROMAN = ("I", "II", "III", "IV", "V", "VI", "VII", "VIII", "IX", "X")


# ------------------------------------------------------------------------ geometry
def periodic_images(lo: np.ndarray, hi: np.ndarray, view, box_length: float):
    """Which periodic images of objects with bounding boxes [lo, hi] (n, 2) intersect the view
    rectangle ``view = (x0, x1, y0, y1)``. Returns a list of (indices, shift (2,)) over the 9
    shifts {-L, 0, L}^2 (shift (0, 0) first)."""
    L = float(box_length)
    x0, x1, y0, y1 = view
    out = []
    shifts = [(0.0, 0.0)] + [(sx, sy) for sx in (-L, 0.0, L) for sy in (-L, 0.0, L) if (sx, sy) != (0.0, 0.0)]
    for sx, sy in shifts:
        vis = (lo[:, 0] + sx < x1) & (hi[:, 0] + sx > x0) & (lo[:, 1] + sy < y1) & (hi[:, 1] + sy > y0)
        idx = np.flatnonzero(vis)
        if idx.size:
            out.append((idx, np.array([sx, sy])))
    return out


def _points_per_unit(ax, view) -> float:
    """Approximate size of one length unit in points in this axes (equal aspect)."""
    fig = ax.figure
    pos = ax.get_position()
    w_in = pos.width * fig.get_figwidth()
    h_in = pos.height * fig.get_figheight()
    x0, x1, y0, y1 = view
    return 72.0 * min(w_in / (x1 - x0), h_in / (y1 - y0))


def _view(tissue: Tissue, window):
    h = 0.5 * tissue.box_length
    if window is None:
        return (-h, h, -h, h)
    x0, x1, y0, y1 = (float(v) for v in window)
    if not (x0 < x1 and y0 < y1):
        raise ValueError(f"window {window!r} must be (x0, x1, y0, y1) with x0 < x1 and y0 < y1")
    return (x0, x1, y0, y1)


# ------------------------------------------------------------------------- drawing
def draw_tissue(ax, tissue: Tissue, params: Params, wound: bool = True, window=None) -> dict:
    """Draw ``tissue`` into ``ax`` (see the module docstring for what is drawn and how).

    ``window = (x0, x1, y0, y1)`` zooms on part of the domain (default: all of Omega).
    Returns the artists {"cells", "old_fibres", "new_fibres", "links", "signals", "wound"}
    (None where there is nothing to draw) so callers can inspect or restyle them."""
    L = tissue.box_length
    view = _view(tissue, window)
    style_tissue_axes(ax, view[:2], view[2:])
    ppu = _points_per_unit(ax, view)
    art = {"cells": None, "old_fibres": None, "new_fibres": None, "links": None, "signals": None, "wound": []}

    # cells: disks of radius R (data units), with periodic images near the edges
    if tissue.n_cells:
        X = wrap_positions(tissue.X, L)
        R = tissue.R
        offs, rad = [], []
        for idx, s in periodic_images(X - R[:, None], X + R[:, None], view, L):
            offs.append(X[idx] + s)
            rad.append(R[idx])
        if offs:
            offs = np.concatenate(offs)
            d = 2.0 * np.concatenate(rad)
            cells = EllipseCollection(d, d, np.zeros(len(d)), units="xy", offsets=offs,
                                      offset_transform=ax.transData, facecolors=COLOURS["cell"],
                                      edgecolors=COLOURS["cell_edge"], linewidths=0.25, zorder=1)
            ax.add_collection(cells)
            art["cells"] = cells

    # fibres: segments of length L_f, old dark blue / new cyan
    if tissue.n_fibers:
        Y = wrap_positions(tissue.Y, L)
        half = 0.5 * params.L_f * tissue.omega()
        P0, P1 = Y - half, Y + half
        lo, hi = np.minimum(P0, P1), np.maximum(P0, P1)
        lw = float(np.clip(FIBRE_WIDTH * ppu, 0.25, 2.5))
        for key, sel in (("old_fibres", ~tissue.is_new), ("new_fibres", tissue.is_new)):
            which = np.flatnonzero(sel)
            if not which.size:
                continue
            segs = []
            for idx, s in periodic_images(lo[which], hi[which], view, L):
                k = which[idx]
                segs.append(np.stack([P0[k] + s, P1[k] + s], axis=1))
            if not segs:
                continue
            colour = COLOURS["new_fibre" if key == "new_fibres" else "old_fibre"]
            lc = LineCollection(np.concatenate(segs), colors=colour, linewidths=lw, capstyle="butt", zorder=2)
            ax.add_collection(lc)
            art[key] = lc

    # links: green dots at Y_k + ell_km omega_k; signals: magenta dots
    for key, P, diam, colour, z in (("links", tissue.link_points(), LINK_DIAMETER, COLOURS["link"], 3),
                                    ("signals", wrap_positions(tissue.Z, L), SIGNAL_DIAMETER, COLOURS["signal"], 4)):
        if len(P):
            size = float(np.clip(diam * ppu, 1.0, 6.0)) ** 2
            art[key] = ax.scatter(P[:, 0], P[:, 1], s=size, c=colour, marker="o", linewidths=0, zorder=z)

    if wound:
        xm = 0.5 * tissue.x_max
        for x in (-xm, xm):
            if view[0] <= x <= view[1]:
                art["wound"].append(ax.axvline(x, color=COLOURS["wound"], ls=(0, (4, 3)),
                                               lw=float(np.clip(0.08 * ppu, 0.6, 1.5)), zorder=5))
    return art


def legend_handles(signals: bool = True, wound: bool = True) -> list:
    """Legend entries naming the drawn components (cells, old fibres, new fibres, links,
    signals, wound)."""
    h = [
        Line2D([], [], ls="", marker="o", ms=7, mfc=COLOURS["cell"], mec=COLOURS["cell_edge"],
               label="cells (adipocytes)"),
        Line2D([], [], color=COLOURS["old_fibre"], lw=2, label="fibres before the injury"),
        Line2D([], [], color=COLOURS["new_fibre"], lw=2, label="new fibres"),
        Line2D([], [], ls="", marker="o", ms=4, mfc=COLOURS["link"], mec="none", label="links"),
    ]
    if signals:
        h.append(Line2D([], [], ls="", marker="o", ms=4, mfc=COLOURS["signal"], mec="none",
                        label="injury signals"))
    if wound:
        h.append(Line2D([], [], color=COLOURS["wound"], ls=(0, (4, 3)), lw=1.2, label=r"wound edges $x=\pm x_{max}/2$"))
    return h


def _dark_legend(fig_or_ax, handles, **kw):
    leg = fig_or_ax.legend(handles=handles, frameon=True, facecolor=COLOURS["background"],
                           edgecolor="#444444", labelcolor=COLOURS["text_on_dark"], **kw)
    return leg


# -------------------------------------------------------------- snapshot selection
def injury_time(snapshots: Sequence[Tissue]) -> float:
    """t_inj: the time of the (first) snapshot with phase "injured"."""
    for s in snapshots:
        if s.phase == "injured":
            return float(s.t)
    raise ValueError("no snapshot with phase 'injured': not a reconstruction file "
                     f"(phases: {[s.phase for s in snapshots]})")


def pre_injury(snapshots: Sequence[Tissue]) -> Tissue:
    """The tissue just before the cut: the first snapshot with phase "homeostasis"."""
    for s in snapshots:
        if s.phase == "homeostasis":
            return s
    raise ValueError("no snapshot with phase 'homeostasis' (the pre-injury tissue) "
                     f"(phases: {[s.phase for s in snapshots]})")


def nearest_snapshots(snapshots: Sequence[Tissue], times_after_injury: Sequence[float]) -> list[int]:
    """For each requested time tau, the index (into ``snapshots``) of the "reconstruction"
    snapshot whose t is nearest to t_inj + tau, t_inj being the t of the "injured" snapshot.
    Ties go to the earlier snapshot. Raises ValueError without an injured snapshot or without
    any reconstruction snapshot."""
    t_inj = injury_time(snapshots)
    cand = np.array([i for i, s in enumerate(snapshots) if s.phase == "reconstruction"], dtype=np.int64)
    if not cand.size:
        raise ValueError("no snapshot with phase 'reconstruction'")
    t = np.array([snapshots[i].t for i in cand], dtype=float)
    out = []
    for tau in times_after_injury:
        err = np.abs(t - (t_inj + float(tau)))
        best = np.flatnonzero(err <= err.min() * (1 + 1e-12) + 1e-12)
        # earliest in time among the equally near ones
        out.append(int(cand[best[np.argmin(t[best])]]))
    return out


def row_label(i: int, nu_f: float, P_f: float) -> str:
    """Row label "(I) nu_f* = 0.25, P_f = 0.2" of Figs. 3-4 (mathtext)."""
    num = ROMAN[i] if i < len(ROMAN) else str(i + 1)
    return rf"({num})  $\nu_f^*={fmt_number(nu_f)}$, $P_f={fmt_number(P_f)}$"


def _tissue_title(params: Params) -> str:
    return rf"$\chi_\ell={fmt_number(params.chi_l)}$, $\nu_d={fmt_number(params.nu_d)}$"


def _after(t: float, t_inj: float) -> str:
    dt = t - t_inj
    return rf"$t_{{inj}}+{dt:.3g}\,t_{{ref}}$"


# --------------------------------------------------------------------- figures
def snapshot_figure(pre: Tissue, rows: Sequence[Sequence[Tissue]], times: Sequence[float], params: Params,
                    labels: Sequence[str] | None = None, title: str | None = None, panel: float = 1.9) -> Figure:
    """Figs. 3 and 4. Left: ``pre``, the tissue before the injury. Right: one row per run of
    ``rows`` (each the run's snapshot list, as read from a reconstruction file), columns "before
    the cut" (the row's own pre-injury snapshot) and the snapshots nearest to t_inj + each of
    ``times`` (:func:`nearest_snapshots`; the header gives the time actually shown).

    The title gives chi_l and nu_d of ``params`` (plus ``title`` if given); ``labels`` are the
    row labels (default "(I)", "(II)" ...; see :func:`row_label`)."""
    use_style()
    nr = len(rows)
    if nr == 0:
        raise ValueError("snapshot_figure needs at least one row")
    nc = 1 + len(times)
    labels = list(labels) if labels is not None else [f"({ROMAN[i] if i < len(ROMAN) else i + 1})" for i in range(nr)]
    if len(labels) != nr:
        raise ValueError(f"{len(labels)} labels for {nr} rows")
    left = max(nr, 2) * panel
    fig = Figure(figsize=(left + 0.35 + nc * panel + 0.4, max(nr, 2) * panel + 1.2))
    gs = fig.add_gridspec(max(nr, 2) * 1, 2 + nc, width_ratios=[left, 0.35] + [panel] * nc,
                          left=0.02, right=0.99, bottom=0.13, top=0.86, wspace=0.04, hspace=0.08)
    ax_pre = fig.add_subplot(gs[:, 0])
    draw_tissue(ax_pre, pre, params, wound=False)
    ax_pre.set_title(rf"before injury ($t={pre.t:.3g}\,t_{{ref}}$)")
    for r, snaps in enumerate(rows):
        snaps = list(snaps)
        t_inj = injury_time(snaps)
        try:
            first = pre_injury(snaps)
        except ValueError:
            first = pre
        cols = [first] + [snaps[i] for i in nearest_snapshots(snaps, times)]
        for c, tissue in enumerate(cols):
            ax = fig.add_subplot(gs[r, 2 + c]) if nr > 1 else fig.add_subplot(gs[:, 2 + c])
            draw_tissue(ax, tissue, params, wound=True)
            if r == 0:
                ax.set_title("before the cut" if c == 0 else _after(tissue.t, t_inj))
            if c == 0:
                ax.set_ylabel(labels[r], fontsize="medium")
    head = _tissue_title(params)
    fig.suptitle(head + (f"   {title}" if title else ""), y=0.97)
    _dark_legend(fig, legend_handles(), loc="lower center", ncol=6, fontsize="small", bbox_to_anchor=(0.5, 0.0))
    return fig


def model_figure(snapshots: Sequence[Tissue], params: Params, times: Sequence[float] | None = None,
                 zoom_half_width: float = 4.0, panel: float = 2.0) -> Figure:
    """Fig. 1 (right): the model components at several times of one reconstruction run.

    Columns: the tissue before the injury, the injured tissue (t_inj), and the snapshots
    nearest to t_inj + ``times`` (default ``params.snapshot_times``). Top row: the whole
    domain; bottom row: a zoom of half-width ``zoom_half_width`` on the left wound edge
    x = -x_max/2 (yellow frame in the top row), where every component is visible. A legend names
    cells, old fibres, new fibres, links, signals and the wound edges."""
    use_style()
    snapshots = list(snapshots)
    times = list(params.snapshot_times if times is None else times)
    pre = pre_injury(snapshots)
    t_inj = injury_time(snapshots)
    injured = next(s for s in snapshots if s.phase == "injured")
    cols = [(pre, "before injury"), (injured, r"injury ($t_{inj}$)")]
    cols += [(snapshots[i], _after(snapshots[i].t, t_inj)) for i in nearest_snapshots(snapshots, times)]
    xm = pre.x_max
    w = min(float(zoom_half_width), 0.5 * xm)
    xe = -0.5 * xm
    window = (xe - w, xe + w, -w, w)
    nc = len(cols)
    fig = Figure(figsize=(nc * panel + 0.3, 2 * panel + 1.5))
    gs = fig.add_gridspec(2, nc, left=0.02, right=0.98, bottom=0.16, top=0.86, wspace=0.05, hspace=0.12)
    for c, (tissue, head) in enumerate(cols):
        ax = fig.add_subplot(gs[0, c])
        draw_tissue(ax, tissue, params, wound=c > 0)
        ax.add_patch(Rectangle((window[0], window[2]), 2 * w, 2 * w, fill=False, ec="#ffd54f", lw=0.9, zorder=6))
        ax.set_title(head)
        axz = fig.add_subplot(gs[1, c])
        draw_tissue(axz, tissue, params, wound=c > 0, window=window)
        for s in axz.spines.values():
            s.set_color("#ffd54f")
        if c == 0:
            ax.set_ylabel(r"domain $\Omega$")
            axz.set_ylabel("zoom on the wound edge")
    sub = (rf"$\nu_f^*={fmt_number(params.nu_f)}$, $P_f={fmt_number(params.P_f)}$, "
           rf"$\nu_D^*={fmt_number(params.nu_D)}$")
    fig.suptitle(f"Model components at several times of one reconstruction: {_tissue_title(params)}, {sub}", y=0.97)
    _dark_legend(fig, legend_handles(), loc="lower center", ncol=3, fontsize="small", bbox_to_anchor=(0.5, 0.0))
    return fig
