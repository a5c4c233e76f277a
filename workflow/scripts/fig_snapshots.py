"""Rule fig_snapshots: Figs. 3 and 4, the tissue before the injury and rows (I)/(II) of one
reconstruction each at the chosen times after the injury. Thin wrapper of
:func:`ecmfate.plotting.snapshots.snapshot_figure`."""

import math

from ecmfate.io import read_run
from ecmfate.plotting.snapshots import pre_injury, row_label, snapshot_figure
from ecmfate.plotting.style import fmt_number, run_logged, save_pdf_png

smk = snakemake  # noqa: F821 (injected by Snakemake)


def main():
    spec = smk.params.spec
    tissue = smk.params.tissue
    runs = [read_run(p) for p in smk.input.runs]
    rows = [r.snapshots for r in runs]
    params = runs[0].params
    for key in ("chi_l", "nu_d"):
        if not math.isclose(getattr(params, key), float(tissue[key]), rel_tol=1e-9):
            print(f"warning: {smk.input.runs[0]} has {key} = {getattr(params, key)}, the config's tissue "
                  f"{spec['tissue']!r} says {tissue[key]}")
    labels = [row_label(i, nu_f, P_f) for i, (nu_f, P_f) in enumerate(spec["rows"])]
    title = rf"({spec['tissue']}, $\nu_D^*={fmt_number(spec['nu_D'])}$, seed {spec['seed']})"
    fig = snapshot_figure(pre_injury(rows[0]), rows, list(smk.params.times), params, labels=labels, title=title)
    save_pdf_png(fig, smk.output.pdf, smk.output.png)
    print(f"{smk.wildcards.snapfig}: rows {spec['rows']} at t_inj + {list(smk.params.times)} t_ref")


run_logged(main, smk.log[0])
