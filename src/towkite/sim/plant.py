"""The true kite: time-varying sine wind, fixed glide ratio per run, accurate integration, noisy angles.

Time advances by integer step counters: step ``k`` covers [k t_e, (k + 1) t_e).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from towkite import compiled
from towkite.casadi_buffer import BufferedFunction
from towkite.model import N_X, KiteModel

LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class Wind:
    """Wind speed v0(t) = v_m + v_A sin(2π v_f t + v_off), eq. (11e).

    Attributes
    ----------
    v_m : float
        Mean wind speed [m/s].
    v_A : float
        Amplitude [m/s].
    v_f : float
        Frequency [1/s].
    v_off : float
        Phase offset [rad].
    """

    v_m: float
    v_A: float
    v_f: float
    v_off: float

    def speed(self, t: float | np.ndarray) -> float | np.ndarray:
        """Wind speed at time ``t`` [s], in m/s."""
        return self.v_m + self.v_A * np.sin(2.0 * np.pi * self.v_f * np.asarray(t) + self.v_off)


def plant_step_function(model: KiteModel, t_e: float, substeps: int) -> ca.Function:
    """RK4 over one plant step with the sine wind resolved inside the step.

    Returns ``step(x, u, E0, t0, wind) -> x_next`` with ``wind = [v_m, v_A, v_f, v_off]``;
    the input is held over the step.
    """
    if substeps < 1:
        raise ValueError(f"sim.plant_substeps must be >= 1, got {substeps!r}")
    x = ca.SX.sym("x", N_X)
    u, E0, t0 = ca.SX.sym("u"), ca.SX.sym("E0"), ca.SX.sym("t0")
    wind = ca.SX.sym("wind", 4)

    def v0(t: ca.SX) -> ca.SX:
        return wind[0] + wind[1] * ca.sin(2 * ca.pi * wind[2] * t + wind[3])

    h = t_e / substeps
    xk = x
    for i in range(substeps):
        t = t0 + i * h
        k1 = model.ode(xk, u, E0, v0(t))
        k2 = model.ode(xk + h / 2 * k1, u, E0, v0(t + h / 2))
        k3 = model.ode(xk + h / 2 * k2, u, E0, v0(t + h / 2))
        k4 = model.ode(xk + h * k3, u, E0, v0(t + h))
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("plant_step", [x, u, E0, t0, wind], [xk], ["x", "u", "E0", "t0", "wind"], ["x_next"])


@lru_cache(maxsize=16)
def _shared_plant_step(model: KiteModel, t_e: float, substeps: int) -> ca.Function:
    """:func:`plant_step_function`, built once per model object, step [s] and substeps.

    Building the symbolic RK4 costs a noticeable fraction of a run (the step itself is evaluated on buffers);
    every run of a shard shares one model object, so one build serves them all. The function is immutable;
    each :class:`KitePlant` binds its own buffers to it.
    """
    return plant_step_function(model, t_e, substeps)


@lru_cache(maxsize=16)
def _bank_plant_step(model: KiteModel, t_e: float, substeps: int) -> ca.Function:
    """:func:`_shared_plant_step` compiled to C (:func:`towkite.compiled.compiled_function`: the same numbers).

    Without a C compiler it is the SX function itself, with a warning: slower, the same numbers.
    """
    function = _shared_plant_step(model, t_e, substeps)
    if compiled.compiler() is None:
        LOG.warning("no C compiler found: the plant of runs in lockstep is evaluated by CasADi's virtual machine, "
                    "about 3x slower (the same numbers); install gcc or set $CC")
        return function
    return compiled.compiled_function(function)


class KitePlant:
    """The simulated true kite of one run.

    Parameters
    ----------
    model : KiteModel
        The kite model.
    t_e : float
        Plant step [s].
    substeps : int
        RK4 substeps per step.
    E0 : float
        True glide ratio of this run [-].
    wind : Wind
        True wind of this run.
    """

    def __init__(self, model: KiteModel, t_e: float, substeps: int, E0: float, wind: Wind) -> None:
        self.model = model
        self.t_e = t_e
        self.E0 = float(E0)
        self.wind = wind
        if substeps < 1:
            raise ValueError(f"sim.plant_substeps must be >= 1, got {substeps!r}")
        self._step = _shared_plant_step(model, float(t_e), substeps)
        self._wind_vec = np.array([wind.v_m, wind.v_A, wind.v_f, wind.v_off])
        self._buffered = BufferedFunction(self._step)
        # inputs of plant_step_function: x, u, E0, t0, wind; E0 and the wind are fixed for the run
        self._x_in, self._u_in, e0_in, self._t0_in, wind_in = self._buffered.args
        e0_in[0] = self.E0
        wind_in[:] = self._wind_vec
        self._x_out = self._buffered.res[0]

    def time(self, k: int) -> float:
        """Time of step ``k`` [s]."""
        return k * self.t_e

    def step(self, x: np.ndarray, u: float, k: int) -> np.ndarray:
        """State at step ``k + 1`` from state ``x`` at step ``k`` with input ``u`` held [rad].

        Evaluates :func:`plant_step_function` on bound buffers (:class:`towkite.casadi_buffer.BufferedFunction`):
        the same numbers as ``step_function(x, u, E0, k t_e, wind)``, without the argument conversions.
        """
        self._x_in[:] = x
        self._u_in[0] = u
        self._t0_in[0] = self.time(k)
        self._buffered()
        x_next = self._x_out.copy()
        if not (math.isfinite(x_next[0]) and math.isfinite(x_next[1]) and math.isfinite(x_next[2])):
            raise FloatingPointError(f"plant state became non-finite at step {k}: x={x.tolist()}, u={u}")
        return x_next

    def thrust_and_height(self, states: np.ndarray, inputs: np.ndarray,
                          steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True thrust [N] and height [m] along a trajectory, in one batched evaluation.

        Parameters
        ----------
        states : numpy.ndarray, shape (n, 3)
            True states [rad].
        inputs : numpy.ndarray, shape (n,)
            Applied inputs.
        steps : numpy.ndarray, shape (n,)
            Step indices (time = step · t_e).
        """
        v0 = np.asarray(self.wind.speed(np.asarray(steps) * self.t_e), dtype=float)
        return true_thrust_and_height(self.model, states, inputs, np.full(len(states), self.E0), v0)


def true_thrust_and_height(model: KiteModel, states: np.ndarray, inputs: np.ndarray, E0: np.ndarray,
                           v0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Thrust [N] and height [m] at n points, in one mapped evaluation (each point's numbers do not depend on n).

    Parameters
    ----------
    model : KiteModel
        The kite model.
    states : numpy.ndarray, shape (n, 3)
        States [rad].
    inputs : numpy.ndarray, shape (n,)
        Inputs [-].
    E0 : numpy.ndarray, shape (n,)
        Glide ratio at each point [-].
    v0 : numpy.ndarray, shape (n,)
        Wind speed at each point [m/s].

    Returns
    -------
    thrust, height : numpy.ndarray, shape (n,)
        T_F [N] and h [m].
    """
    n = len(states)
    thrust = model.thrust.map(n)(np.asarray(states).T, np.asarray(inputs, dtype=float)[None, :],
                                 np.asarray(E0, dtype=float)[None, :], np.asarray(v0, dtype=float)[None, :])
    height = model.height.map(n)(np.asarray(states).T)
    return np.asarray(thrust, dtype=float).ravel(), np.asarray(height, dtype=float).ravel()


def thrust_height_function(model: KiteModel) -> ca.Function:
    """The thrust and height of one point as one SX function, for a loop in C to evaluate row by row.

    Returns ``true_thrust_height(x, u, E0, v0) -> (T_F, h)``: ``model.thrust`` [N] and ``model.height`` [m]
    inlined, their SX instructions unchanged, so that it gives the numbers :func:`true_thrust_and_height` gives at
    that point (compiled by :func:`towkite.compiled.compiled_function_library`, the same to the bit).

    Parameters
    ----------
    model : KiteModel
        The kite model.
    """
    x, u, E0, v0 = ca.SX.sym("x", N_X), ca.SX.sym("u"), ca.SX.sym("E0"), ca.SX.sym("v0")
    return ca.Function("true_thrust_height", [x, u, E0, v0], [model.thrust(x, u, E0, v0), model.height(x)],
                       ["x", "u", "E0", "v0"], ["T_F", "h"])


class KitePlantBank:
    """The true kites of several runs, stepped together: each run's states those of its own :class:`KitePlant`.

    One evaluation of ``plant_step.map(R)`` (CasADi's serial map runs the single function's instructions once per
    run, on that run's numbers) replaces R calls, so the per-call overhead is paid once per step, not once per run;
    the function is compiled to C (:func:`towkite.compiled.compiled_function`), which performs the same operations.

    Parameters
    ----------
    model : KiteModel
        The kite model.
    t_e : float
        Plant step [s].
    substeps : int
        RK4 substeps per step.
    E0 : array_like, shape (R,)
        True glide ratio of each run [-].
    winds : sequence of Wind
        True wind of each run (R of them).
    runs : sequence of int, optional
        The runs' indices, which error messages name (default 0 … R − 1).
    """

    def __init__(self, model: KiteModel, t_e: float, substeps: int, E0, winds, runs=None) -> None:
        E0 = np.asarray(E0, dtype=float)
        if E0.ndim != 1 or len(E0) != len(winds) or len(winds) == 0:
            raise ValueError(f"a plant bank needs one E0 per wind, got {E0.shape} E0 values for {len(winds)} winds")
        if substeps < 1:
            raise ValueError(f"sim.plant_substeps must be >= 1, got {substeps!r}")
        self.t_e = t_e
        self.runs = len(E0)
        self.run_ids = list(range(self.runs)) if runs is None else [int(r) for r in runs]
        self._buffered = BufferedFunction(_bank_plant_step(model, float(t_e), substeps).map(self.runs))
        # the mapped inputs are the single inputs side by side: run r's entries are contiguous, in run order
        x_in, u_in, e0_in, t0_in, wind_in = self._buffered.args
        self._x_in = x_in.reshape(self.runs, N_X)
        self._u_in, self._t0_in = u_in, t0_in
        e0_in[:] = E0
        wind_in.reshape(self.runs, 4)[:] = [[w.v_m, w.v_A, w.v_f, w.v_off] for w in winds]
        self._x_out = self._buffered.res[0].reshape(self.runs, N_X)

    def step(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        """States at step ``k + 1`` (shape (R, 3)) from states ``x`` (R, 3) at step ``k`` with inputs ``u`` (R,).

        Raises
        ------
        FloatingPointError
            If a run's state becomes non-finite; the message names the first such run.
        """
        self._x_in[:] = x
        self._u_in[:] = u
        self._t0_in[:] = k * self.t_e
        self._buffered()
        x_next = self._x_out.copy()
        finite = np.isfinite(x_next).all(axis=1)
        if not finite.all():
            r = int(np.flatnonzero(~finite)[0])
            raise FloatingPointError(f"plant state of run {self.run_ids[r]} became non-finite at step {k}: "
                                     f"x={x[r].tolist()}, u={float(u[r])}")
        return x_next


def measure(x: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Measurement y = [θ, φ] + noise, eq. (12) [rad], of one state (shape (3,)) or of a bank's (shape (runs, 3),
    ``noise`` (runs, 2))."""
    return np.asarray(x, dtype=float)[..., :2] + noise
