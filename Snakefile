# Towing-kite reproduction: robust NMPC -> network approximation -> verified backoff -> firmware in the loop.
# `snakemake --cores 2` runs the paper-scale reproduction on config/config.yaml;
# `snakemake --cores 2 --configfile config/smoke.yaml` the same DAG at tiny sizes.

import os

# Every job declares `threads: 1` (training: its own setting); numpy's OpenBLAS would otherwise start a thread
# per core in every job and spin them against the other jobs' cores.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# A `--configfile` is the whole config: it is validated on its own, never merged over the paper-scale one (a key it
# leaves out is an error naming the key, not a silent paper-scale value). Without one, config/config.yaml is the
# config. `--config key=value` overrides apply on top either way.
if not workflow.overwrite_configfiles:

    configfile: "config/config.yaml"


include: "workflow/rules/common.smk"
include: "workflow/rules/simulate.smk"
include: "workflow/rules/learn.smk"
include: "workflow/rules/verify.smk"
include: "workflow/rules/firmware.smk"
include: "workflow/rules/deploy.smk"
include: "workflow/rules/report.smk"


rule all:
    default_target: True
    input:
        ALL_TARGETS,
