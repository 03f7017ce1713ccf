"""Snakemake rule `firmware_summary`: the primary model's size.json and timing.json, checked and published as they
are (towkite.embedded.summary.publish_firmware_summary)."""

from towkite.embedded.summary import publish_firmware_summary
from towkite.scripting import rule_logger

sm = snakemake
log = rule_logger(sm)
publish_firmware_summary(size_json=sm.input.size_json, timing_json=sm.input.timing, size_out=sm.output.size_json,
                         timing_out=sm.output.timing)
for src, dst in ((sm.input.size_json, sm.output.size_json), (sm.input.timing, sm.output.timing)):
    log.info("checked %s and copied it to %s", src, dst)
