"""A config is checked whole before any work: the closed schema, strict types, finite numbers, every reference.

Each case below passed silently before these checks (or merged the paper config into a user's), and must now
fail naming the key and the fix.
"""

from __future__ import annotations

import copy
import math

import pytest
import yaml

from conftest import REPO
from towkite.configuration import ConfigError, check_references, validate_config

SCHEMA = REPO / "workflow" / "schemas" / "config.schema.yaml"
SMOKE = yaml.safe_load((REPO / "config" / "smoke.yaml").read_text())
PAPER = yaml.safe_load((REPO / "config" / "config.yaml").read_text())


def smoke(**edits):
    """A deep copy of the smoke config with ``edits`` applied: ``{"nmpc.horizon": 20.0}``; None deletes."""
    cfg = copy.deepcopy(SMOKE)
    for path, value in edits.items():
        *head, last = path.split(".")
        node = cfg
        for part in head:
            node = node[part]
        if value is None:
            del node[last]
        else:
            node[last] = value
    return cfg


def refused(cfg) -> str:
    with pytest.raises(ConfigError) as err:
        validate_config(cfg, SCHEMA)
        check_references(cfg)
    return str(err.value)


def test_both_shipped_configs_pass():
    for cfg in (SMOKE, PAPER):
        validate_config(cfg, SCHEMA)
        check_references(cfg)


@pytest.mark.parametrize("key", ["nmpc.horizon", "campaigns.train_eta0.runs", "firmware.timeout_s",
                                 "report.speed_campaign", "verification.window_s", "train.lr", "models",
                                 "failure_budget.lost_run_window_s"])
def test_a_missing_key_is_named(key):
    msg = refused(smoke(**{key: None}))
    assert f"{key} is missing" in msg and "copy it from config/config.yaml" in msg


@pytest.mark.parametrize("key, value, limit", [("failure_budget.lost_run_window_s", -1.0, "less than the minimum of 0"),
                                               ("failure_budget.max_rate", 1.5, "greater than the maximum of 1")])
def test_a_failure_budget_out_of_range_is_named(key, value, limit):
    msg = refused(smoke(**{key: value}))
    assert f"{key} = {value}" in msg and limit in msg


def test_a_fraction_where_an_integer_belongs_is_not_rounded_in_the_message():
    assert "seed = 2.5 must be a whole number" in refused(smoke(seed=2.5))


@pytest.mark.parametrize("key, value", [("campaigns.train_eta0.shards", 2.0), ("campaigns.test_rnmpc_eta0.runs", 3.0),
                                        ("nmpc.horizon", 20.0), ("seed", 7.0), ("train.batch_size", True)])
def test_integers_are_integers(key, value):
    msg = refused(smoke(**{key: value}))
    assert key in msg and ("must be an integer" in msg or "is not of type 'integer'" in msg)


@pytest.mark.parametrize("key, value", [("nmpc.w_F", math.nan), ("kite.h_min", math.nan), ("kite.area", math.inf),
                                        ("sim.t_e", -math.inf), ("nmpc_solver.tree_ip.tol", math.nan),
                                        ("campaigns.eta_sweep.noise_std", math.nan)])
def test_non_finite_numbers_are_refused(key, value):
    msg = refused(smoke(**{key: value}))
    assert key in msg and "must be finite" in msg


def test_a_nan_inside_a_list_is_named():
    cfg = smoke()
    cfg["ekf"]["Q"][1] = math.nan
    assert "ekf.Q[1] = nan: numbers must be finite" in refused(cfg)


@pytest.mark.parametrize("section, key", [("firmware", "timeout"), ("report", "figure_campaign"),
                                          ("models.nn_eta0", "lr0"), ("verification", "window"),
                                          ("campaigns.train_eta0", "shard")])
def test_an_unknown_key_is_named(section, key):
    cfg = smoke(**{f"{section}.{key}": 5})
    msg = refused(cfg)
    assert f"'{key}' was unexpected" in msg and "remove or rename the key" in msg


@pytest.mark.parametrize("key, value, named", [
    ("verification.guarantee_campaigns", ["nn_eta_tc150", "test_rnmpc_etaa"],
     "verification.guarantee_campaigns[1] = 'test_rnmpc_etaa'"),
    ("verification.certified", {"dip_campaigns": ["train_eta0", "eta_swep"], "margin_m": 2.0, "tail_quantile": 0.8},
     "verification.certified.dip_campaigns[1] = 'eta_swep'"),
    ("verification.certificates", {"host": {"campaign": "cert_hots", "target": 0.99}},
     "verification.certificates.host.campaign = 'cert_hots'"),
    ("models.nn_eta_d1", {"campaign": ["train_eta", "dager_1"]}, "models.nn_eta_d1.campaign[1] = 'dager_1'"),
    ("verification.sweep_campaign", "eta_swep", "verification.sweep_campaign = 'eta_swep'"),
    ("report.figure_campaigns", {"rnmpc": "test_rnmpc_eta", "nn": "nn_eta_tc15"},
     "report.figure_campaigns.nn = 'nn_eta_tc15'"),
    ("report.speed_campaign", "test_rnmpc", "report.speed_campaign = 'test_rnmpc'"),
    ("report.feature_comparison", {"x3": "nn_eta0_tc150", "x3u": "nn_eta0_x3u_tc15"},
     "report.feature_comparison.x3u = 'nn_eta0_x3u_tc15'"),
    ("report.noise", {"base": "nn_eta_tc150", "low": "nn_eta_tc150_noise01", "high": "nn_eta_tc150_noise030"},
     "report.noise.low = 'nn_eta_tc150_noise01'"),
    ("firmware.agreement", {"campaign": "nn_eta_tc15", "runs": [0]}, "firmware.agreement.campaign = 'nn_eta_tc15'"),
    ("firmware.primary_model", "nn_et", "firmware.primary_model = 'nn_et' is not listed in firmware.models"),
    ("models.nn_eta0", {"campaign": "train_et0", "features": "x3"}, "models.nn_eta0.campaign = 'train_et0'"),
    ("campaigns.nn_eta0_tc150.model", "nn_eta00", "campaigns.nn_eta0_tc150.model = 'nn_eta00'"),
])
def test_a_dangling_reference_is_named(key, value, named):
    cfg = smoke(**{key: value})
    validate_config(cfg, SCHEMA)
    with pytest.raises(ConfigError, match="refers to names it does not define") as err:
        check_references(cfg)
    assert named in str(err.value) and "fix the name or define it" in str(err.value)


def test_only_a_host_network_campaign_is_labelled():
    from towkite.campaign import CampaignSpec

    for name in ("train_eta0", "hil_nn_eta_tc150"):
        spec = {**SMOKE["campaigns"][name], "label": "rnmpc"}
        with pytest.raises(ValueError, match="only a host network campaign"):
            CampaignSpec.from_config(name, spec)
    assert CampaignSpec.from_config("dagger_1", SMOKE["campaigns"]["dagger_1"]).label == "rnmpc"


def test_a_model_only_on_network_campaigns():
    assert "campaigns.nn_eta0_tc150.model is missing" in refused(smoke(**{"campaigns.nn_eta0_tc150.model": None}))
    assert "only a network campaign" in refused(smoke(**{"campaigns.train_eta0.model": "nn_eta0"}))


# ------------------------------------------------------------------------------------- at DAG build
@pytest.mark.slow
def test_a_user_config_is_the_whole_config(workflow_copy, run_snakemake):
    """A --configfile is never merged over the paper config: a left-out key fails the dry run naming it."""
    wf = workflow_copy("whole_config")
    cfg = smoke(**{"nmpc.horizon": None})
    (wf / "config" / "mine.yaml").write_text(yaml.safe_dump(cfg))
    proc = run_snakemake(wf, "-n", "--configfile", "config/mine.yaml", check=False)
    assert proc.returncode != 0 and "nmpc.horizon is missing" in proc.stdout, proc.stdout[-3000:]

    # campaigns: {} no longer plans the paper's 203 jobs
    (wf / "config" / "empty.yaml").write_text(yaml.safe_dump(smoke(campaigns={})))
    proc = run_snakemake(wf, "-n", "--configfile", "config/empty.yaml", check=False)
    assert proc.returncode != 0 and "campaigns = {}: {} should be non-empty" in proc.stdout, proc.stdout[-3000:]

    # the smoke config plans exactly its own campaigns; --config overrides still apply on top, and are checked
    proc = run_snakemake(wf, "-n", "--configfile", "config/smoke.yaml")
    shards = sum(c["shards"] for c in SMOKE["campaigns"].values())
    assert any(line.split()[:2] == ["simulate", str(shards)] for line in proc.stdout.splitlines()), proc.stdout[-3000:]
    proc = run_snakemake(wf, "-n", "--configfile", "config/smoke.yaml", "--config", "seed=1.5", check=False)
    assert proc.returncode != 0 and "seed = 1.5 must be a whole number" in proc.stdout, proc.stdout[-3000:]

    # a certificate on draws the training used is refused before any job runs
    spent = smoke(**{"campaigns.cert_hil.draw_set": "train_eta"})
    (wf / "config" / "spent.yaml").write_text(yaml.safe_dump(spent))
    proc = run_snakemake(wf, "-n", "--configfile", "config/spent.yaml", check=False)
    assert proc.returncode != 0, proc.stdout[-3000:]
    assert "certificate hil: draw set 'train_eta' is used by campaign train_eta (role train)" in proc.stdout
