"""Rule table1: Table 1 generated from the parameter dataclass actually used (the config's
model overrides applied), as CSV and Markdown with the grid values. Thin wrapper of
:func:`ecmfate.tables.table1`."""


from ecmfate.params import Params
from ecmfate.plotting.style import run_logged
from ecmfate.tables import SOURCE_LABELS, table1, table1_markdown, write_csv_atomic, write_text_atomic

smk = snakemake  # noqa: F821 (injected by Snakemake)


def main():
    params = Params.from_dict(dict(smk.params.model))
    df = table1(params)
    write_csv_atomic(df, smk.output.csv)
    # seeds are not a params of the rule (changing them must not rerun Table 1), so not listed
    md = table1_markdown(df, tissues=dict(smk.params.tissues), grid=dict(smk.params.grid))
    write_text_atomic(md, smk.output.md)
    n_def = int(df["source"].str.startswith(SOURCE_LABELS["default"]).sum())
    print(f"Table 1: {len(df)} rows, {n_def} defaults not in the paper -> {smk.output.csv}, {smk.output.md}")


run_logged(main, smk.log[0])
