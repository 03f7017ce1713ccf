"""Per-run random draws from (seed, draw set, run index) only, never from the sharding."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from conftest import REPO
from towkite.model import KiteModel
from towkite.sim.draws import DrawBoxes, draw_run, draw_set_key

CONFIGS = {name: yaml.safe_load((REPO / "config" / f"{name}.yaml").read_text()) for name in ("config", "smoke")}
BOXES = DrawBoxes.from_config(CONFIGS["config"]["draws"])
SEED = CONFIGS["config"]["seed"]


def _as_tuple(d):
    return (d.run, d.seed, d.E0, d.wind, tuple(d.x0), tuple(d.ekf_x0_noise), d.eta_unit)


def test_same_seed_set_run_gives_identical_draws():
    a, b = draw_run(SEED, "test", 17, BOXES), draw_run(SEED, "test", 17, BOXES)
    assert _as_tuple(a) == _as_tuple(b)
    np.testing.assert_array_equal(a.measurement_noise(300), b.measurement_noise(300))


def test_draws_do_not_depend_on_call_order():
    """Run 5 drawn alone equals run 5 drawn after runs 0–4 (no shared generator state)."""
    alone = draw_run(SEED, "test", 5, BOXES)
    for run in range(5):
        draw_run(SEED, "test", run, BOXES).measurement_noise(50)
    again = draw_run(SEED, "test", 5, BOXES)
    assert _as_tuple(alone) == _as_tuple(again)
    # calling measurement_noise twice does not advance a hidden stream
    np.testing.assert_array_equal(alone.measurement_noise(10), alone.measurement_noise(10))


def test_different_runs_sets_and_seeds_differ():
    ref = draw_run(SEED, "test", 0, BOXES)
    others = [draw_run(SEED, "test", 1, BOXES), draw_run(SEED, "train_eta0", 0, BOXES),
              draw_run(SEED + 1, "test", 0, BOXES)]
    for other in others:
        assert other.E0 != ref.E0
        assert other.wind != ref.wind
        assert not np.array_equal(other.x0, ref.x0)
        assert not np.array_equal(other.ekf_x0_noise, ref.ekf_x0_noise)
        assert other.seed != ref.seed
        assert not np.array_equal(other.measurement_noise(20), ref.measurement_noise(20))
    seeds = {draw_run(SEED, "test", r, BOXES).seed for r in range(200)}
    assert len(seeds) == 200


def test_draw_set_key_is_stable():
    # crc32 of the UTF-8 name: fixed across processes and Python versions (hash() is not).
    assert draw_set_key("test") == 0xD87F7E0C
    assert draw_set_key("test") != draw_set_key("train_eta0")


def test_noise_prefix_property():
    d = draw_run(SEED, "test", 3, BOXES)
    short, long_ = d.measurement_noise(60), d.measurement_noise(1400)
    assert short.shape == (60, 2) and long_.shape == (1400, 2)
    np.testing.assert_array_equal(short, long_[:60])


def test_noise_is_standard_normal():
    """Unscaled N(0, 1): over 20 runs × 1400 steps × 2 (56 000 values) mean within ±0.02 (≈ 4.7 standard
    errors) and std within ±0.02 (≈ 6.7 standard errors)."""
    noise = np.concatenate([draw_run(SEED, "test", r, BOXES).measurement_noise(1400).ravel() for r in range(20)])
    assert abs(noise.mean()) < 0.02
    assert abs(noise.std() - 1.0) < 0.02


@pytest.mark.parametrize("cfg_name", ["config", "smoke"])
def test_draws_inside_boxes_and_initial_state_above_h_min(cfg_name):
    cfg = CONFIGS[cfg_name]
    boxes = DrawBoxes.from_config(cfg["draws"])
    model = KiteModel()
    h_min = cfg["kite"]["h_min"]
    for draw_set in ("test", "train_eta0", "eta_sweep"):
        for run in range(300):
            d = draw_run(cfg["seed"], draw_set, run, boxes)
            for key, value in (("E0", d.E0), ("v_m", d.wind.v_m), ("v_A", d.wind.v_A), ("v_f", d.wind.v_f),
                               ("v_off", d.wind.v_off), ("theta0", d.x0[0]), ("phi0", d.x0[1]), ("psi0", d.x0[2])):
                lo, hi = getattr(boxes, key)
                assert lo <= value <= hi, f"{cfg_name}: run {run} {key} = {value} outside [{lo}, {hi}]"
            assert float(model.height(d.x0)) > h_min, f"{cfg_name}: run {run} starts below h_min"
            assert 0.0 <= d.eta_unit < 1.0


@pytest.mark.parametrize("cfg_name", ["config", "smoke"])
def test_configured_boxes_inside_table_1_and_the_constraints(cfg_name):
    """The boxes themselves: Table I's intervals, the state box inside the NMPC bounds, ψ away from ±π,
    and even the box's lowest corner (θ low, |φ| high) above h_min."""
    cfg = CONFIGS[cfg_name]
    b = DrawBoxes.from_config(cfg["draws"])
    table1 = {"E0": (4, 6), "v_m": (8, 12), "v_A": (0, 1), "v_f": (0.05, 0.15), "v_off": (0, 2 * np.pi)}
    for key, (lo, hi) in table1.items():
        got = getattr(b, key)
        assert lo - 1e-12 <= got[0] <= got[1] <= hi + 1e-12, f"draws.{key} = {got} outside Table I [{lo}, {hi}]"
    assert 0 < b.theta0[0] <= b.theta0[1] < np.pi / 2
    assert -np.pi / 2 < b.phi0[0] <= b.phi0[1] < np.pi / 2
    assert -np.pi + 0.5 < b.psi0[0] <= b.psi0[1] < np.pi - 0.5
    worst_phi = max(abs(b.phi0[0]), abs(b.phi0[1]))
    lowest = float(KiteModel().height([b.theta0[0], worst_phi, 0.0]))
    assert lowest > cfg["kite"]["h_min"]


def test_boxes_reject_reversed_interval_naming_the_key():
    cfg = dict(CONFIGS["smoke"]["draws"], v_A=[1.0, 0.0])
    with pytest.raises(ValueError, match="draws.v_A"):
        DrawBoxes.from_config(cfg)


def test_negative_run_index_raises():
    with pytest.raises(ValueError, match="run index"):
        draw_run(SEED, "test", -1, BOXES)
