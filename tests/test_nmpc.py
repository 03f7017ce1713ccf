"""Multi-stage NMPC: the compiled NLP equals the plain one, the solution satisfies the OCP, the fast
solvers (tree_ip and fatrop) agree with plain IPOPT, the stacked and series layouts give the same solution,
failures fall back, inputs no solver can be handed never reach one (in a child process with a watchdog, so that a
solver that never returns fails the test), and the compiled library is cached per formulation.

The paper's settings (config/config.yaml) at a short horizon (N = 20) to keep the file fast; the paper horizon is
measured by ``make bench``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import yaml

from towkite import compiled as compiled_libraries
from towkite.model import N_X, STATE_LOWER, STATE_UPPER, wrap_angle
from towkite.nmpc import fatrop, tree_ip
from towkite.nmpc.controller import MultiStageNMPC, solve_status
from towkite.nmpc.problem import N_SCEN, NUS, NXS, NMPCProblem, OCPLayout
from towkite.nmpc.settings import SOLVERS, FatropOptions, NMPCSettings, SolverOptions, TreeIPOptions
from towkite.nmpc.solver import create_solver
from towkite.sim.control import ControlOutcome, Fallback, SolveStatus

N_TEST = 20
STATES = [np.array([0.6, 0.1, 0.3]), np.array([0.5, -0.2, -0.8]), np.array([0.7, 0.25, 1.0])]
PAPER = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "config.yaml").read_text())


@pytest.fixture(scope="module")
def settings():
    """fatrop's settings: the layout and library tests are about its compiled NLP."""
    return NMPCSettings.from_config(PAPER, horizon=N_TEST).with_solver("fatrop")


@pytest.fixture(scope="module")
def tree(cache, model, settings):
    """The controller on the tree interior-point solver (the default)."""
    return MultiStageNMPC(model, settings.with_solver("tree_ip"), eta=0.0)


@pytest.fixture(scope="module", params=["tree_ip", "fatrop"])
def fast(request, ctrl, tree):
    """Each fast solver in turn, for the tests that hold for any of them."""
    return tree if request.param == "tree_ip" else ctrl


@pytest.fixture(scope="module")
def ctrl(cache, model, settings):
    """The controller with the default layout (series)."""
    assert settings.solver.fatrop.layout == "series"
    return MultiStageNMPC(model, settings, eta=0.0)


@pytest.fixture(scope="module")
def stacked(cache, model, settings):
    stacked = replace(settings.solver.fatrop, layout="stacked")
    return MultiStageNMPC(model, replace(settings, solver=replace(settings.solver, fatrop=stacked)), eta=0.0)


@pytest.fixture(scope="module")
def ipopt(ctrl, model, settings):
    solver, library = create_solver(ctrl.problem, settings.with_solver("ipopt"), model, name="plain_ipopt")
    assert library is None
    return solver


def _solve_from(solver, ctrl, x, u_prev, guess, eta=0.0):
    pr = ctrl.problem
    res = solver(x0=guess, p=np.r_[x, u_prev, eta], lbx=pr.lbw, ubx=pr.ubw, lbg=pr.lbg, ubg=pr.ubg)
    return np.asarray(res["x"]).ravel(), solve_status(solver.stats(), ctrl.settings.solver.max_iter)


def test_compiled_nlp_equals_plain_nlp(stacked, model, settings):
    """Values, Jacobian, Lagrangian gradient and Hessian of the library equal CasADi's AD of build_nlp."""
    pr = stacked.problem
    lib = stacked.library
    assert lib is not None
    rng = np.random.default_rng(3)
    w = 0.5 + 0.3 * rng.uniform(-1, 1, pr.layout.n_w)
    p = np.r_[0.6, 0.1, 0.2, 0.5, 2.0]
    lam_f, lam_g = 0.7, rng.normal(size=pr.lbg.size)
    x, pp = pr.nlp["x"], pr.nlp["p"]
    lag = lam_f * pr.nlp["f"] + ca.dot(ca.DM(lam_g), pr.nlp["g"])
    hess, grad = ca.hessian(lag, x)
    ref = ca.Function("ref", [x, pp], [pr.nlp["f"], pr.nlp["g"], ca.jacobian(pr.nlp["g"], x), grad, hess]).expand()
    f0, g0, j0, gl0, h0 = ref(w, p)
    f1, g1 = lib.function("nlp")(w, p)
    _, j1 = lib.function("nlp_jac_g")(w, p)
    gl1, h1 = lib.function("nlp_hess_l")(w, p, lam_f, lam_g)
    assert float(f1) == pytest.approx(float(f0), rel=1e-12)
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g0), atol=1e-9)
    np.testing.assert_allclose(np.asarray(ca.densify(j1)), np.asarray(ca.densify(j0)), atol=1e-9)
    np.testing.assert_allclose(np.asarray(gl1), np.asarray(gl0), atol=1e-8)
    np.testing.assert_allclose(np.asarray(ca.densify(h1)), np.asarray(ca.densify(h0)), atol=1e-8)


def test_series_library_matches_stacked_nlp(ctrl, model, settings):
    """The series library: its cost at the mapped point equals the stacked NLP's, its derivatives equal
    CasADi's AD of its own values, and its constraints vanish at the mapped stacked solution."""
    lib = ctrl.library
    lay, maps, structure = fatrop.series_structure(N_TEST)
    assert lay.K == N_SCEN * (N_TEST + 1) and len(structure["nx"]) == lay.K
    assert sum(structure["nx"][1:]) + sum(structure["ng"]) == maps.n_g
    rng = np.random.default_rng(4)
    pr = ctrl.problem
    w = 0.5 + 0.3 * rng.uniform(-1, 1, pr.layout.n_w)
    p = np.r_[0.6, 0.1, 0.2, 0.5, 2.0]
    z = lay.from_stacked(w)
    np.testing.assert_array_equal(lay.to_stacked(z), w)
    f_stacked = float(ca.Function("f", [pr.nlp["x"], pr.nlp["p"]], [pr.nlp["f"]])(w, p))
    f1, _ = lib.function("nlp")(z, p)
    assert float(f1) == pytest.approx(f_stacked, rel=1e-12)
    # derivatives of the library against AD of the (uncompiled) series functions
    funcs = fatrop.build_nlp_functions(model, settings.problem, "series")
    x, pp, lf, lg = ca.MX.sym("x", lay.n_w), ca.MX.sym("p", 5), ca.MX.sym("lf"), ca.MX.sym("lg", maps.n_g)
    f, g = funcs["nlp"](x, pp)
    hess, grad = ca.hessian(lf * f + ca.dot(lg, g), x)
    ref = ca.Function("ref", [x, pp, lf, lg], [ca.jacobian(g, x), grad, hess])
    lam = rng.normal(size=maps.n_g)
    j0, gl0, h0 = ref(z, p, 0.7, lam)
    _, j1 = lib.function("nlp_jac_g")(z, p)
    gl1, h1 = lib.function("nlp_hess_l")(z, p, 0.7, lam)
    np.testing.assert_allclose(np.asarray(ca.densify(j1)), np.asarray(ca.densify(j0)), atol=1e-9)
    np.testing.assert_allclose(np.asarray(gl1), np.asarray(gl0), atol=1e-8)
    np.testing.assert_allclose(np.asarray(ca.densify(h1)), np.asarray(ca.densify(h0)), atol=1e-8)
    # a stacked solution is feasible for the series OCP (the same NLP)
    x_hat, u_prev = STATES[1], 0.2
    w_opt, status = ctrl.solve(x_hat, u_prev, ctrl.cold_guess(x_hat, u_prev))[:2]
    assert status == "ok"
    _, g_opt = lib.function("nlp")(lay.from_stacked(w_opt), np.r_[x_hat, u_prev, 0.0])
    lbg, ubg = fatrop.series_constraint_bounds(N_TEST)
    g_opt = np.asarray(g_opt).ravel()
    assert np.all(g_opt >= lbg - 1e-6) and np.all(g_opt <= ubg + 1e-6)


@pytest.mark.parametrize("horizon", [1, 2, 20])
def test_shifted_moves_every_stage_one_earlier_and_repeats_the_last(horizon):
    """shifted(w): states 0..N-1 are w's states 1..N, state N is w's state N; inputs 0..N-2 are w's inputs 1..N-1,
    input N-1 is w's input N-1."""
    layout = OCPLayout(horizon)
    w = np.random.default_rng(horizon).normal(size=layout.n_w)
    states, inputs = layout.states(w), layout.inputs(w)
    shifted = layout.shifted(w)
    assert np.array_equal(layout.states(shifted), np.vstack([states[1:], states[-1:]]))
    assert np.array_equal(layout.inputs(shifted), np.vstack([inputs[1:], inputs[-1:]]))


def test_layouts_give_the_same_solution(ctrl, stacked):
    """Stacked and series layouts: same u0 (within 1e-6) from the same cold and warm guesses."""
    i0 = ctrl.problem.layout.u_slice(0).start
    for x_hat in STATES:
        guess = ctrl.cold_guess(x_hat, 0.1)
        w_s, st_s, _ = ctrl.solve(x_hat, 0.1, guess)
        w_k, st_k, _ = stacked.solve(x_hat, 0.1, guess)
        assert st_s == "ok" and st_k == "ok"
        assert abs(w_s[i0] - w_k[i0]) <= 1e-6
        x2 = x_hat + 0.01
        shifted = ctrl.shifted_guess(w_s, x2, w_s[i0])
        w_s2 = ctrl.solve(x2, w_s[i0], shifted)[0]
        w_k2 = stacked.solve(x2, w_s[i0], shifted)[0]
        assert abs(w_s2[i0] - w_k2[i0]) <= 1e-6


def test_solution_satisfies_constraints(fast, model, settings):
    ctrl = fast
    x_hat, u_prev = STATES[0], 0.0
    w, status = ctrl.solve(x_hat, u_prev, ctrl.cold_guess(x_hat, u_prev))[:2]
    assert status == "ok"
    lay = ctrl.problem.layout
    X, U = lay.states(w), lay.inputs(w)
    # initial condition, with u_prev
    np.testing.assert_allclose(X[0], np.r_[np.tile(x_hat, N_SCEN), np.full(N_SCEN, u_prev)], atol=1e-8)
    F = model.rk4_step(settings.problem.t_c, settings.problem.rk4_substeps)
    h_min = model.params.h_min
    tol = 1e-6
    for k in range(N_TEST):
        for s, (E0, v0) in enumerate(settings.problem.scenarios):
            x_next = np.asarray(F(X[k, 3 * s:3 * s + 3], U[k, s], E0, v0)).ravel()
            np.testing.assert_allclose(X[k + 1, 3 * s:3 * s + 3], x_next, atol=1e-7)  # dynamics
            assert X[k + 1, N_SCEN * N_X + s] == pytest.approx(U[k, s], abs=1e-8)  # u_prev shift
            slack = U[k, N_SCEN + s]
            viol = h_min + ctrl.eta - float(model.height(x_next))
            assert slack >= -tol and slack >= viol - tol  # slack definition (soft height)
            assert slack == pytest.approx(max(0.0, viol), abs=1e-3)  # optimal slack is the violation
        assert np.all(np.abs(U[k, :N_SCEN]) <= model.params.u_max + tol)
    kite = X[1:, : N_SCEN * N_X].reshape(N_TEST, N_SCEN, N_X)
    assert np.all(kite >= STATE_LOWER - tol) and np.all(kite <= STATE_UPPER + tol)


def test_non_anticipativity(fast):
    ctrl = fast
    for x_hat in STATES:
        w, status = ctrl.solve(x_hat, 0.3, ctrl.cold_guess(x_hat, 0.3))[:2]
        assert status == "ok"
        u0 = w[ctrl.problem.layout.u_slice(0)][:N_SCEN]
        assert np.ptp(u0) < 1e-8


def _min_predicted_height(ctrl, model, w):
    X = ctrl.problem.layout.states(w)[1:, : N_SCEN * N_X].reshape(-1, N_X)
    return min(float(model.height(x)) for x in X)


def test_larger_eta_raises_predicted_minimum_height(cache, model, fast):
    ctrl = MultiStageNMPC(model, fast.settings, eta=0.0)
    x_hat = np.array([0.3, 0.0, 1.5])  # 118 m high, heading down: the height constraint becomes active
    assert float(model.height(x_hat)) > model.params.h_min
    heights = []
    for eta in (0.0, 5.0):
        ctrl.eta = eta
        w, status = ctrl.solve(x_hat, 0.0, ctrl.cold_guess(x_hat, 0.0))[:2]
        assert status == "ok"
        heights.append(_min_predicted_height(ctrl, model, w))
    assert heights[0] == pytest.approx(model.params.h_min, abs=0.1)
    assert heights[1] > heights[0] + 4.0, heights


def test_fast_solver_matches_plain_ipopt(fast, ipopt):
    """Same NLP, same guesses (cold at three states, then a shifted warm start): |Δu0| ≤ 1e-3."""
    ctrl = fast
    for x_hat in STATES:
        guess = ctrl.cold_guess(x_hat, 0.0)
        w_fast, s_fast = _solve_from(ctrl.solver, ctrl, x_hat, 0.0, guess)
        w_ref, s_ref = _solve_from(ipopt, ctrl, x_hat, 0.0, guess)
        assert s_fast == "ok" and s_ref == "ok"
        i0 = ctrl.problem.layout.u_slice(0).start
        assert abs(w_fast[i0] - w_ref[i0]) <= 1e-3
        shifted = ctrl.shifted_guess(w_fast, x_hat + 0.01, w_fast[i0])
        w_fast2, _ = _solve_from(ctrl.solver, ctrl, x_hat + 0.01, w_fast[i0], shifted)
        w_ref2, _ = _solve_from(ipopt, ctrl, x_hat + 0.01, w_fast[i0], shifted)
        assert abs(w_fast2[i0] - w_ref2[i0]) <= 1e-3


def test_forced_failure_falls_back(cache, model, fast):
    ctrl = fast
    name = fast.settings.solver.name
    options = replace(fast.settings.solver, **{name: replace(fast.settings.solver.active, max_iter=1)})
    failing = MultiStageNMPC(model, replace(fast.settings, solver=options), eta=0.0)
    x_hat = STATES[0]
    out = failing.control(x_hat, 0.4)  # no previous plan: u_prev is held
    assert out.fallback is Fallback.U_PREV and not out.status.succeeded and isinstance(out.status, SolveStatus)
    assert out.recorded_status == f"{out.status.value}|fallback:u_prev"
    assert out.u == 0.4
    # with a previous plan: its next input, never the failed solve's input
    good = ctrl.solve(x_hat, 0.4, ctrl.cold_guess(x_hat, 0.4))[0]
    failing._previous = good.copy()
    failed_w, failed_status, _ = failing.solve(x_hat, 0.4, failing.shifted_guess(good, x_hat, 0.4))
    assert failed_status not in ("ok", "acceptable")
    failing._previous = good.copy()
    out = failing.control(x_hat, 0.4)
    lay = failing.problem.layout
    expected = float(np.mean(good[lay.u_slice(1)][:N_SCEN]))
    assert out.fallback is Fallback.PREV_PLAN and out.recorded_status.endswith("|fallback:prev_plan")
    assert out.u == pytest.approx(expected)
    assert out.u != pytest.approx(float(failed_w[lay.u_slice(0)][0]))


def test_library_cache_is_reused(cache, model, settings, ctrl):
    lib = ctrl.library
    mtime = lib.path.stat().st_mtime_ns
    count = compiled_libraries.COMPILE_COUNT
    again = MultiStageNMPC(model, settings, eta=0.0)
    assert again.library.key == lib.key and again.library.path == lib.path
    assert not again.library.compiled
    assert compiled_libraries.COMPILE_COUNT == count
    assert lib.path.stat().st_mtime_ns == mtime
    assert lib.path.parent.parent == cache


def test_changed_formulation_changes_cache_key(model, settings):
    def key(problem, layout="series"):
        src = fatrop.generate_source(fatrop.build_nlp_functions(model, problem, layout))
        return compiled_libraries.library_key(src, "gcc", fatrop.CFLAGS)

    short = replace(settings.problem, horizon=4)
    base = key(short)
    assert key(replace(settings.problem, horizon=4)) == base  # deterministic
    assert key(replace(short, w_u=0.6)) != base
    assert key(replace(short, horizon=5)) != base
    assert key(short, "stacked") != base  # the layout is part of the formulation fatrop sees


def test_solve_status_mapping():
    # fatrop via CasADi: 0 = success, 1 = any failure; the iteration count tells a hit iteration limit
    assert solve_status({"return_status": 0, "success": True, "iter_count": 9}, max_iter=200) == "ok"
    assert solve_status({"return_status": 1, "success": False, "iter_count": 201}, max_iter=200) == "MaxIterExceeded"
    assert solve_status({"return_status": 1, "success": False, "iter_count": 17}, max_iter=200) == "fatrop_failed"
    assert solve_status({"return_status": 0, "success": False, "iter_count": 3}, max_iter=200) == "fatrop_failed"
    assert solve_status({"return_status": "Solve_Succeeded", "success": True}, max_iter=200) == "ok"
    assert solve_status({"return_status": "Solved_To_Acceptable_Level", "success": True}, max_iter=200) == "acceptable"
    assert solve_status({"return_status": "Maximum_Iterations_Exceeded", "success": False}, max_iter=200) == \
        "Maximum_Iterations_Exceeded"


def test_solve_status_is_an_enum_whose_values_are_the_recorded_names():
    failed = {"return_status": "Restoration_Failed", "success": False}
    assert solve_status(failed, 200) is SolveStatus.RESTORATION_FAILED
    with pytest.warns(RuntimeWarning, match="'Brand_New_Failure'.*add it to SolveStatus"):
        assert solve_status({"return_status": "Brand New Failure", "success": False}, 200) is SolveStatus.UNKNOWN
    header = (Path(tree_ip.__file__).parent / "csrc" / "tree_ip.h").read_text()
    names = [line.split('"')[1] for line in header.splitlines() if line.strip().startswith("X(TIP_")]
    assert len(names) == 7 and all(SolveStatus(n) for n in names if n != "Solve_Succeeded")  # every C status


def test_an_outcome_names_its_fallback_exactly_when_it_failed():
    assert ControlOutcome(0.1, SolveStatus.OK, 0.0).recorded_status == "ok"
    failed = ControlOutcome(0.1, SolveStatus.LINE_SEARCH_FAILED, 0.0, Fallback.PREV_PLAN)
    assert failed.recorded_status == "Line_Search_Failed|fallback:prev_plan"
    with pytest.raises(ValueError, match="a failure names its fallback"):
        ControlOutcome(0.1, SolveStatus.LINE_SEARCH_FAILED, 0.0)
    with pytest.raises(ValueError, match="a success has none"):
        ControlOutcome(0.1, SolveStatus.ACCEPTABLE, 0.0, Fallback.U_PREV)


def test_settings_are_checked(settings):
    tree, fat = settings.solver.tree_ip, settings.solver.fatrop
    with pytest.raises(ValueError, match="nmpc_solver.tree_ip.mu_init"):
        replace(tree, mu_init=0.0)
    with pytest.raises(ValueError, match=r"nmpc_solver.fatrop.tol = 2.0 must lie in \(0, 0.1\]"):
        replace(fat, tol=2.0)
    with pytest.raises(ValueError, match="nmpc_solver.fatrop.bound_push"):
        replace(fat, bound_push=0.0)
    with pytest.raises(ValueError, match="nmpc_solver.fatrop.layout"):
        replace(fat, layout="diagonal")
    with pytest.raises(ValueError, match="nmpc_solver.tree_ip.warm_start must be one of primal, primal_dual"):
        replace(tree, warm_start="dual")
    with pytest.raises(ValueError, match="nmpc_solver.fatrop.extra.tol: set it with nmpc_solver.fatrop.tol"):
        replace(fat, extra=(("tol", 1e-3),))
    with pytest.raises(ValueError, match="nmpc_solver.name must be one of tree_ip, fatrop, ipopt"):
        replace(settings.solver, name="snopt")
    with pytest.raises(ValueError, match="nmpc.horizon must be >= 1"):
        replace(settings.problem, horizon=0)
    # a reference solver keeps the problem and brings its own options; only tree_ip warms its multipliers
    on_tree = settings.with_solver("tree_ip")
    assert on_tree.problem == settings.problem and on_tree.solver.active is tree and on_tree.solver.warm_duals
    assert not settings.with_solver("fatrop").solver.warm_duals and settings.with_solver("ipopt").solver.max_iter == \
        PAPER["nmpc_solver"]["ipopt"]["max_iter"]
    assert NXS == 16 and NUS == 8


def test_settings_from_config_name_missing_and_unknown_keys():
    assert NMPCSettings.from_config(PAPER).solver.fatrop.extra == ()  # the one optional key
    assert isinstance(NMPCSettings.from_config(PAPER).problem, NMPCProblem)
    without = {k: v for k, v in PAPER["nmpc"].items() if k not in ("w_u", "horizon")}
    with pytest.raises(ValueError, match="config section nmpc lacks horizon, w_u"):
        NMPCSettings.from_config({**PAPER, "nmpc": without})
    with pytest.raises(ValueError, match=r"unknown keys tol; .*\(the solver's options are in nmpc_solver\)"):
        NMPCSettings.from_config({**PAPER, "nmpc": {**PAPER["nmpc"], "tol": 1e-6}})
    solver = PAPER["nmpc_solver"]
    fat = {k: v for k, v in solver["fatrop"].items() if k != "layout"}
    with pytest.raises(ValueError, match="config section nmpc_solver.fatrop lacks layout"):
        SolverOptions.from_config({**solver, "fatrop": fat})
    with pytest.raises(ValueError, match="config section nmpc_solver.tree_ip has unknown keys compiled"):
        SolverOptions.from_config({**solver, "tree_ip": {**solver["tree_ip"], "compiled": True}})
    extra = SolverOptions.from_config({**solver, "fatrop": {**solver["fatrop"], "extra": {"b": 1, "a": 2.0}}})
    assert isinstance(extra.fatrop, FatropOptions) and extra.fatrop.extra == (("a", 2.0), ("b", 1))
    assert isinstance(extra.tree_ip, TreeIPOptions) and extra.fatrop.solver_options()["a"] == 2.0


class _SolveSpy:
    """Wraps ``MultiStageNMPC.solve``: records every guess and reports the first ``fail`` solves as failed."""

    def __init__(self, ctrl, fail: int) -> None:
        self.real, self.fail, self.guesses = ctrl.solve, fail, []

    def __call__(self, x, u_prev, guess, *, warm_duals=False):
        self.guesses.append(guess.copy())
        w, status, stats = self.real(x, u_prev, guess, warm_duals=warm_duals)
        return (w, SolveStatus.MAX_ITER_EXCEEDED, stats) if len(self.guesses) <= self.fail else (w, status, stats)


def _wrapped(x: np.ndarray) -> np.ndarray:
    """The estimate as ``control`` hands it to the solver (ψ wrapped into [-π, π))."""
    return np.r_[x[:2], wrap_angle(x[2])]


def test_failed_warm_solve_is_retried_from_the_cold_guess(cache, model, settings):
    ctrl = MultiStageNMPC(model, settings, eta=0.0)
    x_hat = _wrapped(STATES[0])
    u1 = ctrl.control(x_hat, 0.0).u
    ctrl.solve = spy = _SolveSpy(ctrl, fail=1)
    out = ctrl.control(x_hat, u1)
    assert len(spy.guesses) == 2
    assert not np.allclose(spy.guesses[0], ctrl.cold_guess(x_hat, u1))  # first try: the shifted plan
    np.testing.assert_array_equal(spy.guesses[1], ctrl.cold_guess(x_hat, u1))  # retry: cold
    assert out.status == "ok"


def test_after_a_fallback_the_next_call_starts_cold(cache, model, settings):
    ctrl = MultiStageNMPC(model, settings, eta=0.0)
    x_hat = _wrapped(STATES[1])
    u1 = ctrl.control(x_hat, 0.0).u
    ctrl.solve = spy = _SolveSpy(ctrl, fail=2)  # warm try and cold retry both fail
    out = ctrl.control(x_hat, u1)
    assert out.recorded_status == "MaxIterExceeded|fallback:prev_plan"
    ctrl.solve = spy = _SolveSpy(ctrl, fail=0)
    ctrl.control(x_hat, out.u)
    assert len(spy.guesses) == 1
    np.testing.assert_array_equal(spy.guesses[0], ctrl.cold_guess(x_hat, out.u))


def test_series_solver_refuses_other_constraint_bounds(ctrl):
    """The series OCP has rows of its own: it maps only the stacked problem's own constraint bounds."""
    pr = ctrl.problem
    ubg = pr.ubg.copy()
    ubg[-1] += 1.0  # a soft-height row with 1 m of extra room
    x_hat = STATES[0]
    with pytest.raises(ValueError, match=r"series layout solves the problem's own bounds only \(ubg differs\)"):
        ctrl.solver(x0=ctrl.cold_guess(x_hat, 0.0), p=np.r_[x_hat, 0.0, 0.0], lbx=pr.lbw, ubx=pr.ubw, lbg=pr.lbg,
                    ubg=ubg)


def test_fatrop_without_a_compiler_falls_back_to_the_sx_expansion(cache, model, settings, monkeypatch):
    monkeypatch.setattr(compiled_libraries, "compiler", lambda: None)
    with pytest.warns(RuntimeWarning, match="no C compiler found") as record:
        ctrl = MultiStageNMPC(model, settings, eta=0.0)
    assert record[0].filename == __file__  # the warning points at the controller's constructor call
    assert ctrl.library is None
    x_hat = STATES[0]
    assert ctrl.solve(x_hat, 0.0, ctrl.cold_guess(x_hat, 0.0))[1] == "ok"


#: Run in a fresh interpreter, because a solver handed a bad estimate may never return and no signal interrupts its C
#: code: builds the controller of the settings argv[1] (JSON, the ``nmpc`` and ``nmpc_solver`` sections), then makes the
#: calls argv[3] (JSON: ``[x_hat, u_prev]`` pairs, or ``"reset"``) under a watchdog that ends the process after argv[2]
#: seconds. Prints per call its status, input and solver calls, whether its first guess was the cold guess, and the
#: previous plan's next input before the call (the ``prev_plan`` fallback); or the ValueError it raised.
_GUARDED_CALLS = """
import faulthandler, json, sys
import numpy as np
from towkite.model import N_X, KiteModel, wrap_angle
from towkite.nmpc.controller import MultiStageNMPC
from towkite.nmpc.problem import N_SCEN
from towkite.nmpc.settings import NMPCSettings

cfg, limit, calls = json.loads(sys.argv[1]), float(sys.argv[2]), json.loads(sys.argv[3])
ctrl = MultiStageNMPC(KiteModel(), NMPCSettings.from_config(cfg), eta=0.0)


class Counted:
    def __init__(self, solver):
        self.solver, self.calls = solver, 0

    def __call__(self, **kwargs):
        self.calls += 1
        return self.solver(**kwargs)

    def stats(self):
        return self.solver.stats()


ctrl.solver = counted = Counted(ctrl.solver)
solve, guesses = ctrl.solve, []


def spy(x, u_prev, guess, *, warm_duals=False):
    guesses.append(guess.copy())
    return solve(x, u_prev, guess, warm_duals=warm_duals)


ctrl.solve = spy
faulthandler.dump_traceback_later(limit, exit=True)
out = []
for call in calls:
    if call == "reset":
        ctrl.reset()
        continue
    x_hat, u_prev = np.array(call[0], dtype=float), call[1]
    before, guesses[:] = counted.calls, []
    lay = ctrl.problem.layout
    plan_next = None if ctrl._previous is None else float(np.mean(ctrl._previous[lay.u_slice(1)][:N_SCEN]))
    try:
        o = ctrl.control(x_hat, u_prev)
    except ValueError as err:
        out.append({"error": str(err), "solves": counted.calls - before})
        continue
    x = np.r_[x_hat[:2], wrap_angle(x_hat[2])] if np.all(np.isfinite(x_hat[:N_X])) else None
    cold = bool(guesses) and np.array_equal(guesses[0], ctrl.cold_guess(x, u_prev))
    out.append({"status": o.recorded_status, "u": o.u, "solves": counted.calls - before, "cold": cold,
                "plan_next": plan_next})
faulthandler.cancel_dump_traceback_later()
print(json.dumps(out))
"""
#: How long the calls of one guarded child may take [s] (a few solves at N = 20 take well under a second).
GUARD_S = 30.0


def _guarded_calls(solver: str, calls: list) -> list[dict]:
    """The outcomes of ``calls`` on a fresh controller with ``solver`` (see ``_GUARDED_CALLS``); a hang fails."""
    cfg = {"nmpc": {**PAPER["nmpc"], "horizon": N_TEST}, "nmpc_solver": {**PAPER["nmpc_solver"], "name": solver}}
    proc = subprocess.run([sys.executable, "-c", _GUARDED_CALLS, json.dumps(cfg), str(GUARD_S), json.dumps(calls)],
                          capture_output=True, text=True, timeout=GUARD_S + 300)
    assert proc.returncode == 0, (f"the calls on {solver} did not return within {GUARD_S} s or failed "
                                  f"(exit {proc.returncode}):\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _estimate(theta: float = 0.6, phi: float = 0.1, psi: float = 0.3, E0: float = 5.0, v0: float = 10.0) -> list:
    """An EKF estimate [θ̂, φ̂, ψ̂, Ê0, v̂0] as the closed loop hands it to the controller."""
    return [theta, phi, psi, E0, v0]


@pytest.fixture(scope="module")
def compiled(ctrl, tree):
    """The libraries of tree_ip and fatrop at these settings in the module's cache (the guarded children load them)."""
    return ctrl, tree


@pytest.mark.parametrize("solver", SOLVERS)
def test_a_non_finite_u_prev_is_the_callers_error(compiled, solver):
    """NaN or ±inf u_prev raises a ValueError naming u_prev and its value before any solver is called."""
    values = [float("nan"), float("inf"), float("-inf")]
    results = _guarded_calls(solver, [[_estimate(), u] for u in values] + [[_estimate(), 0.0]])
    for u, result in zip(values, results):
        assert "error" in result, f"u_prev = {u}: {result}"
        assert f"u_prev = {u!r}" in result["error"] and "caller" in result["error"]
        assert result["solves"] == 0
    assert results[-1]["status"] == "ok"


@pytest.mark.parametrize("theta", [1e10, float("nan")], ids=["1e10", "nan"])
@pytest.mark.parametrize("solver", SOLVERS)
def test_an_estimate_outside_the_state_box_falls_back_without_a_solve(compiled, model, solver, theta):
    """θ̂ = 1e10 or NaN: the fallback with a status of its own, no solver called, and the next call starts cold."""
    bad, good = _estimate(theta=theta), _estimate()
    first, solved, second, after = _guarded_calls(solver, [[bad, 0.4], [good, 0.0], [bad, 0.1], [good, 0.2]])
    assert first == {"status": "Estimate_Out_Of_Bounds|fallback:u_prev", "u": 0.4, "solves": 0, "cold": False,
                     "plan_next": None}
    assert solved["status"] == "ok" and solved["cold"]  # the call after the fallback starts cold
    assert second["status"] == "Estimate_Out_Of_Bounds|fallback:prev_plan" and second["solves"] == 0
    assert second["u"] == second["plan_next"] and abs(second["u"]) <= model.params.u_max
    assert after["status"] == "ok" and after["cold"] and after["solves"] == 1


def test_the_state_box_is_checked_after_psi_is_wrapped(compiled):
    """ψ̂ outside [−π, π) is wrapped, then solved; θ̂ or φ̂ outside the box, ψ̂ = inf or a NaN Ê0 is a fallback."""
    inside = [_estimate(psi=0.3 + 4 * np.pi), _estimate(psi=-0.3 - 6 * np.pi)]
    outside = [_estimate(theta=-1e-9), _estimate(theta=np.pi / 2 + 1e-9), _estimate(phi=2.0),
               _estimate(phi=-np.pi / 2 - 1e-9), _estimate(psi=float("inf")), _estimate(E0=float("nan")),
               _estimate(v0=float("-inf"))]
    results = _guarded_calls("tree_ip", [c for x in inside + outside for c in ("reset", [x, 0.25])])
    for x, result in zip(inside, results[:len(inside)]):
        assert result["status"] == "ok" and result["solves"] == 1, (x, result)
    for x, result in zip(outside, results[len(inside):]):
        assert result == {"status": "Estimate_Out_Of_Bounds|fallback:u_prev", "u": 0.25, "solves": 0, "cold": False,
                          "plan_next": None}, x


def test_solve_refuses_what_control_hands_no_solver(tree):
    """Called directly, solve raises for an estimate outside the box (ψ̂ unwrapped included) or a non-finite u_prev."""
    guess = tree.cold_guess(STATES[0], 0.0)
    for x_hat in ([1e10, 0.1, 0.3], [0.6, float("nan"), 0.3], [0.6, 0.1, 4.0]):
        with pytest.raises(ValueError, match=r"solve: x_hat = .* lies outside the NMPC's state box"):
            tree.solve(np.array(x_hat), 0.0, guess)
    with pytest.raises(ValueError, match=r"solve: u_prev = nan is not finite"):
        tree.solve(STATES[0], float("nan"), guess)


def test_eta_is_required_at_construction(cache, model, settings):
    with pytest.raises(TypeError, match="eta"):
        MultiStageNMPC(model, settings)


def test_the_campaign_builds_the_nmpc_at_its_spec_eta(cache, model):
    """A campaign of one η builds the controller at it; one of a drawn or verified η at 0 (each run sets its own)."""
    from towkite.campaign import CampaignSpec, _make_controller

    smoke = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "smoke.yaml").read_text())
    base = smoke["campaigns"]["test_rnmpc_eta0"]
    for eta, built in ((3.0, 3.0), (0.0, 0.0), ("backoff", 0.0), ({"uniform": [1.0, 2.0]}, 0.0)):
        spec = CampaignSpec.from_config("rnmpc_eta", {**base, "eta": eta})
        assert _make_controller(spec, smoke, model, None).eta == built, eta


def test_rnmpc_campaign_runs_do_not_depend_on_sharding():
    """The real NMPC, reset per run, gives the same rows whether three runs share a shard or not (so the shard
    counts of the config are free to trade job overhead against load balance)."""
    import pandas as pd

    from towkite.campaign import simulate_shard

    cfg = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "smoke.yaml").read_text())
    base = {**cfg["campaigns"]["train_eta0"], "runs": 3, "duration": 4.5}
    cfg["campaigns"] = {"one": {**base, "shards": 1}, "three": {**base, "shards": 3}}
    one = simulate_shard(cfg, "one", 0)
    three = pd.concat([simulate_shard(cfg, "three", s) for s in range(3)], ignore_index=True)
    columns = [c for c in one.columns if c not in ("campaign", "solve_s")]
    assert sorted(one["run"].unique()) == [0, 1, 2] and (one["status"] == "ok").any()
    pd.testing.assert_frame_equal(one[columns], three[columns], check_exact=True)
