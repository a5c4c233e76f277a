"""Rule fig_model: Fig. 1 (right), the model components at several times of one
reconstruction run (figures.model of the config). Thin wrapper of
:func:`ecmfate.plotting.snapshots.model_figure`."""

import traceback
from contextlib import redirect_stderr, redirect_stdout

from ecmfate.io import read_run
from ecmfate.plotting.snapshots import model_figure
from ecmfate.plotting.style import save

smk = snakemake  # noqa: F821 (injected by Snakemake)


def main():
    run = read_run(smk.input.run)
    fig = model_figure(run.snapshots, run.params, times=list(smk.params.times))
    save(fig, smk.output.pdf, formats=("pdf",))
    save(fig, smk.output.png, formats=("png",))
    print(f"Fig. 1 (model) from {smk.input.run} ({len(run.snapshots)} snapshots) point {dict(smk.params.point)}")


with open(smk.log[0], "w") as log, redirect_stdout(log), redirect_stderr(log):
    try:
        main()
    except Exception:
        traceback.print_exc()
        raise
