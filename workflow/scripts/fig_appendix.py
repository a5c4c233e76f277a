"""Rule fig_appendix: the appendix figures drawn from the model definitions (no simulation
data): figA1_potential (repulsion potential), figA2_pic (PIC weights), figA3_psi (psi).
Thin wrapper of :mod:`ecmfate.plotting.appendix`."""


import numba

from ecmfate.params import Params
from ecmfate.plotting.appendix import pic_figure, potential_figure, psi_figure
from ecmfate.plotting.style import run_logged, save_pdf_png

smk = snakemake  # noqa: F821 (injected by Snakemake)

FIGURES = {
    "figA1_potential": lambda p: potential_figure(p),
    "figA2_pic": lambda p: pic_figure(),
    "figA3_psi": lambda p: psi_figure(p),
}


def main():
    numba.set_num_threads(max(1, int(smk.threads)))  # psi comes from ecmfate.fields (numba module)
    name = smk.wildcards.appfig
    if name not in FIGURES:
        raise ValueError(f"unknown appendix figure {name!r}; expected one of {sorted(FIGURES)}")
    params = Params.from_dict(dict(smk.params.model))
    fig = FIGURES[name](params)
    save_pdf_png(fig, smk.output.pdf, smk.output.png)
    print(f"{name} written")


run_logged(main, smk.log[0])
