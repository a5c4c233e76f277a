"""Rule cal_figure: outcome and Upsilon per variant and case, homeostasis per variant. Thin wrapper
of :func:`ecmfate.plotting.calibration.calibration_figure`."""

import pandas as pd

from ecmfate.plotting.calibration import calibration_figure
from ecmfate.plotting.style import run_logged, save_pdf_png

smk = snakemake  # noqa: F821 (injected by Snakemake)


def main():
    summary = pd.read_csv(smk.input.summary, keep_default_na=True)
    summary["overrides"] = summary["overrides"].fillna("")
    fig = calibration_figure(summary, title=f"Calibration study, region {smk.params.region}")
    save_pdf_png(fig, smk.output.pdf, smk.output.png)


run_logged(main, smk.log[0])
