"""The shared figure style and colour scheme, and atomic saving.

Colours of the tissue panels follow the paper's figures and video captions: "cells are
represented as 2D spheres (red), the fibers before injury in dark blue and new fibers in cyan,
fiber links are represented as green dots and injury signalling particles as magenta dots ...
the injury zone is marked by white dashed lines", on a dark background.

Curves of Figs. 5-8 are coloured by nu_f*: 0.25 blue, 1 red, 2 green (paper captions); any other
nu_f* value takes the next colour of :data:`EXTRA_COLOURS`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Sequence

import matplotlib as mpl
from matplotlib import cycler

from ..tables import atomic_output

__all__ = ["COLOURS", "NU_F_COLOURS", "EXTRA_COLOURS", "SEABORN_THEME", "use_style", "seaborn_theme", "save",
           "nu_f_colours", "fmt_number", "style_tissue_axes"]

#: Colours of the tissue panels (paper Figs. 3-4 and videos S1-S4).
COLOURS = {
    "cell": "#e4262c",        # adipocytes: red
    "cell_edge": "#ff8a80",
    "old_fibre": "#2f4fe0",   # fibres present before the injury: dark blue (light enough to read on black)
    "new_fibre": "#00e5ff",   # fibres inseminated after the injury: cyan
    "link": "#39e639",        # cross-links: green dots
    "signal": "#ff2bff",      # injury-signalling particles: magenta dots
    "wound": "#ffffff",       # wound limits x = +-x_max/2: white dashed
    "background": "#06060c",  # dark background of the tissue panels
    "text_on_dark": "#f0f0f0",
}

#: Curve colours of Figs. 5-8 by nu_f* (paper captions).
NU_F_COLOURS = {0.25: "tab:blue", 1.0: "tab:red", 2.0: "tab:green"}
#: Colours for nu_f* values the paper does not plot, in order of increasing nu_f*.
EXTRA_COLOURS = ("tab:purple", "tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")


#: The seaborn theme of the figures, ``seaborn.set_theme(**SEABORN_THEME_ARGS)``, as the rcParams it sets
#: (seaborn 0.13; its 'rocket' colour map left out: :func:`use_style` sets viridis). Frozen here so that a
#: figure job does not import seaborn, which imports scipy.stats: about 2 s of a 10 s job.
#: ``tests/test_plotting.py`` checks it against :func:`seaborn_theme` (seaborn itself) for the installed
#: seaborn; when seaborn changes its theme, that test fails and prints the dictionary to paste here.
SEABORN_THEME_ARGS = {"context": "paper", "style": "ticks", "font_scale": 1.15}
SEABORN_THEME = {
    "axes.axisbelow": True,
    "axes.edgecolor": ".15",
    "axes.labelcolor": ".15",
    "axes.labelsize": 11.040000000000001,
    "axes.linewidth": 1.0,
    "axes.prop_cycle": cycler(color=[
        (0.2980392156862745, 0.4470588235294118, 0.6901960784313725),
        (0.8666666666666667, 0.5176470588235295, 0.3215686274509804),
        (0.3333333333333333, 0.6588235294117647, 0.40784313725490196),
        (0.7686274509803922, 0.3058823529411765, 0.3215686274509804),
        (0.5058823529411764, 0.4470588235294118, 0.7019607843137254),
        (0.5764705882352941, 0.47058823529411764, 0.3764705882352941),
        (0.8549019607843137, 0.5450980392156862, 0.7647058823529411),
        (0.5490196078431373, 0.5490196078431373, 0.5490196078431373),
        (0.8, 0.7254901960784313, 0.4549019607843137),
        (0.39215686274509803, 0.7098039215686275, 0.803921568627451),
    ]),
    "axes.titlesize": 11.040000000000001,
    "font.sans-serif": ["Arial", "DejaVu Sans", "Liberation Sans", "Bitstream Vera Sans", "sans-serif"],
    "font.size": 11.040000000000001,
    "grid.color": ".8",
    "legend.fontsize": 10.12,
    "legend.title_fontsize": 11.040000000000001,
    "lines.linewidth": 1.2000000000000002,
    "lines.markersize": 4.800000000000001,
    "lines.solid_capstyle": "round",
    "patch.edgecolor": "w",
    "patch.force_edgecolor": True,
    "patch.linewidth": 0.8,
    "text.color": ".15",
    "xtick.color": ".15",
    "xtick.labelsize": 10.12,
    "xtick.major.size": 4.800000000000001,
    "xtick.major.width": 1.0,
    "xtick.minor.size": 3.2,
    "xtick.minor.width": 0.8,
    "ytick.color": ".15",
    "ytick.labelsize": 10.12,
    "ytick.major.size": 4.800000000000001,
    "ytick.major.width": 1.0,
    "ytick.minor.size": 3.2,
    "ytick.minor.width": 0.8,
}

#: The project's settings over the seaborn theme.
PROJECT_STYLE = {
    "figure.dpi": 100,
    "savefig.dpi": 200,
    "savefig.bbox": "tight",
    "savefig.pad_inches": 0.05,
    "pdf.fonttype": 42,
    "ps.fonttype": 42,
    "mathtext.fontset": "dejavusans",
    "axes.titlesize": "medium",
    "legend.frameon": False,
    "image.cmap": "viridis",
}


def use_style() -> None:
    """Apply the project's style: seaborn's white "ticks" theme in its "paper" context
    (:data:`SEABORN_THEME`), then :data:`PROJECT_STYLE` (embedded TrueType fonts in PDFs, 200 dpi
    PNGs). Idempotent; every figure function calls it. Does not import seaborn."""
    mpl.rcParams.update(SEABORN_THEME)
    mpl.rcParams.update(PROJECT_STYLE)


def seaborn_theme() -> dict:
    """The rcParams that ``seaborn.set_theme(**SEABORN_THEME_ARGS)`` changes from matplotlib's defaults,
    computed by seaborn (imports it; the current rcParams are left as they were)."""
    import seaborn as sns

    with mpl.rc_context():
        mpl.rcdefaults()
        before = dict(mpl.rcParams)
        sns.set_theme(**SEABORN_THEME_ARGS)
        return {k: v for k, v in mpl.rcParams.items() if v != before[k] and k != "image.cmap"}


def nu_f_colours(values: Iterable[float]) -> dict[float, str]:
    """{nu_f*: colour}: the paper's blue/red/green for 0.25/1/2, :data:`EXTRA_COLOURS` (cycled)
    for the others in increasing order."""
    out = {}
    extra = 0
    for v in sorted({float(x) for x in values}):
        match = [c for k, c in NU_F_COLOURS.items() if math.isclose(k, v, rel_tol=1e-9, abs_tol=1e-12)]
        if match:
            out[v] = match[0]
        else:
            out[v] = EXTRA_COLOURS[extra % len(EXTRA_COLOURS)]
            extra += 1
    return out


def fmt_number(v: float) -> str:
    """Mathtext of a parameter value: powers of ten <= 1e-2 as 10^{-k}, others as %g."""
    v = float(v)
    if v > 0:
        k = math.log10(v)
        if k <= -2 and math.isclose(k, round(k), abs_tol=1e-9):
            return rf"10^{{{int(round(k))}}}"
    return f"{v:g}"


def style_tissue_axes(ax, xlim: Sequence[float], ylim: Sequence[float]) -> None:
    """Dark background, equal aspect, no ticks, fixed limits (the tissue panels)."""
    ax.set_facecolor(COLOURS["background"])
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xticks([])
    ax.set_yticks([])
    for s in ax.spines.values():
        s.set_color("#444444")


def save(fig, stem, formats: Sequence[str] = ("pdf", "png"), dpi: float | None = None) -> list[Path]:
    """Write ``stem.pdf`` and ``stem.png`` (or ``formats``) atomically: each file is drawn to a
    temporary name in the target folder and renamed into place, so an interrupted job never
    leaves a file that looks finished. Metadata dates are left out (same figure, same PDF bytes
    as far as matplotlib allows). Returns the written paths. A ``stem`` ending in one of the
    formats' suffixes is stripped of it."""
    stem = Path(stem)
    if stem.suffix.lstrip(".").lower() in {f.lower() for f in formats}:
        stem = stem.with_suffix("")
    written = []
    for ext in formats:
        target = stem.parent / f"{stem.name}.{ext}"
        meta = {"CreationDate": None} if ext == "pdf" else ({"Software": None} if ext == "png" else None)
        with atomic_output(target, ext=ext) as tmp:
            fig.savefig(tmp, format=ext, dpi=dpi, metadata=meta)
        written.append(target)
    return written


def save_pdf_png(fig, pdf, png) -> None:
    """Write one figure to the two paths a figure rule declares (PDF and PNG)."""
    save(fig, pdf, formats=("pdf",))
    save(fig, png, formats=("png",))


def run_logged(main, log_path) -> None:
    """Run a workflow script's ``main()`` with stdout and stderr going to the rule's log; a
    failure is logged with its traceback and re-raised (so Snakemake marks the job failed)."""
    import traceback
    from contextlib import redirect_stderr, redirect_stdout

    with open(log_path, "w") as log, redirect_stdout(log), redirect_stderr(log):
        try:
            main()
        except Exception:
            traceback.print_exc()
            raise
