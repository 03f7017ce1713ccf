"""Rule simulate: the closed-loop runs of one shard of a campaign, with the record of what it flew."""

import os

from towkite.artifacts import read_parquet_checked, write_parquet_atomic
from towkite.campaign import SELECTION_COLUMNS, CampaignSpec, simulate_shard, worst_runs
from towkite.integrity import check_sums
from towkite.pinning import require_pinned
from towkite.scripting import rule_logger
from towkite.sim.dependencies import campaign_dependencies
from towkite.sim.records import RECORD_KEY, campaign_record, check_record, failure_counts, file_sha256
from towkite.verify.backoff import read_backoff

require_pinned("rule simulate")  # the same bits on every processor (towkite.pinning)
log = rule_logger(snakemake)
inputs = snakemake.input
campaign, shard = snakemake.wildcards.campaign, int(snakemake.wildcards.shard)
# the rule's params hold every config value a shard depends on: the campaign's spec and the shared sections
settings = snakemake.params.settings
config = {**settings["shared"], "campaigns": {campaign: settings["spec"]}}
backoff = read_backoff(inputs.psat) if "psat" in inputs.keys() else None
if backoff is not None:
    log.info("verified backoff eta = %s m from %s", backoff, inputs.psat)
weights = inputs.weights if "weights" in inputs.keys() else None
if weights:  # the network's bytes against the SHA256SUMS rule train wrote beside them (towkite.integrity)
    check_sums(weights, f"retrain it: snakemake --cores 1 --force {weights}", required=True)
elf = inputs.elf if "elf" in inputs.keys() else None
spec = CampaignSpec.from_config(campaign, settings["spec"])
runs = None
if spec.select is not None:  # re-fly the runs of another campaign that came closest to the limit
    check_record(inputs.select_from, spec.select, settings["select"]["spec"], depends=settings["select"]["depends"])
    table = read_parquet_checked(inputs.select_from, columns=SELECTION_COLUMNS)  # 3 of ~30 columns: 0.1 s, not 10 s
    runs = worst_runs(table, spec.runs, float(config["kite"]["h_min"]))
    log.info("the %d runs of %s with the largest dips: %s", spec.runs, spec.select, runs)
native = None
if spec.source == "native":  # the firmware's C and the network's generated C, compiled in the job
    native = (settings["firmware_dir"], os.path.dirname(inputs.gen[0]))
frame = simulate_shard(config, campaign, shard, None if native else weights, backoff, elf, runs, native)

network = weights or elf
# what the shard was flown with, hashed per section (the config's sections and the simulator's version)
depends = campaign_dependencies(settings["spec"], settings["shared"], int(settings["simulator"]))
record = campaign_record(campaign, settings["spec"], spec.eta_flown(backoff), file_sha256(network) if network else None,
                         depends)
record.update(shard=shard, shards=spec.shards)
if runs is not None:
    record["selected_runs"] = runs
counts = failure_counts(frame)
log.info("%d rows, %d controller calls, %d failed (recorded with their fallback)", len(frame), counts["calls"],
         counts["failed"])
write_parquet_atomic(frame, snakemake.output[0], metadata={RECORD_KEY: record})
