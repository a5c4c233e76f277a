"""What the last recorded run reproduced: its record in the repository, and the README section made
from it.

A finished workflow run leaves its verdicts in ``results/tables/claims.csv``. ``ecmfate record-run``
(``make record-run``, run from the repository root after the run) keeps them in the repository:

* ``docs/last-run/claims.csv``: the claims table, byte for byte as the workflow wrote it;
* ``docs/last-run/outcomes.csv``: the outcome of every grid point (means over the seeds, the rule of
  :mod:`ecmfate.outcomes`), from ``results/tables/upsilon.csv``;
* ``docs/last-run/run.json``: what ran: the config files and whether they are the paper's study,
  the grid, the outcome rule, the model version, git commit and ecmfate version written in the
  reconstruction files, when those files were written, and the wall time when it is given;

and rewrites the README's section between :data:`README_START` and :data:`README_END` from that
record (:func:`readme_section`). The test suite rebuilds the section from the tracked record and
compares it with the README, so the README states no other numbers than the record's.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from itertools import product
from pathlib import Path
from typing import Sequence

import pandas as pd

__all__ = ["RecordError", "Record", "RECORD_DIR", "README_START", "README_END", "make_record", "write_record",
           "read_record", "readme_section", "replace_section", "record_run", "report_summary", "claim_counts"]

#: where the record of the last run lives, relative to the repository root
RECORD_DIR = Path("docs") / "last-run"
#: the lines that enclose the generated section of the README
README_START = ("<!-- reproduce:start: generated from docs/last-run/ by `make record-run` (ecmfate.reproduction); "
                "edit that, not this text -->")
README_END = "<!-- reproduce:end -->"
VERDICTS = ("holds", "fails", "untestable")
#: the keys of a workflow config that decide what a run computed (figures and output options do not)
STUDY_KEYS = ("seeds", "tissues", "grid", "model", "region")


class RecordError(ValueError):
    """A record that cannot be made or read (one line, naming the file)."""


@dataclass(frozen=True)
class Record:
    claims: pd.DataFrame
    outcomes: pd.DataFrame
    meta: dict


# ------------------------------------------------------------------ making the record
def _config_points(cfg: dict) -> set[tuple[str, str, str, str, str]]:
    from .config import fmt

    g = cfg["grid"]
    return {(t, fmt(a), fmt(b), fmt(c), str(s))
            for t, a, b, c, s in product(g["tissue"], g["nu_f"], g["P_f"], g["nu_D"], cfg["seeds"])}


def _study(cfg: dict) -> dict:
    out = {k: cfg.get(k) for k in STUDY_KEYS}
    out["model"] = out["model"] or {}
    out["region"] = out["region"] or "wound"
    return out


def _paper_seeds(study: dict, paper: dict) -> int | None:
    """How many seeds the paper's study has when ``study`` is its grid run on fewer of them (a
    subset of its seeds, everything else the same), else None."""
    same_rest = all(study[k] == paper[k] for k in STUDY_KEYS if k != "seeds")
    ours, theirs = set(study["seeds"] or []), set(paper["seeds"] or [])
    return len(theirs) if same_rest and ours and ours < theirs else None


def _provenance(path: Path) -> dict:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            text = f.attrs.get("provenance", "{}")
    except OSError as exc:
        raise RecordError(f"{path}: cannot read the reconstruction file: {exc}") from None
    return json.loads(text.decode() if isinstance(text, bytes) else str(text))


def _one_or_list(values: set):
    values = sorted(str(v) for v in values)
    return values[0] if len(values) == 1 else values


def make_record(results: str | Path, config_files: Sequence[str | Path], paper_config: str | Path,
                wall_seconds: float | None = None, note: str | None = None) -> Record:
    """The record of the finished run in ``results`` made with ``config_files`` (in --configfile
    order). Refused (:class:`RecordError`) when a table is missing, the claims table is older than
    the table it reads, or the run's grid is not the config's."""
    from . import config as config_mod
    from .claims import CLAIM_COLUMNS
    from .outcomes import outcome_table, rule_text

    results = Path(results)
    files = list(dict.fromkeys(Path(f) for f in config_files))
    if not files:
        raise RecordError("no config file given")
    cfg = config_mod.load_config_files(files)
    for key in ("seeds", "grid", "tissues"):
        if key not in cfg:
            raise RecordError(f"{', '.join(map(str, files))}: no '{key}' (not a workflow config?)")
    claims_path, upsilon_path = results / "tables" / "claims.csv", results / "tables" / "upsilon.csv"
    for p in (claims_path, upsilon_path):
        if not p.is_file():
            raise RecordError(f"{p}: no such file (has the workflow run to its end?)")
    if claims_path.stat().st_mtime < upsilon_path.stat().st_mtime:
        raise RecordError(f"{claims_path} is older than {upsilon_path}: the run did not finish (run snakemake again)")
    claims = pd.read_csv(claims_path)
    if list(claims.columns) != CLAIM_COLUMNS or not set(claims["verdict"]) <= set(VERDICTS):
        raise RecordError(f"{claims_path}: not a claims table of this version (columns {list(claims.columns)})")

    study = _study(cfg)
    upsilon = pd.read_csv(upsilon_path)
    rows = upsilon[upsilon["region"] == study["region"]]
    ran = {(r.tissue, config_mod.fmt(r.nu_f), config_mod.fmt(r.P_f), config_mod.fmt(r.nu_D), str(r.seed))
           for r in rows.itertuples()}
    wanted = _config_points(cfg)
    if ran != wanted:
        missing, extra = sorted(wanted - ran), sorted(ran - wanted)
        parts = [f"{len(pts)} {what}" + (f" (e.g. {'/'.join(pts[0])})" if pts else "")
                 for pts, what in ((missing, "point(s) of the config missing"), (extra, "not in the config"))]
        raise RecordError(f"{upsilon_path} holds another grid than {', '.join(map(str, files))}: "
                          f"{', '.join(parts)}; pass the config files the run used")

    prov = [_provenance(results / "reconstruction" / t / f"nuf~{a}_Pf~{b}_nuD~{c}" / f"seed~{s}.h5")
            for t, a, b, c, s in sorted(wanted)]
    created = sorted(p.get("created", "") for p in prov if p.get("created"))
    outcomes = outcome_table(upsilon, region=study["region"])
    outcomes = outcomes.round({c: 4 for c in outcomes.columns if outcomes[c].dtype.kind == "f"})
    paper = _study(config_mod.load_config_files([paper_config]))
    g = cfg["grid"]
    meta = {
        "config_files": [str(f) for f in files],
        "paper_study": study == paper,
        "paper_seeds": _paper_seeds(study, paper),
        "note": note,
        "region": study["region"],
        "outcome_rule": rule_text(),
        "reconstructions": len(wanted),
        "grid": {"tissue": list(g["tissue"]), "nu_f": list(g["nu_f"]), "P_f": list(g["P_f"]),
                 "nu_D": list(g["nu_D"]), "seeds": list(cfg["seeds"])},
        "model_overrides": study["model"],
        "model_version": _one_or_list({p.get("model_version", "unknown") for p in prov}),
        "git_commit": _one_or_list({p.get("git_commit", "unknown") for p in prov}),
        "ecmfate_version": _one_or_list({p.get("ecmfate_version", "unknown") for p in prov}),
        "first_result_written": created[0] if created else None,
        "last_result_written": created[-1] if created else None,
        "wall_seconds": None if wall_seconds is None else float(wall_seconds),
    }
    if wall_seconds is not None and not (math.isfinite(wall_seconds) and wall_seconds > 0):
        raise RecordError(f"--wall-seconds must be a positive number, got {wall_seconds!r}")
    return Record(claims=claims, outcomes=outcomes, meta=meta)


def write_record(record: Record, record_dir: str | Path, claims_source: str | Path | None = None) -> None:
    """Write the record's three files into ``record_dir`` (atomically; the claims table copied byte
    for byte from ``claims_source`` when given)."""
    from .io import write_bytes_atomic
    from .tables import write_csv_atomic, write_text_atomic

    d = Path(record_dir)
    d.mkdir(parents=True, exist_ok=True)
    if claims_source is not None:
        write_bytes_atomic(d / "claims.csv", Path(claims_source).read_bytes())
    else:
        write_csv_atomic(record.claims, d / "claims.csv")
    write_csv_atomic(record.outcomes, d / "outcomes.csv")
    write_text_atomic(json.dumps(record.meta, indent=2, ensure_ascii=False) + "\n", d / "run.json")


def read_record(record_dir: str | Path) -> Record:
    d = Path(record_dir)
    try:
        return Record(claims=pd.read_csv(d / "claims.csv"), outcomes=pd.read_csv(d / "outcomes.csv"),
                      meta=json.loads((d / "run.json").read_text(encoding="utf-8")))
    except FileNotFoundError as exc:
        raise RecordError(f"{exc.filename}: no such file (the record of the last run is made by "
                          "`make record-run`)") from None


# ------------------------------------------------------------------ the text
def claim_counts(claims: pd.DataFrame) -> dict[str, int]:
    c = claims["verdict"].value_counts().to_dict()
    return {v: int(c.get(v, 0)) for v in VERDICTS}


def _claims_phrase(claims: pd.DataFrame) -> str:
    c = claim_counts(claims)
    text = (f"{c['holds']} of the paper's {len(claims)} tested claims {'holds' if c['holds'] == 1 else 'hold'}, "
            f"{c['fails']} {'fails' if c['fails'] == 1 else 'fail'}")
    return text + (f", {c['untestable']} cannot be tested on this grid" if c["untestable"] else "")


def _outcomes_phrase(outcomes: pd.DataFrame) -> str:
    from .outcomes import OUTCOMES

    parts = []
    for tissue, grp in outcomes.groupby("tissue", sort=False):
        counts = grp["outcome"].value_counts()
        order = [o for o in (*OUTCOMES, "n/a") if o in counts] + [o for o in counts.index if o not in OUTCOMES
                                                                     and o != "n/a"]
        parts.append(f"{tissue}: " + ", ".join(f"{o} {int(counts[o])}" for o in order))
    n_reg = int((outcomes["outcome"] == "regeneration").sum())
    tail = ("no grid point regenerates" if n_reg == 0 else
            f"{n_reg} of the {len(outcomes)} grid points regenerate")
    return "; ".join(parts) + f" ({tail})"


def _verdict_word(claims: pd.DataFrame) -> str:
    c = claim_counts(claims)
    if c["holds"] == 0:
        return "No"
    return "Yes" if c["fails"] == 0 and c["untestable"] == 0 else "Partly"


def _grid_phrase(meta: dict) -> str:
    g = meta["grid"]
    sizes = [len(g["tissue"]), len(g["nu_f"]), len(g["P_f"]), len(g["nu_D"]), len(g["seeds"])]
    names = ["tissues", "ν_f*", "P_f", "ν_D*", "seeds" if len(g["seeds"]) != 1 else "seed"]
    return f"{meta['reconstructions']} reconstructions (" + " × ".join(f"{n} {w}" for n, w in zip(sizes, names)) + ")"


def _short(commit) -> str:
    commits = commit if isinstance(commit, list) else [commit]
    return ", ".join(f"`{c[:7]}{'-dirty' if c.endswith('-dirty') else ''}`" for c in commits)


def _headline(claims: pd.DataFrame, meta: dict) -> str:
    """The first paragraph: the answer, and the run it comes from."""
    files = " + ".join(f"`{f}`" for f in meta["config_files"])
    when = (meta.get("last_result_written") or "")[:10]
    version = meta["model_version"] if not isinstance(meta["model_version"], list) else ", ".join(meta["model_version"])
    facts = (f"{_grid_phrase(meta)}, model version {version}, commit {_short(meta['git_commit'])}"
             + (f", finished {when}" if when else ""))
    region = "" if meta.get("region", "wound") == "wound" else f", region {meta['region']}"
    if meta["paper_study"]:
        return (f"**{_verdict_word(claims)}: {_claims_phrase(claims)}.** The last recorded run is the paper's "
                f"study ({files}: {facts}{region}).")
    note = f" ({meta['note']})" if meta.get("note") else ""
    if meta.get("paper_seeds"):
        n, of = len(meta["grid"]["seeds"]), meta["paper_seeds"]
        return (f"**{_verdict_word(claims)}, on {n} of the paper study's {of} seeds: {_claims_phrase(claims)}.** "
                f"The last recorded run is the paper's grid with {n} seed{'s' if n != 1 else ''} of {of} "
                f"({files}{note}: {facts}{region}); the full study averages over all {of}, which may move "
                "the verdicts that sit near a threshold.")
    return ("**This record cannot tell: the last recorded run is not the paper's study.** "
            f"It ran {files}{note}: {facts}{region}. In it, {_claims_phrase(claims)}; these verdicts do not "
            "test the paper, and `make record-run` after the full study replaces them.")


def _claim_line(r) -> str:
    return f"- {r.section}: {r.test} (`{r.id}`)"


def readme_section(record: Record) -> str:
    """The README's "Does it reproduce the paper?" text, markers included (ends with a newline)."""
    claims, meta = record.claims, record.meta
    rule = f"; {meta['outcome_rule']}" if meta.get("outcome_rule") else ""
    lines = [README_START, _headline(claims, meta), "",
             f"Outcome of each grid point (means over the seeds{rule}): {_outcomes_phrase(record.outcomes)}.", ""]
    fails = claims[claims["verdict"] == "fails"]
    if len(fails):
        lines += ["What fails (the paper's claim, as tested):", "", *(_claim_line(r) for r in fails.itertuples()), ""]
    rest = [f"{title}: " + ", ".join(f"`{i}`" for i in claims.loc[claims["verdict"] == verdict, "id"]) + "."
            for verdict, title in (("holds", "What holds"), ("untestable", "Untestable on this grid"))
            if (claims["verdict"] == verdict).any()]
    if rest:
        lines += [" ".join(rest), ""]
    lines += ["Every claim with the paper's sentence, the test and the measured numbers: "
              "[`docs/last-run/claims.csv`](docs/last-run/claims.csv) (this record; what ran: "
              "[`docs/last-run/run.json`](docs/last-run/run.json)). A run of your own writes the same table to "
              "`results/tables/claims.md` and `results/report.html`.", README_END]
    return "\n".join(lines) + "\n"


def report_summary(claims_csv: str | Path, upsilon_csv: str | Path, region: str = "wound") -> str | None:
    """One sentence for the report's front page: the verdicts of the claims table and the outcomes
    of the grid points of this run, or None when the tables are not there (or not readable)."""
    from .outcomes import outcome_table

    try:
        claims = pd.read_csv(claims_csv)
        outcomes = outcome_table(pd.read_csv(upsilon_csv), region=region)
        return f"{_claims_phrase(claims)}; outcome of each grid point: {_outcomes_phrase(outcomes)}"
    except (OSError, ValueError, KeyError, pd.errors.ParserError):
        return None


# ------------------------------------------------------------------ the README
def replace_section(text: str, section: str, name: str = "README.md") -> str:
    """``text`` with the lines from the start marker to the end marker replaced by ``section``."""
    lines = text.splitlines(keepends=True)
    starts = [i for i, line in enumerate(lines) if line.startswith("<!-- reproduce:start")]
    ends = [i for i, line in enumerate(lines) if line.strip() == README_END]
    if len(starts) != 1 or len(ends) != 1 or ends[0] < starts[0]:
        raise RecordError(f"{name}: needs one line starting '<!-- reproduce:start' and, after it, one "
                          f"'{README_END}' (found {len(starts)} and {len(ends)})")
    return "".join(lines[:starts[0]]) + section + "".join(lines[ends[0] + 1:])


def current_section(text: str, name: str = "README.md") -> str:
    """The README's generated section as it stands, markers included."""
    lines = text.splitlines(keepends=True)
    replace_section(text, "", name)  # checks the markers
    start = next(i for i, line in enumerate(lines) if line.startswith("<!-- reproduce:start"))
    end = next(i for i, line in enumerate(lines) if line.strip() == README_END)
    return "".join(lines[start:end + 1])


def record_run(results: str | Path, record_dir: str | Path, readme: str | Path, config_files: Sequence[str | Path],
               paper_config: str | Path, wall_seconds: float | None = None, note: str | None = None,
               readme_only: bool = False) -> Record:
    """Make and write the record of the run in ``results`` (unless ``readme_only``: then the record
    already in ``record_dir`` is used) and rewrite the README's section from it."""
    from .tables import write_text_atomic

    readme = Path(readme)
    if not readme.is_file():
        raise RecordError(f"{readme}: no such file")
    text = readme.read_text(encoding="utf-8")
    replace_section(text, "", str(readme))  # refuse before writing anything
    if readme_only:
        record = read_record(record_dir)
    else:
        record = make_record(results, config_files, paper_config, wall_seconds=wall_seconds, note=note)
        write_record(record, record_dir, claims_source=Path(results) / "tables" / "claims.csv")
        record = read_record(record_dir)  # the README is made from what the repository holds
    write_text_atomic(replace_section(text, readme_section(record), str(readme)), readme)
    return record
