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
