"""Agreement of the firmware with the host: open-loop replay of host runs, and HIL campaigns beside their twins.

Two checks make ``hil/agreement.json`` (:func:`hil_agreement`):

* numerics: recorded host runs replayed on the firmware (float and Q15 network) open loop, step for step, their
  input and estimate compared row by row (:func:`replay_run`);
* closed loop: Table II thrust and violations of every HIL campaign against its host twin, the host ``nn``
  campaign on the same draws (:func:`hil_twin_pairs`, :func:`closed_loop_comparison`).

The tables are campaign tables as the data contract in docs/design.md defines them, each checked against its
campaign's config entry (its record, :mod:`towkite.sim.records`) before anything is read from it.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from towkite.artifacts import read_parquet_checked
from towkite.embedded.session import HilSession, HilSettings, replay
from towkite.embedded.targets import meets_targets
from towkite.sim.closed_loop import initial_estimate
from towkite.sim.draws import DrawBoxes, draw_run
from towkite.sim.records import check_record

__all__ = ["X_HAT_COLUMNS", "X_HAT_UNITS", "TWIN_FIELDS", "AGREEMENT_TARGETS", "hil_twin_pairs",
           "closed_loop_comparison", "run_rows", "replay_run", "check_tables", "hil_agreement"]

_log = logging.getLogger(__name__)

#: Estimate columns of a campaign table, in the firmware's state order.
X_HAT_COLUMNS = ("theta_hat", "phi_hat", "psi_hat", "E0_hat", "v0_hat")
#: Units of the estimate components (the replay differences are absolute, in these units).
X_HAT_UNITS = ("rad", "rad", "rad", "-", "m/s")
#: Fields a HIL campaign and its host twin must share (same draws, same loop, same network).
TWIN_FIELDS = ("model", "eta", "t_c", "noise_std", "runs", "duration", "draw_set")
#: Targets (upper bounds) of ``agreement.json``: replay |Δu| and |Δx̂| (absolute, in the state's units) and the
#: closed-loop relative thrust difference.
AGREEMENT_TARGETS = {"replay_max_abs_du": 1e-3, "replay_max_abs_dx": 1e-4, "closed_loop_thrust_rel_diff": 5e-3}


def hil_twin_pairs(campaigns: dict[str, dict]) -> list[dict[str, str]]:
    """Pairs (HIL campaign, host twin) of a config's ``campaigns`` section.

    Every Table II campaign (``role: test``) with ``source: hil`` is paired with the host ``nn`` campaign of the
    same model, η, t_c, noise, runs, duration and draw set (the fixed-point ``nnq`` columns compare with the float
    host network).
    Among several such campaigns the one named like the HIL campaign without ``hil_`` (``hil_nnq_X`` →
    ``nn_X``) is taken.

    Returns
    -------
    list of dict
        ``{"hil": name, "host": name, "controller": "nn" | "nnq"}`` in config order.

    Raises
    ------
    ValueError
        If a HIL campaign has no host twin, or several none of which is named like it.
    """
    pairs = []
    for name, cfg in campaigns.items():
        if cfg.get("source", "host") != "hil" or cfg.get("role", "test") != "test":
            continue  # a certificate flies draws of its own: it has no twin
        cands = [h for h, c in campaigns.items()
                 if c.get("source", "host") == "host" and c.get("controller") == "nn"
                 and all(c.get(f) == cfg.get(f) for f in TWIN_FIELDS)]
        stem = name[4:] if name.startswith("hil_") else name
        preferred = [stem, stem.replace("nnq_", "nn_", 1)]
        pick = next((p for p in preferred if p in cands), cands[0] if len(cands) == 1 else None)
        if pick is None:
            raise ValueError(f"HIL campaign {name!r} has {'no' if not cands else 'several'} host twin(s) "
                             f"{cands} (same {', '.join(TWIN_FIELDS)} and controller nn, source host)")
        pairs.append({"hil": name, "host": pick, "controller": str(cfg.get("controller"))})
    return pairs


def closed_loop_comparison(hil_frame: pd.DataFrame, host_frame: pd.DataFrame, h_min: float) -> dict[str, float]:
    """Table II thrust and violations of a HIL campaign beside its host twin (same draws).

    ``thrust_rel_diff`` = |thrust_hil − thrust_host| / thrust_host of the mean ``thrust_kN`` over all rows;
    violations below ``h_min`` [m].
    """
    from towkite.sim.metrics import campaign_metrics

    if sorted(hil_frame["run"].unique()) != sorted(host_frame["run"].unique()):
        raise ValueError("HIL and host campaigns cover different runs: "
                         f"{sorted(hil_frame['run'].unique())[:5]}... vs {sorted(host_frame['run'].unique())[:5]}...")
    if len(hil_frame) != len(host_frame):
        raise ValueError(f"HIL and host campaigns have {len(hil_frame)} and {len(host_frame)} rows")
    m_hil = campaign_metrics(hil_frame, h_min)
    m_host = campaign_metrics(host_frame, h_min)
    rel = abs(m_hil["thrust_avg_kN"] - m_host["thrust_avg_kN"]) / abs(m_host["thrust_avg_kN"])
    return {"thrust_hil_kN": m_hil["thrust_avg_kN"], "thrust_host_kN": m_host["thrust_avg_kN"],
            "thrust_rel_diff": float(rel),
            "violation_avg_hil_m": m_hil["violation_avg_m"], "violation_avg_host_m": m_host["violation_avg_m"],
            "violation_max_hil_m": m_hil["violation_max_m"], "violation_max_host_m": m_host["violation_max_m"],
            "runs": int(m_hil["runs"])}


def run_rows(frame: pd.DataFrame, run: int) -> pd.DataFrame:
    """The rows of run ``run`` of a campaign table, in time order."""
    rows = frame[frame["run"] == run].sort_values("t")
    if len(rows) == 0:
        raise ValueError(f"run {run} is not in the table (runs {sorted(frame['run'].unique())[:10]})")
    return rows


def replay_run(session: HilSession, rows: pd.DataFrame, x0_hat: Sequence[float]) -> dict[str, Any]:
    """Replay one recorded host run (the campaign-table rows of one run) on the firmware and compare.

    The firmware gets the run's measurements ``y_theta, y_phi`` and controller flags ``ctrl`` open loop,
    step for step, from the run's initial estimate ``x0_hat``; its u and x̂ are compared with the host's
    columns ``u`` and :data:`X_HAT_COLUMNS` row by row.

    Returns
    -------
    dict
        ``max_abs_du`` (all steps), ``max_abs_du_ctrl`` (steps where the controller ran),
        ``max_abs_dx`` (over all five components), ``max_abs_dx_per_state`` {column: value} (absolute, in the
        state's own units), ``max_abs_dx_angles`` (θ̂, φ̂, ψ̂ only), ``argmax_dx_state``, ``steps``.
    """
    y = rows[["y_theta", "y_phi"]].to_numpy(dtype=float)
    ctrl = rows["ctrl"].to_numpy(dtype=bool)
    fw = replay(session, x0_hat, y, ctrl)
    x_host = rows[list(X_HAT_COLUMNS)].to_numpy(dtype=float)
    du = np.abs(fw["u"] - rows["u"].to_numpy(dtype=float))
    dx = np.abs(fw["x_hat"] - x_host)
    per = dx.max(axis=0)
    return {"max_abs_du": float(du.max()), "max_abs_du_ctrl": float(du[ctrl].max()) if ctrl.any() else 0.0,
            "max_abs_dx": float(dx.max()), "max_abs_dx_angles": float(per[:3].max()),
            "max_abs_dx_per_state": {c: float(v) for c, v in zip(X_HAT_COLUMNS, per)},
            "argmax_dx_state": X_HAT_COLUMNS[int(np.argmax(per))], "steps": int(len(rows))}


def check_tables(tables: Mapping[str, Path | str], specs: Mapping[str, Mapping[str, Any]],
                 names: Sequence[str], depends: Mapping[str, Mapping[str, str]] | None = None) -> None:
    """Refuse a campaign table that was not made for its campaign (:func:`towkite.sim.records.check_record`).

    Parameters
    ----------
    tables : mapping
        Campaign name → path of its merged table.
    specs : mapping
        Campaign name → its config entry (``campaigns.<name>``).
    names : sequence of str
        The campaigns whose tables are checked.
    depends : mapping, optional
        Campaign name → the section hashes its table must record (:mod:`towkite.sim.dependencies`).

    Raises
    ------
    ValueError
        A campaign without a table or a config entry, or a table whose record differs from its entry (naming
        the file, each difference and the fix).
    """
    missing = sorted({n for n in names if n not in tables})
    if missing:
        raise ValueError(f"hil_agreement needs the tables of campaigns {missing}; given {sorted(tables)}")
    unspecified = sorted({n for n in names if n not in specs})
    if unspecified:
        raise ValueError(f"hil_agreement needs the config entry of campaigns {unspecified} to check their tables; "
                         f"given {sorted(specs)} (rule hil_agreement's params.specs)")
    for name in sorted(set(names)):
        check_record(tables[name], name, specs[name], depends=(depends or {}).get(name))


def hil_agreement(*, pairs: Sequence[Mapping[str, str]], tables: Mapping[str, Path | str],
                  specs: Mapping[str, Mapping[str, Any]], replay_campaign: str, replay_runs: Sequence[int],
                  elf: Path | str, elf_q: Path | str, settings: HilSettings, seed: int,
                  draws: Mapping[str, Any], ekf: Mapping[str, Any], h_min: float, artifact: str,
                  depends: Mapping[str, Mapping[str, str]] | None = None) -> dict[str, Any]:
    """The content of ``agreement.json``: replay numerics and closed-loop thrust against the host.

    Parameters
    ----------
    pairs : sequence of dict
        HIL campaigns and their host twins (:func:`hil_twin_pairs`).
    tables : mapping
        Campaign name → path of its merged table, for every campaign of ``pairs`` and ``replay_campaign``.
    specs : mapping
        Campaign name → config entry, for the same campaigns: each table is checked against it
        (:func:`check_tables`) before the firmware runs; the replayed campaign's gives ``model`` and ``draw_set``.
    replay_campaign : str
        The host campaign whose runs are replayed (config ``firmware.agreement.campaign``).
    replay_runs : sequence of int
        The runs replayed (config ``firmware.agreement.runs``).
    elf, elf_q : path
        The float and the Q15 firmware of the replayed campaign's network.
    settings : HilSettings
        How QEMU runs (config ``firmware``).
    seed : int
        The config's ``seed`` (the draws of the replayed runs are checked against the table's ``seed`` column).
    draws : mapping
        The config's ``draws`` boxes.
    ekf : mapping
        The config's ``ekf`` section (``P0``, ``E0_init``, ``v0_init`` give the runs' initial estimate).
    h_min : float
        Minimum height of the violations [m] (config ``kite.h_min``).
    depends : mapping, optional
        Campaign name → the section hashes its table must record (:func:`check_tables`).
    artifact : str
        Name of the output for the warning of a missed target.

    Returns
    -------
    dict
        ``targets``, the replay figures (``replay_*``, ``replay_q_*``), the closed-loop pairs and worst case
        (``closed_loop_*``) and ``meets_targets`` (a missed target is recorded and warned about, not fatal).
    """
    check_tables(tables, specs, [replay_campaign] + [p[k] for p in pairs for k in ("hil", "host")], depends)
    replay_spec = specs[replay_campaign]
    result: dict[str, Any] = {"targets": dict(AGREEMENT_TARGETS)}

    # 1. Replay: the firmware fed the host run's own measurements open loop, step for step.
    host = read_parquet_checked(tables[replay_campaign])
    boxes = DrawBoxes.from_config(draws)
    replays, replays_q = [], []
    with settings.session(elf) as s, settings.session(elf_q) as sq:
        for run in replay_runs:
            rows = run_rows(host, int(run))
            draw = draw_run(int(seed), replay_spec["draw_set"], int(run), boxes)
            if int(rows["seed"].iloc[0]) != draw.seed:
                raise ValueError(f"run {run} of {replay_campaign}: recorded seed {rows['seed'].iloc[0]} is not the "
                                 f"draw's {draw.seed}; the table was made with another config")
            x0_hat = initial_estimate(draw, ekf["P0"], ekf["E0_init"], ekf["v0_init"])
            r = replay_run(s, rows, x0_hat)
            r["run"] = int(run)
            replays.append(r)
            rq = replay_run(sq, rows, x0_hat)
            rq["run"] = int(run)
            replays_q.append(rq)
            _log.info("replay run %d: float %s; q15 %s", run, r, rq)
    result["replay_campaign"] = replay_campaign
    result["replay_model"] = replay_spec["model"]
    result["replay_runs"] = [int(r) for r in replay_runs]
    result["replay_steps"] = int(sum(r["steps"] for r in replays))
    result["replay_max_abs_du"] = max(r["max_abs_du"] for r in replays)
    result["replay_max_abs_dx"] = max(r["max_abs_dx"] for r in replays)
    result["replay_max_abs_dx_angles"] = max(r["max_abs_dx_angles"] for r in replays)
    result["replay_max_abs_dx_per_state"] = {c: max(r["max_abs_dx_per_state"][c] for r in replays)
                                             for c in X_HAT_COLUMNS}
    result["replay_dx_note"] = ("absolute differences of x_hat = [" + ", ".join(
        f"{c} [{u}]" for c, u in zip(X_HAT_COLUMNS, X_HAT_UNITS)) + "], firmware float32 vs host float64, "
        "max over all components and all steps; replay_max_abs_dx_angles over theta_hat, phi_hat, psi_hat only")
    result["replay_runs_detail"] = replays
    result["replay_q_max_abs_du"] = max(r["max_abs_du"] for r in replays_q)
    result["replay_q_max_abs_dx"] = max(r["max_abs_dx"] for r in replays_q)
    result["replay_q_note"] = "the Q15 network firmware replayed on the same runs, against the float64 host network"

    # 2. Closed loop: Table II thrust and violations of every HIL campaign against its host twin.
    closed = []
    for pair in pairs:
        hil, host = read_parquet_checked(tables[pair["hil"]]), read_parquet_checked(tables[pair["host"]])
        c = closed_loop_comparison(hil, host, h_min)
        closed.append({**pair, **c})
        _log.info("closed loop %s", closed[-1])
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
    result["meets_targets"] = meets_targets(result, result["targets"], artifact)
    return result
