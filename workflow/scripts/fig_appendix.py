"""Rule fig_appendix: the appendix figures drawn from the model definitions (no simulation
data): figA1_potential (repulsion potential), figA2_pic (PIC weights), figA3_psi (psi).
Thin wrapper of :mod:`ecmfate.plotting.appendix`."""

import traceback
from contextlib import redirect_stderr, redirect_stdout

import numba

from ecmfate.params import Params
from ecmfate.plotting.appendix import pic_figure, potential_figure, psi_figure
from ecmfate.plotting.style import save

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
    save(fig, smk.output.pdf, formats=("pdf",))
    save(fig, smk.output.png, formats=("png",))
    print(f"{name} written")


with open(smk.log[0], "w") as log, redirect_stdout(log), redirect_stderr(log):
    try:
        main()
    except Exception:
        traceback.print_exc()
        raise
