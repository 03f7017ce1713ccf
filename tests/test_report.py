"""The report stage (issue 6): PDF sections and Table II numbers, byte-identical rebuilds, missing inputs,
pipeline.json, Snakemake's HTML report, partial reruns, and the unit pieces of towkite.report.document."""

from __future__ import annotations

import ast
import json
import os
import re
import shutil
from pathlib import Path

import pandas as pd
import pytest
import yaml

from towkite.report import document as R
from towkite.paper import TABLE2 as PAPER_TABLE2
from towkite.report.table2 import format_cell, paper_match
from towkite.report.pipeline_bench import rule_of, summarize

pypdf = pytest.importorskip("pypdf")


def _config(root: Path) -> dict:
    """The config the smoke run saw: config.yaml updated with smoke.yaml, as Snakemake merges them."""
    from snakemake.utils import update_config
    cfg = yaml.safe_load((root / "config" / "config.yaml").read_text())
    update_config(cfg, yaml.safe_load((root / "config" / "smoke.yaml").read_text()))
    return cfg


def _text(pdf: Path) -> str:
    reader = pypdf.PdfReader(str(pdf))
    return re.sub(r"\s+", " ", " ".join(page.extract_text() for page in reader.pages))


@pytest.fixture(scope="module")
def smoke_copy(smoke_run, tmp_path_factory) -> Path:
    """A private copy of the finished smoke run (results and .snakemake metadata, mtimes kept)."""
    dest = tmp_path_factory.mktemp("smoke_copy") / "repo"
    shutil.copytree(smoke_run, dest, symlinks=True)
    return dest


@pytest.fixture(scope="module")
def pdf_text(smoke_run) -> str:
    return _text(smoke_run / "results" / "report" / "report.pdf")


# ----------------------------------------------------------------------------------------------- end to end
@pytest.mark.slow
def test_pdf_has_every_section(pdf_text):
    for heading in R.SECTIONS:
        assert heading in pdf_text, f"section {heading!r} missing from the PDF text"


# ---------------------------------------------------------------------------------- report.typ table parser
def _typst_tables(src: str) -> list[list[str]]:
    """The cells (raw markup) of every ``table(...)`` in a typst source, in order."""
    tables, pos = [], 0
    while True:
        start = src.find("table(", pos)
        if start < 0:
            return tables
        i, paren, cells = start + len("table("), 1, []
        while paren:
            ch = src[i]
            if ch == "[":  # a cell: collect up to its matching bracket, skipping escaped characters
                depth, j = 1, i + 1
                while depth:
                    if src[j] == "\\":
                        j += 2
                        continue
                    depth += {"[": 1, "]": -1}.get(src[j], 0)
                    j += 1
                cells.append(src[i + 1:j - 1])
                i = j
                continue
            paren += {"(": 1, ")": -1}.get(ch, 0)
            i += 1
        tables.append(cells)
        pos = i


def _plain_lines(markup: str) -> list[str]:
    """Typst markup of a cell → its text lines: escapes resolved, ``#f(..)[..]`` calls and ``*`` dropped,
    ``\\ `` (a line break) splitting lines."""
    out, i, n = [""], 0, len(markup)
    while i < n:
        ch = markup[i]
        if ch == "\\":
            nxt = markup[i + 1] if i + 1 < n else " "
            if nxt == " ":
                out.append("")
            else:
                out[-1] += nxt
            i += 2
        elif ch == "#":  # a function call: skip its name and (args); its [body] stays as text
            i += 1
            while i < n and (markup[i].isalnum() or markup[i] in "_."):
                i += 1
            if i < n and markup[i] == "(":
                depth = 0
                while True:
                    depth += {"(": 1, ")": -1}.get(markup[i], 0)
                    i += 1
                    if depth == 0:
                        break
        elif ch in "[]*":
            i += 1
            if ch == "]" and i < n and markup[i] == ";":
                i += 1
        else:
            out[-1] += ch
            i += 1
    return [line.strip() for line in out]


def _read_table2(path: Path) -> pd.DataFrame:
    tab = pd.read_csv(path, keep_default_na=False, na_values=[""])
    tab["features"] = tab["features"].fillna("")
    return tab


_LONG_KEYS = ["campaign", "method", "source", "features", "eta", "t_c_ms", "noise_std", "thrust_avg_kN",
              "violation_avg_m", "violation_max_m", "runs"]


def _check_table2_cells(typ: str, tab: pd.DataFrame) -> None:
    """Every cell of both Table II renderings in ``typ`` equals table2.csv formatted by ``format_cell``:
    the long table row by row, and the paper-layout table column by column (ours, host twin, paper)."""
    tables = _typst_tables(typ)
    by_campaign = {r["campaign"]: r for r in tab.to_dict("records")}
    # the long form: header + one row of 11 cells per csv row, in csv order
    long = next(t for t in tables if [_plain_lines(c)[0] for c in t[:2]] == ["campaign", "method"])
    body = [[" ".join(_plain_lines(c)) for c in long[i:i + 11]] for i in range(11, len(long), 11)]
    expected = [[format_cell(r[k], k) for k in _LONG_KEYS] for r in tab.to_dict("records")]
    assert len(body) == len(expected) > 0
    for got, want in zip(body, expected):
        assert got == want, (want[0], got, want)
    # the paper layout: 9 columns (label + the paper's eight), rows keyed by their label
    paper = next(t for t in tables if _plain_lines(t[0])[0] == "Method")
    rows = {_plain_lines(paper[i])[0]: [_plain_lines(c) for c in paper[i + 1:i + 9]]
            for i in range(9, len(paper), 9)}
    row = {key: next(v for k, v in rows.items() if k.startswith(prefix)) for key, prefix in (
        ("eta", "Backoff"), ("thrust_avg_kN", "Thrust"), ("violation_avg_m", "Violation (avg.)"),
        ("violation_max_m", "Violation (max.)"), ("runs", "Runs"), ("source", "Source"), ("campaign", "Campaign"))}
    for i, col in enumerate(PAPER_TABLE2):
        camp = row["campaign"][i][0]
        assert camp in by_campaign, f"paper column {i + 1}: no campaign ({camp!r})"
        ours = by_campaign[camp]
        method = "nn" if ours["method"] == "nnq" else ours["method"]
        kind = ours["paper_eta"] if isinstance(ours["paper_eta"], str) else None
        assert paper_match(method, kind, int(ours["t_c_ms"]), float(ours["noise_std"])) is col, (i, camp)
        host = None
        if len(row["thrust_avg_kN"][i]) == 3:  # a HIL column shows its host twin in the middle line
            assert ours["source"] == "hil"
            host = [r for r in by_campaign.values() if r["source"] == "host" and r["method"] == col["method"]
                    and r["paper_eta"] == ours["paper_eta"] and r["t_c_ms"] == ours["t_c_ms"]
                    and r["noise_std"] == ours["noise_std"]]
            assert host, camp
        for key in ("thrust_avg_kN", "violation_avg_m", "violation_max_m"):
            lines = row[key][i]
            assert lines[0] == format_cell(ours[key], key), (camp, key, lines)
            assert lines[-1] == format_cell(col[key], key), (camp, key, lines)
            if host:
                assert lines[1] in {f"host {format_cell(h[key], key)}" for h in host}, (camp, key, lines)
        assert row["eta"][i] == [format_cell(float(ours["eta"]), "eta"), "0" if col["eta"] == "zero" else "5"]
        assert row["runs"][i] == [format_cell(ours["runs"], "runs"), "60"]
        assert row["source"][i][0].startswith(ours["source"].upper())


def test_table2_cell_check_catches_a_wrong_cell():
    """The per-cell check is not a substring test: one wrong violation cell (all others 0) fails it."""
    recs = []
    for camp, method, src, eta, kind, tc in (("r0", "rnmpc", "host", 0.0, "zero", 150), ("n0", "nn", "host", 0.0, "zero", 150),
                                             ("n0b", "nn", "host", 0.0, "zero", 100), ("n0c", "nn", "host", 0.0, "zero", 50),
                                             ("hil0", "nn", "hil", 0.0, "zero", 150),
                                             ("r5", "rnmpc", "host", 0.0, "backoff", 150), ("n5", "nn", "host", 0.0, "backoff", 150),
                                             ("n5b", "nn", "host", 0.0, "backoff", 100), ("n5c", "nn", "host", 0.0, "backoff", 50)):
        recs.append({"campaign": camp, "method": method, "source": src, "features": "" if method == "rnmpc" else "x3u",
                     "eta": eta, "t_c_ms": tc, "noise_std": 0.01, "thrust_avg_kN": 220.0 + tc / 100,
                     "violation_avg_m": 0.0, "violation_max_m": 0.0, "runs": 60, "paper_eta": kind})
    tab = pd.DataFrame(recs)
    typ = R.table2_typst(tab, "x3u") + R.long_table_typst(tab)
    _check_table2_cells(typ, tab)
    bad = tab.copy()
    bad.loc[bad["campaign"] == "n5", "violation_max_m"] = 0.001  # the PDF shows 0.000, the csv says 0.001
    with pytest.raises(AssertionError):
        _check_table2_cells(typ, bad)


@pytest.mark.slow
def test_pdf_table2_numbers_equal_table2_csv(smoke_run, pdf_text):
    tab = _read_table2(smoke_run / "results" / "tables" / "table2.csv")
    typ = (smoke_run / "results" / "report" / "report.typ").read_text(encoding="utf-8")
    _check_table2_cells(typ, tab)
    # and the compiled PDF shows each row's numbers (the typst source above is what it was compiled from)
    for r in tab.to_dict("records"):
        cells = [format_cell(r[k], k) for k in _LONG_KEYS[4:]]
        assert re.search(r"\s*".join(re.escape(c) for c in cells), pdf_text), (r["campaign"], cells)
    cfg = _config(smoke_run)
    cols = R.table2_columns(tab, cfg.get("train", {}).get("features"))
    assert len(cols) == len(PAPER_TABLE2) == 8
    for col in cols:
        assert col["ours"] is not None, f"no campaign for paper column {col['paper']}"
    # HIL network rows are preferred over host rows when the config has them
    hil = {(r["method"], r["paper_eta"], r["t_c_ms"]) for r in tab.to_dict("records") if r["source"] == "hil"}
    for col in cols:
        key = ("nn", col["paper"]["eta"], col["paper"]["t_c_ms"])
        if col["paper"]["method"] == "nn" and key in hil:
            assert col["ours"]["source"] == "hil" and col["host"] is not None


@pytest.mark.slow
def test_figures_kept_under_results_figures(smoke_run):
    cfg = _config(smoke_run)
    outs = R.figure_outputs(cfg)
    assert {"fig_trajectory", "fig_timeseries", "fig_eta_sweep"} <= set(outs)
    for path in outs.values():
        data = (smoke_run / path).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
        if not path.startswith("results/figures/loss_"):  # loss.png copies keep train's own PNG as written
            assert b"Software" not in data, path  # no metadata: bytes depend on the data only
    # one rendering of the η-sweep: the report's figure is psat.png, byte for byte
    psat_png = (smoke_run / "results" / "verification" / "psat.png").read_bytes()
    assert (smoke_run / outs["fig_eta_sweep"]).read_bytes() == psat_png


@pytest.mark.slow
def test_report_pdf_byte_identical_on_rerun(smoke_copy, run_snakemake):
    pdf = smoke_copy / "results" / "report" / "report.pdf"
    first = pdf.read_bytes()
    run_snakemake(smoke_copy, "--cores", "1", "--configfile", "config/smoke.yaml", "--forcerun", "report",
                  "results/report/report.pdf")
    second = pdf.read_bytes()
    assert first == second, "report.pdf differs between two runs on the same inputs"
    # and built a third time directly from the library, into another file
    cfg = _config(smoke_copy)
    inputs = {k: str(smoke_copy / v) for k, v in _report_job_inputs(smoke_copy).items()}
    from towkite.provenance import collect
    out = smoke_copy / "results" / "report" / "again.pdf"
    R.make_report(inputs, cfg, out, smoke_copy / "results" / "report" / "again.typ", collect(cfg, smoke_copy),
                  root=smoke_copy)
    assert out.read_bytes() == first


def _report_job_inputs(root: Path) -> dict[str, str]:
    """The named inputs Snakemake gave the report job (logged by workflow/scripts/report.py)."""
    log = (root / "results" / "logs" / "report.log").read_text(encoding="utf-8")
    return ast.literal_eval(re.search(r"inputs: (\{.*\})", log).group(1))


@pytest.mark.slow
def test_report_inputs_do_not_depend_on_existing_files(smoke_copy, run_snakemake):
    """A bench file left by `make bench` neither becomes a report input nor reruns the report (review item 1);
    the optional artifacts the report got are those a rule makes (here the HIL agreement)."""
    got = _report_job_inputs(smoke_copy)
    assert "hil_agreement" in got and "nmpc_bench" not in got and "nn_bench" not in got
    bench = smoke_copy / "results" / "bench"
    strays = [bench / "nmpc.json", bench / "nn.json"]
    try:
        for p in strays:
            p.write_text(json.dumps({"median_s": 0.001}))
        # the report job as planned: its input list (forced, so the dry run prints it) has no bench file
        proc = run_snakemake(smoke_copy, "results/report/report.pdf", "-n", "--cores", "1",
                             "--configfile", "config/smoke.yaml", "--forcerun", "report")
        planned = re.search(r"rule report:\n\s+input: (.*)\n", proc.stdout)
        assert planned, proc.stdout[-3000:]
        planned = {x.strip() for x in planned.group(1).split(",")}
        assert "results/hil/agreement.json" in planned
        assert not {"results/bench/nmpc.json", "results/bench/nn.json"} & planned, sorted(planned)
        proc = run_snakemake(smoke_copy, "results/report/report.pdf", "-n", "--cores", "1",
                             "--configfile", "config/smoke.yaml")
        assert "Nothing to be done" in proc.stdout, proc.stdout[-3000:]
        assert set(R.report_inputs(_config(smoke_copy), exists=lambda p: True)) == \
            set(R.report_inputs(_config(smoke_copy), exists=lambda p: p == "config/README.md"))
    finally:
        for p in strays:
            p.unlink(missing_ok=True)
    typ = (smoke_copy / "results" / "report" / "report.typ").read_text(encoding="utf-8")
    assert '#raw("make bench")' in typ


@pytest.mark.slow
def test_report_has_no_time_stamp(smoke_run):
    typ = (smoke_run / "results" / "report" / "report.typ").read_text(encoding="utf-8")
    assert "date: none" in typ
    assert not re.search(r"20\d\d-\d\d-\d\d[ T]\d\d:\d\d", typ)
    assert b"/CreationDate" not in (smoke_run / "results" / "report" / "report.pdf").read_bytes()


@pytest.mark.slow
def test_missing_input_names_its_stage(smoke_copy):
    cfg = _config(smoke_copy)
    inputs = {k: str(smoke_copy / v) for k, v in R.report_inputs(cfg).items()}
    inputs["psat"] = str(smoke_copy / "results" / "verification" / "nope.json")
    with pytest.raises(R.MissingArtifactError, match=r"fit_psat"):
        R.make_report(inputs, cfg, smoke_copy / "x.pdf", smoke_copy / "x.typ", {}, root=smoke_copy)
    inputs = {k: str(smoke_copy / v) for k, v in R.report_inputs(cfg).items()}
    inputs["table2"] = str(smoke_copy / "missing.csv")
    with pytest.raises(FileNotFoundError, match=r"rule `table2`"):
        R.make_report(inputs, cfg, smoke_copy / "x.pdf", smoke_copy / "x.typ", {}, root=smoke_copy)


def test_required_optional_artifact_is_an_input_and_named():
    cfg = {"campaigns": {}, "report": {"require": ["hil_agreement"]}}
    inputs = R.report_inputs(cfg, exists=lambda p: False)
    assert inputs["hil_agreement"] == "results/hil/agreement.json"
    assert "nmpc_bench" not in inputs
    # existing files do not change the input set: only rules (producible) and report.require do
    assert set(R.report_inputs({"campaigns": {}}, exists=lambda p: True)) == \
        set(R.report_inputs({"campaigns": {}}, exists=lambda p: p == "config/README.md"))
    assert not {"nmpc_bench", "nn_bench", "hil_agreement"} & set(R.report_inputs({"campaigns": {}}, exists=lambda p: True))
    inputs = R.report_inputs({"campaigns": {}}, producible=lambda p: p == "results/bench/nmpc.json",
                             exists=lambda p: False)
    assert "nmpc_bench" in inputs and "hil_agreement" not in inputs
    with pytest.raises(R.MissingArtifactError, match="HIL stage"):
        R.check_inputs({"hil_agreement": "/nonexistent/agreement.json"})
    with pytest.raises(ValueError, match="unknown key"):
        R.report_settings({"report": {"colour": 1}})


@pytest.mark.slow
def test_pipeline_json(smoke_run):
    pipe = json.loads((smoke_run / "results" / "bench" / "pipeline.json").read_text())
    assert pipe["cores"] == 2
    assert pipe["wall_s"] > 0
    for stage in ("simulate", "merge", "train", "table2", "fit_psat", "guarantee"):
        assert stage in pipe["stages"], stage
    assert pipe["busy_s"] == pytest.approx(sum(v["s"] for v in pipe["stages"].values()), abs=0.01)
    cfg = _config(smoke_run)
    assert pipe["campaign_rule"] == "simulate"
    assert pipe["stages"]["simulate"]["jobs"] == sum(c["shards"] for c in cfg["campaigns"].values())
    assert set(pipe["campaigns"]) == set(cfg["campaigns"])
    assert "report" not in pipe["stages"] and "pipeline_bench" not in pipe["stages"]


@pytest.mark.slow
def test_snakemake_html_report(smoke_copy, run_snakemake):
    run_snakemake(smoke_copy, "--configfile", "config/smoke.yaml", "--report", "results/report/report.html")
    html = smoke_copy / "results" / "report" / "report.html"
    assert html.exists() and html.stat().st_size > 10_000


def _planned(output: str) -> list[tuple[str, dict[str, str]]]:
    """(rule, wildcards) of every job of a dry run's output."""
    jobs = []
    for block in re.split(r"\n(?=(?:local)?rule \w+:)", output):
        m = re.match(r"(?:local)?rule (\w+):", block.strip())
        if not m:
            continue
        wc = re.search(r"^\s+wildcards: (.*)$", block, re.M)
        wildcards = dict(kv.split("=", 1) for kv in wc.group(1).split(", ")) if wc else {}
        jobs.append((m.group(1), wildcards))
    return jobs


@pytest.mark.slow
def test_changing_train_settings_retrains_without_any_nmpc_solve(smoke_copy, run_snakemake):
    cfg = _config(smoke_copy)
    nothing = run_snakemake(smoke_copy, "-n", "--cores", "2", "--configfile", "config/smoke.yaml")
    assert "Nothing to be done" in nothing.stdout, nothing.stdout[-3000:]
    cfg["train"]["max_epochs"] = int(cfg["train"]["max_epochs"]) + 1
    (smoke_copy / "config" / "smoke_train.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    proc = run_snakemake(smoke_copy, "-n", "--cores", "2", "--configfile", "config/smoke_train.yaml")
    jobs = _planned(proc.stdout)
    rules = {r for r, _ in jobs}
    assert "train" in rules and {"table2", "report"} <= rules, sorted(rules)
    assert {w["model"] for r, w in jobs if r == "train"} == set(cfg["models"])
    simulated = {w["campaign"] for r, w in jobs if r == "simulate"}
    rnmpc = {n for n, c in cfg["campaigns"].items() if c["controller"] == "rnmpc"}
    assert simulated, "network campaigns should re-run with the retrained networks"
    assert not simulated & rnmpc, f"changing train: re-solves NMPC campaigns {sorted(simulated & rnmpc)}"
    assert all(cfg["campaigns"][c]["controller"] in ("nn", "nnq") for c in simulated)
    assert "fit_psat" not in rules  # the sweep is an RNMPC campaign: its η is unchanged


@pytest.mark.slow
def test_changing_the_c_generator_rebuilds_the_firmware_without_any_nmpc_solve(smoke_copy, run_snakemake):
    """The codegen script only imports towkite.embedded.codegen, so the module is a declared input: an edit regenerates
    the C, rebuilds the ELFs and re-runs the HIL columns, and nothing upstream of the networks."""
    cfg = _config(smoke_copy)
    generator = smoke_copy / "src" / "towkite" / "embedded" / "codegen.py"
    source = generator.read_bytes()
    generator.write_bytes(source + b"# edited\n")  # content: Snakemake skips a newer mtime with the same checksum
    try:
        proc = run_snakemake(smoke_copy, "-n", "--cores", "2", "--configfile", "config/smoke.yaml")
    finally:
        generator.write_bytes(source)
    jobs = _planned(proc.stdout)
    rules = {r for r, _ in jobs}
    assert {"codegen", "firmware", "report"} <= rules, sorted(rules)
    assert {w["model"] for r, w in jobs if r == "codegen"} == set(cfg["firmware"]["models"])
    simulated = {w["campaign"] for r, w in jobs if r == "simulate"}
    hil = {n for n, c in cfg["campaigns"].items() if c.get("source") == "hil"}
    assert simulated == hil, f"re-simulated {sorted(simulated)}, expected the HIL campaigns {sorted(hil)}"
    assert "train" not in rules and "fit_psat" not in rules


# ------------------------------------------------------------------------------------------------ units
def test_esc_and_markdown_roundtrip(tmp_path):
    md = ("# Title\n\nText with `code_x`, **bold** and a [link](https://example.org/a_b).\n\n## Decisions\n\n"
          "| item | value | why |\n|---|---|---|\n| a_b | 1 \\| 2 | #x $y$ <z> @w |\n\n- one\n- two_2\n\n"
          "## Keys\n\nskipped text\n")
    body = R.md_to_typst(md, level_offset=0, skip_sections=["Keys"])
    assert "skipped" not in body
    src = "#set document(date: none)\n" + body
    (tmp_path / "a.typ").write_text(src, encoding="utf-8")
    R.compile_pdf(tmp_path / "a.typ", tmp_path / "a.pdf", tmp_path)
    text = _text(tmp_path / "a.pdf")
    for piece in ("Decisions", "code_x", "bold", "link", "a_b", "1 | 2", "#x $y$ <z> @w", "two_2"):
        assert piece in text, piece


def _minimal(tmp_path: Path, rows=()) -> tuple[dict, dict]:
    """A config and inputs build_document can run on: a table2.csv and nothing else."""
    from towkite.report.table2 import TABLE2_COLUMNS
    pd.DataFrame(list(rows), columns=TABLE2_COLUMNS).to_csv(tmp_path / "table2.csv", index=False)
    cfg = {"kite": {"h_min": 100.0}, "sim": {"t_e": 0.05}, "nmpc": {"horizon": 20, "solver": "fatrop"},
           "campaigns": {}}
    return cfg, {"table2": str(tmp_path / "table2.csv")}


def test_speed_section_says_how_to_make_the_bench_files(tmp_path):
    cfg, inputs = _minimal(tmp_path)
    (tmp_path / "nmpc.json").write_text(json.dumps({"median_s": 0.0123}))
    typ = R.build_document(inputs, cfg, {}, root=str(tmp_path))
    speed = typ[typ.index("= Speed"):typ.index("= Provenance")]
    assert '#raw("make bench")' in speed and "12.3" not in speed
    typ = R.build_document({**inputs, "nmpc_bench": str(tmp_path / "nmpc.json")}, cfg, {}, root=str(tmp_path))
    speed = typ[typ.index("= Speed"):typ.index("= Provenance")]
    assert "12\\.30" in speed and "nmpc\\.json and" not in speed  # read only when an input
    assert "fatrop on the same guesses" not in speed  # an older bench file without the fatrop reference
    (tmp_path / "nmpc.json").write_text(json.dumps({"solver": "tree_ip", "median_s": 0.01, "fatrop_median_s": 0.033}))
    typ = R.build_document({**inputs, "nmpc_bench": str(tmp_path / "nmpc.json")}, cfg, {}, root=str(tmp_path))
    speed = typ[typ.index("= Speed"):typ.index("= Provenance")]
    assert "NMPC solve \\(tree\\_ip\\)\\, median" in speed and "fatrop on the same guesses" in speed
    assert "[speed-up over fatrop], [3\\.3×]" in speed


def test_report_uses_the_verification_defaults():
    """No verification section: the guarantee campaigns default as in towkite.verify.psat (review item 2)."""
    camps = {c: {} for c in ("eta_sweep", "guarantee_nn_eta", "test_rnmpc_eta")}
    inputs = R.report_inputs({"campaigns": camps}, exists=lambda p: False)
    assert inputs["guarantee"] == "results/verification/guarantee.json"
    assert inputs["psat"] == "results/verification/psat.json"
    assert R.figure_inputs({"campaigns": camps})["psat_png"] == "results/verification/psat.png"
    assert "guarantee" not in R.report_inputs({"campaigns": {"guarantee_nn_eta": {}}}, exists=lambda p: False)
    with pytest.raises(ValueError, match="unknown key"):
        R.report_inputs({"campaigns": camps, "verification": {"guarantee_campaign": []}})


def test_inconsistent_guarantee_json_raises_value_error(tmp_path):
    cfg, inputs = _minimal(tmp_path)
    (tmp_path / "g.json").write_text(json.dumps({"confidence": 0.95, "campaigns": {},
                                                 "runs_needed": [{"epsilon": 0.01, "delta": 0.05, "runs": 300}]}))
    with pytest.raises(ValueError, match=r"runs_needed\[0\] = 300 disagrees .* 299"):
        R.build_document({**inputs, "guarantee": str(tmp_path / "g.json")}, cfg, {}, root=str(tmp_path))


def test_make_figures_copies_psat_png(tmp_path):
    src = tmp_path / "psat.png"
    src.write_bytes(b"\x89PNG-bytes")
    out = tmp_path / "figs" / "eta_sweep.png"
    R.make_figures({"psat_png": str(src)}, {"fig_eta_sweep": str(out)}, {"kite": {"h_min": 100.0}})
    assert out.read_bytes() == src.read_bytes()
    assert sorted(p.name for p in out.parent.iterdir()) == ["eta_sweep.png"]


def test_table2_columns_prefers_hil_and_features():
    rows = []
    for src, method, feat, camp in (("host", "nn", "x3", "x3"), ("host", "nn", "x3u", "x3u"),
                                     ("hil", "nnq", "x3u", "q"), ("hil", "nn", "x3u", "hil")):
        rows.append({"campaign": camp, "method": method, "source": src, "features": feat, "eta": 0.0,
                     "paper_eta": "zero", "t_c_ms": 150, "noise_std": 0.01, "thrust_avg_kN": 1.0,
                     "violation_avg_m": 0.0, "violation_max_m": 0.0, "runs": 2})
    cols = R.table2_columns(pd.DataFrame(rows), "x3u")
    assert cols[1]["ours"]["campaign"] == "hil" and cols[1]["host"]["campaign"] == "x3u"
    assert cols[0]["ours"] is None
    cols = R.table2_columns(pd.DataFrame(rows[:2]), "x3u")
    assert cols[1]["ours"]["campaign"] == "x3u" and cols[1]["host"] is None
    # the paper column comes from paper_eta, not from η: a backoff pinned to η = 0 fills the η = 5 column
    pinned = [{**rows[1], "campaign": "b", "paper_eta": "backoff"}, {**rows[1], "campaign": "z"}]
    cols = R.table2_columns(pd.DataFrame(pinned), "x3u")
    assert cols[1]["ours"]["campaign"] == "z" and cols[5]["ours"]["campaign"] == "b"


def test_pipeline_bench_summary(tmp_path):
    root = tmp_path / "results" / "benchmarks"
    header = "s\th:m:s\tmax_rss\tmax_vms\tmax_uss\tmax_pss\tio_in\tio_out\tmean_load\tcpu_time\n"
    files = {"simulate/a/shard-0.tsv": 2.0, "simulate/a/shard-1.tsv": 3.0, "simulate/b/shard-0.tsv": 1.0,
             "train/m.tsv": 4.0, "fit_psat.tsv": 0.5}
    import os
    for i, (rel, s) in enumerate(files.items()):
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(header + f"{s}\t0:00:0{int(s)}\t1\t1\t1\t1\t0\t0\t50\t{s / 2}\n")
        os.utime(p, (1000.0 + 10 * i, 1000.0 + 10 * i))
    assert rule_of(root / "simulate/a/shard-0.tsv", root) == ("simulate", "a/shard-0")
    stages = {"simulate": "simulate", "train": "train", "fit_psat": "fit_psat"}
    out = summarize([str(root / r) for r in files], 2, root, stages, "simulate")
    assert out["stages"]["simulate"] == {"s": 6.0, "cpu_s": 3.0, "jobs": 3}
    assert out["campaigns"]["a"] == {"s": 5.0, "jobs": 2}
    assert out["busy_s"] == out["total_s"] == 10.5
    assert out["wall_s"] == pytest.approx(1040.0 - (1000.0 - 2.0))
    assert out["cores"] == 2
    with pytest.raises(ValueError, match=r"rule 'train' has no stage"):
        summarize([str(root / "train/m.tsv")], 2, root, {"simulate": "simulate"}, "simulate")


def test_provenance_has_no_time():
    from towkite.provenance import collect, config_hash
    cfg = {"b": 1, "a": [1, 2]}
    assert config_hash(cfg) == config_hash({"a": [1, 2], "b": 1})
    prov = collect(cfg)
    assert set(prov) == {"git", "config_sha256", "packages", "machine"}
    assert not re.search(r"\d\d:\d\d:\d\d", json.dumps(prov))


@pytest.mark.slow
def test_changed_sweep_reruns_the_backoff_branch_only(smoke_run, tmp_path_factory, run_snakemake):
    """A new η-sweep table reruns fit_psat and every campaign with ``eta: backoff`` (they take psat.json as an
    input), and leaves the η = 0 campaigns alone. Runs on its own copy so as not to disturb other tests."""
    root = tmp_path_factory.mktemp("sweep_copy") / "repo"
    shutil.copytree(smoke_run, root, symlinks=True)
    cfg = _config(root)
    sweep = root / "results" / "campaigns" / f"{cfg['verification']['sweep_campaign']}.parquet"
    # new content, not only a new mtime: Snakemake (>= 8) does not rerun on a newer input whose checksum is
    # unchanged
    table = pd.read_parquet(sweep)
    table.loc[table.index[0], "height_m"] += 1e-3
    table.to_parquet(sweep, index=False)
    later = sweep.stat().st_mtime + 3600
    os.utime(sweep, (later, later))
    jobs = _planned(run_snakemake(root, "-n", "--cores", "2", "--configfile", "config/smoke.yaml").stdout)
    rules = {r for r, _ in jobs}
    assert "fit_psat" in rules
    simulated = {w["campaign"] for r, w in jobs if r == "simulate"}
    backoff = {n for n, c in cfg["campaigns"].items() if c["eta"] == "backoff"}
    assert backoff <= simulated, sorted(backoff - simulated)
    assert not simulated - backoff, f"not downstream of the sweep, yet planned: {sorted(simulated - backoff)}"


@pytest.mark.slow
def test_changed_nmpc_settings_rerun_every_rnmpc_shard(smoke_run, tmp_path_factory, run_snakemake):
    """The NMPC settings are parameters of the RNMPC shards: a new weight re-solves them all."""
    root = tmp_path_factory.mktemp("nmpc_copy") / "repo"
    shutil.copytree(smoke_run, root, symlinks=True)
    cfg = _config(root)
    cfg["nmpc"]["w_u"] = float(cfg["nmpc"]["w_u"]) * 2
    (root / "config" / "smoke_nmpc.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    jobs = _planned(run_snakemake(root, "-n", "--cores", "2", "--configfile", "config/smoke_nmpc.yaml").stdout)
    planned = {(w["campaign"], int(w["shard"])) for r, w in jobs if r == "simulate"}
    rnmpc = {(n, i) for n, c in cfg["campaigns"].items() if c["controller"] == "rnmpc" for i in range(c["shards"])}
    assert rnmpc <= planned, sorted(rnmpc - planned)
