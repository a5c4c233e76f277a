"""The README's "Does it reproduce the paper?" section and the record of the last run it is made from
(docs/last-run/, ecmfate.reproduction, `ecmfate record-run` = `make record-run`)."""

import json
import os
from pathlib import Path

import h5py
import pandas as pd
import pytest
import yaml
from test_claims import paper_outcome, table

from ecmfate import claims, outcomes, reproduction
from ecmfate.cli import EXIT_BAD_INPUT, main

ROOT = Path(__file__).resolve().parents[1]
README_HEAD = "# readme\n\nintro\n\n## Does it reproduce the paper?\n\n"
README_TAIL = "\n## Quick look\n\ntext after\n"


def test_readme_section_is_the_one_the_tracked_record_makes():
    """Every number of the README's section comes from docs/last-run/ (the repository's files only)."""
    record = reproduction.read_record(ROOT / "docs" / "last-run")
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert reproduction.current_section(readme) == reproduction.readme_section(record), (
        "README.md's reproduction section differs from what docs/last-run/ makes: after a full run, "
        "`make record-run`; to rebuild the section from the tracked record, "
        "`.venv/bin/ecmfate record-run --readme-only`")
    # the record is a whole one: one claims table of this version, one outcome per grid point
    assert list(record.claims.columns) == claims.CLAIM_COLUMNS
    meta = record.meta
    g = meta["grid"]
    assert meta["reconstructions"] == len(g["tissue"]) * len(g["nu_f"]) * len(g["P_f"]) * len(g["nu_D"]) * len(
        g["seeds"])
    assert len(record.outcomes) == meta["reconstructions"] // len(g["seeds"])
    for f in meta["config_files"]:
        assert (ROOT / f).is_file(), f


# ------------------------------------------------------------------ a finished run, made by hand
GRID = {"tissue": ["regular", "moderate", "dynamic"], "nu_f": [0.25, 1, 2], "P_f": [0, 0.1, 0.2, 0.3, 0.4, 0.5],
        "nu_D": [0.5]}
TISSUES = {"regular": {"chi_l": 0.1, "nu_d": 1.0e-3}, "moderate": {"chi_l": 0.35, "nu_d": 1.0e-2},
           "dynamic": {"chi_l": 0.35, "nu_d": 1.0e-1}}


def fake_run(root: Path, seeds=(1, 2), outcome=paper_outcome, commit="0123456789abcdef") -> Path:
    """results/ of a finished run (tables and reconstruction files with their provenance) and
    config/config.yaml (the paper's study here) + config/small.yaml (the run's) under ``root``."""
    (root / "config").mkdir(parents=True)
    paper = {"seeds": [1, 2, 3], "tissues": TISSUES, "grid": GRID, "model": {}, "region": "wound"}
    (root / "config" / "config.yaml").write_text(yaml.safe_dump(paper))
    (root / "config" / "small.yaml").write_text(yaml.safe_dump({"seeds": list(seeds)}))
    tables = root / "results" / "tables"
    tables.mkdir(parents=True)
    up = table(outcome, seeds=seeds, nu_Ds=(0.5,))
    up.to_csv(tables / "upsilon.csv", index=False)
    claims.claims_table(up).to_csv(tables / "claims.csv", index=False)
    t = os.stat(tables / "upsilon.csv").st_mtime
    os.utime(tables / "claims.csv", (t + 1, t + 1))
    for r in up[up.region == "wound"].itertuples():
        d = root / "results" / "reconstruction" / r.tissue / f"nuf~{r.nu_f:g}_Pf~{r.P_f:g}_nuD~{r.nu_D:g}"
        d.mkdir(parents=True, exist_ok=True)
        with h5py.File(d / f"seed~{r.seed}.h5", "w") as f:
            f.attrs["provenance"] = json.dumps({"model_version": "10", "git_commit": commit, "ecmfate_version": "0.1.0",
                                                "created": f"2026-12-2{r.seed}T10:00:00+00:00"})
    (root / "README.md").write_text(README_HEAD + reproduction.README_START + "\nold text\n" + reproduction.README_END
                                    + "\n" + README_TAIL)
    return root


def record_cli(root: Path, *extra) -> int:
    return main(["record-run", "--results", str(root / "results"), "--record", str(root / "docs" / "last-run"),
                 "--readme", str(root / "README.md"), "--paper-config", str(root / "config" / "config.yaml"), *extra])


def test_record_run_writes_the_record_and_rewrites_only_the_readme_section(tmp_path):
    root = fake_run(tmp_path)
    assert record_cli(root, "--config", str(root / "config/config.yaml"), str(root / "config/small.yaml"),
                      "--wall-seconds", "123.5", "--note", "two seeds") == 0
    rec = root / "docs" / "last-run"
    # the claims table byte for byte; one outcome per grid point; what ran
    assert (rec / "claims.csv").read_bytes() == (root / "results/tables/claims.csv").read_bytes()
    out = pd.read_csv(rec / "outcomes.csv")
    assert len(out) == 3 * 3 * 6 and set(out["n"]) == {2}
    meta = json.loads((rec / "run.json").read_text())
    assert meta["paper_study"] is False and meta["note"] == "two seeds" and meta["wall_seconds"] == 123.5
    assert meta["reconstructions"] == 108 and meta["model_version"] == "10" and meta["git_commit"] == "0123456789abcdef"
    assert meta["first_result_written"].startswith("2026-12-21")
    assert meta["last_result_written"].startswith("2026-12-22")
    # the README: the section between the markers replaced, the rest kept
    text = (root / "README.md").read_text()
    assert text.startswith(README_HEAD) and text.endswith(README_TAIL) and "old text" not in text
    section = reproduction.current_section(text)
    assert section == reproduction.readme_section(reproduction.read_record(rec))
    c = pd.read_csv(rec / "claims.csv")["verdict"].value_counts()
    assert f"{c['holds']} of the paper's 25 tested claims hold, {c['fails']} fail" in section  # both > 1 here
    assert meta["paper_seeds"] == 3  # the paper's grid on two of its three seeds
    assert section.splitlines()[1].startswith("**Partly, on 2 of the paper study's 3 seeds: ")
    assert "not the paper's study" not in section and "(two seeds)" in section and "`0123456`" in section
    assert "108 reconstructions (3 tissues × 3 ν_f* × 6 P_f × 1 ν_D* × 2 seeds)" in section
    assert f"(means over the seeds; {outcomes.rule_text()}): regular: " in section


def test_the_papers_study_is_named_as_such(tmp_path):
    root = fake_run(tmp_path, seeds=(1, 2, 3))
    assert record_cli(root, "--config", str(root / "config/config.yaml")) == 0
    meta = json.loads((root / "docs/last-run/run.json").read_text())
    assert meta["paper_study"] is True and meta["wall_seconds"] is None
    section = reproduction.current_section((root / "README.md").read_text())
    assert "The last recorded run is the paper's study" in section and "not the paper's study" not in section
    assert section.splitlines()[1].startswith("**Partly: ")


def test_a_run_of_another_model_is_not_the_papers_study(tmp_path):
    root = fake_run(tmp_path)
    (root / "config" / "small.yaml").write_text(yaml.safe_dump({"seeds": [1, 2], "model": {"n_fibers": 800}}))
    assert record_cli(root, "--config", str(root / "config/config.yaml"), str(root / "config/small.yaml")) == 0
    meta = json.loads((root / "docs/last-run/run.json").read_text())
    assert meta["paper_study"] is False and meta["paper_seeds"] is None
    section = reproduction.current_section((root / "README.md").read_text())
    assert "not the paper's study" in section and "Partly" not in section and "Yes" not in section


def test_record_refuses_a_run_of_another_grid_and_writes_nothing(tmp_path, capsys):
    root = fake_run(tmp_path)
    before = (root / "README.md").read_text()
    # the paper config has three seeds; the run had two
    assert record_cli(root, "--config", str(root / "config/config.yaml")) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "holds another grid" in err and "54 point(s) of the config missing" in err
    assert (root / "README.md").read_text() == before and not (root / "docs").exists()


def test_record_refuses_an_unfinished_run(tmp_path, capsys):
    root = fake_run(tmp_path)
    t = os.stat(root / "results/tables/upsilon.csv").st_mtime
    os.utime(root / "results/tables/claims.csv", (t - 10, t - 10))
    assert record_cli(root, "--config", str(root / "config/config.yaml"), str(root / "config/small.yaml")) == 2
    assert "is older than" in capsys.readouterr().err
    (root / "results/tables/claims.csv").unlink()
    assert record_cli(root, "--config", str(root / "config/config.yaml"), str(root / "config/small.yaml")) == 2
    assert "claims.csv: no such file" in capsys.readouterr().err


def test_readme_only_restores_a_hand_edited_section(tmp_path):
    root = fake_run(tmp_path)
    configs = ["--config", str(root / "config/config.yaml"), str(root / "config/small.yaml")]
    assert record_cli(root, *configs) == 0
    made = (root / "README.md").read_text()
    (root / "README.md").write_text(made.replace(" fail", " fail (and more)", 1))
    assert reproduction.current_section((root / "README.md").read_text()) != reproduction.current_section(made)
    assert record_cli(root, "--readme-only") == 0
    assert (root / "README.md").read_text() == made


START, END = reproduction.README_START, reproduction.README_END


@pytest.mark.parametrize("text, found", [("no markers\n", "found 0 and 0"), (f"{END}\n{START}\n", "found 1 and 1"),
                                          (f"{START}\nx\n", "found 1 and 0")])
def test_the_readme_needs_its_two_markers(tmp_path, capsys, text, found):
    root = fake_run(tmp_path)
    (root / "README.md").write_text(text)
    assert record_cli(root, "--config", str(root / "config/config.yaml"), str(root / "config/small.yaml")) == 2
    assert found in capsys.readouterr().err and not (root / "docs").exists()


def synthetic_record(verdicts, points, paper_study=True) -> reproduction.Record:
    rows = [{"id": f"claim_{i}", "section": f"Results 3.{i}", "quote": "q", "test": f"test {i}",
             "measured": "m", "verdict": v} for i, v in enumerate(verdicts)]
    out = pd.DataFrame([{"tissue": t, "outcome": o} for t, o in points])
    meta = {"config_files": ["config/config.yaml"], "paper_study": paper_study, "note": None, "region": "wound",
            "reconstructions": 6, "grid": {"tissue": ["a", "b"], "nu_f": [1], "P_f": [0.1], "nu_D": [0.5],
                                           "seeds": [1, 2, 3]},
            "model_version": "11", "git_commit": "abcdef0123456789", "last_result_written": "2027-01-02T00:00:00"}
    return reproduction.Record(claims=pd.DataFrame(rows, columns=claims.CLAIM_COLUMNS), outcomes=out, meta=meta)


def test_section_lists_each_failing_claim_and_counts_the_outcomes():
    rec = synthetic_record(["fails", "holds", "fails", "untestable"], [("a", "scar"), ("b", "unstructured")])
    s = reproduction.readme_section(rec)
    assert s.startswith(reproduction.README_START + "\n") and s.endswith(reproduction.README_END + "\n")
    assert "**Partly: 1 of the paper's 4 tested claims holds, 2 fail, 1 cannot be tested on this grid.**" in s
    lines = s.splitlines()
    assert "- Results 3.0: test 0 (`claim_0`)" in lines and "- Results 3.2: test 2 (`claim_2`)" in lines
    rest = "What holds: `claim_1`. Untestable on this grid: `claim_3`."
    assert rest in lines and lines.index("- Results 3.2: test 2 (`claim_2`)") < lines.index(rest)
    assert "a: scar 1; b: unstructured 1 (no grid point regenerates)" in s
    assert "model version 11, commit `abcdef0`, finished 2027-01-02" in s
    assert "The last recorded run is the paper's study" in s


def test_section_words_follow_the_counts():
    s = reproduction.readme_section(synthetic_record(["holds", "holds"], [("a", "regeneration"), ("a", "scar")]))
    assert "**Yes: 2 of the paper's 2 tested claims hold, 0 fail.**" in s and "What fails" not in s
    assert "Untestable" not in s
    assert "a: regeneration 1, scar 1 (1 of the 2 grid points regenerate)" in s
    s = reproduction.readme_section(synthetic_record(["fails"], [("a", "scar")], paper_study=False))
    assert s.splitlines()[1].startswith("**This record cannot tell: the last recorded run is not the paper's study.**")
    assert "In it, 0 of the paper's 1 tested claims hold, 1 fails; these verdicts do not test the paper" in s
    assert "**No" not in s


def test_report_summary_of_a_run_and_of_none(tmp_path):
    root = fake_run(tmp_path)
    t = root / "results" / "tables"
    text = reproduction.report_summary(t / "claims.csv", t / "upsilon.csv")
    c = pd.read_csv(t / "claims.csv")["verdict"].value_counts()
    assert text.startswith(f"{c['holds']} of the paper's 25 tested claims hold, {c['fails']} fail")  # both > 1
    assert "outcome of each grid point: regular: regeneration" in text
    assert reproduction.report_summary(tmp_path / "missing.csv", t / "upsilon.csv") is None
