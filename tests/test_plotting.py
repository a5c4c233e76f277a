"""Plotting package, tables, figure scripts and report captions, on small synthetic data.

Every figure function runs and saves non-empty PDF/PNG files; the selection, geometry and table
logic is checked against hand-worked values; the workflow scripts are run with a stand-in
``snakemake`` object and, for three of them, by Snakemake itself; the report captions are
rendered as Snakemake does (Jinja, then docutils).
"""

from __future__ import annotations

import math
import os
import re
import runpy
import stat
import subprocess
import sys
import types
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402
from conftest import random_tissue  # noqa: E402

from ecmfate import io  # noqa: E402
from ecmfate.params import Params  # noqa: E402
from ecmfate.plotting import appendix, snapshots, style, upsilon, video  # noqa: E402
from ecmfate.state import Tissue  # noqa: E402
from ecmfate.tables import (  # noqa: E402
    SOURCE_LABELS,
    UPSILON_COLUMNS,
    read_quantifiers,
    table1,
    table1_markdown,
    upsilon_series,
    upsilon_table,
    write_csv_atomic,
)

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(domain_area=144.0, n_fibers=177, N_omega=169)


@pytest.fixture(scope="module")
def p_small():
    return Params(**SMALL)


def _check_saved(paths):
    assert [p.suffix for p in paths] == [".pdf", ".png"]
    pdf, png = paths
    assert pdf.stat().st_size > 1000 and pdf.read_bytes()[:5] == b"%PDF-"
    assert png.stat().st_size > 1000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # no temporary file left behind
    assert not [f for f in pdf.parent.iterdir() if f.name.startswith(".")]


def _save(fig, tmp_path, name):
    paths = style.save(fig, tmp_path / name)
    _check_saved(paths)
    return paths


def reconstruction_snapshots(params, seed=0, t_inj=4.0, times=(0.2, 0.5, 1.0, 2.0)):
    """A synthetic reconstruction file's snapshots: pre-injury, injured, then reconstruction."""
    pre = random_tissue(params, seed, n_cells=15).with_phase("homeostasis", t=t_inj)
    injured = pre.copy()
    injured.phase = "injured"
    band = np.abs(injured.X[:, 0]) <= 0.5 * injured.x_max
    injured.remove_cells(band)
    injured.remove_fibers(np.abs(injured.Y[:, 0]) <= 0.5 * injured.x_max)
    out = [pre, injured]
    for k, tau in enumerate(times):
        t = random_tissue(params, seed + 10 + k, n_cells=8, n_signals=12)
        out.append(t.with_phase("reconstruction", t=t_inj + tau))
    return out


# ----------------------------------------------------------------------------- style
def test_the_frozen_seaborn_theme_is_seaborns():
    """SEABORN_THEME (what use_style applies without importing seaborn) is what seaborn's set_theme sets
    for the installed seaborn, value for value after matplotlib's validation; on failure, paste the
    printed dictionary into style.py."""
    import matplotlib as mpl

    with mpl.rc_context():
        mpl.rcParams.update(style.SEABORN_THEME)
        frozen = {k: mpl.rcParams[k] for k in style.SEABORN_THEME}
    from_seaborn = style.seaborn_theme()
    assert frozen == from_seaborn, f"seaborn's theme changed; SEABORN_THEME = {from_seaborn!r}"
    # a theme with one value off is noticed: the comparison is not vacuous
    with mpl.rc_context():
        mpl.rcParams.update({**style.SEABORN_THEME, "axes.linewidth": 1.5})
        assert {k: mpl.rcParams[k] for k in style.SEABORN_THEME} != from_seaborn


def test_the_figure_modules_and_their_style_do_not_import_seaborn():
    """A figure job imports the plotting modules and applies the style: seaborn (and the scipy.stats it
    imports, about 2 s) stays out of it."""
    code = ("import sys\n"
            "from ecmfate.plotting import appendix, calibration, diagnostics, snapshots, style, upsilon, video\n"
            "style.use_style()\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'seaborn' or m == 'scipy.stats'))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


def test_save_writes_pdf_and_png_atomically(tmp_path):
    style.use_style()
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2, 2))
    fig.add_subplot().plot([0, 1], [1, 0])
    paths = style.save(fig, tmp_path / "sub" / "fig")
    _check_saved(paths)
    assert paths[0] == tmp_path / "sub" / "fig.pdf"
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(paths[1].stat().st_mode) == 0o666 & ~mask
    # a stem given with its suffix is stripped of it
    assert style.save(fig, tmp_path / "fig2.png", formats=("png",)) == [tmp_path / "fig2.png"]


def test_colours_and_number_format():
    c = style.nu_f_colours([2, 0.25, 1.0, 4, 0.5])
    assert c[0.25] == "tab:blue" and c[1.0] == "tab:red" and c[2.0] == "tab:green"
    assert c[0.5] == style.EXTRA_COLOURS[0] and c[4.0] == style.EXTRA_COLOURS[1]
    assert style.fmt_number(1e-3) == "10^{-3}" and style.fmt_number(0.01) == "10^{-2}"
    assert style.fmt_number(0.1) == "0.1" and style.fmt_number(0.35) == "0.35" and style.fmt_number(2.0) == "2"


# ------------------------------------------------------------------------- snapshots
def test_periodic_images_hand_worked():
    L = 10.0
    view = (-5.0, 5.0, -5.0, 5.0)
    # object 0 sticks out on the right, object 1 in the corner (+x, +y), object 2 inside
    lo = np.array([[4.5, 0.0], [4.6, 4.6], [0.0, 0.0]])
    hi = np.array([[5.5, 0.2], [5.4, 5.4], [1.0, 1.0]])
    imgs = snapshots.periodic_images(lo, hi, view, L)
    got = {(tuple(s), int(i)) for idx, s in imgs for i in idx}
    assert got == {((0.0, 0.0), 0), ((0.0, 0.0), 1), ((0.0, 0.0), 2), ((-10.0, 0.0), 0),
                   ((-10.0, 0.0), 1), ((0.0, -10.0), 1), ((-10.0, -10.0), 1)}


def test_draw_tissue_components():
    from matplotlib.figure import Figure

    p = Params(**SMALL)
    L = p.box_length
    h = 0.5 * L
    # fibre 0 (old) crosses the right edge, fibre 1 (new) inside; they cross at (0, 0) -> one link
    t = Tissue(box_length=L, X=[[h - 0.2, 0.0], [0.0, 3.0]], R=[0.5, 0.4], Y=[[h - 0.3, 2.0], [0.0, 0.0], [0.1, 0.0]],
               theta=[0.0, 0.0, np.pi / 2 - 0.1], is_new=[False, True, False], Z=[[1.0, 1.0], [2.0, -1.0]])
    t.add_links([[1, 2]], [[0.1, 0.0]])
    fig = Figure(figsize=(3, 3))
    ax = fig.add_subplot()
    art = snapshots.draw_tissue(ax, t, p)
    # cell 0 across the right edge is drawn twice; cell 1 once
    assert len(art["cells"].get_offsets()) == 3
    old = art["old_fibres"].get_segments()
    assert len(old) == 3  # fibre 0 and its image, fibre 2
    seg0 = sorted(tuple(np.round(s[:, 0], 6)) for s in old)
    assert (round(h - 0.9, 6), round(h + 0.3, 6)) in seg0 and (round(-h - 0.9, 6), round(-h + 0.3, 6)) in seg0
    assert len(art["new_fibres"].get_segments()) == 1
    np.testing.assert_allclose(art["links"].get_offsets(), t.link_points())
    np.testing.assert_allclose(art["links"].get_offsets(), [[0.1, 0.0]], atol=1e-12)
    assert len(art["signals"].get_offsets()) == 2
    assert sorted(line.get_xdata()[0] for line in art["wound"]) == pytest.approx([-0.5 * t.x_max, 0.5 * t.x_max])
    assert ax.get_xlim() == pytest.approx((-h, h))
    # a zoom window: only what intersects it, no wound line outside it
    ax2 = fig.add_subplot(2, 2, 1)
    art2 = snapshots.draw_tissue(ax2, t, p, window=(-1.0, 1.0, -1.0, 1.0))
    assert art2["cells"] is None and art2["wound"] == [] and len(art2["new_fibres"].get_segments()) == 1
    with pytest.raises(ValueError, match="window"):
        snapshots.draw_tissue(ax2, t, p, window=(1, 0, 0, 1))


def test_nearest_snapshots_picks_the_right_indices():
    L = 12.0
    phases_t = [("homeostasis", 4.0), ("injured", 4.0), ("reconstruction", 4.2), ("reconstruction", 4.5),
                ("reconstruction", 5.0), ("reconstruction", 6.0), ("reconstruction", 14.0), ("reconstruction", 84.0)]
    snaps = [Tissue(box_length=L, t=t, phase=ph) for ph, t in phases_t]
    assert snapshots.nearest_snapshots(snaps, [0.2, 0.5, 1, 2, 10, 80]) == [2, 3, 4, 5, 6, 7]
    assert snapshots.nearest_snapshots(snaps, [0.0, 0.3, 4.0, 7.0, 200.0]) == [2, 2, 5, 6, 7]
    # a tie between 4.2 and 4.5 for 4.35 goes to the earlier snapshot
    assert snapshots.nearest_snapshots(snaps, [0.35]) == [2]
    # the injury time comes from the "injured" snapshot, not from the first one
    snaps2 = [Tissue(box_length=L, t=1.0, phase="homeostasis"), Tissue(box_length=L, t=3.0, phase="injured"),
              Tissue(box_length=L, t=3.5, phase="reconstruction"), Tissue(box_length=L, t=4.4, phase="reconstruction")]
    assert snapshots.nearest_snapshots(snaps2, [0.5, 1.0]) == [2, 3]
    with pytest.raises(ValueError, match="injured"):
        snapshots.nearest_snapshots(snaps[2:], [0.2])
    with pytest.raises(ValueError, match="reconstruction"):
        snapshots.nearest_snapshots(snaps[:2], [0.2])


def test_snapshot_and_model_figures(tmp_path, p_small):
    rows = [reconstruction_snapshots(p_small, 0), reconstruction_snapshots(p_small, 50)]
    times = [0.2, 0.5, 1.0, 2.0]
    labels = [snapshots.row_label(0, 0.25, 0.2), snapshots.row_label(1, 2, 0.5)]
    fig = snapshots.snapshot_figure(rows[0][0], rows, times, p_small, labels=labels, title="test")
    assert len(fig.axes) == 1 + 2 * 5
    heads = [ax.get_title() for ax in fig.axes[1:6]]
    assert heads[0] == "before the cut" and "0.2" in heads[1] and "2" in heads[4]
    assert "(II)" in fig.axes[6].get_ylabel()
    _save(fig, tmp_path, "snap")
    fig = snapshots.model_figure(rows[0], p_small, times=[0.2, 2.0])
    assert len(fig.axes) == 2 * 4
    assert {t.get_text() for t in fig.legends[0].get_texts()} >= {"cells (adipocytes)", "new fibres", "links",
                                                                  "injury signals", "fibres before the injury"}
    _save(fig, tmp_path, "model")


# --------------------------------------------------------------------------- tables
def _quantifier_csv(path, pre, rows, regions=("wound", "domain")):
    """A quantifier CSV: reference row (homeostasis), injured row and reconstruction rows."""
    recs = []
    for reg in regions:
        recs.append({"t": 4.0, "phase": "homeostasis", "region": reg, **pre, "N_E": 1.0, "upsilon": 0.0})
        recs.append({"t": 4.0, "phase": "injured", "region": reg, **pre, "n_cells": 0, "N_E": 0.0, "upsilon": 5.5})
        for r in rows:
            recs.append({"phase": "reconstruction", "region": reg, **r})
    df = pd.DataFrame(recs, columns=["t", "phase", "region", "n_cells", "n_fibers", "n_links", "link_fraction", "E",
                                     "N_C", "A", "N_E", "upsilon"])
    df.to_csv(path, index=False, na_rep="")
    return path


PRE = {"n_cells": 100, "n_fibers": 800, "n_links": 300, "link_fraction": 0.4, "E": 0.5, "N_C": 8.0, "A": 0.6}


def _runs(tmp_path):
    final = {"t": 84.0, "n_cells": 80, "n_fibers": 900, "n_links": 450, "link_fraction": 0.5, "E": 0.2, "N_C": 3.0,
             "A": 0.7, "N_E": 0.8, "upsilon": 1.234}
    early = {"t": 14.0, "n_cells": 10, "n_fibers": 500, "n_links": 100, "link_fraction": 0.2, "E": 0.0, "N_C": 0.0,
             "A": 0.3, "N_E": 0.1, "upsilon": 9.9}
    a = _quantifier_csv(tmp_path / "a.csv", PRE, [early, final])      # rows out of time order on purpose
    b = _quantifier_csv(tmp_path / "b.csv", PRE, [final, early], regions=("wound",))
    base = dict(tissue="regular", chi_l=0.1, nu_d=1e-3, nu_D="0.5")
    return [dict(base, nu_f="0.25", P_f="0.2", seed="1", path=str(a)),
            dict(base, nu_f=2, P_f=0.5, seed=2, path=str(b))]


def test_upsilon_table_rows_and_upsilon(tmp_path):
    runs = _runs(tmp_path)
    table = upsilon_table(runs)
    assert list(table.columns) == UPSILON_COLUMNS
    assert list(zip(table["seed"], table["region"])) == [(1, "wound"), (1, "domain"), (2, "wound")]
    assert table["nu_f"].tolist() == [0.25, 0.25, 2.0] and table["P_f"].dtype == float
    row = table.iloc[0]
    # the final snapshot is the latest reconstruction row, not the last row of the file
    assert row["t"] == 84.0 and row["n_cells"] == 80 and row["upsilon"] == pytest.approx(1.234)
    assert table.iloc[2]["t"] == 84.0 and table.iloc[2]["upsilon"] == pytest.approx(1.234)
    assert (row["n_cells_pre"], row["E_pre"], row["N_C_pre"], row["A_pre"], row["link_fraction_pre"]) == \
        (100, 0.5, 8.0, 0.6, 0.4)
    assert (row["n_links"], row["n_links_pre"], row["n_fibers_pre"], row["t_pre"]) == (450, 300, 800, 4.0)
    # recomputed from the columns: dE = -0.3, dA = 0.1, dN_C = -5, dN_E = 0.8 - 1
    expect = math.sqrt((-0.3 / 0.6) ** 2 + (0.1 / 0.2) ** 2 + (-5 / 10) ** 2 + (-0.2 / 0.2) ** 2)
    again = upsilon_table(runs, recompute=Params())
    assert again["upsilon"].tolist() == pytest.approx([expect] * 3)
    expect2 = math.sqrt((-0.3 / 0.3) ** 2 + (0.1 / 0.2) ** 2 + (-5 / 10) ** 2 + (-0.2 / 0.2) ** 2)
    assert upsilon_table(runs[:1], recompute=Params(E0=0.3))["upsilon"].iloc[0] == pytest.approx(expect2)
    # written and read back
    write_csv_atomic(table, tmp_path / "out" / "ups.csv")
    back = pd.read_csv(tmp_path / "out" / "ups.csv")
    assert len(back) == 3 and back["upsilon"].tolist() == pytest.approx(table["upsilon"].tolist())
    assert upsilon_table([]).empty and list(upsilon_table([]).columns) == UPSILON_COLUMNS


def test_upsilon_table_refuses_csv_without_reference(tmp_path):
    df = pd.read_csv(_runs(tmp_path)[0]["path"])
    bad = tmp_path / "noref.csv"
    df[df["phase"] != "homeostasis"].to_csv(bad, index=False)
    run = dict(_runs(tmp_path)[0], path=str(bad))
    with pytest.raises(ValueError, match=r"noref\.csv.*reference"):
        upsilon_table([run])
    (tmp_path / "junk.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match=r"junk\.csv.*missing column"):
        upsilon_table([dict(run, path=str(tmp_path / "junk.csv"))])
    with pytest.raises(ValueError, match="lacks key"):
        upsilon_table([{"tissue": "x", "path": str(bad)}])


def test_upsilon_series(tmp_path):
    df = read_quantifiers(_runs(tmp_path)[0]["path"])
    s = upsilon_series(df, "wound")
    assert s["t_after_injury"].tolist() == [0.0, 10.0, 80.0]
    assert s["upsilon"].tolist() == pytest.approx([5.5, 9.9, 1.234])
    with pytest.raises(ValueError, match="region"):
        upsilon_series(df, "elsewhere")


def test_table1_marks_defaults_and_lists_grid():
    df = table1(Params(c1=4.0))
    by = df.set_index("name")
    assert set(Params.names()) <= set(df["name"])
    assert by.loc["c1", "source"] == "default (not in the paper); set by the configuration (default 5)"
    assert by.loc["rho_g", "source"] == SOURCE_LABELS["default"] == "default (not in the paper)"
    assert by.loc["c1", "value"] == "4" and "c1 > 0" in by.loc["c1", "reason"]
    assert by.loc["L_f", "source"] == "paper" and by.loc["L_f", "value"] == "1.2" and by.loc["L_f", "reason"] == ""
    assert by.loc["snapshot_times", "value"] == "0.2, 10, 20, 80"
    assert by.loc["x_max", "source"] == "derived from the paper"
    assert float(by.loc["x_max", "value"]) == pytest.approx(math.sqrt(1300) / 2, rel=1e-5)
    # every default carries its reason
    assert (df.loc[df["source"].str.startswith(SOURCE_LABELS["default"]), "reason"].str.len() > 0).all()
    assert (df["source"] == SOURCE_LABELS["default"]).sum() > 10
    md = table1_markdown(df, tissues={"regular": {"chi_l": 0.1, "nu_d": 1e-3}},
                         grid={"tissue": ["regular"], "nu_f": [0.25, 1, 2], "P_f": [0, 0.1], "nu_D": [0.5, 1]})
    lines = md.splitlines()
    first = lines.index(next(ln for ln in lines if ln.startswith("| name")))
    assert lines[first - 1] == ""  # a blank line before the table, else Markdown merges it into the paragraph
    header = [ln for ln in lines if ln.startswith("| name")]
    assert header and header[0].count("|") == 7
    table_lines = [ln for ln in lines if ln.startswith("| ")]
    # every table line has the same number of unescaped separators (pipes inside cells escaped)
    counts = {ln.replace("\\|", "").count("|") for ln in table_lines if not ln.startswith("| tissue")
              and not ln.startswith("| regular")}
    assert counts == {7}
    assert "|Omega|" not in md.replace("\\|", "")  # the domain-area description's pipes are escaped
    assert "- nu_f* (fibre insemination): 0.25, 1, 2" in md and "- nu_D* (signal death): 0.5, 1" in md
    assert "| regular | 0.1 | 0.001 |" in md


# -------------------------------------------------------------------------- upsilon
def _grid_table(seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for tissue, (chi, nud) in {"regular": (0.1, 1e-3), "dynamic": (0.35, 0.1)}.items():
        for nu_D in (0.5, 1.0):
            for nu_f in (0.25, 1.0, 2.0, 4.0):
                for P_f in (0.0, 0.2, 0.5):
                    for seed in (1, 2, 3):
                        u = 3 * abs(P_f - 0.2) * nu_f + rng.uniform(0, 0.3)
                        rows.append(dict(tissue=tissue, chi_l=chi, nu_d=nud, nu_f=nu_f, P_f=P_f, nu_D=nu_D, seed=seed,
                                         region="wound", upsilon=u, N_E=1 - 0.3 * P_f * nu_f, n_links=100 + 500 * P_f,
                                         n_links_pre=150))
    return pd.DataFrame(rows)


def test_upsilon_figures(tmp_path):
    df = _grid_table()
    one = df[(df.tissue == "regular") & (df.nu_D == 0.5)]
    fig = upsilon.upsilon_vs_Pf(one, title="regular")
    ax = fig.axes[0]
    # one error-bar curve per nu_f*, means over the seeds
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert len(labels) == 4 and "(n=3)" in labels[0].replace("$", "").replace(" ", "")
    means = one.groupby(["nu_f", "P_f"])["upsilon"].mean()
    thick = [c.lines[0] for c in ax.containers]  # the data line of each error-bar curve
    ys = sorted(tuple(np.round(np.asarray(ln.get_ydata(), float), 9)) for ln in thick)
    want = sorted(tuple(np.round(means.loc[v].to_numpy(), 9)) for v in (0.25, 1.0, 2.0, 4.0))
    assert ys == want
    colours = {ln.get_color() for ln in thick}
    assert {"tab:blue", "tab:red", "tab:green"} <= colours
    _save(fig, tmp_path, "ups")
    with pytest.raises(ValueError, match="one tissue"):
        upsilon.upsilon_vs_Pf(df[df.nu_D == 0.5])
    mixed = pd.concat([one, one.assign(region="domain")])
    with pytest.raises(ValueError, match="regions"):
        upsilon.upsilon_vs_Pf(mixed)
    assert len(upsilon.upsilon_vs_Pf(mixed, region="domain").axes[0].get_legend().get_texts()) == 4
    panels = {f"({k}) {t}": df[(df.tissue == t) & (df.nu_D == 1.0)] for k, t in zip("AB", ["regular", "dynamic"])}
    panels["(B) dynamic"] = panels["(B) dynamic"].assign(upsilon=lambda d: 3 * d["upsilon"])  # B higher than A
    fig = upsilon.upsilon_panels(panels, suptitle="nu_D = 1")
    assert [a.get_title() for a in fig.axes] == list(panels)
    # the shared Upsilon axis holds every panel's data (not just the first panel's)
    highest = max(float(d["upsilon"].max()) for d in panels.values())
    assert all(a.get_ylim()[0] == 0 and a.get_ylim()[1] >= highest for a in fig.axes)
    _save(fig, tmp_path, "panels")


def test_classify_outcome_rule():
    c = upsilon.classify_outcome
    assert c(0.5, 0.3, 5.0) == "regeneration"        # low Upsilon wins
    assert c(2.0, 0.5, 1.5) == "scar"                # far, cell deficit, dense links
    assert c(2.0, 0.8, 1.0) == "scar"                # both thresholds inclusive
    assert c(2.0, 0.95, 3.0) == "unstructured"       # same number of cells
    assert c(2.0, 0.2, 0.7) == "unstructured"        # fewer links than before
    assert c(1.0, 0.2, float("nan")) == "unstructured"
    assert c(float("nan"), 1.0, 1.0) == "n/a"
    assert c(1.5, 0.5, 1.2, regeneration_max=2.0) == "regeneration"


def test_phase_map(tmp_path):
    df = _grid_table()
    out = upsilon.outcome_table(df)
    assert len(out) == 2 * 2 * 4 * 3 and list(dict.fromkeys(out["tissue"])) == ["regular", "dynamic"]
    r = out[(out.tissue == "regular") & (out.nu_D == 0.5) & (out.nu_f == 4.0) & (out.P_f == 0.5)].iloc[0]
    sub = df[(df.tissue == "regular") & (df.nu_D == 0.5) & (df.nu_f == 4.0) & (df.P_f == 0.5)]
    assert r["upsilon"] == pytest.approx(sub["upsilon"].mean()) and r["n"] == 3
    assert r["link_ratio"] == pytest.approx(350 / 150) and r["N_E"] == pytest.approx(0.4)
    assert r["outcome"] == "scar"
    r0 = out[(out.nu_f == 0.25) & (out.P_f == 0.2)]
    assert set(r0["outcome"]) == {"regeneration"}
    fig = upsilon.phase_map(df)
    heat = [a for a in fig.axes if a.get_images()]
    assert len(heat) == 4
    texts = [t.get_text() for t in heat[0].texts]
    assert len(texts) == 12 and any("scar" in t for t in texts) and any("regeneration" in t for t in texts)
    _save(fig, tmp_path, "phase")
    with pytest.raises(ValueError, match="lacks column"):
        upsilon.phase_map(df.drop(columns=["n_links"]))


# ------------------------------------------------------------------------- appendix
def test_fibre_potential_hand_worked():
    # fibre-fibre, d0_eff = 2 d0 = 0.8: g = 2 sqrt(0.36 + 0.64) = 2; at the centre d = L_f = 1.2
    W = appendix.fibre_potential(np.array([[0.0, 0.0], [0.0, 0.8], [1.0, 0.0], [0.0, 0.5]]), 0.8, 5.0, 1.2)
    d = 2 * math.hypot(0.6, 0.5)
    assert W == pytest.approx([5.0 * (1 - 1.2 / 2), 0.0, 0.0, 5.0 / 2 * (2 - d)])
    # rotated and shifted fibre: same value at the rotated and shifted point
    th = 0.7
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    P = R @ np.array([0.0, 0.5]) + np.array([1.0, -2.0])
    assert appendix.fibre_potential(P, 0.8, 5.0, 1.2, Y=(1.0, -2.0), theta=th) == pytest.approx(W[3])


def test_fibre_potential_agrees_with_mechanics():
    from ecmfate import mechanics

    p = Params()
    pts = [(0.3, 0.5), (0.9, 0.2), (-0.5, -0.7), (0.0, 1.0), (1.1, 0.1)]
    for X in pts:
        # one cell (R = 0.5, W~_k = 12) and one fibre at the origin
        t = Tissue(box_length=p.box_length, X=[X], R=[0.5], Y=[[0.0, 0.0]], theta=[0.0], W_cell=[12.0])
        assert mechanics.energy(t, p) == pytest.approx(
            float(appendix.fibre_potential(np.array(X), p.d0 + 0.5, 12.0, p.L_f)), abs=1e-12)
        # two fibres (the second at X, angle 0.4): W(Y_k; f) + W(Y_f; k), unordered pair counted once
        t2 = Tissue(box_length=p.box_length, Y=[[0.0, 0.0], X], theta=[0.0, 0.4], W_cell=[12.0, 12.0])
        want = (appendix.fibre_potential(np.array(X), 2 * p.d0, p.W_ff, p.L_f)
                + appendix.fibre_potential(np.zeros(2), 2 * p.d0, p.W_ff, p.L_f, Y=X, theta=0.4))
        assert mechanics.energy(t2, p) == pytest.approx(float(want), abs=1e-12)
    assert any(appendix.fibre_potential(np.array(X), p.d0 + 0.5, 12.0, p.L_f) > 0 for X in pts)


def test_cic_weights_match_pic_deposit():
    w = appendix.cic_weights(0.62, 0.36)
    assert w == pytest.approx([0.38 * 0.64, 0.62 * 0.64, 0.62 * 0.36, 0.38 * 0.36]) and w.sum() == pytest.approx(1)
    with pytest.raises(ValueError):
        appendix.cic_weights(1.5, 0.2)
    from ecmfate import fields

    L, n = 10.0, 10
    dx = L / n
    x, y = -5.0 + 3 * dx + 0.62 * dx, -5.0 + 6 * dx + 0.36 * dx
    grid = fields.pic_deposit_reference(np.array([[x, y]]), 1.0, L, n) * dx * dx
    ww = appendix.cic_weights(x, y, -5.0 + 3 * dx, -5.0 + 6 * dx, dx, dx)
    assert [grid[3, 6], grid[4, 6], grid[4, 7], grid[3, 7]] == pytest.approx(list(ww))


def test_appendix_figures(tmp_path):
    p = Params()
    fig = appendix.potential_figure(p)
    assert len([a for a in fig.axes if a.get_title().startswith(("(A)", "(B)"))]) == 2
    _save(fig, tmp_path, "pot")
    _save(appendix.pic_figure(), tmp_path, "pic")
    fig = appendix.psi_figure(p)
    ax = fig.axes[0]
    assert [ln.get_color() for ln in ax.lines] == list(appendix.PSI_COLOURS)
    for ln, h in zip(ax.lines, appendix.H_S_VALUES):
        z, v = ln.get_data()
        assert v[0] == pytest.approx(0.5) and v[-1] == pytest.approx(0.5 * (1 + math.tanh(1 / h)))
    _save(fig, tmp_path, "psi")


# ---------------------------------------------------------------------------- video
def _has_encoder():
    try:
        video.ffmpeg_executable()
        return True
    except RuntimeError:
        return False


@pytest.mark.skipif(not _has_encoder(), reason="no video encoder (pip install imageio-ffmpeg)")
def test_render_video_writes_mp4(tmp_path, p_small):
    snaps = reconstruction_snapshots(p_small, 3, times=(0.5, 1.0))
    frames = snaps[1:]
    out = video.render_video(snaps[0], frames, (np.array([0.0, 0.5, 1.0]), np.array([5.0, 2.0, 1.0])), p_small,
                             tmp_path / "v" / "S1.mp4", fps=4)
    data = out.read_bytes()
    assert out == tmp_path / "v" / "S1.mp4" and len(data) > 2000 and data[4:8] == b"ftyp"
    assert [f.name for f in out.parent.iterdir()] == ["S1.mp4"]
    # a dpi giving odd frame sizes still encodes (H.264 needs even sizes)
    odd = video.render_video(snaps[0], frames[:1], ([0.0], [1.0]), p_small, tmp_path / "odd.mp4", fps=2, dpi=73)
    assert odd.stat().st_size > 1000


def test_render_video_without_encoder(monkeypatch, tmp_path, p_small):
    import builtins
    import shutil

    real_import = builtins.__import__

    def no_imageio(name, *a, **k):
        if name == "imageio_ffmpeg":
            raise ImportError(name)
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_imageio)
    monkeypatch.setattr(shutil, "which", lambda *a, **k: None)
    snaps = reconstruction_snapshots(p_small, 4, times=(0.5,))
    with pytest.raises(RuntimeError, match="no video encoder: pip install imageio-ffmpeg"):
        video.render_video(snaps[0], snaps[1:], ([0.0], [1.0]), p_small, tmp_path / "x.mp4")
    assert not list(tmp_path.iterdir())


# -------------------------------------------------------------------------- scripts
class _NL(list):
    """Stand-in for Snakemake's named lists (index and attribute access)."""

    def __init__(self, *items, **named):
        super().__init__([*items, *named.values()])
        for k, v in named.items():
            setattr(self, k, v)


def _run_script(name, tmp_path, input=(), output=(), params=None, wildcards=None, threads=1, config=None):
    def nl(x):
        return x if isinstance(x, _NL) else _NL(*x)

    smk = types.SimpleNamespace(input=nl(input), output=nl(output), params=types.SimpleNamespace(**(params or {})),
                                wildcards=types.SimpleNamespace(**(wildcards or {})),
                                log=_NL(str(tmp_path / "logs" / f"{name}.log")), threads=threads, config=config or {})
    Path(smk.log[0]).parent.mkdir(parents=True, exist_ok=True)
    runpy.run_path(str(ROOT / "workflow" / "scripts" / f"{name}.py"), init_globals={"snakemake": smk},
                   run_name="__main__")
    return Path(smk.log[0]).read_text()


def test_scripts_tables_and_upsilon_figures(tmp_path):
    runs = _runs(tmp_path)
    out = tmp_path / "results"
    log = _run_script("upsilon_table", tmp_path, input=_NL(csv=[r["path"] for r in runs]),
                      output=[str(out / "ups.csv")], params={"runs": runs})
    assert "3 rows" in log
    table = pd.read_csv(out / "ups.csv")
    assert len(table) == 3 and table["upsilon"].notna().all()
    tissues = {"regular": {"chi_l": 0.1, "nu_d": 1e-3}}
    _run_script("fig_upsilon", tmp_path, input=_NL(csv=[r["path"] for r in runs]),
                output=_NL(pdf=str(out / "f5.pdf"), png=str(out / "f5.png")),
                params={"spec": {"tissues": ["regular"], "nu_D": 0.5}, "runs": runs, "tissues": tissues,
                        "region": "wound"}, wildcards={"upsfig": "f5"})
    _check_saved([out / "f5.pdf", out / "f5.png"])
    _run_script("fig_phase_upsilon", tmp_path, input=_NL(table=str(out / "ups.csv")),
                output=_NL(pdf=str(out / "ph.pdf"), png=str(out / "ph.png")), params={"region": "wound"})
    _check_saved([out / "ph.pdf", out / "ph.png"])
    _run_script("table1", tmp_path, output=_NL(csv=str(out / "t1.csv"), md=str(out / "t1.md")),
                params={"model": {"c1": 4.0}, "tissues": tissues,
                        "grid": {"tissue": ["regular"], "nu_f": [0.25], "P_f": [0.2], "nu_D": [0.5]}})
    t1 = pd.read_csv(out / "t1.csv").set_index("name")
    assert str(t1.loc["c1", "value"]) == "4" and "default (not in the paper)" in (out / "t1.md").read_text()
    _run_script("fig_appendix", tmp_path, output=_NL(pdf=str(out / "a3.pdf"), png=str(out / "a3.png")),
                params={"model": {}}, wildcards={"appfig": "figA3_psi"})
    _check_saved([out / "a3.pdf", out / "a3.png"])
    # a failing script writes its traceback to the log and raises
    with pytest.raises(ValueError, match="unknown appendix figure"):
        _run_script("fig_appendix", tmp_path, output=_NL(pdf=str(out / "x.pdf"), png=str(out / "x.png")),
                    params={"model": {}}, wildcards={"appfig": "figA9"})
    assert "Traceback" in (tmp_path / "logs" / "fig_appendix.log").read_text()


def test_scripts_under_real_snakemake(tmp_path):
    """The scripts run by Snakemake itself (its own ``snakemake`` object: named input/output,
    params, wildcards, log), through a small Snakefile of three rules of the workflow's shape."""
    import subprocess
    import sys

    runs = _runs(tmp_path)
    scripts = ROOT / "workflow" / "scripts"
    tissues = {"regular": {"chi_l": 0.1, "nu_d": 1e-3}}
    grid = {"tissue": ["regular"], "nu_f": [0.25], "P_f": [0.2], "nu_D": [0.5]}
    (tmp_path / "Snakefile").write_text(f"""
RUNS = {runs!r}
rule all:
    input: "out/t1.csv", "out/t1.md", "out/figA3_psi.pdf", "out/figA3_psi.png", "out/ups.csv"
rule table1:
    output: csv="out/t1.csv", md="out/t1.md"
    params: model={{"c1": 4.0}}, tissues={tissues!r}, grid={grid!r}
    log: "logs/table1.log"
    script: "{scripts / 'table1.py'}"
rule fig_appendix:
    output: pdf="out/{{appfig}}.pdf", png="out/{{appfig}}.png"
    params: model={{}}
    log: "logs/{{appfig}}.log"
    script: "{scripts / 'fig_appendix.py'}"
rule upsilon_table:
    input: csv=[r["path"] for r in RUNS]
    output: "out/ups.csv"
    params: runs=RUNS
    log: "logs/upsilon_table.log"
    script: "{scripts / 'upsilon_table.py'}"
""")
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONHOME")}
    proc = subprocess.run([str(Path(sys.executable).parent / "snakemake"), "--cores", "1", "--quiet", "all"],
                          cwd=tmp_path, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = tmp_path / "out"
    t1 = pd.read_csv(out / "t1.csv").set_index("name")
    assert str(t1.loc["c1", "value"]) == "4" and "default (not in the paper)" in (out / "t1.md").read_text()
    assert "Table 1:" in (tmp_path / "logs" / "table1.log").read_text()
    _check_saved([out / "figA3_psi.pdf", out / "figA3_psi.png"])
    assert "figA3_psi written" in (tmp_path / "logs" / "figA3_psi.log").read_text()
    table = pd.read_csv(out / "ups.csv")
    assert len(table) == 3 and table["upsilon"].notna().all()
    assert "3 rows" in (tmp_path / "logs" / "upsilon_table.log").read_text()
    assert sorted(p.name for p in out.iterdir()) == ["figA3_psi.pdf", "figA3_psi.png", "t1.csv", "t1.md", "ups.csv"]


def test_scripts_snapshot_figures_and_video(tmp_path, p_small):
    out = tmp_path / "results"
    paths = []
    for k, (nu_f, P_f) in enumerate([(0.25, 0.2), (2.0, 0.5)]):
        params = p_small.replace(chi_l=0.1, nu_d=1e-3, nu_f=nu_f, P_f=P_f)
        paths.append(io.write_run(tmp_path / f"run{k}.h5", params, reconstruction_snapshots(p_small, 7 * k), {},
                                  {"test": True}))
    spec = {"tissue": "regular", "nu_D": 0.5, "seed": 1, "rows": [[0.25, 0.2], [2, 0.5]]}
    _run_script("fig_snapshots", tmp_path, input=_NL(runs=[str(p) for p in paths]),
                output=_NL(pdf=str(out / "fig3.pdf"), png=str(out / "fig3.png")),
                params={"spec": spec, "tissue": {"chi_l": 0.1, "nu_d": 1e-3}, "times": [0.2, 0.5, 1.0, 2.0]},
                wildcards={"snapfig": "fig3"})
    _check_saved([out / "fig3.pdf", out / "fig3.png"])
    _run_script("fig_model", tmp_path, input=_NL(run=str(paths[1])),
                output=_NL(pdf=str(out / "fig1.pdf"), png=str(out / "fig1.png")),
                params={"point": {"tissue": "regular"}, "times": [0.2, 2.0]})
    _check_saved([out / "fig1.pdf", out / "fig1.png"])
    if not _has_encoder():
        pytest.skip("no video encoder (pip install imageio-ffmpeg)")
    csv = _quantifier_csv(tmp_path / "v.csv", PRE, [
        {"t": 4.0 + tau, "n_cells": 5, "n_fibers": 50, "n_links": 9, "link_fraction": 0.3, "E": 0.1, "N_C": 1.0,
         "A": 0.5, "N_E": 0.05, "upsilon": 3.0 - tau} for tau in (0.2, 0.5, 1.0, 2.0)])
    log = _run_script("video", tmp_path, input=_NL(run=str(paths[0]), csv=str(csv)), output=[str(out / "S1.mp4")],
                      params={"point": {"tissue": "regular", "seed": 1}, "fps": 4, "region": "wound"},
                      wildcards={"video": "S1"})
    assert "5 frames" in log and (out / "S1.mp4").read_bytes()[4:8] == b"ftyp"


# ------------------------------------------------------------------------- captions
def test_report_captions_render():
    """Every caption the rules reference renders with Jinja (undefined names fail) and docutils
    (warnings fail), with the paper config's values."""
    jinja2 = pytest.importorskip("jinja2")
    docutils_core = pytest.importorskip("docutils.core")
    yaml = pytest.importorskip("yaml")
    cfg = yaml.safe_load((ROOT / "config" / "config.yaml").read_text())
    F, T = cfg["figures"], cfg["tissues"]
    ns = types.SimpleNamespace
    cases = [
        ("workflow.rst", ns(config=cfg)),
        ("upsilon_table.rst", ns(config=cfg, params=ns(), wildcards=ns())),
        ("fig1_model.rst", ns(config=cfg, params=ns(point=F["model"], times=F["times_after_injury"]), wildcards=ns())),
        ("fig_snapshots.rst", ns(config=cfg, params=ns(spec=F["snapshots"]["fig4_dynamic"], tissue=T["dynamic"],
                                                       times=F["times_after_injury"]), wildcards=ns(snapfig="fig4"))),
        ("fig_upsilon.rst", ns(config=cfg, params=ns(spec=F["upsilon"]["fig8_upsilon_nuD1"], tissues=T,
                                                     region="wound"), wildcards=ns(upsfig="fig8"))),
        ("phase_upsilon.rst", ns(config=cfg, params=ns(region="wound"), wildcards=ns())),
        ("table1.rst", ns(config=cfg, params=ns(model={"c1": 4.0}, tissues=T, grid=cfg["grid"]), wildcards=ns())),
        ("video.rst", ns(config=cfg, params=ns(point=F["videos"]["S4"], fps=8, region="wound"),
                         wildcards=ns(video="S4"))),
        ("fig_diagnostics.rst", ns(config=cfg, params=ns(title="fig3: tissue regular"), wildcards=ns(diagfig="fig3"))),
    ] + [("fig_appendix.rst", ns(config=cfg, params=ns(model={}), wildcards=ns(appfig=a)))
         for a in ("figA1_potential", "figA2_pic", "figA3_psi")]
    rules = "".join((ROOT / "workflow" / "rules" / f).read_text() for f in ("analyse.smk", "figures.smk"))
    referenced = set(re.findall(r'caption="\.\./report/([a-z0-9_]+\.rst)"', rules))
    assert referenced <= {c[0] for c in cases}
    env = jinja2.Environment(trim_blocks=True, lstrip_blocks=True, undefined=jinja2.StrictUndefined)
    texts = {}
    for fname, sm in cases:
        text = env.from_string((ROOT / "workflow" / "report" / fname).read_text()).render(snakemake=sm)
        docutils_core.publish_parts(text, writer="html", settings_overrides={"halt_level": 2, "report_level": 2})
        texts.setdefault(fname, []).append(text)
    assert "Figure 2" in texts["workflow.rst"][0] and "Not rebuilt" in texts["workflow.rst"][0]
    assert "(II) ν_f* = 2, P_f = 0.5" in texts["fig_snapshots.rst"][0]
    assert "(C) the tissue **dynamic**" in texts["fig_upsilon.rst"][0]
    assert [("fiberrep" in t, "schemePIC" in t, "psi" in t) for t in texts["fig_appendix.rst"]] == \
        [(True, False, False), (False, True, False), (False, False, True)]
