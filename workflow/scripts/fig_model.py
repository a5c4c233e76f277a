"""Rule fig_model: Fig. 1 (right), the model components at several times of one
reconstruction run (figures.model of the config). Thin wrapper of
:func:`ecmfate.plotting.snapshots.model_figure`."""


from ecmfate.io import read_run
from ecmfate.plotting.snapshots import model_figure
from ecmfate.plotting.style import run_logged, save_pdf_png

smk = snakemake  # noqa: F821 (injected by Snakemake)


def main():
    run = read_run(smk.input.run)
    fig = model_figure(run.snapshots, run.params, times=list(smk.params.times))
    save_pdf_png(fig, smk.output.pdf, smk.output.png)
    print(f"Fig. 1 (model) from {smk.input.run} ({len(run.snapshots)} snapshots) point {dict(smk.params.point)}")


run_logged(main, smk.log[0])
