"""Rule guarantee: Clopper–Pearson lower bound on P(γ_h = +1) per listed campaign, runs-needed table."""

import logging

from towkite.verify.guarantee import guarantee_from_files

snakemake = globals()["snakemake"]  # provided by Snakemake's script directive
logging.basicConfig(filename=snakemake.log[0], filemode="w", level=logging.INFO,
                    format="%(asctime)s %(name)s %(levelname)s %(message)s")
try:
    names = list(snakemake.params.names)
    paths = list(snakemake.input.campaigns)
    if len(names) != len(paths):
        raise ValueError(f"{len(names)} campaign names but {len(paths)} input tables")
    guarantee_from_files(
        dict(zip(names, paths)),
        snakemake.output.json,
        h_min=float(snakemake.params.h_min),
        confidence=float(snakemake.params.confidence),
        pairs=list(snakemake.params.pairs),
        t_e=float(snakemake.params.t_e),
        expected_runs=dict(snakemake.params.expected_runs),
        expected_steps=dict(snakemake.params.expected_steps),
    )
except Exception:
    logging.exception("guarantee failed")
    raise
