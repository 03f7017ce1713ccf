"""Benchmark of the closed loops a network campaign can fly → a JSON file (``make bench`` writes
``results/bench/native.json``).

Flies the same runs of the ``bench`` draw set (the config's plant, EKF settings and draw boxes; one network) three
ways, in one sitting: natively (:meth:`towkite.embedded.native.NativeLoop.fly_frame`: the firmware's C and the
plant's C in one loop, the runs' rows in one table, as a campaign's shard gets them), in lockstep
(:func:`towkite.sim.lockstep.simulate_runs_lockstep`: the host network campaigns' loop, a table per run) and, for the
first few runs, on the semihosting HIL link under QEMU; records each loop's run-steps per second (the best of the
rounds, the loops alternating), the native loop's ratios to the other two against the target of
:data:`TARGET_NATIVE_OVER_LOCKSTEP`, and whether the native tables equal the HIL ones (every column but ``solve_s``
to the bit). Usage::

    python -m towkite.tools.bench_native --config config/config.yaml --out results/bench/native.json \\
        [--weights results/models/nn_eta_d3/weights.json] [--runs 60] [--hil-runs 4] [--rounds 3]
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from towkite.artifacts import write_json_atomic
from towkite.campaign import kite_model
from towkite.config_yaml import load_config_file
from towkite.embedded.firmware import build_firmware, prepare_sources
from towkite.embedded.native import NativeLoop, build_native_library, first_difference
from towkite.embedded.session import HilSettings
from towkite.policy.controller import NetworkController
from towkite.policy.network import load_weights, random_weights
from towkite.sim.closed_loop import LoopTiming, initial_estimate, simulate_run
from towkite.sim.draws import DrawBoxes, draw_run
from towkite.sim.lockstep import simulate_runs_lockstep

#: The native loop's speed the certification needs, as a multiple of the lockstep loop's.
TARGET_NATIVE_OVER_LOCKSTEP = 3.0


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="the pipeline config (e.g. config/config.yaml)")
    parser.add_argument("--weights", default=None, help="a weights.json; default: a random x3 network (same cost)")
    parser.add_argument("--out", required=True, help="the JSON file written")
    parser.add_argument("--runs", type=int, default=60, help="runs of the native and the lockstep loop")
    parser.add_argument("--hil-runs", type=int, default=4, help="of them, the first ones flown under QEMU too")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the native and the lockstep loop")
    parser.add_argument("--duration", type=float, default=70.0, help="run length [s]")
    parser.add_argument("--t-c", type=float, default=0.15, help="controller period [s]")
    parser.add_argument("--firmware-src", default=str(Path(__file__).resolve().parents[3] / "firmware"),
                        help="the firmware's source directory (default: firmware/ of this checkout)")
    args = parser.parse_args(argv)
    if not (args.runs >= 1 and 1 <= args.hil_runs <= args.runs and args.rounds >= 1 and args.duration > 0):
        parser.error(f"need --runs >= 1, 1 <= --hil-runs <= --runs, --rounds >= 1 and --duration > 0 s; got "
                     f"{args.runs}, {args.hil_runs}, {args.rounds} and {args.duration}")
    config = load_config_file(args.config)
    weights = load_weights(args.weights) if args.weights else random_weights(with_u_prev=False, seed=0)
    model, ekf, sim = kite_model(config), config["ekf"], config["sim"]
    timing = LoopTiming.from_seconds(sim["t_e"], args.duration, args.t_c)
    draws = [draw_run(config["seed"], "bench", run, DrawBoxes.from_config(config["draws"])) for run in range(args.runs)]
    x0_hats = np.stack([initial_estimate(d, ekf["P0"], ekf["E0_init"], ekf["v0_init"]) for d in draws])
    metas = [{"campaign": "bench", "eta": 0.0, "controller": "nn"}] * args.runs
    seconds: dict[str, list[float]] = {"native": [], "lockstep": []}
    with tempfile.TemporaryDirectory(prefix="towkite-bench-native-") as tmp:
        gen = prepare_sources(Path(tmp), weights, {**ekf, "t_e": sim["t_e"]})
        elf = build_firmware(Path(args.firmware_src), gen, Path(tmp) / "build", nn="float",
                             stack_reserve=int(config["firmware"]["stack_reserve"]), link="semihost")
        loop = NativeLoop(build_native_library(Path(args.firmware_src), gen, Path(tmp) / "host"), model, sim["t_e"],
                          sim["plant_substeps"])
        network = NetworkController(weights)
        for _ in range(args.rounds):  # alternating, so that a drift of the machine hits both loops alike
            start = time.perf_counter()
            native = loop.fly_frame(draws, x0_hats, timing, 0.01, metas)
            seconds["native"].append(time.perf_counter() - start)
            start = time.perf_counter()
            simulate_runs_lockstep(model, draws, x0_hats, network, ekf, timing, 0.01, sim["plant_substeps"], metas)
            seconds["lockstep"].append(time.perf_counter() - start)
        start = time.perf_counter()
        with HilSettings.from_config(config["firmware"]).session(elf, link="semihost") as session:
            hil = [simulate_run(model, d, session.feedback(x), timing, 0.01, sim["plant_substeps"], m)
                   for d, x, m in zip(draws[:args.hil_runs], x0_hats, metas)]
        seconds["semihost"] = [time.perf_counter() - start]
    run_steps = {"native": args.runs * timing.n_steps, "lockstep": args.runs * timing.n_steps,
                 "semihost": args.hil_runs * timing.n_steps}
    rate = {loop_name: run_steps[loop_name] / min(s) for loop_name, s in seconds.items()}
    difference = first_difference(native.iloc[:args.hil_runs * timing.n_steps], pd.concat(hil, ignore_index=True))
    result = {
        "network": args.weights or "random x3 network of the configured size (same cost per call as a trained one)",
        "settings": {"runs": args.runs, "hil_runs": args.hil_runs, "rounds": args.rounds, "duration_s": args.duration,
                     "t_c_s": args.t_c, "steps_per_run": timing.n_steps, "order": "native and lockstep alternating",
                     "tables": {"native": "one table of the runs (NativeLoop.fly_frame)",
                                "lockstep": "a table per run (simulate_runs_lockstep)",
                                "semihost": "a table per run (simulate_run)"}},
        "seconds": seconds,
        "run_steps_per_s": rate,
        "native_over_lockstep": rate["native"] / rate["lockstep"],
        "native_over_semihost": rate["native"] / rate["semihost"],
        "target_native_over_lockstep": TARGET_NATIVE_OVER_LOCKSTEP,
        "meets_target": bool(rate["native"] / rate["lockstep"] >= TARGET_NATIVE_OVER_LOCKSTEP),
        "native_equals_semihost": difference is None,
        "first_difference": difference,
        "machine": {"processor": platform.processor() or platform.machine(), "python": platform.python_version()},
    }
    write_json_atomic(result, args.out)
    print({k: v for k, v in result.items() if k not in ("seconds", "settings")})
    if difference is not None:
        raise SystemExit(f"the native loop and the firmware under QEMU flew different runs: {difference}")
    return result


if __name__ == "__main__":
    main()
