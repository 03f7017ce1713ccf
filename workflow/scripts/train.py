"""Snakemake script of rule ``train``: campaign Parquet → results/models/<model>/ (thin; see towkite.policy.training)."""

import logging
from pathlib import Path

import pandas as pd
import torch

from towkite.policy.training import TrainConfig, train_and_save

smk = snakemake  # noqa: F821  (injected by Snakemake)

logging.basicConfig(
    filename=smk.log[0], filemode="w", level=logging.INFO,
    format="%(asctime)s %(name)s %(levelname)s %(message)s",
)
torch.set_num_threads(max(1, int(smk.threads)))
settings = dict(smk.params.train)
settings["u_max"] = float(smk.params.u_max)
cfg = TrainConfig.from_mapping(settings)
logging.getLogger(__name__).info("model %s from %s with %s", smk.wildcards.model, smk.input.campaign, cfg)
out_dir = Path(smk.output.model).parent
try:
    train_and_save(pd.read_parquet(smk.input.campaign), cfg, out_dir)
except Exception:
    logging.getLogger(__name__).exception("training failed")
    raise
