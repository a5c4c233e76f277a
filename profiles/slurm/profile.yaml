# Slurm profile: `snakemake --profile profiles/slurm` (needs snakemake-executor-plugin-slurm).
# Set your partition/account below or with
#   --default-resources slurm_partition=<p> slurm_account=<a>
executor: slurm
jobs: 100
rerun-incomplete: true
latency-wait: 60
retries: 1
show-failed-logs: true
# Without Slurm accounting (slurmdbd) the plugin's default sacct status query hangs; squeue
# works when MinJobAge is large. Remove this line on clusters with accounting.
slurm-status-command: squeue
slurm-init-seconds-before-status-checks: 5
# The reconstruction fan-out (hundreds of identical one-core jobs) goes as array jobs.
slurm-array-jobs: reconstruct
default-resources:
  slurm_partition: debug
  mem_mb: 1000
  runtime: 30
  cpus_per_task: 1
set-resources:
  warm_numba_cache: {runtime: 15, mem_mb: 1000}
  homeostasis: {runtime: 30, mem_mb: 1000}
  reconstruct: {runtime: 60, mem_mb: 1000}
  reconstruct_video: {runtime: 60, mem_mb: 2000}
  quantify: {runtime: 10, mem_mb: 1000}
  video: {runtime: 30, mem_mb: 2000}
set-threads:
  homeostasis: 1
  reconstruct: 1
