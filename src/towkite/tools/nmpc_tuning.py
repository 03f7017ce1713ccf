"""Solver variants measured on replayed closed-loop NMPC problems: iterations, CPU time and solution quality.

A closed loop of the configured controller is run once and every problem it solved is recorded: the estimate
x̂, u_prev, η, the warm-start guess and the solution. Each variant (a change of the ``nmpc_solver`` options, further
fatrop options included through ``fatrop.extra``; :func:`parse_variant`) then solves the same problems from the
same guesses, and is compared problem by problem with the recorded solutions:

* iterations (mean, median, max) and CPU time per solve [ms] (the best of ``reps`` passes),
* failures (anything but ``ok``),
* objective difference f_variant − f_recorded (the NLP is non-convex: a variant can end in another local minimum;
  ``worse`` / ``better`` count the problems where it differs by more than 1),
* |Δu₀|, the change of the applied input [rad/s].

A replay is not the variant's own closed loop (its guesses would come from its own solutions), so it measures the
solver on identical problems; closed-loop effects need a campaign. Usage (``--out``: the JSON file written)::

    python -m towkite.tools.nmpc_tuning --config config/config.yaml --out tuning.json       # the default variants
    python -m towkite.tools.nmpc_tuning --config config/config.yaml --out tuning.json \
        --variant mu_init=1e-2 --variant fatrop.extra.barrier_tol_factor=100
    python -m towkite.tools.nmpc_tuning --config config/config.yaml --out tuning.json \
        --dual-warm-start                                        # + closed loops of IPOPT with cold / warm duals
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, fields, replace

import casadi as ca
import numpy as np
import yaml

from towkite.artifacts import write_json_atomic
from towkite.campaign import CampaignSpec, _simulate_runs, kite_model, simulate_shard
from towkite.config_yaml import load_config_file
from towkite.model import KiteModel
from towkite.nmpc.controller import MultiStageNMPC, solve_status
from towkite.nmpc.problem import N_SCEN, NXS
from towkite.nmpc.settings import SOLVERS, NMPCSettings
from towkite.provenance import machine_info
from towkite.sim.closed_loop import HostFeedback
from towkite.sim.control import OK_STATUSES
from towkite.sim.ekf import KiteEKF

#: Campaigns whose first runs are recorded.
RECORDED_CAMPAIGNS = ("train_eta0", "eta_sweep")

#: Variants measured by default (docs/measurements.md#2026-12-14-fatrop-time-per-solve-and-tuning).
DEFAULT_VARIANTS = (
    "name=fatrop",
    "mu_init=1e-2",
    "mu_init=3e-3",
    "tol=1e-3",
    "tol=3e-4",
    "fatrop.extra.mu_superlinear_decrease_power=1.8",
    "fatrop.extra.barrier_tol_factor=100",
)

#: A variant's objective counts as a different local minimum when it differs from the recorded one by more than this.
OBJECTIVE_MARGIN = 1.0


@dataclass
class Problem:
    """One recorded NMPC problem: its parameters, the warm start it was solved from, and its solution.

    ``warm_state`` is what the solver carried into a warm-started solve besides the guess (tree_ip's stored
    multipliers, which a ``primal_dual`` solve starts from; None for a cold solve or another solver): a replay
    restores it, so a ``primal_dual`` variant solves from the same start.
    """

    x_hat: np.ndarray
    u_prev: float
    eta: float
    guess: np.ndarray
    solution: np.ndarray
    status: str
    warm_state: np.ndarray | None = None


def record_problems(config: dict, *, campaigns: tuple[str, ...], runs: int, duration: float) -> list[Problem]:
    """Run the first ``runs`` runs (``duration`` s each) of ``campaigns`` and record every NMPC problem solved."""
    recorded: list[Problem] = []
    solve = MultiStageNMPC.solve

    def recording_solve(self, x_hat, u_prev, guess, *, warm_duals=False):
        warm_state = self.solver_warm_state() if warm_duals else None
        w, status, stats = solve(self, x_hat, u_prev, guess, warm_duals=warm_duals)
        recorded.append(Problem(np.array(x_hat, dtype=float), float(u_prev), float(self.eta),
                                np.array(guess, dtype=float), np.array(w, dtype=float), status, warm_state))
        return w, status, stats

    cfg = json.loads(json.dumps(config))
    MultiStageNMPC.solve = recording_solve
    try:
        for name in campaigns:
            spec = cfg["campaigns"][name]
            if spec.get("controller") != "rnmpc":
                raise ValueError(f"campaign {name} is not an RNMPC campaign; record from one with controller: rnmpc")
            spec.update(runs=int(runs), duration=float(duration), shards=1)
            simulate_shard(cfg, name, 0, backoff=0.0)
    finally:
        MultiStageNMPC.solve = solve
    return recorded


def parse_variant(text: str, base: NMPCSettings) -> NMPCSettings:
    """``key=value`` applied to ``base``'s solver options (config section ``nmpc_solver``).

    ``name=fatrop`` switches the solver (each keeps its own options); ``<solver>.<option>=value`` (e.g.
    ``fatrop.tol=1e-3``, ``fatrop.extra.barrier_tol_factor=100``) sets an option of that solver and runs it; a bare
    ``<option>=value`` (e.g. ``mu_init=1e-2``) sets an option of ``base``'s solver.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"variant {text!r}: write key=value, e.g. mu_init=1e-2 or fatrop.extra.barrier_tol_factor=100")
    if key == "name":
        return base.with_solver(raw.strip())
    head, dot, rest = key.partition(".")
    solver, option = (head, rest) if dot and head in SOLVERS else (base.solver.name, key)
    options = getattr(base.solver, solver)
    if solver == "fatrop" and option.startswith("extra."):
        extra = {**dict(options.extra), option.split(".", 1)[1]: _number(text, raw)}
        changed = replace(options, extra=tuple(sorted(extra.items())))
    else:
        names = [f.name for f in fields(options) if f.name != "extra"]
        if option not in names:
            more = ", extra.<fatrop option>" if solver == "fatrop" else ""
            raise ValueError(f"variant {text!r}: {option!r} is not an option of nmpc_solver.{solver} "
                             f"(its options: {', '.join(names)}{more})")
        current = getattr(options, option)
        if isinstance(current, bool):
            value = yaml.safe_load(raw)
            if not isinstance(value, bool):
                raise ValueError(f"variant {text!r}: {option} is true or false, got {raw!r}")
        elif isinstance(current, str):
            value = raw.strip()
        else:  # keep the field's type (an int stays an int)
            value = type(current)(_number(text, raw))
        changed = replace(options, **{option: value})
    settings = base.with_solver(solver)
    return replace(settings, solver=replace(settings.solver, **{solver: changed}))


def _number(text: str, raw: str) -> float | int | bool:
    value = yaml.safe_load(raw)
    if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
        try:
            value = float(value)
        except ValueError:
            raise ValueError(f"variant {text!r}: {raw!r} is not a number") from None
    return value


def replay(model: KiteModel, settings: NMPCSettings, problems: list[Problem], reps: int) -> dict:
    """Solve every problem from its recorded guess with ``settings`` and compare with the recorded solutions.

    The CPU time is the best of ``reps`` passes. With the recording's own settings the replay reproduces the
    recording exactly (the solver is deterministic): zero objective difference and |Δu₀| = 0.
    """
    ctrl = MultiStageNMPC(model, settings, eta=0.0)  # each problem sets its own η
    pr = ctrl.problem
    f_of = ca.Function("f", [pr.nlp["x"], pr.nlp["p"]], [pr.nlp["f"]])
    best = np.inf
    for _ in range(max(1, int(reps))):
        iterations, statuses, solutions = [], [], []
        start = time.process_time()
        for prob in problems:
            ctrl.eta = prob.eta
            ctrl.restore_solver_warm_state(prob.warm_state)
            w, status, stats = ctrl.solve(prob.x_hat, prob.u_prev, prob.guess, warm_duals=prob.warm_state is not None)
            iterations.append(int(stats.get("iter_count", -1)))
            statuses.append(status)
            solutions.append(w)
        best = min(best, time.process_time() - start)
    u0 = pr.layout.u_slice(0).start
    f = np.array([float(f_of(w, np.r_[p.x_hat, p.u_prev, p.eta])) for w, p in zip(solutions, problems)])
    f_rec = np.array([float(f_of(p.solution, np.r_[p.x_hat, p.u_prev, p.eta])) for p in problems])
    du0 = np.abs(np.array([w[u0] - p.solution[u0] for w, p in zip(solutions, problems)]))
    it = np.array(iterations)
    both_ok = np.array([s == "ok" and p.status == "ok" for s, p in zip(statuses, problems)])
    df = (f - f_rec)[both_ok]
    return {
        "cpu_ms_per_solve": round(best / len(problems) * 1e3, 3),
        "iterations_mean": float(it.mean()), "iterations_median": float(np.median(it)),
        "iterations_max": int(it.max()),
        "failures": int(sum(s != "ok" for s in statuses)),
        "compared": int(both_ok.sum()),  # problems solved by the variant and by the recording (objective, minima)
        "objective_diff_mean": float(df.mean()),
        "worse_minimum_fraction": float(np.mean(df > OBJECTIVE_MARGIN)),
        "better_minimum_fraction": float(np.mean(df < -OBJECTIVE_MARGIN)),
        "abs_du0_median": float(np.median(du0)), "abs_du0_p90": float(np.percentile(du0, 90)),
        "abs_du0_max": float(du0.max()),
    }


class DualWarmStartIpopt(MultiStageNMPC):
    """IPOPT on the controller's NLP, warm-started in the primal and, with ``warm_duals``, in the duals.

    fatrop 1.1.8 re-initialises its duals on every solve, so whether a primal-dual warm start would pay is measured
    with IPOPT (same NLP, SX expansion): the previous solution's multipliers, shifted by one stage like the primal
    guess, are passed as ``lam_x0`` / ``lam_g0`` with ``warm_start_init_point`` and small pushes.
    """

    def __init__(self, model: KiteModel, settings: NMPCSettings, mu_init: float, warm_duals: bool,
                 eta: float = 0.0) -> None:
        super().__init__(model, settings.with_solver("ipopt"), eta=eta)
        # the same tolerance and iteration limit as the interior-point controller it is measured for, tree_ip
        interior_point = settings.solver.tree_ip
        self.max_iter = interior_point.max_iter
        opts = {"print_level": 0, "sb": "yes", "tol": interior_point.tol, "max_iter": interior_point.max_iter,
                "mu_init": float(mu_init)}
        if warm_duals:
            opts.update({"warm_start_init_point": "yes", **{f"warm_start_{k}": 1e-6 for k in (
                "bound_push", "bound_frac", "slack_bound_push", "slack_bound_frac", "mult_bound_push")}})
        self.solver = ca.nlpsol("rnmpc_ipopt_warm", "ipopt", self.problem.nlp,
                                {"expand": True, "print_time": False, "ipopt": opts})
        self.warm_duals = bool(warm_duals)
        self.duals: tuple[np.ndarray, np.ndarray] | None = None
        #: Iteration count of every solve.
        self.iterations: list[int] = []

    def reset(self) -> None:
        super().reset()
        self.duals = None

    def shifted_duals(self, lam_x: np.ndarray, lam_g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Multipliers shifted by one stage: stage k takes stage k + 1's (the last stage keeps its own).

        Stage 0's gap and path rows take stage 1's; its initial-condition and non-anticipativity rows keep theirs.
        """
        lay = self.problem.layout
        lam_x = lay.shifted(lam_x)
        n0, nk, N = 2 * NXS + 2 * N_SCEN - 1, NXS + N_SCEN, lay.horizon
        rows = [lam_g[n0 + (k - 1) * nk: n0 + k * nk] for k in range(1, N)]
        if not rows:
            return lam_x, lam_g.copy()
        stage0 = lam_g[:n0].copy()
        stage0[:NXS], stage0[-N_SCEN:] = rows[0][:NXS], rows[0][NXS:]
        return lam_x, np.concatenate([stage0, *rows[1:], rows[-1]])

    def solve(self, x_hat, u_prev, guess, *, warm_duals=False):  # IPOPT: its own dual warm start below
        pr = self.problem
        duals = {}
        if self.warm_duals and self.duals is not None and self._previous is not None:
            duals = dict(zip(("lam_x0", "lam_g0"), self.shifted_duals(*self.duals)))
        result = self.solver(x0=guess, p=np.r_[x_hat, u_prev, self.eta], lbx=pr.lbw, ubx=pr.ubw, lbg=pr.lbg,
                             ubg=pr.ubg, **duals)
        stats = self.solver.stats()
        self.iterations.append(int(stats["iter_count"]))
        w = np.asarray(result["x"], dtype=float).ravel()
        status = solve_status(stats, self.max_iter)
        if status == "ok":
            self.duals = (np.asarray(result["lam_x"], dtype=float).ravel(),
                          np.asarray(result["lam_g"], dtype=float).ravel())
        return w, status, stats


#: (warm duals, mu_init) pairs of the closed-loop experiment.
DUAL_WARM_START_VARIANTS = ((False, 3e-2), (True, 1e-2), (True, 1e-4), (False, 1e-4))


def dual_warm_start_experiment(config: dict, *, campaign: str, runs: int, duration: float,
                               variants: tuple[tuple[bool, float], ...]) -> dict:
    """Closed loops of :class:`DualWarmStartIpopt` over the first ``runs`` runs (``duration`` s each) of
    ``campaign``, one per (warm duals, ``mu_init``) pair of ``variants``: iterations and thrust."""
    cfg = json.loads(json.dumps(config))
    cfg["campaigns"][campaign].update(runs=int(runs), duration=float(duration), shards=1)
    spec = CampaignSpec.from_config(campaign, cfg["campaigns"][campaign])
    model, ekf = kite_model(cfg), cfg["ekf"]
    settings = NMPCSettings.from_config(cfg, t_c=spec.t_c)
    out = {}
    for warm, mu in variants:
        ctrl = DualWarmStartIpopt(model, settings, mu, warm)
        start = time.process_time()
        frame = _simulate_runs(cfg, spec, 0, lambda draw, x0: HostFeedback(
            KiteEKF(model, cfg["sim"]["t_e"], ekf["Q"], ekf["R"], ekf["P0"], x0), ctrl), None, ctrl)
        cpu = time.process_time() - start
        calls = frame.loc[frame["ctrl"], "status"]
        out[f"{'warm' if warm else 'cold'}_duals_mu_init_{mu:g}"] = {
            "warm_duals": warm, "mu_init": mu, "iterations_mean": float(np.mean(ctrl.iterations)),
            "iterations_median": float(np.median(ctrl.iterations)),
            "cpu_ms_per_call": round(cpu / len(calls) * 1e3, 2),
            "thrust_avg_kN": float(frame["thrust_kN"].mean()), "height_min_m": float(frame["height_m"].min()),
            "failed_calls": int((~calls.isin(OK_STATUSES)).sum()), "calls": int(len(calls))}
    return {"campaign": campaign, "runs": int(runs), "duration_s": float(duration), "solver": "ipopt", "variants": out}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--out", required=True, help="the JSON file written")
    ap.add_argument("--variant", action="append",
                    help="key=value of nmpc_solver (name=fatrop, mu_init=1e-2 for the flying solver, "
                         "fatrop.extra.<option>=value, which runs fatrop); repeatable")
    ap.add_argument("--runs", type=int, default=2, help="runs recorded per campaign")
    ap.add_argument("--duration", type=float, default=25.0, help="seconds recorded per run")
    ap.add_argument("--reps", type=int, default=2, help="timed passes per variant (the fastest counts)")
    ap.add_argument("--dual-warm-start", action="store_true",
                    help="also run the closed-loop IPOPT experiment: cold against shifted warm-started duals")
    ap.add_argument("--dual-campaign", default="train_eta0", help="campaign of the dual warm-start closed loops")
    ap.add_argument("--dual-runs", type=int, default=2, help="runs of the dual warm-start closed loops")
    ap.add_argument("--dual-duration", type=float, default=20.0, help="seconds per dual warm-start closed loop")
    args = ap.parse_args(argv)
    config = load_config_file(args.config)
    base = NMPCSettings.from_config(config)
    variants = {text: parse_variant(text, base) for text in (args.variant or DEFAULT_VARIANTS)}
    problems = record_problems(config, campaigns=RECORDED_CAMPAIGNS, runs=args.runs, duration=args.duration)
    model = kite_model(config)
    result = {"config": args.config, "problems": len(problems),
              "recorded_failures": sum(p.status != "ok" for p in problems),
              "baseline": replay(model, base, problems, args.reps), "variants": {},
              "objective_margin": OBJECTIVE_MARGIN, "machine": machine_info()}
    for text, settings in variants.items():
        result["variants"][text] = replay(model, settings, problems, args.reps)
        base_ms = result["baseline"]["cpu_ms_per_solve"]
        variant = result["variants"][text]
        variant["cpu_ratio_to_baseline"] = round(variant["cpu_ms_per_solve"] / base_ms, 3)
    if args.dual_warm_start:
        result["dual_warm_start"] = dual_warm_start_experiment(
            config, campaign=args.dual_campaign, runs=args.dual_runs, duration=args.dual_duration,
            variants=DUAL_WARM_START_VARIANTS)
    write_json_atomic(result, args.out)
    print(json.dumps({k: v for k, v in result.items() if k != "machine"}, indent=1))
    return result


if __name__ == "__main__":
    main()
