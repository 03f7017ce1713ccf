"""Snakemake script of rule ``codegen``: weights.json + the one CasADi model → the firmware's generated C."""

from pathlib import Path

from towkite.embedded.codegen import generate
from towkite.model import KiteModel, KiteParameters
from towkite.scripting import rule_logger

smk = snakemake  # noqa: F821  (injected by Snakemake)
log = rule_logger(smk)
ekf = smk.params.ekf
files = generate(smk.input.weights, Path(smk.output[0]).parent, KiteModel(KiteParameters(**smk.params.kite)),
                 float(smk.params.t_e), ekf["Q"], ekf["R"], ekf["P0"])
log.info("generated %s", [str(f) for f in files])
