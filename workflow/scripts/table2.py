"""Snakemake script of rule ``table2``: campaign Parquets (+ network weights) → Table II csv and md."""

import logging

from towkite.artifacts import write_text_atomic
from towkite.report.table2 import table2_from_files, table2_markdown

smk = snakemake  # noqa: F821  (injected by Snakemake)

logging.basicConfig(filename=smk.log[0], filemode="w", level=logging.INFO,
                    format="%(asctime)s %(name)s %(levelname)s %(message)s")
table = table2_from_files(smk.params.entries, h_min=float(smk.params.h_min))
logging.getLogger(__name__).info("Table II rows:\n%s", table.to_string())

# atomic: a failed write leaves neither a half-written file nor a temporary one behind
write_text_atomic(table.to_csv(index=False), smk.output.csv)
write_text_atomic(table2_markdown(table), smk.output.md)
