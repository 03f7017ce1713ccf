"""Snakemake script of rule ``report``: the artifacts → results/report/report.typ → report.pdf (typst)."""

import logging
import os

from towkite.provenance import collect
from towkite.report.document import make_report

smk = snakemake  # noqa: F821  (injected by Snakemake)
logging.basicConfig(filename=smk.log[0], filemode="w", level=logging.INFO,
                    format="%(name)s %(levelname)s %(message)s")
root = os.getcwd()
prov = collect(smk.config, repo_dir=root)
make_report(dict(smk.input.items()), smk.config, smk.output.pdf, smk.output.typ, prov, root=root)
logging.getLogger(__name__).info("inputs: %s", dict(smk.input.items()))
