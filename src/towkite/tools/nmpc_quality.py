"""Does a lower NMPC objective buy closed-loop thrust? Paired closed loops and replayed objectives of solver variants.

The NLP of the robust NMPC is non-convex, and solvers that take different iterate paths end in different local
minima. This offline tool (not a pipeline stage) measures what that costs or buys in closed loop:

1. **Paired closed loops.** Every variant flies the same runs (run indices 0..R-1 of one campaign's draw set, so the
   same wind, glide ratio, initial state and measurement noise) through the campaign machinery of
   :mod:`towkite.campaign` (plant, noise, EKF, the NMPC), with the campaign's η, t_c and noise but ``--runs`` runs
   of ``--duration`` seconds. Per run and variant: mean thrust [kN], height violation average / maximum [m]
   (:func:`towkite.sim.metrics.campaign_metrics` with the config's ``kite.h_min``), controller calls, solver
   solves (cold retries included), failed solves, fallbacks (calls whose input was not the solver's), mean
   iterations per solve, CPU per solve and wall time per call [ms].
2. **Paired comparison** against the default: the mean of the per-run thrust differences, in % of the default's
   run and in kN, and of the violation averages, each with a t-interval (:func:`paired_interval`).
3. **Objectives on the same states.** Every ``--every``-th solve of the default's closed loops is recorded (its
   estimate, u_prev, η, warm-start guess and solution); each variant solves these problems from the same guesses,
   and the distribution of f_variant − f_default over the problems both solved is reported (how often lower or
   higher by more than :data:`OBJECTIVE_MARGIN`, median, quantiles) with |Δu₀|.

Variants: ``default`` (the config's ``nmpc_solver`` as it is), ``ipopt_defaults`` (``name: ipopt``, i.e.
:func:`towkite.nmpc.solver.ipopt_solver`: IPOPT with its own defaults except ``tol`` and ``max_iter``, from
``nmpc_solver.ipopt``; the JSON lists every option that differs from the default variant, see
:func:`solver_options`) and one per ``--variant`` (``key=value`` as in :func:`towkite.tools.nmpc_tuning.parse_variant`,
several joined by commas, applied to the config's settings). The JSON (written again after every stage, with
``complete`` false until the last) is deterministic apart from the timing fields (``*_ms*``) and ``machine``.
Usage::

    python -m towkite.tools.nmpc_quality --config config/config.yaml --runs 10 --duration 70 --out quality.json
    python -m towkite.tools.nmpc_quality --config config/config.yaml --runs 10 --duration 70 --out quality.json \
        --variant mu_init=0.1 --variant mu_init=0.1,bound_push=1e-2
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import asdict, replace

import casadi as ca
import numpy as np
import pandas as pd
from scipy import stats

from towkite.artifacts import write_json_atomic
from towkite.campaign import CampaignSpec, _simulate_runs, kite_model
from towkite.config_yaml import load_config_file
from towkite.model import KiteModel
from towkite.nmpc.controller import MultiStageNMPC
from towkite.nmpc.settings import NMPCSettings
from towkite.provenance import config_hash, machine_info
from towkite.sim.closed_loop import HostFeedback
from towkite.sim.control import OK_STATUSES
from towkite.sim.ekf import KiteEKF
from towkite.sim.metrics import campaign_metrics
from towkite.tools.nmpc_tuning import Problem, parse_variant

LOG = logging.getLogger("towkite.tools.nmpc_quality")

#: Name of the variant every other one is compared with: the config's ``nmpc`` and ``nmpc_solver`` as they are.
DEFAULT = "default"
#: Name of the plain-IPOPT variant (``nmpc_solver.name: ipopt``).
IPOPT = "ipopt_defaults"
#: A variant's objective counts as a different local minimum when it differs from the default's by more than this.
OBJECTIVE_MARGIN = 1.0
#: Confidence level of the paired t-intervals.
CONFIDENCE = 0.95
#: IPOPT's own defaults of the options that matter here (IPOPT 3.14, as CasADi 3.8.2 ships it); towkite sets none of
#: them (:func:`towkite.nmpc.solver.ipopt_solver` passes ``tol`` and ``max_iter`` only).
IPOPT_DEFAULTS = {"mu_init": 0.1, "bound_push": 0.01, "bound_frac": 0.01, "mu_strategy": "monotone",
                  "nlp_scaling_method": "gradient-based", "nlp_scaling_max_gradient": 100.0,
                  "acceptable_tol": 1e-6, "acceptable_iter": 15, "linear_solver": "mumps"}
#: IPOPT's own defaults of the two options that towkite sets from ``nmpc_solver.ipopt``.
IPOPT_REPLACED_DEFAULTS = {"tol": 1e-8, "max_iter": 3000}


class RecordingNMPC(MultiStageNMPC):
    """The controller, recording every solve (iterations, CPU time, status) and every ``every``-th problem.

    ``every`` None or 0 records no problems. The control law is :class:`MultiStageNMPC`'s, unchanged.
    """

    def __init__(self, model: KiteModel, settings: NMPCSettings, every: int | None, eta: float) -> None:
        super().__init__(model, settings, eta=eta)
        self.every = int(every or 0)
        #: (iterations, CPU time [s], status) of every solve, in order.
        self.solves: list[tuple[int, float, str]] = []
        #: The recorded problems (every ``every``-th solve, starting with the first).
        self.problems: list[Problem] = []

    def solve(self, x_hat, u_prev, guess, *, warm_duals=False):
        record = self.every and len(self.solves) % self.every == 0
        warm_state = self.solver_warm_state() if record and warm_duals else None
        start = time.process_time()
        w, status, solver_stats = super().solve(x_hat, u_prev, guess, warm_duals=warm_duals)
        cpu = time.process_time() - start
        if record:
            self.problems.append(Problem(np.array(x_hat, dtype=float), float(u_prev), float(self.eta),
                                         np.array(guess, dtype=float), np.array(w, dtype=float), status, warm_state))
        self.solves.append((int(solver_stats.get("iter_count", -1)), cpu, status))
        return w, status, solver_stats


def parse_variants(text: str, base: NMPCSettings) -> NMPCSettings:
    """Comma-separated ``key=value`` items, each applied to ``base`` in turn by ``nmpc_tuning.parse_variant``."""
    settings = base
    for item in text.split(","):
        settings = parse_variant(item.strip(), settings)
    return settings


def solver_options(settings: NMPCSettings) -> dict:
    """The options the solver of ``settings`` runs with, by their solver's names (what towkite sets and defaults).

    ``tree_ip`` has no NLP scaling and no acceptable-level termination; ``ipopt`` runs with IPOPT's defaults
    (:data:`IPOPT_DEFAULTS`) except ``tol`` and ``max_iter``, which come from ``nmpc_solver.ipopt`` (IPOPT's own:
    :data:`IPOPT_REPLACED_DEFAULTS`); fatrop and IPOPT start a warm solve from the primal guess only.
    """
    name, options = settings.solver.name, settings.solver.active
    if name == "ipopt":
        return {"solver": "ipopt", "tol": options.tol, "max_iter": options.max_iter, **IPOPT_DEFAULTS}
    common = {"solver": name, "tol": options.tol, "max_iter": options.max_iter, "mu_init": options.mu_init,
              "bound_push": options.bound_push, "warm_start": getattr(options, "warm_start", "primal")}
    if name == "tree_ip":
        return {**common, "bound_frac": options.bound_push, "mu_strategy": "monotone", "nlp_scaling_method": "none",
                "acceptable_tol": None}
    return {**common, "layout": options.layout, "compiled": options.compiled, **dict(options.extra)}


def option_differences(options: dict, reference: dict) -> dict:
    """``{option: [reference value, value]}`` for every option whose value differs (None: not an option there)."""
    keys = list(reference) + [k for k in options if k not in reference]
    return {k: [reference.get(k), options.get(k)] for k in keys if reference.get(k) != options.get(k)}


def paired_interval(diffs, confidence: float = CONFIDENCE) -> dict:
    """Mean of paired differences with its Student-t interval: mean ± t_{(1+c)/2, n−1} · s / √n.

    ``s`` is the sample standard deviation (ddof 1). With fewer than two differences the interval is undefined
    (``sd``, ``half_width``, ``low``, ``high`` are None).
    """
    d = np.asarray(diffs, dtype=float)
    n = int(d.size)
    if n == 0:
        raise ValueError("paired_interval needs at least one difference")
    mean = float(d.mean())
    if n < 2:
        return {"mean": mean, "sd": None, "half_width": None, "low": None, "high": None, "n": n,
                "confidence": confidence}
    sd = float(d.std(ddof=1))
    half = float(stats.t.ppf(0.5 + confidence / 2, n - 1) * sd / np.sqrt(n))
    return {"mean": mean, "sd": sd, "half_width": half, "low": mean - half, "high": mean + half, "n": n,
            "confidence": confidence}


def loop_spec(config: dict, campaign: str, runs: int, duration: float) -> CampaignSpec:
    """``campaign``'s spec (an RNMPC campaign of the config) with ``runs`` runs of ``duration`` s, one per shard."""
    if campaign not in config["campaigns"]:
        raise ValueError(f"--campaign {campaign!r} is not a campaign of the config; it defines "
                         f"{sorted(config['campaigns'])}")
    spec = CampaignSpec.from_config(campaign, config["campaigns"][campaign])
    if spec.controller != "rnmpc":
        raise ValueError(f"--campaign {campaign} is a {spec.controller} campaign; pick one with controller: rnmpc "
                         "(e.g. test_rnmpc_eta0)")
    if runs < 1 or duration <= 0:
        raise ValueError(f"--runs must be >= 1 and --duration > 0 s, got {runs} and {duration}")
    spec = replace(spec, runs=int(runs), duration=float(duration), shards=int(runs))
    spec.check()
    return spec


def run_row(frame: pd.DataFrame, solves: list[tuple[int, float, str]], h_min: float) -> dict:
    """Closed-loop figures of one run from its rows and the solves made during it."""
    metrics = campaign_metrics(frame, h_min)
    calls = frame.loc[frame["ctrl"], ["status", "solve_s"]]
    iterations = np.array([s[0] for s in solves], dtype=float)
    first = frame.iloc[0]
    return {
        "run": int(first["run"]),
        "thrust_avg_kN": metrics["thrust_avg_kN"],
        "violation_avg_m": metrics["violation_avg_m"],
        "violation_max_m": metrics["violation_max_m"],
        "height_min_m": float(frame["height_m"].min()),
        "calls": int(len(calls)),
        "solves": len(solves),
        "cold_retries": len(solves) - int(len(calls)),
        "failed_solves": int(sum(s[2] not in OK_STATUSES for s in solves)),
        "fallbacks": int((~calls["status"].isin(OK_STATUSES)).sum()),
        "iterations_mean": float(iterations.mean()),
        "iterations_max": int(iterations.max()),
        "cpu_ms_per_solve": 1e3 * float(np.mean([s[1] for s in solves])),
        "wall_ms_per_call": 1e3 * float(calls["solve_s"].mean()),
        "first_measurement": [float(first["y_theta"]), float(first["y_phi"])],
        "first_estimate": [float(first[c]) for c in ("theta_hat", "phi_hat", "psi_hat", "E0_hat", "v0_hat")],
    }


def closed_loops(config: dict, spec: CampaignSpec, settings: NMPCSettings, *, backoff: float | None,
                 every: int | None) -> tuple[list[dict], list[Problem]]:
    """Fly every run of ``spec`` with the NMPC of ``settings``; per-run rows and the recorded problems."""
    model = kite_model(config)
    ekf, t_e = config["ekf"], config["sim"]["t_e"]
    h_min = float(config["kite"]["h_min"])
    # built at the spec's η like a campaign's NMPC; the closed loop sets each run's η before it flies
    ctrl = RecordingNMPC(model, settings, every, eta=spec.eta if isinstance(spec.eta, (int, float)) else 0.0)

    def feedback(draw, x0_hat):
        return HostFeedback(KiteEKF(model, t_e, ekf["Q"], ekf["R"], ekf["P0"], x0_hat), ctrl)

    rows = []
    for run in range(spec.runs):  # shard i is run i (loop_spec)
        first = len(ctrl.solves)
        frame = _simulate_runs(config, spec, run, feedback, backoff, ctrl)
        rows.append(run_row(frame, ctrl.solves[first:], h_min))
        LOG.info("%s run %d: %.2f kN, %d fallbacks, %.1f iterations, %.1f ms CPU per solve", settings.solver.name, run,
                 rows[-1]["thrust_avg_kN"], rows[-1]["fallbacks"], rows[-1]["iterations_mean"],
                 rows[-1]["cpu_ms_per_solve"])
    return rows, ctrl.problems


def variant_summary(rows: list[dict], reference: list[dict] | None) -> dict:
    """Totals of a variant's runs and, given the default's runs (``reference``), the paired comparison."""
    thrust = np.array([r["thrust_avg_kN"] for r in rows])
    solves = sum(r["solves"] for r in rows)
    out = {
        "runs": len(rows),
        "thrust_avg_kN": float(thrust.mean()),  # runs of equal length: the mean over all rows
        "violation_avg_m": float(np.mean([r["violation_avg_m"] for r in rows])),
        "violation_max_m": float(max(r["violation_max_m"] for r in rows)),
        "runs_violating": int(sum(r["violation_max_m"] > 0 for r in rows)),
        "calls": sum(r["calls"] for r in rows), "solves": solves,
        "cold_retries": sum(r["cold_retries"] for r in rows),
        "failed_solves": sum(r["failed_solves"] for r in rows),
        "fallbacks": sum(r["fallbacks"] for r in rows),
        "iterations_mean": sum(r["iterations_mean"] * r["solves"] for r in rows) / solves,
        "iterations_max": max(r["iterations_max"] for r in rows),
        "cpu_ms_per_solve": sum(r["cpu_ms_per_solve"] * r["solves"] for r in rows) / solves,
        "wall_ms_per_call": sum(r["wall_ms_per_call"] * r["calls"] for r in rows) / sum(r["calls"] for r in rows),
    }
    if reference is not None:
        ref = {r["run"]: r for r in reference}
        if sorted(ref) != [r["run"] for r in rows]:
            raise ValueError("paired comparison needs the same runs in both variants")
        base = np.array([ref[r["run"]]["thrust_avg_kN"] for r in rows])
        out["paired"] = {
            "thrust_diff_pct": paired_interval(100.0 * (thrust - base) / base),
            "thrust_diff_kN": paired_interval(thrust - base),
            "violation_avg_diff_m": paired_interval([r["violation_avg_m"] - ref[r["run"]]["violation_avg_m"]
                                                     for r in rows]),
            "violation_max_diff_m": paired_interval([r["violation_max_m"] - ref[r["run"]]["violation_max_m"]
                                                     for r in rows]),
            "runs_more_thrust": int((thrust > base).sum()),
            "runs_less_thrust": int((thrust < base).sum()),
        }
    return out


def replay_objectives(model: KiteModel, settings: NMPCSettings, problems: list[Problem]) -> dict:
    """Solve every recorded problem from its guess with ``settings``; f_variant − f_recorded where both succeeded.

    With the recording's own settings the difference is exactly 0 (the solvers are deterministic).
    """
    ctrl = MultiStageNMPC(model, settings, eta=0.0)  # each replayed problem sets its own η
    pr = ctrl.problem
    f_of = ca.Function("f", [pr.nlp["x"], pr.nlp["p"]], [pr.nlp["f"]])
    u0 = pr.layout.u_slice(0).start
    diffs, du0, f_rec, iterations, failures, cpu = [], [], [], [], 0, 0.0
    for prob in problems:
        ctrl.eta = prob.eta
        ctrl.restore_solver_warm_state(prob.warm_state)  # the multipliers it was solved from (primal_dual)
        start = time.process_time()
        w, status, solver_stats = ctrl.solve(prob.x_hat, prob.u_prev, prob.guess,
                                             warm_duals=prob.warm_state is not None)
        cpu += time.process_time() - start
        iterations.append(int(solver_stats.get("iter_count", -1)))
        if status not in OK_STATUSES:
            failures += 1
            continue
        if prob.status not in OK_STATUSES:
            continue
        p = np.r_[prob.x_hat, prob.u_prev, prob.eta]
        f_rec.append(float(f_of(prob.solution, p)))
        diffs.append(float(f_of(w, p)) - f_rec[-1])
        du0.append(abs(float(w[u0] - prob.solution[u0])))
    d, du = np.array(diffs), np.array(du0)
    out = {"problems": len(problems), "compared": int(d.size), "failures": failures,
           "iterations_mean": float(np.mean(iterations)), "cpu_ms_per_solve": 1e3 * cpu / len(problems)}
    if d.size:
        out.update({
            "objective_recorded_median": float(np.median(f_rec)),
            "lower_count": int((d < -OBJECTIVE_MARGIN).sum()), "higher_count": int((d > OBJECTIVE_MARGIN).sum()),
            "lower_fraction": float(np.mean(d < -OBJECTIVE_MARGIN)),
            "higher_fraction": float(np.mean(d > OBJECTIVE_MARGIN)),
            "diff_median": float(np.median(d)), "diff_mean": float(d.mean()),
            "diff_p10": float(np.percentile(d, 10)), "diff_p90": float(np.percentile(d, 90)),
            "diff_min": float(d.min()), "diff_max": float(d.max()),
            "diff_median_where_lower": float(np.median(d[d < -OBJECTIVE_MARGIN])) if (d < -OBJECTIVE_MARGIN).any()
            else None,
            "abs_du0_median": float(np.median(du)), "abs_du0_p90": float(np.percentile(du, 90)),
            "abs_du0_max": float(du.max()),
        })
    return out


def variant_settings(base: NMPCSettings, texts: list[str], ipopt: bool = True) -> dict[str, NMPCSettings]:
    """The variants by name: the default, plain IPOPT (unless ``ipopt`` is False), then one per ``--variant`` text."""
    variants = {DEFAULT: base}
    if ipopt:
        variants[IPOPT] = base.with_solver("ipopt")
    for text in texts:
        if text in variants:
            raise ValueError(f"--variant {text!r} is given twice or shadows a built-in variant")
        variants[text] = parse_variants(text, base)
    return variants


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--out", required=True, help="the JSON file written")
    ap.add_argument("--campaign", default="test_rnmpc_eta0",
                    help="RNMPC campaign whose draw set, η, t_c and noise the closed loops fly")
    ap.add_argument("--runs", type=int, required=True, help="runs 0..runs-1 of the campaign's draw set")
    ap.add_argument("--duration", type=float, required=True, help="seconds per run")
    ap.add_argument("--every", type=int, default=10, help="record every n-th solve of the default for the replay")
    ap.add_argument("--backoff", type=float, default=None, help="η [m] for a campaign with eta: backoff")
    ap.add_argument("--variant", action="append", default=[],
                    help="key=value[,key=value...] of nmpc_solver options applied to the config's (repeatable)")
    ap.add_argument("--no-ipopt", action="store_true",
                    help="leave out plain IPOPT (its closed loops cost ~0.2-0.4 s per solve)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if args.every < 1:
        raise ValueError(f"--every must be >= 1, got {args.every}")
    config = load_config_file(args.config)
    spec = loop_spec(config, args.campaign, args.runs, args.duration)
    base = NMPCSettings.from_config(config, t_c=spec.t_c)
    variants = variant_settings(base, args.variant, ipopt=not args.no_ipopt)
    model = kite_model(config)
    reference_options = solver_options(base)
    result = {
        "complete": False, "config": args.config, "config_sha256": config_hash(config),
        "loop": {"campaign": spec.name, "draw_set": spec.draw_set, "runs": list(range(spec.runs)),
                 "duration_s": spec.duration, "eta": spec.eta, "eta_m": spec.eta_flown(args.backoff),
                 "t_c": spec.t_c, "noise_std": spec.noise_std, "seed": config["seed"],
                 "h_min_m": float(config["kite"]["h_min"])},
        "objective_margin": OBJECTIVE_MARGIN, "confidence": CONFIDENCE, "replay_every": args.every,
        "variants": {name: {"settings": asdict(s), "solver_options": solver_options(s),
                            "differs_from_default": option_differences(solver_options(s), reference_options)}
                     for name, s in variants.items()},
        "runs": {}, "summary": {}, "objectives": {}, "machine": machine_info(),
    }
    if IPOPT in variants:
        result["variants"][IPOPT]["ipopt_defaults_replaced"] = {
            k: {"ipopt_default": v, "used": result["variants"][IPOPT]["solver_options"][k]}
            for k, v in IPOPT_REPLACED_DEFAULTS.items()}

    def closed_loop(name: str, every: int | None = None) -> list[Problem]:
        LOG.info("closed loops of %s", name)
        rows, problems = closed_loops(config, spec, variants[name], backoff=args.backoff, every=every)
        result["runs"][name] = rows
        result["summary"][name] = variant_summary(rows, None if name == DEFAULT else result["runs"][DEFAULT])
        write_json_atomic(result, args.out)
        return problems

    problems = closed_loop(DEFAULT, args.every)
    for name, settings in variants.items():  # replays first: they are cheap next to IPOPT's closed loops
        LOG.info("replay of %d problems with %s", len(problems), name)
        result["objectives"][name] = replay_objectives(model, settings, problems)
        write_json_atomic(result, args.out)
    others = [name for name in variants if name != DEFAULT]
    for name in sorted(others, key=lambda n: variants[n].solver.name == "ipopt"):  # IPOPT's (slow) loops last; stable
        closed_loop(name)
    result["runs"] = {name: result["runs"][name] for name in variants}
    result["summary"] = {name: result["summary"][name] for name in variants}
    result["complete"] = True
    write_json_atomic(result, args.out)
    for name, s in result["summary"].items():
        paired = s.get("paired", {}).get("thrust_diff_pct")
        diff = "" if paired is None else f", Δ {paired['mean']:+.2f} % [{paired['low']}, {paired['high']}]"
        obj = result["objectives"][name]
        print(f"{name}: {s['thrust_avg_kN']:.2f} kN{diff}, violation {s['violation_avg_m']:.2e} / "
              f"{s['violation_max_m']:.2f} m, {s['fallbacks']} fallbacks, {s['iterations_mean']:.1f} it, "
              f"{s['cpu_ms_per_solve']:.1f} ms; objective lower on {obj.get('lower_count')} / {obj['compared']}, "
              f"median {obj.get('diff_median')}")
    return result


if __name__ == "__main__":
    main()
