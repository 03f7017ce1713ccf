"""Snakemake script of rule ``train``: campaign table → the model's directory (see towkite.policy.training)."""

from pathlib import Path

import torch

from towkite.artifacts import read_parquet_checked
from towkite.pinning import require_pinned
from towkite.policy.training import TrainConfig, train_and_save
from towkite.scripting import rule_logger
from towkite.sim.records import check_record

require_pinned("rule train")  # the same bits on every processor (towkite.pinning)
smk = snakemake
log = rule_logger(smk)
for path, name, spec, depends in zip(smk.input.campaigns, smk.params.campaigns, smk.params.specs, smk.params.depends,
                                     strict=True):
    check_record(path, name, spec, depends=depends)  # a table made for this campaign, with this config's sections
torch.set_num_threads(max(1, int(smk.threads)))
cfg = TrainConfig.from_mapping({**smk.params.train, "u_max": float(smk.params.u_max)})
log.info("model %s from %s with %s", smk.wildcards.model, list(smk.input.campaigns), cfg)
frames = [read_parquet_checked(path) for path in smk.input.campaigns]
init = smk.input.get("init")
if init:
    log.info("starting from %s", init)
train_and_save(frames, cfg, Path(smk.output.model).parent, init=init)
