# Partitions the Slurm executor may submit to (`slurm-partition-config` in profile.yaml).
# Each job goes to the best-fitting partition whose limits it satisfies; a job's explicit
# `slurm_partition` resource (e.g. --default-resources slurm_partition=<p>) overrides this.
# Limits are optional: max_runtime (minutes or "2h"), max_mem_mb, max_cpus_per_task, max_threads,
# max_nodes, max_gpu, ... (see the plugin's docs, "partition-config").
# `make test-slurm` creates a cluster with a partition `debug` (and a different default one, to
# check that jobs really land here).
partitions:
  debug:
    max_runtime: 1440
