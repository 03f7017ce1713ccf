"""Benchmark of the network controller in the closed loop → a JSON file (``make bench`` writes it under results).

Measures, in one run and on the same network: the per-step evaluation time of the numpy
:class:`~towkite.policy.controller.NetworkController` and of the torch forward pass, and the wall time of one
70 s closed-loop run (plant + EKF + network) with each; then the same ``--bank-runs`` runs of 70 s flown one at a
time and in lockstep (:mod:`towkite.sim.lockstep`, as the host network campaigns fly), their time per run and step
and whether their rows agree (every column but ``solve_s``, bit for bit). Usage::

    python -m towkite.tools.bench_nn --config config/config.yaml --out nn.json --model <a trained model.pt>
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from towkite.artifacts import write_json_atomic
from towkite.campaign import kite_model
from towkite.config_yaml import load_config_file
from towkite.policy.controller import NetworkController
from towkite.policy.training import MLP, export_weights, load_model
from towkite.sim.closed_loop import HostFeedback, LoopTiming, initial_estimate, simulate_run
from towkite.sim.control import ControlOutcome, SolveStatus
from towkite.sim.draws import DrawBoxes, draw_run
from towkite.sim.ekf import KiteEKF
from towkite.sim.lockstep import BANK_RUNS, simulate_runs_lockstep


class TorchController:
    """The same network evaluated by torch per call (the reference the numpy path is measured against)."""

    def __init__(self, model: MLP, numpy_twin: NetworkController) -> None:
        self.model = model
        self._features_of = numpy_twin.features_of
        self.u_max = model.u_max

    @torch.no_grad()
    def control(self, x_hat: np.ndarray, u_prev: float) -> ControlOutcome:
        start = time.perf_counter()
        z = torch.as_tensor(self._features_of(x_hat, u_prev)[None, :])
        u = float(torch.clamp(self.model(z), -self.u_max, self.u_max)[0])
        return ControlOutcome(u, SolveStatus.OK, time.perf_counter() - start)


def _per_call_seconds(controller, inputs: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
    out = np.empty(len(inputs))
    for i, (x, up) in enumerate(zip(inputs, u_prev)):
        start = time.perf_counter()
        controller.control(x, up)
        out[i] = time.perf_counter() - start
    return out


def _run_seconds(config: dict, controller, duration: float, t_c: float, repeats: int) -> float:
    model = kite_model(config)
    boxes = DrawBoxes.from_config(config["draws"])
    ekf_cfg = config["ekf"]
    timing = LoopTiming.from_seconds(config["sim"]["t_e"], duration, t_c)
    times = []
    for run in range(repeats):
        draw = draw_run(config["seed"], "bench", run, boxes)
        ekf = KiteEKF(model, timing.t_e, ekf_cfg["Q"], ekf_cfg["R"], ekf_cfg["P0"],
                      initial_estimate(draw, ekf_cfg["P0"], ekf_cfg["E0_init"], ekf_cfg["v0_init"]))
        start = time.perf_counter()
        simulate_run(model, draw, HostFeedback(ekf, controller), timing, 0.01, config["sim"]["plant_substeps"],
                     {"campaign": "bench", "eta": 0.0, "controller": "nn"})
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _lockstep_against_one_at_a_time(config: dict, controller: NetworkController, runs: int, duration: float,
                                    t_c: float) -> dict:
    """Wall time per run and step of ``runs`` runs flown one at a time and in lockstep, and whether they agree."""
    model = kite_model(config)
    boxes = DrawBoxes.from_config(config["draws"])
    ekf_cfg = config["ekf"]
    timing = LoopTiming.from_seconds(config["sim"]["t_e"], duration, t_c)
    draws = [draw_run(config["seed"], "bench", run, boxes) for run in range(runs)]
    x0_hats = np.stack([initial_estimate(d, ekf_cfg["P0"], ekf_cfg["E0_init"], ekf_cfg["v0_init"]) for d in draws])
    meta = {"campaign": "bench", "eta": 0.0, "controller": "nn"}
    substeps = config["sim"]["plant_substeps"]
    simulate_runs_lockstep(model, draws[:1], x0_hats[:1], controller, ekf_cfg, timing, 0.01, substeps, [meta])
    start = time.perf_counter()  # after a first call, so that the compiled plant and EKF are loaded
    bank = simulate_runs_lockstep(model, draws, x0_hats, controller, ekf_cfg, timing, 0.01, substeps, [meta] * runs)
    lockstep_s = time.perf_counter() - start
    start = time.perf_counter()
    single = [simulate_run(model, d, HostFeedback(KiteEKF(model, timing.t_e, ekf_cfg["Q"], ekf_cfg["R"],
                                                          ekf_cfg["P0"], x0), controller),
                           timing, 0.01, substeps, meta) for d, x0 in zip(draws, x0_hats)]
    single_s = time.perf_counter() - start
    same = all(a.drop(columns="solve_s").equals(b.drop(columns="solve_s")) for a, b in zip(single, bank))
    steps = runs * timing.n_steps
    return {
        "runs": runs, "duration_s": duration, "t_c_s": t_c, "bank_runs": BANK_RUNS,
        "lockstep_wall_s": lockstep_s, "one_at_a_time_wall_s": single_s,
        "lockstep_per_run_step_s": lockstep_s / steps, "one_at_a_time_per_run_step_s": single_s / steps,
        "speedup": single_s / lockstep_s, "rows_identical_but_solve_s": bool(same),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="the pipeline config (e.g. config/config.yaml)")
    parser.add_argument("--model", default=None, help="a trained model.pt; default: an untrained 6 x 10 network")
    parser.add_argument("--out", required=True, help="the JSON file written")
    parser.add_argument("--calls", type=int, default=5000)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--bank-runs", type=int, default=256, help="runs of the lockstep comparison (0: skip)")
    args = parser.parse_args(argv)
    config = load_config_file(args.config)
    torch.set_num_threads(1)
    if args.model:
        net, source = load_model(args.model), args.model
    else:
        torch.manual_seed(0)
        net = MLP(4, config["train"]["layers"], config["train"]["width"],
                  ("theta_hat", "phi_hat", "psi_hat", "u_prev"), config["kite"]["u_max"])
        source = "untrained network of the configured size (same cost per call as a trained one)"
    net.eval()
    numpy_ctrl = NetworkController(export_weights(net))
    torch_ctrl = TorchController(net, numpy_ctrl)
    rng = np.random.default_rng(0)
    inputs = np.column_stack([rng.uniform(0.3, 1.2, args.calls), rng.uniform(-1, 1, args.calls),
                              rng.uniform(-3, 3, args.calls), np.full(args.calls, 5.0), np.full(args.calls, 10.0)])
    u_prev = rng.uniform(-10, 10, args.calls)
    t_np = _per_call_seconds(numpy_ctrl, inputs, u_prev)
    t_torch = _per_call_seconds(torch_ctrl, inputs, u_prev)
    run_np = _run_seconds(config, numpy_ctrl, 70.0, 0.15, args.runs)
    run_torch = _run_seconds(config, torch_ctrl, 70.0, 0.15, args.runs)
    result = {
        "network": source,
        "per_step_median_s": float(np.median(t_np)),
        "per_step_p95_s": float(np.percentile(t_np, 95)),
        "torch_per_step_median_s": float(np.median(t_torch)),
        "per_step_speedup_vs_torch": float(np.median(t_torch) / np.median(t_np)),
        "run_70s_wall_s": run_np,
        "torch_run_70s_wall_s": run_torch,
        "run_speedup_vs_torch": run_torch / run_np,
        "run_settings": {"duration_s": 70.0, "t_c_s": 0.15, "t_e_s": config["sim"]["t_e"], "repeats": args.runs},
        "lockstep": (_lockstep_against_one_at_a_time(config, numpy_ctrl, args.bank_runs, 70.0, 0.15)
                     if args.bank_runs > 0 else None),
        "targets": {"per_step_median_s": 20e-6, "run_70s_wall_s": 0.5},
        "machine": {"processor": platform.processor() or platform.machine(), "python": platform.python_version()},
    }
    write_json_atomic(result, args.out)
    print(result)
    return result


if __name__ == "__main__":
    main()
