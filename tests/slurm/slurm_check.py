"""Checks for tests/slurm/run_slurm_test.sh (unit-tested by test_slurm_check.py).

    python tests/slurm/slurm_check.py outputs REF OTHER
        every expected smoke output exists in both working copies, both copies hold the same
        files under results/, and every HDF5 dataset (values, dtype, shape), every HDF5
        attribute except the provenance record, and every CSV (parsed, exact values) is
        identical. Figures and videos are only checked for existence (their bytes carry
        timestamps).
    python tests/slurm/slurm_check.py jobs SQUEUE_DUMP SNAKEMAKE_LOG PARTITION ARRAY_RULE...
        every job Snakemake planned ("Job stats" of its log, less the jobs it ran itself:
        "localrule NAME:", i.e. the target rule `all` and any `localrules:`) ran as a Slurm
        job on PARTITION and COMPLETED, nothing failed, and the jobs of each ARRAY_RULE ran
        as array tasks. SQUEUE_DUMP is `squeue --states=all -h -o '%i|%P|%k|%T'` after the
        run (MinJobAge keeps finished jobs in squeue).

Exit status 0 when everything matches, 1 (with one line per problem) otherwise.
"""

from __future__ import annotations

import re
import sys
from collections import Counter
from pathlib import Path

import h5py
import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
IGNORED_ATTRS = {"provenance"}  # command line, host, time, git state: differ between runs by design
EXISTENCE_ONLY = {".png", ".pdf", ".mp4", ".md", ".done"}


def expected_outputs(workdir: Path) -> list[str]:
    """The smoke workflow's targets, from the workflow test suite's list (one source of truth):
    tests/workflow_helpers.py, or tests/test_workflow.py where that module does not exist."""
    tests = str(ROOT / "tests")
    if tests not in sys.path:
        sys.path.insert(0, tests)
    try:
        import workflow_helpers as helpers
    except ModuleNotFoundError as exc:
        if exc.name != "workflow_helpers":
            raise
        import test_workflow as helpers
    return list(helpers.expected_outputs(workdir))


def _attrs(obj) -> dict:
    return {k: v for k, v in obj.attrs.items() if k not in IGNORED_ATTRS}


def _same_value(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind in "fc":
        return bool(np.array_equal(a, b, equal_nan=True))
    return bool(np.array_equal(a, b))


def compare_h5(ref: Path, other: Path) -> list[str]:
    """Differences between two HDF5 files: structure, datasets and attributes (bit-exact)."""
    problems = []
    with h5py.File(ref, "r") as fa, h5py.File(other, "r") as fb:
        items_a, items_b = {}, {}
        fa.visititems(lambda name, obj: items_a.__setitem__(name, obj))
        fb.visititems(lambda name, obj: items_b.__setitem__(name, obj))
        if set(items_a) != set(items_b):
            diff = sorted(set(items_a) ^ set(items_b))
            problems.append(f"{other}: objects differ from the reference: {diff[:5]}")
        for name in ["/"] + sorted(set(items_a) & set(items_b)):
            a, b = (fa, fb) if name == "/" else (items_a[name], items_b[name])
            if isinstance(a, h5py.Dataset) != isinstance(b, h5py.Dataset):
                problems.append(f"{other}:{name}: dataset in one file, group in the other")
                continue
            if isinstance(a, h5py.Dataset):
                if a.dtype != b.dtype or a.shape != b.shape:
                    problems.append(f"{other}:{name}: {b.dtype}{b.shape} != reference {a.dtype}{a.shape}")
                elif not _same_value(a[()], b[()]):
                    problems.append(f"{other}:{name}: values differ from the reference")
            aa, ab = _attrs(a), _attrs(b)
            if set(aa) != set(ab):
                problems.append(f"{other}:{name}: attributes {sorted(ab)} != reference {sorted(aa)}")
            for key in sorted(set(aa) & set(ab)):
                if not _same_value(aa[key], ab[key]):
                    problems.append(f"{other}:{name}: attribute {key!r} differs from the reference")
    return problems


def compare_csv(ref: Path, other: Path) -> list[str]:
    a, b = pd.read_csv(ref), pd.read_csv(other)
    try:
        pd.testing.assert_frame_equal(a, b, check_exact=True)
    except AssertionError as exc:
        return [f"{other}: differs from the reference: {str(exc).splitlines()[0:3]}"]
    return []


def compare_runs(ref: Path, other: Path) -> tuple[list[str], Counter]:
    problems: list[str] = []
    counts: Counter = Counter()
    for work in (ref, other):
        missing = [f for f in expected_outputs(work) if not (work / f).is_file() or (work / f).stat().st_size == 0]
        if missing:
            problems.append(f"{work}: {len(missing)} expected outputs missing or empty, e.g. {missing[:3]}")
    files_a = {p.relative_to(ref) for p in (ref / "results").rglob("*") if p.is_file()}
    files_b = {p.relative_to(other) for p in (other / "results").rglob("*") if p.is_file()}
    if files_a != files_b:
        problems.append(f"results/ differ: only in reference {sorted(map(str, files_a - files_b))[:5]}, "
                        f"only in {other} {sorted(map(str, files_b - files_a))[:5]}")
    for rel in sorted(files_a & files_b):
        suffix = rel.suffix
        if suffix == ".h5":
            problems += compare_h5(ref / rel, other / rel)
        elif suffix == ".csv":
            problems += compare_csv(ref / rel, other / rel)
        elif suffix not in EXISTENCE_ONLY:
            problems.append(f"{rel}: unexpected output type (extend slurm_check.py)")
            continue
        counts[suffix] += 1
    return problems, counts


def planned_jobs(log_text: str) -> Counter:
    """Rule -> job count from the first "Job stats" table of a Snakemake log."""
    m = re.search(r"Job stats:\n(.*?)\n\n", log_text, re.S)
    counts: Counter = Counter()
    if m:
        for line in m.group(1).splitlines():
            parts = line.split()
            if len(parts) == 2 and parts[1].isdigit() and parts[0] != "total":
                counts[parts[0]] = int(parts[1])
    return counts


def local_jobs(log_text: str) -> Counter:
    """Rule -> number of jobs the main Snakemake process ran itself (not submitted)."""
    return Counter(re.findall(r"^localrule (\w+):", log_text, re.M))


def parse_squeue(dump: str) -> list[dict]:
    """Jobs submitted by the executor (comment `rule_<name>[_wildcards_...]`)."""
    jobs = []
    for line in dump.splitlines():
        fields = line.strip().split("|")
        if len(fields) != 4 or not fields[2].startswith("rule_"):
            continue
        jobid, partition, comment, state = fields
        rule = comment[len("rule_"):].split("_wildcards_")[0]
        jobs.append(dict(jobid=jobid, partition=partition, rule=rule, state=state, array="_" in jobid))
    return jobs


def check_jobs(dump: str, log_text: str, partition: str, array_rules: list[str]) -> tuple[list[str], Counter]:
    problems = []
    planned = planned_jobs(log_text)
    if not planned:
        problems.append("no 'Job stats' table in the Snakemake log")
    # jobs Snakemake ran itself ("localrule NAME:"): the target rule `all`, any `localrules:`
    planned.subtract(local_jobs(log_text))
    planned = +planned
    jobs = parse_squeue(dump)
    done = Counter(j["rule"] for j in jobs if j["state"] == "COMPLETED")
    bad = [j for j in jobs if j["state"] != "COMPLETED"]
    if bad:
        problems.append(f"{len(bad)} Slurm jobs did not complete: {bad[:5]}")
    if done != planned:
        problems.append(f"completed Slurm jobs per rule {dict(done)} != planned {dict(planned)}")
    wrong = [j for j in jobs if j["partition"] != partition]
    if wrong:
        problems.append(f"{len(wrong)} jobs ran outside partition {partition!r}: {wrong[:3]}")
    for rule in array_rules:
        if planned.get(rule, 0) > 1 and not any(j["array"] for j in jobs if j["rule"] == rule):
            problems.append(f"no job of rule {rule!r} ran as an array task")
    arrays = Counter(j["rule"] for j in jobs if j["array"])
    return problems, arrays


def main(argv: list[str]) -> int:
    if len(argv) >= 3 and argv[0] == "outputs":
        problems, counts = compare_runs(Path(argv[1]), Path(argv[2]))
        summary = ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
        ok = f"identical to the reference ({summary})"
    elif len(argv) >= 4 and argv[0] == "jobs":
        dump, log_text = Path(argv[1]).read_text(), Path(argv[2]).read_text()
        problems, arrays = check_jobs(dump, log_text, argv[3], argv[4:])
        n = len(parse_squeue(dump))
        ok = f"{n} Slurm jobs, all COMPLETED on {argv[3]!r}; array tasks per rule: {dict(arrays)}"
    else:
        print(__doc__, file=sys.stderr)
        return 2
    for p in problems:
        print(f"slurm_check: {p}")
    if not problems:
        print(f"slurm_check {argv[0]}: {ok}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
