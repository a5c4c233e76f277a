"""Tables: the Upsilon table over the grid, Table 1 (parameters), and small CSV helpers.

**Upsilon table** (:func:`upsilon_table`). Input: one quantifier CSV per run (written by
``ecmfate quantify``: one row per snapshot and region, columns t, phase, region, n_cells,
n_fibers, n_links, link_fraction, E, N_C, A, N_E, upsilon). For every run and region the table
keeps the *final* snapshot (the last "reconstruction" row, t_inj + 80 t_ref in the paper) and the
*reference* (the "homeostasis" row: the tissue just before the cut, t_inj^-), and Upsilon of the
paper's Sec. 3.3::

    Upsilon = sqrt((dE/E0)^2 + (dA/A0)^2 + (dN_C/N_C0)^2 + (dN_E/N_E0)^2),   dX = X_final - X_pre,
    N_E = n_cells / n_cells_pre   (model-notes sec. 10)

By default Upsilon is the CSV's own value in the final row (computed by the quantifier stage
with the run's normalisations E0, A0, N_C0, N_E0); with ``recompute=Params(...)`` it is computed
again from the columns with that Params' normalisations.

**Table 1** (:func:`table1`): every field of :class:`ecmfate.params.Params` with its symbol,
value, description and source; the values the paper does not give are marked
"default (not in the paper)" with the reason.
"""

from __future__ import annotations

import math
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from .params import Params, parameter_table

__all__ = ["UPSILON_COLUMNS", "RUN_KEYS", "read_quantifiers", "upsilon_table", "upsilon_series", "table1",
           "table1_markdown", "grid_markdown", "write_csv_atomic", "write_text_atomic", "atomic_output",
           "SOURCE_LABELS"]

#: Grid keys of one run (the manifest of the workflow).
RUN_KEYS = ("tissue", "chi_l", "nu_d", "nu_f", "P_f", "nu_D", "seed")
#: Columns of :func:`upsilon_table`, in this order.
UPSILON_COLUMNS = [
    *RUN_KEYS, "region", "t", "n_cells", "n_fibers", "E", "N_C", "A", "N_E", "link_fraction",
    "n_cells_pre", "E_pre", "N_C_pre", "A_pre", "link_fraction_pre", "upsilon",
    # beyond the brief's list: what the outcome reading of the phase map needs
    "n_links", "n_fibers_pre", "n_links_pre", "t_pre",
]
_CSV_NEEDED = ("t", "phase", "region", "n_cells", "n_fibers", "n_links", "link_fraction", "E", "N_C", "A", "N_E",
               "upsilon")
_FLOAT_KEYS = ("chi_l", "nu_d", "nu_f", "P_f", "nu_D")

#: How Table 1 names each ``source`` of :func:`ecmfate.params.parameter_table`.
SOURCE_LABELS = {
    "paper": "paper",
    "derived": "derived from the paper",
    "default": "default (not in the paper)",
}


# ----------------------------------------------------------------------- file helpers
def _default_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextmanager
def atomic_output(path, ext: str = ""):
    """Context manager yielding a temporary path in ``path``'s folder (created if needed), named by
    :func:`ecmfate.io.temp_path` (``.<name>.<pid>@<host>.tmp[.<ext>]``, the scheme that
    :func:`ecmfate.io.sweep_stale_temps` and the tests know; give ``ext`` where a writer infers the
    format from the extension). Stale temporary files of ``path`` left by killed writers are
    removed first. On success the temporary file gets the usual permissions (0666 less the umask)
    and is renamed to ``path``; on failure it is removed."""
    from .io import sweep_stale_temps, temp_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale_temps(path)
    tmp = temp_path(path, ext=ext)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, _default_mode())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _atomic(path, write) -> Path:
    with atomic_output(path) as tmp:
        write(tmp)
    return Path(path)


def write_csv_atomic(df: pd.DataFrame, path) -> Path:
    """``df.to_csv(path, index=False)`` (missing values empty) through a temporary file + rename."""
    return _atomic(path, lambda tmp: df.to_csv(tmp, index=False, na_rep=""))


def write_text_atomic(text: str, path) -> Path:
    """Write ``text`` (UTF-8) through a temporary file + rename."""
    return _atomic(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def read_quantifiers(path) -> pd.DataFrame:
    """Read one quantifier CSV, checking its columns (ValueError naming the file)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such quantifier file")
    try:
        df = pd.read_csv(path)
    except (pd.errors.EmptyDataError, pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not a readable quantifier CSV ({exc})") from None
    missing = [c for c in _CSV_NEEDED if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: not a quantifier CSV, missing column(s) {missing}")
    df["phase"] = df["phase"].astype(str)
    df["region"] = df["region"].astype(str)
    return df


# ------------------------------------------------------------------------ Upsilon
def _upsilon(final: Mapping, pre: Mapping, params: Params) -> float:
    """Upsilon of the paper's Sec. 3.3 with N_E = n_cells/n_cells_pre (NaN if n_cells_pre = 0)."""
    if not pre["n_cells"]:
        return float("nan")
    n_e = float(final["n_cells"]) / float(pre["n_cells"])
    terms = ((final["E"] - pre["E"]) / params.E0, (final["A"] - pre["A"]) / params.A0,
             (final["N_C"] - pre["N_C"]) / params.N_C0, (n_e - 1.0) / params.N_E0)
    return math.sqrt(sum(float(x) ** 2 for x in terms))


def _run_values(run: Mapping) -> dict:
    missing = [k for k in (*RUN_KEYS, "path") if k not in run]
    if missing:
        raise ValueError(f"run description {dict(run)!r} lacks key(s) {missing}")
    out = {"tissue": str(run["tissue"])}
    for k in _FLOAT_KEYS:
        out[k] = float(run[k])
    out["seed"] = int(run["seed"])
    return out


def upsilon_table(runs: Sequence[Mapping], recompute: Params | None = None) -> pd.DataFrame:
    """One row per run and region (in the order of ``runs``, regions in file order) with the
    columns :data:`UPSILON_COLUMNS`: the run's grid values, the final snapshot's quantifiers
    (t, n_cells, n_fibers, E, N_C, A, N_E, link_fraction, n_links), the pre-injury ones (``*_pre``)
    and Upsilon (see the module docstring).

    Each run is a mapping with keys tissue, chi_l, nu_d, nu_f, P_f, nu_D, seed and path (its
    quantifier CSV). A CSV without a reference row (phase "homeostasis") or without a final
    "reconstruction" row for a region raises ValueError naming the file."""
    rows = []
    for run in runs:
        keys = _run_values(run)
        path = run["path"]
        df = read_quantifiers(path)
        if df.empty:
            raise ValueError(f"{path}: the quantifier file has no rows")
        for region in dict.fromkeys(df["region"]):
            sub = df[df["region"] == region]
            ref = sub[sub["phase"] == "homeostasis"]
            if ref.empty:
                raise ValueError(f"{path}: no reference row (phase 'homeostasis', the tissue just before the cut) "
                                 f"for region {region!r}, so Upsilon cannot be computed; phases present: "
                                 f"{sorted(sub['phase'].unique())}")
            rec = sub[sub["phase"] == "reconstruction"]
            if rec.empty:
                raise ValueError(f"{path}: no 'reconstruction' row for region {region!r}: not a reconstruction run")
            pre = ref.iloc[0]
            fin = rec.loc[rec["t"].astype(float).idxmax()] if rec["t"].notna().any() else rec.iloc[-1]
            if recompute is not None:
                ups = _upsilon(fin, pre, recompute)
            else:
                ups = float(fin["upsilon"]) if pd.notna(fin["upsilon"]) else float("nan")
            n_e = fin["N_E"]
            if pd.isna(n_e) and pre["n_cells"]:
                n_e = float(fin["n_cells"]) / float(pre["n_cells"])
            rows.append({
                **keys, "region": region, "t": float(fin["t"]),
                "n_cells": int(fin["n_cells"]), "n_fibers": int(fin["n_fibers"]),
                "E": float(fin["E"]), "N_C": float(fin["N_C"]), "A": float(fin["A"]),
                "N_E": float(n_e) if pd.notna(n_e) else float("nan"), "link_fraction": float(fin["link_fraction"]),
                "n_cells_pre": int(pre["n_cells"]), "E_pre": float(pre["E"]), "N_C_pre": float(pre["N_C"]),
                "A_pre": float(pre["A"]), "link_fraction_pre": float(pre["link_fraction"]), "upsilon": ups,
                "n_links": int(fin["n_links"]), "n_fibers_pre": int(pre["n_fibers"]),
                "n_links_pre": int(pre["n_links"]), "t_pre": float(pre["t"]),
            })
    out = pd.DataFrame(rows, columns=UPSILON_COLUMNS)
    if not rows:
        out = out.astype({k: float for k in (*_FLOAT_KEYS, "t", "upsilon")})
    return out


def upsilon_series(df: pd.DataFrame, region: str) -> pd.DataFrame:
    """Upsilon(t) of one run for the videos: the rows of ``region`` with phase "injured" or
    "reconstruction", as columns t, t_after_injury (t - t_inj, t_inj the injured row's t, else the
    reference row's t), upsilon. ``df``: a quantifier CSV read with :func:`read_quantifiers`."""
    sub = df[df["region"] == region]
    if sub.empty:
        raise ValueError(f"no rows for region {region!r} (regions: {sorted(df['region'].unique())})")
    inj = sub[sub["phase"] == "injured"]
    ref = sub[sub["phase"] == "homeostasis"]
    if not inj.empty:
        t_inj = float(inj["t"].iloc[0])
    elif not ref.empty:
        t_inj = float(ref["t"].iloc[0])
    else:
        raise ValueError("no 'injured' or 'homeostasis' row to define the injury time")
    s = sub[sub["phase"].isin(["injured", "reconstruction"])].sort_values("t", kind="stable")
    return pd.DataFrame({"t": s["t"].to_numpy(float), "t_after_injury": s["t"].to_numpy(float) - t_inj,
                         "upsilon": pd.to_numeric(s["upsilon"], errors="coerce").to_numpy(float)})


# ------------------------------------------------------------------------ Table 1
def _fmt_value(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, (tuple, list)):
        return ", ".join(_fmt_value(x) for x in v)
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _derived_rows(params: Params) -> list[tuple]:
    g_ff = params.g(2 * params.d0)
    g_cf = params.g(params.d0 + params.R_max)
    return [
        ("box_length", "2 x_max", params.box_length, "side of the periodic square Omega = sqrt(|Omega|)"),
        ("x_max", "x_max", params.x_max, "half side; the injury removes |x| <= x_max/2"),
        ("nu_l", "nu_l", params.nu_l, "linking frequency per crossing pair nu_l = chi_l/(1-chi_l) nu_d "
                                      "(default tissue values; the grid sets chi_l, nu_d per tissue)"),
        ("K_g", "K_g", params.K_g, "growth per step K_g = R_max^3 dt / t_g"),
        ("g_ff", "g(2 d0)", g_ff, "support of the fibre-fibre potential g = 2 sqrt(L_f^2/4 + (2 d0)^2)"),
        ("g_cf_Rmax", "g(d0 + R_max)", g_cf, "support of the cell-fibre potential for a cell of radius R_max"),
        ("pic_n", "sqrt(N_Omega)", params.pic_n, "PIC nodes per side of the periodic grid"),
        ("pic_spacing", "Delta x", params.pic_spacing, "PIC grid spacing"),
        ("sample_area", "S", params.sample_area, "area per insemination sample point S = |Omega|/N_Omega"),
    ]


def table1(params: Params | None = None, derived: bool = True) -> pd.DataFrame:
    """Table 1 from the parameters actually used: one row per :class:`Params` field with columns
    name, symbol, value, description, source ("paper" / "derived from the paper" / "default (not in
    the paper)") and reason (why the default was chosen), then (``derived``) the derived
    quantities. Values are text (tuples joined by ", ", floats to 6 significant digits)."""
    params = params or Params()
    defaults = Params()
    rows = []
    for r in parameter_table(params):
        source = SOURCE_LABELS.get(r["source"], r["source"])
        default = getattr(defaults, r["name"])
        if r["value"] != default:
            source += f"; set by the configuration (default {_fmt_value(default)})"
        rows.append({"name": r["name"], "symbol": r["symbol"] or r["name"], "value": _fmt_value(r["value"]),
                     "description": r["description"], "source": source, "reason": r["reason"]})
    if derived:
        for name, sym, val, desc in _derived_rows(params):
            rows.append({"name": name, "symbol": sym, "value": _fmt_value(val), "description": desc,
                         "source": SOURCE_LABELS["derived"], "reason": ""})
    return pd.DataFrame(rows, columns=["name", "symbol", "value", "description", "source", "reason"])


def _md_cell(x) -> str:
    s = "" if x is None or (isinstance(x, float) and np.isnan(x)) else str(x)
    return s.replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")


def _md_table(df: pd.DataFrame) -> str:
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(_md_cell(v) for v in row) + " |")
    return "\n".join(lines)


def grid_markdown(tissues: Mapping[str, Mapping] | None = None, grid: Mapping[str, Sequence] | None = None,
                  seeds: Sequence | None = None) -> str:
    """Markdown of the reconstruction grid: the tissue types (chi_l, nu_d) and the nu_f*, P_f,
    nu_D* values (and seeds) of the parameter study."""
    out = []
    if tissues:
        out += ["## Tissue types", "", _md_table(pd.DataFrame(
            [{"tissue": k, "chi_l": _fmt_value(float(v["chi_l"])), "nu_d": _fmt_value(float(v["nu_d"]))}
             for k, v in tissues.items()])), ""]
    if grid or seeds:
        out += ["## Reconstruction grid", ""]
        names = {"tissue": "tissues", "nu_f": "nu_f* (fibre insemination)", "P_f": "P_f (linking of new fibres)",
                 "nu_D": "nu_D* (signal death)"}
        for key, label in names.items():
            if grid and key in grid:
                out.append(f"- {label}: " + ", ".join(_fmt_value(v) for v in grid[key]))
        if seeds:
            out.append("- seeds: " + ", ".join(str(s) for s in seeds))
        out.append("")
    return "\n".join(out)


def table1_markdown(df: pd.DataFrame, tissues: Mapping | None = None, grid: Mapping | None = None,
                    seeds: Sequence | None = None) -> str:
    """Markdown of :func:`table1` (``|`` escaped), followed by the grid (:func:`grid_markdown`)."""
    n_def = int(df["source"].str.startswith(SOURCE_LABELS["default"]).sum()) if "source" in df.columns else 0
    head = ["# Table 1: parameters of the simulations", "",
            "Values as used by the simulations (ecmfate.params.Params with the configuration's overrides). "
            f"Rows marked \"{SOURCE_LABELS['default']}\" ({n_def}) are choices of this re-implementation: "
            "the paper does not give them; the reason column says why.", ""]
    text = "\n".join(head) + "\n" + _md_table(df) + "\n"
    grid_text = grid_markdown(tissues, grid, seeds)
    if grid_text:
        text += "\n" + grid_text
    return text
