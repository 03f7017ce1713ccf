"""Rule fit_psat: label the η-sweep, fit p_sat(η) (SVM, GP), choose the backoff η."""

from towkite.pinning import require_pinned
from towkite.scripting import rule_logger
from towkite.sim.records import check_record
from towkite.verify.psat import fit_psat_from_files

require_pinned("rule fit_psat")  # the same bits on every processor (towkite.pinning)
rule_logger(snakemake)
depends = snakemake.params.depends  # campaign -> the section hashes its table must record
check_record(snakemake.input.campaign, snakemake.params.campaign, snakemake.params.spec,
             depends=depends[snakemake.params.campaign])
dip_names = list(snakemake.params.dip_campaigns)
for name, path in zip(dip_names, snakemake.input.dips, strict=True):
    check_record(path, name, snakemake.params.dip_specs[name], depends=depends[name])
fit_psat_from_files(
    snakemake.input.campaign,
    snakemake.output.json,
    snakemake.output.png,
    dict(snakemake.params.settings),
    h_min=float(snakemake.params.h_min),
    t_e=float(snakemake.params.t_e),
    n_steps=int(snakemake.params.n_steps),
    dip_tables={name: (path, int(snakemake.params.dip_steps[name]))
                for name, path in zip(dip_names, snakemake.input.dips, strict=True)},
)
