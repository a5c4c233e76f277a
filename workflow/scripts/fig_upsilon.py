"""Rule fig_upsilon: Figs. 5-8, Upsilon vs P_f with one curve per nu_f* (mean +- s.d. over the
seeds) for one tissue, or one panel per tissue (Fig. 8). Thin wrapper of
:func:`ecmfate.tables.upsilon_table` and :mod:`ecmfate.plotting.upsilon`."""


from ecmfate.plotting.style import fmt_number, run_logged, save_pdf_png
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
    save_pdf_png(fig, smk.output.pdf, smk.output.png)
    print(f"{smk.wildcards.upsfig}: {len(table)} runs of {names}, region {region}")


run_logged(main, smk.log[0])
