"""Benchmark of the HIL links → a JSON file (``make bench`` writes ``results/bench/hil_link.json``).

Flies the same closed-loop runs (the config's plant, EKF settings and draw boxes; the firmware of one network) over
the UART link and over the semihosting link (:mod:`towkite.embedded.qemu`), alternating between them run by run,
and records per link the wall time and the CPU time (host and QEMU together) per plant step, their ratio, and
whether the two tables agree (every column but ``solve_s`` to the bit). Usage::

    python -m towkite.tools.bench_hil --config config/config.yaml --out results/bench/hil_link.json \
        [--weights results/models/nn_eta_d3/weights.json] [--runs 3] [--duration 70] [--firmware-src firmware]
"""

from __future__ import annotations

import argparse
import platform
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from towkite.artifacts import write_json_atomic
from towkite.campaign import kite_model
from towkite.config_yaml import load_config_file
from towkite.embedded.firmware import build_firmware, prepare_sources
from towkite.embedded.qemu import LINKS
from towkite.embedded.session import HilSettings
from towkite.policy.network import load_weights, random_weights
from towkite.sim.closed_loop import LoopTiming, initial_estimate, simulate_run
from towkite.sim.draws import DrawBoxes, draw_run

#: Columns that may differ between the links: the network's time from its SysTick count
#: (see docs/design.md#the-hil-link).
TIMED_COLUMNS = ("solve_s",)


def _cpu_seconds() -> float:
    """User + system CPU [s] of this process and of its reaped children (QEMU, once its session has closed)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def fly(config: dict, elf: Path, link: str, run: int, duration: float, t_c: float) -> tuple[pd.DataFrame, float, float]:
    """One closed-loop run of the ``bench`` draw set over ``link``: its table, wall time [s] and CPU time [s].

    The session (QEMU's start, calibration and shutdown included) is inside both times.
    """
    model = kite_model(config)
    ekf = config["ekf"]
    draw = draw_run(config["seed"], "bench", run, DrawBoxes.from_config(config["draws"]))
    timing = LoopTiming.from_seconds(config["sim"]["t_e"], duration, t_c)
    cpu0, wall0 = _cpu_seconds(), time.perf_counter()
    with HilSettings.from_config(config["firmware"]).session(elf, link=link) as session:
        table = simulate_run(model, draw, session.feedback(initial_estimate(draw, ekf["P0"], ekf["E0_init"],
                                                                            ekf["v0_init"])),
                             timing, 0.01, config["sim"]["plant_substeps"],
                             {"campaign": "bench", "eta": 0.0, "controller": "nn"})
    return table, time.perf_counter() - wall0, _cpu_seconds() - cpu0


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="the pipeline config (e.g. config/config.yaml)")
    parser.add_argument("--weights", default=None, help="a weights.json; default: a random x3 network (same cost)")
    parser.add_argument("--out", required=True, help="the JSON file written")
    parser.add_argument("--runs", type=int, default=3, help="runs per link")
    parser.add_argument("--duration", type=float, default=70.0, help="run length [s]")
    parser.add_argument("--t-c", type=float, default=0.15, help="controller period [s]")
    parser.add_argument("--firmware-src", default=str(Path(__file__).resolve().parents[3] / "firmware"),
                        help="the firmware's source directory (default: firmware/ of this checkout)")
    args = parser.parse_args(argv)
    if args.runs < 1 or not args.duration > 0:
        parser.error(f"--runs must be >= 1 and --duration > 0 s, got {args.runs} and {args.duration}")
    config = load_config_file(args.config)
    weights = load_weights(args.weights) if args.weights else random_weights(with_u_prev=False, seed=0)
    source = Path(args.firmware_src)
    per_link: dict[str, dict[str, list]] = {link: {"wall_s": [], "cpu_s": [], "tables": []} for link in LINKS}
    with tempfile.TemporaryDirectory(prefix="towkite-bench-hil-") as tmp:
        gen = prepare_sources(Path(tmp), weights, {**config["ekf"], "t_e": config["sim"]["t_e"]})
        elfs = {link: build_firmware(source, gen, Path(tmp) / "build", nn="float",
                                     stack_reserve=int(config["firmware"]["stack_reserve"]), link=link)
                for link in LINKS}
        for run in range(args.runs):  # alternating, so that a drift of the machine hits both links alike
            for link in LINKS:
                table, wall, cpu = fly(config, elfs[link], link, run, args.duration, args.t_c)
                for key, value in (("wall_s", wall), ("cpu_s", cpu), ("tables", table)):
                    per_link[link][key].append(value)
    steps = len(per_link["uart"]["tables"][0])
    agree = all(a.drop(columns=list(TIMED_COLUMNS)).equals(b.drop(columns=list(TIMED_COLUMNS)))
                for a, b in zip(per_link["uart"]["tables"], per_link["semihost"]["tables"]))
    figures = {link: {"wall_per_step_us": float(np.median(d["wall_s"])) / steps * 1e6,
                      "cpu_per_step_us": float(np.median(d["cpu_s"])) / steps * 1e6,
                      "run_wall_s": [float(w) for w in d["wall_s"]], "run_cpu_s": [float(c) for c in d["cpu_s"]]}
               for link, d in per_link.items()}
    result = {
        "network": args.weights or "random x3 network of the configured size (same cost per call as a trained one)",
        "settings": {"runs_per_link": args.runs, "duration_s": args.duration, "t_c_s": args.t_c,
                     "steps_per_run": steps, "order": "alternating run by run"},
        "links": figures,
        "wall_ratio_uart_over_semihost": figures["uart"]["wall_per_step_us"] / figures["semihost"]["wall_per_step_us"],
        "cpu_ratio_uart_over_semihost": figures["uart"]["cpu_per_step_us"] / figures["semihost"]["cpu_per_step_us"],
        "tables_agree_but_timing": bool(agree),
        "machine": {"processor": platform.processor() or platform.machine(), "python": platform.python_version()},
    }
    write_json_atomic(result, args.out)
    print({k: v for k, v in result.items() if k != "links"}, {k: {m: v[m] for m in ("wall_per_step_us",
                                                                                    "cpu_per_step_us")}
                                                            for k, v in figures.items()})
    if not agree:
        raise SystemExit("the two links gave different closed loops (beyond solve_s): see " + args.out)
    return result


if __name__ == "__main__":
    main()
