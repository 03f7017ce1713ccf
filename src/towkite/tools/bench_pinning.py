"""Cost of the pinned processor paths (:mod:`towkite.pinning`) → a JSON file, interleaved in one sitting.

Each round runs every workload twice in a fresh Python process, once with the machine's own paths and once with
the pins, alternating which goes first; a process's time is that of its workload alone (imports excluded), and its
result's SHA-256 is recorded beside it, so the JSON also says which workloads the pins change here. Workloads:

- ``train``: the network ``--model`` (default ``nn_eta0``) trained on a campaign table (``--table``, e.g. the
  smoke run's ``results/campaigns/train_eta0.parquet``) with the model's settings of the config;
- ``simulate:<campaign>``: shard 0 of a campaign of fixed η (``--simulate CAMPAIGN``, or ``CAMPAIGN=FILE`` with
  the network's ``weights.json`` for a host network campaign, its firmware image ``.elf`` for a HIL one).

Usage (the smoke run's artifacts under ``R=results``)::

    python -m towkite.tools.bench_pinning --config config/smoke.yaml --table $R/campaigns/train_eta0.parquet \\
        --simulate train_eta0 --simulate nn_eta0_tc150=$R/models/nn_eta0/weights.json \\
        --simulate hil_nn_eta0_tc150=$R/firmware/nn_eta0/firmware_semihost.elf --rounds 3 \\
        --out results/bench/pinning.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from typing import Any

from towkite.artifacts import write_json_atomic
from towkite.pinning import dispatch_facts, pinned_environment

_TRAIN = r"""
import hashlib, json, sys, tempfile, time
from pathlib import Path
import pandas as pd
import torch
from towkite.config_yaml import load_config_file
from towkite.policy.dataset import training_settings
from towkite.policy.training import TrainConfig, train_and_save
config, table, model = load_config_file(sys.argv[1]), sys.argv[2], sys.argv[3]
cfg = TrainConfig.from_mapping({**training_settings(config, model), "u_max": float(config["kite"]["u_max"])})
frame = pd.read_parquet(table)
torch.set_num_threads(1)  # as rule train runs it (threads: 1)
with tempfile.TemporaryDirectory() as out:
    start = time.perf_counter()
    metrics = train_and_save([frame], cfg, out)
    seconds = time.perf_counter() - start
    digest = hashlib.sha256((Path(out) / "weights.json").read_bytes()).hexdigest()
print(json.dumps({"s": seconds, "sha256": digest, "epochs": metrics["epochs"]}))
"""

_SIMULATE = r"""
import hashlib, json, sys, time
from towkite.campaign import simulate_shard
from towkite.config_yaml import load_config_file
config, campaign, network = load_config_file(sys.argv[1]), sys.argv[2], sys.argv[3] or None
elf = network if network and network.endswith(".elf") else None
start = time.perf_counter()
frame = simulate_shard(config, campaign, 0, None if elf else network, None, elf)
seconds = time.perf_counter() - start
data = frame.drop(columns=[c for c in ("solve_s", "label_solve_s") if c in frame]).to_csv(index=False)
print(json.dumps({"s": seconds, "sha256": hashlib.sha256(data.encode()).hexdigest()}))
"""


def _environments() -> dict[str, dict[str, str]]:
    """The machine's own paths (the pins' variables removed) and the pinned ones."""
    own = {k: v for k, v in os.environ.items() if k not in pinned_environment({})}
    return {"own": own, "pinned": {**own, **pinned_environment(own)}}


def _run(code: str, args: list[str], env: dict[str, str]) -> dict[str, Any]:
    proc = subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"bench_pinning: a workload failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench(workloads: dict[str, tuple[str, list[str]]], rounds: int) -> dict[str, Any]:
    """Time each workload ``rounds`` times per environment, interleaved: medians and minima (the minimum is the
    better estimate on a shared machine), their ratios pinned / own, and the result hashes."""
    envs = _environments()
    out: dict[str, Any] = {}
    for name, (code, args) in workloads.items():
        times: dict[str, list[float]] = {"own": [], "pinned": []}
        hashes: dict[str, set[str]] = {"own": set(), "pinned": set()}
        epochs: dict[str, set[int]] = {"own": set(), "pinned": set()}
        for r in range(rounds):
            for which in (("own", "pinned") if r % 2 == 0 else ("pinned", "own")):
                got = _run(code, args, envs[which])
                times[which].append(got["s"])
                hashes[which].add(got["sha256"])
                if "epochs" in got:
                    epochs[which].add(int(got["epochs"]))
        own, pinned = statistics.median(times["own"]), statistics.median(times["pinned"])
        fastest = {k: min(v) for k, v in times.items()}
        out[name] = {"s": times, "median_s": {"own": own, "pinned": pinned}, "ratio": pinned / own,
                     "min_s": fastest, "ratio_min": fastest["pinned"] / fastest["own"],
                     "sha256": {k: sorted(v) for k, v in hashes.items()},
                     "pins_change_bits": hashes["own"] != hashes["pinned"]}
        if epochs["own"]:  # a training's cost per epoch: other bits may stop it at another epoch
            per = {k: fastest[k] / max(epochs[k]) for k in times}
            out[name].update(epochs={k: sorted(v) for k, v in epochs.items()}, min_s_per_epoch=per,
                             ratio_min_per_epoch=per["pinned"] / per["own"])
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--table", help="a training campaign table (the train workload)")
    ap.add_argument("--model", default="nn_eta0", help="the network whose settings the train workload uses")
    ap.add_argument("--simulate", action="append", default=[], metavar="CAMPAIGN[=FILE]",
                    help="a campaign whose shard 0 is flown, with its weights.json or firmware image")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    workloads = {}
    if args.table:
        workloads["train"] = (_TRAIN, [args.config, args.table, args.model])
    for item in args.simulate:
        campaign, _, network = item.partition("=")
        workloads[f"simulate:{campaign}"] = (_SIMULATE, [args.config, campaign, network])
    if not workloads:
        ap.error("give --table (train) and/or --simulate CAMPAIGN[=FILE]")
    result = {"rounds": args.rounds, "workloads": bench(workloads, args.rounds), "pinned": dispatch_facts()}
    write_json_atomic(result, args.out)
    print(json.dumps({k: {"ratio": round(v["ratio"], 3), "ratio_min": round(v["ratio_min"], 3),
                          "ratio_min_per_epoch": round(v.get("ratio_min_per_epoch", float("nan")), 3),
                          "pins_change_bits": v["pins_change_bits"]}
                      for k, v in result["workloads"].items()}))


if __name__ == "__main__":
    main()
