# ecmfate: rebuild every figure of Peurichard et al. (2019) from config/config.yaml.
#   snakemake --cores 2                                  # the paper (profile profiles/default is used automatically)
#   snakemake --cores 2 --configfile config/smoke.yaml   # the smoke workflow (README, "Quick look")
# See README.md. Rules live in workflow/rules/, the model in src/ecmfate/.

configfile: "config/config.yaml"


include: "workflow/rules/common.smk"
include: "workflow/rules/common_study.smk"
include: "workflow/rules/simulate.smk"
include: "workflow/rules/analyse.smk"
include: "workflow/rules/figures.smk"
include: "workflow/rules/claims.smk"
include: "workflow/rules/calibration.smk"


report: "workflow/report/workflow.rst"


# cheap rules stay on the submitting machine under a cluster executor
localrules:
    all,
    table1,
    upsilon_table,
    fig_appendix,
    fig_model,
    fig_snapshots,
    fig_upsilon,
    fig_phase_upsilon,
    fig_diagnostics,
    claims,
    cal_summary,
    cal_figure,
    calibration,


rule all:
    input:
        all_quantifiers(),
        UPSILON_TABLE,
        figure_targets(),
        CLAIMS_TABLE,
        diagnostic_targets(),
    default_target: True
