"""The validation tool's reduction (towkite.tools.native_validation): one row per run and the target's counts, on
constructed runs whose lowest heights and ψ traces are known; and the tool end to end on the smoke run's network."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from conftest import REPO
from towkite.config_yaml import load_config_file
from towkite.tools.native_validation import certificate_draws, main, per_run, summary
from towkite.verify.figure_eight import FigureEightRule

RULE = FigureEightRule(window_s=30.0, min_span_rad=4.2, max_winding_rad=7.0)
H_MIN = 100.0


def _runs() -> pd.DataFrame:
    """Three runs of 40 s at 1 s: a figure-eight above the limit, one dipping to 99.2 m, one that never turns."""
    t = np.arange(40.0)
    frames = []
    for run, (low, psi) in enumerate([(105.0, 2.5 * np.sin(t / 3)), (99.2, 2.5 * np.sin(t / 3)),
                                      (98.5, np.full_like(t, 0.3))]):
        height = np.full_like(t, 120.0)
        height[20] = low
        frames.append(pd.DataFrame({"run": run, "t": t, "height_m": height, "eta": 5.5, "psi": psi,
                                    "thrust_kN": 240.0 + run + np.where(t < 20, 10.0, -10.0)}))
    return pd.concat(frames, ignore_index=True)


def test_each_run_is_reduced_to_its_lowest_height_dip_and_figure_eight():
    runs = per_run(_runs(), H_MIN, RULE)
    assert runs["min_height_m"].tolist() == [105.0, 99.2, 98.5]
    np.testing.assert_allclose(runs["dip_m"], [5.5 - 5.0, 5.5 + 0.8, 5.5 + 1.5])
    assert runs["lost_figure_eight"].tolist() == [False, False, True]
    np.testing.assert_allclose(runs["mean_thrust_kN"], [240.0, 241.0, 242.0])


def test_the_summary_counts_violations_deep_violations_and_lost_figure_eights():
    out = summary(per_run(_runs(), H_MIN, RULE), H_MIN)
    assert (out["runs"], out["violated"], out["below_h_min_minus_1m"], out["lost_figure_eight"]) == (3, 2, 1, 1)
    assert out["violated_and_lost"] == 1 and out["lowest_height_m"] == 98.5
    assert [r["run"] for r in out["lowest_runs"]] == [2, 1, 0] and out["lowest_runs"][0]["lost"] is True


def test_a_certificates_draws_are_refused(monkeypatch):
    monkeypatch.chdir(REPO)  # the config's ledger path is the repository's
    config = load_config_file(REPO / "config" / "config.yaml")
    certificate_draws(config, "validation_3")  # validation draws pass
    with pytest.raises(ValueError, match="certificate native_150's"):
        certificate_draws(config, config["campaigns"]["cert_native_150"]["draw_set"])
    with pytest.raises(ValueError, match=r"registered for a certificate in ledger row 1 \(host@31dc70c\)"):
        certificate_draws(config, "cert_host")


def test_the_tool_flies_the_smoke_network_natively(smoke_run, tmp_path):
    out = tmp_path / "val.json"
    result = main(["--config", str(smoke_run / "config" / "smoke.yaml"), "--gen",
                   str(smoke_run / "results" / "firmware" / "nn_eta_d2" / "gen"), "--firmware-src",
                   str(smoke_run / "firmware"), "--psat", str(smoke_run / "results" / "verification" / "psat.json"),
                   "--draw-set", "validation_3", "--runs", "3", "--out", str(out),
                   "--runs-out", str(tmp_path / "r.pq")])
    assert json.loads(out.read_text())["runs"] == 3 == result["runs"]
    rows = pd.read_parquet(tmp_path / "r.pq")
    assert rows["run"].tolist() == [0, 1, 2] and {"min_height_m", "lost_figure_eight", "phi0", "psi0"} <= set(rows)
    with pytest.raises(SystemExit):
        main(["--config", "x", "--gen", "y", "--draw-set", "v", "--runs", "3", "--out", str(out)])  # no backoff
