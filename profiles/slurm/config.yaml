# SLURM profile (snakemake-executor-plugin-slurm): `snakemake --profile profiles/slurm`.
# Every simulate shard is an independent 1-CPU job; the short bookkeeping rules run on the submit host.
# Set the account/partition for your site, e.g. `--default-resources slurm_account=<acct> slurm_partition=<p>`
# on the command line, or edit default-resources below.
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
  slurm_extra: "''"
set-threads:
  simulate: 1                  # one closed-loop shard = one core
  train: 2
set-resources:
  simulate:
    runtime: 60                # a paper-scale shard: 5 runs x 70 s of NMPC at ~20 ms per solve, with margin
    mem_mb: 2000
    cpus_per_task: 1
  train:
    runtime: 120
    mem_mb: 4000
    cpus_per_task: 2
  firmware_timing:
    runtime: 30
    mem_mb: 2000
  report:
    runtime: 10
    mem_mb: 2000
