"""Supplementary videos S1-S4 (paper appendix "videos of numerical simulations").

Three panels, as in the paper: left, the tissue at homeostasis before the injury; centre, the
reconstruction frame by frame with the injury zone |x| <= x_max/2 marked by white dashed lines;
right, the global error Upsilon(t) between the quantifiers at time t and before the injury,
drawn up to the current frame. Encoded to H.264 MP4 by ffmpeg from the ``imageio-ffmpeg``
package (its bundled binary is given to matplotlib as ``animation.ffmpeg_path``), falling back to
an ``ffmpeg`` on the PATH.

The paper's captions say "we let the tissue reconstruct during 100 t_ref (400 days)"; the
simulations stop at 80 t_ref = 400 days (model-notes sec. 15.5), which is what the videos show.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Sequence

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

from ..params import Params
from ..state import Tissue
from ..tables import atomic_output
from .snapshots import _tissue_title, draw_tissue, legend_handles
from .style import COLOURS, fmt_number, use_style

__all__ = ["render_video", "ffmpeg_executable", "video_figure"]

NO_ENCODER = "no video encoder: pip install imageio-ffmpeg"


def ffmpeg_executable() -> str:
    """Path of the ffmpeg binary: imageio-ffmpeg's, else ``ffmpeg`` on the PATH; RuntimeError
    ("no video encoder: pip install imageio-ffmpeg") when there is none."""
    try:
        import imageio_ffmpeg

        exe = imageio_ffmpeg.get_ffmpeg_exe()
        if exe and Path(exe).exists():
            return str(exe)
    except (ImportError, RuntimeError, OSError):
        pass
    exe = shutil.which("ffmpeg")
    if exe:
        return exe
    raise RuntimeError(NO_ENCODER)


def _series(upsilon_t):
    """(t_after_injury, upsilon) arrays from a DataFrame (columns t_after_injury, upsilon) or a pair."""
    if hasattr(upsilon_t, "columns"):
        t = np.asarray(upsilon_t["t_after_injury"], float)
        u = np.asarray(upsilon_t["upsilon"], float)
    else:
        t, u = (np.asarray(a, float) for a in upsilon_t)
    if t.shape != u.shape:
        raise ValueError(f"Upsilon(t): {t.shape} times for {u.shape} values")
    order = np.argsort(t, kind="stable")
    return t[order], u[order]


def video_figure(pre: Tissue, params: Params, upsilon_t, title: str = "", panel: float = 3.4):
    """The video's figure and axes (left, centre, right) with the static parts drawn: the
    pre-injury tissue and the empty Upsilon(t) axes (limits set from the whole series)."""
    use_style()
    t, u = _series(upsilon_t)
    fig = Figure(figsize=(3 * panel + 1.0, panel + 1.1))
    gs = fig.add_gridspec(1, 3, width_ratios=[1, 1, 1.15], left=0.02, right=0.97, bottom=0.2, top=0.84, wspace=0.22)
    ax_pre, ax_rec, ax_u = (fig.add_subplot(gs[0, i]) for i in range(3))
    draw_tissue(ax_pre, pre, params, wound=False)
    ax_pre.set_title("before injury (homeostasis)")
    good = np.isfinite(u)
    ax_u.set_xlim(0, max(float(t.max()) if t.size else 1.0, 1e-9))
    ax_u.set_ylim(0, 1.1 * max(float(u[good].max()) if good.any() else 1.0, 1e-9))
    ax_u.set_xlabel(r"time after injury ($t_{ref}$)")
    ax_u.set_ylabel(r"global error $\Upsilon$")
    ax_u.set_title(r"$\Upsilon(t)$ vs the tissue before injury")
    ax_u.grid(True, alpha=0.3)
    head = _tissue_title(params) + (rf", $\nu_f^*={fmt_number(params.nu_f)}$, $P_f={fmt_number(params.P_f)}$, "
                                    rf"$\nu_D^*={fmt_number(params.nu_D)}$")
    fig.suptitle(head + (f"   {title}" if title else ""))
    fig.legend(handles=legend_handles(), loc="lower center", ncol=6, fontsize="small", frameon=True,
               facecolor=COLOURS["background"], edgecolor="#444444", labelcolor=COLOURS["text_on_dark"])
    return fig, (ax_pre, ax_rec, ax_u)


def render_video(pre: Tissue, frames: Sequence[Tissue], upsilon_t, params: Params, path, fps: int = 8,
                 t_inj: float | None = None, title: str = "", dpi: int = 100) -> Path:
    """Write the three-panel video (module docstring) to ``path`` (MP4), one video frame per
    tissue of ``frames``, through a temporary file renamed into place.

    ``upsilon_t``: Upsilon(t) as a DataFrame with columns t_after_injury and upsilon
    (:func:`ecmfate.tables.upsilon_series`) or a pair of arrays. ``t_inj`` defaults to ``pre.t``
    (the cut does not advance time). RuntimeError("no video encoder: pip install imageio-ffmpeg")
    if no ffmpeg is found."""
    import matplotlib.animation as animation

    frames = list(frames)
    if not frames:
        raise ValueError("render_video needs at least one frame")
    if int(fps) < 1:
        raise ValueError(f"fps must be >= 1, got {fps!r}")
    exe = ffmpeg_executable()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    t_inj = float(pre.t if t_inj is None else t_inj)
    t, u = _series(upsilon_t)
    fig, (_, ax_rec, ax_u) = video_figure(pre, params, (t, u), title=title)
    (line,) = ax_u.plot([], [], color="k", lw=1.6)
    (dot,) = ax_u.plot([], [], "o", color=COLOURS["cell"], ms=5)
    with atomic_output(path, ext=path.suffix or ".mp4") as tmp:
        with mpl.rc_context({"animation.ffmpeg_path": exe, "savefig.bbox": "standard"}):
            # codec "h264" (ffmpeg's libx264): matplotlib then rounds the frame to even pixel sizes
            # and asks for yuv420p, both needed by H.264 players
            writer = animation.FFMpegWriter(fps=int(fps), codec="h264", extra_args=["-preset", "veryfast"])
            with writer.saving(fig, str(tmp), dpi=dpi):
                for tissue in frames:
                    ax_rec.clear()
                    draw_tissue(ax_rec, tissue, params, wound=True)
                    tau = float(tissue.t) - t_inj
                    ax_rec.set_title(rf"reconstruction: $t_{{inj}}+{tau:.3g}\,t_{{ref}}$")
                    shown = t <= tau + 1e-9
                    line.set_data(t[shown], u[shown])
                    if shown.any():
                        dot.set_data(t[shown][-1:], u[shown][-1:])
                    writer.grab_frame()
        if tmp.stat().st_size == 0:
            raise RuntimeError(f"ffmpeg wrote an empty video for {path}")
    return path
