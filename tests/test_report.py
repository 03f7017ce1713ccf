"""The report stage: report.json against the artifacts (Table II against table2.csv), the PDF's sections and
byte-identical rebuilds, the inputs the workflow names, pipeline.json, Snakemake's HTML report, and the unit
pieces of towkite.report (what reruns after a change: tests/test_rules.py)."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pandas as pd
import pytest
import yaml

from conftest import REPO
from towkite.artifacts import read_json_checked
from towkite.integrity import sealed_json_text
from towkite.paper import TABLE2
from towkite.report import data as D
from towkite.report import document as R
from towkite.report.figures import make_figures
from towkite.report.markdown import markdown_blocks, runs_text
from towkite.report.numbers import count, fixed, paper_value, percent, plain, sig, signed_percent
from towkite.report.pipeline_bench import rule_of, summarize
from towkite.report.settings import report_settings
from towkite.report.table2 import TABLE2_COLUMNS, paper_match

pypdf = pytest.importorskip("pypdf")

#: The smoke config's report section (every key present, as the schema requires).
SMOKE_REPORT = yaml.safe_load((REPO / "config" / "smoke.yaml").read_text())["report"]


def _config(root: Path) -> dict:
    """The config the smoke run saw: smoke.yaml, the whole config (never merged over config.yaml)."""
    return yaml.safe_load((root / "config" / "smoke.yaml").read_text())


def _text(pdf: Path) -> str:
    reader = pypdf.PdfReader(str(pdf))
    return re.sub(r"\s+", " ", " ".join(page.extract_text() for page in reader.pages))


def _report_json(root: Path) -> dict:
    return json.loads((root / "results" / "report" / "report.json").read_text(encoding="utf-8"))


def _logged(root: Path) -> dict[str, dict]:
    """What the report job was given (logged by workflow/scripts/report.py, one JSON object per line)."""
    log = (root / "results" / "logs" / "report.log").read_text(encoding="utf-8")
    return {key: json.loads(re.search(rf" {key}: (\{{.*\}})$", log, re.M).group(1))
            for key in ("inputs", "settings", "context", "producers", "dispatch")}


@pytest.fixture(scope="module")
def pdf_text(smoke_run) -> str:
    return _text(smoke_run / "results" / "report" / "report.pdf")


# ------------------------------------------------------------------------------------ Table II in report.json
_LONG = {"campaign": "campaign", "method": "method", "source": "source", "features": "features", "eta": "eta",
         "t_c_ms": "t_c_ms", "noise_std": "noise_std", "thrust": "thrust_avg_kN", "violation_avg": "violation_avg_m",
         "violation_max": "violation_max_m", "runs": "runs"}


def _expected_row(r: dict) -> dict[str, str]:
    fmt = {"campaign": str, "method": str, "source": str, "features": lambda v: v or "–", "eta": plain,
           "t_c_ms": plain, "noise_std": plain, "thrust": D.thrust_text, "violation_avg": D.violation_text,
           "violation_max": D.violation_text, "runs": count}
    return {**{key: fmt[key](r[col]) for key, col in _LONG.items()}, "fallback": D.fallback_text(r)}


def _check_table2(section: dict, tab: pd.DataFrame) -> None:
    """Every cell of both Table II renderings in report.json equals table2.csv as the report formats it: the
    long table row by row, and the paper-layout table column by column (ours, host twin, paper)."""
    records = tab.to_dict("records")
    assert section["rows"] == [_expected_row(r) for r in records]
    by_campaign = {r["campaign"]: r for r in records}
    assert len(section["columns"]) == len(TABLE2) == 8
    for i, (got, col) in enumerate(zip(section["columns"], TABLE2)):
        camp = got["campaign"]
        assert camp in by_campaign, f"paper column {i + 1}: no campaign ({camp!r})"
        ours = by_campaign[camp]
        method = "nn" if ours["method"] == "nnq" else ours["method"]
        assert paper_match(method, ours["paper_eta"] or None, int(ours["t_c_ms"]), float(ours["noise_std"])) is col
        host = by_campaign.get(got["host_campaign"]) if got["host_campaign"] else None
        if host is not None:
            assert ours["source"] == "hil" and host["source"] == "host" and host["method"] == col["method"]
            assert (host["paper_eta"], host["t_c_ms"], host["noise_std"]) == \
                (ours["paper_eta"], ours["t_c_ms"], ours["noise_std"])
        for key, column in (("thrust", "thrust_avg_kN"), ("violation_avg", "violation_avg_m"),
                            ("violation_max", "violation_max_m")):
            fmt = D.thrust_text if key == "thrust" else D.violation_text
            paper_fmt = paper_value if key == "thrust" else D.paper_violation_text
            assert got[key]["ours"] == fmt(ours[column]), (camp, key, got[key])
            assert got[key]["paper"] == paper_fmt(col[column]), (camp, key, got[key])
            assert got[key]["host"] == (fmt(host[column]) if host is not None else None), (camp, key, got[key])
        assert got["eta"] == {"ours": plain(ours["eta"]), "paper": "0" if col["eta"] == "zero" else "5"}
        assert got["runs"] == {"ours": count(ours["runs"]), "paper": "60"}
        assert got["fallback"] == D.fallback_text(ours)
        assert got["source"] == ("HIL" if ours["source"] == "hil" else "host")
        assert got["t_c_ms"] == plain(col["t_c_ms"])


def _synthetic_table2() -> pd.DataFrame:
    recs = []
    for camp, method, src, kind, tc in (("r0", "rnmpc", "host", "zero", 150), ("n0", "nn", "host", "zero", 150),
                                        ("n0b", "nn", "host", "zero", 100), ("n0c", "nn", "host", "zero", 50),
                                        ("hil0", "nn", "hil", "zero", 150), ("r5", "rnmpc", "host", "backoff", 150),
                                        ("n5", "nn", "host", "backoff", 150), ("n5b", "nn", "host", "backoff", 100),
                                        ("n5c", "nn", "host", "backoff", 50)):
        recs.append({"campaign": camp, "method": method, "source": src, "features": "" if method == "rnmpc" else "x3u",
                     "eta": 0.0, "t_c_ms": tc, "noise_std": 0.01, "thrust_avg_kN": 220.0 + tc / 100,
                     "violation_avg_m": 0.0, "violation_max_m": 0.0, "runs": 60, "calls": 28020,
                     "failed_calls": 31 if camp == "r0" else 0, "paper_eta": kind})
    return pd.DataFrame(recs)


def test_table2_check_catches_a_wrong_cell():
    """The per-cell check is not a substring test: one wrong violation cell (all others 0) fails it."""
    tab = _synthetic_table2()
    section = D.table2_data(tab, "x3u", 100.0)
    _check_table2(section, tab)
    assert section["columns"][0]["fallback"] == "0.11 % (31 of 28,020)"  # failed solves, each with its fallback
    assert section["columns"][1]["host_campaign"] == "n0" and section["hil_columns"] == [2]
    bad = tab.copy()
    bad.loc[bad["campaign"] == "n5", "violation_max_m"] = 0.001  # the report shows 0, the csv says 0.001
    with pytest.raises(AssertionError):
        _check_table2(section, bad)


@pytest.mark.slow
def test_report_json_table2_equals_table2_csv(smoke_run, pdf_text):
    tab = D.read_table2(smoke_run / "results" / "tables" / "table2.csv")
    report = _report_json(smoke_run)
    _check_table2(report["table2"], tab)
    # and the compiled PDF shows each row's numbers, in order
    for row in report["table2"]["rows"]:
        cells = [row[k] for k in ("eta", "t_c_ms", "noise_std", "thrust", "violation_avg", "violation_max", "runs")]
        assert re.search(r"\s*".join(re.escape(c) for c in cells), pdf_text), (row["campaign"], cells)
    # HIL network rows are preferred over host rows when the config has them
    hil = {(r["method"], r["paper_eta"], r["t_c_ms"]) for r in tab.to_dict("records") if r["source"] == "hil"}
    for got, col in zip(report["table2"]["columns"], TABLE2):
        if col["method"] == "nn" and ("nn", col["eta"], col["t_c_ms"]) in hil:
            assert got["source"] == "HIL" and got["host_campaign"] is not None


# ----------------------------------------------------------------------------------------------- end to end
@pytest.mark.slow
def test_pdf_has_every_section(smoke_run, pdf_text):
    assert _report_json(smoke_run)["headings"] == D.SECTIONS
    for heading in D.SECTIONS.values():
        assert heading in pdf_text, f"section {heading!r} missing from the PDF text"


@pytest.mark.slow
def test_report_json_reads_the_artifacts(smoke_run, pdf_text):
    """Sections state what the artifacts say, at the report's precision, and the PDF prints them."""
    res = smoke_run / "results"
    report = _report_json(smoke_run)
    cfg = _config(smoke_run)
    size = json.loads((res / "firmware" / "size.json").read_text())
    timing = json.loads((res / "firmware" / "timing.json").read_text())
    emb = report["embedded"]
    assert emb["size"]["total_kB"] == sig(size["total_bytes"] / 1000, 3) and emb["size"]["paper_total_kB"] == "51.32"
    assert emb["timing"]["ekf_ms"] == sig(timing["ekf_ms_at_clock"], 3)
    assert emb["timing"]["nn_ms"] == sig(timing["nn_ms_at_clock"], 3)
    assert emb["timing"]["cpi"] == plain(cfg["firmware"]["cpi_assumed"]) and emb["timing"]["clock_MHz"] == "89"
    assert emb["timing"]["machine"] == "mps2-an385"
    assert emb["timing"]["icount_shift"] == plain(cfg["firmware"]["icount_shift"])
    for text in ("mps2-an385", f"{emb['size']['total_kB']}", "Cortex-M3", "89 MHz", "-icount"):
        assert text in pdf_text, text
    psat = json.loads((res / "verification" / "psat.json").read_text())
    assert report["backoff"]["eta_m"] == plain(psat["eta"]) and report["backoff"]["runs"] == count(psat["n_runs"])
    guar = json.loads((res / "verification" / "guarantee.json").read_text())
    assert [r["campaign"] for r in report["guarantee"]["rows"]] == list(guar["campaigns"])
    assert report["guarantee"]["paper_lower"] == "0.951" and report["guarantee"]["paper_violation_upper"] == "4.9 %"
    assert [m["model"] for m in report["training"]["models"]] == list(cfg["models"])
    assert report["overview"]["campaigns"] == count(len(cfg["campaigns"]))
    assert [r["campaign"] for r in report["overview"]["table"]] == list(cfg["campaigns"])
    assert report["decisions"]["blocks"], "config/README.md's decisions are missing"
    # in-loop controller times: the NMPC's speed campaign only (a host network campaign's solve_s is a lockstep share)
    speed_campaign = cfg["report"]["speed_campaign"]
    assert [t["campaign"] for t in report["speed"]["controller_times"]] == [speed_campaign]
    assert "DESIGN \u00a7" not in json.dumps(report, ensure_ascii=False)  # no reference to a document outside
    # no raw dump: the HIL agreement is a sentence and a table of the closed-loop pairs
    agreement = json.loads((res / "hil" / "agreement.json").read_text())
    assert [p["hil"] for p in emb["hil"]["pairs"]] == [p["hil"] for p in agreement["closed_loop_pairs"]]
    assert "replay_dx_note" not in pdf_text and "closed_loop_pairs" not in pdf_text


@pytest.mark.slow
def test_figures_kept_under_results_figures(smoke_run):
    cfg = _config(smoke_run)
    figures = smoke_run / "results" / "figures"
    names = ["fig2_trajectory.png", "fig3_timeseries.png", "eta_sweep.png", "dips.png"] + [
        f"loss_{m}.png" for m in cfg["models"]]
    assert sorted(p.name for p in figures.iterdir()) == sorted([*names, "kite.gif"])  # the animation beside them
    assert (figures / "kite.gif").read_bytes()[:6] == b"GIF89a"
    for name in names:
        data = (figures / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
        if not name.startswith("loss_"):  # loss.png copies keep train's own PNG as written
            assert b"Software" not in data, name  # no metadata: bytes depend on the data only
    # one rendering of the η-sweep: the report's figure is psat.png, byte for byte
    psat_png = (smoke_run / "results" / "verification" / "psat.png").read_bytes()
    assert (figures / "eta_sweep.png").read_bytes() == psat_png
    report = _report_json(smoke_run)
    assert report["trajectory"]["image"] == "/results/figures/fig2_trajectory.png"
    assert report["backoff"]["image"] == "/results/figures/eta_sweep.png"


@pytest.mark.slow
def test_report_pdf_byte_identical_on_rerun(smoke_copy, run_snakemake):
    out = smoke_copy / "results" / "report"
    first = {name: (out / name).read_bytes() for name in ("report.pdf", "report.json", "report.typ")}
    run_snakemake(smoke_copy, "--cores", "1", "--configfile", "config/smoke.yaml", "--forcerun", "report",
                  "results/report/report.pdf")
    for name, data in first.items():
        assert (out / name).read_bytes() == data, f"{name} differs between two runs on the same inputs"
    # and built a third time directly from the library, into other files, from what the job was given
    job = _logged(smoke_copy)
    inputs = {k: str(smoke_copy / v) for k, v in job["inputs"].items()}
    prov = R.report_provenance(json.loads(first["report.json"])["provenance"]["config_sha256"], smoke_copy, inputs,
                               job["dispatch"])
    again = {"json": out / "again.json", "typ": out / "again.typ", "pdf": out / "again.pdf"}
    R.make_report(inputs, job["settings"], D.ReportContext(**job["context"]), prov, again, smoke_copy,
                  job["producers"])
    assert again["pdf"].read_bytes() == first["report.pdf"]
    assert again["typ"].read_bytes() == first["report.typ"] == R.template_path().read_bytes()


@pytest.mark.slow
def test_report_inputs_do_not_depend_on_existing_files(smoke_copy, run_snakemake):
    """A bench file left by `make bench` neither becomes a report input nor reruns the report; the optional
    artifacts the report got are those a rule makes (here the HIL agreement)."""
    got = _logged(smoke_copy)["inputs"]
    assert "hil_agreement" in got and "nmpc_bench" not in got and "nn_bench" not in got
    bench = smoke_copy / "results" / "bench"
    strays = [bench / "nmpc.json", bench / "nn.json"]
    try:
        for p in strays:
            p.write_text(sealed_json_text({"median_s": 0.001}))
        # the report job as planned: its input list (forced, so the dry run prints it) has no bench file
        planned = _planned_inputs(run_snakemake(smoke_copy, "results/report/report.pdf", "-n", "--cores", "1",
                                                "--configfile", "config/smoke.yaml", "--forcerun", "report"))
        assert "results/hil/agreement.json" in planned
        assert not {"results/bench/nmpc.json", "results/bench/nn.json"} & planned, sorted(planned)
        proc = run_snakemake(smoke_copy, "results/report/report.pdf", "-n", "--cores", "1",
                             "--configfile", "config/smoke.yaml")
        assert "Nothing to be done" in proc.stdout, proc.stdout[-3000:]
    finally:
        for p in strays:
            p.unlink(missing_ok=True)
    speed = _report_json(smoke_copy)["speed"]
    assert speed["nmpc"] is None and speed["nn"] is None
    assert speed["absent"][:2] == [{"name": "nmpc_bench", "command": "make bench"},
                                   {"name": "nn_bench", "command": "make bench"}]
    quality_absent = speed["absent"][2]
    assert quality_absent["name"] == "nmpc_quality" and "towkite.tools.nmpc_quality" in quality_absent["command"]
    assert speed["quality"] is None


def _planned_inputs(proc) -> set[str]:
    planned = re.search(r"rule report:\n\s+input: (.*)\n", proc.stdout)
    assert planned, proc.stdout[-3000:]
    return {x.strip() for x in planned.group(1).split(",")}


@pytest.mark.slow
def test_required_input_and_verification_defaults(smoke_copy, run_snakemake):
    """`report.require` makes an optional artifact an input; the psat and guarantee inputs follow the config's
    verification section."""
    cfg = _config(smoke_copy)
    cfg["report"]["require"] = ["nmpc_bench"]
    (smoke_copy / "config" / "smoke_require.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    stray = smoke_copy / "results" / "bench" / "nmpc.json"
    stray.write_text(sealed_json_text({"median_s": 0.001}))
    try:
        planned = _planned_inputs(run_snakemake(smoke_copy, "results/report/report.pdf", "-n", "--cores", "1",
                                                "--configfile", "config/smoke_require.yaml", "--forcerun", "report"))
    finally:
        stray.unlink()
    assert {"results/bench/nmpc.json", "results/verification/psat.json",
            "results/verification/guarantee.json"} <= planned, sorted(planned)


@pytest.mark.slow
def test_report_has_no_time_stamp(smoke_run):
    out = smoke_run / "results" / "report"
    typ = (out / "report.typ").read_text(encoding="utf-8")
    assert "date: none" in typ
    for text in (typ, (out / "report.json").read_text(encoding="utf-8")):
        assert not re.search(r"20\d\d-\d\d-\d\d[ T]\d\d:\d\d", text)
    assert b"/CreationDate" not in (out / "report.pdf").read_bytes()


@pytest.mark.slow
def test_missing_input_names_its_stage(smoke_copy):
    """The producers the workflow hands the job name the rule (and its file) that makes each input."""
    job = _logged(smoke_copy)
    assert job["producers"]["psat"] == "rule `fit_psat` (workflow/rules/verify.smk)"
    assert job["producers"]["table2"] == "rule `table2` (workflow/rules/report.smk)"
    inputs = {k: str(smoke_copy / v) for k, v in job["inputs"].items()}
    outputs = {k: smoke_copy / f"x.{k}" for k in ("json", "typ", "pdf")}
    ctx = D.ReportContext(**job["context"])
    with pytest.raises(R.MissingArtifactError, match=r"nope\.json \(input 'psat'\): made by rule `fit_psat`"):
        R.make_report({**inputs, "psat": str(smoke_copy / "nope.json")}, job["settings"], ctx, {}, outputs,
                      smoke_copy, job["producers"])
    with pytest.raises(FileNotFoundError, match=r"rule `table2`"):
        R.make_report({**inputs, "table2": str(smoke_copy / "missing.csv")}, job["settings"], ctx, {}, outputs,
                      smoke_copy, job["producers"])
    assert not any(p.exists() for p in outputs.values())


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
    text = html.read_text(encoding="utf-8", errors="replace")
    assert "kite.gif" in text and "One Table II run (run 0) animated" in text  # the animation, with its caption


# ------------------------------------------------------------------------------------------------ units
def test_numbers_carry_their_precision():
    assert sig(15.188, 3) == "15.2" and sig(0.7766, 3) == "0.777" and sig(48.055, 3) == "48.1"
    assert sig(1.126e-6, 2) == "1.1 × 10⁻⁶" and sig(0.0013, 2, small=1e-2) == "1.3 × 10⁻³"
    assert sig(0.0, 2) == "0" and sig(None, 2) == "–" and sig(float("nan"), 2) == "–" and sig(16.8, 2) == "17"
    assert fixed(242.86, 1) == "242.9" and fixed(-0.01, 1) == "0.0"
    assert count(80957) == "80,957" and plain(0.5) == "0.5" and plain(150.0) == "150" and plain(0.001) == "0.001"
    assert percent(1 - 0.951, 2) == "4.9 %"
    assert signed_percent(-2.7, 1) == "−2.7 %" and signed_percent(0.4, 1) == "+0.4 %"
    assert paper_value(224.44) == "224.44" and paper_value(2.499) == "2.499" and paper_value(51.32) == "51.32"
    assert D.paper_violation_text(2.621e-3) == "2.621 × 10⁻³" and D.violation_text(1.33e-2) == "0.013"
    assert D.thrust_text(242.86) == "242.9"


def test_markdown_blocks():
    md = ("# Title\n\nText with `code_x`, **bold** and a [link](https://example.org/a_b).\n\n## Decisions\n\n"
          "| item | value | why |\n|---|---|---|\n| a_b | 1 \\| 2 | #x $y$ <z> @w |\n\n- one\n- two_2\n\n"
          "## Keys\n\nskipped text\n\n### sub\n\nalso skipped\n\n## After\n\nkept\n")
    blocks = markdown_blocks(md, ["Keys"])
    assert [next(iter(b)) for b in blocks] == ["par", "heading", "table", "list", "heading", "par"]
    assert blocks[0]["par"] == ["Text with ", {"code": "code_x"}, ", ", {"strong": "bold"}, " and a ",
                                {"link": "https://example.org/a_b", "text": "link"}, "."]
    assert blocks[1] == {"heading": ["Decisions"], "level": 1}
    assert [runs_text(c) for c in blocks[2]["table"]["rows"][0]] == ["a_b", "1 | 2", "#x $y$ <z> @w"]
    assert [runs_text(r) for r in blocks[3]["list"]] == ["one", "two_2"] and not blocks[3]["ordered"]
    assert "skipped" not in json.dumps(blocks) and runs_text(blocks[5]["par"]) == "kept"


def _minimal(tmp_path: Path) -> tuple[dict, dict, D.ReportContext]:
    """Settings, inputs and context build_report_data can run on: a table2.csv and nothing else."""
    pd.DataFrame([], columns=TABLE2_COLUMNS).to_csv(tmp_path / "table2.csv", index=False)
    ctx = D.ReportContext(campaigns={}, models=[], t_e=0.05, h_min=100.0, horizon=20, solver="fatrop", layers=6,
                          width=10, features="x3", firmware_model=None, readme="config/README.md",
                          absent={"nmpc_bench": "make bench"})
    return report_settings(SMOKE_REPORT, ("nmpc_bench", "nn_bench")), {"table2": str(tmp_path / "table2.csv")}, ctx


def test_minimal_report_compiles(tmp_path):
    """Every section but Table II may be missing: the template says so, and the PDF builds."""
    settings, inputs, ctx = _minimal(tmp_path)
    outputs = {k: tmp_path / f"r.{k}" for k in ("json", "typ", "pdf")}
    data = R.make_report(inputs, settings, ctx, {}, outputs, tmp_path, {})
    assert data["trajectory"] is None and data["backoff"] is None and data["embedded"]["size"] is None
    assert read_json_checked(outputs["json"], "rule 'report'") == data  # with its checksum
    text = _text(outputs["pdf"])
    for piece in ("was not found", "No η-sweep in this config", "builds no firmware", "make bench"):
        assert piece in text, piece


def test_a_config_without_the_input_study_says_so_and_where_to_find_it(tmp_path):
    """``report.feature_comparison: null`` (the paper config): no input table, a line naming the key and the README."""
    settings, inputs, ctx = _minimal(tmp_path)
    settings = report_settings({**SMOKE_REPORT, "feature_comparison": None}, ("nmpc_bench", "nn_bench"))
    outputs = {k: tmp_path / f"r.{k}" for k in ("json", "typ", "pdf")}
    data = R.make_report(inputs, settings, ctx, {}, outputs, tmp_path, {})
    assert data["training"]["features"] == [] and data["training"]["feature_study"] is False
    text = " ".join(_text(outputs["pdf"]).split())
    assert "is not flown in this config" in text and "feature_comparison: null" in text
    with_study = D.build_report_data(inputs, report_settings(SMOKE_REPORT, ("nmpc_bench", "nn_bench")), ctx, {},
                                     tmp_path)["training"]
    assert with_study["feature_study"] is True


def test_speed_section_says_how_to_make_the_bench_files(tmp_path):
    settings, inputs, ctx = _minimal(tmp_path)
    (tmp_path / "nmpc.json").write_text(sealed_json_text({"median_s": 0.0123}))
    speed = D.build_report_data(inputs, settings, ctx, {}, tmp_path)["speed"]
    assert speed["nmpc"] is None and speed["absent"] == [{"name": "nmpc_bench", "command": "make bench"}]
    ctx_bench = D.ReportContext(**{**ctx.__dict__, "absent": {}})
    speed = D.build_report_data({**inputs, "nmpc_bench": str(tmp_path / "nmpc.json")}, settings, ctx_bench, {},
                                tmp_path)["speed"]
    assert speed["nmpc"]["median_ms"] == "12.3" and speed["absent"] == []  # read only when an input
    assert speed["nmpc"]["fatrop_median_ms"] is None  # an older bench file without the fatrop reference
    (tmp_path / "nmpc.json").write_text(sealed_json_text({"solver": "tree_ip", "median_s": 0.01,
                                                          "fatrop_median_s": 0.033}))
    speed = D.build_report_data({**inputs, "nmpc_bench": str(tmp_path / "nmpc.json")}, settings, ctx_bench, {},
                                tmp_path)["speed"]
    assert speed["nmpc"]["solver"] == "tree_ip" and speed["nmpc"]["fatrop_median_ms"] == "33.0"
    assert speed["nmpc"]["speedup_fatrop"] == "3.3×"


def _quality_file(path: Path) -> Path:
    """A small nmpc_quality.json: the default and one variant, 4 paired runs, the replayed objectives."""
    def variant(thrust, more=None, lower=None):
        out = {"runs": 4, "thrust_avg_kN": thrust, "violation_max_m": 1.25, "fallbacks": 2, "failed_solves": 7,
               "iterations_mean": 20.66, "cpu_ms_per_solve": 8.94}
        if more is not None:
            out["paired"] = {"thrust_diff_pct": {"mean": 3.878, "low": 1.766, "high": 5.991}, "runs_more_thrust": more}
        return out
    q = {"complete": False, "loop": {"campaign": "test_rnmpc_eta0", "runs": [0, 1, 2, 3], "duration_s": 70.0},
         "confidence": 0.95, "objective_margin": 1.0,
         "summary": {"default": variant(214.236), "mu_init=0.1": variant(222.767, more=4)},
         "objectives": {"default": {"compared": 0}, "mu_init=0.1": {"compared": 460, "lower_fraction": 0.2174}}}
    path.write_text(sealed_json_text(q))
    return path


def test_speed_section_shows_the_quality_table(tmp_path):
    settings, inputs, ctx = _minimal(tmp_path)
    inputs = {**inputs, "nmpc_quality": str(_quality_file(tmp_path / "nmpc_quality.json"))}
    outputs = {k: tmp_path / f"r.{k}" for k in ("json", "typ", "pdf")}
    data = R.make_report(inputs, settings, ctx, {}, outputs, tmp_path, {})
    quality = data["speed"]["quality"]
    assert quality["runs"] == "4" and not quality["complete"]
    default, variant = quality["rows"]
    assert default["diff"] == "—" and default["lower"] == "—" and default["thrust"] == "214.24"
    assert variant["diff"] == "+3.9 % [+1.8, +6.0]" and variant["more"] == "4 of 4" and variant["lower"] == "21.7 %"
    text = _text(outputs["pdf"])
    assert "Closed-loop quality" in text and "mu_init=0.1" in text and "stopped before its last" in text


def test_inconsistent_guarantee_json_raises_value_error(tmp_path):
    settings, inputs, ctx = _minimal(tmp_path)
    (tmp_path / "g.json").write_text(sealed_json_text({"confidence": 0.95, "campaigns": {},
                                                 "runs_needed": [{"epsilon": 0.01, "delta": 0.05, "runs": 300}]}))
    with pytest.raises(ValueError, match=r"300 runs for epsilon = 0.01, delta = 0.05 disagrees .* 299"):
        D.build_report_data({**inputs, "guarantee": str(tmp_path / "g.json")}, settings, ctx, {}, tmp_path)


def test_settings_and_missing_inputs_are_named():
    with pytest.raises(ValueError, match=r"report.require: \['nn_bench'\] are none of the optional inputs"):
        report_settings({**SMOKE_REPORT, "require": ["nn_bench"]}, ("hil_agreement",))
    assert report_settings(SMOKE_REPORT, ())["figure_run"] == SMOKE_REPORT["figure_run"]
    with pytest.raises(R.MissingArtifactError, match=r"agreement.json \(input 'hil_agreement'\): made by the HIL"):
        R.check_inputs({"hil_agreement": "/nonexistent/agreement.json"}, {"hil_agreement": "the HIL stage"})
    with pytest.raises(R.MissingArtifactError, match=r"made by the workflow \(snakemake /nonexistent/a.json\)"):
        R.check_inputs({"x": "/nonexistent/a.json"}, {})


def test_make_figures_copies_psat_png(tmp_path):
    src = tmp_path / "psat.png"
    src.write_bytes(b"\x89PNG-bytes")
    out = tmp_path / "figs" / "eta_sweep.png"
    make_figures({"psat_png": str(src)}, {"fig_eta_sweep": str(out)}, {"fig_eta_sweep": "psat_png"}, {}, 0, 100.0)
    assert out.read_bytes() == src.read_bytes()
    assert sorted(p.name for p in out.parent.iterdir()) == ["eta_sweep.png"]


def test_table2_columns_prefers_hil_and_features():
    rows = []
    for src, method, feat, camp in (("host", "nn", "x3", "x3"), ("host", "nn", "x3u", "x3u"),
                                     ("hil", "nnq", "x3u", "q"), ("hil", "nn", "x3u", "hil")):
        rows.append({"campaign": camp, "method": method, "source": src, "features": feat, "eta": 0.0,
                     "paper_eta": "zero", "t_c_ms": 150, "noise_std": 0.01, "thrust_avg_kN": 1.0,
                     "violation_avg_m": 0.0, "violation_max_m": 0.0, "runs": 2})
    cols = D.table2_columns(pd.DataFrame(rows), "x3u")
    assert cols[1]["ours"]["campaign"] == "hil" and cols[1]["host"]["campaign"] == "x3u"
    assert cols[0]["ours"] is None
    cols = D.table2_columns(pd.DataFrame(rows[:2]), "x3u")
    assert cols[1]["ours"]["campaign"] == "x3u" and cols[1]["host"] is None
    # the paper column comes from paper_eta, not from η: a backoff pinned to η = 0 fills the η = 5 column
    pinned = [{**rows[1], "campaign": "b", "paper_eta": "backoff"}, {**rows[1], "campaign": "z"}]
    cols = D.table2_columns(pd.DataFrame(pinned), "x3u")
    assert cols[1]["ours"]["campaign"] == "z" and cols[5]["ours"]["campaign"] == "b"


def test_pipeline_bench_summary(tmp_path):
    root = tmp_path / "bench"
    header = "s\th:m:s\tmax_rss\tmax_vms\tmax_uss\tmax_pss\tio_in\tio_out\tmean_load\tcpu_time\n"
    files = {"simulate/a/shard-0.tsv": 2.0, "simulate/a/shard-1.tsv": 3.0, "simulate/b/shard-0.tsv": 1.0,
             "train/m.tsv": 4.0, "fit_psat.tsv": 0.5}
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
    assert set(R.report_provenance("abc", ".")) == set(prov) | {"dispatch", "deployed"}


def test_a_fitted_p_sat_curve_is_read_at_the_chosen_eta_and_at_the_level(tmp_path):
    """psat.json's fitted curves hold the η grid and p_sat lists (a paper-scale sweep fits both; the smoke sweep,
    with one class only, fits neither): the report reads each at the chosen η and where it reaches 0.99."""
    grid = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5]
    svm = {"eta": grid, "p_sat": [0.5, 0.8, 0.95, 0.98, 0.995, 0.999], "reason": None}
    gp = {"eta": grid, "p_sat": [0.5, 0.6, 0.7, 0.8, 0.9, 0.95], "reason": None}
    assert D.curve_summary(svm, 1.5) == {"fitted": True, "reason": None, "p_at_eta": "0.980", "eta_level_m": "2",
                                         "level": "0.99"}
    assert D.curve_summary(gp, 1.25)["p_at_eta"] == "0.750" and D.curve_summary(gp, 1.25)["eta_level_m"] is None
    assert D.curve_summary({"eta": None, "p_sat": None, "reason": "only one class"}, 1.5)["reason"] == "only one class"
    # and the whole report builds on such a psat.json
    settings, inputs, ctx = _minimal(tmp_path)
    psat = {"campaign": "eta_sweep", "n_runs": 100, "n_violated": 7, "window_s": 70.0, "eta_sat": 1.22, "eta": 1.5,
            "eta_source": "computed", "eta_grid_m": 0.5, "no_violation": False, "svm": svm, "gp": gp,
            "rule": "certified", "eta_paper": 1.25}
    (tmp_path / "psat.json").write_text(sealed_json_text(psat))
    outputs = {k: tmp_path / f"r.{k}" for k in ("json", "typ", "pdf")}
    data = R.make_report({**inputs, "psat": str(tmp_path / "psat.json")}, settings, ctx, {}, outputs, tmp_path, {})
    assert [c["p_at_eta"] for c in data["backoff"]["curves"]] == ["0.980", "0.800"]
    at_paper = D.curve_summary(svm, 1.25)["p_at_eta"]
    assert [c["p_at_paper_eta"] for c in data["backoff"]["curves"]] == [at_paper, "0.750"]
    text = _text(outputs["pdf"]).replace("p sat", "psat").replace("\u2019", "'")
    assert (f"gives psat = {at_paper} at the paper's rule's η and 0.980 at the η flown and reaches 0.99 at η = 2 m"
            in text), text
    assert "the paper's rule gives η = 1.25 m" in text and "(rule certified, computed)" in text, text


def test_the_report_names_the_ledger_row_a_certificate_reproduces_and_says_when_it_differs():
    """A registered certificate 'reproduces ledger row N' (and says so when its result is not the ledger's); any other
    is an unregistered attempt; the earlier regime's families give one sentence with their family-wise figures."""
    from towkite.report.data import _certificate_row, _earlier_regime, confidence_text

    base = {"name": "host", "source": "host", "controller": "nn", "model": "nn_eta_d2", "eta": 5.5,
            "draw_set": "cert_host_5", "runs": 1000, "satisfied": 999, "p_sat_lower": 0.99527, "target": 0.99,
            "confidence": 0.95, "delta": 0.05, "family": "legacy-host", "family_confidence": 0.65,
            "family_statements": 7, "network_sha256": "ab" * 32, "registered": True, "ledger_row": 31,
            "ledger_result": {"row": 33, "violated": 1, "passed": True}, "reproduces": True, "passed": True}
    row = _certificate_row(base)
    assert row["ledger"] == "reproduces ledger row 31" and row["differs"] is None
    assert (row["confidence"], row["family_confidence"]) == ("95 %", "65 %")
    row = _certificate_row({**base, "satisfied": 990, "reproduces": False, "passed": False})
    assert row["ledger"] == "reproduces ledger row 31" and "row 33: 1 violated, passed" in row["differs"]
    row = _certificate_row({**base, "registered": False, "ledger_row": None, "family": None,
                            "family_confidence": None, "ledger_result": None, "reproduces": None})
    assert row["ledger"].startswith("not the registered controller") and row["family_confidence"] == "–"
    families = [{"family": "legacy-host", "current": False, "statements": 7, "flights": 7, "deltas": [0.05],
                 "risk": 0.35, "confidence": 0.65},
                {"family": "legacy-hil", "current": False, "statements": 7, "flights": 7, "deltas": [0.05],
                 "risk": 0.35, "confidence": 0.65},
                {"family": "family-1", "current": True, "statements": 0, "flights": 0, "deltas": [], "risk": 0.0,
                 "confidence": 1.0}]
    sentence = _earlier_regime(families)
    assert "7 certificate flights" in sentence and "≥ 65 %" in sentence and "together with ≥ 30 %" in sentence
    assert _earlier_regime(families[2:]) is None and confidence_text(0.9975) == "99.75 %"


# ------------------------------------------------------------------------------------------ the first page
def _paper_like_table(scale: float) -> pd.DataFrame:
    """A table2.csv frame with one row per paper column, thrust = scale × the paper's, violations the paper's
    except one backoff column that violates."""
    rows = []
    for i, col in enumerate(TABLE2):
        rows.append({"campaign": f"c{i}", "method": col["method"], "source": "host", "features": "x3",
                     "eta": 0.0 if col["eta"] == "zero" else 5.5, "paper_eta": col["eta"], "t_c_ms": col["t_c_ms"],
                     "noise_std": 0.01, "thrust_avg_kN": scale * col["thrust_avg_kN"],
                     "violation_avg_m": col["violation_avg_m"], "violation_max_m": 0.25 if i == 7 else
                     col["violation_max_m"], "runs": 60})
    return pd.DataFrame(rows)


def _summary_certificate(**fields) -> dict:
    base = {"name": "hil", "source": "hil", "model": "nn_x", "eta": 5.5, "t_c": 0.15, "noise_std": 0.01,
            "duration_s": 70.0, "runs": 1000, "satisfied": 999, "confidence": 0.9975, "p_sat_lower": 0.99402,
            "target": 0.99, "passed": True}
    return {**base, **fields}


def test_summary_ratios_claim_firmware_and_nmpc():
    from towkite.report.summary import summary_data

    cols = D.table2_columns(_paper_like_table(1.02), "x3")
    guarantee = {"certificates": [_summary_certificate(name="host", source="host"), _summary_certificate(
        registered=True, family="family-1", family_statements=3, family_confidence=0.9925)]}
    size = {"total_bytes": 15016}
    timing = {"clock_hz": 89e6, "ekf_ms_at_clock": 1.0104, "nn_ms_at_clock": 0.7774}
    s = summary_data(cols, guarantee=guarantee, size=size, timing=timing, nmpc=None, nmpc_absent="make bench",
                     h_min=100.0)
    t2 = s["table2"]
    assert t2["matched"] == 8 and t2["thrust_ratio_min"] == pytest.approx(1.02) == t2["thrust_ratio_max"]
    assert t2["backoff_thrust_ratio"] == pytest.approx(221.59 / 224.44) == t2["paper_backoff_thrust_ratio"]
    assert t2["nn_thrust_ratio"] == pytest.approx(226.85 / 224.44)
    assert t2["violation_max_m"] == t2["paper_violation_max_m"] == 2.499
    assert (t2["backoff_violating"], t2["backoff_columns"]) == (1, 4)
    assert "our average thrust is 1.02 × the paper's" in t2["sentence"] and "1 of the 4 backoff" in t2["sentence"]
    claim = s["claim"]["sentence"]
    assert claim.startswith("Certificate hil:") and "≥ 0.9940 at confidence 99.75 %" in claim
    assert "family-wise 99.25 % over the 3 statements of family family-1" in claim and "70 s run" in claim
    assert "0.293 × the paper's 51.32 kB" in s["firmware"]["sentence"]
    assert "0.0424 × the paper's 23.84 ms" in s["firmware"]["sentence"]
    assert "not in this run" in s["nmpc"]["sentence"] and "make bench" in s["nmpc"]["sentence"]
    assert [r["section"] for r in s["rows"]] == ["table2"] * 5 + ["certification"] + ["embedded"] * 3 + ["speed"]
    assert s["rows"][-3]["ratio"] == "0.0424" and s["rows"][0]["ratio"] == "1.02"
    # an unregistered attempt makes no claim; a faster NMPC is quoted against each peer
    s = summary_data(cols, guarantee={"certificates": [_summary_certificate(registered=False, passed=False)]},
                     size=None, timing=None, nmpc={"solver": "tree_ip", "median_s": 0.01, "fatrop_median_s": 0.033,
                                                   "baseline_ipopt_median_s": 0.05}, nmpc_absent=None, h_min=100.0)
    assert "unregistered attempt" in s["claim"]["sentence"] and "makes no claim" in s["claim"]["sentence"]
    assert "3.3× faster than fatrop, 5.0× faster than IPOPT" in s["nmpc"]["sentence"]
    assert [r["ratio"] for r in s["nmpc"]["rows"]] == ["0.303", "0.200"]
    assert s["firmware"]["sentence"] == "This run builds no firmware."
    empty = summary_data(D.table2_columns(_paper_like_table(1.0).iloc[:0], "x3"), guarantee=None, size=None,
                         timing=None, nmpc=None, nmpc_absent=None, h_min=100.0)
    assert "No campaign" in empty["table2"]["sentence"] and "not an input" in empty["claim"]["sentence"]


def test_summary_points_at_sections_the_report_has(tmp_path):
    """Without guarantee.json the claim points at the backoff section (the certification section is absent), and
    the minimal report's first page still says what was found."""
    settings, inputs, ctx = _minimal(tmp_path)
    outputs = {k: tmp_path / f"r.{k}" for k in ("json", "typ", "pdf")}
    data = R.make_report(inputs, settings, ctx, {}, outputs, tmp_path, {})
    assert data["certification"] is None and data["summary"]["claim"]["section"] == "backoff"
    first = re.sub(r"\s+", " ", pypdf.PdfReader(str(outputs["pdf"])).pages[0].extract_text())
    assert "What was found." in first and "not in this run" in first


def test_first_page_says_what_was_found(smoke_run):
    """report.json's summary from the smoke run's artifacts, and the PDF's first page carrying it."""
    res = smoke_run / "results"
    summary = _report_json(smoke_run)["summary"]
    tab = D.read_table2(res / "tables" / "table2.csv")
    cols = [c for c in D.table2_columns(tab, "x3") if c["ours"] is not None]
    ratios = [c["ours"]["thrust_avg_kN"] / c["paper"]["thrust_avg_kN"] for c in cols]
    assert summary["table2"]["thrust_ratio_min"] == pytest.approx(min(ratios))
    assert summary["table2"]["thrust_ratio_max"] == pytest.approx(max(ratios))
    certs = json.loads((res / "verification" / "guarantee.json").read_text())["certificates"]
    # the firmware's own computation's satisfaction claim: natively flown, not the severity or thrust statement
    native = next(c for c in certs if c["source"] == "native" and c["claim"] == "")
    assert summary["claim"]["name"] == native["name"] and summary["claim"]["registered"] == native["registered"]
    assert (not native["registered"]) == ("unregistered attempt" in summary["claim"]["sentence"])
    assert "the firmware's C in a native loop" in summary["claim"]["sentence"]
    size = json.loads((res / "firmware" / "size.json").read_text())
    assert sig(size["total_bytes"] / 1000.0, 3) + " kB" in summary["firmware"]["sentence"]
    assert "not in this run" in summary["nmpc"]["sentence"]  # the smoke report has no nmpc.json
    reader = pypdf.PdfReader(str(res / "report" / "report.pdf"))
    first = re.sub(r"\s+", " ", reader.pages[0].extract_text())
    assert "What was found." in first and "Section 3" in first and "ours / reference" in first
    assert " ".join(summary["claim"]["sentence"].split()[:4]) in first
