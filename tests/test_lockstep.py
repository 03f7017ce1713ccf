"""Runs in lockstep (plant bank, EKF bank, network bank) against one run at a time: the same numbers to the bit."""

from __future__ import annotations

import copy

import numpy as np
import pandas as pd
import pytest
import yaml

import towkite.campaign as campaign_mod
import towkite.sim.lockstep as lockstep_mod
from conftest import REPO
from towkite.model import KiteModel
from towkite.policy.controller import NetworkController
from towkite.policy.network import random_weights
from towkite.sim.closed_loop import HostFeedback, LoopTiming, initial_estimate, simulate_run
from towkite.sim.draws import DrawBoxes, draw_run
from towkite.sim.ekf import KiteEKF, KiteEKFBank
from towkite.sim.lockstep import simulate_runs_lockstep
from towkite.sim.plant import KitePlant, KitePlantBank

SMOKE = yaml.safe_load((REPO / "config" / "smoke.yaml").read_text())
EKF_CFG = SMOKE["ekf"]
T_E = SMOKE["sim"]["t_e"]
SUBSTEPS = SMOKE["sim"]["plant_substeps"]
BOXES = DrawBoxes.from_config(SMOKE["draws"])


@pytest.fixture(scope="module")
def model():
    return KiteModel()


def _draws(n, draw_set="test"):
    return [draw_run(SMOKE["seed"], draw_set, r, BOXES) for r in range(n)]


def _x0_hats(draws):
    return np.stack([initial_estimate(d, EKF_CFG["P0"], EKF_CFG["E0_init"], EKF_CFG["v0_init"]) for d in draws])


def _bits(a) -> bytes:
    return np.ascontiguousarray(a, dtype=float).tobytes()


def test_plant_bank_steps_each_run_as_its_own_plant(model):
    draws = _draws(5)
    bank = KitePlantBank(model, T_E, SUBSTEPS, [d.E0 for d in draws], [d.wind for d in draws])
    plants = [KitePlant(model, T_E, SUBSTEPS, d.E0, d.wind) for d in draws]
    rng = np.random.default_rng(1)
    x = np.stack([d.x0 for d in draws])
    for k in range(40):
        u = rng.uniform(-5, 5, len(draws))
        x_bank = bank.step(x, u, k)
        x_single = np.stack([p.step(x[r], u[r], k) for r, p in enumerate(plants)])
        assert _bits(x_bank) == _bits(x_single)
        x = x_bank


def test_ekf_bank_estimates_each_run_as_its_own_filter(model):
    draws = _draws(6)
    x0 = _x0_hats(draws)
    bank = KiteEKFBank(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], x0)
    single = [KiteEKF(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], x) for x in x0]
    rng = np.random.default_rng(2)
    for k in range(60):
        if k:
            u = rng.uniform(-5, 5, len(draws))
            bank.predict(u)
            for r, f in enumerate(single):
                f.predict(u[r])
        y = bank.x[:, :2] + rng.normal(0, 0.02, (len(draws), 2))
        bank.update(y)
        for r, f in enumerate(single):
            f.update(y[r])
        assert _bits(bank.x) == _bits(np.stack([f.x for f in single]))
        assert _bits(bank.P) == _bits(np.stack([f.P for f in single]))


@pytest.mark.parametrize("features", ["x3", "x3u"])
def test_network_bank_gives_each_runs_input_to_the_bit(features):
    net = NetworkController(random_weights(seed=5, with_u_prev=features == "x3u"))
    rng = np.random.default_rng(3)
    x_hat = np.column_stack([rng.uniform(0.2, 1.4, 200), rng.uniform(-1, 1, 200), rng.uniform(-9, 9, 200),
                             rng.uniform(3, 7, 200), rng.uniform(6, 14, 200)])
    u_prev = rng.uniform(-10, 10, 200)
    u_bank = net.control_bank(x_hat, u_prev)
    u_single = np.array([net.control(x_hat[r], u_prev[r]).u for r in range(200)])
    assert _bits(u_bank) == _bits(u_single)
    assert np.unique(u_bank).size > 150  # the inputs really differ


def _per_run(model, net, draws, timing, noise_std):
    return [simulate_run(model, d, HostFeedback(KiteEKF(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], x0),
                                                net), timing, noise_std, SUBSTEPS,
                         {"campaign": "unit", "eta": 1.0, "controller": "nn"})
            for d, x0 in zip(draws, _x0_hats(draws))]


@pytest.mark.parametrize("features", ["x3", "x3u"])
def test_runs_in_lockstep_equal_runs_one_at_a_time_bit_for_bit(model, monkeypatch, features):
    """Whole runs, the estimate feeding back through the network: every column but the wall time ``solve_s`` is the
    same to the last bit, across banks too (5 runs in banks of 2, 2 and 1)."""
    net = NetworkController(random_weights(seed=3, with_u_prev=features == "x3u"))
    draws = _draws(5)
    timing = LoopTiming.from_seconds(T_E, 30.0, 0.15)
    monkeypatch.setattr(lockstep_mod, "BANK_RUNS", 2)
    bank = simulate_runs_lockstep(model, draws, _x0_hats(draws), net, EKF_CFG, timing, 0.01, SUBSTEPS,
                                  [{"campaign": "unit", "eta": 1.0, "controller": "nn"}] * 5)
    single = _per_run(model, net, draws, timing, 0.01)
    assert len(bank) == 5
    for a, b in zip(single, bank):
        assert a["u"].nunique() > 50  # the network really steers
        pd.testing.assert_frame_equal(a.drop(columns="solve_s"), b.drop(columns="solve_s"), check_exact=True)
        for col in ("theta", "phi", "psi", "theta_hat", "psi_hat", "E0_hat", "v0_hat", "u", "u_prev", "height_m"):
            assert _bits(a[col]) == _bits(b[col]), col
        calls = b["ctrl"].to_numpy(bool)
        assert (b.loc[calls, "solve_s"] > 0).all() and (b.loc[~calls, "solve_s"] == 0).all()


def test_a_host_network_campaign_flies_in_lockstep_with_the_per_run_rows(monkeypatch, tmp_path):
    """``simulate_shard`` takes the lockstep path for a host network campaign, and its rows are those of the per-run
    loop (HostFeedback) on the same shard."""
    cfg = copy.deepcopy(SMOKE)
    cfg["campaigns"] = {"net": {"controller": "nn", "model": "nn_eta0", "eta": 2.0, "t_c": 0.1, "noise_std": 0.01,
                                "runs": 4, "duration": 6.0, "draw_set": "validation", "shards": 2,
                                "role": "validation", "source": "host"}}
    weights = tmp_path / "weights.json"
    import json

    weights.write_text(json.dumps(random_weights(seed=7)))
    taken = []
    real = campaign_mod._simulate_runs_lockstep
    monkeypatch.setattr(campaign_mod, "_simulate_runs_lockstep", lambda *a: taken.append(a[1].name) or real(*a))
    got = campaign_mod.simulate_shard(cfg, "net", 1, weights=weights)
    assert taken == ["net"]
    spec = campaign_mod.CampaignSpec.from_config("net", cfg["campaigns"]["net"])
    model = campaign_mod.kite_model(cfg)
    net = NetworkController(weights)

    def host_feedback(draw, x0_hat):
        return HostFeedback(KiteEKF(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], x0_hat), net)

    want = campaign_mod._simulate_runs(cfg, spec, 1, host_feedback, None, net)
    assert sorted(got["run"].unique()) == [2, 3]
    pd.testing.assert_frame_equal(got.drop(columns="solve_s"), want.drop(columns="solve_s"), check_exact=True)


def test_a_non_finite_measurement_names_its_run(model):
    draws = _draws(3)
    bank = KiteEKFBank(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], _x0_hats(draws))
    y = bank.x[:, :2].copy()
    y[2, 1] = np.nan
    with pytest.raises(ValueError, match="measurement of run 2 of the bank must be finite"):
        bank.update(y)


def test_a_non_finite_plant_state_names_its_run(model):
    draws = _draws(3)
    bank = KitePlantBank(model, T_E, SUBSTEPS, [d.E0 for d in draws], [d.wind for d in draws])
    x = np.stack([d.x0 for d in draws])
    x[1, 0] = np.inf
    with pytest.raises(FloatingPointError, match="plant state of run 1 of the bank became non-finite at step 7"):
        bank.step(x, np.zeros(3), 7)


def test_a_non_finite_network_output_names_its_run():
    net = NetworkController(random_weights(seed=5))
    x_hat = np.tile([0.8, 0.1, 0.2, 5.0, 10.0], (4, 1))
    x_hat[3, 0] = np.nan
    with pytest.raises(ValueError, match=r"run 3 of the bank"):
        net.control_bank(x_hat, np.zeros(4))


def test_bank_inputs_of_the_wrong_shape_are_refused(model):
    draws = _draws(2)
    with pytest.raises(ValueError, match="one E0 per wind"):
        KitePlantBank(model, T_E, SUBSTEPS, [draws[0].E0], [d.wind for d in draws])
    with pytest.raises(ValueError, match=r"shape \(runs, 5\)"):
        KiteEKFBank(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], np.zeros((2, 4)))
    bad = _x0_hats(draws)
    bad[1, 3] = np.inf
    with pytest.raises(ValueError, match="initial estimate of run 1 of the bank must be finite"):
        KiteEKFBank(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], bad)
    with pytest.raises(ValueError, match="one of each per run"):
        simulate_runs_lockstep(model, draws, _x0_hats(draws)[:1], NetworkController(random_weights(seed=1)), EKF_CFG,
                               LoopTiming.from_seconds(T_E, 1.0, 0.15), 0.01, SUBSTEPS, [{}] * 2)


def test_without_a_compiler_the_banks_fall_back_to_the_same_numbers(model, monkeypatch, caplog):
    """No C compiler: the plant and EKF banks use CasADi's virtual machine, say so, and give the compiled numbers."""
    import towkite.compiled
    import towkite.sim.ekf as ekf_mod
    import towkite.sim.plant as plant_mod

    draws = _draws(3)
    net = NetworkController(random_weights(seed=3))
    timing = LoopTiming.from_seconds(T_E, 5.0, 0.15)
    args = (model, draws, _x0_hats(draws), net, EKF_CFG, timing, 0.01, SUBSTEPS, [{"campaign": "c", "eta": 0.0,
                                                                                  "controller": "nn"}] * 3)
    with_compiler = simulate_runs_lockstep(*args)
    assert plant_mod._bank_plant_step(model, T_E, SUBSTEPS).class_name() == "External"  # the compiled library
    assert ekf_mod._bank_transition_jacobian(model, T_E).class_name() == "External"
    monkeypatch.setattr(towkite.compiled, "compiler", lambda: None)
    for cached in (plant_mod._bank_plant_step, ekf_mod._bank_transition_jacobian):
        cached.cache_clear()
    try:
        with caplog.at_level("WARNING"):
            without = simulate_runs_lockstep(*args)
        assert plant_mod._bank_plant_step(model, T_E, SUBSTEPS).class_name() == "SXFunction"
        assert ekf_mod._bank_transition_jacobian(model, T_E).class_name() == "SXFunction"
    finally:
        for cached in (plant_mod._bank_plant_step, ekf_mod._bank_transition_jacobian):
            cached.cache_clear()
    assert "no C compiler found" in caplog.text and "install gcc" in caplog.text
    for a, b in zip(with_compiler, without):
        pd.testing.assert_frame_equal(a.drop(columns="solve_s"), b.drop(columns="solve_s"), check_exact=True)


def test_the_benchmark_compares_lockstep_with_one_run_at_a_time(tmp_path):
    """``bench_nn`` (``make bench``) times the same runs both ways in one sitting and records that they agree."""
    from towkite.tools import bench_nn

    out = tmp_path / "nn.json"
    result = bench_nn.main(["--config", str(REPO / "config" / "smoke.yaml"), "--out", str(out), "--calls", "20",
                            "--runs", "1", "--bank-runs", "3"])
    lock = result["lockstep"]
    assert lock["runs"] == 3 and lock["rows_identical_but_solve_s"] is True
    assert lock["lockstep_wall_s"] > 0 and lock["one_at_a_time_wall_s"] > 0
    assert lock["speedup"] == pytest.approx(lock["one_at_a_time_wall_s"] / lock["lockstep_wall_s"])
    assert yaml.safe_load(out.read_text())["lockstep"]["runs"] == 3
