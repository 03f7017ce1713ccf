"""The reproduction report (issue 6): a typst document assembled from the pipeline's artifacts → PDF.

Every number in the document is read from an artifact under ``results/`` (or computed from one); the
paper's reference values come from :data:`towkite.report.table2.PAPER_TABLE2` and :data:`PAPER_VALUES`, a clearly
labelled dict of the numbers the paper prints in its text. The document has no date and no time, and the
figures are PNGs without metadata, so the same inputs give the same PDF bytes.

Inputs are named (:func:`report_inputs`); a missing one raises :class:`MissingArtifactError` naming the
rule (stage) that should have made it (:data:`STAGES`). The input set is a function of the config and the
workflow's rules only, never of which files happen to exist: an optional artifact (:data:`OPTIONAL`) is an
input when a rule of the workflow makes it or ``report.require`` lists it, and only inputs are read.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from towkite.artifacts import replace_atomic, write_bytes_atomic, write_text_atomic
from towkite.paper import NOISE_STD as PAPER_NOISE_STD
from towkite.paper import TABLE2 as PAPER_TABLE2
from towkite.report.table2 import format_cell, paper_match
from towkite.verify.psat import verification_settings

#: Numbers the paper prints in its text (Lucia et al., §VI-C/D) — reference values, never results of ours.
PAPER_VALUES: dict[str, Any] = {
    "sweep_runs": 100,                 # §VI-C: 100 runs with η ~ U[0, 10]
    "sweep_window_s": 20.0,            # §VI-C: one cycle ≈ 20 s
    "eta_sat_m": 4.7,                  # §VI-C
    "eta_m": 5.0,                      # §VI-C: the chosen backoff
    "test_runs": 60,                   # Table II: 60 simulations per column
    "noise_low_thrust_change_pct": 0.4,    # §VI-C: +0.4 % thrust at σ = 0.001
    "noise_high_thrust_change_pct": -2.7,  # §VI-C: −2.7 % thrust at σ = 0.03
    "noise_low_std": 0.001,
    "noise_high_std": 0.03,
    "footprint_kB": 51.32,             # §VI-D: EKF + network + communication
    "ekf_ms": 23.84,                   # §VI-D, at 89 MHz
    "nn_ms": 6.02,                     # §VI-D, at 89 MHz
    "slack_ms_at_50ms": 20.14,         # §VI-D: buffer at t_c = 0.05 s
    "clock_MHz": 89.0,                 # §VI-D: ARM Cortex-M3
    "ram_kB": 96, "flash_kB": 512,     # §VI-D: the microcontroller
}

#: Default ``report:`` settings (config keys; see :func:`report_settings`).
DEFAULTS: dict[str, Any] = {
    "figure_campaigns": {"rnmpc": "test_rnmpc_eta", "nn": "nn_eta_tc150"},
    "figure_run": 0,
    "feature_comparison": {"x3": "nn_eta0_tc150", "x3u": "nn_eta0_x3u_tc150"},
    "noise": {"base": "nn_eta_tc150", "low": "nn_eta_tc150_noise001", "high": "nn_eta_tc150_noise030"},
    "speed_campaign": "test_rnmpc_eta0",
    "require": [],
    "readme": "config/README.md",
    "readme_skip_sections": ["Keys"],
    "title": "Reproduction: learning-based approximation of robust NMPC with state estimation for a towing kite",
}

#: Optional artifacts of other stages: input name → (path, the stage that makes it). Each is an input of the
#: report when a workflow rule makes it or ``report.require`` lists it — never merely because it exists.
OPTIONAL: dict[str, tuple[str, str]] = {
    "nmpc_bench": ("results/bench/nmpc.json", "`make bench` (the NMPC speed benchmark, issue 2; "
                   "results/bench/nmpc.json)"),
    "nn_bench": ("results/bench/nn.json", "`make bench` (the network speed benchmark; results/bench/nn.json)"),
    "hil_agreement": ("results/hil/agreement.json", "the HIL stage (issue 5, results/hil/agreement.json)"),
}

#: The rule that makes each input (by name or name prefix), for error messages.
STAGES: dict[str, str] = {
    "table2": "rule `table2` (workflow/rules/report.smk)",
    "psat": "rule `fit_psat` (workflow/rules/verify.smk)",
    "psat_png": "rule `fit_psat` (workflow/rules/verify.smk)",
    "guarantee": "rule `guarantee` (workflow/rules/verify.smk)",
    "metrics_": "rule `train` (workflow/rules/learn.smk)",
    "fw_size": "rule `firmware_summary` (workflow/rules/firmware.smk)",
    "fw_timing": "rule `firmware_summary` (workflow/rules/firmware.smk)",
    "pipeline": "rule `pipeline_bench` (workflow/rules/report.smk)",
    "fig_": "rule `figures` (workflow/rules/report.smk)",
    "camp_": "rule `merge` (workflow/rules/simulate.smk)",
    "readme": "the lead's config/README.md (not a rule: a source file)",
    **{k: v[1] for k, v in OPTIONAL.items()},
}

#: Section headings, in order (the tests look for each in the PDF's text).
SECTIONS = (
    "What was reproduced",
    "Decisions the paper leaves open",
    "Table II",
    "Fig. 2: kite trajectory",
    "Fig. 3: thrust, input and wind",
    "Backoff: eta-sweep and confidence bound",
    "Network training and feature choice",
    "Noise robustness",
    "Embedded implementation",
    "Speed",
    "Provenance",
)


class MissingArtifactError(FileNotFoundError):
    """A report input is missing; the message names the stage that should have made it."""


# ------------------------------------------------------------------------------------------ settings/inputs
def report_settings(config: Mapping[str, Any]) -> dict[str, Any]:
    """:data:`DEFAULTS` updated with ``config["report"]`` (unknown keys raise ``ValueError``)."""
    user = dict(config.get("report") or {})
    unknown = sorted(set(user) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"report: unknown key(s) {unknown}; known: {sorted(DEFAULTS)}")
    out = {**DEFAULTS, **user}
    bad = [r for r in out["require"] if r not in OPTIONAL]
    if bad:
        raise ValueError(f"report.require: {bad} are none of {sorted(OPTIONAL)}")
    return out


def stage_of_input(name: str) -> str:
    """The stage that makes report input ``name`` (see :data:`STAGES`)."""
    if name in STAGES:
        return STAGES[name]
    for prefix, stage in STAGES.items():
        if prefix.endswith("_") and name.startswith(prefix):
            return stage
    return "an upstream rule"


def _campaigns(config: Mapping[str, Any]) -> Mapping[str, Any]:
    return config.get("campaigns") or {}


def figure_outputs(config: Mapping[str, Any]) -> dict[str, str]:
    """Outputs of rule ``figures`` (name → PNG under results/figures/), only those the config can feed."""
    s = report_settings(config)
    camps = _campaigns(config)
    out = {}
    fc = s["figure_campaigns"]
    if fc.get("rnmpc") in camps and fc.get("nn") in camps:
        out["fig_trajectory"] = "results/figures/fig2_trajectory.png"
        out["fig_timeseries"] = "results/figures/fig3_timeseries.png"
    if verification_settings(config)["sweep_campaign"] in camps:
        out["fig_eta_sweep"] = "results/figures/eta_sweep.png"  # a copy of psat.png (one rendering)
    for model in config.get("models") or {}:
        out[f"fig_loss_{model}"] = f"results/figures/loss_{model}.png"
    return out


def figure_inputs(config: Mapping[str, Any]) -> dict[str, str]:
    """Inputs of rule ``figures``: the figure campaigns, psat.png and every model's loss.png."""
    s = report_settings(config)
    outs = figure_outputs(config)
    inp = {}
    if "fig_trajectory" in outs:
        inp["camp_rnmpc"] = f"results/campaigns/{s['figure_campaigns']['rnmpc']}.parquet"
        inp["camp_nn"] = f"results/campaigns/{s['figure_campaigns']['nn']}.parquet"
    if "fig_eta_sweep" in outs:
        inp["psat_png"] = "results/verification/psat.png"
    for model in config.get("models") or {}:
        inp[f"loss_{model}"] = f"results/models/{model}/loss.png"
    return inp


def report_inputs(config: Mapping[str, Any], producible: Callable[[str], bool] = lambda p: False,
                  exists: Callable[[str], bool] = os.path.exists) -> dict[str, str]:
    """Named inputs of rule ``report``, from the config only (what its campaigns/models define).

    Parameters
    ----------
    config : mapping
        The validated config.
    producible : callable
        ``producible(path)`` is true when a rule of the workflow makes ``path``; an optional artifact
        (:data:`OPTIONAL`) is an input when it is producible or ``report.require`` lists it. Whether it
        already exists does not matter (a bench file left by ``make bench`` is not read unless required).
    exists : callable
        File test for the README (a source file of the repository, not an artifact).
    """
    s = report_settings(config)
    camps = _campaigns(config)
    ver = verification_settings(config)
    inp: dict[str, str] = {"table2": "results/tables/table2.csv", "pipeline": "results/bench/pipeline.json"}
    inp.update(figure_outputs(config))
    if ver["sweep_campaign"] in camps:
        inp["psat"] = "results/verification/psat.json"
    gcs = ver["guarantee_campaigns"]
    if gcs and all(c in camps for c in gcs):
        inp["guarantee"] = "results/verification/guarantee.json"
    for model in config.get("models") or {}:
        inp[f"metrics_{model}"] = f"results/models/{model}/metrics.json"
    fc = s["figure_campaigns"]
    for key in ("rnmpc", "nn"):
        if fc.get(key) in camps:
            inp[f"camp_{key}"] = f"results/campaigns/{fc[key]}.parquet"
    if s["speed_campaign"] in camps:
        inp["camp_speed"] = f"results/campaigns/{s['speed_campaign']}.parquet"
    if config.get("firmware"):
        inp["fw_size"] = "results/firmware/size.json"
        inp["fw_timing"] = "results/firmware/timing.json"
    for name, (path, _stage) in OPTIONAL.items():
        if name in s["require"] or producible(path):
            inp[name] = path
    if exists(s["readme"]):
        inp["readme"] = s["readme"]
    return inp


def check_inputs(inputs: Mapping[str, str]) -> None:
    """Raise :class:`MissingArtifactError` for the first missing input, naming its stage."""
    missing = [(n, p) for n, p in inputs.items() if not os.path.exists(p)]
    if missing:
        lines = [f"  {p} (input '{n}'): made by {stage_of_input(n)}" for n, p in missing]
        raise MissingArtifactError("report: missing input(s); run the stage that makes each:\n" + "\n".join(lines))


# ------------------------------------------------------------------------------------------- typst helpers
_PUNCT = re.compile(r"([!-/:-@\[-`{-~])")


def esc(text: Any) -> str:
    """``text`` as literal typst markup: every ASCII punctuation character escaped."""
    return _PUNCT.sub(r"\\\1", str(text)).replace("\n", " ")


def tstr(text: Any) -> str:
    """``text`` as a typst string literal."""
    return '"' + str(text).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


_INLINE = re.compile(r"(`[^`]+`)|(\*\*[^*]+\*\*)|(\[[^\]]+\]\([^)\s]+\))")


def md_inline(text: str) -> str:
    """Markdown inline → typst: `code`, **bold**, [text](url); everything else literal."""
    out, pos = [], 0
    for m in _INLINE.finditer(text):
        out.append(esc(text[pos:m.start()]))
        tok = m.group(0)
        if m.group(1):
            out.append(f"#raw({tstr(tok[1:-1])})")
        elif m.group(2):
            out.append(f"#strong[{esc(tok[2:-2])}]")
        else:
            label, url = tok[1:].split("](", 1)
            out.append(f"#link({tstr(url[:-1])})[{esc(label)}]")
        pos = m.end()
    out.append(esc(text[pos:]))
    return "".join(out)


def _split_row(line: str) -> list[str]:
    cells = re.split(r"(?<!\\)\|", line.strip().strip("|") if not line.strip().endswith("\\|") else line.strip()[1:])
    return [c.strip().replace("\\|", "|") for c in cells]


def md_to_typst(md: str, level_offset: int = 1, skip_sections: Sequence[str] = ()) -> str:
    """A small Markdown → typst converter for config/README.md: headings, paragraphs, lists, pipe tables,
    code fences; inline code, bold and links. The first top-level heading is dropped (the section has one).
    Sections whose heading is in ``skip_sections`` are left out (with their subsections)."""
    lines = md.splitlines()
    out: list[str] = []
    i, skipping, skip_level, first_h1 = 0, False, 0, True
    para: list[str] = []

    def flush() -> None:
        if para:
            out.append(md_inline(" ".join(para)) + "\n")
            para.clear()

    while i < len(lines):
        line = lines[i]
        h = re.match(r"^(#{1,6})\s+(.*)$", line)
        if h:
            level = len(h.group(1))
            if skipping and level <= skip_level:
                skipping = False
            if not skipping and h.group(2).strip() in skip_sections:
                flush()
                skipping, skip_level = True, level
            if skipping:
                i += 1
                continue
            flush()
            if level == 1 and first_h1:
                first_h1 = False
            else:
                out.append("=" * (level + level_offset) + " " + md_inline(h.group(2).strip()) + "\n")
            i += 1
            continue
        if skipping:
            i += 1
            continue
        if line.startswith("```"):
            flush()
            j = i + 1
            while j < len(lines) and not lines[j].startswith("```"):
                j += 1
            out.append(f"#raw({tstr(chr(10).join(lines[i + 1:j]))}, block: true)\n")
            i = j + 1
            continue
        if line.strip().startswith("|") and i + 1 < len(lines) and re.match(r"^\s*\|[\s:|-]+\|\s*$", lines[i + 1]):
            flush()
            header = _split_row(line)
            rows = []
            j = i + 2
            while j < len(lines) and lines[j].strip().startswith("|"):
                rows.append(_split_row(lines[j]))
                j += 1
            n = len(header)
            cells = [f"[*{md_inline(c)}*]" for c in header]
            for r in rows:
                r = (r + [""] * n)[:n]
                cells += [f"[{md_inline(c)}]" for c in r]
            widths = "(1fr, 1.6fr, 1.6fr)" if n == 3 else f"(1fr,) * {n}"
            out.append(f"#block(text(size: 7.5pt, table(columns: {widths}, inset: 3pt, align: left, "
                       f"{', '.join(cells)})))\n")
            i = j
            continue
        li = re.match(r"^(\s*)([-*]|\d+\.)\s+(.*)$", line)
        if li:
            flush()
            marker = "-" if li.group(2) in "-*" else "+"
            indent = "  " * (len(li.group(1)) // 2)
            item = [li.group(3)]
            j = i + 1
            while j < len(lines) and lines[j].startswith("  ") and lines[j].strip() and \
                    not re.match(r"^\s*([-*]|\d+\.)\s+", lines[j]):
                item.append(lines[j].strip())
                j += 1
            out.append(f"{indent}{marker} {md_inline(' '.join(item))}\n")
            i = j
            continue
        if not line.strip():
            flush()
            out.append("\n")
            i += 1
            continue
        para.append(line.strip())
        i += 1
    flush()
    return "".join(out)


def _cell(*lines: str) -> str:
    return "[" + " \\ ".join(lines) + "]"


def _grey(markup: str) -> str:
    return f"#text(fill: luma(110), size: 0.9em)[{markup}]"


def num(value: Any, digits: int = 3) -> str:
    """A number for the text (``–`` for None/NaN), as escaped typst markup."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if isinstance(value, (bool, np.bool_)):
        return esc(str(value))
    if isinstance(value, (int, np.integer)):
        return esc(str(int(value)))
    v = float(value)
    if v != 0 and (abs(v) < 10 ** -(digits - 1) or abs(v) >= 1e6):
        return esc(f"{v:.{digits}e}")
    return esc(f"{v:.{digits}g}" if abs(v) < 1 else f"{v:.{digits}f}")


def table(header: Sequence[str], rows: Sequence[Sequence[str]], columns: str | None = None,
          size: str = "8pt", align: str = "right") -> str:
    """A typst table of already-escaped markup cells (header bold)."""
    n = len(header)
    cells = [f"[*{h}*]" for h in header] + [f"[{c}]" for r in rows for c in r]
    cols = columns or f"{n}"
    return (f"#block(text(size: {size}, table(columns: {cols}, inset: 3.5pt, align: (x, y) => if x == 0 "
            f"{{ left }} else {{ {align} }}, {', '.join(cells)})))\n")


def figure(path: str, caption: str, root: str, width: str = "100%") -> str:
    """A typst figure of the PNG at ``path`` (relative to the compile root ``root``)."""
    rel = "/" + os.path.relpath(os.path.abspath(path), os.path.abspath(root)).replace(os.sep, "/")
    return f"#figure(image({tstr(rel)}, width: {width}), caption: [{caption}])\n"


# ---------------------------------------------------------------------------------------------- Table II
def table2_columns(tab: pd.DataFrame, preferred_features: str | None = None) -> list[dict[str, Any]]:
    """The paper's eight Table II columns with our matching rows.

    A row belongs to a paper column by its ``paper_eta`` (decided from the campaign's config η by
    :func:`towkite.report.table2.paper_eta_kind`), method, t_c and noise level.
    For every column of :data:`PAPER_TABLE2`: ``paper`` (its values), ``ours`` (the row shown first: a HIL
    network row when there is one, otherwise the host row) and ``host`` (the host row, when ``ours`` is HIL).
    Among several matching host rows the one with ``preferred_features`` wins, then table order.
    """
    cols = []
    records = tab.to_dict("records")
    for col in PAPER_TABLE2:
        matches = []
        for r in records:
            method = "nn" if r["method"] == "nnq" else r["method"]
            kind = r.get("paper_eta")
            kind = kind if isinstance(kind, str) and kind else None  # the csv's empty cell reads as NaN
            if paper_match(method, kind, int(r["t_c_ms"]), float(r["noise_std"])) is col:
                matches.append(r)
        hil = [r for r in matches if r["source"] == "hil" and col["method"] == "nn"]
        host = [r for r in matches if r["source"] == "host" and r["method"] == col["method"]]
        if preferred_features:
            host.sort(key=lambda r: 0 if (r.get("features") or "") in ("", preferred_features) else 1)
        hil.sort(key=lambda r: 0 if r["method"] == "nn" else 1)
        ours = hil[0] if hil else (host[0] if host else None)
        cols.append({"paper": col, "ours": ours, "host": host[0] if (hil and host) else None})
    return cols


_METRICS = (("thrust_avg_kN", "Thrust (avg.) [kN]"), ("violation_avg_m", "Violation (avg.) [m]"),
            ("violation_max_m", "Violation (max.) [m]"))


def table2_typst(tab: pd.DataFrame, preferred_features: str | None) -> str:
    """Table II in the paper's layout: our value above the paper's (grey) in every cell."""
    cols = table2_columns(tab, preferred_features)
    head = ["Method"] + [("RNMPC" if c["paper"]["method"] == "rnmpc" else "NN") for c in cols]
    rows = []
    rows.append(["Backoff η [m]"] + [
        _cell(esc(format_cell(float(c["ours"]["eta"]), "eta")) if c["ours"] else "–",
              _grey("0" if c["paper"]["eta"] == "zero" else esc(f"{PAPER_VALUES['eta_m']:g}"))) for c in cols])
    rows.append(["Sampling time t#sub[c]; [ms]"] + [esc(c["paper"]["t_c_ms"]) for c in cols])
    for key, label in _METRICS:
        cells = []
        for c in cols:
            lines = [esc(format_cell(c["ours"][key], key)) if c["ours"] else "–"]
            if c["host"] is not None:
                lines.append(esc(f"host {format_cell(c['host'][key], key)}"))
            lines.append(_grey(esc(format_cell(c["paper"][key], key))))
            cells.append(_cell(*lines))
        rows.append([esc(label)] + cells)
    rows.append(["Runs (ours / paper)"] + [
        _cell(esc(format_cell(c["ours"]["runs"], "runs")) if c["ours"] else "–", _grey(esc(PAPER_VALUES["test_runs"])))
        for c in cols])
    rows.append(["Source"] + [
        esc(c["ours"]["source"].upper() + (" + host" if c["host"] is not None else "")) if c["ours"] else "–"
        for c in cols])
    rows.append(["Campaign"] + [
        f"#text(size: 6pt)[{esc(c['ours']['campaign'])}]" if c["ours"] else "–" for c in cols])
    hil_cols = [i + 1 for i, c in enumerate(cols) if c["ours"] is not None and c["ours"]["source"] == "hil"]
    n_missing = sum(c["ours"] is None for c in cols)
    cells = ["[*Method*]"] + [f"[*{h}*]" for h in head[1:]]
    for r in rows:
        cells += [f"[{r[0]}]"] + [c if c.startswith("[") else f"[{c}]" for c in r[1:]]
    body = (f"#block(text(size: 7.5pt, table(columns: (auto,) + (1fr,) * 8, inset: 3.5pt, "
            f"align: (x, y) => if x == 0 {{ left }} else {{ right }}, {', '.join(cells)})))\n")
    note = (f"In every cell: ours (first line) above the paper's value (grey). "
            f"Columns from HIL: {esc(', '.join(map(str, hil_cols))) if hil_cols else 'none (all from the host simulation)'}"
            f"{esc('; HIL cells give the host figure beside them (host …).') if hil_cols else '.'} "
            f"Network columns use the features {esc(preferred_features or '–')} where several match. "
            + (f"{n_missing} column(s) have no matching campaign in the config. " if n_missing else "")
            + f"Paper: noise σ = {esc(PAPER_NOISE_STD)} rad, its backoff η = {esc(PAPER_VALUES['eta_m'])} m; "
            "our backoff columns use the verified η of psat.json. Violation = max(0, h#sub[min]; − h) over all rows "
            "of all runs.\n")
    return body + "\n" + note


def long_table_typst(tab: pd.DataFrame) -> str:
    """Every row of table2.csv (long form, ours only)."""
    keys = ["campaign", "method", "source", "features", "eta", "t_c_ms", "noise_std", "thrust_avg_kN",
            "violation_avg_m", "violation_max_m", "runs"]
    head = ["campaign", "method", "source", "feat.", "η [m]", "t#sub[c]; [ms]", "σ [rad]", "thrust [kN]",
            "viol. avg. [m]", "viol. max. [m]", "runs"]
    rows = [[f"#text(size: 6.5pt)[{esc(format_cell(r[k], k))}]" if k == "campaign" else esc(format_cell(r[k], k)) for k in keys]
            for r in tab.to_dict("records")]
    return table(head, rows, columns="(auto,) * 11", size="7pt")


# ------------------------------------------------------------------------------------------ the document
def _read_json(path: str | None) -> Any:
    if not path:
        return None
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def _kv_rows(obj: Mapping[str, Any], skip: Sequence[str] = ()) -> list[list[str]]:
    rows = []
    for k, v in sorted(obj.items()):
        if k in skip:
            continue
        if isinstance(v, (int, float, str, bool)) or v is None:
            rows.append([esc(k), num(v) if not isinstance(v, str) else esc(v)])
    return rows


def _run_caption(df: pd.DataFrame) -> str:
    r = df.iloc[0]
    return esc(f"E0 = {r['E0']:.2f}, v_m = {r['v_m']:.2f} m/s, v_A = {r['v_A']:.2f} m/s, v_f = {r['v_f']:.3f} 1/s, "
               f"η = {r['eta']:g} m, t_c = {r['t_c'] * 1000:.0f} ms, σ = {r['noise_std']:g} rad")


def _controller_times(df: pd.DataFrame) -> dict[str, float]:
    s = df.loc[df["ctrl"].astype(bool), "solve_s"].to_numpy(dtype=float)
    s = s[np.isfinite(s)]
    if s.size == 0:
        return {}
    return {"calls": int(s.size), "median_s": float(np.median(s)), "mean_s": float(s.mean()),
            "p95_s": float(np.percentile(s, 95)), "max_s": float(s.max())}


def _config_summary(config: Mapping[str, Any]) -> tuple[str, list[list[str]]]:
    camps = _campaigns(config)
    t_e = float(config["sim"]["t_e"])
    rows, solves = [], 0
    for name, c in camps.items():
        n_calls = int(round(float(c["duration"]) / float(c["t_c"]))) * int(c["runs"])
        if c["controller"] == "rnmpc":
            solves += n_calls
        eta = c["eta"] if not isinstance(c["eta"], Mapping) else f"U{c['eta'].get('uniform')}"
        rows.append([f"#text(size: 6.5pt)[{esc(name)}]", esc(c["controller"]), esc(c.get("model", "–")),
                     esc(eta), esc(f"{float(c['t_c']) * 1000:.0f}"), esc(c["noise_std"]), esc(c["runs"]),
                     esc(f"{float(c['duration']):g}"), esc(c.get("role", "test")), esc(c.get("source", "host"))])
    text = (f"The pipeline ran {esc(len(camps))} campaigns ({esc(sum(int(c['runs']) for c in camps.values()))} "
            f"closed-loop runs, t#sub[e]; = {esc(t_e)} s) and about {esc(solves)} robust-NMPC solves (horizon "
            f"N = {esc(config['nmpc']['horizon'])}, solver {esc(config['nmpc']['solver'])}), trained "
            f"{esc(len(config.get('models') or {}))} networks, fitted the backoff curve and bounded the "
            "probability of constraint satisfaction.")
    return text, rows


def build_document(inputs: Mapping[str, str], config: Mapping[str, Any], provenance: Mapping[str, Any],
                   root: str = ".") -> str:
    """The typst source of the report (see :data:`SECTIONS`)."""
    s = report_settings(config)
    h_min = float(config["kite"]["h_min"])
    tab = pd.read_csv(inputs["table2"], keep_default_na=False, na_values=[""])
    tab["features"] = tab["features"].fillna("")
    by_campaign = {r["campaign"]: r for r in tab.to_dict("records")}
    pre_features = (config.get("train") or {}).get("features")
    psat = _read_json(inputs.get("psat"))
    guar = _read_json(inputs.get("guarantee"))
    pipe = _read_json(inputs.get("pipeline"))
    doc: list[str] = []
    add = doc.append
    add("#set document(title: " + tstr(s["title"]) + ", author: \"towkite pipeline\", date: none)\n")
    add("#set page(paper: \"a4\", margin: (x: 1.8cm, y: 2cm), numbering: \"1\")\n")
    add("#set text(font: \"Libertinus Serif\", size: 10pt, lang: \"en\")\n")
    add("#set par(justify: true)\n#set heading(numbering: \"1.1\")\n")
    add("#show raw: set text(font: \"DejaVu Sans Mono\", size: 0.85em)\n")
    add(f"#align(center, text(size: 15pt, weight: \"bold\")[{esc(s['title'])}])\n")
    add("#align(center)[" + esc("Generated by the report rule from the pipeline's artifacts: every number below "
        "is read from a file under results/; the paper's values (grey or labelled) come from "
        "towkite.report.table2.PAPER_TABLE2 and towkite.report.document.PAPER_VALUES.") + "]\n")

    # 1 ---------------------------------------------------------------------------------------------------
    add(f"= {esc(SECTIONS[0])}\n")
    text, rows = _config_summary(config)
    add(text + "\n\n")
    add(table(["campaign", "ctrl.", "model", "η [m]", "t#sub[c]; [ms]", "σ [rad]", "runs", "T [s]", "role",
               "source"], rows, columns="(auto,) * 10", size="7pt"))
    add(f"= {esc(SECTIONS[1])}\n")
    if inputs.get("readme"):
        md = Path(inputs["readme"]).read_text(encoding="utf-8")
        add(f"From {esc(s['readme'])}:\n\n")
        add(md_to_typst(md, level_offset=0, skip_sections=s["readme_skip_sections"]))
    else:
        add(f"#text(fill: red)[{esc(s['readme'])} was not found: the decision table is missing from this "
            "report.]\n")

    # 2 ---------------------------------------------------------------------------------------------------
    add(f"= {esc(SECTIONS[2])}\n")
    add(table2_typst(tab, pre_features))
    add("\n*All Table II campaigns (table2.csv, long form):*\n\n")
    add(long_table_typst(tab))

    # 3, 4 ------------------------------------------------------------------------------------------------
    fc = s["figure_campaigns"]
    run = int(s["figure_run"])
    frames = {}
    for key in ("rnmpc", "nn"):
        if inputs.get(f"camp_{key}"):
            df = pd.read_parquet(inputs[f"camp_{key}"])
            frames[key] = df[df["run"] == run].sort_values("t")
    add(f"= {esc(SECTIONS[3])}\n")
    if inputs.get("fig_trajectory") and len(frames) == 2:
        add(figure(inputs["fig_trajectory"],
                   f"Kite trajectory with backoff η (run {esc(run)} of {esc(fc['rnmpc'])} and {esc(fc['nn'])}; "
                   f"{_run_caption(frames['rnmpc'])}). Left: θ over φ; right: height with h#sub[min]; and "
                   f"h#sub[min]; + η. The paper's Fig. 2 uses η = {esc(PAPER_VALUES['eta_m'])} m.", root))
        mh = {k: float(v["height_m"].min()) for k, v in frames.items()}
        add(f"Lowest height in this run: RNMPC {num(mh['rnmpc'], 4)} m, network {num(mh['nn'], 4)} m "
            f"(h#sub[min]; = {num(h_min)} m).\n")
    else:
        add("Not drawn: the config defines no figure campaigns (report.figure_campaigns).\n")
    add(f"= {esc(SECTIONS[4])}\n")
    if inputs.get("fig_timeseries") and len(frames) == 2:
        add(figure(inputs["fig_timeseries"],
                   f"Thrust T#sub[F];, input ũ and wind speed v#sub[0]; over time, RNMPC and network, same run and "
                   f"parameter draw ({_run_caption(frames['nn'])}).", root))
        tf = {k: float(v["thrust_kN"].mean()) for k, v in frames.items()}
        du = float(np.abs(frames["rnmpc"]["u"].to_numpy() - frames["nn"]["u"].to_numpy()[:len(frames["rnmpc"])]).max()) \
            if len(frames["rnmpc"]) == len(frames["nn"]) else float("nan")
        add(f"Mean thrust of this run: RNMPC {num(tf['rnmpc'], 5)} kN, network {num(tf['nn'], 5)} kN; "
            f"largest input difference {num(du)}.\n")
    else:
        add("Not drawn: the config defines no figure campaigns.\n")

    # 5 ---------------------------------------------------------------------------------------------------
    add(f"= {esc(SECTIONS[5])}\n")
    if psat is not None:
        if inputs.get("fig_eta_sweep"):
            add(figure(inputs["fig_eta_sweep"],
                       f"η-sweep ({esc(psat.get('campaign'))}): labelled runs (γ#sub[h]; = ±1), SVM and GP "
                       "p#sub[sat];(η), η#sub[sat]; and the chosen η.", root, width="85%"))
        add(f"Sweep: {num(psat.get('n_runs'))} runs (paper {esc(PAPER_VALUES['sweep_runs'])}), window "
            f"{num(psat.get('window_s'))} s (paper {esc(PAPER_VALUES['sweep_window_s'])} s), "
            f"{num(psat.get('n_violated'))} violated. η#sub[sat]; = {num(psat.get('eta_sat'))} m (paper "
            f"{esc(PAPER_VALUES['eta_sat_m'])} m); chosen η = {num(psat.get('eta'))} m (paper "
            f"{esc(PAPER_VALUES['eta_m'])} m; source: {esc(psat.get('eta_source'))}).\n\n")
        for msg in psat.get("messages") or []:
            add(f"- {esc(msg)}\n")
    else:
        add("No η-sweep in this config.\n")
    if guar is not None:
        conf = float(guar.get("confidence", 0.95))
        rows = []
        for name, g in (guar.get("campaigns") or {}).items():
            rows.append([esc(name), num(g.get("runs")), num(g.get("satisfied")), num(g.get("violated")),
                         num(g.get("p_hat"), 4), num(g.get("p_sat_lower"), 4),
                         num(g.get("violation_prob_upper"), 4), num(g.get("min_robustness_m"), 4)])
        add(f"\nConfidence bound on P(γ#sub[h]; = +1) at {esc(f'{conf:.0%}')} "
            f"({esc(guar.get('method', ''))}):\n\n")
        add(table(["campaign", "runs", "satisfied", "violated", "p̂", "p#sub[sat]; lower", "P(viol.) upper",
                   "min. robustness [m]"], rows, columns="(auto,) * 8"))
        from towkite.verify.guarantee import clopper_pearson_lower, runs_needed
        n_paper = int(PAPER_VALUES["test_runs"])
        lb60 = clopper_pearson_lower(n_paper, n_paper, conf)
        need = guar.get("runs_needed") or []
        need_txt = "; ".join(f"P ≥ {1 - float(r['epsilon']):g} at {1 - float(r['delta']):.0%} needs {int(r['runs'])} "
                             "runs, none failing" for r in need)
        add(f"\nWhat 60 runs can and cannot show: {n_paper}/{n_paper} satisfied runs (the paper's evidence for "
            f"each backoff column) give only p#sub[sat]; ≥ {esc(f'{lb60:.3f}')} at {esc(f'{conf:.0%}')} confidence "
            f"— a violation probability of up to {esc(f'{1 - lb60:.1%}')} per run is consistent with them. "
            f"Zero violations in {n_paper} runs cannot exclude a rare failure; "
            f"{esc(need_txt + '.') if need_txt else ''} A bound also holds only for the draw distribution, "
            "noise level and duration of the runs it counts.\n")
        if need:
            check = runs_needed(float(need[0]["epsilon"]), float(need[0]["delta"]))
            if check != int(need[0]["runs"]):
                raise ValueError(f"guarantee.json's runs_needed[0] = {need[0]['runs']} disagrees with "
                                 f"towkite.verify.guarantee.runs_needed = {check}; rerun rule `guarantee`")

    # 6 ---------------------------------------------------------------------------------------------------
    add(f"= {esc(SECTIONS[6])}\n")
    models = list(config.get("models") or {})
    mrows = []
    metrics = {}
    for m in models:
        met = _read_json(inputs.get(f"metrics_{m}"))
        if met is None:
            continue
        metrics[m] = met
        mrows.append([esc(m), esc(met.get("features")), num(met.get("n_train")), num(met.get("n_val")),
                      num(met.get("epochs")), num(met.get("best_epoch")), num(met.get("train_mse_u2"), 4),
                      num(met.get("val_mse_u2"), 4), num(met.get("val_max_abs_error"), 4)])
    add(table(["model", "features", "n#sub[train];", "n#sub[val];", "epochs", "best", "train MSE", "val MSE",
               "val max |e|"], mrows, columns="(auto,) * 9"))
    loss_figs = [(m, inputs[f"fig_loss_{m}"]) for m in models if inputs.get(f"fig_loss_{m}")]
    if loss_figs:
        cells = ", ".join(f"image({tstr('/' + os.path.relpath(os.path.abspath(p), os.path.abspath(root)))}, "
                          "width: 100%)" for _, p in loss_figs)
        add(f"#figure(grid(columns: {min(len(loss_figs), 3)}, gutter: 4pt, {cells}), caption: [Training curves "
            f"(loss.png of {esc(', '.join(m for m, _ in loss_figs))}).])\n")
    fcmp = s["feature_comparison"]
    rows = []
    for feat, camp in fcmp.items():
        r = by_campaign.get(camp)
        model = (_campaigns(config).get(camp) or {}).get("model")
        met = metrics.get(model) if model else None
        if r is None:
            continue
        rows.append([esc(feat), esc(camp), esc(model or "–"), num(met.get("val_mse_u2"), 4) if met else "–",
                     esc(format_cell(r["thrust_avg_kN"], "thrust_avg_kN")), esc(format_cell(r["violation_avg_m"], "violation_avg_m")),
                     esc(format_cell(r["violation_max_m"], "violation_max_m")), esc(format_cell(r["runs"], "runs"))])
    if rows:
        add("\n*Feature choice* (x3 = [θ̂, φ̂, ψ̂] as in the paper, x3u = plus u#sub[prev];): validation MSE "
            "from metrics.json, closed loop from table2.csv.\n\n")
        add(table(["features", "campaign", "model", "val MSE", "thrust [kN]", "viol. avg. [m]", "viol. max. [m]",
                   "runs"], rows, columns="(auto,) * 8"))

    # 7 ---------------------------------------------------------------------------------------------------
    add(f"= {esc(SECTIONS[7])}\n")
    nz = s["noise"]
    base = by_campaign.get(nz.get("base"))
    rows = []
    if base is not None:
        for key, paper_key in (("low", "noise_low_thrust_change_pct"), ("base", None), ("high", "noise_high_thrust_change_pct")):
            r = by_campaign.get(nz.get(key))
            if r is None:
                continue
            change = 100.0 * (float(r["thrust_avg_kN"]) / float(base["thrust_avg_kN"]) - 1.0)
            rows.append([esc(r["campaign"]), esc(format_cell(r["noise_std"], "noise_std")),
                         esc(format_cell(r["thrust_avg_kN"], "thrust_avg_kN")),
                         esc(f"{change:+.2f}") if key != "base" else "0",
                         _grey(esc(f"{PAPER_VALUES[paper_key]:+.1f}")) if paper_key else _grey("0"),
                         esc(format_cell(r["violation_avg_m"], "violation_avg_m")),
                         esc(format_cell(r["violation_max_m"], "violation_max_m")), esc(format_cell(r["runs"], "runs"))])
    if rows:
        pv = PAPER_VALUES
        lo = f"{pv['noise_low_thrust_change_pct']:+.1f}"
        hi = f"{pv['noise_high_thrust_change_pct']:+.1f}"
        add(f"Network with backoff at t#sub[c]; = {esc(format_cell(base['t_c_ms'], 't_c_ms'))} ms under less and more "
            f"measurement noise; thrust change relative to σ = {esc(format_cell(base['noise_std'], 'noise_std'))} rad "
            f"(paper in grey: σ = {esc(pv['noise_low_std'])} → {esc(lo)} %, σ = {esc(pv['noise_high_std'])} → "
            f"{esc(hi)} %, no violation in either).\n\n")
        add(table(["campaign", "σ [rad]", "thrust [kN]", "change [%]", "paper [%]", "viol. avg. [m]",
                   "viol. max. [m]", "runs"], rows, columns="(auto,) * 8"))
    else:
        add("No noise campaigns in this config (report.noise).\n")

    # 8 ---------------------------------------------------------------------------------------------------
    add(f"= {esc(SECTIONS[8])}\n")
    size = _read_json(inputs.get("fw_size"))
    timing = _read_json(inputs.get("fw_timing"))
    hil = _read_json(inputs.get("hil_agreement"))
    if size is not None or timing is not None:
        rows = []
        if size is not None:
            rows.append(["footprint (text + data + bss) [kB]", num(size.get("total_bytes", float("nan")) / 1000.0, 4),
                         _grey(esc(PAPER_VALUES["footprint_kB"]))])
            rows.append(["flash [kB]", num(size.get("flash_bytes", float("nan")) / 1000.0, 4),
                         _grey(esc(f"{PAPER_VALUES['flash_kB']} available"))])
            rows.append(["static RAM + stack high water [kB]",
                         num((size.get("ram_static_bytes", 0) + size.get("stack_high_water", 0)) / 1000.0, 4),
                         _grey(esc(f"{PAPER_VALUES['ram_kB']} available"))])
        if timing is not None:
            mhz = float(timing.get("clock_hz", float("nan"))) / 1e6
            rows.append([esc(f"EKF [ms] at {mhz:g} MHz"), num(timing.get("ekf_ms_at_89MHz"), 4),
                         _grey(esc(PAPER_VALUES["ekf_ms"]))])
            rows.append([esc(f"network [ms] at {mhz:g} MHz"), num(timing.get("nn_ms_at_89MHz"), 4),
                         _grey(esc(PAPER_VALUES["nn_ms"]))])
            if timing.get("nnq_ms_at_89MHz") is not None:
                rows.append(["fixed-point network [ms]", num(timing.get("nnq_ms_at_89MHz"), 4), _grey("–")])
            rows.append(["slack at t#sub[c]; = 50 ms [ms]", num(timing.get("slack_ms_at_50ms"), 4),
                         _grey(esc(PAPER_VALUES["slack_ms_at_50ms"]))])
            rows.append(["cycles per instruction assumed", num(timing.get("cpi_assumed")), _grey("–")])
        add(table(["quantity", "ours", "paper"], rows, columns="(auto, auto, auto)"))
    else:
        add("No firmware in this config.\n")
    if hil is not None:
        add("\n*HIL agreement* (results/hil/agreement.json):\n\n")
        add(table(["key", "value"], _kv_rows(hil), columns="(auto, auto)"))
        for key, val in sorted(hil.items()):
            if isinstance(val, list) and val and all(isinstance(v, Mapping) for v in val):
                keys = [k for k in val[0] if all(isinstance(v.get(k), (int, float, str, type(None))) for v in val)]
                rows = [[esc(v.get(k)) if isinstance(v.get(k), str) else num(v.get(k), 4) for k in keys] for v in val]
                add(f"\n#text(size: 8pt)[{esc(key)}:]\n\n")
                add(table([esc(k) for k in keys], rows, columns=f"(auto,) * {len(keys)}", size="6.5pt"))
    else:
        add(f"\nHIL agreement: not available in this run (made by {esc(OPTIONAL['hil_agreement'][1])}).\n")

    # 9 ---------------------------------------------------------------------------------------------------
    add(f"= {esc(SECTIONS[9])}\n")
    nmpc = _read_json(inputs.get("nmpc_bench"))
    nnb = _read_json(inputs.get("nn_bench"))
    if nmpc is not None:
        solver = str(nmpc.get("solver", "fatrop"))
        known = [("median_s", f"NMPC solve ({solver}), median [ms]"), ("mean_s", f"NMPC solve ({solver}), mean [ms]"),
                 ("p95_s", f"NMPC solve ({solver}), 95th percentile [ms]"),
                 ("fatrop_median_s", "fatrop on the same guesses, median [ms]"),
                 ("baseline_ipopt_median_s", "plain IPOPT baseline, median [ms]"),
                 ("dompc_median_s", "do-mpc, median [ms]")]
        rows = [[esc(label), num(1000.0 * float(nmpc[k]), 4) if nmpc.get(k) is not None else "–"] for k, label in known
                if k != "fatrop_median_s" or k in nmpc]
        if nmpc.get("agreement_max_abs_du") is not None:
            rows.append(["largest input difference between the solvers", num(nmpc["agreement_max_abs_du"])])
        if nmpc.get("median_s") and nmpc.get("fatrop_median_s"):
            rows.append(["speed-up over fatrop", esc(f"{nmpc['fatrop_median_s'] / nmpc['median_s']:.1f}×")])
        if nmpc.get("median_s") and nmpc.get("baseline_ipopt_median_s"):
            rows.append(["speed-up over plain IPOPT", esc(f"{nmpc['baseline_ipopt_median_s'] / nmpc['median_s']:.1f}×")])
        if nmpc.get("median_s") and nmpc.get("dompc_median_s"):
            rows.append(["speed-up over do-mpc", esc(f"{nmpc['dompc_median_s'] / nmpc['median_s']:.1f}×")])
        add("*NMPC solve time* (results/bench/nmpc.json):\n\n")
        add(table(["quantity", "value"], rows, columns="(auto, auto)"))
    if nnb is not None:
        add("\n*Network evaluation* (results/bench/nn.json):\n\n")
        add(table(["key", "value"], _kv_rows(nnb), columns="(auto, auto)"))
    absent = [n for n, v in (("nmpc_bench", nmpc), ("nn_bench", nnb)) if v is None]
    if absent:
        paths = " and ".join(OPTIONAL[n][0] for n in absent)
        add(f"\n{esc(paths)}: not inputs of this report. Produce them with #raw(\"make bench\") and list "
            f"{esc(' and '.join(absent))} in #raw(\"report.require\") to include them here. "
            + esc("Rule: an optional artifact is read only when a workflow rule makes it or report.require "
                  "lists it (then it is a declared input of the report); a file that merely exists is not read, "
                  "so the report does not depend on what was run before.") + "\n\n")
    ct_rows = []
    for key, name in (("camp_speed", s["speed_campaign"]), ("camp_nn", fc.get("nn"))):
        if inputs.get(key):
            t = _controller_times(pd.read_parquet(inputs[key], columns=["ctrl", "solve_s"]))
            if t:
                ct_rows.append([esc(name), num(t["calls"]), num(1000 * t["median_s"], 4), num(1000 * t["mean_s"], 4),
                                num(1000 * t["p95_s"], 4), num(1000 * t["max_s"], 4)])
    if ct_rows:
        add("\n*Controller time inside the campaigns* (column solve_s, every controller call):\n\n")
        add(table(["campaign", "calls", "median [ms]", "mean [ms]", "p95 [ms]", "max [ms]"], ct_rows,
                  columns="(auto,) * 6"))
    if pipe is not None:
        add(f"\n*Wall time of every stage* (Snakemake benchmark files; results/bench/pipeline.json): "
            f"the run took {num(pipe.get('wall_s'), 4)} s wall on {num(pipe.get('cores'))} cores; the jobs "
            f"sum to {num(pipe.get('busy_s'), 4)} s ({num(pipe.get('jobs'))} jobs, parallel efficiency "
            f"{num(pipe.get('parallel_efficiency'))}).\n\n")
        rows = [[esc(k), num(v["jobs"]), num(v["s"], 4), num(v.get("cpu_s"), 4)] for k, v in pipe["stages"].items()]
        rows.append(["*total*", num(pipe.get("jobs")), num(pipe.get("busy_s"), 4), "–"])
        add(table(["stage", "jobs", "seconds", "CPU seconds"], rows, columns="(auto,) * 4"))
        if pipe.get("campaigns"):
            rows = [[esc(k), num(v["jobs"]), num(v["s"], 4)] for k, v in pipe["campaigns"].items()]
            add(f"\n*{esc(pipe['campaign_rule'])}, per campaign:*\n\n")
            add(table(["campaign", "shards", "seconds"], rows, columns="(auto,) * 3"))

    # 10 --------------------------------------------------------------------------------------------------
    add(f"= {esc(SECTIONS[10])}\n")
    git = provenance.get("git") or {}
    commit = git.get("commit") or git.get("note", "unknown")
    dirty = {True: " (with uncommitted changes to tracked files)", False: "", None: ""}[git.get("dirty")]
    mach = provenance.get("machine") or {}
    add(f"Git commit: #raw({tstr(commit)}){esc(dirty)}. Config SHA-256: #raw({tstr(provenance.get('config_sha256'))}). "
        f"Machine: {esc(mach.get('system'))}, {esc(mach.get('machine'))}, {esc(mach.get('cpu'))}, "
        f"{esc(mach.get('logical_cpus'))} logical CPUs, Python {esc(mach.get('python'))}.\n\n")
    rows = [[esc(k), esc(v)] for k, v in (provenance.get("packages") or {}).items()]
    add(table(["package", "version"], rows, columns="(auto, auto)", align="left"))
    return "".join(doc)


def compile_pdf(typ_path: str | os.PathLike, pdf_path: str | os.PathLike, root: str | os.PathLike = ".") -> None:
    """Compile ``typ_path`` with typst's bundled fonts only (no system fonts) into ``pdf_path``, atomically."""
    import typst

    data = typst.compile(str(typ_path), root=str(root), ignore_system_fonts=True, font_paths=[])
    write_bytes_atomic(data, pdf_path)


def make_report(inputs: Mapping[str, str], config: Mapping[str, Any], pdf: str | os.PathLike,
                typ: str | os.PathLike, provenance: Mapping[str, Any], root: str | os.PathLike = ".") -> None:
    """Check the inputs, write the typst source ``typ`` and compile it into ``pdf``."""
    check_inputs(inputs)
    source = build_document(inputs, config, provenance, root=str(root))
    write_text_atomic(source, typ)
    compile_pdf(typ, pdf, root)


def make_figures(inputs: Mapping[str, str], outputs: Mapping[str, str], config: Mapping[str, Any]) -> None:
    """Rule ``figures``: Fig. 2, Fig. 3, and copies of psat.png (the η-sweep, drawn once by
    :func:`towkite.verify.psat.plot_psat`) and of every loss.png under results/figures/."""
    from towkite.report import figures as F

    check_inputs(inputs)
    s = report_settings(config)
    h_min = float(config["kite"]["h_min"])
    run = int(s["figure_run"])
    fc = s["figure_campaigns"]
    if "fig_trajectory" in outputs or "fig_timeseries" in outputs:
        rn = F.select_run(pd.read_parquet(inputs["camp_rnmpc"], columns=F.TRAJECTORY_COLUMNS), run, fc["rnmpc"])
        nn = F.select_run(pd.read_parquet(inputs["camp_nn"], columns=F.TRAJECTORY_COLUMNS), run, fc["nn"])
        F.fig_trajectory(rn, nn, outputs["fig_trajectory"], h_min=h_min)
        F.fig_timeseries(rn, nn, outputs["fig_timeseries"])
    copies = {name: inputs["loss_" + name[len("fig_loss_"):]] for name in outputs if name.startswith("fig_loss_")}
    if "fig_eta_sweep" in outputs:
        copies["fig_eta_sweep"] = inputs["psat_png"]
    for name, src in copies.items():
        replace_atomic(outputs[name], lambda tmp, src=src: shutil.copyfile(src, tmp))
