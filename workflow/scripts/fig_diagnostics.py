"""Rule fig_diagnostics: the diagnostic figure of one reconstruction of Figs. 3-4 (wound and intact
bands over time, nu_a(X) and its factors at the end of the homeostasis). Thin wrapper of
:func:`ecmfate.plotting.diagnostics.diagnostic_figure`."""

from ecmfate import io
from ecmfate.plotting.diagnostics import diagnostic_figure
from ecmfate.plotting.style import run_logged, save_pdf_png

smk = snakemake  # noqa: F821 (injected by Snakemake)


def main():
    run = io.read_run(smk.input.run)
    fig = diagnostic_figure(run.timeseries, run.snapshots, run.params, title=smk.params.title)
    save_pdf_png(fig, smk.output.pdf, smk.output.png)


run_logged(main, smk.log[0])
