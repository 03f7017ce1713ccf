"""Snakemake script of rule ``pipeline_bench``: benchmark TSVs → pipeline.json."""

import json

from towkite.artifacts import write_text_atomic
from towkite.integrity import seal_json
from towkite.report.pipeline_bench import discover, summarize
from towkite.scripting import rule_logger

smk = snakemake
log = rule_logger(smk)
params = smk.params
paths = discover(params.root, params.stages)
summary = summarize(paths, smk.threads, params.root, params.stages, params.campaign_rule)
log.info("%d benchmark files; wall %.1f s", len(paths), summary["wall_s"])
# with its checksum (towkite.integrity), which the report verifies
write_text_atomic(json.dumps(seal_json(summary), indent=2, sort_keys=True) + "\n", smk.output.json)
