"""Snakemake script of rule ``report``: the artifacts → report.json, the template as report.typ → report.pdf."""

import json
import os

from towkite.pinning import dispatch_facts
from towkite.report.data import ReportContext
from towkite.report.document import make_report, report_provenance
from towkite.scripting import rule_logger
from towkite.sim.records import check_records

smk = snakemake
log = rule_logger(smk)
params = smk.params
check_records(dict(smk.input.items()), params.tables)  # each table was made for its campaign
inputs = dict(smk.input.items())
# one JSON object per line, so that the job can be replayed from its log
for name, value in (("inputs", inputs), ("settings", params.settings), ("context", params.context),
                    ("producers", params.producers)):
    log.info("%s: %s", name, json.dumps(value))
dispatch = dispatch_facts()  # the processor paths this job runs, which the provenance states
log.info("dispatch: %s", json.dumps(dispatch))
root = os.getcwd()
provenance = report_provenance(params.config_sha256, root, inputs, dispatch)
make_report(inputs, params.settings, ReportContext(**params.context), provenance,
            {"json": smk.output.json, "typ": smk.output.typ, "pdf": smk.output.pdf}, root, params.producers)
log.info("wrote %s", list(smk.output))
