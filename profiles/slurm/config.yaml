# SLURM profile (snakemake-executor-plugin-slurm): `snakemake --profile profiles/slurm` on the submit host.
# Every job is its own sbatch job (every simulate shard a 1-CPU job) except the rules the workflow declares
# local (merge, table2, figures, pipeline_bench, report), which run on the submit host.
# Account and partition are not set here: the plugin then submits without an account (unless it can guess one)
# to the cluster's default partition (the one `sinfo` marks with *). A site adds `slurm_account: <acct>` and
# `slurm_partition: <p>` under default-resources below; a `--default-resources` on the command line would replace
# the whole list, runtime and memory included. The README's "A cluster" has the rest (filesystem, tools, sacct).
executor: slurm
jobs: 200                      # jobs in the queue at once
latency-wait: 60               # shared filesystem lag [s]
rerun-incomplete: true
retries: 1
printshellcmds: true
show-failed-logs: true
local-cores: 1
default-resources:
  runtime: 30                  # [min]
  mem_mb: 2000
  cpus_per_task: 1
set-threads:
  simulate: 1                  # one closed-loop shard = one core
  train: 2
set-resources:
  simulate:
    runtime: 60                # a paper-scale shard: 5 runs x 70 s of NMPC at ~10 ms per solve, with a wide margin
    mem_mb: 2000
    cpus_per_task: 1
  train:
    runtime: 120
    mem_mb: 4000
    cpus_per_task: 2
  firmware_timing:
    runtime: 30
    mem_mb: 2000
