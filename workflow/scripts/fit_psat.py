"""Rule fit_psat: label the η-sweep, fit p_sat(η) (SVM, GP), choose the backoff η."""

import logging

from towkite.verify.psat import fit_psat_from_files

snakemake = globals()["snakemake"]  # provided by Snakemake's script directive
logging.basicConfig(filename=snakemake.log[0], filemode="w", level=logging.INFO,
                    format="%(asctime)s %(name)s %(levelname)s %(message)s")
try:
    fit_psat_from_files(
        snakemake.input.campaign,
        snakemake.output.json,
        snakemake.output.png,
        dict(snakemake.params.settings),
        h_min=float(snakemake.params.h_min),
        t_e=float(snakemake.params.t_e),
        n_steps=snakemake.params.n_steps,
    )
except Exception:
    logging.exception("fit_psat failed")
    raise
