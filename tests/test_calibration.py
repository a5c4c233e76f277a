"""The calibration study (issue 14): the plan of `snakemake calibration` (dry runs), its config
checks, and the summary table and figure on hand-made quantifier CSVs."""

import re

import pandas as pd
import pytest
import yaml
from workflow_helpers import ROOT, SMOKE, planned_jobs, snakemake

from ecmfate.calibration import SUMMARY_COLUMNS, runs_table, summary_table
from ecmfate.params import Params
from ecmfate.plotting.calibration import calibration_figure

CAL = yaml.safe_load((ROOT / "config" / "calibration.yaml").read_text())["calibration"]


def _write(tmp_path, cal, name="cal.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump({"calibration": cal}))
    return str(p)


SMALL = {"seeds": [1, 2], "screen": True, "confirm": ["a"],
         "cases": {"c1": {"tissue": "regular", "nu_f": 0.25, "P_f": 0.2, "nu_D": 0.5},
                   "c2": {"tissue": "dynamic", "nu_f": 2, "P_f": 0.5, "nu_D": 0.5}},
         "variants": {"a": {"set": {}}, "b": {"set": {"cell_population_cap": "never", "c1": 2.0}, "cases": ["c1"]}}}


def test_paper_calibration_plan():
    """config/calibration.yaml as shipped: every variant screened with seed 1, `confirm` with all seeds."""
    jobs = planned_jobs(ROOT, "calibration", "--forceall")
    homeostases, rec, unshared = set(), 0, 0
    for name, v in CAL["variants"].items():
        seeds = CAL["seeds"] if (not CAL["screen"] or name in CAL.get("confirm", [])) else CAL["seeds"][:1]
        cases = v.get("cases") or list(CAL["cases"])
        # one homeostasis per tissue, seed and set of overrides the homeostasis reads (shared by variants)
        hom_key = tuple(sorted((k, str(x)) for k, x in (v.get("set") or {}).items()
                               if Params.stage_of(k) in ("homeostasis", "output")))
        mine = {(hom_key, CAL["cases"][c]["tissue"], s) for c in cases for s in seeds}
        homeostases |= mine
        unshared += len(mine)
        rec += len(seeds) * len(cases)
    hom = len(homeostases)
    assert jobs["cal_homeostasis"] == hom == jobs["cal_injure"] and jobs["cal_reconstruct"] == rec
    assert CAL["screen"] and hom < unshared  # some variants share their homeostases
    assert jobs["cal_summary"] == 1 and jobs["cal_figure"] == 1
    assert "reconstruct" not in jobs and "homeostasis" not in jobs  # the main grid is not touched
    assert len(CAL["seeds"]) >= 3 and {"fig3_I", "fig3_II", "fig4_I", "fig4_II", "regular_Pf0", "moderate_I"} <= set(
        CAL["cases"])


def test_small_plan_screen_confirm_and_case_subsets(tmp_path):
    jobs = planned_jobs(ROOT, "calibration", "--forceall", *SMOKE, _write(tmp_path, SMALL))
    # a: confirmed, 2 seeds x 2 tissues, 2 seeds x 2 cases; b: screened, 1 seed, its one case
    assert jobs["cal_homeostasis"] == 4 + 1 and jobs["cal_injure"] == 5 and jobs["cal_reconstruct"] == 4 + 1
    no_screen = dict(SMALL, screen=False)
    jobs = planned_jobs(ROOT, "calibration", "--forceall", *SMOKE, _write(tmp_path, no_screen))
    assert jobs["cal_reconstruct"] == 4 + 2


def test_variant_overrides_reach_the_right_commands(tmp_path):
    out = snakemake(ROOT, "-n", "-p", "--forceall", "--cores", "2", "calibration", *SMOKE,
                    _write(tmp_path, SMALL)).stdout
    hom_b = [line for line in out.splitlines() if " homeostasis " in line
             and "calibration/homeostasis/c1-2__cell_population_cap-never/" in line]
    assert hom_b and all("--set c1=2" in line and "--set cell_population_cap=never" in line for line in hom_b)
    assert all("--set domain_area=144" in line for line in hom_b)  # the main config's model: applies
    rec_b = [line for line in out.splitlines() if " reconstruct " in line and "calibration/b/" in line]
    assert rec_b and all("c1=" not in line and "--quantify" in line for line in rec_b)  # read from the file
    assert re.search(r"results/calibration/b/reconstruction/c1/seed~1\.h5", out)


def test_variants_that_differ_after_the_cut_share_their_homeostasis(tmp_path):
    """A homeostasis depends only on the overrides it reads: two variants that differ in a
    reconstruction-stage override (P_f's reading of the diamonds) plan one homeostasis per tissue and
    seed between them; a homeostasis-stage override (c1) gets its own."""
    cal = dict(SMALL, variants={"a": {"set": {}}, "a_pf": {"set": {"diamond_links": "P_f"}},
                                "b": {"set": {"c1": 2.0}}}, confirm=[])
    jobs = planned_jobs(ROOT, "calibration", "--forceall", *SMOKE, _write(tmp_path, cal))
    assert jobs["cal_reconstruct"] == 3 * 2 and jobs["cal_homeostasis"] == 2 * 2  # (a = a_pf, b) x 2 tissues
    out = snakemake(ROOT, "-n", "-p", "--forceall", "--cores", "2", "calibration", *SMOKE, _write(tmp_path, cal)).stdout
    assert "results/calibration/homeostasis/defaults/regular/seed~1.h5" in out
    assert "results/calibration/homeostasis/c1-2/regular/seed~1.h5" in out
    rec_pf = [line for line in out.splitlines() if " reconstruct " in line and "calibration/injured/defaults/" in line
              and "calibration/a_pf/" in line]
    assert rec_pf and all("--set diamond_links=P_f" in line for line in rec_pf)


def test_adding_a_variant_plans_only_its_own_runs(tmp_path):
    def outputs(cal):
        out = snakemake(ROOT, "-n", "--forceall", "--cores", "2", "calibration", *SMOKE, _write(tmp_path, cal)).stdout
        return set(re.findall(r"results/calibration/\S+?\.(?:h5|csv)", out))

    before = outputs(SMALL)
    more = dict(SMALL, variants={**SMALL["variants"], "new_one": {"set": {"repel_linked": False}}})
    after = outputs(more)
    assert before < after
    extra = after - before
    # the new variant's runs, and the homeostases of its own homeostasis-stage override
    own = ("results/calibration/new_one/", "results/calibration/homeostasis/repel_linked-false/",
           "results/calibration/injured/repel_linked-false/")
    assert extra and all(p.startswith(own) for p in extra), sorted(extra)


@pytest.mark.parametrize("bad, message", [
    ({"variants": {"a": {"set": {"c_1": 2.0}}}}, "c_1"),
    ({"variants": {"a b": {"set": {}}}}, "a b"),
    ({"confirm": ["nope"]}, "confirm"),
    ({"cases": {"c1": {"tissue": "soft", "nu_f": 1, "P_f": 0.1, "nu_D": 0.5}}}, "soft"),
])
def test_invalid_study_is_refused_in_one_line(tmp_path, bad, message):
    cal = {**SMALL, **bad}
    proc = snakemake(ROOT, "-n", "--cores", "2", "calibration", *SMOKE, _write(tmp_path, cal), check=False)
    assert proc.returncode != 0
    err = proc.stderr + proc.stdout
    assert "invalid calibration config" in err and message in err


def _quantifier_csv(path, n_pre, n_fin, ups):
    rows = []
    for phase, t, n, u in (("homeostasis", 40.0, n_pre, 0.0), ("injured", 40.0, 0, float("nan")),
                           ("reconstruction", 120.0, n_fin, ups)):
        for region, k in (("wound", 1), ("domain", 2)):
            rows.append(dict(t=t, phase=phase, region=region, n_cells=k * n, n_fibers=100 * k, n_links=40 * k,
                             link_fraction=0.4, E=0.6, N_C=8.0, A=0.9, N_E=(n / n_pre if n_pre else float("nan")),
                             upsilon=u))
    path.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows).to_csv(path, index=False)
    return str(path)


def test_summary_table_and_figure(tmp_path):
    runs = []
    for variant, ups in (("baseline", (2.5, 3.0)), ("smooth", (0.5, 0.7))):
        for seed, u in zip((1, 2), ups):
            p = _quantifier_csv(tmp_path / variant / f"{seed}.csv", 90, 45 if variant == "baseline" else 88, u)
            runs.append(dict(variant=variant, case="fig3_I", tissue="regular", chi_l=0.1, nu_d=1e-3, nu_f=0.25,
                             P_f=0.2, nu_D=0.5, seed=seed, path=p))
    table = runs_table(runs)
    assert set(table["variant"]) == {"baseline", "smooth"} and len(table) == 4 * 2  # runs x regions
    s = summary_table(table, region="wound", overrides={"smooth": {"density_smoothing_length": 2.0}},
                      notes={"smooth": "smoothed"})
    assert list(s.columns) == SUMMARY_COLUMNS and len(s) == 2
    b, m = s.set_index("variant").loc["baseline"], s.set_index("variant").loc["smooth"]
    assert b["upsilon"] == pytest.approx(2.75) and b["n_seeds"] == 2 and b["outcome"] != "regeneration"
    assert m["outcome"] == "regeneration" and m["overrides"] == "density_smoothing_length=2.0"
    assert b["n_cells_pre_domain"] == 180 and b["E_pre"] == pytest.approx(0.6)
    fig = calibration_figure(s)
    assert len(fig.axes) >= 5
    with pytest.raises(ValueError, match="lacks"):
        runs_table([{k: v for k, v in runs[0].items() if k != "variant"}])
