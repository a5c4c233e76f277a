"""Rule fig_phase_upsilon (beyond the paper): heat maps of the mean Upsilon over (nu_f*, P_f)
per tissue and nu_D*, each cell read as regeneration / unstructured / scar. Thin wrapper of
:func:`ecmfate.plotting.upsilon.phase_map`."""

import traceback
from contextlib import redirect_stderr, redirect_stdout

import pandas as pd

from ecmfate.plotting.style import save
from ecmfate.plotting.upsilon import outcome_table, phase_map

smk = snakemake  # noqa: F821 (injected by Snakemake)


def main():
    table = pd.read_csv(smk.input.table)
    region = smk.params.region
    fig = phase_map(table, region=region)
    save(fig, smk.output.pdf, formats=("pdf",))
    save(fig, smk.output.png, formats=("png",))
    counts = outcome_table(table, region=region)["outcome"].value_counts().to_dict()
    print(f"phase map ({region}): {counts}")


with open(smk.log[0], "w") as log, redirect_stdout(log), redirect_stderr(log):
    try:
        main()
    except Exception:
        traceback.print_exc()
        raise
