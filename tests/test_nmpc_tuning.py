"""Solver variants on replayed NMPC problems (towkite.tools.nmpc_tuning) and extra fatrop options
(nmpc_solver.fatrop.extra)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from towkite.campaign import kite_model
from towkite.nmpc.controller import MultiStageNMPC
from towkite.nmpc.problem import N_SCEN, NXS
from towkite.nmpc.settings import NMPCSettings
from towkite.tools.nmpc_tuning import DualWarmStartIpopt, parse_variant, record_problems, replay

SMOKE = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "smoke.yaml").read_text())


@pytest.fixture(scope="module")
def problems():
    return record_problems(SMOKE, campaigns=("train_eta0",), runs=1, duration=1.5)


def test_replay_with_the_recording_settings_reproduces_the_recording(problems):
    assert len(problems) == 10  # 1.5 s at t_c = 0.15 s
    base = NMPCSettings.from_config(SMOKE)
    same = replay(kite_model(SMOKE), base, problems, reps=1)
    assert same["objective_diff_mean"] == 0.0 and same["abs_du0_max"] == 0.0
    assert same["failures"] == sum(p.status != "ok" for p in problems)
    loose = replay(kite_model(SMOKE), parse_variant("tol=1e-2", base), problems, reps=1)
    assert loose["iterations_mean"] < same["iterations_mean"]
    assert loose["abs_du0_max"] > 0.0


def test_variants_parse_into_settings_and_bad_ones_are_named():
    base = NMPCSettings.from_config(SMOKE)
    assert base.solver.name == "tree_ip"
    assert parse_variant("mu_init=1e-2", base).solver.tree_ip.mu_init == 1e-2  # a bare key: the flying solver's
    fatrop = base.with_solver("fatrop")
    extra = parse_variant("fatrop.extra.barrier_tol_factor=100", fatrop).solver.fatrop.extra
    assert extra == (("barrier_tol_factor", 100),)
    on_tree = parse_variant("fatrop.extra.tiny_step_tol=1e-9", base)
    assert on_tree.solver.name == "fatrop" and on_tree.solver.fatrop.extra == (("tiny_step_tol", 1e-9),)
    assert on_tree.solver.tree_ip == base.solver.tree_ip  # fatrop's options run fatrop, tree_ip's stay
    assert parse_variant("fatrop.layout=stacked", base).solver.fatrop.layout == "stacked"
    assert parse_variant("fatrop.compiled=false", base).solver.fatrop.compiled is False
    assert parse_variant("name=fatrop", base).solver.name == "fatrop"
    with pytest.raises(ValueError, match="nmpc_solver.name must be one of"):
        parse_variant("name=snopt", base)
    assert parse_variant("max_iter=50", base).solver.tree_ip.max_iter == 50
    with pytest.raises(ValueError, match="not a number"):
        parse_variant("mu_init=small", base)
    with pytest.raises(ValueError, match="'no_such_key' is not an option of nmpc_solver.tree_ip"):
        parse_variant("no_such_key=1", base)
    with pytest.raises(ValueError, match="'compiled' is not an option of nmpc_solver.ipopt"):
        parse_variant("ipopt.compiled=true", base)
    with pytest.raises(ValueError, match="key=value"):
        parse_variant("mu_init", base)


def test_fatrop_extra_reaches_fatrop_and_its_own_keys_are_refused():
    plain_settings = NMPCSettings.from_config(SMOKE).with_solver("fatrop")
    fat = plain_settings.solver.fatrop
    tuned_fatrop = replace(fat, extra=(("mu_linear_decrease_factor", 0.6), ("mu_superlinear_decrease_power", 1.1)))
    settings = replace(plain_settings, solver=replace(plain_settings.solver, fatrop=tuned_fatrop))
    x, u_prev = np.array([0.6, 0.1, 0.3]), 0.0
    plain = MultiStageNMPC(kite_model(SMOKE), plain_settings, eta=0.0)
    tuned = MultiStageNMPC(kite_model(SMOKE), settings, eta=0.0)
    guess = plain.cold_guess(x, u_prev)
    w_plain, status_plain, _ = plain.solve(x, u_prev, guess)
    w_tuned, status_tuned, _ = tuned.solve(x, u_prev, guess)
    # a slower barrier decrease (fatrop: mu <- min(0.2 mu, mu^1.5)) takes other iterates to a nearby point
    assert status_plain == status_tuned == "ok"
    assert not np.array_equal(w_plain, w_tuned) and np.max(np.abs(w_plain - w_tuned)) < 1e-2
    solver = SMOKE["nmpc_solver"]
    with pytest.raises(ValueError, match=r"nmpc_solver\.fatrop\.mu_init"):
        NMPCSettings.from_config({**SMOKE, "nmpc_solver": {**solver, "fatrop": {**solver["fatrop"],
                                                                                 "extra": {"mu_init": 1e-3}}}})
    with pytest.raises(ValueError, match="finite number"):
        replace(fat, extra=(("kappa_soc", float("nan")),))
    wrong_fatrop = replace(fat, extra=(("no_such_option", 1.0),))
    wrong = MultiStageNMPC(kite_model(SMOKE), replace(settings, solver=replace(settings.solver, fatrop=wrong_fatrop)),
                           eta=0.0)
    with pytest.raises(ValueError, match=r"nmpc_solver\.fatrop\.extra: .*no_such_option"):
        wrong.control(x, u_prev)


def test_dual_warm_start_shifts_every_multiplier_by_one_stage():
    settings = NMPCSettings.from_config(SMOKE)
    ctrl = DualWarmStartIpopt(kite_model(SMOKE), settings, mu_init=1e-4, warm_duals=True)
    lay, N = ctrl.problem.layout, settings.problem.horizon
    stage_of_w = lay.pack(np.repeat(np.arange(N + 1.0)[:, None], NXS, 1),
                          np.repeat(np.arange(N * 1.0)[:, None], 2 * N_SCEN, 1))
    n0, nk = 2 * NXS + 2 * N_SCEN - 1, NXS + N_SCEN
    stage_of_g = np.r_[np.zeros(n0), np.repeat(np.arange(1.0, N), nk)]
    assert len(stage_of_g) == len(ctrl.problem.lbg)
    lam_x, lam_g = ctrl.shifted_duals(stage_of_w, stage_of_g)
    assert np.array_equal(lay.states(lam_x)[:, 0], np.r_[np.arange(1.0, N + 1), N])
    assert np.array_equal(lay.inputs(lam_x)[:, 0], np.r_[np.arange(1.0, N), N - 1])
    assert np.array_equal(lam_g[n0:], np.r_[np.repeat(np.arange(2.0, N), nk), np.full(nk, N - 1.0)])
    assert np.all(lam_g[:NXS] == 1) and np.all(lam_g[n0 - N_SCEN:n0] == 1)  # stage 0's gap and path rows
    assert np.all(lam_g[NXS:n0 - N_SCEN] == 0)  # initial condition and non-anticipativity keep their own
    out = ctrl.control(np.array([0.6, 0.1, 0.3]), 0.0)
    assert out.status == "ok" and ctrl.duals is not None
    assert ctrl.control(np.array([0.61, 0.1, 0.3]), out.u).status == "ok"  # the second call runs warm
    assert len(ctrl.iterations) == 2 and min(ctrl.iterations) > 0
