"""Rule equality_proof: a native campaign's first runs flown again by its firmware images under QEMU give its rows
(towkite.verify.equality), its table checked against its campaign's config entry first."""

from towkite.artifacts import read_parquet_checked, write_json_atomic
from towkite.pinning import require_pinned
from towkite.scripting import rule_logger
from towkite.sim.records import check_record
from towkite.verify.backoff import read_backoff
from towkite.verify.equality import prove_equality

require_pinned("rule equality_proof")  # the same bits on every processor (towkite.pinning)
smk = snakemake
log = rule_logger(smk)
campaign = smk.wildcards.campaign
settings = smk.params.settings
backoff = read_backoff(smk.input.psat) if "psat" in smk.input.keys() else None
check_record(smk.input.table, campaign, settings["spec"], eta_used=backoff, depends=smk.params.depends)
config = {**settings["shared"], "firmware": dict(smk.params.hil), "campaigns": {campaign: settings["spec"]}}
counts = dict(smk.params.counts)
table = read_parquet_checked(smk.input.table, filters=[("run", "<", max([1, *counts.values()]))])  # the runs it flies
result = prove_equality(config, campaign, table, {"semihost": smk.input.semihost, "uart": smk.input.uart},
                        counts, backoff)
log.info("%s: the native rows equal the images' under QEMU: %s runs (%s rows)", campaign, result["runs"],
         result["rows"])
write_json_atomic(result, smk.output[0])
