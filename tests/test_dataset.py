"""Training pairs from campaign rows: feature sets, ψ̂ wrapping, failed-solve exclusion, split by run."""

import numpy as np
import pandas as pd
import pytest

from towkite.policy.dataset import build_pairs, feature_matrix, split_by_run
from towkite.policy.network import feature_set_name


def campaign_frame(n_runs: int = 6, steps: int = 30, t_c_steps: int = 3, seed: int = 0) -> pd.DataFrame:
    """A small campaign table (docs/design.md): controller every ``t_c_steps`` rows, ψ̂ partly outside [-π, π)."""
    rng = np.random.default_rng(seed)
    n = n_runs * steps
    k = np.tile(np.arange(steps), n_runs)
    return pd.DataFrame({
        "campaign": "syn", "run": np.repeat(np.arange(n_runs), steps), "t": 0.05 * k,
        "theta_hat": rng.uniform(0.3, 1.2, n), "phi_hat": rng.uniform(-1, 1, n),
        "psi_hat": rng.uniform(-2 * np.pi, 2 * np.pi, n), "u_prev": rng.uniform(-10, 10, n),
        "u": rng.uniform(-10, 10, n), "ctrl": k % t_c_steps == 0, "status": "ok",
    })


def test_pairs_take_ctrl_rows_and_wrap_psi():
    df = campaign_frame()
    pairs = build_pairs(df, "x3")
    ctrl = df[df["ctrl"]]
    assert pairs.x.shape == (len(ctrl), 3)
    np.testing.assert_array_equal(pairs.u, ctrl["u"].to_numpy())
    np.testing.assert_array_equal(pairs.x[:, :2], ctrl[["theta_hat", "phi_hat"]].to_numpy())
    psi = pairs.x[:, 2]
    assert psi.min() >= -np.pi and psi.max() < np.pi
    np.testing.assert_allclose(np.sin(psi), np.sin(ctrl["psi_hat"]), atol=1e-12)
    np.testing.assert_allclose(np.cos(psi), np.cos(ctrl["psi_hat"]), atol=1e-12)
    assert pairs.n_excluded_failed == 0


def test_x3u_appends_u_prev():
    df = campaign_frame()
    pairs = build_pairs(df, "x3u")
    assert pairs.columns == ("theta_hat", "phi_hat", "psi_hat", "u_prev")
    np.testing.assert_array_equal(pairs.x[:, 3], df.loc[df["ctrl"], "u_prev"].to_numpy())
    assert feature_set_name(list(pairs.columns)) == "x3u"


def test_failed_rows_are_excluded_and_counted():
    df = campaign_frame()
    ctrl_idx = df.index[df["ctrl"]]
    df.loc[ctrl_idx[:4], "status"] = "max_iter|fallback:plan"
    df.loc[ctrl_idx[4:6], "status"] = "acceptable"          # kept
    df.loc[df.index[~df["ctrl"]][:5], "status"] = "junk"     # not a controller row: irrelevant
    pairs = build_pairs(df, "x3")
    assert pairs.n_excluded_failed == 4
    assert len(pairs.u) == len(ctrl_idx) - 4
    np.testing.assert_array_equal(pairs.u, df.loc[ctrl_idx[4:], "u"].to_numpy())


def test_split_by_run_shares_no_run_and_is_seeded():
    pairs = build_pairs(campaign_frame(n_runs=10), "x3")
    train, val = split_by_run(pairs.group, 0.3, seed=3)
    assert not (train & val).any() and (train | val).all()
    assert set(pairs.group[train]).isdisjoint(pairs.group[val])
    assert 1 <= len(set(pairs.group[val])) <= 9
    again, _ = split_by_run(pairs.group, 0.3, seed=3)
    np.testing.assert_array_equal(train, again)
    other, _ = split_by_run(pairs.group, 0.3, seed=4)
    assert not np.array_equal(train, other)


def test_a_run_keeps_its_side_in_a_larger_pool():
    """Data aggregation pools a network's runs with new ones: no run may change sides, or the fine-tuned network
    would be validated on runs its starting point trained on."""
    base = np.array([f"train_eta/{r}" for r in range(100)])
    pooled = np.r_[base, [f"dagger_1/{r}" for r in range(50)]]
    _, val_base = split_by_run(base, 0.2, seed=1)
    _, val_pooled = split_by_run(pooled, 0.2, seed=1)
    np.testing.assert_array_equal(val_pooled[:100], val_base)
    assert 10 <= val_base.sum() <= 30 and 20 <= val_pooled.sum() <= 45  # Binomial(100 / 150, 0.2), ±2.5 sd
    # every side holds at least one run, even where the draw would leave one empty
    train, val = split_by_run(np.array(["a", "b"]), 0.01, seed=0)
    assert train.any() and val.any()


@pytest.mark.parametrize("fraction", [0.0, 1.0, -0.1])
def test_split_rejects_bad_fraction(fraction):
    with pytest.raises(ValueError, match="val_fraction"):
        split_by_run(np.array(["a", "b"]), fraction, 0)


def test_unknown_features_and_missing_columns():
    df = campaign_frame()
    with pytest.raises(ValueError, match="x5"):
        build_pairs(df, "x5")
    with pytest.raises(ValueError, match="u_prev"):
        feature_matrix(df.drop(columns="u_prev"), "x3u")


def test_training_settings_merge_model_overrides():
    from towkite.policy.dataset import training_campaigns, training_settings

    config = {"campaigns": {"train_eta0": {}, "dagger_1": {}}, "train": {"layers": 6, "features": "x3u", "lr": 1e-3},
              "models": {"m3": {"campaign": "train_eta0", "features": "x3", "lr": 5e-3},
                         "d1": {"campaign": ["train_eta0", "dagger_1"]}}}
    assert training_settings(config, "m3") == {"layers": 6, "features": "x3", "lr": 5e-3}
    assert training_campaigns(config, "m3") == ["train_eta0"]
    assert training_campaigns(config, "d1") == ["train_eta0", "dagger_1"]
    with pytest.raises(ValueError, match="'nope' is not in config\\['models'\\]"):
        training_settings(config, "nope")
    config["models"]["bad"] = {"campaign": ["train_eta0", "missing"]}
    with pytest.raises(ValueError, match="'missing'"):
        training_campaigns(config, "bad")


@pytest.mark.parametrize("name", ["config.yaml", "smoke.yaml"])
def test_shipped_configs_give_valid_training_settings(name):
    from pathlib import Path

    import yaml

    from towkite.policy.dataset import training_campaigns, training_settings
    from towkite.policy.training import TrainConfig

    config = yaml.safe_load((Path(__file__).parents[1] / "config" / name).read_text())
    assert config["models"], "no models configured"
    for model in config["models"]:
        training_campaigns(config, model)
        TrainConfig.from_mapping({**training_settings(config, model), "u_max": config["kite"]["u_max"]})
