"""Paired closed loops and replayed objectives of NMPC solver variants (towkite.tools.nmpc_quality)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from towkite.nmpc.settings import NMPCSettings
from towkite.tools.nmpc_quality import (
    DEFAULT,
    IPOPT,
    main,
    option_differences,
    paired_interval,
    parse_variants,
    solver_options,
    variant_settings,
)

SMOKE_PATH = Path(__file__).resolve().parents[1] / "config" / "smoke.yaml"
SMOKE = yaml.safe_load(SMOKE_PATH.read_text())
VARIANT = "mu_init=0.03,bound_push=1e-2"  # the default is IPOPT's 0.1: the variant is the earlier 3e-2


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("quality") / "quality.json"
    main(["--config", str(SMOKE_PATH), "--runs", "1", "--duration", "3", "--every", "4", "--variant", VARIANT,
          "--out", str(out)])
    return json.loads(out.read_text())


def test_the_json_has_every_variant_run_summary_and_replay(result):
    names = [DEFAULT, IPOPT, VARIANT]
    assert result["complete"] is True
    assert list(result["variants"]) == names
    assert list(result["runs"]) == names and list(result["summary"]) == names and list(result["objectives"]) == names
    assert result["loop"]["draw_set"] == SMOKE["campaigns"]["test_rnmpc_eta0"]["draw_set"]
    assert result["loop"]["runs"] == [0] and result["loop"]["eta_m"] == 0.0
    assert set(result["machine"]) >= {"cpu", "logical_cpus", "python"}
    for name in names:
        (row,) = result["runs"][name]
        assert row["run"] == 0 and row["calls"] == 20  # 3 s at t_c = 0.15 s
        assert row["solves"] == row["calls"] + row["cold_retries"]
        assert row["thrust_avg_kN"] > 0 and row["violation_max_m"] >= row["violation_avg_m"] >= 0
        assert row["iterations_mean"] > 0 and row["cpu_ms_per_solve"] > 0
        assert result["objectives"][name]["problems"] == 5  # solves 0, 4, ..., 16 of the default
    assert "paired" not in result["summary"][DEFAULT]
    paired = result["summary"][IPOPT]["paired"]["thrust_diff_pct"]
    assert paired["n"] == 1 and paired["low"] is None  # one run: no interval
    assert result["variants"][VARIANT]["settings"]["solver"]["tree_ip"]["mu_init"] == 0.03


def test_paired_runs_share_their_draws(result):
    first = {name: (rows[0]["first_measurement"], rows[0]["first_estimate"]) for name, rows in result["runs"].items()}
    assert len({json.dumps(v) for v in first.values()}) == 1


def test_the_default_replays_its_own_recording_exactly(result):
    own = result["objectives"][DEFAULT]
    assert own["compared"] == own["problems"] and own["diff_min"] == own["diff_max"] == 0.0
    assert own["abs_du0_max"] == 0.0


def test_ipopt_differs_from_the_default_in_the_solver_options_only_as_listed(result):
    diff = result["variants"][IPOPT]["differs_from_default"]
    assert diff["solver"] == ["tree_ip", "ipopt"]
    tree, ipopt = SMOKE["nmpc_solver"]["tree_ip"], SMOKE["nmpc_solver"]["ipopt"]
    assert diff["tol"] == [tree["tol"], ipopt["tol"]]
    # IPOPT's μ₀ is 0.1: a difference only where the config's is another
    assert diff.get("mu_init") == (None if tree["mu_init"] == 0.1 else [tree["mu_init"], 0.1])
    assert diff["bound_push"][1] == 0.01
    assert diff["nlp_scaling_method"] == ["none", "gradient-based"]
    assert "max_iter" not in diff  # both run to the same max_iter
    assert result["variants"][IPOPT]["ipopt_defaults_replaced"]["max_iter"] == {"ipopt_default": 3000,
                                                                                  "used": ipopt["max_iter"]}


def test_paired_interval_is_the_student_t_interval():
    # d = 1, 2, 3, 4: mean 2.5, s = sqrt(5/3), t_{0.975, 3} = 3.182446305284263 (tables)
    out = paired_interval([1.0, 2.0, 3.0, 4.0])
    half = 3.182446305284263 * np.sqrt(5.0 / 3.0) / 2.0
    assert out["mean"] == 2.5 and out["n"] == 4
    assert out["sd"] == pytest.approx(np.sqrt(5.0 / 3.0), rel=1e-12)
    assert out["half_width"] == pytest.approx(half, rel=1e-9)
    assert (out["low"], out["high"]) == (pytest.approx(2.5 - half, rel=1e-9), pytest.approx(2.5 + half, rel=1e-9))
    assert paired_interval([3.0])["half_width"] is None
    with pytest.raises(ValueError, match="at least one"):
        paired_interval([])


def test_variants_parse_and_their_option_differences_are_named():
    base = NMPCSettings.from_config(SMOKE)
    both = parse_variants(VARIANT, base)
    tree, old = both.solver.tree_ip, base.solver.tree_ip
    assert (tree.mu_init, tree.bound_push, both.solver.name) == (0.03, 1e-2, "tree_ip")
    assert option_differences(solver_options(both), solver_options(base)) == {
        "mu_init": [old.mu_init, 0.03], "bound_push": [old.bound_push, 0.01], "bound_frac": [old.bound_push, 0.01]}
    with pytest.raises(ValueError, match="'nope' is not an option of nmpc_solver.tree_ip"):
        parse_variants("mu_init=0.1,nope=1", base)
    with pytest.raises(ValueError, match="given twice"):
        variant_settings(base, ["mu_init=0.1", "mu_init=0.1"])
    assert variant_settings(base, [])[IPOPT].solver.name == "ipopt"
