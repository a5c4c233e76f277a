"""Rule cal_summary: the calibration study's runs table and summary (one row per variant and case).
Thin wrapper of :func:`ecmfate.calibration.runs_table` and :func:`ecmfate.calibration.summary_table`."""

from pathlib import Path

from ecmfate.calibration import runs_table, summary_table
from ecmfate.plotting.style import run_logged
from ecmfate.tables import write_csv_atomic

smk = snakemake  # noqa: F821 (injected by Snakemake)


def main():
    runs = list(smk.params.runs)
    listed = {str(Path(r["path"])) for r in runs}
    given = {str(Path(p)) for p in smk.input.csv}
    if listed != given:
        raise ValueError(f"the run manifest and the rule's inputs differ: {sorted(listed ^ given)[:3]}")
    table = runs_table(runs)
    summary = summary_table(table, region=smk.params.region, overrides=dict(smk.params.sets),
                            notes=dict(smk.params.variants))
    write_csv_atomic(table, smk.output.runs)
    write_csv_atomic(summary, smk.output.summary)
    print(f"calibration: {len(runs)} runs, {len(summary)} (variant, case) rows -> {smk.output.summary}")
    print(summary[["variant", "case", "n_seeds", "outcome", "upsilon", "N_E", "n_cells_pre_domain"]].to_string())


run_logged(main, smk.log[0])
