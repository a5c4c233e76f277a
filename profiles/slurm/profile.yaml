# Slurm profile. From the repository root:
#   .venv/bin/pip install -e '.[slurm]'          # snakemake-executor-plugin-slurm (2.x)
#   .venv/bin/snakemake --profile profiles/slurm [--configfile config/smoke.yaml]
# Partition: profiles/slurm/partitions.yaml (`debug`; list your cluster's partitions there, with
# their limits, and each job goes to the best-fitting one). Account: add
#   --default-resources slurm_account=<a> mem_mb=1000 runtime=30 cpus_per_task=1
# (a command-line --default-resources replaces the whole mapping, so repeat the other keys; a
# `slurm_partition=<p>` there overrides partitions.yaml), or --slurm-no-account where none exist.
# Tested end to end on Slurm 22.05.8 with plugin 2.8.0: `make test-slurm` (tests/slurm/).
#
# NOTE: Snakemake also loads the workflow profile profiles/default/, which wins per top-level
# key: while it sets default-resources, set-resources, set-threads and latency-wait, those keys
# below have no effect (the rules' own resources:/threads: carry the same values). That is why
# the partition comes from slurm-partition-config, a key profiles/default does not set.
executor: slurm
jobs: 100
rerun-incomplete: true
latency-wait: 60
retries: 1
show-failed-logs: true
# Without Slurm accounting (slurmdbd) the plugin's default status query `sacct` fails and
# Snakemake waits forever; `squeue` works when the cluster's MinJobAge is at least 3 x the first
# status-check delay (the test cluster: 86400 s). With accounting both work; drop this line
# to use sacct.
slurm-status-command: squeue
slurm-init-seconds-before-status-checks: 5
# The fan-out goes as array jobs: the reconstructions that become ready together (the 8 (smoke)
# or 36 (paper) of one tissue and seed once it is injured; each also writes its quantifiers) are
# one sbatch call.
slurm-array-jobs: reconstruct
slurm-partition-config: profiles/slurm/partitions.yaml
default-resources:
  mem_mb: 1000
  runtime: 30
  cpus_per_task: 1
# One core per job (the kernels are single-threaded and deterministic). Runtimes (minutes) are
# upper bounds for the paper's grid (config/config.yaml); the smoke config needs seconds. Slurm
# kills a job past its runtime and `retries: 1` resubmits it once.
set-resources:
  warm_numba_cache: {runtime: 15, mem_mb: 1000}
  homeostasis: {runtime: 30, mem_mb: 1000}
  injure: {runtime: 5, mem_mb: 500}
  reconstruct: {runtime: 60, mem_mb: 1000}
  video: {runtime: 30, mem_mb: 2000}
set-threads:
  homeostasis: 1
  reconstruct: 1
