"""The user-facing documents: the README's first screen, its run times against their source, links
that a clone can follow, no internal issue numbers, and the licence and citation files."""

import json
import re
from pathlib import Path

import yaml

from ecmfate import MODEL_VERSION

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
USER_DOCS = [README, *sorted((ROOT / "docs").rglob("*.md")), *sorted((ROOT / "workflow" / "report").glob("*.rst"))]
DOI = "10.1016/j.jtbi.2019.02.017"


def _times_block(text: str) -> tuple[str, str]:
    """(the README's run-times list, the README without it)."""
    start, end = text.index("<!-- Run times:"), text.index("<!-- End of the run times. -->")
    return text[start:end], text[:start] + text[end:]


def test_the_first_screen_says_what_it_is_whether_it_reproduces_and_where_to_look():
    """Within its first 45 lines: the paper, the quick look and where its results are, the run times,
    and the start of the generated answer to "Does it reproduce the paper?" with its counts."""
    lines = README.read_text(encoding="utf-8").splitlines()
    head = "\n".join(lines[:45])
    for needed in (DOI, "## Quick look", "make figures CONFIG=config/quick.yaml", "results/report.html",
                   "results/tables/claims.md", "**The quick look**", "**The full study**",
                   "## Does it reproduce the paper?", "<!-- reproduce:start", "tested claims"):
        assert needed in head, needed


def test_every_run_time_of_the_readme_is_in_its_one_place_and_from_docs_performance():
    text = README.read_text(encoding="utf-8")
    block, rest = _times_block(text)
    source = (ROOT / "docs" / "performance.md").read_text(encoding="utf-8")
    numbers = re.findall(r"\d+(?: h \d+)?(?:\.\d+)? ?(?:s|min|MB|jobs)\b", block)
    assert len(numbers) >= 5, numbers
    missing = [n for n in numbers if n not in source]
    assert not missing, f"README run times not in docs/performance.md: {missing}"
    # everywhere else the README gives no run time (it links to the list instead)
    elsewhere = re.findall(r"\b\d+(?:\.\d+)?\s?(?:s|min|minutes|hours?)\b", rest)
    assert not elsewhere, elsewhere


def test_the_current_models_claims_sentence_is_the_one_of_docs_model():
    """The README's hand-written sentence above the generated section (the current model's claims on
    a run that is not recorded in full) gives the counts that docs/model.md states for that run."""
    text = README.read_text(encoding="utf-8")
    head = text[text.index("## Does it reproduce the paper?"):text.index("<!-- reproduce:start")]
    counts = re.search(r"\d+ of the paper's \d+ tested claims hold, \d+ fail, \d+ cannot be tested", head)
    recorded = json.loads((ROOT / "docs" / "last-run" / "run.json").read_text(encoding="utf-8"))["model_version"]
    if counts is None:  # no such sentence: then the record below must be the current model's
        assert recorded == MODEL_VERSION, f"the record is of model version {recorded}, and no sentence says more"
        return
    model = " ".join((ROOT / "docs" / "model.md").read_text(encoding="utf-8").split())  # line breaks as spaces
    assert counts.group(0) in model, counts.group(0)


def test_user_docs_have_no_issue_numbers_and_no_paths_outside_the_repository():
    for f in USER_DOCS:
        text = f.read_text(encoding="utf-8")
        rel = f.relative_to(ROOT)
        assert not re.search(r"\b[Ii]ssues?[ -]#?\d+", text), rel
        for outside in ("shared/paper", "model-notes", "/work/", "injury-paper.tex"):
            assert outside not in text, (rel, outside)


def test_relative_links_of_the_docs_lead_to_files_of_the_repository():
    for f in USER_DOCS:
        if f.suffix != ".md":
            continue
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", f.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+://", target):
                continue
            assert (f.parent / target).exists(), (f.relative_to(ROOT), target)


def test_licence_and_citation_agree_with_the_package():
    pyproject = (ROOT / "pyproject.toml").read_text()
    version = re.search(r'^version = "([^"]+)"', pyproject, re.M).group(1)
    assert re.search(r'^license = \{ text = "MIT" \}', pyproject, re.M)
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["version"] == version and cff["license"] == "MIT"
    paper = cff["preferred-citation"]
    assert paper["type"] == "article" and paper["doi"] == DOI and paper["volume"] == 469
    assert (paper["start"], paper["end"], paper["year"]) == (127, 136, 2019)
    assert [a["family-names"] for a in paper["authors"]] == ["Peurichard", "Ousset", "Paupert", "Aymard",
                                                             "Lorsignol", "Casteilla", "Degond"]
