"""A network's validation on many fresh runs of the native loop → a JSON file (a lever's measurement, no pipeline).

Flies runs 0 … ``--runs`` − 1 of a draw set (the config's plant, noise, EKF and draw boxes; the network's generated C
and the firmware's sources compiled for the host, float or Q15) with the firmware's computation in the C loop
(:func:`towkite.campaign.simulate_shard_natively`), in chunks whose tables are reduced to one row per run and
dropped, so 20,000 runs of 70 s fit in memory. Writes per run the lowest height and the figure-eight's ψ span and
winding, and the counts the network's validation target is stated in: violated runs (min_t h < h_min), runs below
h_min − 1 m, lost figure-eights (``verification.figure_eight``), the dips' quantiles. Usage::

    python -m towkite.tools.native_validation --config config/config.yaml --gen results/firmware/nn_eta_d2/gen \\
        --psat results/verification/psat.json --draw-set validation_3 --runs 20000 --out results/bench/val.json

The draws are validation draws: what this explores or tunes is never a certificate's.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from towkite.artifacts import write_json_atomic, write_parquet_atomic
from towkite.campaign import simulate_shard_natively
from towkite.config_yaml import load_config_file
from towkite.embedded.native import cached_native_library
from towkite.provenance import machine_info
from towkite.sim.draws import DrawBoxes, draw_run, draw_set_key
from towkite.verify.backoff import read_backoff
from towkite.verify.figure_eight import FigureEightRule, psi_excursions
from towkite.verify.ledger import read_ledger

#: Runs per chunk: one chunk's table (1,401 rows a run of 70 s) is built, reduced and dropped.
CHUNK_RUNS = 1000
#: The dip quantiles reported.
QUANTILES = (0.5, 0.99, 0.999)


def per_run(table: pd.DataFrame, h_min: float, rule: FigureEightRule) -> pd.DataFrame:
    """One row per run: ``min_height_m``, ``mean_thrust_kN``, ``dip_m`` (η − (min_t h − h_min)), ``span_rad``,
    ``winding_rad``, ``lost_figure_eight``."""
    runs = table.groupby("run", sort=True).agg(min_height_m=("height_m", "min"), mean_thrust_kN=("thrust_kN", "mean"),
                                               eta=("eta", "first"))
    runs["dip_m"] = runs["eta"] - (runs["min_height_m"] - h_min)
    exc = psi_excursions(table, rule.window_s)
    runs = runs.join(exc)
    no_figure, looping = rule.lost(runs)
    runs["lost_figure_eight"] = no_figure | looping
    return runs


def summary(runs: pd.DataFrame, h_min: float, listed: int = 20) -> dict:
    """The counts of a validation target from :func:`per_run`'s rows."""
    violated = runs["min_height_m"] < h_min
    worst = runs.sort_values("min_height_m").head(listed)
    return {
        "runs": int(len(runs)), "violated": int(violated.sum()),
        "below_h_min_minus_1m": int((runs["min_height_m"] < h_min - 1.0).sum()),
        "lost_figure_eight": int(runs["lost_figure_eight"].sum()),
        "violated_and_lost": int((violated & runs["lost_figure_eight"]).sum()),
        "lowest_height_m": float(runs["min_height_m"].min()),
        "dip_quantiles_m": {str(q): float(np.quantile(runs["dip_m"], q)) for q in QUANTILES},
        "lowest_runs": [{"run": int(r), "min_height_m": float(row.min_height_m), "lost": bool(row.lost_figure_eight)}
                        for r, row in worst.iterrows()],
    }


def certificate_draws(config: dict, draw_set: str) -> None:
    """Refuse ``draw_set`` if a certificate of the config or a registration of its ledger flies it (by draw key).

    Raises
    ------
    ValueError
        Naming the certificate or ledger row whose draws those are.
    """
    key = draw_set_key(draw_set)
    for name, entry in config["verification"]["certificates"].items():
        spec = config["campaigns"][entry["campaign"]]
        if draw_set_key(spec["draw_set"]) == key:
            raise ValueError(f"draw set {draw_set!r} is certificate {name}'s ({entry['campaign']}): a validation "
                             "flies validation draws; name another draw set")
    for row in read_ledger(config["verification"]["ledger"]).registrations():
        if row.draw_key == key:
            raise ValueError(f"draw set {draw_set!r} is registered for a certificate in ledger row {row.row} "
                             f"({row.statement}); name another draw set")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="the pipeline config (e.g. config/config.yaml)")
    parser.add_argument("--gen", required=True, help="the network's generated C (rule codegen's gen/ folder)")
    parser.add_argument("--firmware-src", default=str(Path(__file__).resolve().parents[3] / "firmware"))
    parser.add_argument("--psat", default=None, help="psat.json whose η the runs fly (default: --eta)")
    parser.add_argument("--eta", type=float, default=None, help="the backoff η [m] (instead of --psat)")
    parser.add_argument("--draw-set", required=True, help="a validation draw set (never a certificate's)")
    parser.add_argument("--runs", type=int, required=True)
    parser.add_argument("--q15", action="store_true", help="the Q15 network (firmware_q.elf's) instead of float")
    parser.add_argument("--t-c", type=float, default=None, help="controller period [s] (default: nmpc.t_c)")
    parser.add_argument("--duration", type=float, default=70.0, help="run length [s] (the campaigns')")
    parser.add_argument("--noise-std", type=float, default=0.01, help="measurement noise [rad] (the campaigns')")
    parser.add_argument("--out", required=True, help="the JSON file written")
    parser.add_argument("--runs-out", default=None, help="also write the per-run rows here (Parquet), with the draws")
    args = parser.parse_args(argv)
    if (args.psat is None) == (args.eta is None):
        parser.error("give the backoff by --psat or by --eta, one of them")
    if args.runs < 1:
        parser.error(f"--runs must be >= 1, got {args.runs}")
    config = load_config_file(args.config)
    certificate_draws(config, args.draw_set)
    eta = read_backoff(args.psat) if args.psat else float(args.eta)
    h_min = float(config["kite"]["h_min"])
    rule = FigureEightRule.from_config(config["verification"]["figure_eight"])
    t_c = float(args.t_c if args.t_c is not None else config["nmpc"]["t_c"])
    spec = {"controller": "nnq" if args.q15 else "nn", "model": "validated", "eta": eta, "t_c": t_c,
            "noise_std": args.noise_std, "runs": args.runs, "duration": args.duration, "draw_set": args.draw_set,
            "shards": -(-args.runs // CHUNK_RUNS), "role": "validation", "source": "native"}
    config = {**config, "campaigns": {"native_validation": spec}}
    start, rows = time.perf_counter(), []
    library = cached_native_library(args.firmware_src, args.gen, fixed=args.q15)
    for shard in range(spec["shards"]):
        rows.append(per_run(simulate_shard_natively(config, "native_validation", shard, library), h_min, rule))
        print(f"chunk {shard + 1}/{spec['shards']}: {sum(len(r) for r in rows)} runs, "
              f"{time.perf_counter() - start:.0f} s", flush=True)
    runs = pd.concat(rows).sort_index()
    if args.runs_out:  # with each run's initial state and glide ratio, for finding where the losses start
        draws = [draw_run(config["seed"], args.draw_set, int(r), DrawBoxes.from_config(config["draws"]))
                 for r in runs.index]
        extra = pd.DataFrame({"theta0": [d.x0[0] for d in draws], "phi0": [d.x0[1] for d in draws],
                              "psi0": [d.x0[2] for d in draws], "E0": [d.E0 for d in draws]}, index=runs.index)
        write_parquet_atomic(runs.join(extra).reset_index(), args.runs_out)
    result = {"gen": str(args.gen), "q15": args.q15, "eta_m": eta, "t_c": t_c, "duration_s": args.duration,
              "noise_std": args.noise_std, "draw_set": args.draw_set,
              "h_min_m": h_min, "figure_eight": rule.as_config(), **summary(runs, h_min),
              "wall_s": time.perf_counter() - start, "machine": machine_info()}
    write_json_atomic(result, args.out)
    return result


if __name__ == "__main__":
    main()
