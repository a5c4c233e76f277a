# The claims report (issue 14): every qualitative claim of the paper's Results and Discussion that
# the grid can test, with its verdict. Thin call of ecmfate.claims.

CLAIMS_TABLE = "results/tables/claims.csv"


rule claims:
    """results/tables/claims.csv: quote, test (thresholds), measured mean +- s.d. over the seeds, and
    holds / fails / untestable; outcomes read by ecmfate.outcomes (the phase figure's rule)."""
    input:
        table=UPSILON_TABLE,
        script="workflow/scripts/claims.py",
        module=str(Path(workflow.basedir) / "src" / "ecmfate" / "claims.py"),
        outcomes=str(Path(workflow.basedir) / "src" / "ecmfate" / "outcomes.py"),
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
