"""Snakemake script of rule ``table2``: campaign Parquets (+ network weights) → Table II csv and md."""

import logging
import os
from pathlib import Path

from towkite.metrics import table2_from_files, table2_markdown

smk = snakemake  # noqa: F821  (injected by Snakemake)

logging.basicConfig(filename=smk.log[0], filemode="w", level=logging.INFO,
                    format="%(asctime)s %(name)s %(levelname)s %(message)s")
table = table2_from_files(smk.params.entries, h_min=float(smk.params.h_min))
logging.getLogger(__name__).info("Table II rows:\n%s", table.to_string())


def replace_into(path: str, write) -> None:
    tmp = Path(path).with_name(f".{Path(path).name}.tmp-{os.getpid()}")
    write(tmp)
    os.replace(tmp, path)


replace_into(smk.output.csv, lambda tmp: table.to_csv(tmp, index=False))
replace_into(smk.output.md, lambda tmp: tmp.write_text(table2_markdown(table), encoding="utf-8"))
