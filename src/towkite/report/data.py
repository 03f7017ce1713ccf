"""``report.json``: every number and string of the report, read from the pipeline's artifacts.

The report is this data plus a typst template (``templates/report.typ``, :mod:`towkite.report.document`) that
lays it out. Numbers are stored as the strings the PDF prints, at the precision they carry
(:mod:`towkite.report.numbers`); a value that is not available is ``None`` (the template says so). The paper's
values come from :mod:`towkite.paper`, never from an artifact.

The artifacts arrive as a mapping of named inputs, made by the workflow:

* ``table2`` — table2.csv; ``pipeline`` — pipeline.json (wall time per stage);
* ``psat``, ``guarantee`` — the backoff fit and the confidence bounds;
* ``metrics_<model>`` — a network's metrics.json; ``fig_loss_<model>`` — its training curve;
* ``fig_trajectory``, ``fig_timeseries``, ``fig_eta_sweep`` — the figures;
* ``camp_rnmpc``, ``camp_nn`` — the figure campaigns' tables; ``camp_speed`` — the in-loop NMPC timing;
* ``fw_size``, ``fw_timing``, ``fw_round_trip`` — the firmware's footprint, time on target and HIL round trip;
* ``hil_agreement``, ``nmpc_bench``, ``nn_bench``, ``nmpc_quality`` — optional: present only when the workflow
  declares them;
* ``readme`` — config/README.md, the decisions table;
* ``deployed_weights``, ``deployed_image`` — the certified network's weights.json and the firmware image its HIL
  certificate flies (their SHA-256 go into the provenance).

Every input but ``table2`` may be absent; its section then says what is missing.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from towkite.artifacts import read_json_checked, read_parquet_checked
from towkite.paper import NOISE_STD, TABLE2, TEXT
from towkite.report.markdown import markdown_blocks
from towkite.report.numbers import count, fixed, paper_value, percent, plain, sig, signed_percent
from towkite.report.summary import summary_data
from towkite.report.table2 import paper_match
from towkite.verify.guarantee import clopper_pearson_lower, runs_needed
from towkite.verify.ledger import describe_claim

__all__ = ["SECTIONS", "ReportContext", "build_report_data", "read_table2", "table2_columns", "table2_data",
           "paper_violation_text", "thrust_text", "violation_text"]

#: Section headings, in order: section key → heading.
SECTIONS: dict[str, str] = {
    "overview": "What was reproduced",
    "decisions": "Decisions the paper leaves open",
    "table2": "Table II",
    "trajectory": "Fig. 2: kite trajectory",
    "timeseries": "Fig. 3: thrust, input and wind",
    "backoff": "Backoff: eta-sweep and confidence bound",
    "certification": "Certification of the deployed controller",
    "training": "Network training and feature choice",
    "noise": "Noise robustness",
    "embedded": "Embedded implementation",
    "speed": "Speed",
    "provenance": "Provenance",
}


@dataclass(frozen=True)
class ReportContext:
    """What the report needs from the config besides the artifacts.

    Attributes
    ----------
    campaigns : mapping
        The config's ``campaigns`` section.
    models : sequence of str
        The networks trained (config ``models``), in order.
    t_e : float
        Estimator and plant step [s].
    h_min : float
        Minimum height [m].
    horizon : int
        NMPC prediction horizon N.
    solver : str
        The NMPC solver (config ``nmpc_solver.name``).
    layers, width : int
        Network size (hidden layers × neurons).
    features : str
        The default network input (config ``train.features``): Table II's network columns prefer it.
    firmware_model : str or None
        The network whose firmware size.json and timing.json describe (``None``: no firmware).
    readme : str
        The decisions file as the report names it (e.g. ``config/README.md``).
    absent : mapping
        Optional input → how to make it, for every optional input the report does not have.
    """

    campaigns: Mapping[str, Mapping[str, Any]]
    models: Sequence[str]
    t_e: float
    h_min: float
    horizon: int
    solver: str
    layers: int
    width: int
    features: str
    firmware_model: str | None
    readme: str
    absent: Mapping[str, str]


# ------------------------------------------------------------------------------------------------ helpers
def _read_json(path: str | None) -> Any:
    if not path:
        return None
    return read_json_checked(path, f"the workflow (snakemake --force {path})")


def _image(path: str | None, root: str | os.PathLike) -> str | None:
    """``path`` as typst reads it: absolute from the compile root ``root``."""
    if not path:
        return None
    return "/" + os.path.relpath(os.path.abspath(path), os.path.abspath(root)).replace(os.sep, "/")


def thrust_text(v: Any) -> str:
    """A thrust [kN] as the report prints it: to 0.1 kN."""
    return fixed(v, 1)


def violation_text(v: Any) -> str:
    """A violation [m] as the report prints it: two significant digits, below 0.01 m with a power of ten."""
    return sig(v, 2, small=1e-2)


def _eta_spec(eta: Any) -> str:
    if isinstance(eta, Mapping):
        lo, hi = eta.get("uniform", [None, None])
        return f"U[{plain(lo)}, {plain(hi)}]"
    return plain(eta)


def _ms(seconds: Any) -> str:
    return sig(1000.0 * float(seconds), 3) if seconds is not None else sig(None, 3)


def read_table2(path: str | os.PathLike) -> pd.DataFrame:
    """table2.csv as written by rule ``table2`` (empty ``features`` and ``paper_eta`` cells as ``""``)."""
    tab = pd.read_csv(path, keep_default_na=False, na_values=[""])
    for col in ("features", "paper_eta"):
        tab[col] = tab[col].fillna("")
    return tab


# ------------------------------------------------------------------------------------------------ overview
def _overview(ctx: ReportContext) -> dict[str, Any]:
    rows, solves, runs = [], 0, 0
    for name, c in ctx.campaigns.items():
        calls = int(round(float(c["duration"]) / float(c["t_c"]))) * int(c["runs"])
        solves += calls if c["controller"] == "rnmpc" or c.get("label") == "rnmpc" else 0  # labelled: one per call
        runs += int(c["runs"])
        controller = c["controller"] + (f" + {c['label']} labels" if c.get("label") else "")
        rows.append({"campaign": name, "controller": controller, "model": c.get("model") or "–",
                     "eta": _eta_spec(c["eta"]), "t_c_ms": plain(1000.0 * float(c["t_c"])),
                     "noise_std": plain(c["noise_std"]), "runs": count(c["runs"]),
                     "duration_s": plain(c["duration"]), "role": c.get("role", "test"),
                     "source": c.get("source", "host")})
    return {"campaigns": count(len(ctx.campaigns)), "runs": count(runs), "t_e_s": plain(ctx.t_e),
            "nmpc_solves": count(solves), "horizon": plain(ctx.horizon), "solver": ctx.solver,
            "networks": count(len(ctx.models)), "layers": plain(ctx.layers), "width": plain(ctx.width),
            "table": rows}


def _decisions(inputs: Mapping[str, str], ctx: ReportContext, skip: Sequence[str]) -> dict[str, Any]:
    path = inputs.get("readme")
    blocks = markdown_blocks(Path(path).read_text(encoding="utf-8"), skip) if path else None
    return {"source": ctx.readme, "blocks": blocks}


# ------------------------------------------------------------------------------------------------ Table II
def table2_columns(tab: pd.DataFrame, preferred_features: str) -> list[dict[str, Any]]:
    """The paper's eight Table II columns with our matching rows.

    A row belongs to a paper column by its ``paper_eta`` (decided from the campaign's config η by
    :func:`towkite.report.table2.paper_eta_kind`), method, t_c and noise level. For every column of
    :data:`towkite.paper.TABLE2`: ``paper`` (its values), ``ours`` (the row shown first: a HIL network row
    when there is one, otherwise the host row) and ``host`` (the host row, when ``ours`` is HIL). Among
    several matching host rows the one with ``preferred_features`` wins, then table order.
    """
    cols = []
    records = tab.to_dict("records")
    for col in TABLE2:
        matches = []
        for r in records:
            method = "nn" if r["method"] == "nnq" else r["method"]
            kind = r.get("paper_eta") or None
            if paper_match(method, kind, int(r["t_c_ms"]), float(r["noise_std"])) is col:
                matches.append(r)
        hil = [r for r in matches if r["source"] == "hil" and col["method"] == "nn"]
        host = [r for r in matches if r["source"] == "host" and r["method"] == col["method"]]
        host.sort(key=lambda r: 0 if (r.get("features") or "") in ("", preferred_features) else 1)
        hil.sort(key=lambda r: 0 if r["method"] == "nn" else 1)
        ours = hil[0] if hil else (host[0] if host else None)
        cols.append({"paper": col, "ours": ours, "host": host[0] if (hil and host) else None})
    return cols


def fallback_text(row: Mapping[str, Any]) -> str:
    """The failed controller calls of a Table II row (each recorded with its fallback): "0.11 % (31 of 28,020)"."""
    calls, failed = int(row["calls"]), int(row["failed_calls"])
    if calls == 0:
        return "–"
    return f"{sig(100.0 * failed / calls, 2) if failed else '0'} % ({count(failed)} of {count(calls)})"


def paper_violation_text(v: Any) -> str:
    """A violation of the paper [m]: its digits, below 0.01 m with a power of ten."""
    return paper_value(v, small=1e-2)


_METRICS = {"thrust": ("thrust_avg_kN", thrust_text, paper_value),
            "violation_avg": ("violation_avg_m", violation_text, paper_violation_text),
            "violation_max": ("violation_max_m", violation_text, paper_violation_text)}


def table2_data(tab: pd.DataFrame, features: str, h_min: float) -> dict[str, Any]:
    """The Table II section: the paper's eight columns beside ours (``columns``) and every row (``rows``).

    ``features`` is the network input preferred where several rows match a column (:func:`table2_columns`),
    ``h_min`` [m] the height bound the violations are measured from.
    """
    columns = []
    for c in table2_columns(tab, features):
        ours, host, paper = c["ours"], c["host"], c["paper"]
        entry: dict[str, Any] = {
            "method": "RNMPC" if paper["method"] == "rnmpc" else "NN",
            "t_c_ms": plain(paper["t_c_ms"]),
            "campaign": ours["campaign"] if ours else None,
            "host_campaign": host["campaign"] if host else None,
            "source": ("HIL" if ours["source"] == "hil" else ours["source"]) if ours else "–",
            "eta": {"ours": plain(ours["eta"]) if ours else "–",
                    "paper": "0" if paper["eta"] == "zero" else plain(TEXT["eta_m"])},
            "runs": {"ours": count(ours["runs"]) if ours else "–", "paper": count(TEXT["test_runs"])},
            "fallback": fallback_text(ours) if ours else "–",
        }
        for key, (column, ours_fmt, paper_fmt) in _METRICS.items():
            entry[key] = {"ours": ours_fmt(ours[column]) if ours else "–",
                          "host": ours_fmt(host[column]) if host else None, "paper": paper_fmt(paper[column])}
        columns.append(entry)
    rows = [{"campaign": r["campaign"], "method": r["method"], "source": r["source"],
             "features": r["features"] or "–", "eta": plain(r["eta"]), "t_c_ms": plain(r["t_c_ms"]),
             "noise_std": plain(r["noise_std"]), "thrust": thrust_text(r["thrust_avg_kN"]),
             "violation_avg": violation_text(r["violation_avg_m"]),
             "violation_max": violation_text(r["violation_max_m"]), "runs": count(r["runs"]),
             "fallback": fallback_text(r)}
            for r in tab.to_dict("records")]
    return {"columns": columns,
            "hil_columns": [i + 1 for i, c in enumerate(columns) if c["source"].startswith("HIL")],
            "missing_columns": sum(c["campaign"] is None for c in columns),
            "features": features, "paper_noise_std": plain(NOISE_STD), "paper_eta": plain(TEXT["eta_m"]),
            "h_min": plain(h_min), "rows": rows}


# ------------------------------------------------------------------------------------------------ figures
def _figure_runs(inputs: Mapping[str, str], run: int) -> dict[str, pd.DataFrame]:
    frames = {}
    for key in ("rnmpc", "nn"):
        if inputs.get(f"camp_{key}"):
            df = read_parquet_checked(inputs[f"camp_{key}"])
            frames[key] = df[df["run"] == run].sort_values("t")
    return frames


def _draw(df: pd.DataFrame) -> dict[str, str]:
    r = df.iloc[0]
    return {"E0": fixed(r["E0"], 2), "v_m": fixed(r["v_m"], 2), "v_A": fixed(r["v_A"], 2),
            "v_f": fixed(r["v_f"], 3), "eta": plain(r["eta"]), "t_c_ms": plain(round(1000.0 * r["t_c"])),
            "noise_std": plain(r["noise_std"])}


def _figures(inputs: Mapping[str, str], settings: Mapping[str, Any], ctx: ReportContext,
             root: str | os.PathLike) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    fc = settings["figure_campaigns"]
    run = int(settings["figure_run"])
    frames = _figure_runs(inputs, run)
    if len(frames) != 2:
        return None, None
    rn, nn = frames["rnmpc"], frames["nn"]
    common = {"run": plain(run), "rnmpc": fc["rnmpc"], "nn": fc["nn"], "h_min": plain(ctx.h_min)}
    trajectory = timeseries = None
    if inputs.get("fig_trajectory"):
        trajectory = {**common, "image": _image(inputs["fig_trajectory"], root), "draw": _draw(rn),
                      "paper_eta": plain(TEXT["eta_m"]),
                      "min_height_m": {"rnmpc": fixed(rn["height_m"].min(), 1), "nn": fixed(nn["height_m"].min(), 1)}}
    if inputs.get("fig_timeseries"):
        du = (float(np.abs(rn["u"].to_numpy() - nn["u"].to_numpy()).max()) if len(rn) == len(nn) else float("nan"))
        timeseries = {**common, "image": _image(inputs["fig_timeseries"], root), "draw": _draw(nn),
                      "mean_thrust_kN": {"rnmpc": thrust_text(rn["thrust_kN"].mean()),
                                         "nn": thrust_text(nn["thrust_kN"].mean())},
                      "max_input_difference": sig(du, 2)}
    return trajectory, timeseries


# ------------------------------------------------------------------------------------------------ backoff
#: The level of p_sat the report reads off each fitted curve (the certificates' target).
P_SAT_LEVEL = 0.99


def curve_summary(fit: Mapping[str, Any], eta: float) -> dict[str, Any]:
    """What the report says of one fitted p_sat curve of ``psat.json``: its value at the chosen backoff ``eta`` [m]
    and the smallest grid η [m] where it reaches :data:`P_SAT_LEVEL` (None: not within the curve's grid).

    An unfitted curve (``p_sat`` None) gives its ``reason`` instead.
    """
    if fit.get("p_sat") is None:
        return {"fitted": False, "reason": fit.get("reason") or "not fitted", "p_at_eta": None, "eta_level_m": None,
                "level": plain(P_SAT_LEVEL)}
    grid, p = np.asarray(fit["eta"], dtype=float), np.asarray(fit["p_sat"], dtype=float)
    reached = np.flatnonzero(p >= P_SAT_LEVEL)
    return {"fitted": True, "reason": None, "p_at_eta": fixed(float(np.interp(eta, grid, p)), 3),
            "eta_level_m": plain(float(grid[reached[0]])) if reached.size else None, "level": plain(P_SAT_LEVEL)}


def _backoff(inputs: Mapping[str, str], root: str | os.PathLike) -> dict[str, Any] | None:
    psat = _read_json(inputs.get("psat"))
    if psat is None:
        return None
    paper_eta = float(psat.get("eta_paper", psat["eta"]))
    curves = [dict(model=label, **curve_summary(psat.get(key) or {}, float(psat["eta"])),
                   p_at_paper_eta=curve_summary(psat.get(key) or {}, paper_eta)["p_at_eta"])
              for key, label in (("svm", "SVM"), ("gp", "GP"))]
    return {"image": _image(inputs.get("fig_eta_sweep"), root), "campaign": psat["campaign"],
            "runs": count(psat["n_runs"]), "violated": count(psat["n_violated"]),
            "window_s": plain(psat["window_s"]), "eta_sat_m": plain(psat["eta_sat"]), "eta_m": plain(psat["eta"]),
            "eta_source": psat["eta_source"], "grid_m": plain(psat["eta_grid_m"]),
            "rule": psat.get("rule", "paper"), "eta_paper_m": plain(paper_eta),
            "no_violation": bool(psat["no_violation"]), "curves": curves,
            "paper": {"runs": count(TEXT["sweep_runs"]), "window_s": plain(TEXT["sweep_window_s"]),
                      "eta_sat_m": plain(TEXT["eta_sat_m"]), "eta_m": plain(TEXT["eta_m"])}}


def _guarantee(inputs: Mapping[str, str]) -> dict[str, Any] | None:
    guar = _read_json(inputs.get("guarantee"))
    if guar is None:
        return None
    conf = float(guar["confidence"])
    rows = [{"campaign": name, "controller": g["controller"], "eta_m": plain(g["eta"]),
             "duration_s": plain(g["duration_s"]), "runs": count(g["runs"]), "satisfied": count(g["satisfied"]),
             "violated": count(g["violated"]), "p_hat": fixed(g["p_hat"], 3), "p_sat_lower": fixed(g["p_sat_lower"], 3),
             "violation_upper": fixed(g["violation_prob_upper"], 3),
             "min_robustness_m": fixed(g["min_robustness_m"], 1)}
            for name, g in (guar.get("campaigns") or {}).items()]
    need = []
    for r in guar.get("runs_needed") or []:
        check = runs_needed(float(r["epsilon"]), float(r["delta"]))
        if check != int(r["runs"]):
            raise ValueError(f"guarantee.json's runs_needed: {r['runs']} runs for epsilon = {r['epsilon']}, delta = "
                             f"{r['delta']} disagrees with towkite.verify.guarantee.runs_needed = {check}; "
                             "rerun rule `guarantee`")
        need.append({"p": plain(1 - float(r["epsilon"])), "confidence": percent(1 - float(r["delta"]), 2),
                     "runs": count(r["runs"])})
    n_paper = int(TEXT["test_runs"])
    lower = clopper_pearson_lower(n_paper, n_paper, conf)
    return {"confidence": percent(conf, 2), "rows": rows, "runs_needed": need, "paper_runs": count(n_paper),
            "paper_lower": fixed(lower, 3), "paper_violation_upper": percent(1 - lower, 2)}


#: The network's target on the validation draws: its 99.9 % dip quantile at most this far above the RNMPC's largest
#: dip [m] (the report's "within" column).
DIP_TARGET_M = 1.0


def _certification(inputs: Mapping[str, str], root: str | os.PathLike) -> dict[str, Any] | None:
    """The certified rule, the network's progress per step and the certificates (psat.json, guarantee.json)."""
    guar, psat = _read_json(inputs.get("guarantee")), _read_json(inputs.get("psat"))
    if guar is None or psat is None or "certificates" not in guar:
        return None
    rule = psat.get("certified") or {}
    tail = rule.get("tail_check") or {}
    certs = [_certificate_row(c) for c in guar["certificates"]]
    largest = rule.get("largest_dip_m")
    progress = [{"campaign": p["campaign"], "model": p["model"], "draw_set": p.get("draw_set") or "–",
                 "eta_m": plain(p["eta"]), "runs": count(p["runs"]),
                 "violated": count(p["violated"]), "rate": percent(p["violated"] / p["runs"], 2),
                 "worst_m": fixed(p["worst_dip_m"], 2), "q99_m": fixed(p["q99_m"], 2), "q999_m": fixed(p["q999_m"], 2),
                 "q999_within": (None if largest is None else bool(p["q999_m"] <= largest + DIP_TARGET_M)),
                 "lost_figure": "–" if "figure_eight" not in p else count(p["figure_eight"]["lost"])}
                for p in guar["progress"]]
    joint = guar["joint"]
    return {
        "rule": psat["rule"], "eta_m": plain(psat["eta"]), "eta_source": psat["eta_source"],
        "eta_paper_m": plain(psat["eta_paper"]),
        "eta_certified_m": None if psat.get("eta_certified") is None else plain(psat["eta_certified"]),
        "largest_dip_m": None if largest is None else fixed(largest, 2),
        "margin_m": None if not rule else plain(rule["margin_m"]),
        "n_dips": None if not rule else count(rule["n_dips"]),
        "epsilon": None if not rule else sig(rule["epsilon"], 3),
        "rule_confidence": None if not rule else percent(rule["confidence"], 2),
        "dip_campaigns": ", ".join(rule.get("dip_campaigns") or []),
        "tail_verdict": rule.get("tail_verdict"),
        "ks_p": None if tail.get("ks_pvalue") is None else sig(tail["ks_pvalue"], 2),
        "fisher_p": None if not tail else sig(tail["fisher_pvalue"], 2),
        "tail_quantile": None if not tail else plain(tail["tail_quantile"]),
        "dip_target_m": plain(DIP_TARGET_M),
        "image": _image(inputs.get("fig_dips"), root),
        "progress": progress,
        "certificates": certs,
        "joint": {"names": ", ".join(joint["names"]), "confidence": confidence_text(joint["confidence"]),
                  "families": ", ".join(joint["families"]), "registered": bool(joint["registered"]),
                  "passed": bool(joint["passed"])},
        "families": [_family_row(f) for f in guar.get("families") or []],
        "earlier": _earlier_regime(guar.get("families") or []),
        "ledger": guar.get("ledger") or "",
    }


def confidence_text(value: float | None) -> str:
    """A confidence as a percentage with up to four significant digits (``99.75 %``, ``65 %``), ``–`` for None."""
    return "–" if value is None else f"{round(100.0 * float(value), 4):g} %"


def _certificate_row(c: Mapping[str, Any]) -> dict[str, Any]:
    """A certificate of guarantee.json as the report shows it, with what the ledger says of it."""
    result, differs = c["ledger_result"], None
    if c["registered"]:
        ledger = f"reproduces ledger row {c['ledger_row']}"
        if result is not None and not c["reproduces"]:
            differs = (f"this flight differs from the ledger's result (row {result['row']}: {result['violated']} "
                       f"violated, {'passed' if result['passed'] else 'failed'})")
    else:
        ledger = ("not the registered controller: this certificate is an unregistered attempt and the ledger's "
                  "claims do not apply to it")
    return {"name": c["name"], "source": c["source"], "controller": c["controller"], "model": c["model"] or "",
            "claim": describe_claim(c.get("claim") or ""),
            "eta_m": plain(c["eta"]), "draw_set": c["draw_set"], "runs": count(c["runs"]),
            "satisfied": count(c["satisfied"]), "violated": count(c["runs"] - c["satisfied"]),
            "p_sat_lower": fixed(c["p_sat_lower"], 4), "target": plain(c["target"]),
            "confidence": confidence_text(c["confidence"]), "delta": plain(c["delta"]),
            "family": c["family"] or "–", "family_confidence": confidence_text(c["family_confidence"]),
            "family_statements": c["family_statements"], "network": (c["network_sha256"] or "")[:12],
            "registered": bool(c["registered"]), "ledger": ledger, "differs": differs,
            "passed": bool(c["passed"])}


def _family_row(f: Mapping[str, Any]) -> dict[str, Any]:
    return {"family": f["family"], "current": bool(f["current"]), "statements": count(f["statements"]),
            "flown": count(f["flown"]), "deltas": ", ".join(plain(d) for d in f["deltas"]) or "–",
            "confidence": confidence_text(f["confidence"]),
            "budget": "–" if f.get("budget") is None else count(f["budget"]),
            "delta": "–" if f.get("delta") is None else plain(f["delta"]),
            "worst": "–" if f.get("budget") is None else confidence_text(max(0.0, 1.0 - f["budget"] * f["delta"]))}


def _plural(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _earlier_regime(families: list[Mapping[str, Any]]) -> str | None:
    """One sentence on what the families before the current one give, or None when there are none."""
    earlier = [f for f in families if not f["current"] and f["statements"]]
    if not earlier:
        return None
    each = "; ".join(f"{f['family']}, {_plural(f['statements'], 'statement')} at δ = "
                     f"{', '.join(plain(d) for d in f['deltas'])}: ≥ {confidence_text(f['confidence'])}"
                     for f in earlier)
    together = max(0.0, 1.0 - sum(f["risk"] for f in earlier))
    flights = max(f["flights"] for f in earlier)
    return (f"The earlier regime made {_plural(flights, 'certificate flight')}, every one of which could have been "
            f"deployed had it passed, so by the union bound each of its certificates holds only with the confidence "
            f"of its family ({each}) and all of them together with ≥ {confidence_text(together)}.")


# ------------------------------------------------------------------------------------------------ training
def _training(inputs: Mapping[str, str], settings: Mapping[str, Any], ctx: ReportContext,
              by_campaign: Mapping[str, Mapping[str, Any]], root: str | os.PathLike) -> dict[str, Any]:
    metrics = {m: _read_json(inputs.get(f"metrics_{m}")) for m in ctx.models}
    models = [{"model": m, "features": met["features"], "n_train": count(met["n_train"]),
               "n_val": count(met["n_val"]), "n_train_runs": count(met["n_train_runs"]),
               "n_val_runs": count(met["n_val_runs"]), "epochs": count(met["epochs"]),
               "best_epoch": count(met["best_epoch"]), "train_mse": sig(met["train_mse_u2"], 2),
               "val_mse": sig(met["val_mse_u2"], 2), "val_max_error": sig(met["val_max_abs_error"], 2)}
              for m, met in metrics.items() if met is not None]
    losses = [{"model": m, "image": _image(inputs[f"fig_loss_{m}"], root)} for m in ctx.models
              if inputs.get(f"fig_loss_{m}")]
    features = []
    for feat, camp in (settings["feature_comparison"] or {}).items():  # null: no input study in this run
        r = by_campaign.get(camp)
        if r is None:
            continue
        model = (ctx.campaigns.get(camp) or {}).get("model")
        met = metrics.get(model) if model else None
        features.append({"features": feat, "campaign": camp, "model": model or "–",
                         "val_mse": sig(met["val_mse_u2"], 2) if met else "–",
                         "thrust": thrust_text(r["thrust_avg_kN"]),
                         "violation_avg": violation_text(r["violation_avg_m"]),
                         "violation_max": violation_text(r["violation_max_m"]), "runs": count(r["runs"])})
    return {"layers": plain(ctx.layers), "width": plain(ctx.width), "models": models, "loss_figures": losses,
            "features": features, "feature_study": settings["feature_comparison"] is not None}


def _noise(settings: Mapping[str, Any], by_campaign: Mapping[str, Mapping[str, Any]]) -> dict[str, Any] | None:
    nz = settings["noise"]
    base = by_campaign.get(nz.get("base"))
    if base is None:
        return None
    paper = {"low": TEXT["noise_low_thrust_change_pct"], "base": 0.0, "high": TEXT["noise_high_thrust_change_pct"]}
    rows = []
    for key in ("low", "base", "high"):
        r = by_campaign.get(nz.get(key))
        if r is None:
            continue
        change = 100.0 * (float(r["thrust_avg_kN"]) / float(base["thrust_avg_kN"]) - 1.0)
        rows.append({"level": key, "campaign": r["campaign"], "noise_std": plain(r["noise_std"]),
                     "thrust": thrust_text(r["thrust_avg_kN"]),
                     "change": signed_percent(change, 2) if key != "base" else "0",
                     "paper_change": signed_percent(paper[key], 1) if key != "base" else "0",
                     "violation_avg": violation_text(r["violation_avg_m"]),
                     "violation_max": violation_text(r["violation_max_m"]), "runs": count(r["runs"])})
    return {"base": base["campaign"], "t_c_ms": plain(base["t_c_ms"]), "noise_std": plain(base["noise_std"]),
            "rows": rows, "paper": {"low_std": plain(TEXT["noise_low_std"]), "high_std": plain(TEXT["noise_high_std"]),
                                    "low_change": signed_percent(TEXT["noise_low_thrust_change_pct"], 1),
                                    "high_change": signed_percent(TEXT["noise_high_thrust_change_pct"], 1)}}


# ------------------------------------------------------------------------------------------------ embedded
def _kB(n_bytes: Any) -> str:
    return sig(float(n_bytes) / 1000.0, 3)


def _qemu_machine(round_trip: Mapping[str, Any] | None) -> str | None:
    args = str((round_trip or {}).get("qemu_args") or "").split()
    return args[args.index("-M") + 1] if "-M" in args[:-1] else None


def _embedded(inputs: Mapping[str, str], ctx: ReportContext) -> dict[str, Any]:
    size = _read_json(inputs.get("fw_size"))
    timing = _read_json(inputs.get("fw_timing"))
    trip = _read_json(inputs.get("fw_round_trip"))
    hil = _read_json(inputs.get("hil_agreement"))
    out: dict[str, Any] = {"model": ctx.firmware_model, "size": None, "timing": None, "round_trip": None,
                           "hil": None, "hil_absent": ctx.absent.get("hil_agreement")}
    if size is not None:
        q = size.get("q15") or {}
        out["size"] = {
            "total_kB": _kB(size["total_bytes"]), "flash_kB": _kB(size["flash_bytes"]),
            "ram_kB": _kB(size["ram_static_bytes"] + size["stack_high_water"]),
            "ram_static_B": count(size["ram_static_bytes"]), "stack_high_water_B": count(size["stack_high_water"]),
            "stack_reserve_B": count(size["stack_reserve"]),
            "q15_total_kB": _kB(q["total_bytes"]) if q.get("total_bytes") is not None else None,
            "paper_total_kB": paper_value(TEXT["footprint_kB"]), "paper_flash_kB": plain(TEXT["flash_kB"]),
            "paper_ram_kB": plain(TEXT["ram_kB"])}
    if timing is not None:
        shift = int(timing["icount_shift"])
        out["timing"] = {
            "cpu": "Arm Cortex-M3", "machine": _qemu_machine(trip), "icount_shift": plain(shift),
            "ns_per_instruction": plain(2 ** shift), "ticks_per_instruction": fixed(timing["ticks_per_instruction"], 3),
            "cpi": plain(timing["cpi_assumed"]), "clock_MHz": plain(float(timing["clock_hz"]) / 1e6),
            "paper_clock_MHz": plain(TEXT["clock_MHz"]), "steps": count(timing["steps"]),
            "ekf_instructions": count(timing["ekf_instructions"]), "ekf_ms": sig(timing["ekf_ms_at_clock"], 3),
            "nn_instructions": count(timing["nn_instructions"]), "nn_ms": sig(timing["nn_ms_at_clock"], 3),
            "nnq_instructions": count(timing.get("nnq_instructions")), "nnq_ms": sig(timing.get("nnq_ms_at_clock"), 3),
            "frame_ms": sig(timing["frame_ms_at_clock"], 2), "slack_ms": fixed(timing["slack_ms_at_50ms"], 1),
            "slack_period_ms": plain(timing["slack_period_ms"]),
            "paper": {"ekf_ms": paper_value(TEXT["ekf_ms"]), "nn_ms": paper_value(TEXT["nn_ms"]),
                      "slack_ms": paper_value(TEXT["slack_ms_at_50ms"])}}
    if trip is not None:
        out["round_trip"] = {"median_ms": sig(trip["round_trip_ms_median"], 2),
                             "p95_ms": sig(trip["round_trip_ms_p95"], 2), "steps": count(trip["steps"])}
    if hil is not None:
        targets = hil.get("targets") or {}
        pairs = [{"hil": p["hil"], "host": p["host"], "controller": p["controller"],
                  "thrust_hil": fixed(p["thrust_hil_kN"], 3), "thrust_host": fixed(p["thrust_host_kN"], 3),
                  "rel_diff": sig(p["thrust_rel_diff"], 2),
                  "violation_max_hil": violation_text(p["violation_max_hil_m"]),
                  "violation_max_host": violation_text(p["violation_max_host_m"]), "runs": count(p["runs"])}
                 for p in hil.get("closed_loop_pairs") or []]
        out["hil"] = {
            "replay_campaign": hil["replay_campaign"], "replay_model": hil["replay_model"],
            "replay_runs": count(len(hil["replay_runs"])), "replay_steps": count(hil["replay_steps"]),
            "max_du": sig(hil["replay_max_abs_du"], 2), "max_dx": sig(hil["replay_max_abs_dx"], 2),
            "max_dx_angles": sig(hil["replay_max_abs_dx_angles"], 2),
            "q_max_du": sig(hil.get("replay_q_max_abs_du"), 2), "q_max_dx": sig(hil.get("replay_q_max_abs_dx"), 2),
            "target_du": sig(targets.get("replay_max_abs_du"), 1, small=1e-2),
            "target_dx": sig(targets.get("replay_max_abs_dx"), 1, small=1e-2),
            "target_rel_diff": percent(targets.get("closed_loop_thrust_rel_diff"), 1), "pairs": pairs}
    return out


# ------------------------------------------------------------------------------------------------ speed
def _controller_times(path: str, name: str) -> dict[str, str] | None:
    df = read_parquet_checked(path, columns=["ctrl", "solve_s"])
    s = df.loc[df["ctrl"].astype(bool), "solve_s"].to_numpy(dtype=float)
    s = s[np.isfinite(s)]
    if s.size == 0:
        return None
    return {"campaign": name, "calls": count(s.size), "median_ms": _ms(np.median(s)), "mean_ms": _ms(s.mean()),
            "p95_ms": _ms(np.percentile(s, 95)), "max_ms": _ms(s.max())}


def _ratio(num: Any, den: Any) -> str | None:
    if num is None or not den:
        return None
    return f"{sig(float(num) / float(den), 2)}×"


def _quality(q: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The closed-loop quality table of ``towkite.tools.nmpc_quality``: one row per solver variant, the paired
    thrust difference against its ``default`` with the t-interval, and the replayed objectives."""
    if q is None:
        return None
    rows = []
    for name, v in q["summary"].items():
        pairs = v.get("paired") or {}
        paired = pairs.get("thrust_diff_pct")
        obj = (q.get("objectives") or {}).get(name) or {}
        rows.append({
            "variant": name, "thrust": fixed(v["thrust_avg_kN"], 2),
            "diff": "—" if paired is None else
            f"{paired['mean']:+.1f} % [{paired['low']:+.1f}, {paired['high']:+.1f}]",
            "more": "—" if paired is None else f"{pairs.get('runs_more_thrust', '–')} of {v['runs']}",
            "violation_max": fixed(v["violation_max_m"], 2), "fallbacks": count(v["fallbacks"]),
            "failed": count(v["failed_solves"]), "iterations": fixed(v["iterations_mean"], 1),
            "cpu_ms": fixed(v["cpu_ms_per_solve"], 1),
            "lower": "—" if not obj.get("compared") else percent(obj["lower_fraction"], 3)})
    loop = q.get("loop") or {}
    return {"rows": rows, "complete": bool(q.get("complete", True)), "runs": count(len(loop.get("runs") or [])),
            "campaign": loop.get("campaign", "–"), "duration_s": plain(loop.get("duration_s", "–")),
            "confidence": percent(q.get("confidence", 0.95), 2), "margin": plain(q.get("objective_margin", 1.0))}


def _speed(inputs: Mapping[str, str], settings: Mapping[str, Any], ctx: ReportContext) -> dict[str, Any]:
    nmpc = _read_json(inputs.get("nmpc_bench"))
    nnb = _read_json(inputs.get("nn_bench"))
    pipe = _read_json(inputs.get("pipeline"))
    out: dict[str, Any] = {"nmpc": None, "nn": None, "pipeline": None,
                           "absent": [{"name": n, "command": how} for n, how in ctx.absent.items()
                                      if n in ("nmpc_bench", "nn_bench", "nmpc_quality")],
                           "quality": _quality(_read_json(inputs.get("nmpc_quality")))}
    if nmpc is not None:
        median = nmpc.get("median_s")

        def opt_ms(key: str) -> str | None:
            return _ms(nmpc[key]) if nmpc.get(key) is not None else None

        out["nmpc"] = {"solver": str(nmpc.get("solver", "fatrop")), "median_ms": opt_ms("median_s"),
                       "mean_ms": opt_ms("mean_s"), "p95_ms": opt_ms("p95_s"),
                       "fatrop_median_ms": opt_ms("fatrop_median_s"),
                       "ipopt_median_ms": opt_ms("baseline_ipopt_median_s"),
                       "dompc_median_ms": opt_ms("dompc_median_s"),
                       "max_du": sig(nmpc["agreement_max_abs_du"], 2) if nmpc.get("agreement_max_abs_du") is not None
                       else None,
                       "speedup_fatrop": _ratio(nmpc.get("fatrop_median_s"), median),
                       "speedup_ipopt": _ratio(nmpc.get("baseline_ipopt_median_s"), median),
                       "speedup_dompc": _ratio(nmpc.get("dompc_median_s"), median)}
    if nnb is not None:
        def opt_us(key: str) -> str | None:
            return sig(1e6 * float(nnb[key]), 3) if nnb.get(key) is not None else None

        def opt_s(key: str) -> str | None:
            return sig(nnb[key], 3) if nnb.get(key) is not None else None

        out["nn"] = {"per_step_median_us": opt_us("per_step_median_s"), "per_step_p95_us": opt_us("per_step_p95_s"),
                     "torch_per_step_median_us": opt_us("torch_per_step_median_s"),
                     "run_70s_wall_s": opt_s("run_70s_wall_s"), "torch_run_70s_wall_s": opt_s("torch_run_70s_wall_s"),
                     "speedup_torch": _ratio(nnb.get("torch_per_step_median_s"), nnb.get("per_step_median_s"))}
    times = []
    # the NMPC's in-loop time only: a host network campaign flies its runs in lockstep, so its solve_s is each run's
    # share of a bank's evaluation, not a call's time (the network's per-call time is the benchmark's, above)
    for key, name in (("camp_speed", settings["speed_campaign"]),):
        if inputs.get(key):
            t = _controller_times(inputs[key], name)
            if t:
                times.append({**t, "controller": (ctx.campaigns.get(name) or {}).get("controller", "–")})
    out["controller_times"] = times
    if pipe is not None:
        out["pipeline"] = {
            "wall_s": fixed(pipe["wall_s"], 1), "cores": plain(pipe["cores"]), "busy_s": fixed(pipe["busy_s"], 1),
            "jobs": count(pipe["jobs"]), "efficiency": fixed(pipe["parallel_efficiency"], 2)
            if pipe.get("parallel_efficiency") is not None else "–",
            "stages": [{"stage": k, "jobs": count(v["jobs"]), "s": fixed(v["s"], 1), "cpu_s": fixed(v["cpu_s"], 1)}
                       for k, v in pipe["stages"].items()],
            "campaign_rule": pipe.get("campaign_rule"),
            "campaigns": [{"campaign": k, "jobs": count(v["jobs"]), "s": fixed(v["s"], 1)}
                          for k, v in (pipe.get("campaigns") or {}).items()]}
    return out


# ------------------------------------------------------------------------------------------------ provenance
def _provenance(prov: Mapping[str, Any]) -> dict[str, Any]:
    git = prov.get("git") or {}
    mach = prov.get("machine") or {}
    return {"commit": git.get("commit"), "git_note": git.get("note") or "no git commit recorded",
            "dirty": bool(git.get("dirty")),
            "config_sha256": prov.get("config_sha256") or "–",
            "machine": {"system": str(mach.get("system", "–")), "arch": str(mach.get("machine", "–")),
                        "cpu": str(mach.get("cpu", "–")), "logical_cpus": plain(mach.get("logical_cpus")),
                        "python": str(mach.get("python", "–"))},
            "packages": [{"package": k, "version": str(v)} for k, v in (prov.get("packages") or {}).items()],
            "deployed": [{"what": str(d["what"]), "sha256": str(d["sha256"])} for d in prov.get("deployed") or []],
            "dispatch": _dispatch(prov.get("dispatch") or {})}


def _dispatch(facts: Mapping[str, Any]) -> list[dict[str, str]]:
    """The processor paths the run pinned (:func:`towkite.pinning.dispatch_facts`), one row per library."""
    if not facts:
        return []
    branch = facts.get("mkl_cbwr_branch")
    branch_text = {3: "COMPATIBLE (3)", 2: "AUTO (2)", 1: "off (1)"}.get(branch, str(branch))
    numpy_targets = facts.get("numpy_dispatch")
    return [
        {"library": "torch", "path": f"kernels {facts.get('torch_capability')}",
         "switch": f"ATEN_CPU_CAPABILITY={facts.get('ATEN_CPU_CAPABILITY')}"},
        {"library": "MKL (torch's)", "path": f"CNR branch {branch_text}",
         "switch": f"MKL_CBWR={facts.get('MKL_CBWR')}"},
        {"library": "numpy", "path": "baseline X86_V2" if numpy_targets == [] else f"dispatch {numpy_targets}",
         "switch": f"NPY_DISABLE_CPU_FEATURES={facts.get('NPY_DISABLE_CPU_FEATURES')}"},
        {"library": "glibc libm", "path": "SSE2 variants" if facts.get("pinned") else "as the processor picks",
         "switch": f"GLIBC_TUNABLES={facts.get('GLIBC_TUNABLES')}"},
        {"library": "OpenBLAS (numpy's)", "path": "the machine's kernel (not pinned)",
         "switch": f"OPENBLAS_CORETYPE={facts.get('OPENBLAS_CORETYPE')}"},
    ]


# ------------------------------------------------------------------------------------------------ the report
def build_report_data(inputs: Mapping[str, str], settings: Mapping[str, Any], ctx: ReportContext,
                      provenance: Mapping[str, Any], root: str | os.PathLike) -> dict[str, Any]:
    """The content of ``report.json``.

    Parameters
    ----------
    inputs : mapping
        Named input paths (see the module docstring); ``table2`` is required.
    settings : mapping
        :func:`towkite.report.settings.report_settings`.
    ctx : ReportContext
        The config facts the report states.
    provenance : mapping
        :func:`towkite.provenance.collect`'s ``git``, ``config_sha256``, ``packages`` and ``machine``.
    root : path-like
        The typst compile root: figure paths are stored relative to it.

    Returns
    -------
    dict
        ``title``, ``headings`` (:data:`SECTIONS`), ``summary`` (the first page, :mod:`towkite.report.summary`) and
        one entry per section key; a section whose inputs are missing is ``None``.
    """
    tab = read_table2(inputs["table2"])
    by_campaign = {r["campaign"]: r for r in tab.to_dict("records")}
    trajectory, timeseries = _figures(inputs, settings, ctx, root)
    certification = _certification(inputs, root)
    return {
        "title": settings["title"],
        "headings": dict(SECTIONS),
        "summary": summary_data(table2_columns(tab, ctx.features), guarantee=_read_json(inputs.get("guarantee")),
                                size=_read_json(inputs.get("fw_size")), timing=_read_json(inputs.get("fw_timing")),
                                nmpc=_read_json(inputs.get("nmpc_bench")), nmpc_absent=ctx.absent.get("nmpc_bench"),
                                h_min=ctx.h_min, claim_section="certification" if certification else "backoff"),
        "overview": _overview(ctx),
        "decisions": _decisions(inputs, ctx, settings["readme_skip_sections"]),
        "table2": table2_data(tab, ctx.features, ctx.h_min),
        "trajectory": trajectory,
        "timeseries": timeseries,
        "backoff": _backoff(inputs, root),
        "guarantee": _guarantee(inputs),
        "certification": certification,
        "training": _training(inputs, settings, ctx, by_campaign, root),
        "noise": _noise(settings, by_campaign),
        "embedded": _embedded(inputs, ctx),
        "speed": _speed(inputs, settings, ctx),
        "provenance": _provenance(provenance),
    }

