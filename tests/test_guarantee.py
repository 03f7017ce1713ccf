"""Tests of towkite.verify.guarantee: Clopper–Pearson bound, runs needed, guarantee.json."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from towkite.artifacts import write_parquet_atomic
from towkite.verify.guarantee import build_guarantee, clopper_pearson_lower, guarantee_from_files, runs_needed

T_E = 0.05


@pytest.mark.parametrize("k, n", [(5, 10), (59, 60), (990, 1000), (1, 3), (999, 1000), (50, 100)])
def test_cp_matches_beta_quantile(k, n):
    assert clopper_pearson_lower(k, n, 0.95) == pytest.approx(stats.beta.ppf(0.05, k, n - k + 1), rel=1e-12)


@pytest.mark.parametrize("n", [1, 60, 1000])
def test_cp_all_satisfied_closed_form(n):
    lo = clopper_pearson_lower(n, n, 0.95)
    assert lo == pytest.approx(0.05 ** (1 / n), rel=1e-12)
    assert lo == pytest.approx(stats.beta.ppf(0.05, n, 1), rel=1e-10)


def test_cp_known_values_and_edges():
    assert clopper_pearson_lower(60, 60, 0.95) == pytest.approx(0.95130, abs=1e-5)  # 60 clean runs: only 95.1 %
    assert clopper_pearson_lower(1000, 1000, 0.95) == pytest.approx(0.997009, abs=1e-6)
    assert clopper_pearson_lower(0, 10, 0.95) == 0.0
    assert clopper_pearson_lower(9, 10, 0.99) < clopper_pearson_lower(9, 10, 0.95)
    for k, n in ((11, 10), (-1, 5), (0, 0)):
        with pytest.raises(ValueError, match="0 <= k <= n"):
            clopper_pearson_lower(k, n, 0.95)
    with pytest.raises(ValueError, match="confidence"):
        clopper_pearson_lower(5, 10, 1.0)


def test_runs_needed():
    assert runs_needed(0.01, 0.05) == 299
    assert runs_needed(0.05, 0.05) == 59
    assert runs_needed(0.5, 0.25) == 2  # exact: 0.5**2 = 0.25, must not round up to 3
    for eps, delta in ((0.01, 0.05), (0.001, 0.05), (0.01, 0.01)):
        n = runs_needed(eps, delta)
        assert (1 - eps) ** n <= delta < (1 - eps) ** (n - 1)
        assert clopper_pearson_lower(n, n, 1 - delta) >= 1 - eps
    with pytest.raises(ValueError, match="epsilon"):
        runs_needed(0.0, 0.05)


STEPS = int(round(4.0 / T_E))  # steps per run of _campaign's default duration


def _campaign(n_runs, violating, duration=4.0, eta=5.0, late=False):
    t = np.arange(int(round(duration / T_E))) * T_E
    rows = []
    for r in range(n_runs):
        h = np.full(t.size, 110.0)
        if r in violating:
            h[-1 if late else 5] = 99.0  # the last row counts: γ_h is over the whole run
        rows.append(pd.DataFrame({"run": r, "t": t, "height_m": h, "eta": eta, "controller": "nn",
                                  "t_c": 0.15, "noise_std": 0.01}))
    return pd.concat(rows, ignore_index=True)


#: The bound's settings every call states (no hidden defaults).
CP = {"h_min": 100.0, "confidence": 0.95, "pairs": [{"epsilon": 0.01, "delta": 0.05}]}


def test_build_guarantee_whole_run():
    rep = build_guarantee({"a": _campaign(60, set()), "b": _campaign(20, {3}, late=True)}, h_min=100.0, confidence=0.95,
                          pairs=[{"epsilon": 0.01, "delta": 0.05}], t_e=T_E,
                          expected_steps={"a": STEPS, "b": STEPS})
    a, b = rep["campaigns"]["a"], rep["campaigns"]["b"]
    assert (a["runs"], a["satisfied"], a["confidence"]) == (60, 60, 0.95)
    assert a["p_sat_lower"] == pytest.approx(0.05 ** (1 / 60))
    assert (b["runs"], b["satisfied"], b["violated"]) == (20, 19, 1)
    assert b["p_sat_lower"] == pytest.approx(stats.beta.ppf(0.05, 19, 2))
    assert a["controller"] == "nn" and a["eta"] == 5.0 and a["duration_s"] == pytest.approx(4.0)
    assert rep["runs_needed"] == [{"epsilon": 0.01, "delta": 0.05, "confidence": 0.95, "runs": 299}]
    with pytest.raises(ValueError, match="config says runs = 61"):
        build_guarantee({"a": _campaign(60, set())}, **CP, expected_runs={"a": 61}, expected_steps={"a": STEPS})


def test_truncated_run_is_an_error_naming_campaign_and_run():
    """A run cut short (its violating tail lost) must not count as a whole satisfied run."""
    df = _campaign(10, set())
    df = df[~((df["run"] == 7) & (df["t"] > 2.0))]  # run 7 stops at t = 2 s of 4 s
    with pytest.raises(ValueError, match=r"campaign 'g'.*run 7: 41 rows.*80 steps.*truncated"):
        build_guarantee({"g": df}, **CP, t_e=T_E, expected_steps={"g": STEPS})
    # the run length is never inferred from the rows: every campaign needs its configured steps
    with pytest.raises(ValueError, match=r"\['g'\].*duration / t_e"):
        build_guarantee({"g": _campaign(10, set())}, **CP, t_e=T_E)
    with pytest.raises(ValueError, match=r"campaign 'g', run 0.*80 steps"):
        build_guarantee({"g": _campaign(10, set(), duration=5.0)}, **CP, t_e=T_E, expected_steps={"g": STEPS})


def test_guarantee_from_files(tmp_path):
    p = tmp_path / "c.parquet"
    write_parquet_atomic(_campaign(30, {0, 1}), p)
    out = tmp_path / "v" / "guarantee.json"
    guarantee_from_files({"c": p}, out, **CP, t_e=T_E, expected_steps={"c": STEPS})
    rep = json.loads(out.read_text())
    c = rep["campaigns"]["c"]
    assert {"runs", "satisfied", "confidence", "p_sat_lower"} <= set(c)
    assert c["satisfied"] == 28 and math.isclose(c["p_sat_lower"], stats.beta.ppf(0.05, 28, 3))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        guarantee_from_files({"x": tmp_path / "missing.parquet"}, out, **CP, expected_steps={"x": STEPS})
    assert not [q for q in out.parent.iterdir() if q.name.startswith(".")]  # no temp files left
