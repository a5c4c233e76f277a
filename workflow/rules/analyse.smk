# The Upsilon table over the grid (each run's quantifiers are written by its reconstruction job).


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
