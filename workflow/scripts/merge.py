"""Rule merge: shards -> one campaign table, ordered by run and time, within the failure budget.

The shards are contiguous blocks of runs, so their tables follow one another: the budgets and the order check read
only the columns they count, and the table is written a shard at a time (the file the joined table gives), never
copied whole; the memory grows with the shard size (docs/measurements.md).
"""

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from towkite.artifacts import read_table_checked, write_parquet_atomic, write_parquet_stream_atomic
from towkite.scripting import rule_logger
from towkite.sim.records import RECORD_KEY, check_failure_budget, check_label_budget, check_record

#: The columns the budgets and the order check read.
COUNTED = ("run", "t", "ctrl", "status", "label_status")

log = rule_logger(snakemake)
name, spec, budget = snakemake.wildcards.campaign, snakemake.params.spec, snakemake.params.failure_budget
records, parts = [], []
for path in snakemake.input:  # each shard flown for this campaign with this config's sections (its `depends`)
    records.append(check_record(path, name, spec, depends=snakemake.params.depends))
    present = [c for c in COUNTED if c in pq.read_schema(path).names]  # a labelled campaign's shards have labels
    parts.append((path, read_table_checked(path, rule="simulate", columns=present)))  # what the budgets count
shards = sorted(r["shard"] for r in records)
counts = sorted({r["shards"] for r in records})
if shards != list(range(len(records))) or counts != [spec["shards"]] or len(records) != spec["shards"]:
    raise ValueError(f"campaign {name!r}: the shards' records say shards {shards} of {counts}, the config says "
                     f"{spec['shards']} shards; rebuild them with "
                     f"`snakemake {snakemake.output[0]} --forcerun simulate`")
for key in ("eta_used", "network_sha256"):
    if len({str(r[key]) for r in records}) != 1:
        raise ValueError(f"campaign {name!r}: the shards disagree on {key} ({sorted({str(r[key]) for r in records})}); "
                         f"rebuild them with `snakemake {snakemake.output[0]} --forcerun simulate`")
parts.sort(key=lambda part: part[1]["run"][0].as_py() if len(part[1]) else -1)  # shards in the order of their runs
counted = pa.concat_tables([table for _, table in parts])
run, t = counted["run"].to_numpy(), counted["t"].to_numpy()
ordered = bool(np.all((np.diff(run) > 0) | ((np.diff(run) == 0) & (np.diff(t) >= 0))))  # by run, then time
rows = counted.to_pandas()
del counted
counts = check_failure_budget(rows, name, float(budget["max_rate"]), int(budget["max_count"]))
log.info("%d shards, %d runs, %d rows; %d of %d controller calls failed (%.3f %%)", len(records),
         rows["run"].nunique(), len(rows), counts["failed"], counts["calls"], 100 * counts["rate"])
record = {k: v for k, v in records[0].items() if k not in ("shard", "shards")}
record["failures"] = counts
if "label_status" in rows.columns:  # a labelled campaign: its NMPC labels fail within the same budget
    labels = check_label_budget(rows, name, float(budget["max_rate"]), int(budget["max_count"]),
                                float(budget["lost_run_window_s"]))
    lost = labels["lost"]
    log.info("%d of %d label solves failed; %d runs were lost (the kite left the NMPC's state box): %d of their %d "
             "labels from %g s before the loss on failed, outside the budget; failed labels are left out of training",
             labels["failed"], labels["calls"], lost["runs"], lost["failed"], lost["calls"], lost["window_s"])
    record["label_failures"] = labels
del rows
paths = [path for path, _ in parts]
if ordered:  # the shards one at a time: the memory of a shard, not of the campaign (the same file)
    write_parquet_stream_atomic((read_table_checked(path, rule="simulate") for path in paths), snakemake.output[0],
                                metadata={RECORD_KEY: record})
else:
    merged = pa.concat_tables([read_table_checked(path, rule="simulate") for path in paths], promote_options="default")
    merged = merged.take(pc.sort_indices(merged, sort_keys=[("run", "ascending"), ("t", "ascending")]))
    write_parquet_atomic(merged, snakemake.output[0], metadata={RECORD_KEY: record})
