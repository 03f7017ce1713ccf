"""Snakemake script of rule `simulate`: one shard of a campaign."""

import logging

from towkite.artifacts import write_parquet_atomic
from towkite.campaign import simulate_shard

logging.basicConfig(filename=snakemake.log[0], level=logging.INFO, format="%(asctime)s %(message)s")
backoff = None
if "psat" in snakemake.input.keys():
    from towkite.verify.psat import read_backoff

    backoff = read_backoff(snakemake.input.psat)
    logging.info("verified backoff eta = %s m from %s", backoff, snakemake.input.psat)
weights = snakemake.input.weights if "weights" in snakemake.input.keys() else None
elf = snakemake.input.elf if "elf" in snakemake.input.keys() else None
frame = simulate_shard(
    snakemake.config, snakemake.wildcards.campaign, int(snakemake.wildcards.shard), weights, backoff, elf
)
status = frame.loc[frame["ctrl"], "status"]
failed = int((~status.isin(["ok", "acceptable"])).sum())
logging.info("%d rows, %d controller calls, %d failed solves (recorded with their fallback)", len(frame), len(status), failed)
write_parquet_atomic(frame, snakemake.output[0])
