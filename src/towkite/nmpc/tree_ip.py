"""A tree-structured interior-point solver for the multi-stage NLP (``nmpc_solver.name: tree_ip``).

The NLP of :mod:`towkite.nmpc.problem` has a scenario tree with robust horizon 1: four chains of N stages that share
their first input. This module solves it with a small C solver, ``csrc/tree_ip.c``, that knows that shape:

* **Variables per chain and stage:** ``xi = [θ, φ, ψ, u_prev]`` and ``v = [u, σ]``. ``xi_0`` is fixed to the
  estimate, and the root input ``u_0`` is one variable shared by the four chains. The stacked formulation
  ties its four copies by non-anticipativity instead; both have the same solutions.
* **Algorithm:** IPOPT's primal-dual interior-point method, the one fatrop also implements. It uses
  monotone barrier updates from ``mu_init``, fraction to the boundary, a filter line search and inertia
  correction by a diagonal shift. It solves to ``nmpc_solver.tree_ip.tol``, and its ``bound_push``
  initialisation is IPOPT's.
* **Newton step:** a tree Riccati recursion. Each chain is eliminated backwards with 4 × 4 cost-to-go
  matrices and 2 × 2 input blocks; the root ``(u_0, σ^1..4_0)`` is a 5 × 5 solve. Fixed-size loops in
  plain C replace a general OCP solver's block algebra.
* **Warm multipliers** (``nmpc_solver.tree_ip.warm_start: primal_dual``): the workspace keeps the bound multipliers,
  height-row multipliers and costates at which the last successful solve left its first barrier problem (μ =
  ``mu_init``). A solve asked to (``warm_duals_next``, set by the controller for a warm-started call) starts from them
  shifted by one stage instead of IPOPT's initial ones; the primal guess is the caller's either way. That first barrier
  problem is what finds the better minima, and warm multipliers solve it in about 3 iterations instead of 7.6
  (docs/measurements.md#2026-12-18-warm-multipliers-warm_start-primal_dual). :meth:`TreeIPSolver.warm_state` and
  :meth:`TreeIPSolver.restore_warm_state` copy them out and back, so a replay starts where the recording did.
* **Derivatives:** exact, from four SX functions (a stage's dynamics, cost, soft-height row and Lagrangian Hessian;
  their values alone; the thrust term at stage N with and without derivatives), common subexpressions merged
  (``cse``). The first trial point of each line search is evaluated with its derivatives (and the multipliers the step
  gives it); it is accepted in most iterations, and then the next iteration starts from those derivatives instead of
  evaluating them again. ``derivative_passes`` and ``value_passes`` in ``stats()`` count the evaluations of all
  stages with and without derivatives.
* **Lanes:** stage k of the four chains is evaluated in one call, a chain per SIMD lane: the four functions are
  emitted over a four-double vector type by :mod:`towkite.nmpc.lanes` (``ts_stage_lanes`` …), and the chains' Riccati
  recursions run together the same way. Each lane does the operations of CasADi's scalar C code of the function on
  its own numbers, so the numbers are that code's to the bit (``tests/test_tree_ip.py`` keeps CasADi's scalar code as
  the reference it compares them with). The library is compiled with ``-ffp-contract=off``, and the lane code for AVX
  and for the x86-64 baseline; the loader picks one (the same numbers either way).
* **sin and cos** of the stage functions are the library's own (``csrc/tip_math.h``: fdlibm's reduction and kernels,
  below 1.5 units in the last place): the four lanes take one pass of vector operations, shared by sin and cos of one
  argument, where glibc's were called once per lane and saved and restored the rounding mode on each call. Made of
  IEEE additions and multiplications only, they give the same bits on every x86-64.

The library is a C library in HPIPM's manner: ``csrc/tree_ip.h`` is its interface (the problem, options, workspace
and statistics structs, the status codes), ``csrc/tree_ip.c`` the algorithm, and the generated stage functions a unit
of their own (``tip_stages.c``, :func:`stage_unit`) compiled against the header; the workspace is one block the
caller allocates, of the size ``tip_memsize`` gives. It is compiled once per formulation into the cache of
:mod:`towkite.compiled`. :class:`SolveData`, :class:`SolveOptions` and :class:`SolveStats` mirror the structs, and
:func:`_bind` checks them against the library's own layout table field by field (name, type, offset, size). The
solver is called like an ``nlpsol``: stacked guess in, stacked solution out, and ``stats()`` with ``return_status``,
``success`` and ``iter_count``.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import casadi as ca
import numpy as np

from towkite.compiled import CompiledLibrary, generated_library
from towkite.model import N_X, STATE_LOWER, STATE_UPPER, KiteModel
from towkite.nmpc.lanes import lane_source
from towkite.nmpc.problem import N_SCEN, MultiStageNLP, NMPCProblem, OCPLayout, require_own_bounds
from towkite.nmpc.settings import TreeIPOptions

#: Sizes of a chain stage: xi = [x (3), u_prev], v = [u, σ].
N_XI, N_V = N_X + 1, 2
N_Z = N_XI + N_V
#: The C status code of a converged solve (TIP_SOLVED, the first entry of the C status table).
SOLVED = 0
CSRC = Path(__file__).with_name("csrc")
#: The library's own files: its interface, its lane type with sin and cos, and the algorithm.
LIBRARY_FILES = ("tree_ip.h", "tip_math.h", "tree_ip.c")
#: The unit of the generated stage functions.
STAGE_UNIT = "tip_stages.c"
#: Compiler flags of the solver library (no -march: the same floating-point results on every x86-64).
CFLAGS = ("-O3", "-fPIC", "-shared", "-fno-math-errno", "-ffp-contract=off")
#: Alignment of the workspace block [bytes] (TIP_MEM_ALIGN).
MEM_ALIGN = 64


class SolveData(ctypes.Structure):
    """``tip_data_t``: the problem data of a solve."""

    _fields_ = [
        ("scenario", (ctypes.c_double * 2) * N_SCEN),  # (E0 [-], v0 [m/s]) per scenario
        ("x_lower", ctypes.c_double * N_X),  # kite-state bounds on the stages k >= 1 [rad]
        ("x_upper", ctypes.c_double * N_X),
        ("u_max", ctypes.c_double),  # input bound, |u| <= u_max [-]
        ("eta", ctypes.c_double),  # height backoff [m]
    ]


class SolveOptions(ctypes.Structure):
    """``tip_options_t``: the options of a solve (``csrc/tree_ip.h`` documents each and their ranges;
    ``tip_default_options`` sets the defaults, IPOPT's where it has the option)."""

    _fields_ = [(name, ctypes.c_double) for name in (
        "tol", "mu_init", "bound_push", "mu_linear_decrease_factor", "mu_superlinear_decrease_power",
        "barrier_tol_factor", "mu_min_divisor", "tau_min", "kappa_sigma", "s_max", "gamma_theta", "gamma_phi", "delta",
        "s_phi", "s_theta", "eta_phi", "alpha_min_frac", "alpha_min_floor", "theta_max_fact", "theta_min_fact",
        "first_hessian_perturbation", "min_hessian_perturbation", "max_hessian_perturbation",
        "perturb_inc_fact_first", "perturb_inc_fact", "perturb_dec_divisor")] + [
        ("max_iter", ctypes.c_int), ("warm_duals", ctypes.c_int)]


class SolveStats(ctypes.Structure):
    """``tip_stats_t``: the outcome of a solve."""

    _fields_ = [("status", ctypes.c_int), ("iterations", ctypes.c_int), ("objective", ctypes.c_double),
                ("mu_final", ctypes.c_double), ("kkt_error", ctypes.c_double),
                ("inertia_corrections", ctypes.c_int), ("backtracks", ctypes.c_int), ("warm_duals", ctypes.c_int),
                ("mu_init_iterations", ctypes.c_int), ("derivative_passes", ctypes.c_int),
                ("value_passes", ctypes.c_int)]


class _Field(ctypes.Structure):
    """``tip_field_t``: one entry of the library's layout table."""

    _fields_ = [("name", ctypes.c_char_p), ("type", ctypes.c_char_p), ("offset", ctypes.c_size_t),
                ("size", ctypes.c_size_t)]


#: The mirrors in the order of ``tip_struct_t``.
MIRRORS = (SolveData, SolveOptions, SolveStats)
_C_TYPES = {"double": ctypes.c_double, "int": ctypes.c_int}


def stage_functions(model: KiteModel, ocp: NMPCProblem) -> list[ca.Function]:
    """The SX functions of ``ocp`` the C solver calls, in the order it expects them.

    ``ts_stage(xi, v, d, par, lam, y) -> (f, J, l, gl, c, gc, H)``: next chain state ``f``, its Jacobian
    ``J = ∂f/∂(xi, v)`` (4 × 6), stage cost ``l`` and its gradient, the soft-height row
    ``c = h(x_next) + σ − h_min − η`` (≥ 0) and its gradient, and the Hessian of ``l + lamᵀ f − y c``.
    ``d = (E0, v0)`` is the scenario; ``par = (η [m], 1 if the stage's thrust term counts else 0)``.
    ``ts_val(xi, v, d, par) -> (f, l, c)`` is the same without derivatives; ``ts_term(z, d) -> (l, gl, H)``
    and ``ts_tval(z, d) -> l`` are the thrust term at stage N on ``z = [xi, v]`` (v unused there).
    """
    F = model.rk4_step(ocp.t_c, ocp.rk4_substeps, name="tree_rk4")
    xi, v, d = ca.SX.sym("xi", N_XI), ca.SX.sym("v", N_V), ca.SX.sym("d", 2)
    par, lam, y = ca.SX.sym("par", 2), ca.SX.sym("lam", N_XI), ca.SX.sym("y")
    x, u_prev, u, sigma = xi[:N_X], xi[N_X], v[0], v[1]
    weight = 1.0 / N_SCEN
    x_next = F(x, u, d[0], d[1])
    f = ca.vertcat(x_next, u)
    thrust = -weight * ocp.w_F * model.thrust(x, u_prev, d[0], d[1])
    cost = weight * (ocp.w_u * (u - u_prev) ** 2 + ocp.w_s * sigma**2) + par[1] * thrust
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
    lN = -weight * ocp.w_F * model.thrust(zN[:N_X], zN[N_X], d[0], d[1])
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


def stage_unit(model: KiteModel, ocp: NMPCProblem) -> str:
    """C source of the generated unit: the four :func:`stage_functions` on the four chains' lanes
    (``ts_stage_lanes``, ``ts_val_lanes``, ``ts_term_lanes``, ``ts_tval_lanes``, declared by ``csrc/tree_ip.h``)."""
    lanes = [lane_source(fn, f"{fn.name()}_lanes", N_SCEN, storage="") for fn in stage_functions(model, ocp)]
    head = f"/* {STAGE_UNIT}: the stage functions of one formulation, generated by towkite.nmpc.tree_ip. */\n"
    return head + '#include "tree_ip.h"\n#include "tip_math.h"\n\n' + "\n".join(lanes)


def library_sources(model: KiteModel, ocp: NMPCProblem) -> dict[str, str]:
    """The solver library's files: ``csrc/``'s header, math header and algorithm, and the generated stage unit."""
    return {**{name: (CSRC / name).read_text() for name in LIBRARY_FILES}, STAGE_UNIT: stage_unit(model, ocp)}


def compiled_library(model: KiteModel, ocp: NMPCProblem, root: Path | None = None) -> CompiledLibrary:
    """Generate and compile (or load from the cache under ``root``, None: the user cache) the solver library of
    ``ocp``."""
    return generated_library(lambda: library_sources(model, ocp), CFLAGS, root)


def stacked_index(horizon: int) -> np.ndarray:
    """Index into the stacked decision vector of every entry of the solver's ``z`` (-1: no such variable).

    ``z`` has shape (4, N + 1, 6), chain-major; see :class:`towkite.nmpc.problem.OCPLayout` for the stacked one.
    """
    layout = OCPLayout(horizon)
    return np.concatenate([layout.scenario_index(k, s) for s in range(N_SCEN) for k in range(horizon + 1)])


def check_mirror(lib: ctypes.CDLL, which: int, mirror: type[ctypes.Structure]) -> None:
    """Raise RuntimeError unless ``mirror`` has the fields of the library's struct ``which`` (``tip_struct_t``): the
    same names in the same order, each of the same element type, offset and size, and the same total size."""
    fields, size = ctypes.POINTER(_Field)(), ctypes.c_size_t()
    count = lib.tip_fields(which, ctypes.byref(fields), ctypes.byref(size))
    if count < 0:
        raise RuntimeError(f"tree_ip: the library has no struct {which} to check {mirror.__name__} against")
    c_fields = [(fields[i].name.decode(), fields[i].type.decode(), fields[i].offset, fields[i].size)
                for i in range(count)]
    ours = []
    for name, ctype in mirror._fields_:
        element = ctype
        while hasattr(element, "_type_") and hasattr(element, "_length_"):
            element = element._type_
        kind = next((k for k, v in _C_TYPES.items() if v is element), element.__name__)
        ours.append((name, kind, getattr(mirror, name).offset, getattr(mirror, name).size))
    if ours != c_fields or ctypes.sizeof(mirror) != size.value:
        wrong = next(((o, c) for o, c in zip(ours, c_fields) if o != c), (ours[len(c_fields):], c_fields[len(ours):]))
        raise RuntimeError(f"tree_ip: {mirror.__name__} does not mirror the library's struct (ours, the library's "
                           f"(name, type, offset, size): {wrong}; {ctypes.sizeof(mirror)} against {size.value} "
                           "bytes); make tree_ip.py's mirror match csrc/tree_ip.h")


def _bind(path: Path) -> ctypes.CDLL:
    """The library at ``path`` with the signatures of its entry points, its structs checked against ours."""
    lib = ctypes.CDLL(str(path))
    lib.tip_status_count.restype = ctypes.c_int
    lib.tip_status_count.argtypes = []
    lib.tip_status_name.restype = ctypes.c_char_p
    lib.tip_status_name.argtypes = [ctypes.c_int]
    lib.tip_fields.restype = ctypes.c_int
    lib.tip_fields.argtypes = [ctypes.c_int, ctypes.POINTER(ctypes.POINTER(_Field)), ctypes.POINTER(ctypes.c_size_t)]
    lib.tip_memsize.restype = ctypes.c_size_t
    lib.tip_memsize.argtypes = [ctypes.c_int, ctypes.c_int]
    lib.tip_create.restype = ctypes.c_int
    lib.tip_create.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_void_p, ctypes.POINTER(ctypes.c_void_p)]
    lib.tip_default_options.restype = None
    lib.tip_default_options.argtypes = [ctypes.POINTER(SolveOptions)]
    dbl = np.ctypeslib.ndpointer(dtype=np.float64, flags="C_CONTIGUOUS")
    lib.tip_multiplier_safeguard.restype = ctypes.c_double
    lib.tip_multiplier_safeguard.argtypes = [ctypes.c_double] * 4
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
    for which, mirror in enumerate(MIRRORS):
        check_mirror(lib, which, mirror)
    return lib


class Workspace:
    """The library's workspace for horizon ``horizon`` and solves of at most ``max_iter`` iterations: one block of
    ``tip_memsize`` bytes, aligned to :data:`MEM_ALIGN`, that ``tip_create`` lays it out in (freed with this object).

    Raises
    ------
    RuntimeError
        If the library refuses the horizon or ``max_iter`` (its status names which).
    """

    def __init__(self, lib: ctypes.CDLL, horizon: int, max_iter: int, status_names: dict[int, str]) -> None:
        size = lib.tip_memsize(horizon, max_iter)
        self._block = np.zeros(size + MEM_ALIGN, dtype=np.uint8)
        start = -self._block.ctypes.data % MEM_ALIGN
        self.bytes = size
        self.address = self._block.ctypes.data + start
        self.handle = ctypes.c_void_p()
        code = lib.tip_create(horizon, max_iter, ctypes.c_void_p(self.address), ctypes.byref(self.handle))
        if code != SOLVED:
            raise RuntimeError(f"tree_ip: could not lay out the solver workspace for nmpc.horizon = {horizon}, "
                               f"nmpc_solver.tree_ip.max_iter = {max_iter} ({status_names.get(code, code)})")


class TreeIPSolver:
    """The C tree interior-point solver, called like the stacked problem's ``nlpsol``.

    Parameters
    ----------
    problem : towkite.nmpc.problem.MultiStageNLP
        The stacked NLP: its bounds are checked on every call (the solver has them built in).
    ocp : towkite.nmpc.problem.NMPCProblem
        Horizon, weights, scenarios.
    options : towkite.nmpc.settings.TreeIPOptions
        ``tol``, ``max_iter``, ``mu_init``, ``bound_push``, ``warm_start``.
    model : towkite.model.KiteModel
        The kite model.
    """

    def __init__(self, problem: MultiStageNLP, ocp: NMPCProblem, options: TreeIPOptions, model: KiteModel) -> None:
        self.problem, self.options = problem, options
        self.library = compiled_library(model, ocp)
        lib = _bind(self.library.path)
        self._lib = lib
        #: Recorded name of each C status code (the library's status table).
        self.status_names = {code: lib.tip_status_name(code).decode() for code in range(lib.tip_status_count())}
        self.workspace = Workspace(lib, ocp.horizon, options.max_iter, self.status_names)
        self._mem = self.workspace.handle
        index = stacked_index(ocp.horizon)
        self._used = index >= 0  # entries of z that are variables (stage N has no input)
        self._source = index[self._used]  # their places in the stacked vector
        self._z = np.zeros(index.size)
        self._data = SolveData()
        for s, (E0, v0) in enumerate(ocp.scenarios):
            self._data.scenario[s][0], self._data.scenario[s][1] = E0, v0
        self._data.x_lower[:] = [float(b) for b in STATE_LOWER]
        self._data.x_upper[:] = [float(b) for b in STATE_UPPER]
        self._data.u_max = model.params.u_max
        self._options = SolveOptions()
        lib.tip_default_options(ctypes.byref(self._options))
        self._options.tol, self._options.mu_init = options.tol, options.mu_init
        self._options.bound_push, self._options.max_iter = options.bound_push, options.max_iter
        self._out = SolveStats()
        #: Set True to start the next solve from the stored multipliers (``warm_start: primal_dual``; reset by the
        #: solve). :meth:`towkite.nmpc.controller.MultiStageNMPC.solve` sets it for a warm-started call.
        self.warm_duals_next = False
        self._refs = (ctypes.byref(self._data), ctypes.byref(self._options), ctypes.byref(self._out))
        self._stats: dict = {}

    def __call__(self, *, x0, p, lbx, ubx, lbg, ubg) -> dict:
        pr = self.problem
        require_own_bounds(pr, "tree_ip", lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        w0 = np.asarray(x0, dtype=float).ravel()
        p = np.asarray(p, dtype=float).ravel()
        z = self._z
        z[:] = 0.0
        z[self._used] = w0[self._source]
        z3 = z.reshape(-1, pr.layout.horizon + 1, N_Z)
        z3[:, 0, :N_X] = p[:N_X]
        z3[:, 0, N_X] = p[N_X]
        self._data.eta = p[N_X + 1]
        out = self._out
        self._options.warm_duals = int(self.warm_duals_next and self.options.warm_start == "primal_dual")
        self.warm_duals_next = False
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
