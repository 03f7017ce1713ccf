"""Rule merge: shards -> one campaign table, ordered by run and time."""

import pandas as pd

from towkite.artifacts import read_parquet_checked, write_parquet_atomic
from towkite.scripting import rule_logger

log = rule_logger(snakemake)
frames = [read_parquet_checked(path, rule="simulate") for path in snakemake.input]
merged = pd.concat(frames, ignore_index=True).sort_values(["run", "t"], kind="stable").reset_index(drop=True)
log.info("%d shards, %d runs, %d rows", len(frames), merged["run"].nunique(), len(merged))
write_parquet_atomic(merged, snakemake.output[0])
