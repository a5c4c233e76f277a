"""Appendix figures drawn from the model definitions (no simulation data).

* :func:`potential_figure` -- paper Fig. "fiberrep": isolines of the repulsion potential of a fibre f
  (centre Y = 0, angle theta = 0) on (A) a cell, reach d0 + R_i (drawn for R_i = R_max), and (B)
  a fibre, reach 2 d0, with the paper's elementary potential (eq. Wrep)::

      W(X, Y, theta, d0, W~) = W~/g(d0) (g(d0) - d(X, Y, theta))   if d <= g(d0), else 0,
      d(X, Y, theta) = |X - Y + L_f/2 omega(theta)| + |X - Y - L_f/2 omega(theta)|,
      g(d0) = 2 sqrt(L_f^2/4 + d0^2).

  The isolines are ellipses with foci at the fibre tips; the support (W > 0) has semi-axes g/2
  along the fibre and d0 across it. The "effective size" of a fibre (red dashed) is drawn as the
  ellipse of semi-axes L_f/2 and d0/2, the paper's pi (L_f/2)(d0/2) ~ 0.36 (the area it uses to
  weigh a fibre 1/5 of a cell in the PIC densities; "d0 = fibre width" in Table 1).
* :func:`pic_figure` -- paper Fig. "schemePIC": cloud-in-cell weights of one agent at (x, y) in the
  box [x1, x3] x [y1, y3] on its four nodes (1 bottom-left, 2 bottom-right, 3 top-right, 4 top-left):
  omega_1 = (x3 - x)(y3 - y), omega_2 = (x - x4)(y4 - y), omega_3 = (x - x1)(y - y1),
  omega_4 = (x2 - x)(y - y2), each the area of the sub-rectangle opposite its node (same colour).
* :func:`psi_figure` -- paper Fig. "psi": psi(z/h_s), psi(z) = (1 + tanh z)/2, for z in [0, 1] and
  h_s = 0.01, 0.1, 0.5, 1 (blue, orange, yellow, purple as in the paper). Drawn exactly as stated,
  so every curve starts at psi(0) = 1/2.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Ellipse, Rectangle
from matplotlib.ticker import MaxNLocator

from ..params import Params
from .style import use_style

__all__ = ["fibre_potential", "potential_figure", "cic_weights", "pic_figure", "psi", "psi_figure", "H_S_VALUES",
           "PSI_COLOURS"]

H_S_VALUES = (0.01, 0.1, 0.5, 1.0)
#: the paper's curve colours (MATLAB's default order: blue, orange, yellow, purple)
PSI_COLOURS = ("#0072BD", "#D95319", "#EDB120", "#7E2F8E")
_EFFECTIVE = "#d62728"


# ------------------------------------------------------------------------ potential
def fibre_potential(X, d0_eff: float, W_tilde: float, L_f: float, Y=(0.0, 0.0), theta: float = 0.0) -> np.ndarray:
    """The paper's elementary repulsion potential W(X, Y, theta, d0_eff, W~) (module docstring) of
    a fibre of centre ``Y`` and angle ``theta`` at the points ``X`` (..., 2); no periodicity."""
    X = np.asarray(X, float)
    r = X - np.asarray(Y, float)
    e = 0.5 * L_f * np.array([np.cos(theta), np.sin(theta)])
    d = np.linalg.norm(r + e, axis=-1) + np.linalg.norm(r - e, axis=-1)
    g = 2.0 * np.sqrt(0.25 * L_f**2 + d0_eff**2)
    return np.where(d <= g, W_tilde / g * (g - d), 0.0)


def _potential_panel(fig, ax, params: Params, d0_eff: float, W_tilde: float, extent, partner: str, title: str):
    x0, x1, y0, y1 = extent
    xs = np.linspace(x0, x1, 401)
    ys = np.linspace(y0, y1, 321)
    XX, YY = np.meshgrid(xs, ys)
    W = fibre_potential(np.stack([XX, YY], axis=-1), d0_eff, W_tilde, params.L_f)
    wmax = float(W.max())
    levels = np.linspace(0, wmax, 11)[1:]
    cf = ax.contourf(XX, YY, np.ma.masked_less_equal(W, 0.0), levels=np.linspace(0, wmax, 21), cmap="viridis",
                     alpha=0.85)
    ax.contour(XX, YY, W, levels=levels, colors="k", linewidths=0.4, alpha=0.6)
    g = 2.0 * np.sqrt(0.25 * params.L_f**2 + d0_eff**2)
    ax.add_patch(Ellipse((0, 0), g, 2 * d0_eff, fill=False, ec="0.25", lw=1.0, ls="-",
                         label=f"support W > 0: semi-axes g/2 = {g / 2:.3g}, {d0_eff:.3g}"))
    # fibre f and its effective size
    h = 0.5 * params.L_f
    ax.plot([-h, h], [0, 0], color="k", lw=2.5, solid_capstyle="butt", label="fibre f")
    ax.plot([-h, h], [0, 0], ls="", marker="o", ms=3.5, color="k")
    eff = dict(fill=False, ec=_EFFECTIVE, lw=1.3, ls="--")
    ax.add_patch(Ellipse((0, 0), params.L_f, params.d0,
                         label=r"effective fibre size $\frac{L_f}{2}\times\frac{d_0}{2}$", **eff))
    # the partner at the edge of the support, orthogonally above the centre
    if partner == "cell":
        R = d0_eff - params.d0
        ax.add_patch(Circle((0, d0_eff), R, fill=False, ec="#e4262c", lw=1.3, label=rf"cell $i$, $R_i={R:g}$"))
        ax.plot([0], [d0_eff], marker="+", color="#e4262c", ms=7)
        reach = r"$d_0+R_i$"
    else:
        ax.plot([-h, h], [d0_eff, d0_eff], color="0.35", lw=2.5, solid_capstyle="butt", label="fibre k")
        ax.add_patch(Ellipse((0, d0_eff), params.L_f, params.d0, **eff))
        reach = r"$2d_0$"
    ax.annotate("", xy=(0, d0_eff), xytext=(0, 0), arrowprops=dict(arrowstyle="<->", color="k", lw=0.9))
    ax.text(0.08, 0.5 * d0_eff, reach + f" = {d0_eff:.3g}", fontsize="small", va="center",
            bbox=dict(fc="white", ec="none", alpha=0.75, pad=1.0))
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel(r"$x$ (along $\omega(\theta_f)$)")
    ax.set_ylabel(r"$y$")
    ax.set_title(title)
    cb = fig.colorbar(cf, ax=ax, shrink=0.8, label=r"$W(\cdot, 0, 0, d_{0}, \tilde W)$")
    cb.locator = MaxNLocator(6)
    cb.update_ticks()


def potential_figure(params: Params | None = None, W_cell: float | None = None) -> Figure:
    """Isolines of the repulsion potential of fibre f (Y = 0, theta = 0) on (A) a cell of radius
    R_max, d0_eff = d0 + R_max and strength W~_k = ``W_cell`` (default W0), and (B) a fibre,
    d0_eff = 2 d0, strength W~; the support boundary solid, the effective fibre size dashed red."""
    use_style()
    params = params or Params()
    W_cell = params.W0 if W_cell is None else float(W_cell)
    d_cell = params.d0 + params.R_max
    d_fib = 2 * params.d0
    ext_x = 0.5 * params.g(max(d_cell, d_fib)) + 0.35
    ext_y = max(d_cell + params.R_max, d_fib + 0.4) + 0.25
    extent = (-ext_x, ext_x, -ext_y, ext_y)
    fig = Figure(figsize=(10.5, 5.0), layout="constrained")
    axA, axB = fig.subplots(1, 2)
    _potential_panel(fig, axA, params, d_cell, W_cell, extent, "cell",
                     rf"(A) on a cell: $d_{{0,i}}=d_0+R_i$, $\tilde W_k={W_cell:g}$")
    _potential_panel(fig, axB, params, d_fib, params.W_ff, extent, "fibre",
                     rf"(B) on a fibre: $2d_0$, $\tilde W={params.W_ff:g}$")
    fig.suptitle(rf"Repulsion potential of fibre $f$ ($L_f={params.L_f:g}$, $d_0={params.d0:g}$)")
    handles, labels = {}, {}
    for ax in (axA, axB):
        for h, lab in zip(*ax.get_legend_handles_labels()):
            key = lab.split(":")[0]
            if key not in labels:
                handles[key], labels[key] = h, lab
    fig.legend([handles[k] for k in labels], [labels[k].split(":")[0] if k.startswith("support") else labels[k]
                                              for k in labels],
               loc="outside lower center", ncol=5, fontsize="small", frameon=False)
    return fig


# ----------------------------------------------------------------------------- PIC
def cic_weights(x: float, y: float, x1: float = 0.0, y1: float = 0.0, dx: float = 1.0, dy: float = 1.0) -> np.ndarray:
    """Cloud-in-cell weights (omega_1..omega_4)/(dx dy) of an agent at (x, y) in the box
    [x1, x1 + dx] x [y1, y1 + dy] on its nodes 1 bottom-left, 2 bottom-right, 3 top-right,
    4 top-left (paper, "Computation of the agent density"); they sum to 1."""
    x3, y3 = x1 + dx, y1 + dy
    x2, y2 = x3, y1
    x4, y4 = x1, y3
    if not (x1 <= x <= x3 and y1 <= y <= y3):
        raise ValueError(f"agent ({x}, {y}) is not in the box [{x1}, {x3}] x [{y1}, {y3}]")
    w = np.array([(x3 - x) * (y3 - y), (x - x4) * (y4 - y), (x - x1) * (y - y1), (x2 - x) * (y - y2)])
    return w / (dx * dy)


def pic_figure(x: float = 0.62, y: float = 0.36) -> Figure:
    """The cloud-in-cell scheme: an agent (grey) at (x, y) in the unit box and its four
    nodes; each node's weight is the area of the opposite sub-rectangle, in the node's colour."""
    use_style()
    w = cic_weights(x, y)
    cols = ("#4c72b0", "#dd8452", "#55a868", "#c44e52")
    nodes = [(0, 0), (1, 0), (1, 1), (0, 1)]
    # sub-rectangle opposite node k: (corner, width, height)
    rects = [((x, y), 1 - x, 1 - y), ((0, y), x, 1 - y), ((0, 0), x, y), ((x, 0), 1 - x, y)]
    fig = Figure(figsize=(5.4, 4.8), layout="constrained")
    ax = fig.add_subplot()
    for k in range(4):
        (cx, cy), rw, rh = rects[k]
        ax.add_patch(Rectangle((cx, cy), rw, rh, fc=cols[k], alpha=0.45, ec="none"))
        ax.text(cx + rw / 2, cy + rh / 2, rf"$\omega_{k + 1}$" + f"\n{w[k]:.3f}", ha="center", va="center")
        nx, ny = nodes[k]
        ax.plot(nx, ny, "o", ms=11, color=cols[k], mec="k", zorder=3)
        ax.text(nx + (-0.07 if nx == 0 else 0.07), ny + (-0.07 if ny == 0 else 0.07),
                rf"$(\mathbf{{x}}_{k + 1},\mathbf{{y}}_{k + 1})$", ha="right" if nx == 0 else "left",
                va="top" if ny == 0 else "bottom")
    ax.add_patch(Rectangle((0, 0), 1, 1, fill=False, ec="k", lw=1.2))
    ax.plot([x, x], [0, 1], color="k", lw=0.7, ls=":")
    ax.plot([0, 1], [y, y], color="k", lw=0.7, ls=":")
    ax.plot(x, y, "o", ms=9, color="0.5", mec="k", zorder=4)
    ax.text(x + 0.03, y + 0.03, r"agent $i$ $(x_i, y_i)$", fontsize="small")
    ax.set_xlim(-0.35, 1.35)
    ax.set_ylim(-0.3, 1.3)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_title(r"PIC: agent $i$ adds $c_i\,\omega_k(x_i,y_i)/(\Delta x\Delta y)^2$ "
                 r"to $\rho(\mathbf{x}_k,\mathbf{y}_k)$"
                 "\n(weights shown as fractions of the box area; they sum to 1)", fontsize="small")
    return fig


# ----------------------------------------------------------------------------- psi
def psi(z):
    """psi(z) = (1 + tanh z)/2: :func:`ecmfate.fields.psi` when available, else this formula."""
    try:
        from ..fields import psi as fields_psi
    except ImportError:  # pragma: no cover - fields is another engineer's module
        return 0.5 * (1.0 + np.tanh(np.asarray(z, float)))
    return fields_psi(z)


def psi_figure(params: Params | None = None) -> Figure:
    """psi(z/h_s) for z in [0, 1] and h_s = 0.01 (blue), 0.1 (orange), 0.5 (yellow), 1 (purple);
    the curve of the simulations' h_s (``params.h_s``, 0.1 in Table 1) is marked in the legend."""
    use_style()
    params = params or Params()
    z = np.linspace(0.0, 1.0, 1001)
    fig = Figure(figsize=(5.2, 3.8), layout="constrained")
    ax = fig.add_subplot()
    for h, c in zip(H_S_VALUES, PSI_COLOURS):
        mark = " (simulations)" if np.isclose(h, params.h_s) else ""
        ax.plot(z, psi(z / h), color=c, lw=1.8, label=rf"$h_s={h:g}$" + mark)
    ax.set_xlim(0, 1)
    ax.set_ylim(0.45, 1.02)
    ax.set_xlabel(r"$z$")
    ax.set_ylabel(r"$\psi(z/h_s)$")
    ax.set_title(r"$\psi(z)=\frac{1}{2}(1+\tanh z)$")
    ax.legend(loc="lower right")
    ax.grid(True, alpha=0.3)
    return fig
