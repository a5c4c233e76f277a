# Quantifiers per run and the Upsilon table over the grid.


rule quantify:
    """E, N_C, A, N_E, link fraction and Upsilon of every snapshot of one reconstruction."""
    input:
        RECONSTRUCTION,
    output:
        QUANTIFIERS,
    log:
        f"logs/quantifiers/{POINT}.log",
    params:
        sets=SETS_QUANTIFY,
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        "../../environment.yml"
    shell:
        ecmfate_cli() + " quantify {input} {params.sets} -o {output} > {log} 2>&1"


rule quantify_video:
    """Upsilon(t) of a video run (one row per frame)."""
    input:
        VIDEO_RUN,
    output:
        "results/videos/runs/{video}.csv",
    log:
        "logs/videos/runs/{video}.quantify.log",
    params:
        sets=SETS_QUANTIFY,
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        "../../environment.yml"
    shell:
        ecmfate_cli() + " quantify {input} {params.sets} -o {output} > {log} 2>&1"


rule upsilon_table:
    """One row per run and region: grid values, final and pre-injury quantifiers, Upsilon."""
    input:
        csv=all_quantifiers(),
        script="workflow/scripts/upsilon_table.py",
    output:
        report(UPSILON_TABLE, caption="../report/upsilon_table.rst", category="Tables"),
    log:
        "logs/tables/upsilon.log",
    params:
        runs=manifest(RUNS),
    threads: 1
    conda:
        "../../environment.yml"
    script:
        "../scripts/upsilon_table.py"
