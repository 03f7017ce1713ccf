"""Interfaces between the closed loop and what estimates and controls.

The closed loop (``towkite.sim.closed_loop``) drives an :class:`OutputFeedback` once per plant step t_e:
it hands over the measurement and whether the controller is due, and applies the returned input with
zero-order hold until the next step. The host implementation is an EKF plus a :class:`Controller`
(NMPC or network); the hardware-in-the-loop implementation is firmware under QEMU.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

import numpy as np


class SolveStatus(StrEnum):
    """The outcome of one controller call, as its status column records it (a :class:`str`: ``SolveStatus.OK ==
    "ok"``).

    ``OK`` and ``ACCEPTABLE`` are successes (:data:`OK_STATUSES`); every other member is a failure, whose input is
    a :class:`Fallback`. The failures are what the three NLP solvers can report, under their own names: IPOPT's
    ``ApplicationReturnStatus`` (as CasADi spells it), ``csrc/tree_ip.h``'s status table, fatrop's two (fatrop
    reports a bare integer through CasADi), and the controller's own two (an estimate no solver is handed, a
    solution that is not finite). :meth:`of` maps a name outside them to ``UNKNOWN``, with a warning naming it.
    """

    OK = "ok"
    ACCEPTABLE = "acceptable"
    # the controller's own
    ESTIMATE_OUT_OF_BOUNDS = "Estimate_Out_Of_Bounds"
    NON_FINITE_SOLUTION = "non_finite_solution"
    # IPOPT's (and tree_ip's Maximum_Iterations_Exceeded)
    INFEASIBLE_PROBLEM_DETECTED = "Infeasible_Problem_Detected"
    SEARCH_DIRECTION_BECOMES_TOO_SMALL = "Search_Direction_Becomes_Too_Small"
    DIVERGING_ITERATES = "Diverging_Iterates"
    USER_REQUESTED_STOP = "User_Requested_Stop"
    FEASIBLE_POINT_FOUND = "Feasible_Point_Found"
    MAXIMUM_ITERATIONS_EXCEEDED = "Maximum_Iterations_Exceeded"
    RESTORATION_FAILED = "Restoration_Failed"
    ERROR_IN_STEP_COMPUTATION = "Error_In_Step_Computation"
    MAXIMUM_CPUTIME_EXCEEDED = "Maximum_CpuTime_Exceeded"
    MAXIMUM_WALLTIME_EXCEEDED = "Maximum_WallTime_Exceeded"
    NOT_ENOUGH_DEGREES_OF_FREEDOM = "Not_Enough_Degrees_Of_Freedom"
    INVALID_PROBLEM_DEFINITION = "Invalid_Problem_Definition"
    INVALID_OPTION = "Invalid_Option"
    INVALID_NUMBER_DETECTED = "Invalid_Number_Detected"
    UNRECOVERABLE_EXCEPTION = "Unrecoverable_Exception"
    NONIPOPT_EXCEPTION_THROWN = "NonIpopt_Exception_Thrown"
    INSUFFICIENT_MEMORY = "Insufficient_Memory"
    INTERNAL_ERROR = "Internal_Error"
    # tree_ip's others
    LINE_SEARCH_FAILED = "Line_Search_Failed"
    NON_FINITE_OR_SINGULAR = "Non_Finite_Or_Singular"
    INVALID_HORIZON = "Invalid_Horizon"
    INVALID_OPTIONS = "Invalid_Options"
    MISALIGNED_MEMORY = "Misaligned_Memory"
    # fatrop's
    MAX_ITER_EXCEEDED = "MaxIterExceeded"
    FATROP_FAILED = "fatrop_failed"
    CASADI_UNKNOWN = "Unknown"  # CasADi's return_status when the solver reported none
    UNKNOWN = "unknown"

    @classmethod
    def of(cls, name: str) -> "SolveStatus":
        """The member named ``name``; ``UNKNOWN`` (with a warning naming it) for a name no solver is known to give."""
        try:
            return cls(name)
        except ValueError:
            warnings.warn(f"a solver reported the status {name!r}, which towkite.sim.control.SolveStatus does not "
                          "list; it is recorded as 'unknown': add it to SolveStatus", RuntimeWarning, stacklevel=2)
            return cls.UNKNOWN

    @property
    def succeeded(self) -> bool:
        """Whether the call's input is the controller's own (``OK`` or ``ACCEPTABLE``)."""
        return self in OK_STATUSES


class Fallback(StrEnum):
    """The input a failed controller call applies instead of the controller's."""

    PREV_PLAN = "prev_plan"  # the previous plan's next input
    U_PREV = "u_prev"  # the input applied last (no previous plan)


#: Statuses of a controller call whose input was the controller's own; every other status is a failure,
#: recorded as ``"<failure>|fallback:<what was applied>"`` (:attr:`ControlOutcome.recorded_status`).
OK_STATUSES: tuple[str, ...] = (SolveStatus.OK, SolveStatus.ACCEPTABLE)
#: Status of a call whose estimate lies outside the controller's state box or is not finite (no solver is handed it).
ESTIMATE_OUT_OF_BOUNDS = SolveStatus.ESTIMATE_OUT_OF_BOUNDS


@dataclass(frozen=True)
class ControlOutcome:
    """One controller evaluation.

    Attributes
    ----------
    u : float
        Input to apply [-], within the input bounds.
    status : SolveStatus
        The call's outcome.
    solve_s : float
        Wall time of the evaluation [s].
    fallback : Fallback or None
        What was applied after a failure (None after a success).
    """

    u: float
    status: SolveStatus
    solve_s: float
    fallback: Fallback | None = None

    def __post_init__(self) -> None:
        if (self.fallback is None) != self.status.succeeded:
            raise ValueError(f"ControlOutcome: status {self.status} with fallback {self.fallback}: a failure names "
                             "its fallback, a success has none")

    @property
    def recorded_status(self) -> str:
        """The status column's text: ``"ok"``, ``"acceptable"``, or ``"<failure>|fallback:<fallback>"``."""
        if self.fallback is None:
            return str(self.status)
        return f"{self.status}|fallback:{self.fallback}"


class Controller(Protocol):
    """A state-feedback law evaluated on the estimate."""

    def control(self, x_hat: np.ndarray, u_prev: float) -> ControlOutcome:
        """Input for the estimate ``x_hat = [θ, φ, ψ, E0, v0]`` and the input ``u_prev`` applied last."""
        ...


@dataclass(frozen=True)
class FeedbackOutput:
    """What an :class:`OutputFeedback` returns for one plant step.

    Attributes
    ----------
    u : float
        Input applied on [t, t + t_e).
    x_hat : numpy.ndarray, shape (5,)
        Estimate after the update with y(t).
    u_prev : float
        Input applied before the latest controller call.
    status : str
        Recorded status of the controller call at this step (:attr:`ControlOutcome.recorded_status`; "" where the
        controller was not due).
    solve_s : float
        Controller wall time at this step [s] (0 where it was not due).
    """

    u: float
    x_hat: np.ndarray
    u_prev: float
    status: str
    solve_s: float


class OutputFeedback(Protocol):
    """Estimator plus controller, stepped once per t_e."""

    def step(self, y: np.ndarray, k: int, control_now: bool) -> FeedbackOutput:
        """Process measurement ``y`` [rad] of step ``k``; evaluate the controller if ``control_now``."""
        ...


@dataclass(frozen=True)
class Label:
    """The labelling controller's answer at one call of a :class:`LabelledController`.

    Attributes
    ----------
    u : float
        The labeller's input for the estimate the actor was called on [-].
    status : str
        The labeller's recorded status (:attr:`ControlOutcome.recorded_status`; a label whose status is not in
        :data:`OK_STATUSES` must not be trained on).
    solve_s : float
        The labeller's wall time [s].
    """

    u: float
    status: str
    solve_s: float


class LabelledController:
    """One controller flies, another labels every estimate it visits (data aggregation, DAgger).

    :meth:`control` returns the ``actor``'s outcome, which is applied; the ``labeller`` is evaluated on the same
    estimate and the same ``u_prev`` (the input the actor applied last) and its answer is kept, one
    :class:`Label` per call, until :meth:`take_labels`. The labeller keeps its own warm start along the actor's
    trajectory. ``reset`` and ``eta`` go to both (an actor without them ignores them).

    Parameters
    ----------
    actor : Controller
        The controller whose input is applied (the network).
    labeller : Controller
        The controller whose input is recorded (the robust NMPC).
    """

    def __init__(self, actor: Controller, labeller: Controller) -> None:
        self.actor = actor
        self.labeller = labeller
        self._labels: list[Label] = []

    @property
    def eta(self) -> float:
        """The labeller's backoff η [m]."""
        return self.labeller.eta  # type: ignore[attr-defined]

    @eta.setter
    def eta(self, value: float) -> None:
        self.labeller.eta = value  # type: ignore[attr-defined]

    @property
    def cold_retries(self) -> int:
        """The labeller's count of warm-started solves retried from the cold guess."""
        return int(getattr(self.labeller, "cold_retries", 0))

    def reset(self) -> None:
        """Forget the warm starts of both controllers and any labels not taken."""
        for part in (self.actor, self.labeller):
            if hasattr(part, "reset"):
                part.reset()
        self._labels.clear()

    def control(self, x_hat: np.ndarray, u_prev: float) -> ControlOutcome:
        """The actor's outcome for ``x_hat`` (shape (5,)) and ``u_prev``; the labeller's is kept as a label."""
        x_label = x_hat.copy()  # the labeller sees the estimate the actor was given, whatever the actor does to it
        outcome = self.actor.control(x_hat, u_prev)
        label = self.labeller.control(x_label, u_prev)
        self._labels.append(Label(label.u, label.recorded_status, label.solve_s))
        return outcome

    def take_labels(self) -> list[Label]:
        """The labels since the last call (or reset), in call order; the list is emptied."""
        labels, self._labels = self._labels, []
        return labels
