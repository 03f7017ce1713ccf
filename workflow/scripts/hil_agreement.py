"""Snakemake rule `hil_agreement`: numerics (open-loop replay of host runs on the firmware) and closed-loop
Table II thrust of every HIL campaign against its host twin → results/hil/agreement.json."""

import logging

import numpy as np
import pandas as pd

from towkite.artifacts import write_json_atomic
from towkite.sim.closed_loop import initial_estimate
from towkite.sim.draws import DrawBoxes, draw_run
from towkite.embedded.firmware import meets_targets
from towkite.embedded.hil import (X_HAT_COLUMNS, X_HAT_UNITS, HilSession, closed_loop_comparison, replay_run,
                         run_rows)

sm = snakemake  # noqa: F821
logging.basicConfig(filename=sm.log[0], level=logging.INFO, format="%(asctime)s %(message)s")
# Everything the script uses comes in as rule params (never sm.config), so a change of any reruns it.
ag = sm.params.agreement
ekf = sm.params.ekf
pairs = sm.params.pairs
spec = sm.params.replay_campaign
icount_shift, timeout_s = int(sm.params.icount_shift), float(sm.params.timeout_s)
h_min = float(sm.params.kite["h_min"])
result = {"targets": {"replay_max_abs_du": 1e-3, "replay_max_abs_dx": 1e-4, "closed_loop_thrust_rel_diff": 5e-3}}

# 1. Replay: the firmware fed the host run's own measurements open loop, step for step.
host = pd.read_parquet(sm.input.replay)
boxes = DrawBoxes.from_config(sm.params.draws)
replays, replays_q = [], []
with HilSession(sm.input.elf, icount_shift=icount_shift, timeout_s=timeout_s) as s, \
        HilSession(sm.input.elf_q, icount_shift=icount_shift, timeout_s=timeout_s) as sq:
    for run in ag["runs"]:
        rows = run_rows(host, int(run))
        draw = draw_run(int(sm.params.seed), spec["draw_set"], int(run), boxes)
        if int(rows["seed"].iloc[0]) != draw.seed:
            raise ValueError(f"run {run} of {ag['campaign']}: recorded seed {rows['seed'].iloc[0]} is not the "
                             f"draw's {draw.seed}; the table was made with another config")
        x0_hat = initial_estimate(draw, ekf["P0"], ekf["E0_init"], ekf["v0_init"])
        r = replay_run(s, rows, x0_hat)
        r["run"] = int(run)
        replays.append(r)
        rq = replay_run(sq, rows, x0_hat)
        rq["run"] = int(run)
        replays_q.append(rq)
        logging.info("replay run %d: float %s; q15 %s", run, r, rq)
result["replay_campaign"] = ag["campaign"]
result["replay_model"] = spec["model"]
result["replay_runs"] = [int(r) for r in ag["runs"]]
result["replay_steps"] = int(sum(r["steps"] for r in replays))
result["replay_max_abs_du"] = max(r["max_abs_du"] for r in replays)
result["replay_max_abs_dx"] = max(r["max_abs_dx"] for r in replays)
result["replay_max_abs_dx_angles"] = max(r["max_abs_dx_angles"] for r in replays)
result["replay_max_abs_dx_per_state"] = {c: max(r["max_abs_dx_per_state"][c] for r in replays) for c in X_HAT_COLUMNS}
result["replay_dx_note"] = ("absolute differences of x_hat = [" + ", ".join(
    f"{c} [{u}]" for c, u in zip(X_HAT_COLUMNS, X_HAT_UNITS)) + "], firmware float32 vs host float64, "
    "max over all components and all steps; replay_max_abs_dx_angles over theta_hat, phi_hat, psi_hat only")
result["replay_runs_detail"] = replays
result["replay_q_max_abs_du"] = max(r["max_abs_du"] for r in replays_q)
result["replay_q_max_abs_dx"] = max(r["max_abs_dx"] for r in replays_q)
result["replay_q_note"] = "the Q15 network firmware replayed on the same runs, against the float64 host network"

# 2. Closed loop: Table II thrust and violations of every HIL campaign against its host twin.
closed = []
tables = set(sm.input.tables)
for pair in pairs:
    paths = [f"results/campaigns/{pair[k]}.parquet" for k in ("hil", "host")]
    assert all(p in tables for p in paths), (paths, sorted(tables))
    c = closed_loop_comparison(pd.read_parquet(paths[0]), pd.read_parquet(paths[1]), h_min)
    closed.append({**pair, **c})
    logging.info("closed loop %s", closed[-1])
result["closed_loop_pairs"] = closed
if closed:
    worst = max(closed, key=lambda c: c["thrust_rel_diff"])
    result["closed_loop_thrust_rel_diff"] = worst["thrust_rel_diff"]
    result["closed_loop_thrust_rel_diff_pair"] = f"{worst['hil']} vs {worst['host']}"
    for ctrl in sorted({c["controller"] for c in closed}):
        result[f"closed_loop_thrust_rel_diff_{ctrl}"] = max(c["thrust_rel_diff"] for c in closed
                                                            if c["controller"] == ctrl)
    result["closed_loop_violation_max_hil_m"] = max(c["violation_max_hil_m"] for c in closed)
    result["closed_loop_violation_max_host_m"] = max(c["violation_max_host_m"] for c in closed)
# A missed target is recorded and logged as a warning; it does not fail the pipeline.
result["meets_targets"] = meets_targets(result, result["targets"], sm.output[0])
write_json_atomic(result, sm.output[0])
