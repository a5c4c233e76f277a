"""Rule upsilon_table: one row per run and region (grid values, final and pre-injury
quantifiers, Upsilon) from every quantifier CSV of the grid. Thin wrapper of
:func:`ecmfate.tables.upsilon_table`."""

from pathlib import Path

from ecmfate.plotting.style import run_logged
from ecmfate.tables import upsilon_table, write_csv_atomic

smk = snakemake  # noqa: F821 (injected by Snakemake)


def main():
    runs = list(smk.params.runs)
    listed = {str(Path(r["path"])) for r in runs}
    given = {str(Path(p)) for p in smk.input.csv}
    if listed != given:
        raise ValueError(f"the run manifest and the rule's inputs differ: {len(listed ^ given)} file(s), e.g. "
                         f"{sorted(listed ^ given)[:3]}")
    table = upsilon_table(runs)
    write_csv_atomic(table, smk.output[0])
    print(f"upsilon table: {len(runs)} runs, {len(table)} rows ({', '.join(sorted(table['region'].unique()))}) "
          f"-> {smk.output[0]}")
    missing = table["upsilon"].isna().sum()
    if missing:
        print(f"warning: {missing} row(s) without Upsilon (no cells before the injury in the region)")


run_logged(main, smk.log[0])
