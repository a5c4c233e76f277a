"""Rule claims: results/tables/claims.csv (and .md), every testable qualitative claim of the paper
with its verdict. Thin wrapper of :func:`ecmfate.claims.claims_table`."""

import pandas as pd

from ecmfate.claims import claims_markdown, claims_table
from ecmfate.plotting.style import run_logged
from ecmfate.tables import write_csv_atomic, write_text_atomic

smk = snakemake  # noqa: F821 (injected by Snakemake)


def main():
    table = pd.read_csv(smk.input.table)
    region = smk.params.region
    claims = claims_table(table, region=region)
    write_csv_atomic(claims, smk.output.csv)
    write_text_atomic(claims_markdown(claims, region=region), smk.output.md)
    print(claims["verdict"].value_counts().to_string())


run_logged(main, smk.log[0])
