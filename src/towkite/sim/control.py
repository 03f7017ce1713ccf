"""Interfaces between the closed loop and what estimates and controls.

The closed loop (``towkite.sim.closed_loop``) drives an :class:`OutputFeedback` once per plant step t_e:
it hands over the measurement and whether the controller is due, and applies the returned input with
zero-order hold until the next step. The host implementation is an EKF plus a :class:`Controller`
(NMPC or network); the hardware-in-the-loop implementation is firmware under QEMU.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

#: Statuses of a controller call whose input was the controller's own; every other status is a failure,
#: recorded as ``"<failure>|fallback:<what was applied>"``.
OK_STATUSES: tuple[str, ...] = ("ok", "acceptable")
#: Status of a call whose estimate lies outside the controller's state box or is not finite (no solver is handed it).
ESTIMATE_OUT_OF_BOUNDS = "Estimate_Out_Of_Bounds"


@dataclass(frozen=True)
class ControlOutcome:
    """One controller evaluation.

    Attributes
    ----------
    u : float
        Input to apply [-], within the input bounds.
    status : str
        ``"ok"``, ``"acceptable"``, or ``"<failure>|fallback:<what was applied>"``.
    solve_s : float
        Wall time of the evaluation [s].
    """

    u: float
    status: str
    solve_s: float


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
        Status of the controller call at this step ("" where the controller was not due).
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
        The labeller's status (a label whose status is not in :data:`OK_STATUSES` must not be trained on).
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
        self._labels.append(Label(label.u, label.status, label.solve_s))
        return outcome

    def take_labels(self) -> list[Label]:
        """The labels since the last call (or reset), in call order; the list is emptied."""
        labels, self._labels = self._labels, []
        return labels
