"""Rule fig_upsilon: Figs. 5-8, Upsilon vs P_f with one curve per nu_f* (mean +- s.d. over the
seeds) for one tissue, or one panel per tissue (Fig. 8). Thin wrapper of
:func:`ecmfate.tables.upsilon_table` and :mod:`ecmfate.plotting.upsilon`."""

import traceback
from contextlib import redirect_stderr, redirect_stdout

from ecmfate.plotting.style import fmt_number, save
from ecmfate.plotting.upsilon import upsilon_panels, upsilon_vs_Pf
from ecmfate.tables import upsilon_table

smk = snakemake  # noqa: F821 (injected by Snakemake)


def tissue_text(name, tissues):
    t = tissues[name]
    return rf"{name}: $\chi_\ell={fmt_number(t['chi_l'])}$, $\nu_d={fmt_number(t['nu_d'])}$"


def main():
    spec = smk.params.spec
    tissues = smk.params.tissues
    region = smk.params.region
    table = upsilon_table(list(smk.params.runs))
    table = table[table["region"] == region]
    nu_D = rf"$\nu_D^*={fmt_number(spec['nu_D'])}$"
    names = list(spec["tissues"])
    if len(names) == 1:
        fig = upsilon_vs_Pf(table, title=f"{tissue_text(names[0], tissues)}, {nu_D} ({region})")
    else:
        panels = {f"({chr(65 + i)}) {tissue_text(n, tissues)}": table[table["tissue"] == n]
                  for i, n in enumerate(names)}
        fig = upsilon_panels(panels, suptitle=f"{nu_D} ({region})")
    save(fig, smk.output.pdf, formats=("pdf",))
    save(fig, smk.output.png, formats=("png",))
    print(f"{smk.wildcards.upsfig}: {len(table)} runs of {names}, region {region}")


with open(smk.log[0], "w") as log, redirect_stdout(log), redirect_stderr(log):
    try:
        main()
    except Exception:
        traceback.print_exc()
        raise
