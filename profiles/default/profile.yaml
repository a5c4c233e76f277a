# Workflow profile used automatically by `snakemake` run from the repository root.
# Runtime knobs only (the experiment lives in config/config.yaml). Resources and threads are
# declared by the rules themselves: a workflow profile overrides a --profile per top-level key,
# so setting them here would silently replace those of profiles/slurm.
rerun-incomplete: true
printshellcmds: false
show-failed-logs: true
keep-going: false
# Simulation kernels are single-threaded and deterministic; the rules export
# NUMBA_NUM_THREADS={threads} and NUMBA_CACHE_DIR=.numba_cache (warmed once by the
# warm_numba_cache rule before the fan-out).
