"""Snakemake script of rule ``pipeline_bench``: benchmark TSVs → results/bench/pipeline.json."""

import json
import logging

from towkite.artifacts import write_text_atomic
from towkite.report.pipeline_bench import discover, summarize

smk = snakemake  # noqa: F821  (injected by Snakemake)
logging.basicConfig(filename=smk.log[0], filemode="w", level=logging.INFO,
                    format="%(name)s %(levelname)s %(message)s")
paths = discover(smk.params.root, exclude_stages=smk.params.exclude)
summary = summarize(paths, smk.threads, root=smk.params.root)
logging.getLogger(__name__).info("%d benchmark files; wall %.1f s", len(paths), summary["wall_s"])
write_text_atomic(json.dumps(summary, indent=2, sort_keys=True) + "\n", smk.output.json)
