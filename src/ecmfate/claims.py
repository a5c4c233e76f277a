# ruff: noqa: E501  (the quotes of the paper are long lines)
"""The claims report: every qualitative claim of the paper's Results and Discussion that
the grid can test, with the sentence it comes from, the test, the measured numbers and a verdict.

Input: the upsilon table (``results/tables/upsilon.csv``, :func:`ecmfate.tables.upsilon_table`),
one region (the config's ``region``, default the wound). Outcomes are read per grid point (tissue,
nu_D*, nu_f*, P_f) from the means over the seeds by :func:`ecmfate.outcomes.outcome_table`, the
same rule as the phase figure. Tissues are recognised by their unlinking frequency nu_d (regular
1e-3, moderate 1e-2, dynamic 1e-1), whatever the config calls them.

Each claim's verdict is "holds", "fails", or "untestable" (the grid lacks the points it needs;
the measured column then says which). Thresholds are module constants, listed in the ``test``
column of every row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pandas as pd

from .outcomes import outcome_table, rule_text

__all__ = ["CLAIMS", "CLAIM_COLUMNS", "Claim", "claims_table", "claims_markdown", "TISSUE_NU_D",
           "LINK_FRACTION_TOL", "AGREEMENT_MIN", "LOBULE_E", "LOBULE_E_TOL", "LOBULE_N_C_MIN"]

#: nu_d of the paper's three tissues
TISSUE_NU_D = {"regular": 1e-3, "moderate": 1e-2, "dynamic": 1e-1}
#: |measured - stated| allowed for the pre-injury link fractions "around 40 %" and "around 35 %"
LINK_FRACTION_TOL = 0.05
#: fraction of grid points (or P_f values) that must agree for "the same results"/"the same outcome"
AGREEMENT_MIN = 0.8
#: lobules before the injury: E within LOBULE_E +- LOBULE_E_TOL and N_C >= LOBULE_N_C_MIN
LOBULE_E, LOBULE_E_TOL, LOBULE_N_C_MIN = 0.6, 0.2, 5.0
#: the nu_D* of Figs. 5-7 (Fig. 8 is nu_D* = 1)
NU_D_MAIN = 0.5
CLAIM_COLUMNS = ["id", "section", "quote", "test", "measured", "verdict"]


class _Untestable(Exception):
    """The grid lacks what the claim needs (message: what)."""


@dataclass(frozen=True)
class Claim:
    id: str
    section: str
    quote: str  # the sentence of injury-paper.tex, as written there
    test: str
    check: Callable[["_Grid"], tuple[bool, str]]


# ------------------------------------------------------------------ the grid seen by the claims
class _Grid:
    def __init__(self, table: pd.DataFrame, region: str | None):
        self.raw = table if region is None or "region" not in table.columns else table[table["region"] == region]
        if self.raw.empty:
            raise ValueError(f"claims: the upsilon table has no rows for region {region!r}")
        self.out = outcome_table(self.raw)
        names = {}
        for t, nu_d in self.raw.groupby("tissue")["nu_d"].first().items():
            for label, v in TISSUE_NU_D.items():
                if math.isclose(float(nu_d), v, rel_tol=1e-6):
                    names[t] = label
        self.out["kind"] = self.out["tissue"].map(names)
        self.raw = self.raw.assign(kind=self.raw["tissue"].map(names))

    def points(self, kind, nu_D=NU_D_MAIN, nu_f=None, P_f=None) -> pd.DataFrame:
        o = self.out[self.out["kind"] == kind]
        if nu_D is not None:
            o = o[np.isclose(o["nu_D"], nu_D)]
        if nu_f is not None:
            o = o[np.isclose(o["nu_f"], nu_f)]
        if P_f is not None:
            o = o[np.isclose(o["P_f"], P_f)]
        if o.empty:
            what = ", ".join(f"{k} = {v:g}" for k, v in (("nu_D*", nu_D), ("nu_f*", nu_f), ("P_f", P_f)) if v is not None)
            raise _Untestable(f"no {kind} tissue point with {what}" if what else f"no {kind} tissue in the grid")
        return o

    def point(self, kind, nu_f, P_f, nu_D=NU_D_MAIN) -> pd.Series:
        return self.points(kind, nu_D, nu_f, P_f).iloc[0]


def _pm(m, sd) -> str:
    return f"{m:.2f} ± {sd:.2f}"


def _describe(r: pd.Series) -> str:
    return (f"{r['kind']} (ν_f* {r['nu_f']:g}, P_f {r['P_f']:g}, ν_D* {r['nu_D']:g}): Υ {_pm(r['upsilon'], r['upsilon_sd'])}, "
            f"N_E {_pm(r['N_E'], r['N_E_sd'])}, links/links_pre {_pm(r['link_ratio'], r['link_ratio_sd'])} "
            f"(n = {int(r['n'])}) → {r['outcome']}")


def _outcome_is(kind, nu_f, P_f, wanted):
    def check(g: _Grid):
        r = g.point(kind, nu_f, P_f)
        ok = r["outcome"] in wanted if isinstance(wanted, tuple) else r["outcome"] == wanted
        return ok, _describe(r)
    return check


def _outcome_not(kind, nu_f, P_f, unwanted):
    def check(g: _Grid):
        r = g.point(kind, nu_f, P_f)
        return r["outcome"] != unwanted, _describe(r)
    return check


def _counts(o: pd.DataFrame) -> str:
    c = o["outcome"].value_counts().to_dict()
    return ", ".join(f"{k} {c[k]}" for k in ("regeneration", "unstructured", "overfilled", "scar", "n/a") if k in c)


def _list(o: pd.DataFrame) -> str:
    return "; ".join(f"(ν_f* {r.nu_f:g}, P_f {r.P_f:g}) Υ {_pm(r.upsilon, r.upsilon_sd)} {r.outcome}"
                     for r in o.itertuples())


# ------------------------------------------------------------------ the checks
def _pre_link_fraction(kind, target):
    def check(g: _Grid):
        raw = g.raw[g.raw["kind"] == kind]
        if raw.empty:
            raise _Untestable(f"no {kind} tissue in the grid")
        per_seed = raw.groupby("seed")["link_fraction_pre"].first()  # one homeostasis per (tissue, seed)
        m, sd = float(per_seed.mean()), float(per_seed.std(ddof=1)) if len(per_seed) > 1 else 0.0
        return abs(m - target) <= LINK_FRACTION_TOL, f"{kind}: pre-injury link fraction {_pm(m, sd)} (n = {len(per_seed)})"
    return check


def _lobules(g: _Grid):
    parts, ok = [], True
    for kind in TISSUE_NU_D:
        raw = g.raw[g.raw["kind"] == kind]
        if raw.empty:
            continue
        ps = raw.groupby("seed")[["E_pre", "N_C_pre"]].first()
        e, nc = ps["E_pre"], ps["N_C_pre"]
        sd = (lambda s: float(s.std(ddof=1)) if len(s) > 1 else 0.0)
        ok &= abs(float(e.mean()) - LOBULE_E) <= LOBULE_E_TOL and float(nc.mean()) >= LOBULE_N_C_MIN
        parts.append(f"{kind}: E {_pm(e.mean(), sd(e))}, N_C {_pm(nc.mean(), sd(nc))}")
    if not parts:
        raise _Untestable("no known tissue in the grid")
    return ok, "; ".join(parts)


def _regular_regeneration_window(g: _Grid):
    o = g.points("regular")
    win = o[(o["P_f"] >= 0.1 - 1e-9) & (o["P_f"] <= 0.2 + 1e-9)]
    if win.empty:
        raise _Untestable("no regular point with P_f in [0.1, 0.2]")
    ok = all((grp["outcome"] == "regeneration").any() for _, grp in win.groupby("nu_f"))
    return ok, _list(win)


def _regular_best_nu_f_1(g: _Grid):
    o = g.points("regular")
    win = o[(o["P_f"] >= 0.1 - 1e-9) & (o["P_f"] <= 0.2 + 1e-9)]
    best = win.groupby("nu_f")["upsilon"].min()
    if not any(np.isclose(best.index, 1.0)) or len(best) < 2:
        raise _Untestable("needs nu_f* = 1 and another nu_f* at P_f in [0.1, 0.2]")
    b1 = float(best[np.isclose(best.index, 1.0)].iloc[0])
    others = best[~np.isclose(best.index, 1.0)]
    return bool(b1 < others.min()), ", ".join(f"min Υ at ν_f* {k:g}: {v:.2f}" for k, v in best.items())


def _all_outcome(kind, wanted, nu_f=None, P_f=None, nu_f_above=None):
    def check(g: _Grid):
        o = g.points(kind, nu_f=nu_f, P_f=P_f)
        if nu_f_above is not None:
            o = o[o["nu_f"] > nu_f_above + 1e-12]
            if o.empty:
                raise _Untestable(f"no {kind} point with nu_f* > {nu_f_above:g}")
        return bool((o["outcome"] == wanted).all()), _list(o)
    return check


def _none_outcome(kind, unwanted, nu_f_min=None):
    def check(g: _Grid):
        o = g.points(kind, nu_D=None)
        if nu_f_min is not None:
            o = o[o["nu_f"] >= nu_f_min - 1e-12]
            if o.empty:
                raise _Untestable(f"no {kind} point with nu_f* >= {nu_f_min:g}")
        return bool((o["outcome"] != unwanted).all()), _counts(o) + f" over {len(o)} points (every ν_D*)"
    return check


def _regular_scar_at_large_Pf(g: _Grid):
    o = g.points("regular")
    top = o[np.isclose(o["P_f"], o["P_f"].max())]
    return bool((top["outcome"] == "scar").any()), _list(top)


def _nu_f_influence_grows_with_Pf(g: _Grid):
    o = g.points("regular")
    pfs = sorted(o["P_f"].unique())
    if len(pfs) < 2 or o["nu_f"].nunique() < 2:
        raise _Untestable("needs two P_f and two nu_f* values")
    spread = o.groupby("P_f")["upsilon"].agg(lambda s: s.max() - s.min())
    small = spread.index <= 0.1 + 1e-9
    if not small.any() or small.all():
        raise _Untestable("needs P_f values <= 0.1 and above")
    low, high = float(spread[small].max()), float(spread.iloc[-1])
    at_top = o[np.isclose(o["P_f"], pfs[-1])].sort_values("nu_f")
    increasing = bool(at_top["upsilon"].iloc[-1] > at_top["upsilon"].iloc[0])
    return bool(high > low and increasing), (f"range of mean Υ over ν_f*: {low:.2f} at P_f ≤ 0.1, {high:.2f} at "
                                             f"P_f = {pfs[-1]:g}; Υ at P_f = {pfs[-1]:g}: " +
                                             ", ".join(f"ν_f* {r.nu_f:g} {r.upsilon:.2f}" for r in at_top.itertuples()))


def _same_outcome_across_nu_f(g: _Grid):
    o = g.points("regular")
    if o["nu_f"].nunique() < 2:
        raise _Untestable("needs two nu_f* values")
    same = o.groupby("P_f")["outcome"].nunique() == 1
    frac = float(same.mean())
    return frac >= AGREEMENT_MIN, f"{int(same.sum())} of {len(same)} P_f values have one outcome for every ν_f* ({frac:.0%})"


def _regular_high_Pf_scar(g: _Grid):
    o = g.points("regular")
    hi = o[o["P_f"] > 0.2 + 1e-9]
    if hi.empty:
        raise _Untestable("no regular point with P_f > 0.2")
    frac = float((hi["outcome"] == "scar").mean())
    return frac > 0.5, f"scar at {frac:.0%} of the {len(hi)} regular points with P_f > 0.2 ({_counts(hi)})"


def _fast_insemination_less_regeneration(g: _Grid):
    parts, ok, any_ = [], True, False
    for kind in ("moderate", "dynamic"):
        try:
            o = g.points(kind)
        except _Untestable:
            continue
        if o["nu_f"].nunique() < 2:
            continue
        any_ = True
        reg = o.groupby("nu_f")["outcome"].agg(lambda s: int((s == "regeneration").sum()))
        ok &= bool(reg.iloc[-1] < reg.iloc[0])
        parts.append(f"{kind}: regeneration points per ν_f* " + ", ".join(f"{k:g}: {v}" for k, v in reg.items()))
    if not any_:
        raise _Untestable("needs a moderate or dynamic tissue with two nu_f* values")
    return ok, "; ".join(parts)


def _wider_window_when_plastic(g: _Grid):
    def n_reg(kind):
        o = g.points(kind)
        slow = o[np.isclose(o["nu_f"], o["nu_f"].min())]
        return int((slow["outcome"] == "regeneration").sum()), float(slow["nu_f"].iloc[0])
    r, nf = n_reg("regular")
    plastic = {}
    for kind in ("moderate", "dynamic"):
        try:
            plastic[kind] = n_reg(kind)[0]
        except _Untestable:
            pass
    if not plastic:
        raise _Untestable("needs a moderate or dynamic tissue")
    return max(plastic.values()) > r, (f"regenerating P_f values at ν_f* = {nf:g}: regular {r}, "
                                       + ", ".join(f"{k} {v}" for k, v in plastic.items()))


def _Pf01_always_regenerates(g: _Grid):
    o = g.out[np.isclose(g.out["P_f"], 0.1)]
    if o.empty:
        raise _Untestable("no point with P_f = 0.1")
    return bool((o["outcome"] == "regeneration").all()), _counts(o) + f" over the {len(o)} points with P_f = 0.1"


def _scar_threshold(g: _Grid):
    o = g.out[g.out["kind"].isin(["regular", "moderate", "dynamic"])]
    if o.empty:
        raise _Untestable("no known tissue")
    scars = o[o["outcome"] == "scar"]
    ok = not scars.empty and bool((scars["kind"] != "dynamic").all())
    monotone = True
    for _, grp in o.groupby(["tissue", "nu_D", "nu_f"]):
        s = grp.sort_values("P_f")["outcome"].eq("scar").to_numpy()
        if s.any() and not s[int(np.argmax(s)):].all():
            monotone = False
    ok = ok and monotone
    where = scars.groupby("kind").size().to_dict()
    return ok, (f"scar points per tissue: {where or 'none'}; above a P_f threshold in every (tissue, ν_D*, ν_f*) "
                f"row: {'yes' if monotone else 'no'}")


def _nuD_same_results(g: _Grid):
    o = g.out.dropna(subset=["kind"])
    a = o[np.isclose(o["nu_D"], NU_D_MAIN)].set_index(["kind", "nu_f", "P_f"])["outcome"]
    b = o[np.isclose(o["nu_D"], 1.0)].set_index(["kind", "nu_f", "P_f"])["outcome"]
    common = a.index.intersection(b.index)
    if not len(common):
        raise _Untestable("needs the same points at nu_D* = 0.5 and 1")
    agree = float((a[common] == b[common]).mean())
    return agree >= AGREEMENT_MIN, f"same outcome at ν_D* = 0.5 and 1 for {agree:.0%} of {len(common)} points"


# ------------------------------------------------------------------ the claims
_R, _S = "Results", "Discussion"
CLAIMS: list[Claim] = [
    Claim("lobules_before_injury", f"{_R} 3.3",
          "We choose $E_0=0.6$, $A_0=0.2$, $N_{C_0}=10$ and $N_{E_0} = 0.2$ for all simulations, which correspond to the "
          "values of the difference of the quantifiers between a regular tissue and a scar.",
          f"a scar has E = N_C = 0, so before the injury every tissue has lobules: mean E_pre within "
          f"{LOBULE_E:g} ± {LOBULE_E_TOL:g} and mean N_C_pre ≥ {LOBULE_N_C_MIN:g} (over the seeds)", _lobules),
    Claim("regular_link_fraction_40", f"{_R} 3.1 (remark)",
          "For such slow remodelling network, the total number of links is not proportional to $\\chi_\\ell$ but rather "
          "close to the initial linking proportion, in this case around $40\\%$ of crossed-fibers.",
          f"regular tissue: |mean pre-injury link fraction − 0.40| ≤ {LINK_FRACTION_TOL:g}",
          _pre_link_fraction("regular", 0.40)),
    Claim("dynamic_link_fraction_35", f"{_R} 3.2",
          "In order to compare these tissues with the ones considered in the previous section, we use the value "
          "$\\chi_\\ell = 0.35$ such that the two compared tissues have the same proportion of links before injury "
          "(around $35 \\%$ of crossed-fibers are linked before injury).",
          f"dynamic tissue: |mean pre-injury link fraction − 0.35| ≤ {LINK_FRACTION_TOL:g}",
          _pre_link_fraction("dynamic", 0.35)),
    Claim("fig3_I_regeneration", f"{_R} 3.1, Fig. 3 (I)",
          "As shown in Fig. \\ref{Fig:chi01nud1e31}, for slow fiber creation and moderate fiber linking, lobule-like "
          "clusters of cells emerge in the reconstructed zone, with similar features as before the injury and same "
          "number of adipocytes as before injury (compare left and right images of Fig. \\ref{Fig:chi01nud1e31}).",
          "regular, ν_f* = 0.25, P_f = 0.2, ν_D* = 0.5: outcome regeneration", _outcome_is("regular", 0.25, 0.2, "regeneration")),
    Claim("fig3_II_scar", f"{_R} 3.1, Fig. 3 (II)",
          "In this case, the injured zone is filled with a highly interconnected fiber network possessing very few "
          "adipocytes, structure which resembles a scar.",
          "regular, ν_f* = 2, P_f = 0.5, ν_D* = 0.5: outcome scar", _outcome_is("regular", 2, 0.5, "scar")),
    Claim("fig4_I_regeneration", f"{_R} 3.2, Fig. 4 (I)",
          "After injury, the tissue is regenerated in the sense that we observe the same structures as before injury "
          "for this set of parameters.",
          "dynamic, ν_f* = 0.25, P_f = 0.2, ν_D* = 0.5: outcome regeneration", _outcome_is("dynamic", 0.25, 0.2, "regeneration")),
    Claim("fig4_II_no_scar", f"{_R} 3.2, Fig. 4 (II)",
          "When comparing the two reconstructed tissues displayed in Fig.\\ref{Fig:chi035nud1e11} (II right) and in "
          "Fig. \\ref{Fig:chi01nud1e31} (II, right), one can note that highly dynamical networks "
          "(Fig. \\ref{Fig:chi035nud1e11} II) do not enable the formation of a scar even when considering fast creation "
          "of highly interconnected fibers, contrary to the observations in 'regular tissues' "
          "(Fig.\\ref{Fig:chi01nud1e31} II).",
          "dynamic, ν_f* = 2, P_f = 0.5, ν_D* = 0.5: outcome not scar", _outcome_not("dynamic", 2, 0.5, "scar")),
    Claim("regular_regeneration_Pf_0.1_0.2", f"{_R} 3.3, Fig. 5",
          "As shown in Fig. \\ref{Fig:GEnud1e3}, the regeneration phase (where $\\Upsilon$ is low) is observed for "
          "$\\mathbf{P}_f \\in [0.1, 0.2]$ and better regeneration is obtained for a moderate fiber insemination "
          "frequency $\\nu_f^*=1$ compared to the cases $\\nu_f^*=0.25$ or $\\nu_f^* = 2$.",
          "regular, ν_D* = 0.5: for every ν_f*, at least one P_f in [0.1, 0.2] reads regeneration",
          _regular_regeneration_window),
    Claim("regular_best_at_nu_f_1", f"{_R} 3.3, Fig. 5",
          "As shown in Fig. \\ref{Fig:GEnud1e3}, the regeneration phase (where $\\Upsilon$ is low) is observed for "
          "$\\mathbf{P}_f \\in [0.1, 0.2]$ and better regeneration is obtained for a moderate fiber insemination "
          "frequency $\\nu_f^*=1$ compared to the cases $\\nu_f^*=0.25$ or $\\nu_f^* = 2$.",
          "regular, ν_D* = 0.5: the lowest mean Υ over P_f in [0.1, 0.2] is lower at ν_f* = 1 than at any other ν_f*",
          _regular_best_nu_f_1),
    Claim("regular_Pf0_unstructured", f"{_R} 3.3, Fig. 5",
          "For $\\mathbf{P}_f=0$ indeed, the new tissue after injury is unstructured, showing that the new ECM must be "
          "sufficiently linked to enable tissue regeneration.",
          "regular, ν_D* = 0.5, P_f = 0: outcome unstructured at every ν_f*", _all_outcome("regular", "unstructured", P_f=0.0)),
    Claim("regular_large_Pf_scar", f"{_R} 3.3, Fig. 5",
          "However if the new ECM is too linked (large values of $\\mathbf{P}_f$), we observe the formation of a "
          "structure like scar, i.e a fibrotic tissue composed of highly interconnected fiber structures with very "
          "few adipocytes.",
          "regular, ν_D* = 0.5, largest P_f of the grid: scar for at least one ν_f*", _regular_scar_at_large_Pf),
    Claim("regular_nu_f_matters_at_large_Pf", f"{_R} 3.3, Fig. 5",
          "Note that the fiber insemination rate after injury $\\nu_f^*$ has little influence on the global error "
          "$\\Upsilon$ for small values of linking probability of newly inseminated fibers $\\mathbf{P}_f$, while for "
          "larger values of $\\mathbf{P}_f$, increasing the fiber insemination speed favors scar formation.",
          "regular, ν_D* = 0.5: the range of mean Υ over ν_f* at the largest P_f exceeds its largest range at "
          "P_f ≤ 0.1, and Υ at the largest P_f is higher at the largest ν_f* than at the smallest",
          _nu_f_influence_grows_with_Pf),
    Claim("moderate_slow_large_Pf_unstructured", f"{_R} 3.3, Fig. 6",
          "When the fiber insemination speed is low, the fiber structures can align and enable the apparition of new "
          "cells, preventing scar formation in this case and generating an unstructured tissue.",
          "moderate, ν_f* = 0.25, P_f = 0.5, ν_D* = 0.5: outcome unstructured",
          _outcome_is("moderate", 0.25, 0.5, "unstructured")),
    Claim("moderate_regeneration_only_slow_Pf_0.1", f"{_R} 3.3, Fig. 6",
          "As shown in Fig. \\ref{Fig:GEnud1e2} for moderately dynamical networks $\\nu_d = 10^{-2}$, no regeneration "
          "is obtained for large fiber insemination speeds $\\nu_f^* = 1$ or $2$, and regeneration is only obtained for "
          "$\\nu_f^* = 0.25$ and $\\mathbf{P}_f=0.1$.",
          "moderate, ν_f* = 0.25, P_f = 0.1, ν_D* = 0.5: outcome regeneration",
          _outcome_is("moderate", 0.25, 0.1, "regeneration")),
    Claim("moderate_no_regeneration_fast", f"{_R} 3.3, Fig. 6",
          "As shown in Fig. \\ref{Fig:GEnud1e2} for moderately dynamical networks $\\nu_d = 10^{-2}$, no regeneration "
          "is obtained for large fiber insemination speeds $\\nu_f^* = 1$ or $2$, and regeneration is only obtained for "
          "$\\nu_f^* = 0.25$ and $\\mathbf{P}_f=0.1$.",
          "moderate, every ν_D*, ν_f* ≥ 1: no point reads regeneration",
          _none_outcome("moderate", "regeneration", nu_f_min=1.0)),
    Claim("dynamic_no_scar", f"{_R} 3.3, Fig. 7",
          "When considering highly dynamical networks ($\\nu_d = 10^{-1}$, Fig. \\ref{Fig:GEnud1e1}), one can note that "
          "scar formation is not observed no matter the linking probability of newly inseminated fibers "
          "$\\mathbf{P}_f$ nor the fiber insemination speed $\\nu_f^*$.",
          "dynamic, every ν_D*, ν_f*, P_f: no point reads scar", _none_outcome("dynamic", "scar")),
    Claim("dynamic_slow_regenerates_every_Pf", f"{_R} 3.3, Fig. 7",
          "For slow fiber insemination, the state before injury is recovered independently of $\\mathbf{P}_f$"
          "(regeneration), while larger fiber insemination speed lead to the formation of unstructured tissues.",
          "dynamic, ν_f* = 0.25, ν_D* = 0.5: regeneration at every P_f",
          _all_outcome("dynamic", "regeneration", nu_f=0.25)),
    Claim("dynamic_fast_unstructured", f"{_R} 3.3, Fig. 7",
          "For slow fiber insemination, the state before injury is recovered independently of $\\mathbf{P}_f$"
          "(regeneration), while larger fiber insemination speed lead to the formation of unstructured tissues.",
          "dynamic, ν_f* > 0.25, ν_D* = 0.5: unstructured at every point",
          _all_outcome("dynamic", "unstructured", nu_f_above=0.25)),
    Claim("nu_D_1_same_results", f"{_R} 3.3, Fig. 8",
          "As we can observe, we obtain the same results as before (compare Figs. \\ref{Fig:GEnudstar1} (A) - (C) to "
          "Figs. \\ref{Fig:GEnud1e3}, \\ref{Fig:GEnud1e2}, \\ref{Fig:GEnud1e1} respectively).",
          f"the outcome at ν_D* = 1 equals the one at ν_D* = 0.5 for ≥ {AGREEMENT_MIN:.0%} of the common "
          "(tissue, ν_f*, P_f) points", _nuD_same_results),
    Claim("regular_outcome_independent_of_nu_f", _S,
          "Regardless of the rate of new fiber insemination, the outcome of tissue repair is the same in a tissue "
          "exhibiting low fiber linking-unlinking dynamic (enabling low remodeling of fiber structures).",
          f"regular, ν_D* = 0.5: for ≥ {AGREEMENT_MIN:.0%} of the P_f values every ν_f* gives the same outcome",
          _same_outcome_across_nu_f),
    Claim("regular_high_Pf_scar", _S,
          "In such tissues, the key parameter driving tissue reconstruction is the linking probability of new fibers "
          "$P_f$ as tissue regeneration is favored in a range of $P_f$ comprised between 0.1 and 0.2 whereas, higher "
          "values of $P_f$ are associated with scar formation.",
          "regular, ν_D* = 0.5: more than half of the points with P_f > 0.2 read scar", _regular_high_Pf_scar),
    Claim("plastic_fast_insemination_hurts", _S,
          "In tissues exhibiting moderate or high remodeling capabilities, a large rate of new fiber insemination "
          "decreases tissue regeneration capabilities.",
          "moderate and dynamic, ν_D* = 0.5: fewer regeneration points (over P_f) at the largest ν_f* than at the "
          "smallest, in each tissue", _fast_insemination_less_regeneration),
    Claim("plastic_wider_Pf_window", _S,
          "Moreover, under conditions of low rate of new fiber insemination, regeneration can be obtained for a wider "
          "range of linking probabilities of newly inseminated fibers ($P_f$ comprised between 0.1 and 0.3) compared "
          "to tissues exhibiting low remodeling rates.",
          "ν_D* = 0.5, smallest ν_f*: more P_f values read regeneration in the moderate or the dynamic tissue than "
          "in the regular one", _wider_window_when_plastic),
    Claim("Pf_0.1_always_regenerates", _S,
          "Our model suggests that there exists a value of ECM link proportion at creation after injury $P_f=0.1$ for "
          "which the tissues regenerate, independently of other parameters (i.e independently of the type of tissue "
          "-exhibiting low, moderate or high ECM remodelling abilities- or of the fiber insemination frequency "
          "$\\nu_f^*$).",
          "every point with P_f = 0.1 (all tissues, ν_f*, ν_D*) reads regeneration", _Pf01_always_regenerates),
    Claim("scar_needs_low_plasticity_and_Pf_threshold", _S,
          "Indeed, scar formation was only observed for tissues with low or moderate remodelling abilities and for "
          "which the proportion of fiber links at creation is above a given threshold.",
          "at least one scar, none in the dynamic tissue, and in every (tissue, ν_D*, ν_f*) row the scars are the "
          "points above some P_f", _scar_threshold),
]


def claims_table(table: pd.DataFrame, region: str | None = "wound", claims=None) -> pd.DataFrame:
    """One row per claim (columns :data:`CLAIM_COLUMNS`) from the upsilon table, in ``region``."""
    g = _Grid(table, region)
    rows = []
    for c in claims if claims is not None else CLAIMS:
        try:
            ok, measured = c.check(g)
            verdict = "holds" if ok else "fails"
        except _Untestable as exc:
            measured, verdict = f"not in the grid: {exc}", "untestable"
        rows.append({"id": c.id, "section": c.section, "quote": c.quote, "test": c.test, "measured": measured,
                     "verdict": verdict})
    return pd.DataFrame(rows, columns=CLAIM_COLUMNS)


def claims_markdown(claims: pd.DataFrame, region: str = "wound") -> str:
    """A short Markdown summary: the counts, the outcome rule, and one line per claim."""
    c = claims["verdict"].value_counts().to_dict()
    lines = [f"Claims of the paper tested on the grid (region: {region}): "
             f"{c.get('holds', 0)} hold, {c.get('fails', 0)} fail, {c.get('untestable', 0)} untestable.",
             "", f"Outcome rule: {rule_text()}.", ""]
    for r in claims.itertuples():
        lines.append(f"* **{r.verdict}** `{r.id}` ({r.section}): {r.test}. Measured: {r.measured}")
    return "\n".join(lines) + "\n"
