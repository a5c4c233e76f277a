# Workflow profile used automatically by `snakemake` run from the repository root.
# Runtime knobs only (the experiment lives in config/config.yaml).
rerun-incomplete: true
printshellcmds: false
show-failed-logs: true
keep-going: false
latency-wait: 10
default-resources:
  mem_mb: 1000
  runtime: 30
set-resources:
  homeostasis: {mem_mb: 1000, runtime: 30}
  reconstruct: {mem_mb: 1000, runtime: 60}
  reconstruct_video: {mem_mb: 2000, runtime: 60}
  video: {mem_mb: 2000, runtime: 30}
# Simulation kernels are single-threaded and deterministic; the rules export
# NUMBA_NUM_THREADS={threads} and NUMBA_CACHE_DIR=.numba_cache (warmed once by the
# warm_numba_cache rule before the fan-out).
set-threads:
  homeostasis: 1
  reconstruct: 1
  reconstruct_video: 1
