"""Snakemake script of rule ``deploy``: the deployment bundle (towkite.embedded.bundle.make_bundle)."""

from towkite.embedded.bundle import make_bundle
from towkite.integrity import check_sums
from towkite.scripting import rule_logger

smk = snakemake
log = rule_logger(smk)
check_sums(smk.input.weights, f"retrain it: snakemake --cores 1 --force {smk.input.weights}", required=True)
tarball = make_bundle(
    out_dir=smk.output[0], model=smk.params.model, weights=smk.input.weights, sources=list(smk.input.sources),
    generated=list(smk.input.generated), makefile=smk.input.makefile, example=smk.input.example,
    guarantee=smk.input.guarantee, size_json=smk.input.size_json, timing_json=smk.input.timing,
    images=dict(smk.params.images), t_e=float(smk.params.t_e), ekf=smk.params.ekf, draws=smk.params.draws,
    h_min=float(smk.params.h_min))
log.info("wrote %s", tarball)
