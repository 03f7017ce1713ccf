"""Snakemake script of rule ``animation``: one run of the figure campaigns as kite.gif (towkite.report.animation)."""

import time

import pandas as pd

from towkite.report.animation import kite_animation
from towkite.report.figures import TRAJECTORY_COLUMNS, select_run
from towkite.scripting import rule_logger
from towkite.sim.records import check_records

smk = snakemake
log = rule_logger(smk)
params = smk.params
check_records(dict(smk.input.items()), params.tables)  # each table was made for its campaign
run = int(params.run)
rn = select_run(pd.read_parquet(smk.input.camp_rnmpc, columns=TRAJECTORY_COLUMNS), run, params.campaigns["rnmpc"])
nn = select_run(pd.read_parquet(smk.input.camp_nn, columns=TRAJECTORY_COLUMNS), run, params.campaigns["nn"])
t0 = time.perf_counter()
gif = kite_animation(rn, nn, smk.output.gif, h_min=float(params.h_min), title=f"run {run}")
log.info("wrote %s (%d B) in %.1f s", gif, gif.stat().st_size, time.perf_counter() - t0)
