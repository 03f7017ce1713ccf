"""Rule simulate: the closed-loop runs of one shard of a campaign."""

from towkite.artifacts import write_parquet_atomic
from towkite.campaign import simulate_shard
from towkite.scripting import rule_logger
from towkite.verify.backoff import read_backoff

log = rule_logger(snakemake)
inputs = snakemake.input
backoff = None
if "psat" in inputs.keys():
    backoff = read_backoff(inputs.psat)
    log.info("verified backoff eta = %s m from %s", backoff, inputs.psat)
# the rule's params hold every config value a shard depends on: the campaign's spec and the shared sections
campaign = snakemake.wildcards.campaign
settings = snakemake.params.settings
config = {**settings["shared"], "campaigns": {campaign: settings["spec"]}}
frame = simulate_shard(
    config, campaign, int(snakemake.wildcards.shard),
    inputs.weights if "weights" in inputs.keys() else None, backoff, inputs.elf if "elf" in inputs.keys() else None,
)
status = frame.loc[frame["ctrl"], "status"]
failed = int((~status.isin(["ok", "acceptable"])).sum())
log.info("%d rows, %d controller calls, %d failed solves (recorded with their fallback)", len(frame), len(status),
         failed)
write_parquet_atomic(frame, snakemake.output[0])
