"""A tree-structured interior-point solver for the multi-stage NLP (``nmpc.solver: tree_ip``).

The NLP of :mod:`towkite.nmpc.problem` has a scenario tree with robust horizon 1: four chains of N stages that share
their first input. This module solves it with a small C solver, ``csrc/tree_ip.c``, that knows that shape:

* **Variables per chain and stage:** ``xi = [θ, φ, ψ, u_prev]`` and ``v = [u, σ]``. ``xi_0`` is fixed to the
  estimate, and the root input ``u_0`` is one variable shared by the four chains. The stacked formulation
  ties its four copies by non-anticipativity instead; both have the same solutions.
* **Algorithm:** IPOPT's primal-dual interior-point method, the one fatrop also implements. It uses
  monotone barrier updates from ``mu_init``, fraction to the boundary, a filter line search and inertia
  correction by a diagonal shift. It solves to ``NMPCSettings.interior_point_tol``, and its ``bound_push``
  initialisation is IPOPT's.
* **Newton step:** a tree Riccati recursion. Each chain is eliminated backwards with 4 × 4 cost-to-go
  matrices and 2 × 2 input blocks; the root ``(u_0, σ^1..4_0)`` is a 5 × 5 solve. Fixed-size loops in
  plain C replace a general OCP solver's block algebra.
* **Warm multipliers** (``nmpc.warm_start: primal_dual``): the workspace keeps the bound multipliers, height-row
  multipliers and costates at which the last successful solve left its first barrier problem (μ = ``mu_init``).
  A solve asked to (``warm_duals_next``, set by the controller for a warm-started call) starts from them shifted by
  one stage instead of IPOPT's initial ones; the primal guess is the caller's either way. That first barrier
  problem is what finds the better minima, and warm multipliers solve it in about 3 iterations instead of 7.6
  (docs/measurements.md#2026-12-18-warm-multipliers-warm_start-primal_dual). :meth:`TreeIPSolver.warm_state` and
  :meth:`TreeIPSolver.restore_warm_state` copy them out and back, so a replay starts where the recording did.
* **Derivatives:** exact, from four SX functions per stage (dynamics, cost, soft-height row, Lagrangian
  Hessian), generated into the same C file with common subexpressions merged (``cse``: the same operations on the
  same operands, so the same numbers). The first trial point of each line search is evaluated with its derivatives
  (and the multipliers the step gives it) instead of its values alone; it is accepted in most iterations, and then the
  next iteration starts from those derivatives instead of evaluating them again. The iterates are the same to the
  bit either way (:attr:`TreeIPSolver.trial_derivatives`); ``derivative_passes`` and ``value_passes`` in
  ``stats()`` count the evaluations of all stages with and without derivatives.
* **Lanes:** stage k of the four chains is evaluated in one call, a chain per SIMD lane: ``ts_stage_lanes`` and
  ``ts_val_lanes`` are ``ts_stage`` and ``ts_val`` emitted over a four-double vector type by
  :mod:`towkite.nmpc.lanes`, and the chains' Riccati recursions run together the same way. Each lane does the
  operations of the scalar code on its own numbers, so the iterates are the same to the bit
  (:attr:`TreeIPSolver.lane_evaluation` switches back to one call per stage and chain; tested). The library is
  compiled with ``-ffp-contract=off``, and the lane functions for AVX and for the x86-64 baseline; the loader picks
  one (the same numbers either way).
* **sin and cos** of the stage functions, scalar and in lanes, are the library's own (``csrc/tip_math.c``: fdlibm's
  reduction and kernels, below 1.5 units in the last place): the four lanes take one pass of vector operations, shared
  by sin and cos of one argument, where glibc's were called once per lane and saved and restored the rounding mode
  on each call. Made of IEEE additions and multiplications only, they give the same bits on every x86-64.

The library is compiled once per formulation into the cache of :mod:`towkite.compiled`. Its interface is three
C structs (:class:`SolveData`, :class:`SolveOptions`, :class:`SolveStats` mirror them) and the status codes of one
C table, whose names the library reports. The solver is called like an ``nlpsol``: stacked guess in, stacked
solution out, and ``stats()`` with ``return_status``, ``success`` and ``iter_count``.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import casadi as ca
import numpy as np

from towkite.compiled import CompiledLibrary, generated_library
from towkite.model import N_X, STATE_LOWER, STATE_UPPER, KiteModel
from towkite.nmpc.lanes import lane_preamble, lane_source
from towkite.nmpc.problem import N_SCEN, MultiStageNLP, NMPCSettings, OCPLayout, require_own_bounds

#: Sizes of a chain stage: xi = [x (3), u_prev], v = [u, σ].
N_XI, N_V = N_X + 1, 2
N_Z = N_XI + N_V
#: The C status code of a converged solve (TIP_SOLVED, the first entry of the C status table).
SOLVED = 0
SOURCE = Path(__file__).with_name("csrc") / "tree_ip.c"
#: The library's sin and cos (scalar and on the lanes), prepended to the generated stage functions.
MATH_SOURCE = Path(__file__).with_name("csrc") / "tip_math.c"
#: Compiler flags of the solver library (no -march: the same floating-point results on every x86-64).
CFLAGS = ("-O3", "-fPIC", "-shared", "-fno-math-errno", "-ffp-contract=off")


class SolveData(ctypes.Structure):
    """``tip_data_t``: the problem data of a solve."""

    _fields_ = [
        ("scenario", (ctypes.c_double * 2) * N_SCEN),  # (E0 [-], v0 [m/s]) per scenario
        ("x_lower", ctypes.c_double * N_X),  # kite-state bounds on the stages k >= 1 [rad]
        ("x_upper", ctypes.c_double * N_X),
        ("u_max", ctypes.c_double),  # |u| <= u_max
        ("eta", ctypes.c_double),  # height backoff [m]
    ]


class SolveOptions(ctypes.Structure):
    """``tip_options_t``: the options of a solve."""

    _fields_ = [("tol", ctypes.c_double), ("mu_init", ctypes.c_double), ("bound_push", ctypes.c_double),
                ("max_iter", ctypes.c_int), ("warm_duals", ctypes.c_int), ("trial_derivatives", ctypes.c_int),
                ("lanes", ctypes.c_int)]


class SolveStats(ctypes.Structure):
    """``tip_stats_t``: the outcome of a solve."""

    _fields_ = [("status", ctypes.c_int), ("iterations", ctypes.c_int), ("objective", ctypes.c_double),
                ("mu_final", ctypes.c_double), ("kkt_error", ctypes.c_double),
                ("inertia_corrections", ctypes.c_int), ("backtracks", ctypes.c_int), ("warm_duals", ctypes.c_int),
                ("mu_init_iterations", ctypes.c_int), ("derivative_passes", ctypes.c_int),
                ("value_passes", ctypes.c_int)]


def stage_functions(model: KiteModel, settings: NMPCSettings) -> list[ca.Function]:
    """The SX functions the C solver calls, in the order it expects them.

    ``ts_stage(xi, v, d, par, lam, y) -> (f, J, l, gl, c, gc, H)``: next chain state ``f``, its Jacobian
    ``J = ∂f/∂(xi, v)`` (4 × 6), stage cost ``l`` and its gradient, the soft-height row
    ``c = h(x_next) + σ − h_min − η`` (≥ 0) and its gradient, and the Hessian of ``l + lamᵀ f − y c``.
    ``d = (E0, v0)`` is the scenario; ``par = (η [m], 1 if the stage's thrust term counts else 0)``.
    ``ts_val(xi, v, d, par) -> (f, l, c)`` is the same without derivatives; ``ts_term(z, d) -> (l, gl, H)``
    and ``ts_tval(z, d) -> l`` are the thrust term at stage N on ``z = [xi, v]`` (v unused there).
    """
    F = model.rk4_step(settings.t_c, settings.rk4_substeps, name="tree_rk4")
    xi, v, d = ca.SX.sym("xi", N_XI), ca.SX.sym("v", N_V), ca.SX.sym("d", 2)
    par, lam, y = ca.SX.sym("par", 2), ca.SX.sym("lam", N_XI), ca.SX.sym("y")
    x, u_prev, u, sigma = xi[:N_X], xi[N_X], v[0], v[1]
    weight = 1.0 / N_SCEN
    x_next = F(x, u, d[0], d[1])
    f = ca.vertcat(x_next, u)
    thrust = -weight * settings.w_F * model.thrust(x, u_prev, d[0], d[1])
    cost = weight * (settings.w_u * (u - u_prev) ** 2 + settings.w_s * sigma**2) + par[1] * thrust
    c = model.height(x_next) + sigma - model.params.h_min - par[0]
    z = ca.vertcat(xi, v)
    jac = ca.jacobian(f, z)
    require_jacobian_structure(jac)
    hess = ca.hessian(cost + ca.dot(lam, f) - y * c, z)[0]
    dense = ca.densify
    opts = {"cse": True}
    stage = ca.Function("ts_stage", [xi, v, d, par, lam, y],
                        [f, dense(jac), cost, dense(ca.gradient(cost, z)), c, dense(ca.gradient(c, z)),
                         dense(hess)], opts)
    value = ca.Function("ts_val", [xi, v, d, par], [f, cost, c], opts)
    zN = ca.SX.sym("z", N_Z)
    lN = -weight * settings.w_F * model.thrust(zN[:N_X], zN[N_X], d[0], d[1])
    term = ca.Function("ts_term", [zN, d], [lN, dense(ca.gradient(lN, zN)), dense(ca.hessian(lN, zN)[0])], opts)
    term_value = ca.Function("ts_tval", [zN, d], [lN], opts)
    return [stage, value, term, term_value]


def require_jacobian_structure(jac: ca.SX) -> None:
    """Raise RuntimeError unless ``jac`` = ∂f/∂(xi, v) (4 × 6) has the structure ``csrc/tree_ip.c`` relies on.

    The C Riccati step skips the zero columns of u_prev and σ in the rows of the kite states and takes the row of
    the next u_prev as the unit row of u (f = [x_next(x, u), u]).
    """
    zero_cols = jac[:N_X, [N_X, N_Z - 1]]
    unit_row = ca.densify(jac[N_X, :])
    if zero_cols.nnz() > 0 or not unit_row.is_constant() or \
            not np.array_equal(np.array(ca.DM(unit_row)).ravel(), np.eye(N_Z)[N_XI]):
        raise RuntimeError("tree_ip: the stage dynamics must be f = [x_next(x, u), u] (x_next independent of "
                           "u_prev and σ): csrc/tree_ip.c's Riccati step skips those Jacobian entries; change its "
                           "loops with the formulation")


def generate_source(model: KiteModel, settings: NMPCSettings) -> str:
    """C source of the solver library: the lane preamble, the library's sin and cos (``csrc/tip_math.c``), the generated
    stage functions and their lane versions (:mod:`towkite.nmpc.lanes`), and ``csrc/tree_ip.c``."""
    gen = ca.CodeGenerator("towkite_tree_ip.c", {"with_header": False, "verbose": False})
    functions = stage_functions(model, settings)
    for fn in functions:
        gen.add(fn)
    stage, value = functions[:2]
    lanes = [lane_source(stage, "ts_stage_lanes", N_SCEN), lane_source(value, "ts_val_lanes", N_SCEN)]
    parts = [lane_preamble(N_SCEN, provided=("sin", "cos")), MATH_SOURCE.read_text(), gen.dump(), *lanes,
             SOURCE.read_text()]
    return "\n".join(parts)


def compiled_library(model: KiteModel, settings: NMPCSettings, root: Path | None = None) -> CompiledLibrary:
    """Generate and compile (or load from the cache under ``root``, None: the user cache) the solver library."""
    return generated_library(lambda: generate_source(model, settings), CFLAGS, root)


def stacked_index(horizon: int) -> np.ndarray:
    """Index into the stacked decision vector of every entry of the solver's ``z`` (-1: no such variable).

    ``z`` has shape (4, N + 1, 6), chain-major; see :class:`towkite.nmpc.problem.OCPLayout` for the stacked one.
    """
    layout = OCPLayout(horizon)
    return np.concatenate([layout.scenario_index(k, s) for s in range(N_SCEN) for k in range(horizon + 1)])


def _bind(path: Path) -> ctypes.CDLL:
    """The library at ``path`` with the signatures of its entry points, its structs checked against ours."""
    lib = ctypes.CDLL(str(path))
    lib.tip_status_count.restype = ctypes.c_int
    lib.tip_status_count.argtypes = []
    lib.tip_status_name.restype = ctypes.c_char_p
    lib.tip_status_name.argtypes = [ctypes.c_int]
    size = ctypes.POINTER(ctypes.c_size_t)
    lib.tip_struct_sizes.restype = None
    lib.tip_struct_sizes.argtypes = [size, size, size]
    lib.tip_create.restype = ctypes.c_int
    lib.tip_create.argtypes = [ctypes.c_int, ctypes.POINTER(ctypes.c_void_p)]
    lib.tip_free.restype = None
    lib.tip_free.argtypes = [ctypes.c_void_p]
    dbl = np.ctypeslib.ndpointer(dtype=np.float64, flags="C_CONTIGUOUS")
    lib.tip_multiplier_safeguard.restype = ctypes.c_double
    lib.tip_multiplier_safeguard.argtypes = [ctypes.c_double] * 3
    lib.tip_forget_duals.restype = None
    lib.tip_forget_duals.argtypes = [ctypes.c_void_p]
    lib.tip_duals_size.restype = ctypes.c_int
    lib.tip_duals_size.argtypes = [ctypes.c_void_p]
    lib.tip_get_duals.restype = ctypes.c_int
    lib.tip_get_duals.argtypes = [ctypes.c_void_p, dbl]
    lib.tip_set_duals.restype = None
    lib.tip_set_duals.argtypes = [ctypes.c_void_p, dbl, ctypes.c_int]
    lib.tip_solve.restype = ctypes.c_int
    lib.tip_solve.argtypes = [ctypes.c_void_p, dbl, ctypes.POINTER(SolveData), ctypes.POINTER(SolveOptions),
                              ctypes.POINTER(SolveStats)]
    sizes = [ctypes.c_size_t() for _ in range(3)]
    lib.tip_struct_sizes(*(ctypes.byref(s) for s in sizes))
    for struct, c_size in zip((SolveData, SolveOptions, SolveStats), sizes):
        if ctypes.sizeof(struct) != c_size.value:
            raise RuntimeError(f"tree_ip: {struct.__name__} has {ctypes.sizeof(struct)} bytes but the library "
                               f"{path} expects {c_size.value}; csrc/tree_ip.c and tree_ip.py disagree")
    return lib


class TreeIPSolver:
    """The C tree interior-point solver, called like the stacked problem's ``nlpsol``.

    Parameters
    ----------
    problem : towkite.nmpc.problem.MultiStageNLP
        The stacked NLP: its bounds are checked on every call (the solver has them built in).
    settings : towkite.nmpc.problem.NMPCSettings
        Horizon, weights, scenarios, ``interior_point_tol``, ``mu_init``, ``bound_push``, ``max_iter``.
    model : towkite.model.KiteModel
        The kite model.
    """

    def __init__(self, problem: MultiStageNLP, settings: NMPCSettings, model: KiteModel) -> None:
        self.problem, self.settings = problem, settings
        self.library = compiled_library(model, settings)
        lib = _bind(self.library.path)
        self._lib = lib
        #: Recorded name of each C status code (the library's status table).
        self.status_names = {code: lib.tip_status_name(code).decode() for code in range(lib.tip_status_count())}
        mem = ctypes.c_void_p()
        code = lib.tip_create(settings.horizon, ctypes.byref(mem))
        if code != SOLVED:
            raise RuntimeError(f"tree_ip: could not create the solver workspace for nmpc.horizon = "
                               f"{settings.horizon} ({self.status_names.get(code, code)})")
        self._mem = mem
        index = stacked_index(settings.horizon)
        self._used = index >= 0  # entries of z that are variables (stage N has no input)
        self._source = index[self._used]  # their places in the stacked vector
        self._z = np.zeros(index.size)
        self._data = SolveData()
        for s, (E0, v0) in enumerate(settings.scenarios):
            self._data.scenario[s][0], self._data.scenario[s][1] = E0, v0
        self._data.x_lower[:] = [float(b) for b in STATE_LOWER]
        self._data.x_upper[:] = [float(b) for b in STATE_UPPER]
        self._data.u_max = model.params.u_max
        self._options = SolveOptions(tol=settings.interior_point_tol, mu_init=settings.mu_init,
                                     bound_push=settings.bound_push, max_iter=settings.max_iter,
                                     warm_duals=0, trial_derivatives=1, lanes=1)
        self._out = SolveStats()
        #: Set True to start the next solve from the stored multipliers (``warm_start: primal_dual``; reset by the
        #: solve). :meth:`towkite.nmpc.controller.MultiStageNMPC.solve` sets it for a warm-started call.
        self.warm_duals_next = False
        #: Evaluate the first trial of each line search with its derivatives and reuse them when it is accepted
        #: (True). False evaluates values only, as the solver did before; the iterates are the same to the bit
        #: (tested), so it exists for that test.
        self.trial_derivatives = True
        #: Evaluate stage k of the four chains in one call, a chain per SIMD lane (True), or one CasADi call per
        #: stage (False); the numbers are the same to the bit (tested), so it exists for that test.
        self.lane_evaluation = True
        self._refs = (ctypes.byref(self._data), ctypes.byref(self._options), ctypes.byref(self._out))
        self._stats: dict = {}

    def __del__(self) -> None:
        mem, lib = getattr(self, "_mem", None), getattr(self, "_lib", None)
        if mem and lib is not None:
            lib.tip_free(mem)
            self._mem = None

    def __call__(self, *, x0, p, lbx, ubx, lbg, ubg) -> dict:
        pr = self.problem
        require_own_bounds(pr, "tree_ip", lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        w0 = np.asarray(x0, dtype=float).ravel()
        p = np.asarray(p, dtype=float).ravel()
        z = self._z
        z[:] = 0.0
        z[self._used] = w0[self._source]
        z3 = z.reshape(-1, self.settings.horizon + 1, N_Z)
        z3[:, 0, :N_X] = p[:N_X]
        z3[:, 0, N_X] = p[N_X]
        self._data.eta = p[N_X + 1]
        out = self._out
        self._options.warm_duals = int(self.warm_duals_next and self.settings.warm_start == "primal_dual")
        self.warm_duals_next = False
        self._options.trial_derivatives = int(self.trial_derivatives)
        self._options.lanes = int(self.lane_evaluation)
        code = self._lib.tip_solve(self._mem, z, *self._refs)
        w = np.empty(pr.layout.n_w)
        w[self._source] = z[self._used]
        self._stats = {"return_status": self.status_names.get(code, f"code_{code}"), "success": code == SOLVED,
                       "iter_count": out.iterations, "objective": out.objective, "mu_final": out.mu_final,
                       "kkt_error": out.kkt_error, "inertia_corrections": out.inertia_corrections,
                       "backtracks": out.backtracks, "warm_duals": bool(out.warm_duals),
                       "mu_init_iterations": out.mu_init_iterations, "derivative_passes": out.derivative_passes,
                       "value_passes": out.value_passes}
        return {"x": w, "f": out.objective}

    def forget_warm_start(self) -> None:
        """Forget the stored multipliers (``warm_start: primal_dual``): the next solve starts from IPOPT's."""
        self._lib.tip_forget_duals(self._mem)

    def warm_state(self) -> np.ndarray | None:
        """A copy of the stored multipliers the next ``primal_dual`` solve would start from; None if none are stored."""
        out = np.empty(self._lib.tip_duals_size(self._mem))
        return out if self._lib.tip_get_duals(self._mem, out) else None

    def restore_warm_state(self, state: np.ndarray | None) -> None:
        """Store ``state`` (from :meth:`warm_state`) as the multipliers of the next solve; None forgets them."""
        if state is None:
            self.forget_warm_start()
            return
        state = np.ascontiguousarray(state, dtype=float)
        if state.size != self._lib.tip_duals_size(self._mem):
            raise ValueError(f"tree_ip: a warm state of {state.size} values for a workspace of "
                             f"{self._lib.tip_duals_size(self._mem)}: it comes from another horizon")
        self._lib.tip_set_duals(self._mem, state, 1)

    def stats(self) -> dict:
        return dict(self._stats)
