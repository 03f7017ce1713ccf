"""The robust multi-stage NMPC controller of the kite: warm starts, retries and fallbacks around one NLP solve.

The problem is :mod:`towkite.nmpc.problem` (four scenarios stacked into one OCP); its solver comes from the one
factory, :func:`towkite.nmpc.solver.create_solver`, as ``nmpc_solver.name`` names it. The controller exchanges guesses
and solutions with every solver in the stacked convention of :class:`towkite.nmpc.problem.OCPLayout`.
"""

from __future__ import annotations

import time
from functools import cached_property

import numpy as np

from towkite.casadi_buffer import BufferedFunction
from towkite.model import N_X, STATE_LOWER, STATE_UPPER, KiteModel, wrap_angle
from towkite.nmpc.problem import N_SCEN, NUS, NXS, build_nlp
from towkite.nmpc.settings import NMPCSettings
from towkite.nmpc.solver import create_solver
from towkite.sim.control import ControlOutcome, Fallback, SolveStatus


class MultiStageNMPC:
    """Robust multi-stage NMPC controller (implements :class:`towkite.sim.control.Controller`).

    Parameters
    ----------
    model : KiteModel
        The kite model.
    settings : NMPCSettings
        The problem (horizon, weights, scenarios) and the solver's options.
    eta : float
        Height backoff η [m], keyword only and required (a runtime parameter: setting :attr:`eta` later needs no
        rebuild).

    Notes
    -----
    The first call starts from a cold guess: each scenario simulated from x̂ with u = u_prev and slacks
    at their smallest feasible value. Later calls warm start from the previous solution shifted by one
    stage (last stage repeated), with ``nmpc_solver.tree_ip.warm_start: primal_dual`` also from tree_ip's stored
    multipliers (:meth:`solve`, ``warm_duals``). ψ̂ is wrapped into [-π, π) before a solve, which is exact because ψ
    enters the dynamics only through sin ψ and cos ψ. An estimate outside the state box after that
    (``towkite.model.STATE_LOWER``/``STATE_UPPER``), or with a non-finite entry, is handed to no solver
    (status ``Estimate_Out_Of_Bounds``). A call that fails so or whose solve does not succeed never applies a
    solver's input: its status is recorded with the fallback, the previous plan's next input (the
    scenario-weighted mean of the stage-1 inputs), or u_prev if there is no previous plan.
    """

    def __init__(self, model: KiteModel, settings: NMPCSettings, *, eta: float) -> None:
        self.model = model
        self.settings = settings
        self.eta = float(eta)
        self.problem = build_nlp(model, settings.problem)
        #: The NLP solver (``nmpc_solver.name``) and the compiled library it runs on (None: it runs on none).
        self.solver, self.library = create_solver(self.problem, settings, model)
        self._previous: np.ndarray | None = None
        self._cold_next = False
        #: Warm-started solves that failed and were retried from the cold guess (the retry's status is recorded).
        self.cold_retries = 0
        self.last_solution: np.ndarray | None = None

    @property
    def eta(self) -> float:
        """Height backoff η [m]."""
        return self._eta

    @eta.setter
    def eta(self, value: float) -> None:
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"height backoff eta must be finite and >= 0 m, got {value!r}")
        self._eta = float(value)

    def reset(self) -> None:
        """Forget the previous plan (the next call cold-starts)."""
        self._previous = None
        self._cold_next = False

    def solver_warm_state(self) -> np.ndarray | None:
        """What the solver carries from one solve to the next besides the guess (tree_ip's stored multipliers, which
        a ``primal_dual`` solve starts from), or None; :meth:`restore_solver_warm_state` puts it back (replays)."""
        state = getattr(self.solver, "warm_state", None)
        return None if state is None else state()

    def restore_solver_warm_state(self, state: np.ndarray | None) -> None:
        """Give the solver the state :meth:`solver_warm_state` returned (None: none); a no-op for solvers without."""
        restore = getattr(self.solver, "restore_warm_state", None)
        if restore is not None:
            restore(state)

    @cached_property
    def _dynamics(self) -> BufferedFunction:
        """The stacked stage dynamics (X, U) -> X_next on bound buffers."""
        return BufferedFunction(self.problem.stages.dynamics)

    @cached_property
    def _heights(self) -> BufferedFunction:
        """The height function on the four scenarios' kite states at once (a 3 × 4 input) on bound buffers."""
        return BufferedFunction(self.model.height.map(N_SCEN))

    def _next_states(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """X_next of the stacked stage (X, U) = (``states``, ``inputs``), a new array."""
        dynamics = self._dynamics
        dynamics.args[0][:] = states
        dynamics.args[1][:] = inputs
        dynamics()
        return dynamics.res[0].copy()

    def cold_guess(self, x_hat: np.ndarray, u_prev: float) -> np.ndarray:
        """Each scenario simulated from ``x_hat`` with ``u = u_prev``; slacks at their minimum."""
        layout = self.problem.layout
        N = layout.horizon
        states = np.empty((N + 1, NXS))
        inputs = np.zeros((N, NUS))
        states[0] = np.r_[np.tile(x_hat, N_SCEN), np.full(N_SCEN, u_prev)]
        inputs[:, :N_SCEN] = u_prev
        for k in range(N):
            states[k + 1] = self._next_states(states[k], inputs[k])
            inputs[k, N_SCEN:] = self._smallest_slacks(states[k + 1])
        return layout.pack(states, inputs)

    def shifted_guess(self, previous: np.ndarray, x_hat: np.ndarray, u_prev: float) -> np.ndarray:
        """The previous solution shifted by one stage, stage 0 set to x̂.

        The last input is repeated and the last state is simulated from it with the prediction model (so
        the tail is dynamically consistent, with its slack at the smallest feasible value).
        """
        layout = self.problem.layout
        last_u, last_x = layout.u_slice(layout.horizon - 1), layout.x_slice(layout.horizon)
        guess = layout.shifted(previous)
        x_last = self._next_states(guess[last_x], guess[last_u])
        guess[last_x] = x_last
        guess[last_u.start + N_SCEN: last_u.stop] = self._smallest_slacks(x_last)
        guess[:N_X * N_SCEN].reshape(N_SCEN, N_X)[:] = x_hat  # x̂ in each scenario's stage 0
        guess[N_X * N_SCEN: NXS] = u_prev
        return guess

    def _smallest_slacks(self, next_states: np.ndarray) -> np.ndarray:
        """The smallest feasible height slacks σ [m] of the inputs leading to ``next_states`` (θ, φ, ψ of each
        scenario, then the u_prev copies): max(0, h_min + η − h) per scenario, shape (N_SCEN,), the heights from
        one evaluation of the height function on the scenarios' kite states."""
        heights = self._heights
        heights.args[0][:] = next_states[: N_X * N_SCEN]  # column s of the 3 × 4 input is scenario s
        heights()
        return _positive_part(self.model.params.h_min + self.eta - heights.res[0])

    def solve(self, x_hat: np.ndarray, u_prev: float, guess: np.ndarray, *,
              warm_duals: bool = False) -> tuple[np.ndarray, SolveStatus, dict]:
        """Solve from ``guess`` at the estimate ``x_hat`` = [θ̂, φ̂, ψ̂] (ψ̂ wrapped); returns (solution, status, stats).

        With ``warm_duals`` (and ``nmpc_solver.tree_ip.warm_start: primal_dual``) the solve starts from the multipliers
        the solver stored at its last successful solve, shifted by one stage; otherwise from the solver's own initial
        multipliers, so the result depends on the arguments only. :meth:`control` sets it for a warm-started call.

        Raises
        ------
        ValueError
            If ``x_hat`` lies outside the state box or ``u_prev`` is not finite (no solver is handed either:
            :meth:`control` records such an estimate as ``Estimate_Out_Of_Bounds``).
        """
        u_prev = finite_u_prev(u_prev, "solve")
        if not in_state_box(x_hat):
            raise ValueError(f"MultiStageNMPC.solve: x_hat = {np.asarray(x_hat).tolist()} lies outside the NMPC's "
                             f"state box [{STATE_LOWER.tolist()}, {STATE_UPPER.tolist()}] (towkite.model, ψ wrapped "
                             "into [-π, π)); control() records such an estimate as a fallback, solve() refuses it")
        pr = self.problem
        p = np.concatenate((x_hat, (u_prev, self.eta)))
        if warm_duals and hasattr(self.solver, "warm_duals_next"):
            self.solver.warm_duals_next = True
        try:
            result = self.solver(x0=guess, p=p, lbx=pr.lbw, ubx=pr.ubw, lbg=pr.lbg, ubg=pr.ubg)
        except RuntimeError as err:
            unsupported = [line for line in str(err).splitlines() if "option not supported" in line]
            if unsupported:
                raise ValueError(f"nmpc_solver.fatrop.extra: {unsupported[-1].split(': ', 1)[-1]} (fatrop 1.1.8 "
                                 "rejects this option name; remove it or correct its spelling)") from None
            raise
        stats = self.solver.stats()
        w = np.asarray(result["x"], dtype=float).ravel()
        status = solve_status(stats, self.settings.solver.max_iter)
        if status.succeeded and not np.all(np.isfinite(w)):
            status = SolveStatus.NON_FINITE_SOLUTION
        return w, status, stats

    def control(self, x_hat: np.ndarray, u_prev: float) -> ControlOutcome:
        """Solve the multi-stage NLP at the estimate and return the first input (Controller protocol).

        ψ̂ is wrapped into [-π, π); an estimate that then lies outside the state box (or has a non-finite
        entry, Ê0 and v̂0 included) is handed to no solver: the call is a failure with the status
        ``Estimate_Out_Of_Bounds`` and its fallback. A solve warm-started from the shifted previous plan that does
        not converge is retried once from the cold guess; only if that fails too is the fallback applied. After
        any failure the next call starts cold (docs/measurements.md#2026-12-13-the-model-choices-measured
        gives the reason).

        Raises
        ------
        ValueError
            If ``u_prev`` is NaN or infinite (a bug of the caller, which passes the input it applied last), or
            ``x_hat`` has fewer than three entries; before any solver is called.
        """
        start = time.perf_counter()
        u_prev = finite_u_prev(u_prev, "control")
        x = wrapped_estimate(x_hat)
        if x is None:
            w, status = None, SolveStatus.ESTIMATE_OUT_OF_BOUNDS
        else:
            w, status = self._solve_with_retry(x, u_prev)
        fallback = None
        if status.succeeded:
            self._previous = w
            self._cold_next = False
            self.last_solution = w
            u = float(w[self.problem.layout.u_slice(0)][0])
        else:
            u, fallback = self.fallback(u_prev)
            self._cold_next = True
        u_max = self.model.params.u_max
        u = min(max(float(u), -u_max), u_max)  # np.clip's value, NaN included, without its overhead
        return ControlOutcome(u=u, status=status, solve_s=time.perf_counter() - start, fallback=fallback)

    def _solve_with_retry(self, x: np.ndarray, u_prev: float) -> tuple[np.ndarray, SolveStatus]:
        """Solve warm (after a success) or cold; a failed warm solve is retried once from the cold guess."""
        warm = self._previous is not None and not self._cold_next
        guess = self.shifted_guess(self._previous, x, u_prev) if warm else self.cold_guess(x, u_prev)
        w, status, _ = self.solve(x, u_prev, guess, warm_duals=warm)
        if warm and not status.succeeded:
            self.cold_retries += 1
            w, status, _ = self.solve(x, u_prev, self.cold_guess(x, u_prev))
        return w, status

    def fallback(self, u_prev: float) -> tuple[float, Fallback]:
        """Input applied after a failed call and its name: the previous plan's next input, else u_prev.

        The previous plan is shifted so that a second failure in a row applies the plan's following input.
        """
        if self._previous is None:
            return float(u_prev), Fallback.U_PREV
        layout = self.problem.layout
        u_next = float(np.mean(self._previous[layout.u_slice(1)][:N_SCEN]))
        self._previous = layout.shifted(self._previous)
        return u_next, Fallback.PREV_PLAN


def _positive_part(a: np.ndarray) -> np.ndarray:
    """``max(0.0, a_i)`` of each entry, as Python's ``max`` gives it (0.0 for NaN and for -0.0)."""
    return np.where(a > 0.0, a, 0.0)


def in_state_box(x: np.ndarray) -> bool:
    """Whether [θ, φ, ψ] lies in the NMPC's state box (``STATE_LOWER`` to ``STATE_UPPER``, bounds included).

    False for any NaN entry. ψ is not wrapped here.
    """
    x = np.asarray(x, dtype=float)
    return x.shape == (N_X,) and bool(np.all((x >= STATE_LOWER) & (x <= STATE_UPPER)))


def wrapped_estimate(x_hat: np.ndarray) -> np.ndarray | None:
    """[θ̂, φ̂, ψ̂] of the estimate with ψ̂ wrapped into [-π, π), or None if the NMPC must not solve at it.

    None when any entry of ``x_hat`` (the unused Ê0, v̂0 included) is not finite, or when the wrapped state lies
    outside the state box (:func:`in_state_box`).

    Raises
    ------
    ValueError
        If ``x_hat`` is not a vector of at least three entries.
    """
    x_hat = np.asarray(x_hat, dtype=float)
    if x_hat.ndim != 1 or x_hat.size < N_X:
        raise ValueError(f"MultiStageNMPC.control: x_hat must be the estimate [θ, φ, ψ, …] (a vector of at least "
                         f"{N_X} entries), got shape {x_hat.shape}")
    if not np.all(np.isfinite(x_hat)):
        return None
    x = x_hat[:N_X].copy()
    x[2] = wrap_angle(x[2])
    return x if in_state_box(x) else None


def finite_u_prev(u_prev: float, method: str) -> float:
    """``u_prev`` as a float; ValueError naming ``MultiStageNMPC.<method>`` if it is NaN or infinite."""
    value = float(u_prev)
    if not np.isfinite(value):
        raise ValueError(f"MultiStageNMPC.{method}: u_prev = {value!r} is not finite; u_prev is the input the caller "
                         "applied last (the closed loop's previous controller output, 0 before the first call), so a "
                         "non-finite one is the caller's bug: find where it came from")
    return value


def solve_status(stats: dict, max_iter: int) -> SolveStatus:
    """Map solver stats to ``OK``, ``ACCEPTABLE`` or the solver's own failure (:class:`SolveStatus`).

    IPOPT and tree_ip report strings (``Solve_Succeeded``, ``Solved_To_Acceptable_Level``,
    ``Maximum_Iterations_Exceeded``, …). fatrop 1.1.8 through CasADi 3.8.2 reports only an integer, 0 for success
    and 1 for any other outcome (``fatrop_ocp_c_solve``), so a fatrop failure is named ``MaxIterExceeded`` when the
    iteration count reached ``max_iter`` (the solve's iteration limit) and ``fatrop_failed`` otherwise; fatrop never
    reports ``acceptable`` this way. Everything that is not a success is a failure (the caller applies a fallback).
    """
    raw = stats.get("return_status", "unknown")
    if isinstance(raw, (int, np.integer)) and not isinstance(raw, bool):
        if raw == 0 and stats.get("success", False):
            return SolveStatus.OK
        iterations = stats.get("iter_count")
        if iterations is not None and iterations >= max_iter:
            return SolveStatus.MAX_ITER_EXCEEDED
        return SolveStatus.FATROP_FAILED
    raw = str(raw)
    if stats.get("success", False):
        return SolveStatus.ACCEPTABLE if "acceptable" in raw.lower() else SolveStatus.OK
    return SolveStatus.of(raw.replace(" ", "_").replace("|", "/") or "unknown")
