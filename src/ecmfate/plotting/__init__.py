"""Figures of Peurichard et al. (2019): pure functions, data in, :class:`matplotlib.figure.Figure` out.

* :mod:`.style`     -- the shared seaborn-based style, the colour scheme, :func:`~.style.save`;
* :mod:`.snapshots` -- tissue panels (Figs. 1 right, 3, 4);
* :mod:`.upsilon`   -- Upsilon vs P_f (Figs. 5-8) and the outcome map over (nu_f*, P_f);
* :mod:`.appendix`  -- the appendix figures (repulsion potential, PIC weights, psi);
* :mod:`.video`     -- the supplementary videos S1-S4.

Nothing here reads or writes files except :func:`~.style.save` and :func:`~.video.render_video`.
"""

from .style import COLOURS, save, use_style

__all__ = ["COLOURS", "save", "use_style"]
