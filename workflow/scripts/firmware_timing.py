"""Snakemake rule `firmware_timing`: instruction counts on target → timing.json; host round trip → results/bench."""

import logging
import os

import numpy as np

from towkite.artifacts import write_json_atomic
from towkite.sim.closed_loop import HostFeedback, LoopTiming, initial_estimate, simulate_run
from towkite.sim.draws import DrawBoxes, draw_run
from towkite.sim.ekf import KiteEKF
from towkite.embedded.firmware import TIMING_MEASURED_KEYS, TIMING_TARGETS_MS, measure_timing, meets_targets
from towkite.embedded.hil import HilSession
from towkite.model import KiteModel, KiteParameters
from towkite.policy.controller import NetworkController

sm = snakemake  # noqa: F821
logging.basicConfig(filename=sm.log[0], level=logging.INFO, format="%(asctime)s %(message)s")
fw, ekf, sim = sm.params.firmware, sm.params.ekf, sm.params.sim
model = KiteModel(KiteParameters(**sm.params.kite))
steps = int(fw["timing_steps"])
clock_hz, cpi = float(fw["clock_mhz"]) * 1e6, float(fw["cpi_assumed"])
# One run of a draw set of its own (controller every step: t_c = t_e), as the campaigns draw theirs.
draw = draw_run(int(sm.params.seed), "firmware_timing", 0, DrawBoxes.from_config(sm.params.draws))
x_hat0 = initial_estimate(draw, ekf["P0"], ekf["E0_init"], ekf["v0_init"])
loop = LoopTiming(t_e=float(sim["t_e"]), n_steps=steps, control_every=1)
meta = {"campaign": "firmware_timing", "eta": 0.0, "controller": "nn"}
noise_std = 0.01

# The measurement sequence of a host closed loop (float64 EKF + network, the campaigns' HostFeedback).
host = HostFeedback(KiteEKF(model, sim["t_e"], ekf["Q"], ekf["R"], ekf["P0"], x_hat0),
                    NetworkController(sm.input.weights))
run = simulate_run(model, draw, host, loop, noise_std, int(sim["plant_substeps"]), meta)
timing = measure_timing(sm.input.elf, sm.input.elf_q, run[["y_theta", "y_phi"]].to_numpy(dtype=float), x_hat0,
                        control_every=1, icount_shift=int(fw["icount_shift"]), clock_hz=clock_hz, cpi=cpi)
timing["paper"] = {"ekf_ms": 23.84, "nn_ms": 6.02, "slack_ms_at_50ms": 20.14}
timing["targets"] = dict(TIMING_TARGETS_MS)
# A missed target is recorded and logged as a warning; it does not fail the pipeline.
timing["meets_targets"] = meets_targets(timing, TIMING_TARGETS_MS, sm.output.timing, keys=TIMING_MEASURED_KEYS)
write_json_atomic(timing, sm.output.timing)
logging.info("timing %s", timing)


# Host round trip per HIL step, in closed loop with the controller every step. QEMU's CPU time per step
# (all its threads, from /proc) and the load average are recorded beside it: on a busy machine the wall
# time is bounded by the CPU the emulator gets, not by the protocol.
def _qemu_cpu_s(pid):
    try:
        f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


with HilSession(sm.input.elf, icount_shift=int(fw["icount_shift"]), timeout_s=float(fw["timeout_s"]),
                clock_hz=clock_hz, cpi=cpi) as s:
    fb = s.feedback(x_hat0)
    cpu0 = _qemu_cpu_s(s.target.proc.pid)
    simulate_run(model, draw, fb, loop, noise_std, int(sim["plant_substeps"]), meta)
    cpu1 = _qemu_cpu_s(s.target.proc.pid)
rt = np.asarray(fb.round_trip_s) * 1e3
bench = {"round_trip_ms_median": float(np.median(rt)), "round_trip_ms_p95": float(np.percentile(rt, 95)),
         "round_trip_ms_min": float(np.min(rt)), "round_trip_ms_max": float(np.max(rt)), "steps": int(len(rt)),
         "target_ms_median": 1.0, "controller_every_step": True,
         "qemu_cpu_ms_per_step": float((cpu1 - cpu0) / len(rt) * 1e3),
         "load_average_1min": float(os.getloadavg()[0]), "cpu_count": int(os.cpu_count() or 0),
         "qemu_args": " ".join(s.target.command(0)[1:-2]).replace(":0,", ":PORT,"),
         "guest_rx_wait": "wfi (UART RX interrupt pending, masked by PRIMASK)"}
bench["meets_targets"] = meets_targets(bench, {"round_trip_ms_median": 1.0}, sm.output.bench)
write_json_atomic(bench, sm.output.bench)
