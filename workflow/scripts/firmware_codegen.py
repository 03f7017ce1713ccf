"""Snakemake rule `codegen`: weights.json + the one CasADi model → generated C under results/firmware/<model>/gen."""

import logging
from pathlib import Path

from towkite.embedded.codegen import generate
from towkite.model import KiteModel, KiteParameters

sm = snakemake  # noqa: F821
logging.basicConfig(filename=sm.log[0], level=logging.INFO, format="%(asctime)s %(message)s")
ekf = sm.params.ekf
out_dir = Path(sm.output[0]).parent
files = generate(sm.input.weights, out_dir, KiteModel(KiteParameters(**sm.params.kite)), float(sm.params.t_e),
                 ekf["Q"], ekf["R"], ekf["P0"])
logging.info("generated %s", [str(f) for f in files])
