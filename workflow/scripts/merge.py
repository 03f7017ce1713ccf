"""Snakemake script of rule `merge`: shards -> one campaign table."""

import logging

import pandas as pd

from towkite.artifacts import read_parquet_checked, write_parquet_atomic

logging.basicConfig(filename=snakemake.log[0], level=logging.INFO, format="%(asctime)s %(message)s")
frames = [read_parquet_checked(path, rule="simulate") for path in snakemake.input]
merged = pd.concat(frames, ignore_index=True).sort_values(["run", "t"], kind="stable").reset_index(drop=True)
logging.info("%d shards, %d runs, %d rows", len(frames), merged["run"].nunique(), len(merged))
write_parquet_atomic(merged, snakemake.output[0])
