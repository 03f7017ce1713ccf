"""Rule guarantee: Clopper–Pearson lower bound on P(γ_h = +1) per listed campaign, runs-needed table."""

from towkite.scripting import rule_logger
from towkite.sim.records import check_record
from towkite.verify.guarantee import guarantee_from_files

rule_logger(snakemake)
names, paths = list(snakemake.params.names), list(snakemake.input.campaigns)
if len(names) != len(paths):
    raise ValueError(f"{len(names)} campaign names but {len(paths)} input tables")
for name, path in zip(names, paths):
    check_record(path, name, snakemake.params.specs[name])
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
