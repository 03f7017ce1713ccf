"""Snakemake rule `firmware_timing`: instruction counts on target → timing.json; host round trip → results/bench."""

import logging

import numpy as np

from towkite.codegen import load_weights
from towkite.firmware_build import measure_timing, write_json
from towkite.hil import HilSession, ReferenceFeedback, minimal_closed_loop
from towkite.model import KiteModel, KiteParameters

sm = snakemake  # noqa: F821
logging.basicConfig(filename=sm.log[0], level=logging.INFO, format="%(asctime)s %(message)s")
fw, ekf, sim = sm.params.firmware, sm.params.ekf, sm.params.sim
model = KiteModel(KiteParameters(**sm.params.kite))
weights = load_weights(sm.input.weights)
steps = int(fw["timing_steps"])
x_true0 = np.array([0.6, 0.1, 0.3])
x_hat0 = np.array([0.6, 0.1, 0.3, ekf["E0_init"], ekf["v0_init"]])

# A measurement sequence of a host closed loop (float64 reference of EKF + network, controller every t_e).
ref = ReferenceFeedback(model, sim["t_e"], ekf["Q"], ekf["R"], ekf["P0"], x_hat0, weights)
run = minimal_closed_loop(ref, model, x_true0, steps, 1, noise_std=0.01, seed=int(sm.params.seed),
                          t_e=sim["t_e"], plant_substeps=sim["plant_substeps"])
timing = measure_timing(sm.input.elf, sm.input.elf_q, run["y"], x_hat0, control_every=1,
                        icount_shift=int(fw["icount_shift"]), clock_hz=float(fw["clock_mhz"]) * 1e6,
                        cpi=float(fw["cpi_assumed"]), period_ms=1e3 * sim["t_e"])
timing["paper"] = {"ekf_ms": 23.84, "nn_ms": 6.02, "slack_ms_at_50ms": 20.14}
timing["targets"] = {"ekf_ms": 1.5, "nn_ms": 1.0, "nnq_ms": 0.1}
write_json(timing, sm.output.timing)
logging.info("timing %s", timing)

# Host round trip per HIL step, in closed loop with the controller every step. QEMU's CPU time per step
# (all its threads, from /proc) and the load average are recorded beside it: on a busy machine the wall
# time is bounded by the CPU the emulator gets, not by the protocol.
import os


def _qemu_cpu_s(pid):
    try:
        f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


with HilSession(sm.input.elf, icount_shift=int(fw["icount_shift"])) as s:
    fb = s.feedback(x_hat0)
    cpu0 = _qemu_cpu_s(s.target.proc.pid)
    minimal_closed_loop(fb, model, x_true0, steps, 1, noise_std=0.01, seed=int(sm.params.seed),
                        t_e=sim["t_e"], plant_substeps=sim["plant_substeps"])
    cpu1 = _qemu_cpu_s(s.target.proc.pid)
rt = np.asarray(fb.round_trip_s) * 1e3
write_json({"round_trip_ms_median": float(np.median(rt)), "round_trip_ms_p95": float(np.percentile(rt, 95)),
            "round_trip_ms_min": float(np.min(rt)), "round_trip_ms_max": float(np.max(rt)), "steps": int(len(rt)),
            "target_ms_median": 1.0, "controller_every_step": True,
            "qemu_cpu_ms_per_step": float((cpu1 - cpu0) / len(rt) * 1e3),
            "load_average_1min": float(os.getloadavg()[0]), "cpu_count": int(os.cpu_count() or 0),
            "qemu_args": " ".join(s.target.command(0)[1:-2]).replace(":0,", ":PORT,"),
            "guest_rx_wait": "wfi (UART RX interrupt pending, masked by PRIMASK)"}, sm.output.bench)
