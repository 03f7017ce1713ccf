"""Rule fit_psat: label the η-sweep, fit p_sat(η) (SVM, GP), choose the backoff η."""

from towkite.scripting import rule_logger
from towkite.sim.records import check_record
from towkite.verify.psat import fit_psat_from_files

rule_logger(snakemake)
check_record(snakemake.input.campaign, snakemake.params.campaign, snakemake.params.spec)
fit_psat_from_files(
    snakemake.input.campaign,
    snakemake.output.json,
    snakemake.output.png,
    dict(snakemake.params.settings),
    h_min=float(snakemake.params.h_min),
    t_e=float(snakemake.params.t_e),
    n_steps=int(snakemake.params.n_steps),
)
