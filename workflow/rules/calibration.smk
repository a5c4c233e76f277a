# The calibration study: named model variants (Params overrides) over the paper's anchor
# cases, `snakemake calibration`. The study is read from config["calibration"] (pass
# --configfile config/calibration.yaml ...) or, without that key, from config/calibration.yaml.
# Outputs live under results/calibration/ only; every path names its variant, so adding a variant
# plans only its own runs. Rules are thin calls of the package (no model logic here).
# (the study is loaded and checked, and its helpers defined, in common_study.smk)

wildcard_constraints:
    variant=_alt(sorted(CAL_VARIANTS)),
    case=_alt(sorted(CAL_CASES)),
    hkey=_alt([re.escape(k) for k in sorted(CAL_HKEYS)]),


rule cal_homeostasis:
    """Homeostasis of one tissue and seed under one set of homeostasis-stage overrides (shared by the
    variants that have them)."""
    input:
        WARM,
    output:
        CAL_HOM,
    log:
        "logs/calibration/homeostasis/{hkey}/{tissue}/seed~{seed}.log",
    benchmark:
        "logs/benchmarks/calibration/homeostasis/{hkey}/{tissue}/seed~{seed}.tsv"
    params:
        chi_l=lambda wc: tissue_param(wc, "chi_l"),
        nu_d=lambda wc: tissue_param(wc, "nu_d"),
        sets=lambda wc: cal_sets(CAL_HKEYS[wc.hkey], "homeostasis", "output"),
        model_version=MODEL_VERSION,
    threads: 1
    resources:
        mem_mb=1000,
        runtime=60,
    conda:
        "../../environment.yml"
    shell:
        ecmfate_cli() + " homeostasis --chi-l {params.chi_l} --nu-d {params.nu_d} --seed {wildcards.seed} "
        "{params.sets} -o {output} > {log} 2>&1"


rule cal_injure:
    """The cut of one calibration homeostasis."""
    input:
        CAL_HOM,
    output:
        CAL_INJ,
    log:
        "logs/calibration/injure/{hkey}/{tissue}/seed~{seed}.log",
    params:
        model_version=MODEL_VERSION,
    threads: 1
    resources:
        mem_mb=500,
        runtime=5,
    conda:
        "../../environment.yml"
    shell:
        ecmfate_cli() + " injure {input} -o {output} > {log} 2>&1"


rule cal_reconstruct:
    """One anchor case and seed under one variant, with its quantifiers."""
    input:
        lambda wc: CAL_INJ.format(hkey=cal_hkey(wc.variant), tissue=_case(wc)["tissue"], seed=wc.seed),
    output:
        h5=CAL_REC,
        csv=CAL_QUANT,
    log:
        "logs/calibration/{variant}/reconstruction/{case}/seed~{seed}.log",
    benchmark:
        "logs/benchmarks/calibration/{variant}/reconstruction/{case}/seed~{seed}.tsv"
    params:
        nu_f=lambda wc: fmt(_case(wc)["nu_f"]),
        P_f=lambda wc: fmt(_case(wc)["P_f"]),
        nu_D=lambda wc: fmt(_case(wc)["nu_D"]),
        sets=lambda wc: cal_sets(wc.variant, "reconstruction", "output", "quantify"),
        model_version=MODEL_VERSION,
    threads: 1
    resources:
        mem_mb=1500,
        runtime=90,
    conda:
        "../../environment.yml"
    shell:
        ecmfate_cli() + " reconstruct {input} --nu-f {params.nu_f} --p-f {params.P_f} --nu-death {params.nu_D} "
        "--seed {wildcards.seed} {params.sets} -o {output.h5} --quantify {output.csv} > {log} 2>&1"


rule cal_summary:
    """results/calibration/runs.csv (one row per run and region) and summary.csv (one row per
    variant and case: outcome, Upsilon, homeostasis E, N_C, link fraction, cell count)."""
    input:
        csv=lambda wc: [r["path"] for r in cal_runs()],
        script="workflow/scripts/calibration_summary.py",
    output:
        runs=CAL_RUNS,
        summary=CAL_SUMMARY,
    log:
        "logs/calibration/summary.log",
    params:
        runs=cal_runs(),
        region=CAL_REGION,
        variants={k: (v.get("note", "") or "") for k, v in CAL_VARIANTS.items()},
        sets={k: (v.get("set") or {}) for k, v in CAL_VARIANTS.items()},  # the variant's own overrides
    threads: 1
    conda:
        "../../environment.yml"
    script:
        "../scripts/calibration_summary.py"


rule cal_figure:
    """The study at a glance: outcome and Upsilon per variant and case, homeostasis per variant."""
    input:
        summary=CAL_SUMMARY,
        script="workflow/scripts/calibration_figure.py",
        module=plot_module("calibration"),
    output:
        pdf="results/calibration/summary.pdf",
        png=report("results/calibration/summary.png", caption="../report/calibration.rst", category="Calibration"),
    log:
        "logs/calibration/figure.log",
    params:
        region=CAL_REGION,
    conda:
        "../../environment.yml"
    script:
        "../scripts/calibration_figure.py"


rule calibration:
    """Target: the whole calibration study (summary table and figure)."""
    input:
        CAL_SUMMARY,
        "results/calibration/summary.png",
        "results/calibration/summary.pdf",
