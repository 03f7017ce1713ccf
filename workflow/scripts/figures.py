"""Snakemake script of rule ``figures``: Fig. 2 and Fig. 3 from the campaign tables, copies of psat.png and loss.png."""

from towkite.report.figures import make_figures
from towkite.scripting import rule_logger
from towkite.sim.records import check_records

smk = snakemake
log = rule_logger(smk)
params = smk.params
check_records(dict(smk.input.items()), params.tables)  # each table was made for its campaign
make_figures(dict(smk.input.items()), dict(smk.output.items()), params.copies, params.campaigns, int(params.run),
             float(params.h_min))
log.info("wrote %s", list(smk.output))
