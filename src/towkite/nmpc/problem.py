"""The multi-stage (scenario-tree) robust NMPC problem of the kite, paper eq. (8), (14), (15), apart from any solver.

Robust horizon 1: four scenarios d_s = (E0, v0) ∈ {4, 6} × {7, 13} branch at the root and stay constant;
their first inputs are tied (non-anticipativity). The four scenarios are stacked into one optimal-control
problem (OCP) so that a structure-exploiting solver sees one stage-wise problem:

* stage state  X_k = [x^1, x^2, x^3, x^4, u_prev^1..4]   (16 = 4 × 3 kite states + 4 previous inputs),
* stage input  U_k = [u^1..4, σ^1..4]                    (8 = 4 inputs + 4 height slacks),
* dynamics     x^s_{k+1} = F(x^s_k, u^s_k; d_s) (RK4, ``rk4_substeps`` per t_c), u_prev^s_{k+1} = u^s_k,
* cost         Σ_s ω_s Σ_k [ −w_F T_F(x^s_{k+1}, u^s_k; d_s) + w_u (u^s_k − u^s_{k−1})² + w_s (σ^s_k)² ],
  where T_F(x_{k+1}, u_k) is evaluated at stage k + 1 from its state (x_{k+1}, u_prev = u_k),
* soft height  h_min + η − h(F(x^s_k, u^s_k; d_s)) ≤ σ^s_k, σ^s_k ≥ 0, with η a runtime parameter.

Variables are declared stage by stage (X_0, U_0, X_1, …, X_N) and each gap-closing constraint precedes the
path constraints of its stage, which is the layout that fatrop's structure detection needs. Every solver
(:mod:`towkite.nmpc.solver`) exchanges guesses and solutions in this stacked convention.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import casadi as ca
import numpy as np

from towkite.configuration import require_section_keys
from towkite.model import N_X, STATE_LOWER, STATE_UPPER, KiteModel

N_SCEN = 4
NXS = N_SCEN * N_X + N_SCEN  # stage state size (16)
NUS = 2 * N_SCEN  # stage input size (8)
N_PARAM = 5  # [theta, phi, psi] estimate, u_prev, eta


@dataclass(frozen=True)
class NMPCProblem:
    """The multi-stage NMPC's problem, apart from any solver (config section ``nmpc``; config/README.md#nmpc).

    Attributes
    ----------
    horizon : int
        Prediction horizon N [steps], ≥ 1.
    t_c : float
        Controller sampling time [s], > 0.
    rk4_substeps : int
        RK4 substeps per t_c in the prediction model.
    E0_scenarios, v0_scenarios : tuple of float
        Extreme values of E0 [-] and v0 [m/s], two each; the tree has their 4 combinations.
    w_F : float
        Thrust weight, per N.
    w_u : float
        Input-change weight, per unit of u squared.
    w_s : float
        Height-slack weight, per m².
    """

    horizon: int
    t_c: float
    rk4_substeps: int
    E0_scenarios: tuple[float, ...]
    v0_scenarios: tuple[float, ...]
    w_F: float
    w_u: float
    w_s: float

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"nmpc.horizon must be >= 1, got {self.horizon!r}")
        if self.t_c <= 0:
            raise ValueError(f"nmpc.t_c must be positive, got {self.t_c!r}")
        if len(self.E0_scenarios) != 2 or len(self.v0_scenarios) != 2:
            raise ValueError("nmpc.E0_scenarios and nmpc.v0_scenarios need exactly two values each")

    @property
    def scenarios(self) -> list[tuple[float, float]]:
        """The four (E0, v0) branches of the tree."""
        return [(e, v) for e in self.E0_scenarios for v in self.v0_scenarios]

    @classmethod
    def from_config(cls, section: Mapping[str, Any]) -> "NMPCProblem":
        """The problem from the config section ``nmpc``: every key required, unknown keys rejected."""
        cfg = dict(section)
        require_section_keys("nmpc", cfg, [f.name for f in fields(cls)],
                             hint=" (the solver's options are in nmpc_solver)")
        for key in ("E0_scenarios", "v0_scenarios"):
            cfg[key] = tuple(float(v) for v in cfg[key])
        return cls(**cfg)


@dataclass
class StageFunctions:
    """Per-stage SX functions of the stacked OCP (all evaluate one stage).

    ``dynamics(X, U) -> X_next``, ``path(X, U, eta) -> h_min + η − h(x_next) − σ`` (≤ 0),
    ``running_cost(X, U)`` (input change and slack terms) and ``thrust_cost(X)`` (−ω w_F T_F at a stage).
    """

    dynamics: ca.Function
    path: ca.Function
    running_cost: ca.Function
    thrust_cost: ca.Function


def build_stage_functions(model: KiteModel, problem: NMPCProblem) -> StageFunctions:
    """Stage functions of the stacked four-scenario OCP (see module docstring)."""
    F = model.rk4_step(problem.t_c, problem.rk4_substeps, name="nmpc_rk4")
    X = ca.SX.sym("X", NXS)
    U = ca.SX.sym("U", NUS)
    eta = ca.SX.sym("eta")
    weight = 1.0 / N_SCEN
    nxt, path, running, thrust = [], [], 0, 0
    h_min = model.params.h_min
    for s, (E0, v0) in enumerate(problem.scenarios):
        x_s, u_s, slack, u_prev = X[3 * s : 3 * s + 3], U[s], U[N_SCEN + s], X[N_SCEN * N_X + s]
        x_next = F(x_s, u_s, E0, v0)
        nxt.append(x_next)
        path.append(h_min + eta - model.height(x_next) - slack)
        running += weight * (problem.w_u * (u_s - u_prev) ** 2 + problem.w_s * slack**2)
        thrust += -weight * problem.w_F * model.thrust(x_s, u_prev, E0, v0)
    return StageFunctions(
        dynamics=ca.Function("stage_dynamics", [X, U], [ca.vertcat(*nxt, U[:N_SCEN])], ["X", "U"], ["X_next"]),
        path=ca.Function("stage_path", [X, U, eta], [ca.vertcat(*path)], ["X", "U", "eta"], ["g"]),
        running_cost=ca.Function("stage_running", [X, U], [running], ["X", "U"], ["l"]),
        thrust_cost=ca.Function("stage_thrust", [X], [thrust], ["X"], ["l"]),
    )


@dataclass
class OCPLayout:
    """Index bookkeeping of the flat decision vector ``w = [X_0, U_0, X_1, U_1, …, X_N]``."""

    horizon: int

    @property
    def n_w(self) -> int:
        return self.horizon * (NXS + NUS) + NXS

    def x_slice(self, k: int) -> slice:
        start = k * (NXS + NUS)
        return slice(start, start + NXS)

    def u_slice(self, k: int) -> slice:
        start = k * (NXS + NUS) + NXS
        return slice(start, start + NUS)

    def scenario_index(self, k: int, s: int) -> np.ndarray:
        """Indices in ``w`` of scenario ``s``'s variables at stage ``k``: [x (3), u_prev, u, σ].

        u and σ are -1 at k = N (the last stage has no input).
        """
        base = k * (NXS + NUS)
        u = [base + NXS + s, base + NXS + N_SCEN + s] if k < self.horizon else [-1, -1]
        return np.array([*(base + N_X * s + np.arange(N_X)), base + N_SCEN * N_X + s, *u], dtype=np.int64)

    def states(self, w: np.ndarray) -> np.ndarray:
        """Stage states, shape (N + 1, 16)."""
        w = np.asarray(w)
        return np.vstack([self._stage_rows(w)[:, :NXS], w[self.horizon * (NXS + NUS):][None, :]])

    def inputs(self, w: np.ndarray) -> np.ndarray:
        """Stage inputs, shape (N, 8)."""
        return self._stage_rows(np.asarray(w))[:, NXS:].copy()

    def shifted(self, w: np.ndarray) -> np.ndarray:
        """``w`` moved one stage earlier, its last state and input repeated (a new array)."""
        w = np.asarray(w)
        stage, last_u, last_x = NXS + NUS, self.u_slice(self.horizon - 1), self.x_slice(self.horizon)
        out = np.empty(self.n_w, dtype=w.dtype)
        out[: self.n_w - stage] = w[stage:]  # (x_k, u_k) <- (x_k+1, u_k+1), and x_N-1 <- x_N
        out[last_u] = w[last_u]
        out[last_x] = w[last_x]
        return out

    def pack(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`states` / :meth:`inputs`."""
        w = np.empty(self.n_w)
        rows = self._stage_rows(w)
        rows[:, :NXS] = states[: self.horizon]
        rows[:, NXS:] = inputs
        w[self.horizon * (NXS + NUS):] = states[self.horizon]
        return w

    def _stage_rows(self, w: np.ndarray) -> np.ndarray:
        """View of ``w``'s stages 0..N-1 as rows [X_k, U_k], shape (N, 24) (a view: writing it writes ``w``)."""
        return w[: self.horizon * (NXS + NUS)].reshape(self.horizon, NXS + NUS)


@dataclass
class MultiStageNLP:
    """The NLP of the stacked OCP with its bounds.

    Attributes
    ----------
    nlp : dict
        CasADi NLP ``{"x", "p", "f", "g"}`` in MX, ``p = [θ̂, φ̂, ψ̂, u_prev, η]``.
    lbw, ubw : numpy.ndarray
        Variable bounds.
    lbg, ubg : numpy.ndarray
        Constraint bounds.
    equality : list of bool
        Which constraints are equalities (fatrop needs it for structure detection).
    layout : OCPLayout
        Index bookkeeping.
    stages : StageFunctions
        The per-stage functions the NLP is made of.
    """

    nlp: dict
    lbw: np.ndarray
    lbg: np.ndarray
    ubw: np.ndarray
    ubg: np.ndarray
    equality: list[bool]
    layout: OCPLayout
    stages: StageFunctions = field(repr=False)


def build_nlp(model: KiteModel, problem: NMPCProblem) -> MultiStageNLP:
    """Assemble the multi-stage NLP from mapped stage functions."""
    stages = build_stage_functions(model, problem)
    N = problem.horizon
    layout = OCPLayout(N)
    p = ca.MX.sym("p", N_PARAM)
    Xs = [ca.MX.sym(f"X_{k}", NXS) for k in range(N + 1)]
    Us = [ca.MX.sym(f"U_{k}", NUS) for k in range(N)]
    X_mat, U_mat = ca.horzcat(*Xs[:N]), ca.horzcat(*Us)
    dyn = stages.dynamics.map(N)(X_mat, U_mat)
    path = stages.path.map(N)(X_mat, U_mat, p[4])
    cost = ca.sum2(stages.running_cost.map(N)(X_mat, U_mat)) + ca.sum2(stages.thrust_cost.map(N)(ca.horzcat(*Xs[1:])))

    u_max = model.params.u_max
    x_lo = np.r_[np.tile(STATE_LOWER, N_SCEN), np.full(N_SCEN, -np.inf)]
    x_hi = np.r_[np.tile(STATE_UPPER, N_SCEN), np.full(N_SCEN, np.inf)]
    u_lo = np.r_[np.full(N_SCEN, -u_max), np.zeros(N_SCEN)]
    u_hi = np.r_[np.full(N_SCEN, u_max), np.full(N_SCEN, np.inf)]
    x0 = ca.vertcat(ca.repmat(p[:3], N_SCEN, 1), ca.repmat(p[3], N_SCEN, 1))

    g, lbg, ubg, lbw, ubw, w = [], [], [], [], [], []

    def add(expr: ca.MX, lo: float | np.ndarray, hi: float | np.ndarray) -> None:
        n = expr.shape[0]
        g.append(expr)
        lbg.append(np.broadcast_to(lo, (n,)))
        ubg.append(np.broadcast_to(hi, (n,)))

    for k in range(N):
        w += [Xs[k], Us[k]]
        add(Xs[k + 1] - dyn[:, k], 0.0, 0.0)  # gap closing first: fatrop's structure detection
        if k == 0:
            lbw.append(np.full(NXS, -np.inf))
            ubw.append(np.full(NXS, np.inf))
            add(Xs[0] - x0, 0.0, 0.0)  # initial condition x_0 = x̂ (with u_prev)
            add(Us[0][1:N_SCEN] - Us[0][0], 0.0, 0.0)  # non-anticipativity
        else:
            lbw.append(x_lo)
            ubw.append(x_hi)
        lbw.append(u_lo)
        ubw.append(u_hi)
        add(path[:, k], -np.inf, 0.0)
    w.append(Xs[N])
    lbw.append(x_lo)
    ubw.append(x_hi)
    lbg_arr, ubg_arr = np.concatenate(lbg), np.concatenate(ubg)
    return MultiStageNLP(
        nlp={"x": ca.vertcat(*w), "p": p, "f": cost, "g": ca.vertcat(*g)},
        lbw=np.concatenate(lbw), ubw=np.concatenate(ubw), lbg=lbg_arr, ubg=ubg_arr,
        equality=[bool(lo == hi) for lo, hi in zip(lbg_arr, ubg_arr)], layout=layout, stages=stages,
    )


def require_own_bounds(problem: MultiStageNLP, solver: str, **bounds) -> None:
    """Raise ValueError unless every given bound (``lbx``, ``ubx``, ``lbg``, ``ubg``) is ``problem``'s own.

    For solvers that build the bounds in (they map or know them) and accept the nlpsol call only for its form.
    """
    own = {"lbx": problem.lbw, "ubx": problem.ubw, "lbg": problem.lbg, "ubg": problem.ubg}
    for name, given in bounds.items():
        if given is own[name]:  # the controller passes the problem's own arrays: nothing to compare
            continue
        if not np.array_equal(np.asarray(given, dtype=float).ravel(), own[name]):
            raise ValueError(f"{solver} solves the problem's own bounds only ({name} differs)")
