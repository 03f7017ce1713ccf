"""Table II metrics and the long-form Table II (towkite.report.table2)."""

import json

import pandas as pd
import pytest

from towkite.artifacts import write_parquet_atomic
from towkite.report.table2 import (
    TABLE2_COLUMNS,
    Table2Row,
    format_cell,
    method_of,
    paper_eta_kind,
    table2,
    table2_entries,
    table2_from_files,
    table2_markdown,
)
from towkite.sim.metrics import campaign_metrics
from towkite.sim.records import RECORD_KEY, campaign_record, file_sha256

H_MIN = 100.0


def tiny(controller="rnmpc", eta=0.0, t_c=0.15, noise_std=0.01, heights=(101.0, 99.0, 97.5, 100.0),
         thrust=(200.0, 210.0, 220.0, 250.0)) -> pd.DataFrame:
    """Two runs of two rows each."""
    return pd.DataFrame({"run": [0, 0, 1, 1], "thrust_kN": thrust, "height_m": heights,
                         "controller": controller, "eta": eta, "t_c": t_c, "noise_std": noise_std,
                         "ctrl": [True, False, True, False], "status": ["ok", "", "ok", ""]})


def _spec(controller, eta, source="host", model=None):
    spec = {"controller": controller, "eta": eta, "t_c": 0.15, "noise_std": 0.01, "runs": 2, "duration": 0.1,
            "draw_set": "test", "shards": 1, "role": "test", "source": source}
    return {**spec, "model": model} if model else spec


def _write(frame, path, name, spec, eta_used=None, weights=None):
    """A table as rule merge writes it: with its record."""
    sha = file_sha256(weights) if weights else None
    write_parquet_atomic(frame, path, metadata={RECORD_KEY: campaign_record(name, spec, eta_used, sha)})


def test_metrics_equal_hand_computation():
    m = campaign_metrics(tiny(), H_MIN)
    assert m["thrust_avg_kN"] == pytest.approx((200 + 210 + 220 + 250) / 4)
    # violations: 0, 1, 2.5, 0
    assert m["violation_avg_m"] == pytest.approx(3.5 / 4)
    assert m["violation_max_m"] == pytest.approx(2.5)
    assert m["runs"] == 2
    m90 = campaign_metrics(tiny(), h_min=98.0)
    assert m90["violation_avg_m"] == pytest.approx(0.5 / 4) and m90["violation_max_m"] == pytest.approx(0.5)


def test_no_violation_gives_zero():
    m = campaign_metrics(tiny(heights=(120.0, 130.0, 100.0, 140.0)), H_MIN)
    assert m["violation_avg_m"] == 0.0 and m["violation_max_m"] == 0.0


def test_table2_fills_paper_values_only_for_matching_rows():
    specs = [
        Table2Row("test_rnmpc_eta0", tiny("rnmpc"), eta_spec=0.0),
        Table2Row("nn_eta0_tc100", tiny("nn", t_c=0.1), "hil", "x3u", eta_spec=0.0),
        Table2Row("nn_eta_tc50", tiny("nn:nn_eta", eta=3.5, t_c=0.05), "host", "x3", eta_spec="backoff"),
        Table2Row("rnmpc_tc100", tiny("rnmpc", t_c=0.1), eta_spec=0.0),                   # no such paper column
        Table2Row("nn_noise003", tiny("nn", noise_std=0.03), "host", "x3u", eta_spec=0.0),  # other noise level
        Table2Row("nnq_eta0", tiny("nnq"), "hil", "x3u", eta_spec=0.0),                    # method not in the paper
        Table2Row("rnmpc_eta2", tiny("rnmpc", eta=2.0), eta_spec=2.0),   # a fixed η > 0 is not the backoff column
    ]
    t = table2(specs, H_MIN)
    assert list(t.columns) == TABLE2_COLUMNS
    by = t.set_index("campaign")
    assert by.loc["test_rnmpc_eta0", "paper_thrust_avg_kN"] == 224.44
    assert by.loc["test_rnmpc_eta0", "paper_violation_max_m"] == 2.499
    assert by.loc["test_rnmpc_eta0", "features"] == ""
    assert by.loc["nn_eta0_tc100", "paper_thrust_avg_kN"] == 226.97
    assert by.loc["nn_eta0_tc100", "paper_violation_avg_m"] == 1.669e-3
    assert by.loc["nn_eta0_tc100", "source"] == "hil" and by.loc["nn_eta0_tc100", "t_c_ms"] == 100
    assert by.loc["nn_eta_tc50", "method"] == "nn" and by.loc["nn_eta_tc50", "eta"] == 3.5
    assert by.loc["nn_eta_tc50", "paper_thrust_avg_kN"] == 223.05
    assert by.loc["nn_eta_tc50", "paper_violation_max_m"] == 0.0
    for name in ("rnmpc_tc100", "nn_noise003", "nnq_eta0", "rnmpc_eta2"):
        assert by.loc[name, ["paper_thrust_avg_kN", "paper_violation_avg_m", "paper_violation_max_m"]].isna().all()
    assert by.loc["nn_eta0_tc100", "thrust_avg_kN"] == pytest.approx(220.0)
    md = table2_markdown(t)
    assert md.count("\n| ") == len(specs) and "224.44" in md and "| – |" in md


def test_method_and_settings_come_from_columns_not_names():
    # a campaign named like an RNMPC one but run with the network
    row = table2([Table2Row("test_rnmpc_eta0", tiny("nn", t_c=0.05), "host", "x3", eta_spec=0.0)], H_MIN).iloc[0]
    assert row["method"] == "nn" and row["t_c_ms"] == 50 and row["paper_thrust_avg_kN"] == 227.05
    with pytest.raises(ValueError, match="controller 'mpc'"):
        method_of("mpc")
    mixed = tiny()
    mixed.loc[0, "eta"] = 1.0
    with pytest.raises(ValueError, match="'eta' should hold one value"):
        table2([Table2Row("c", mixed)], H_MIN)
    with pytest.raises(ValueError, match="features"):
        table2([Table2Row("c", tiny("nn"))], H_MIN)


def test_table2_from_files_reads_parquet_and_weights(tmp_path):
    rnmpc, nn = tmp_path / "a.parquet", tmp_path / "b.parquet"
    spec_a, spec_b = _spec("rnmpc", 0.0), _spec("nn", "backoff", source="hil", model="nn_m")
    _write(tiny("rnmpc"), rnmpc, "a", spec_a)
    _write(tiny("nn", eta=1.5), nn, "b", spec_b, eta_used=1.5)
    weights = tmp_path / "nn_m" / "weights.json"
    weights.parent.mkdir()
    weights.write_text(json.dumps({
        "format": "towkite-mlp-1", "features": ["theta_hat", "phi_hat", "psi_hat"], "wrap_psi": True,
        "activation": "tanh", "input_mean": [0, 0, 0], "input_std": [1, 1, 1], "output_mean": 0.0,
        "output_std": 1.0, "u_max": 10.0,
        "layers": [{"W": [[0, 0, 0]], "b": [0]}, {"W": [[1]], "b": [0]}]}))
    entries = [{"campaign": "a", "parquet": rnmpc, "spec": spec_a, "eta": 0.0, "runs": 2, "steps_per_run": 2},
               {"campaign": "b", "parquet": nn, "spec": spec_b, "source": "hil", "weights": weights,
                "eta": "backoff"}]
    t = table2_from_files(entries, H_MIN, backoff=1.5)
    assert list(t["features"]) == ["", "x3"] and list(t["source"]) == ["host", "hil"]
    assert list(t["paper_eta"]) == ["zero", "backoff"]
    assert t["paper_thrust_avg_kN"].tolist() == [224.44, 221.59]  # paper columns from the entries' η
    assert t["thrust_avg_kN"].tolist() == [220.0, 220.0]
    assert t["calls"].tolist() == [2, 2] and t["failed_calls"].tolist() == [0, 0]
    out = tmp_path / "t.csv"
    t.to_csv(out, index=False)
    back = pd.read_csv(out)
    assert back["violation_avg_m"].tolist() == t["violation_avg_m"].tolist()   # full precision in the csv


def test_table2_entries_from_config():
    config = {"sim": {"t_e": 0.05},
              "campaigns": {"test_rnmpc_eta0": {"controller": "rnmpc", "eta": 0.0, "runs": 60, "duration": 70.0,
                                                "role": "test", "source": "host"},
                            "nn_hil": {"controller": "nn", "model": "nn_eta0", "source": "hil", "eta": "backoff",
                                       "runs": 60, "duration": 70.0, "role": "test"},
                            "sweep": {"controller": "rnmpc", "eta": {"uniform": [0, 10]}, "runs": 4,
                                      "duration": 2.0, "role": "sweep", "source": "host"}}}
    entries = table2_entries(config["campaigns"], config["sim"]["t_e"], lambda c: f"tables/{c}.parquet",
                             lambda m: f"nets/{m}/weights.json")
    assert entries == [
        {"campaign": "test_rnmpc_eta0", "parquet": "tables/test_rnmpc_eta0.parquet",
         "spec": config["campaigns"]["test_rnmpc_eta0"],
         "source": "host", "weights": None, "eta": 0.0, "runs": 60, "steps_per_run": 1400},
        {"campaign": "nn_hil", "parquet": "tables/nn_hil.parquet", "spec": config["campaigns"]["nn_hil"],
         "source": "hil", "weights": "nets/nn_eta0/weights.json", "eta": "backoff", "runs": 60,
         "steps_per_run": 1400},
    ]


def test_paper_column_comes_from_the_campaign_spec_not_the_table_eta():
    """verification.eta_override: 0 gives the backoff campaigns η = 0 in their tables; they must still fill the
    paper's η = 5 columns, and not collide with the η = 0 campaigns."""
    specs = [
        Table2Row("test_rnmpc_eta0", tiny("rnmpc", thrust=(1.0,) * 4), eta_spec=0.0),
        Table2Row("test_rnmpc_eta", tiny("rnmpc", eta=0.0, thrust=(2.0,) * 4), eta_spec="backoff"),
        Table2Row("nn_eta_tc150", tiny("nn", eta=0.0), "host", "x3u", eta_spec="backoff"),
    ]
    by = table2(specs, H_MIN).set_index("campaign")
    assert by.loc["test_rnmpc_eta0", "paper_eta"] == "zero"
    assert by.loc["test_rnmpc_eta0", "paper_thrust_avg_kN"] == 224.44
    assert by.loc["test_rnmpc_eta", "paper_eta"] == "backoff"
    assert by.loc["test_rnmpc_eta", "paper_thrust_avg_kN"] == 221.59  # the paper's η = 5 column
    assert by.loc["nn_eta_tc150", "paper_thrust_avg_kN"] == 221.59
    assert by.loc["test_rnmpc_eta", "eta"] == 0.0  # the displayed η is the table's
    assert (paper_eta_kind("backoff"), paper_eta_kind(0), paper_eta_kind(0.0)) == ("backoff", "zero", "zero")
    assert paper_eta_kind(5.0) is None and paper_eta_kind({"uniform": [0, 10]}) is None
    assert paper_eta_kind(False) is None and paper_eta_kind(None) is None


def test_run_count_and_rows_per_run_checked_against_the_config():
    ok = Table2Row("c", tiny(), eta_spec=0.0, runs=2, steps_per_run=2)
    assert table2([ok], H_MIN).iloc[0]["runs"] == 2
    with pytest.raises(ValueError, match=r"campaign 'c': table has 2 runs, the config says runs = 3"):
        table2([Table2Row("c", tiny(), eta_spec=0.0, runs=3, steps_per_run=2)], H_MIN)
    truncated = tiny().iloc[:3]  # run 1 lost its last row
    with pytest.raises(ValueError, match=r"campaign 'short': rows per run should be 2 .*run 1: 1"):
        table2([Table2Row("short", truncated, eta_spec=0.0, runs=2, steps_per_run=2)], H_MIN)


def test_table2_refuses_a_table_made_for_another_campaign(tmp_path):
    """Another campaign's table copied over nn_eta0's, or a backoff table that flew an older η: refused by name."""
    a, b = tmp_path / "nn_eta0_tc150.parquet", tmp_path / "nn_eta_tc150.parquet"
    spec_0, spec_eta = _spec("rnmpc", 0.0), _spec("rnmpc", "backoff")
    _write(tiny("rnmpc", eta=0.5), b, "nn_eta_tc150", spec_eta, eta_used=0.5)
    a.write_bytes(b.read_bytes())  # the copy
    entry = {"campaign": "nn_eta0_tc150", "parquet": a, "spec": spec_0, "eta": 0.0, "runs": 2, "steps_per_run": 2}
    with pytest.raises(ValueError, match=r"nn_eta0_tc150.parquet is not the table campaign 'nn_eta0_tc150'"):
        table2_from_files([entry], H_MIN)
    stale = {"campaign": "nn_eta_tc150", "parquet": b, "spec": spec_eta, "eta": "backoff"}
    with pytest.raises(ValueError, match=r"eta flown: recorded 0.5 m, the verified backoff is 1.0 m"):
        table2_from_files([stale], H_MIN, backoff=1.0)


def test_failed_calls_are_counted_per_row():
    frame = tiny()
    frame.loc[2, "status"] = "Line_Search_Failed|fallback:prev_plan"
    row = table2([Table2Row("c", frame, eta_spec=0.0)], H_MIN).iloc[0]
    assert (row["calls"], row["failed_calls"], row["fallback_rate"]) == (2, 1, 0.5)


def test_format_cell_is_public():
    assert format_cell(224.444, "thrust_avg_kN") == "224.44"
    assert format_cell(0.0, "violation_avg_m") == "0.000e+00"
    assert format_cell(2.4991, "paper_violation_max_m") == "2.499"
    assert format_cell(float("nan"), "eta") == "–" and format_cell("", "features") == "–"
    assert format_cell(60.0, "runs") == "60"
