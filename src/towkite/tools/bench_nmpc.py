"""Benchmark of the multi-stage NMPC solve: solve times, iterations and agreement, written to a JSON file.

One run measures, on the problem of the config (its ``nmpc.horizon`` unless ``--horizon``):

* the configured solver (``nmpc_solver.name``, tree_ip by default) over ``--steps`` consecutive warm-started
  closed-loop steps: nominal plant (:class:`towkite.sim.plant.KitePlant`, E0 = 5, constant v0 = 10 m/s),
  full-state feedback, zero-order hold over t_c; the first (cold) call is excluded from the figures;
* two references from the same warm guesses at the first ``--agreement-states`` closed-loop states: the
  plain baseline (IPOPT on the SX-expanded NLP, its default options as in :func:`towkite.nmpc.solver.ipopt_solver`)
  and fatrop on its compiled NLP library (when the configured solver is another), with the largest
  |u0 difference| to the configured solver there (same NLP, same guess);
* do-mpc 5.1 on the same model, horizon, four scenarios (robust horizon 1), cost and soft height
  constraint with its default collocation, over ``--dompc-steps`` closed-loop steps (a speed reference);
* the compile time of the solver's library (fresh, in a temporary cache) and machine information.

Usage (``make bench`` runs it on the paper config)::

    python -m towkite.tools.bench_nmpc --config config/config.yaml --out nmpc.json
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import casadi as ca
import numpy as np

from towkite.artifacts import write_json_atomic
from towkite.campaign import kite_model
from towkite.config_yaml import load_config_file
from towkite.embedded.targets import meets_targets
from towkite.model import STATE_LOWER, STATE_UPPER, KiteModel
from towkite.nmpc.controller import MultiStageNMPC, solve_status
from towkite.nmpc.problem import NMPCProblem
from towkite.nmpc.settings import NMPCSettings
from towkite.nmpc.solver import create_solver, solver_library
from towkite.provenance import machine_info, package_versions
from towkite.sim.control import OK_STATUSES
from towkite.sim.plant import KitePlant, Wind

X_START = np.array([0.6, 0.1, 0.3])  # [rad], inside the initial-state box of the draws (config draws.theta0 ...)
E0_NOMINAL, V0_NOMINAL = 5.0, 10.0
#: Two solves reached the same local minimum when their objectives differ by at most this (cost units).
SAME_MINIMUM_DF = 1e-2
#: What the paper problem's solve should reach on a 2-core laptop
#: (docs/measurements.md#2026-12-18-the-four-chains-in-simd-lanes): median and mean wall time per closed-loop
#: solve [s], speed-ups over fatrop and do-mpc measured in the same run, and |Δu₀| against the references where
#: both reach the same minimum.
TARGETS = {"median_s": 0.003, "mean_s": 0.004, "speedup_vs_fatrop": 7.0, "speedup_vs_dompc": 50.0,
           "agreement_max_abs_du": 1e-3}
#: The targets ``meets_targets`` checks (the agreement is reported per state, not as one figure), and the speed-ups
#: among them, which are lower bounds.
SPEED_TARGETS = {key: value for key, value in TARGETS.items() if key != "agreement_max_abs_du"}
SPEEDUPS = ("speedup_vs_fatrop", "speedup_vs_dompc")


def _stats(seconds: list[float]) -> dict:
    a = np.asarray(seconds, dtype=float)
    return {"median_s": float(np.median(a)), "mean_s": float(a.mean()), "p95_s": float(np.percentile(a, 95)),
            "max_s": float(a.max()), "n": int(a.size)}


def nominal_plant(model: KiteModel, config: dict) -> tuple[KitePlant, int]:
    """The plant at E0 = 5, v0 = 10 m/s and the number of plant steps per controller step."""
    t_e = float(config["sim"]["t_e"])
    t_c = float(config["nmpc"]["t_c"])
    per = int(round(t_c / t_e))
    if abs(per * t_e - t_c) > 1e-9:
        raise ValueError(f"nmpc.t_c = {t_c} must be a multiple of sim.t_e = {t_e}")
    plant = KitePlant(model, t_e, int(config["sim"]["plant_substeps"]), E0_NOMINAL,
                      Wind(v_m=V0_NOMINAL, v_A=0.0, v_f=0.0, v_off=0.0))
    return plant, per


def _objective(ctrl: MultiStageNMPC, x: np.ndarray, u_prev: float, w: np.ndarray) -> float:
    """Cost of the plan ``w`` in the NLP at (x̂, u_prev)."""
    if not hasattr(ctrl, "_bench_cost"):
        nlp = ctrl.problem.nlp
        ctrl._bench_cost = ca.Function("bench_cost", [nlp["x"], nlp["p"]], [nlp["f"]])
    return float(ctrl._bench_cost(w, np.r_[x, u_prev, ctrl.eta]))


def run_fast(model: KiteModel, settings: NMPCSettings, config: dict, steps: int) -> dict:
    """Closed loop with the fast solver; records timings, iterations, statuses and the (state, guess) pairs."""
    ctrl = MultiStageNMPC(model, settings, eta=0.0)
    plant, per = nominal_plant(model, config)
    x, u_prev, k = X_START.copy(), 0.0, 0
    rec = {"solve_s": [], "iterations": [], "status": [], "cases": []}
    for i in range(steps + 1):  # call 0 is the cold start
        x_wrapped = x.copy()
        x_wrapped[2] = (x_wrapped[2] + np.pi) % (2 * np.pi) - np.pi
        warm = ctrl._previous is not None
        guess = ctrl.shifted_guess(ctrl._previous, x_wrapped, u_prev) if warm else None
        out = ctrl.control(x, u_prev)
        st = ctrl.solver.stats()
        if i > 0:
            rec["solve_s"].append(out.solve_s)
            rec["iterations"].append(int(st.get("iter_count", -1)))
            rec["status"].append(out.status)
            if warm and out.status in OK_STATUSES:
                u0 = float(ctrl.last_solution[ctrl.problem.layout.u_slice(0)][0])
                f = _objective(ctrl, x_wrapped, u_prev, ctrl.last_solution)
                rec["cases"].append((x_wrapped, u_prev, guess, u0, f))
        for _ in range(per):
            x = plant.step(x, out.u, k)
            k += 1
        u_prev = out.u
    rec["controller"] = ctrl
    return rec


def run_baseline(model: KiteModel, settings: NMPCSettings, ctrl: MultiStageNMPC, cases: list,
                 solver_name: str) -> dict:
    """A reference solver (``solver_name``: plain IPOPT, or fatrop) on the same NLP from the same guesses; timings
    and |Δu0| against the fast solver."""
    reference = settings.with_solver(solver_name)
    solver, _ = create_solver(ctrl.problem, reference, model, name=f"baseline_{solver_name}")
    pr = ctrl.problem
    seconds, du, iters, statuses, df = [], [], [], [], []
    for x, u_prev, guess, u0_fast, f_fast in cases:
        p = np.r_[x, u_prev, ctrl.eta]
        start = time.perf_counter()
        res = solver(x0=guess, p=p, lbx=pr.lbw, ubx=pr.ubw, lbg=pr.lbg, ubg=pr.ubg)
        seconds.append(time.perf_counter() - start)
        st = solver.stats()
        statuses.append(solve_status(st, reference.solver.max_iter))
        iters.append(int(st.get("iter_count", -1)))
        u0 = float(np.asarray(res["x"]).ravel()[pr.layout.u_slice(0)][0])
        du.append(abs(u0 - u0_fast))
        df.append(float(res["f"]) - f_fast)
    return {"seconds": seconds, "du": du, "iterations": iters, "status": statuses, "df": df}


def run_dompc(model: KiteModel, ocp: NMPCProblem, config: dict, steps: int, eta: float) -> dict:
    """do-mpc on the same problem at backoff ``eta`` [m] (its default orthogonal collocation), closed loop, per-step
    wall time."""
    import do_mpc  # the optional extra "bench"

    m = do_mpc.model.Model("continuous")
    th = m.set_variable("_x", "theta")
    ph = m.set_variable("_x", "phi")
    ps = m.set_variable("_x", "psi")
    u = m.set_variable("_u", "u")
    E0 = m.set_variable("_p", "E0")
    v0 = m.set_variable("_p", "v0")
    xs = ca.vertcat(th, ph, ps)
    rhs = model.ode(xs, u, E0, v0)
    m.set_rhs("theta", rhs[0])
    m.set_rhs("phi", rhs[1])
    m.set_rhs("psi", rhs[2])
    m.set_expression("T_F", model.thrust(xs, u, E0, v0))
    m.set_expression("height", model.height(xs))
    m.setup()
    mpc = do_mpc.controller.MPC(m)
    mpc.settings.n_horizon = ocp.horizon
    mpc.settings.t_step = ocp.t_c
    mpc.settings.n_robust = 1
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
    mpc.set_objective(lterm=-ocp.w_F * m.aux["T_F"], mterm=ca.DM(0))
    mpc.set_rterm(u=ocp.w_u)
    for i, name in enumerate(("theta", "phi", "psi")):
        mpc.bounds["lower", "_x", name] = STATE_LOWER[i]
        mpc.bounds["upper", "_x", name] = STATE_UPPER[i]
    mpc.bounds["lower", "_u", "u"] = -model.params.u_max
    mpc.bounds["upper", "_u", "u"] = model.params.u_max
    mpc.set_nl_cons("height", -m.aux["height"], ub=-(model.params.h_min + eta), soft_constraint=True,
                    penalty_term_cons=ocp.w_s)
    mpc.set_uncertainty_values(E0=np.array(ocp.E0_scenarios), v0=np.array(ocp.v0_scenarios))
    mpc.setup()
    plant, per = nominal_plant(model, config)
    x, k = X_START.copy(), 0
    mpc.x0 = x
    mpc.set_initial_guess()
    seconds, statuses = [], []
    for i in range(steps + 1):
        start = time.perf_counter()
        u = float(np.asarray(mpc.make_step(x.reshape(-1, 1))).ravel()[0])
        if i > 0:
            seconds.append(time.perf_counter() - start)
            statuses.append(str(mpc.solver_stats.get("return_status", "")))
        for _ in range(per):
            x = plant.step(x, u, k)
            k += 1
    return {"seconds": seconds, "status": statuses}


def _same_min_max(base: dict) -> float | None:
    """Largest |Δu0| over the states where both solvers reached the same local minimum.

    Same minimum: objectives within :data:`SAME_MINIMUM_DF` (docs/measurements.md#2026-12-13-fatrop-settings
    explains the margin).
    """
    du, df = np.asarray(base["du"]), np.asarray(base["df"])
    same = np.abs(df) <= SAME_MINIMUM_DF
    return float(du[same].max()) if same.any() else None


def fresh_compile_seconds(model: KiteModel, settings: NMPCSettings) -> dict:
    """Code generation and compile time of the library the configured solver runs on, in an empty temporary cache."""
    with tempfile.TemporaryDirectory(prefix="towkite-bench-") as tmp:
        lib = solver_library(model, settings, root=Path(tmp))
        return {"codegen_s": lib.codegen_s, "compile_s": lib.compile_s, "source_bytes": lib.source_bytes,
                "key": lib.key}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--horizon", type=int, default=None, help="override nmpc.horizon (default: the config's)")
    ap.add_argument("--steps", type=int, default=200, help="warm-started closed-loop steps of the fast solver")
    ap.add_argument("--agreement-states", type=int, default=50, help="states solved by the IPOPT baseline too")
    ap.add_argument("--dompc-steps", type=int, default=30, help="do-mpc closed-loop steps (0: skip)")
    args = ap.parse_args(argv)
    if args.agreement_states < 1 or args.steps < 1:
        ap.error(f"--agreement-states and --steps must be >= 1 (got {args.agreement_states} and {args.steps}): the "
                 "IPOPT and fatrop baselines and the speed ratios are measured on those states")

    config = load_config_file(args.config)
    model = kite_model(config)
    settings = NMPCSettings.from_config(config)
    if args.horizon is not None:
        settings = settings.with_problem(horizon=args.horizon)
    if settings.solver.name == "ipopt":
        raise SystemExit("bench_nmpc measures a fast solver against plain IPOPT: set nmpc_solver.name to tree_ip or "
                         "fatrop")
    t0 = time.perf_counter()
    load_start = os.getloadavg()
    compile_info = fresh_compile_seconds(model, settings)
    build_start = time.perf_counter()
    fast = run_fast(model, settings, config, args.steps)
    ctrl = fast["controller"]
    lib = ctrl.library
    fast_stats = _stats(fast["solve_s"])
    cases = fast["cases"][: args.agreement_states]
    base = run_baseline(model, settings, ctrl, cases, "ipopt")
    base_stats = _stats(base["seconds"])
    result = {
        "solver": settings.solver.name,
        "horizon": settings.problem.horizon,
        "layout": settings.solver.fatrop.layout,
        "steps": len(fast["solve_s"]),
        **fast_stats,
        "iterations_median": float(np.median(fast["iterations"])),
        "iterations_mean": float(np.mean(fast["iterations"])),
        "iterations_max": int(np.max(fast["iterations"])),
        "status_counts": dict(Counter(fast["status"])),
        "baseline_ipopt_median_s": base_stats["median_s"],
        "baseline_ipopt_mean_s": base_stats["mean_s"],
        "baseline_ipopt_iterations_median": float(np.median(base["iterations"])),
        "baseline_ipopt_status_counts": dict(Counter(base["status"])),
        "agreement_states": len(cases),
        "agreement_max_abs_du": float(np.max(base["du"])) if base["du"] else None,
        "agreement_median_abs_du": float(np.median(base["du"])) if base["du"] else None,
        "speedup_vs_ipopt": base_stats["median_s"] / fast_stats["median_s"],
        # the NLP is nonconvex: from the same guess the two solvers occasionally stop in different local minima
        # (objectives differ well beyond the tolerances); those states are counted and listed apart
        "agreement_states_over_1e-3": int(np.sum(np.asarray(base["du"]) > 1e-3)),
        "agreement_max_abs_du_same_local_min": _same_min_max(base),
        "agreement_per_state": [{"du": d, "f_ipopt_minus_f_fast": f} for d, f in zip(base["du"], base["df"])],
    }
    if settings.solver.name != "fatrop":
        ref = run_baseline(model, settings, ctrl, cases, solver_name="fatrop")
        ref_stats = _stats(ref["seconds"])
        result.update({
            "fatrop_median_s": ref_stats["median_s"], "fatrop_mean_s": ref_stats["mean_s"],
            "fatrop_iterations_median": float(np.median(ref["iterations"])),
            "fatrop_status_counts": dict(Counter(ref["status"])),
            "speedup_vs_fatrop": ref_stats["median_s"] / fast_stats["median_s"],
            "fatrop_agreement_max_abs_du_same_local_min": _same_min_max(ref),
            "fatrop_agreement_states_over_1e-3": int(np.sum(np.asarray(ref["du"]) > 1e-3)),
        })
    if args.dompc_steps > 0:
        dm = run_dompc(model, settings.problem, config, args.dompc_steps, ctrl.eta)
        dm_stats = _stats(dm["seconds"])
        result.update({"dompc_median_s": dm_stats["median_s"], "dompc_mean_s": dm_stats["mean_s"],
                       "dompc_steps": dm_stats["n"], "dompc_status_counts": dict(Counter(dm["status"])),
                       "speedup_vs_dompc": dm_stats["median_s"] / fast_stats["median_s"]})
    else:
        result.update({"dompc_median_s": None, "speedup_vs_dompc": None})
    result.update({
        "targets": TARGETS,
        "meets_targets": meets_targets(result, SPEED_TARGETS, args.out, at_least=frozenset(SPEEDUPS)),
        "library": {"path": str(lib.path) if lib else None, "key": lib.key if lib else None,
                    "loaded_from_cache": (not lib.compiled) if lib else None},
        "compile": compile_info,
        "settings": asdict(settings),  # {"problem": …, "solver": …}; tuples become JSON lists
        "plant": {"E0": E0_NOMINAL, "v0": V0_NOMINAL, "x_start": X_START.tolist(), "feedback": "full state"},
        "machine": {**machine_info(), "loadavg_1min": os.getloadavg()[0], "loadavg_start": list(load_start),
                    "loadavg_end": list(os.getloadavg())},
        "packages": package_versions(),
        "wall_s": time.perf_counter() - t0,
        "fast_build_and_loop_s": time.perf_counter() - build_start,
    })
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(result, args.out)
    return result


if __name__ == "__main__":
    res = main()
    keys = ("solver", "median_s", "mean_s", "p95_s", "iterations_median", "baseline_ipopt_median_s", "fatrop_median_s",
            "dompc_median_s", "speedup_vs_dompc", "speedup_vs_ipopt", "speedup_vs_fatrop", "agreement_max_abs_du")
    print({k: res.get(k) for k in keys})
