"""Snakemake script of rule ``table2``: campaign Parquets (+ network weights) → Table II csv and md."""

from towkite.artifacts import write_text_atomic
from towkite.report.table2 import table2_from_files, table2_markdown
from towkite.scripting import rule_logger
from towkite.verify.backoff import read_backoff

smk = snakemake
log = rule_logger(smk)
psat = list(smk.input.psat)  # psat.json when a test campaign flies the backoff, else nothing
backoff = read_backoff(psat[0]) if psat else None
table = table2_from_files(smk.params.entries, h_min=float(smk.params.h_min), backoff=backoff)
log.info("Table II rows:\n%s", table.to_string())

# atomic: a failed write leaves neither a half-written file nor a temporary one behind
write_text_atomic(table.to_csv(index=False), smk.output.csv)
write_text_atomic(table2_markdown(table), smk.output.md)
