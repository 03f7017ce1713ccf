"""The tree interior-point solver (towkite.nmpc.tree_ip): its stage functions are the stacked NLP's, its
solutions meet the tolerance and equal the NLP's cost, it is deterministic, cached and checks its input; its C
library builds from its header and a generated unit, names its statuses, lays its workspace out in one block of the
size it states, and its struct mirror is checked field by field; its iterates are those recorded before the library
took that form, to the bit.

The closed-loop properties it shares with fatrop (constraints, non-anticipativity, η, agreement with plain
IPOPT, failures falling back) are tested for both solvers in tests/test_nmpc.py.
"""

from __future__ import annotations

import ctypes
import re
import subprocess
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import yaml

from conftest import REPO
from towkite import compiled
from towkite.nmpc.controller import MultiStageNMPC
from towkite.nmpc.problem import N_SCEN
from towkite.nmpc.settings import NMPCSettings
from towkite.nmpc.tree_ip import (
    CFLAGS,
    CSRC,
    MEM_ALIGN,
    N_XI,
    N_Z,
    SOLVED,
    STAGE_UNIT,
    SolveOptions,
    SolveStats,
    TreeIPSolver,
    _bind,
    check_mirror,
    library_sources,
    require_jacobian_structure,
    stacked_index,
    stage_functions,
)
from towkite.sim.control import Fallback, SolveStatus
from tree_ip_iterates import iterates_digests

N_TEST = 20
X_HAT = np.array([0.55, -0.15, 0.6])
PAPER = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "config.yaml").read_text())


@pytest.fixture(scope="module")
def settings():
    """The paper's settings at a short horizon."""
    return NMPCSettings.from_config(PAPER, horizon=N_TEST).with_solver("tree_ip")


def with_tree(settings: NMPCSettings, **changes) -> NMPCSettings:
    """``settings`` with tree_ip's options ``changes`` replaced."""
    return replace(settings, solver=replace(settings.solver, tree_ip=replace(settings.solver.tree_ip, **changes)))


def tree_solver(problem, settings: NMPCSettings, model) -> TreeIPSolver:
    """A tree_ip solver of ``problem`` with ``settings``' problem and tree_ip options."""
    return TreeIPSolver(problem, settings.problem, settings.solver.tree_ip, model)


@pytest.fixture(scope="module")
def ctrl(cache, model, settings):
    return MultiStageNMPC(model, settings, eta=0.0)


def test_stacked_index_is_a_permutation_of_the_stacked_vector(ctrl):
    idx = stacked_index(N_TEST)
    used = idx[idx >= 0]
    assert np.array_equal(np.sort(used), np.arange(ctrl.problem.layout.n_w))
    # exactly the stage-N inputs are absent (4 chains x [u, σ])
    assert np.sum(idx < 0) == N_SCEN * 2


def test_stage_functions_add_up_to_the_stacked_nlp(ctrl, model, settings):
    """Σ stage costs = the NLP cost, f = the stage dynamics, c = −(path row); H = ∇²(l + λᵀf − y c)
    (checked against finite differences of the gradient l + Jᵀλ − y ∇c)."""
    stage, value, term, _ = stage_functions(model, settings.problem)
    pr = ctrl.problem
    rng = np.random.default_rng(7)
    w = 0.5 + 0.3 * rng.uniform(-1, 1, pr.layout.n_w)
    eta = 1.5
    p = np.r_[0.6, 0.1, 0.2, 0.5, eta]
    f_nlp = float(ca.Function("f", [pr.nlp["x"], pr.nlp["p"]], [pr.nlp["f"]])(w, p))
    z = w[stacked_index(N_TEST).clip(min=0)].reshape(N_SCEN, N_TEST + 1, N_Z)
    total = 0.0
    for s, d in enumerate(settings.problem.scenarios):
        for k in range(N_TEST):
            f, cost, c = (np.asarray(o).ravel()
                          for o in value(z[s, k, :N_XI], z[s, k, N_XI:], d, [eta, float(k >= 1)]))
            total += cost[0]
            np.testing.assert_allclose(f[:3], np.asarray(pr.stages.dynamics(pr.layout.states(w)[k],
                                       pr.layout.inputs(w)[k])).ravel()[3 * s:3 * s + 3], atol=1e-12)
            assert f[3] == z[s, k, N_XI] and c.size == 1
        total += float(term(z[s, N_TEST], d)[0])
    assert total == pytest.approx(f_nlp, rel=1e-12)
    # the path rows of stage 1 in the stacked NLP: h_min + η − h − σ ≤ 0, i.e. −c
    path = np.asarray(pr.stages.path(pr.layout.states(w)[1], pr.layout.inputs(w)[1], eta)).ravel()
    for s, d in enumerate(settings.problem.scenarios):
        c = float(value(z[s, 1, :N_XI], z[s, 1, N_XI:], d, [eta, 1.0])[2])
        assert c == pytest.approx(-path[s], abs=1e-9)
    # Hessian of the stage Lagrangian against finite differences of its gradient
    s, k, lam, y = 2, 3, rng.normal(size=N_XI), 0.8
    par = [eta, 1.0]

    def lagrangian_gradient(zz):
        out = stage(zz[:N_XI], zz[N_XI:], settings.problem.scenarios[s], par, lam, y)
        J, gl, gc = (np.asarray(out[i]) for i in (1, 3, 5))
        return gl.ravel() + J.T @ lam - y * gc.ravel()

    z0 = z[s, k].copy()
    H = np.asarray(stage(z0[:N_XI], z0[N_XI:], settings.problem.scenarios[s], par, lam, y)[6])
    step = 1e-6
    fd = np.column_stack([(lagrangian_gradient(z0 + step * e) - lagrangian_gradient(z0 - step * e)) / (2 * step)
                          for e in np.eye(N_Z)])
    np.testing.assert_allclose(H, fd, atol=1e-5 * max(1.0, np.abs(H).max()))


def test_solution_meets_the_tolerance_and_reports_the_nlp_cost(ctrl, settings):
    pr = ctrl.problem
    w, status, stats = ctrl.solve(X_HAT, 0.2, ctrl.cold_guess(X_HAT, 0.2))
    assert status == "ok" and stats["return_status"] == "Solve_Succeeded"
    assert stats["kkt_error"] <= settings.solver.tree_ip.tol
    assert 0 < stats["iter_count"] < settings.solver.tree_ip.max_iter
    f_nlp = float(ca.Function("f", [pr.nlp["x"], pr.nlp["p"]], [pr.nlp["f"]])(w, np.r_[X_HAT, 0.2, ctrl.eta]))
    assert stats["objective"] == pytest.approx(f_nlp, rel=1e-10)


def test_solves_are_deterministic(cache, model, settings, ctrl):
    guess = ctrl.cold_guess(X_HAT, -0.1)
    w1 = ctrl.solve(X_HAT, -0.1, guess)[0]
    w2 = ctrl.solve(X_HAT, -0.1, guess)[0]
    other = MultiStageNMPC(model, settings, eta=0.0)
    w3 = other.solve(X_HAT, -0.1, guess)[0]
    assert np.array_equal(w1, w2) and np.array_equal(w1, w3)


def test_warm_start_from_the_shifted_plan_needs_fewer_iterations(ctrl):
    x, u = X_HAT, 0.0
    w, status, cold = ctrl.solve(x, u, ctrl.cold_guess(x, u))
    assert status == "ok"
    u0 = float(w[ctrl.problem.layout.u_slice(0)][0])
    x_next = np.asarray(ctrl.problem.stages.dynamics(ctrl.problem.layout.states(w)[0],
                                                        ctrl.problem.layout.inputs(w)[0])).ravel()[:3]
    _, status, warm = ctrl.solve(x_next, u0, ctrl.shifted_guess(w, x_next, u0))
    assert status == "ok" and warm["iter_count"] < cold["iter_count"]


def test_other_bounds_are_refused(ctrl):
    pr = ctrl.problem
    lbx = pr.lbw.copy()
    lbx[ctrl.problem.layout.u_slice(0).start] -= 1.0  # u^1_0 >= -11 instead of -10
    with pytest.raises(ValueError, match="lbx differs"):
        ctrl.solver(x0=ctrl.cold_guess(X_HAT, 0.0), p=np.r_[X_HAT, 0.0, 0.0], lbx=lbx, ubx=pr.ubw, lbg=pr.lbg,
                    ubg=pr.ubg)


def test_library_is_compiled_once_per_formulation(cache, model, settings, ctrl):
    count = compiled.COMPILE_COUNT
    again = tree_solver(ctrl.problem, settings, model)
    assert again.library.path == ctrl.library.path and not again.library.compiled
    assert compiled.COMPILE_COUNT == count
    assert ctrl.library.path.parent.parent == cache
    changed = MultiStageNMPC(model, settings.with_problem(w_u=0.6), eta=0.0)
    assert changed.library.key != ctrl.library.key


def test_settings_and_environment_errors_name_the_fix(cache, model, settings, monkeypatch):
    with pytest.raises(ValueError, match="tree_ip, fatrop, ipopt"):
        settings.with_solver("qpoases")
    monkeypatch.setattr(compiled, "compiler", lambda: None)
    with pytest.raises(RuntimeError, match="tree_ip needs a C compiler"):
        MultiStageNMPC(model, settings, eta=0.0)


def test_status_names_come_from_the_c_table(ctrl, model, settings):
    assert ctrl.solver.status_names == {0: "Solve_Succeeded", 1: "Maximum_Iterations_Exceeded",
                                        2: "Line_Search_Failed", 3: "Non_Finite_Or_Singular", 4: "Invalid_Horizon",
                                        5: "Invalid_Options", 6: "Misaligned_Memory"}
    assert ctrl.solver.status_names[SOLVED] == "Solve_Succeeded"
    lib = _bind(ctrl.library.path)
    assert lib.tip_status_name(len(ctrl.solver.status_names)) is None and lib.tip_status_name(-1) is None
    limited = tree_solver(ctrl.problem, with_tree(settings, max_iter=1), model)
    pr = ctrl.problem
    limited(x0=ctrl.cold_guess(X_HAT, 0.0), p=np.r_[X_HAT, 0.0, 0.0], lbx=pr.lbw, ubx=pr.ubw, lbg=pr.lbg, ubg=pr.ubg)
    stats = limited.stats()
    assert stats["return_status"] == "Maximum_Iterations_Exceeded" and not stats["success"]
    assert stats["iter_count"] == 1


def _block(size: int) -> tuple[np.ndarray, int]:
    """A byte block of ``size`` bytes and :data:`MEM_ALIGN` more, and the first aligned address in it."""
    block = np.zeros(size + MEM_ALIGN, dtype=np.uint8)
    return block, block.ctypes.data + (-block.ctypes.data % MEM_ALIGN)


def test_workspace_creation_reports_its_failures(ctrl):
    lib, names = _bind(ctrl.library.path), ctrl.solver.status_names
    ws = ctypes.c_void_p(1)
    block, start = _block(lib.tip_memsize(N_TEST, 10))
    assert names[lib.tip_create(0, 10, ctypes.c_void_p(start), ctypes.byref(ws))] == "Invalid_Horizon" and not ws
    assert names[lib.tip_create(N_TEST, -1, ctypes.c_void_p(start), ctypes.byref(ws))] == "Invalid_Options"
    assert names[lib.tip_create(N_TEST, 10, ctypes.c_void_p(start + 8), ctypes.byref(ws))] == "Misaligned_Memory"
    assert lib.tip_memsize(0, 10) == 0 and lib.tip_memsize(N_TEST, -1) == 0 and lib.tip_memsize(10**7, 10) == 0
    assert lib.tip_create(N_TEST, 10, ctypes.c_void_p(start), ctypes.byref(ws)) == SOLVED and ws.value == start


def test_the_workspace_is_one_block_of_the_size_it_states(cache, model, ctrl):
    """``tip_memsize`` grows with the horizon (the stage arrays) and with ``max_iter`` (the filter, two doubles per
    iteration); a solver laid out in exactly that many bytes, followed by guard bytes, solves without touching them;
    options out of their ranges, or more iterations than the workspace has room for, are refused."""
    lib = _bind(ctrl.library.path)
    per_iteration = lib.tip_memsize(N_TEST, 2000) - lib.tip_memsize(N_TEST, 1000)
    assert 16 * 1000 <= per_iteration <= 16 * 1000 + MEM_ALIGN
    assert lib.tip_memsize(2 * N_TEST, 10) > lib.tip_memsize(N_TEST, 10)
    size = lib.tip_memsize(N_TEST, 200)
    block = np.full(size + 2 * MEM_ALIGN + 4096, 0xA5, dtype=np.uint8)
    start = -block.ctypes.data % MEM_ALIGN
    ws = ctypes.c_void_p()
    assert lib.tip_create(N_TEST, 200, ctypes.c_void_p(block.ctypes.data + start), ctypes.byref(ws)) == SOLVED
    tree = ctrl.solver
    z = np.zeros_like(tree._z)
    w0 = np.asarray(ctrl.cold_guess(X_HAT, 0.0), dtype=float).ravel()
    z[tree._used] = w0[tree._source]
    z3 = z.reshape(N_SCEN, N_TEST + 1, N_Z)
    z3[:, 0, :3], z3[:, 0, 3] = X_HAT, 0.0
    stats = SolveStats()
    code = lib.tip_solve(ws, z, ctypes.byref(tree._data), ctypes.byref(tree._options), ctypes.byref(stats))
    assert code == SOLVED and stats.iterations > 5
    assert np.all(block[start + size:] == 0xA5) and np.all(block[:start] == 0xA5)
    before = z.copy()
    # options out of their ranges (tree_ip.h), among them those that would never end the inertia correction or the
    # line search, and more iterations than the workspace has room for: refused, the guess untouched
    for name, value in (("max_iter", 201), ("perturb_inc_fact", 1.0), ("first_hessian_perturbation", float("nan")),
                        ("alpha_min_floor", 0.0), ("kappa_sigma", 4.0), ("tau_min", 1.0), ("tol", -1e-6)):
        asking = SolveOptions.from_buffer_copy(tree._options)
        setattr(asking, name, value)
        code = lib.tip_solve(ws, z, ctypes.byref(tree._data), ctypes.byref(asking), ctypes.byref(stats))
        assert tree.status_names[code] == "Invalid_Options" and stats.status == code, name
        assert np.array_equal(z, before), name


def test_a_solve_may_take_many_iterations_with_its_filter_sized_for_them(cache, model, settings):
    """A workspace for 10,000 iterations (the schema's bound of ``max_iter``) has a filter of 10,000 entries, and
    solves as one for the config's 200. (That the filter never overflows is structural: a line search adds at most one
    entry, a solve makes at most ``max_iter`` of them, and tip_solve refuses more than the workspace's; the filter of
    a fixed 512 entries it replaces stopped growing silently, which no solve of at most 512 iterations could reach.)"""
    pr_settings = with_tree(settings, max_iter=10_000)
    wide = MultiStageNMPC(model, pr_settings, eta=0.0)
    narrow = MultiStageNMPC(model, settings, eta=0.0)
    assert wide.solver.workspace.bytes > narrow.solver.workspace.bytes + 16 * 9_000
    a, b = wide.control(X_HAT, 0.0), narrow.control(X_HAT, 0.0)
    assert wide.solver.stats()["success"] and narrow.solver.stats()["success"] and a.status == b.status
    assert a.u == b.u and wide.solver.stats() == narrow.solver.stats()


def test_the_options_default_to_ipopts_and_the_caller_sets_its_four(ctrl, settings):
    lib = _bind(ctrl.library.path)
    defaults = SolveOptions()
    lib.tip_default_options(ctypes.byref(defaults))
    assert (defaults.tol, defaults.mu_init, defaults.bound_push, defaults.max_iter) == (1e-8, 0.1, 1e-2, 3000)
    assert (defaults.mu_linear_decrease_factor, defaults.mu_superlinear_decrease_power, defaults.kappa_sigma,
            defaults.tau_min, defaults.s_phi, defaults.s_theta) == (0.2, 1.5, 1e10, 0.99, 2.3, 1.1)
    ours = ctrl.solver._options
    assert (ours.tol, ours.mu_init, ours.bound_push, ours.max_iter) == (
        settings.solver.tree_ip.tol, settings.solver.tree_ip.mu_init, settings.solver.tree_ip.bound_push,
        settings.solver.tree_ip.max_iter)
    assert ours.gamma_theta == defaults.gamma_theta and ours.perturb_inc_fact == defaults.perturb_inc_fact


def test_the_struct_mirrors_are_checked_field_by_field(ctrl):
    """The library's layout table (name, type, offset, size of every field) against the ctypes mirrors: ours pass; a
    mirror with two int fields swapped, a double taken for an int, or a field missing does not (the same total size
    in the first two, which a size check alone would pass)."""
    lib = _bind(ctrl.library.path)
    fields = list(SolveStats._fields_)
    i, j = fields.index(("inertia_corrections", ctypes.c_int)), fields.index(("backtracks", ctypes.c_int))
    fields[i], fields[j] = fields[j], fields[i]
    swapped = type("SwappedStats", (ctypes.Structure,), {"_fields_": fields})
    assert ctypes.sizeof(swapped) == ctypes.sizeof(SolveStats)
    with pytest.raises(RuntimeError, match=r"SwappedStats does not mirror.*backtracks"):
        check_mirror(lib, 2, swapped)
    options = [(n, ctypes.c_int if n == "delta" else t) for n, t in SolveOptions._fields_]
    with pytest.raises(RuntimeError, match="does not mirror"):
        check_mirror(lib, 1, type("IntDelta", (ctypes.Structure,), {"_fields_": options}))
    with pytest.raises(RuntimeError, match="does not mirror"):
        check_mirror(lib, 1, type("Short", (ctypes.Structure,), {"_fields_": SolveOptions._fields_[:-1]}))
    with pytest.raises(RuntimeError, match="no struct 3"):
        check_mirror(lib, 3, SolveStats)


def test_the_library_is_its_header_its_algorithm_and_a_generated_unit(model, settings, tmp_path):
    """The generated unit holds the four lane functions and nothing of CasADi's, compiled against the header; the
    header declares every function the library exports; no libm name is redefined by a macro."""
    sources = library_sources(model, settings.problem)
    assert sorted(sources) == sorted(["tree_ip.h", "tip_math.h", "tree_ip.c", STAGE_UNIT])
    unit = sources[STAGE_UNIT]
    assert unit.count('#include "tree_ip.h"') == 1 and "casadi" not in unit.lower()
    for name in ("ts_stage_lanes", "ts_val_lanes", "ts_term_lanes", "ts_tval_lanes"):
        assert f"void {name}(" in unit and f"TIP_EXPORT void {name}(" in sources["tree_ip.h"]
    for text in sources.values():
        for libm in ("sin", "cos", "sqrt", "tan", "exp", "log", "pow"):
            assert f"#define {libm} " not in text
    library = compiled.compile_library(sources, CFLAGS, tmp_path).path
    proc = subprocess.run(["nm", "-D", "--defined-only", str(library)], capture_output=True, text=True, check=True)
    exported = {line.split()[-1] for line in proc.stdout.splitlines() if line.split()[-2:-1] in (["T"], ["i"])}
    header = (CSRC / "tree_ip.h").read_text()
    undeclared = sorted(name for name in exported if not re.search(rf"\bTIP_EXPORT [^;]*\b{name}\(", header))
    assert len(exported) >= 17 and not undeclared, undeclared


@pytest.fixture(scope="module")
def closed_loop_states(ctrl, model):
    """Eight warm-started steps of ``make bench``'s nominal closed loop at N = 20: (x̂, u_prev, guess, u0, f) each."""
    from towkite.tools.bench_nmpc import run_fast

    config = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "config.yaml").read_text())
    return run_fast(model, ctrl.settings, config, 8), config


@pytest.mark.parametrize(("mu_init", "warm_start"), [(None, "primal"), (0.1, "primal"), (None, "primal_dual")])
def test_agrees_with_ipopt_from_the_same_guess_on_benchmark_states(cache, model, ctrl, closed_loop_states, mu_init,
                                                                  warm_start):
    """On the benchmark's closed-loop states, IPOPT from tree_ip's guess: where both reach the same minimum
    (|Δf| ≤ SAME_MINIMUM_DF), |Δu0| ≤ 1e-3; tree_ip's KKT error is at the tolerance on every state (the config's
    ``mu_init`` and IPOPT's 0.1; with ``primal_dual`` every state after the first starts from the multipliers of
    the one before, as in closed loop)."""
    from towkite.nmpc.solver import create_solver
    from towkite.tools.bench_nmpc import SAME_MINIMUM_DF

    rec, _ = closed_loop_states
    settings = with_tree(ctrl.settings, warm_start=warm_start)
    settings = settings if mu_init is None else with_tree(settings, mu_init=mu_init)
    tree = tree_solver(ctrl.problem, settings, model)
    ipopt, _ = create_solver(ctrl.problem, settings.with_solver("ipopt"), model, name="test_ipopt")
    pr = ctrl.problem
    cost = ca.Function("f", [pr.nlp["x"], pr.nlp["p"]], [pr.nlp["f"]])
    i0, same = pr.layout.u_slice(0).start, 0
    assert len(rec["cases"]) == 8
    for i, (x, u_prev, guess, _, _) in enumerate(rec["cases"]):
        p = np.r_[x, u_prev, 0.0]
        tree.warm_duals_next = True
        w_tree = np.asarray(tree(x0=guess, p=p, lbx=pr.lbw, ubx=pr.ubw, lbg=pr.lbg, ubg=pr.ubg)["x"]).ravel()
        stats = tree.stats()
        assert stats["success"] and stats["kkt_error"] <= settings.solver.tree_ip.tol
        assert stats["warm_duals"] == (warm_start == "primal_dual" and i > 0)
        w_ref = np.asarray(ipopt(x0=guess, p=p, lbx=pr.lbw, ubx=pr.ubw, lbg=pr.lbg, ubg=pr.ubg)["x"]).ravel()
        assert ipopt.stats()["success"]
        if abs(float(cost(w_tree, p)) - float(cost(w_ref, p))) <= SAME_MINIMUM_DF:
            same += 1
            assert abs(w_tree[i0] - w_ref[i0]) <= 1e-3
    assert same >= len(rec["cases"]) // 2


def test_a_closed_loop_is_identical_across_reruns(cache, model, ctrl, closed_loop_states):
    """A fresh controller flying the same closed loop computes the same inputs, iterations and plans, bit for bit."""
    from towkite.tools.bench_nmpc import run_fast

    first, config = closed_loop_states
    again = run_fast(model, ctrl.settings, config, 8)
    assert again["iterations"] == first["iterations"] and again["status"] == first["status"]
    for a, b in zip(first["cases"], again["cases"], strict=True):
        assert np.array_equal(a[2], b[2]) and a[3] == b[3] and a[4] == b[4]
    assert np.array_equal(first["controller"].last_solution, again["controller"].last_solution)


def _replayed(tree: TreeIPSolver, ctrl: MultiStageNMPC, cases: list) -> list[tuple[np.ndarray, dict]]:
    """Each case solved in turn from its guess, each asking for the stored multipliers; (solution, stats) each."""
    pr, out = ctrl.problem, []
    for x, u_prev, guess, _, _ in cases:
        tree.warm_duals_next = True
        w = np.asarray(tree(x0=guess, p=np.r_[x, u_prev, 0.0], lbx=pr.lbw, ubx=pr.ubw, lbg=pr.lbg,
                            ubg=pr.ubg)["x"]).ravel()
        out.append((w, tree.stats()))
    return out


def test_warm_multipliers_shorten_the_first_barrier_problem(cache, model, ctrl, closed_loop_states):
    """The benchmark's warm guesses solved in turn: the first solve, with no multipliers stored, is the primal one bit
    for bit; after it, ``primal_dual`` spends fewer iterations at ``mu_init`` and fewer in all."""
    rec, _ = closed_loop_states
    runs = {ws: _replayed(tree_solver(ctrl.problem, with_tree(ctrl.settings, warm_start=ws), model), ctrl, rec["cases"])
            for ws in ("primal", "primal_dual")}
    (w_p, st_p), (w_d, st_d) = runs["primal"][0], runs["primal_dual"][0]
    assert np.array_equal(w_p, w_d) and st_p["iter_count"] == st_d["iter_count"] and not st_d["warm_duals"]
    first = {ws: sum(st["mu_init_iterations"] for _, st in r[1:]) for ws, r in runs.items()}
    total = {ws: sum(st["iter_count"] for _, st in r[1:]) for ws, r in runs.items()}
    assert all(st["warm_duals"] and st["success"] for _, st in runs["primal_dual"][1:])
    assert first["primal_dual"] < first["primal"] and total["primal_dual"] < total["primal"], (first, total)


#: :func:`tree_ip_iterates.iterates_digests` recorded on commit 1717c23, the last library of one C file with the
#: scalar stage evaluation, the chain-by-chain Riccati step and values-only trials beside the production path (record
#: again with ``python tests/tree_ip_iterates.py`` only for a change meant to move the iterates, and say so).
RECORDED_ITERATES = {
    "closed_loop": "15319d7be7441ec6ac74684132ce20010c384efaf73907ef92b05525eee12392",
    "primal": "2e1ab6ff0a587f12c661358ac511106bc6a2f31e18571e0e89aa6f702fb181fb",
    "primal_dual": "46e2df7a8d687bbb6276bdbcae9fdf9fb3bb340f56a43f5b5af641d4f5ae06a3",
}


def test_the_iterates_are_those_recorded_before_the_library_took_its_form(cache, model, settings):
    assert iterates_digests(model, settings) == RECORDED_ITERATES


@pytest.mark.parametrize("warm_start", ["primal", "primal_dual"])
def test_derivatives_of_the_accepted_trial_are_reused(cache, model, ctrl, closed_loop_states, warm_start):
    """The benchmark's warm guesses solved in turn: only the backtracked trials (and the initial slacks) are evaluated
    for their values alone, and the derivatives once per iteration plus where a first trial was rejected."""
    rec, _ = closed_loop_states
    tree = tree_solver(ctrl.problem, with_tree(ctrl.settings, warm_start=warm_start), model)
    for _, st in _replayed(tree, ctrl, rec["cases"]):
        iters, backtracks = st["iter_count"], st["backtracks"]
        assert st["success"] and st["value_passes"] == 1 + backtracks
        assert iters + 1 <= st["derivative_passes"] <= iters + 1 + backtracks


#: The reference the lane functions are compared with: CasADi's own scalar C code of the four stage functions, with
#: the library's scalar sin and cos (tip_math.h) in place of libm's. The library evaluated stages this way, a call per
#: stage and chain, until the lanes replaced it; the lane code claims each lane's numbers are this code's.
_SCALAR_REFERENCE_PRELUDE = """#include "tip_math.h"
#define sin tip_sin
#define cos tip_cos
"""


@pytest.fixture(scope="module")
def scalar_reference(model, settings, tmp_path_factory):
    functions = stage_functions(model, settings.problem)
    gen = ca.CodeGenerator("reference.c", {"with_header": False, "verbose": False})
    for fn in functions:
        gen.add(fn)
    sources = {name: text for name, text in library_sources(model, settings.problem).items() if name.endswith(".h")}
    sources["reference.c"] = _SCALAR_REFERENCE_PRELUDE + gen.dump()
    path = compiled.compile_library(sources, CFLAGS, tmp_path_factory.mktemp("reference")).path
    return functions, {fn.name(): ca.external(fn.name(), str(path)) for fn in functions}


def _lane_outputs(lib: ctypes.CDLL, fn: ca.Function, inputs: list[list[np.ndarray]]) -> list[list[np.ndarray]]:
    """``<fn>_lanes`` of the library on four chains' inputs: every output of every chain."""
    arg_bufs = [np.ascontiguousarray(v, dtype=float) for chain in inputs for v in chain]
    res_bufs = [np.full(fn.nnz_out(j), np.nan) for _ in inputs for j in range(fn.n_out())]
    ptr = ctypes.POINTER(ctypes.c_double)
    arg = (ptr * len(arg_bufs))(*(b.ctypes.data_as(ptr) for b in arg_bufs))
    res = (ptr * len(res_bufs))(*(b.ctypes.data_as(ptr) for b in res_bufs))
    getattr(lib, f"{fn.name()}_lanes")(arg, res)
    return [res_bufs[c * fn.n_out():(c + 1) * fn.n_out()] for c in range(len(inputs))]


def test_each_lane_of_the_stage_functions_is_the_scalar_reference_to_the_bit(ctrl, scalar_reference):
    """Fifty draws of four chains each, in and beyond the states' bounds: every output of every lane of the four
    library functions equals the scalar reference's, bit for bit."""
    functions, reference = scalar_reference
    lib = ctypes.CDLL(str(ctrl.library.path))
    rng = np.random.default_rng(5)

    def chain_state(n: int) -> np.ndarray:  # (θ, φ, ψ) over and beyond their bounds, then u_prev (and u, σ)
        return np.r_[rng.uniform([0.1, -1.2, -3.5], [1.6, 1.2, 3.5]), rng.uniform(-12.0, 12.0, n - 3)]

    def draw(fn: ca.Function) -> list[np.ndarray]:  # the inputs of stage_functions' signatures
        scenario = np.r_[rng.uniform(4.0, 6.0), rng.uniform(6.0, 12.0)]
        if fn.name() in ("ts_term", "ts_tval"):
            return [chain_state(N_Z), scenario]
        args = [chain_state(N_XI), np.r_[rng.uniform(-10.0, 10.0), rng.uniform(-5.0, 5.0)], scenario,
                np.r_[rng.uniform(0.0, 8.0), float(rng.integers(0, 2))]]
        return args + [rng.normal(0.0, 3.0, N_XI), rng.uniform(0.0, 5.0, 1)] if fn.name() == "ts_stage" else args

    for fn in functions:
        for _ in range(50):
            inputs = [draw(fn) for _ in range(N_SCEN)]
            lanes = _lane_outputs(lib, fn, inputs)
            for chain, args in enumerate(inputs):
                outs = reference[fn.name()].call(args)
                want = [np.asarray(o, dtype=float).ravel(order="F") for o in outs]
                for j, w in enumerate(want):
                    assert np.array_equal(lanes[chain][j].view(np.int64), w.view(np.int64)), (fn.name(), chain, j)


def test_stored_multipliers_are_kept_forgotten_and_restored(cache, model, ctrl, closed_loop_states):
    """A failed solve stores none; forgetting them makes the next solve the primal one; a state taken with
    ``warm_state`` and restored repeats a solve bit for bit; a state of another horizon is refused."""
    rec, _ = closed_loop_states
    settings = with_tree(ctrl.settings, warm_start="primal_dual")
    tree = tree_solver(ctrl.problem, settings, model)
    cases = rec["cases"]
    assert tree.warm_state() is None
    _replayed(tree, ctrl, cases[:1])
    state = tree.warm_state()
    assert state is not None and np.all(np.isfinite(state))
    (w1, st1), = _replayed(tree, ctrl, cases[1:2])
    tree.restore_warm_state(state)
    (w2, st2), = _replayed(tree, ctrl, cases[1:2])
    assert st1["warm_duals"] and np.array_equal(w1, w2) and st1["iter_count"] == st2["iter_count"]
    tree.restore_warm_state(None)
    (w3, st3), = _replayed(tree, ctrl, cases[1:2])
    plain = tree_solver(ctrl.problem, with_tree(settings, warm_start="primal"), model)
    (w4, _), = _replayed(plain, ctrl, cases[1:2])
    assert not st3["warm_duals"] and np.array_equal(w3, w4)
    failing = tree_solver(ctrl.problem, with_tree(settings, max_iter=2), model)
    _replayed(failing, ctrl, cases[:1])
    assert not failing.stats()["success"] and failing.warm_state() is None
    with pytest.raises(ValueError, match="another horizon"):
        tree.restore_warm_state(state[:-1])


def test_a_failed_solve_is_recorded_with_its_fallback(cache, model, settings):
    """A solve stopped by max_iter: the call reports the solver's status and the fallback it applied, the solver
    its iterations, and the next call starts cold."""
    failing = MultiStageNMPC(model, with_tree(settings, max_iter=2), eta=0.0)
    out = failing.control(X_HAT, 0.3)
    assert out.status is SolveStatus.MAXIMUM_ITERATIONS_EXCEEDED and out.fallback is Fallback.U_PREV and out.u == 0.3
    assert out.recorded_status == "Maximum_Iterations_Exceeded|fallback:u_prev"
    stats = failing.solver.stats()
    assert not stats["success"] and stats["iter_count"] == 2 and stats["kkt_error"] > settings.solver.tree_ip.tol
    assert failing._cold_next



def test_the_jacobian_structure_the_c_step_relies_on_is_checked():
    """f = [x_next(x, u), u] passes; x_next depending on u_prev or σ, or a u_prev row that is not u's, is refused."""
    z = ca.SX.sym("z", N_Z)
    x, u_prev, u, sigma = z[:3], z[3], z[4], z[5]
    require_jacobian_structure(ca.jacobian(ca.vertcat(ca.sin(x) * u, u), z))
    for f in (ca.vertcat(x * u_prev, u), ca.vertcat(x + sigma, u), ca.vertcat(x * u, 2 * u), ca.vertcat(x, u_prev)):
        with pytest.raises(RuntimeError, match=r"f = \[x_next\(x, u\), u\]"):
            require_jacobian_structure(ca.jacobian(f, z))


def test_the_benchmark_refuses_an_empty_baseline(tmp_path, capsys):
    """``bench_nmpc --agreement-states 0`` stops at once with a message, not with numpy's error on an empty array."""
    from towkite.tools import bench_nmpc

    with pytest.raises(SystemExit) as stop:
        bench_nmpc.main(["--config", str(REPO / "config" / "smoke.yaml"), "--out", str(tmp_path / "b.json"),
                         "--agreement-states", "0"])
    assert stop.value.code == 2
    assert "--agreement-states and --steps must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "b.json").exists()


def _clamped_multiplier(v: float, mu: float, s: float) -> float:
    """IPOPT's safeguard with its two divisions, as ``clamp_to`` in csrc/tree_ip.c computes it (numpy's float64
    operations are the same IEEE double operations)."""
    v, mu, s = np.float64(v), np.float64(mu), np.float64(s)
    with np.errstate(all="ignore"):  # s = 0 divides by zero in C too
        lo, hi = mu / (1e10 * s), 1e10 * mu / s
    a = v if v <= hi else hi
    return a if a >= lo else lo


def test_the_multiplier_safeguard_without_divisions_equals_the_clamp_to_the_bit(ctrl):
    lib = _bind(ctrl.library.path)
    rng = np.random.default_rng(7)
    mus = 10.0 ** rng.uniform(-6, 0, 3000)
    slacks = 10.0 ** rng.uniform(-12, 3, 3000)
    # products v·s spread across both thresholds (2e-10 mu and 5e9 mu) and far outside them
    ratios = np.concatenate([10.0 ** rng.uniform(-14, 14, 2000), 2e-10 * (1 + rng.uniform(-1e-14, 1e-14, 500)),
                             5e9 * (1 + rng.uniform(-1e-14, 1e-14, 500)), 1e-10 * (1 + rng.uniform(-1e-14, 1e-14, 500)),
                             1e10 * (1 + rng.uniform(-1e-14, 1e-14, 500))])
    ratios = rng.permutation(ratios)[:3000]
    cases = [(r * mu / s, mu, s) for r, mu, s in zip(ratios, mus, slacks)]
    for mu, s in zip(mus[:500], slacks[:500]):  # multipliers within a few units in the last place of either bound
        for bound in (mu / (1e10 * s), 1e10 * mu / s):
            cases += [(bound + k * np.spacing(bound), mu, s) for k in range(-3, 4)]
    cases += [(np.nan, 0.1, 1.0), (np.inf, 0.1, 1.0), (-1.0, 0.1, 1.0), (0.0, 0.1, 1.0), (1.0, 0.1, -1.0),
              (1.0, 0.1, 0.0), (1e300, 0.1, 1e300), (1e-300, 0.1, 1e-300), (5e-324, 1e-5, 1.0)]
    wrong = []
    for v, mu, s in cases:
        got, want = lib.tip_multiplier_safeguard(v, mu, s, 1e10), _clamped_multiplier(v, mu, s)
        if np.float64(got).tobytes() != np.float64(want).tobytes() and not (np.isnan(got) and np.isnan(want)):
            wrong.append((v, mu, s, got, want))
    assert not wrong, wrong[:5]


def _ulps(got: np.ndarray, exact: list) -> np.ndarray:
    """|got − exact| in units of the last place of the double nearest to exact (exact: mpmath numbers)."""
    import mpmath

    out = np.empty(len(got))
    for i, (g, e) in enumerate(zip(got, exact)):
        nearest = float(e)
        ulp = np.spacing(abs(nearest)) if nearest != 0.0 else 5e-324
        out[i] = float(abs(mpmath.mpf(float(g)) - e) / mpmath.mpf(ulp))
    return out


@pytest.fixture(scope="module")
def trig(ctrl):
    """The library's scalar and lane sincos (csrc/tip_math.h) as numpy functions."""
    lib = ctypes.CDLL(str(ctrl.library.path))
    dbl = ctypes.POINTER(ctypes.c_double)
    lib.tip_test_sincos.argtypes = [ctypes.c_double, dbl, dbl]
    lib.tip_test_lanes_sincos.argtypes = [dbl, dbl, dbl]

    def scalar(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s, c = np.empty(len(x)), np.empty(len(x))
        for i, v in enumerate(x):
            si, ci = ctypes.c_double(), ctypes.c_double()
            lib.tip_test_sincos(float(v), ctypes.byref(si), ctypes.byref(ci))
            s[i], c[i] = si.value, ci.value
        return s, c

    def lanes(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.ascontiguousarray(x, dtype=float).reshape(-1, N_SCEN)
        s, c = np.empty_like(x), np.empty_like(x)
        for row, srow, crow in zip(x, s, c):
            lib.tip_test_lanes_sincos(row.ctypes.data_as(dbl), srow.ctypes.data_as(dbl), crow.ctypes.data_as(dbl))
        return s.ravel(), c.ravel()

    return scalar, lanes


def _trig_arguments(rng: np.random.Generator) -> np.ndarray:
    """Angles of the NMPC's range, wider ones up to the reduction's limit, tiny ones, and doubles within a few units in
    the last place of multiples of π/2 (where the reduction cancels most)."""
    multiples = np.pi / 2 * np.concatenate([np.arange(1, 9), rng.integers(9, 600_000, 40)])
    near = (multiples[:, None] + np.arange(-3, 4)[None, :] * np.spacing(multiples)[:, None]).ravel()
    return np.concatenate([rng.uniform(-4, 4, 2000), rng.uniform(-1e6, 1e6, 400),
                           rng.choice([-1, 1], 400) * 10.0 ** rng.uniform(-300, 0, 400), near, -near,
                           [0.0, -0.0, 5e-324, np.pi / 4, -np.pi / 4, 1e6, -1e6]])


def test_the_library_sin_and_cos_are_within_one_unit_in_the_last_place(trig):
    import mpmath

    mpmath.mp.dps = 50
    x = _trig_arguments(np.random.default_rng(11))
    s, c = trig[0](x)
    exact_s = [mpmath.sin(mpmath.mpf(float(v))) for v in x]
    exact_c = [mpmath.cos(mpmath.mpf(float(v))) for v in x]
    err_s, err_c = _ulps(s, exact_s), _ulps(c, exact_c)
    # fdlibm's kernels: about 10 % of the results are not the nearest double, none is off by 1.5 units (1.28 at most
    # on these arguments, where the result lies just below a power of two; glibc's 0.56)
    assert err_s.max() < 1.5 and err_c.max() < 1.5, (x[err_s.argmax()], err_s.max(), x[err_c.argmax()], err_c.max())
    assert np.median(err_s) < 0.3 and np.median(err_c) < 0.3
    assert np.signbit(trig[0](np.array([-0.0]))[0][0]) and trig[0](np.array([-0.0]))[1][0] == 1.0


def test_the_library_sin_and_cos_in_lanes_equal_the_scalar_ones_to_the_bit(trig):
    rng = np.random.default_rng(12)
    x = _trig_arguments(rng)
    x = x[: len(x) // N_SCEN * N_SCEN]
    # groups with a lane outside the reduction's range (libm's values there), NaN and infinities
    odd = np.array([[0.3, 2e6, -1.0, np.nan], [np.inf, -np.inf, 1e300, -5.0], [1.0000001e6, 0.5, 2.5, -3.0]])
    x = np.concatenate([rng.permutation(x), odd.ravel()])
    scalar, lanes = trig[0](x), trig[1](x)
    for got, want in zip(lanes, scalar):
        assert np.array_equal(got.view(np.int64), want.view(np.int64))
    big = np.array([2e6, -1e300, np.inf, np.nan])
    s, c = trig[0](big)
    assert np.array_equal(s[:2], np.sin(big[:2])) and np.array_equal(c[:2], np.cos(big[:2]))
    assert np.isnan(s[2:]).all() and np.isnan(c[2:]).all()
