"""Snakemake script of rule ``figures``: campaign tables, psat.json, loss.png → results/figures/*.png."""

import logging

from towkite.report.document import make_figures

smk = snakemake  # noqa: F821  (injected by Snakemake)
logging.basicConfig(filename=smk.log[0], filemode="w", level=logging.INFO,
                    format="%(name)s %(levelname)s %(message)s")
make_figures(dict(smk.input.items()), dict(smk.output.items()), smk.config)
logging.getLogger(__name__).info("wrote %s", list(smk.output))
