"""Rule fig_phase_upsilon (beyond the paper): heat maps of the mean Upsilon over (nu_f*, P_f)
per tissue and nu_D*, each cell read as regeneration / unstructured / scar. Thin wrapper of
:func:`ecmfate.plotting.upsilon.phase_map`."""


import pandas as pd

from ecmfate.plotting.style import run_logged, save_pdf_png
from ecmfate.plotting.upsilon import outcome_table, phase_map

smk = snakemake  # noqa: F821 (injected by Snakemake)


def main():
    table = pd.read_csv(smk.input.table)
    region = smk.params.region
    fig = phase_map(table, region=region)
    save_pdf_png(fig, smk.output.pdf, smk.output.png)
    counts = outcome_table(table, region=region)["outcome"].value_counts().to_dict()
    print(f"phase map ({region}): {counts}")


run_logged(main, smk.log[0])
