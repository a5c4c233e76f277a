"""The claims report on hand-made upsilon tables, the one outcome rule it shares with the phase
figure, and the claims' quotes against the paper's sentences kept in tests/data."""

import itertools
from pathlib import Path

import pandas as pd
import pytest

from ecmfate import claims, outcomes
from ecmfate.plotting import upsilon as upsilon_plot
from ecmfate.tables import UPSILON_COLUMNS

#: the sentences of the paper that the claims quote, verbatim from its LaTeX source (header of the file)
SENTENCES = Path(__file__).resolve().parent / "data" / "paper_claim_sentences.tsv"
NU_D = {"regular": 1e-3, "moderate": 1e-2, "dynamic": 1e-1}
CHI = {"regular": 0.1, "moderate": 0.35, "dynamic": 0.35}
NU_F = (0.25, 1.0, 2.0)
P_F = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)


def paper_outcome(tissue, nu_f, P_f):
    """The phase diagram the paper describes (Figs. 5-8 and the text)."""
    if tissue == "regular":
        return "unstructured" if P_f == 0 else ("regeneration" if P_f <= 0.2 else "scar")
    if tissue == "moderate":
        if nu_f == 0.25:
            return "regeneration" if P_f == 0.1 else "unstructured"
        return "scar" if P_f >= 0.3 else "unstructured"
    return "regeneration" if nu_f == 0.25 else "unstructured"


def table(outcome=paper_outcome, seeds=(1, 2, 3), nu_Ds=(0.5, 1.0), link_fraction=None, pre=(0.6, 10.0)):
    """An upsilon table (wound rows) whose per-point means read as ``outcome``; seeds scatter by
    +-0.05 around the point's values."""
    rows = []
    for tissue, nu_D, nu_f, P_f, seed in itertools.product(NU_D, nu_Ds, NU_F, P_F, seeds):
        o = outcome(tissue, nu_f, P_f)
        jitter = 0.05 * (seed - 2)
        ups, n_e, ratio = {"regeneration": (0.5, 1.0, 1.0), "unstructured": (2.0, 1.0, 0.9),
                           "scar": (3.0 + nu_f, 0.3, 2.0)}[o]
        if tissue == "regular" and o == "regeneration" and nu_f == 1.0:
            ups = 0.3  # the paper's best regeneration at nu_f* = 1
        lf = (link_fraction or {}).get(tissue, 0.40 if tissue == "regular" else 0.35)
        row = {k: 0 for k in UPSILON_COLUMNS}
        row.update(tissue=tissue, chi_l=CHI[tissue], nu_d=NU_D[tissue], nu_f=nu_f, P_f=P_f, nu_D=nu_D, seed=seed,
                   region="wound", upsilon=ups + jitter, N_E=n_e + jitter / 10, n_links=int(round(100 * ratio)),
                   n_links_pre=100, n_cells_pre=90, link_fraction_pre=lf + jitter / 10,
                   E_pre=pre[0] + jitter, N_C_pre=pre[1] + jitter)
        rows.append(row)
    domain = [dict(r, region="domain", upsilon=0.1) for r in rows]  # the other region must be ignored
    return pd.DataFrame(rows + domain, columns=UPSILON_COLUMNS)


def verdicts(df, **kw):
    return claims.claims_table(df, **kw).set_index("id")["verdict"]


def test_one_outcome_rule_for_the_phase_figure_and_the_claims():
    assert upsilon_plot.classify_outcome is outcomes.classify_outcome
    assert upsilon_plot.outcome_table is outcomes.outcome_table


def test_regeneration_threshold_is_strict():
    c = outcomes.classify_outcome
    assert c(0.999, 1.0, 1.0) == "regeneration" and c(1.0, 1.0, 1.0) == "unstructured"
    assert c(1.5, 0.8, 1.0) == "scar" and c(1.5, 0.81, 1.0) == "unstructured" and c(1.5, 0.8, 0.99) == "unstructured"


def test_the_papers_phase_diagram_makes_every_claim_hold_but_its_own_contradiction():
    v = verdicts(table())
    # the paper says P_f = 0.1 regenerates everywhere, and also that moderate tissues regenerate only at
    # nu_f* = 0.25 and dynamic ones are unstructured for fast insemination: the two cannot both hold
    assert v["Pf_0.1_always_regenerates"] == "fails"
    rest = v.drop("Pf_0.1_always_regenerates")
    assert set(rest) == {"holds"}, rest[rest != "holds"]


def test_claims_table_columns_quotes_and_numbers():
    out = claims.claims_table(table())
    assert list(out.columns) == claims.CLAIM_COLUMNS and len(out) == len(claims.CLAIMS)
    assert out["id"].is_unique
    r = out.set_index("id").loc["fig3_I_regeneration"]
    assert "Υ 0.50 ± 0.05" in r["measured"] and "regeneration" in r["measured"] and "(n = 3)" in r["measured"]
    md = claims.claims_markdown(out)
    assert "hold" in md and "Outcome rule" in md


def paper_sentences() -> dict[str, str]:
    """sentence -> the paper's section ("Results 3.1" ... "Discussion"), from tests/data."""
    rows = [line.split("\t") for line in SENTENCES.read_text().splitlines() if line and not line.startswith("#")]
    assert rows[0] == ["section", "line", "sentence"] and all(len(r) == 3 for r in rows)
    return {sentence: section for section, _, sentence in rows[1:]}


def test_every_quote_is_a_sentence_of_the_paper_in_its_section():
    sentences = paper_sentences()
    assert len(sentences) >= 20
    missing = [c.id for c in claims.CLAIMS if c.quote not in sentences]
    assert not missing, missing
    wrong = [(c.id, c.section, sentences[c.quote]) for c in claims.CLAIMS
             if not c.section.startswith(sentences[c.quote])]
    assert not wrong, wrong
    unused = set(sentences) - {c.quote for c in claims.CLAIMS}
    assert not unused, unused


def test_a_scar_in_the_dynamic_tissue_breaks_the_no_scar_claims():
    def mutated(tissue, nu_f, P_f):
        if tissue == "dynamic" and nu_f == 2.0 and P_f == 0.5:
            return "scar"
        return paper_outcome(tissue, nu_f, P_f)

    v = verdicts(table(mutated))
    assert v["fig4_II_no_scar"] == "fails"
    assert v["dynamic_no_scar"] == "fails"
    assert v["scar_needs_low_plasticity_and_Pf_threshold"] == "fails"
    assert v["fig3_II_scar"] == "holds"


def test_scar_below_a_regeneration_breaks_the_threshold_claim():
    def mutated(tissue, nu_f, P_f):
        if tissue == "regular" and nu_f == 1.0 and P_f == 0.0:
            return "scar"  # a scar below the regenerating P_f values: no threshold
        return paper_outcome(tissue, nu_f, P_f)

    v = verdicts(table(mutated))
    assert v["scar_needs_low_plasticity_and_Pf_threshold"] == "fails"
    assert v["regular_Pf0_unstructured"] == "fails"
    assert v["regular_outcome_independent_of_nu_f"] == "holds"  # 5 of 6 P_f values agree (>= 80 %)


def test_today_s_reproduction_fails_the_regeneration_claims():
    """As measured on the paper grid when the claims report was written: Upsilon > 2 everywhere in
    the wound, few cells."""
    def nothing_regenerates(tissue, nu_f, P_f):
        o = paper_outcome(tissue, nu_f, P_f)
        return "unstructured" if o == "regeneration" else o

    v = verdicts(table(nothing_regenerates, pre=(0.8, 1.0)))
    for cid in ("fig3_I_regeneration", "fig4_I_regeneration", "regular_regeneration_Pf_0.1_0.2",
                "moderate_regeneration_only_slow_Pf_0.1", "dynamic_slow_regenerates_every_Pf",
                "lobules_before_injury", "plastic_wider_Pf_window"):
        assert v[cid] == "fails", cid


def test_link_fraction_tolerance():
    assert verdicts(table(link_fraction={"regular": 0.44}))["regular_link_fraction_40"] == "holds"
    assert verdicts(table(link_fraction={"regular": 0.47}))["regular_link_fraction_40"] == "fails"
    assert verdicts(table(link_fraction={"dynamic": 0.50}))["dynamic_link_fraction_35"] == "fails"


def test_missing_points_are_untestable_not_failed():
    v = verdicts(table(nu_Ds=(0.5,)))
    assert v["nu_D_1_same_results"] == "untestable"
    small = table()
    small = small[small["tissue"] != "moderate"]
    v = verdicts(small)
    assert v["moderate_regeneration_only_slow_Pf_0.1"] == "untestable"
    assert v["fig3_I_regeneration"] == "holds"
    out = claims.claims_table(small).set_index("id")
    assert "not in the grid" in out.loc["moderate_no_regeneration_fast", "measured"]


def test_tissues_are_recognised_by_nu_d_not_by_name():
    df = table()
    df["tissue"] = df["tissue"].map({"regular": "slow", "moderate": "mid", "dynamic": "fast"})
    assert verdicts(df)["fig3_II_scar"] == "holds"


def test_empty_region_is_an_error():
    with pytest.raises(ValueError, match="no rows"):
        claims.claims_table(table(), region="elsewhere")


def test_a_scar_at_nu_D_1_only_counts_for_every_nu_D_claims():
    df = table()
    hit = (df.tissue == "dynamic") & (df.nu_D == 1.0) & (df.nu_f == 2.0) & (df.P_f == 0.5)
    df.loc[hit, ["upsilon", "N_E", "n_links"]] = [4.0, 0.3, 200]
    v = verdicts(df)
    assert v["dynamic_no_scar"] == "fails"  # "no matter P_f nor nu_f*": every nu_D* counts
    assert v["fig4_II_no_scar"] == "holds"  # Fig. 4 is nu_D* = 0.5


def test_as_much_regeneration_fast_as_slow_breaks_the_plasticity_claim():
    def mutated(tissue, nu_f, P_f):
        if tissue == "moderate" and nu_f == 2.0 and P_f == 0.1:
            return "regeneration"  # as many regenerating points at nu_f* 2 as at 0.25
        return paper_outcome(tissue, nu_f, P_f)

    v = verdicts(table(mutated))
    assert v["plastic_fast_insemination_hurts"] == "fails"
    assert v["moderate_no_regeneration_fast"] == "fails"


def test_no_scar_at_high_P_f_breaks_the_scar_claims():
    def mutated(tissue, nu_f, P_f):
        o = paper_outcome(tissue, nu_f, P_f)
        return "unstructured" if (tissue == "regular" and o == "scar") else o

    v = verdicts(table(mutated))
    assert v["regular_high_Pf_scar"] == "fails" and v["regular_large_Pf_scar"] == "fails"
    assert v["fig3_II_scar"] == "fails"


def test_a_sparse_grid_like_the_smoke_config_gives_a_verdict_or_untestable_for_every_claim():
    df = table(seeds=(1,))
    df = df[df["nu_f"].isin([0.25, 2.0]) & df["P_f"].isin([0.2, 0.5])]
    out = claims.claims_table(df)
    assert len(out) == len(claims.CLAIMS) and set(out["verdict"]) <= {"holds", "fails", "untestable"}
    v = out.set_index("id")["verdict"]
    assert v["regular_best_at_nu_f_1"] == "untestable" and v["regular_Pf0_unstructured"] == "untestable"
    assert v["regular_nu_f_matters_at_large_Pf"] == "untestable"  # no P_f <= 0.1 in this grid
    assert v["fig3_I_regeneration"] == "holds"
