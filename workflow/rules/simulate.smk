# Simulations: numba warm-up, homeostasis per (tissue, seed), injury, reconstruction per grid point.
# Every rule is a thin call of the `ecmfate` command line (`python -m ecmfate`, see ecmfate_cli in
# common.smk); logs show the progress lines.

wildcard_constraints:
    tissue="[A-Za-z][A-Za-z0-9_-]*",
    seed="[0-9]+",
    nu_f="[0-9.e+-]+",
    P_f="[0-9.e+-]+",
    nu_D="[0-9.e+-]+",
    video="[A-Za-z0-9_-]+",


rule warm_numba_cache:
    """Compile every numba kernel once into the project-local cache before the fan-out, so
    parallel jobs only read the cache (concurrent cache writes can race)."""
    output:
        touch(WARM),
    log:
        "logs/warm_numba_cache.log",
    params:
        model_version=MODEL_VERSION,
    threads: 1
    conda:
        "../../environment.yml"
    shell:
        ecmfate_cli() + " warmup > {log} 2>&1"


rule homeostasis:
    """Initial random network -> tissue at equilibrium (about 190 cells)."""
    input:
        WARM,
    output:
        HOMEOSTASIS,
    log:
        "logs/homeostasis/{tissue}/seed~{seed}.log",
    benchmark:
        "logs/benchmarks/homeostasis/{tissue}/seed~{seed}.tsv"
    params:
        chi_l=lambda wc: tissue_param(wc, "chi_l"),
        nu_d=lambda wc: tissue_param(wc, "nu_d"),
        sets=SETS_HOMEOSTASIS,
        model_version=MODEL_VERSION,
    threads: 1
    resources:
        mem_mb=1000,
        runtime=30,
    conda:
        "../../environment.yml"
    shell:
        ecmfate_cli() + " homeostasis --chi-l {params.chi_l} --nu-d {params.nu_d} --seed {wildcards.seed} "
        "{params.sets} -o {output} > {log} 2>&1"


rule injure:
    """Remove the central band |x| <= x_max/2 (half the domain) with its links."""
    input:
        HOMEOSTASIS,
    output:
        INJURED,
    log:
        "logs/injure/{tissue}/seed~{seed}.log",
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


rule reconstruct:
    """The repair phase for one grid point (tissue, nu_f*, P_f, nu_D*) and seed, and the
    quantifiers of its snapshots (E, N_C, A, N_E, link fraction, Upsilon) in the same job: one
    process per run instead of two. A grid point that a video shows also keeps a snapshot every
    `figures.video_snapshot_every` t_ref (an output-only setting: the trajectory is the same)."""
    input:
        INJURED,
    output:
        h5=RECONSTRUCTION,
        csv=QUANTIFIERS,
    log:
        f"logs/reconstruction/{POINT}.log",
    benchmark:
        f"logs/benchmarks/reconstruction/{POINT}.tsv"
    params:
        sets=lambda wc: SETS_RECONSTRUCTION + video_snapshot_sets(wc),
        quantify_sets=SETS_QUANTIFY,
        model_version=MODEL_VERSION,
    threads: 1
    resources:
        mem_mb=1000,
        runtime=60,
    conda:
        "../../environment.yml"
    shell:
        ecmfate_cli() + " reconstruct {input} --nu-f {wildcards.nu_f} --p-f {wildcards.P_f} "
        "--nu-death {wildcards.nu_D} --seed {wildcards.seed} {params.sets} {params.quantify_sets} "
        "-o {output.h5} --quantify {output.csv} > {log} 2>&1"
