# The claims report: every qualitative claim of the paper's Results and Discussion that the grid
# can test, with its verdict. Thin call of ecmfate.claims.
from ecmfate.reproduction import report_summary

CLAIMS_TABLE = "results/tables/claims.csv"

# The report's front page (workflow/report/workflow.rst) and the claims caption state this run's
# verdicts. Snakemake renders the front page with nothing but the config, so the summary of the
# claims table, when it exists (`snakemake --report` runs after the table is built), is handed over
# in the config under a key that no rule reads; None before the first run.
config["_claims_summary"] = report_summary(CLAIMS_TABLE, UPSILON_TABLE, REGION)


rule claims:
    """results/tables/claims.csv: quote, test (thresholds), measured mean +- s.d. over the seeds, and
    holds / fails / untestable; outcomes read by ecmfate.outcomes (the phase figure's rule)."""
    input:
        table=UPSILON_TABLE,
        script="workflow/scripts/claims.py",
        module=package_file("claims.py"),
        outcomes=package_file("outcomes.py"),
    output:
        csv=report(CLAIMS_TABLE, caption="../report/claims.rst", category="Claims of the paper"),
        md="results/tables/claims.md",
    log:
        "logs/tables/claims.log",
    params:
        region=REGION,
    conda:
        "../../environment.yml"
    script:
        "../scripts/claims.py"
