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


@pytest.fixture(scope="module", autouse=True)
def fresh_libraries(cache):
    """The compiled plant and EKF built into this module's cache (not the user's), and forgotten afterwards."""
    import towkite.sim.ekf as ekf_mod
    import towkite.sim.plant as plant_mod

    cached = (plant_mod._bank_plant_step, ekf_mod._bank_transition_jacobian)
    for function in cached:
        function.cache_clear()
    yield
    for function in cached:
        function.cache_clear()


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
    """``simulate_shard`` takes the lockstep path for a host network campaign, and its rows are those of each of its
    runs flown alone (its draws, η, initial estimate and label built here independently)."""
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
    monkeypatch.setattr(lockstep_mod, "BANK_RUNS", 1)  # the shard's two runs in two banks
    got = campaign_mod.simulate_shard(cfg, "net", 1, weights=weights)
    assert taken == ["net"]
    model = campaign_mod.kite_model(cfg)
    net = NetworkController(weights)

    def host_feedback(draw, x0_hat):
        return HostFeedback(KiteEKF(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], x0_hat), net)

    want = pd.concat([
        simulate_run(model, draw, host_feedback(draw, initial_estimate(draw, EKF_CFG["P0"], EKF_CFG["E0_init"],
                                                                       EKF_CFG["v0_init"])),
                     LoopTiming.from_seconds(T_E, 6.0, 0.1), 0.01, SUBSTEPS,
                     {"campaign": "net", "eta": 2.0, "controller": "nn:nn_eta0"})
        for draw in (draw_run(SMOKE["seed"], "validation", r, BOXES) for r in (2, 3))], ignore_index=True)
    assert sorted(got["run"].unique()) == [2, 3]
    pd.testing.assert_frame_equal(got.drop(columns="solve_s"), want.drop(columns="solve_s"), check_exact=True)


def test_a_non_finite_measurement_names_its_run(model):
    draws = _draws(3)
    bank = KiteEKFBank(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], _x0_hats(draws))
    y = bank.x[:, :2].copy()
    y[2, 1] = np.nan
    with pytest.raises(ValueError, match="measurement of run 2 must be finite"):
        bank.update(y)


def test_a_non_finite_plant_state_names_its_run(model):
    draws = _draws(3)
    bank = KitePlantBank(model, T_E, SUBSTEPS, [d.E0 for d in draws], [d.wind for d in draws])
    x = np.stack([d.x0 for d in draws])
    x[1, 0] = np.inf
    with pytest.raises(FloatingPointError, match="plant state of run 1 became non-finite at step 7"):
        bank.step(x, np.zeros(3), 7)


def test_a_non_finite_network_output_names_its_run():
    net = NetworkController(random_weights(seed=5))
    x_hat = np.tile([0.8, 0.1, 0.2, 5.0, 10.0], (4, 1))
    x_hat[3, 0] = np.nan
    with pytest.raises(ValueError, match=r"\(run 13\); a non-finite estimate"):
        net.control_bank(x_hat, np.zeros(4), runs=[10, 11, 12, 13])
    with pytest.raises(ValueError, match=r"shape \(R, 5\).*for one run use control\(\)"):
        net.control_bank(x_hat[0], np.zeros(1))


def test_bank_inputs_of_the_wrong_shape_are_refused(model):
    draws = _draws(2)
    with pytest.raises(ValueError, match="one E0 per wind"):
        KitePlantBank(model, T_E, SUBSTEPS, [draws[0].E0], [d.wind for d in draws])
    with pytest.raises(ValueError, match=r"shape \(runs, 5\)"):
        KiteEKFBank(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], np.zeros((2, 4)))
    bad = _x0_hats(draws)
    bad[1, 3] = np.inf
    with pytest.raises(ValueError, match="initial estimate of run 8 must be finite"):
        KiteEKFBank(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], bad, runs=[7, 8])
    bad[0, 0] = np.nan  # the first run too: still the bank's message, naming it
    with pytest.raises(ValueError, match="initial estimate of run 7 must be finite"):
        KiteEKFBank(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], bad, runs=[7, 8])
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
    if towkite.compiled.compiler() is not None:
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
    assert yaml.safe_load(out.read_text())["lockstep"]["runs"] == 3


def test_a_failing_run_in_lockstep_names_the_campaign_and_the_run(model, monkeypatch):
    """An error inside a bank names the campaign and the run's draw-set index, not its place in the bank."""
    draws = _draws(4)[1:]  # runs 1, 2, 3
    net = NetworkController(random_weights(seed=3))
    real = net.control_bank

    def poisoned(x_hat, u_prev, runs=None):
        x_hat = x_hat.copy()
        x_hat[2, 0] = np.nan  # the bank's third run, run 3 of the draw set
        return real(x_hat, u_prev, runs)

    monkeypatch.setattr(net, "control_bank", poisoned)
    with pytest.raises(ValueError, match=r"campaign 'unit', runs in lockstep: network output is nan .*\(run 3\)"):
        simulate_runs_lockstep(model, draws, _x0_hats(draws), net, EKF_CFG, LoopTiming.from_seconds(T_E, 1.0, 0.15),
                               0.01, SUBSTEPS, [{"campaign": "unit", "eta": 0.0, "controller": "nn"}] * 3)
