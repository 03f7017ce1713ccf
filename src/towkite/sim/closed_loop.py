"""Closed loop of one run: plant and output feedback every t_e, controller every t_c (zero-order hold).

Rows follow the data contract of docs/design.md, one per plant step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from towkite.model import KiteModel
from towkite.sim.control import Controller, FeedbackOutput
from towkite.sim.draws import RunDraw
from towkite.sim.ekf import KiteEKF
from towkite.sim.plant import KitePlant, measure

#: Column order of a trajectory table (the data contract, docs/design.md).
COLUMNS = [
    "campaign", "run", "t", "theta", "phi", "psi", "theta_hat", "phi_hat", "psi_hat", "E0_hat", "v0_hat",
    "y_theta", "y_phi", "u", "u_prev", "ctrl", "E0", "v0", "v_m", "v_A", "v_f", "v_off", "eta", "t_c",
    "noise_std", "controller", "seed", "thrust_kN", "height_m", "solve_s", "status",
]


def whole_steps(seconds: float, t_e: float) -> int | None:
    """``seconds`` as a whole number ≥ 1 of steps of ``t_e`` [s], or None when it is not one (to 1e-9 of a step)."""
    steps = seconds / t_e
    if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
        return None
    return int(round(steps))


@dataclass(frozen=True)
class LoopTiming:
    """Time grid of a run: integer step counters only (never ``t % t_c``).

    Attributes
    ----------
    t_e : float
        Plant / estimator step [s].
    n_steps : int
        Steps per run; the run covers t ∈ [0, n_steps t_e).
    control_every : int
        Controller period in plant steps (t_c = control_every · t_e).
    """

    t_e: float
    n_steps: int
    control_every: int

    @classmethod
    def from_seconds(cls, t_e: float, duration: float, t_c: float) -> "LoopTiming":
        """Grid from seconds; ``duration`` and ``t_c`` must be integer multiples of ``t_e``."""
        if t_e <= 0:
            raise ValueError(f"sim.t_e must be positive, got {t_e!r}")
        steps, every = whole_steps(duration, t_e), whole_steps(t_c, t_e)
        if steps is None:
            raise ValueError(f"campaign duration {duration!r} s must be a positive multiple of t_e = {t_e} s")
        if every is None:
            raise ValueError(f"t_c = {t_c!r} s must be a positive multiple of t_e = {t_e} s")
        return cls(t_e=t_e, n_steps=steps, control_every=every)

    @property
    def t_c(self) -> float:
        return self.control_every * self.t_e


class HostFeedback:
    """EKF plus a controller on the host (implements :class:`towkite.sim.control.OutputFeedback`).

    At step k > 0 the EKF predicts with the input applied on the previous step, then updates with y_k.
    When the controller is due it runs on the updated estimate with u_prev = the input applied last;
    the first call sees u_prev = 0.
    """

    def __init__(self, ekf: KiteEKF, controller: Controller) -> None:
        self.ekf = ekf
        self.controller = controller
        self._u_applied = 0.0
        self._u_prev_at_call = 0.0

    def step(self, y: np.ndarray, k: int, control_now: bool) -> FeedbackOutput:
        if k > 0:
            self.ekf.predict(self._u_applied)
        self.ekf.update(y)
        status, solve_s = "", 0.0
        if control_now:
            self._u_prev_at_call = self._u_applied
            outcome = self.controller.control(self.ekf.x.copy(), self._u_prev_at_call)
            self._u_applied, status, solve_s = outcome.u, outcome.recorded_status, outcome.solve_s
        return FeedbackOutput(self._u_applied, self.ekf.x.copy(), self._u_prev_at_call, status, solve_s)


def initial_estimate(draw: RunDraw, P0: np.ndarray, E0_init: float, v0_init: float) -> np.ndarray:
    """EKF start: true angles plus N(0, P0[:3]) noise, E0 and v0 at their nominal values."""
    return np.r_[draw.x0 + np.sqrt(np.asarray(P0, dtype=float)[:3]) * draw.ekf_x0_noise, E0_init, v0_init]


def simulate_run(
    model: KiteModel,
    draw: RunDraw,
    feedback,
    timing: LoopTiming,
    noise_std: float,
    plant_substeps: int,
    meta: dict,
) -> pd.DataFrame:
    """Simulate one closed-loop run and return its rows (the data contract, docs/design.md).

    Parameters
    ----------
    model : KiteModel
        The kite model (the plant uses it with the true E0 and wind of ``draw``).
    draw : RunDraw
        The run's random draws.
    feedback : OutputFeedback
        Estimator and controller (host or hardware in the loop).
    timing : LoopTiming
        Time grid.
    noise_std : float
        Standard deviation of the angle measurement noise [rad].
    plant_substeps : int
        RK4 substeps per plant step.
    meta : dict
        Constant columns: ``campaign``, ``eta`` [m], ``controller``.
    """
    if not noise_std >= 0:
        raise ValueError(f"noise_std must be >= 0 rad, got {noise_std!r}")
    plant = KitePlant(model, timing.t_e, plant_substeps, draw.E0, draw.wind)
    noise = noise_std * draw.measurement_noise(timing.n_steps)
    n = timing.n_steps
    state = np.empty((n, 3))
    est = np.empty((n, 5))
    ys = np.empty((n, 2))
    u = np.empty(n)
    u_prev = np.empty(n)
    ctrl = np.zeros(n, dtype=bool)
    solve_s = np.zeros(n)
    status = [""] * n
    x = draw.x0.copy()
    for k in range(n):
        y = measure(x, noise[k])
        control_now = k % timing.control_every == 0
        out = feedback.step(y, k, control_now)
        state[k], est[k], ys[k] = x, out.x_hat, y
        u[k], u_prev[k], ctrl[k] = out.u, out.u_prev, control_now
        solve_s[k], status[k] = out.solve_s, out.status
        x = plant.step(x, out.u, k)
    thrust_n, height = plant.thrust_and_height(state, u, np.arange(n))
    return run_frame(draw, timing, noise_std, meta, state, est, ys, u, u_prev, ctrl, solve_s, status, thrust_n,
                     height)


def run_frame(draw: RunDraw, timing: LoopTiming, noise_std: float, meta: dict, state: np.ndarray, est: np.ndarray,
              ys: np.ndarray, u: np.ndarray, u_prev: np.ndarray, ctrl: np.ndarray, solve_s: np.ndarray,
              status: list[str], thrust_n: np.ndarray, height: np.ndarray) -> pd.DataFrame:
    """The rows of one simulated run (the data contract, docs/design.md) from its per-step records.

    Parameters
    ----------
    draw, timing, noise_std, meta
        As for :func:`simulate_run`.
    state : numpy.ndarray, shape (n, 3)
        True states [rad].
    est : numpy.ndarray, shape (n, 5)
        Estimates after each update.
    ys : numpy.ndarray, shape (n, 2)
        Measurements [rad].
    u, u_prev : numpy.ndarray, shape (n,)
        Applied input and the input applied before the latest controller call [-].
    ctrl : numpy.ndarray of bool, shape (n,)
        Controller rows.
    solve_s : numpy.ndarray, shape (n,)
        Controller wall time [s] (0 between calls).
    status : list of str
        Controller status per row ("" between calls).
    thrust_n, height : numpy.ndarray, shape (n,)
        True thrust [N] and height [m] along the states.
    """
    thrust = thrust_n / 1e3
    t = np.arange(timing.n_steps) * timing.t_e
    frame = pd.DataFrame({
        "campaign": meta["campaign"], "run": draw.run, "t": t,
        "theta": state[:, 0], "phi": state[:, 1], "psi": state[:, 2],
        "theta_hat": est[:, 0], "phi_hat": est[:, 1], "psi_hat": est[:, 2], "E0_hat": est[:, 3], "v0_hat": est[:, 4],
        "y_theta": ys[:, 0], "y_phi": ys[:, 1], "u": u, "u_prev": u_prev, "ctrl": ctrl,
        "E0": draw.E0, "v0": draw.wind.speed(t), "v_m": draw.wind.v_m, "v_A": draw.wind.v_A, "v_f": draw.wind.v_f,
        "v_off": draw.wind.v_off, "eta": float(meta["eta"]), "t_c": timing.t_c, "noise_std": float(noise_std),
        "controller": meta["controller"], "seed": np.int64(draw.seed), "thrust_kN": thrust, "height_m": height,
        "solve_s": solve_s, "status": status,
    })
    return frame[COLUMNS]


def runs_frame(draws: Sequence[RunDraw], timing: LoopTiming, noise_std: float, metas: Sequence[dict],
               state: np.ndarray, est: np.ndarray, ys: np.ndarray, u: np.ndarray, u_prev: np.ndarray,
               ctrl: np.ndarray, solve_s: np.ndarray, status: Sequence[str], thrust_n: np.ndarray,
               height: np.ndarray) -> pd.DataFrame:
    """The rows of several runs of one time grid in one table, built column by column.

    The table equals ``pd.concat([run_frame(...) for each run], ignore_index=True)``: the same columns, dtypes and
    values, but without a table per run (the cost of many short runs). It holds the arrays it is given (views of
    them, not copies), so they must not change afterwards.

    Parameters
    ----------
    draws : sequence of RunDraw
        The runs' draws (R of them, R ≥ 1).
    timing, noise_std
        As for :func:`simulate_run`.
    metas : sequence of dict
        Each run's constant columns (``campaign``, ``eta`` [m], ``controller``).
    state : numpy.ndarray, shape (R, n, 3)
        True states [rad].
    est : numpy.ndarray, shape (R, n, 5)
        Estimates after each update.
    ys : numpy.ndarray, shape (R, n, 2)
        Measurements [rad].
    u, u_prev : numpy.ndarray, shape (R, n)
        Applied input and the input applied before the latest controller call [-].
    ctrl : numpy.ndarray of bool, shape (n,)
        Controller rows, the same in every run.
    solve_s : numpy.ndarray, shape (R, n) or (n,)
        Controller wall time [s] (0 between calls), per run or the same in every run.
    status : sequence of str, length n
        Controller status per step, the same in every run ("" between calls).
    thrust_n, height : numpy.ndarray, shape (R, n)
        True thrust [N] and height [m] along the states.

    Raises
    ------
    ValueError
        If there is no run, or not one setting per draw.
    """
    runs, n = len(draws), timing.n_steps
    if runs == 0 or len(metas) != runs:
        raise ValueError(f"a table of runs needs at least one run and one setting per draw, got {runs} draws and "
                         f"{len(metas)} settings")
    rows = runs * n
    columns = _made_columns(draws, timing, noise_std, metas, thrust_n, solve_s)
    state, est, ys = (np.asarray(a).reshape(rows, -1) for a in (state, est, ys))
    run_of_row, step_of_row = np.repeat(np.arange(runs, dtype=np.int32), n), np.tile(np.arange(n, dtype=np.int32), runs)
    columns.update({
        "campaign": _repeated_column([m["campaign"] for m in metas], run_of_row),
        "theta": state[:, 0], "phi": state[:, 1], "psi": state[:, 2],
        "theta_hat": est[:, 0], "phi_hat": est[:, 1], "psi_hat": est[:, 2], "E0_hat": est[:, 3], "v0_hat": est[:, 4],
        "y_theta": ys[:, 0], "y_phi": ys[:, 1], "u": np.reshape(u, rows), "u_prev": np.reshape(u_prev, rows),
        "ctrl": np.tile(np.asarray(ctrl, dtype=bool), runs),
        "controller": _repeated_column([m["controller"] for m in metas], run_of_row),
        "height_m": np.reshape(height, rows), "status": _repeated_column(list(status), step_of_row),
    })
    return pd.DataFrame({c: columns[c] for c in COLUMNS}, copy=False)


def _made_columns(draws: Sequence[RunDraw], timing: LoopTiming, noise_std: float, metas: Sequence[dict],
                  thrust_n: np.ndarray, solve_s: np.ndarray) -> dict[str, np.ndarray]:
    """The numeric columns of :func:`runs_frame` that are not the records themselves, by name (each of R·n rows).

    They come from two blocks (floats, integers), which the table takes without a copy: fresh memory in one large
    piece costs a fraction of what many pieces cost (numpy asks for huge pages above a few MB).
    """
    runs, n, t, winds = len(draws), timing.n_steps, np.arange(timing.n_steps) * timing.t_e, [d.wind for d in draws]
    per_run = {"E0": [d.E0 for d in draws], "v_m": [w.v_m for w in winds], "v_A": [w.v_A for w in winds],
               "v_f": [w.v_f for w in winds], "v_off": [w.v_off for w in winds],
               "eta": [float(m["eta"]) for m in metas], "t_c": [timing.t_c] * runs,
               "noise_std": [float(noise_std)] * runs}
    made = dict(zip([*per_run, "t", "v0", "thrust_kN", "solve_s"], np.empty((len(per_run) + 4, runs, n))))
    for name, values in per_run.items():
        made[name][:] = np.asarray(values, dtype=float)[:, None]
    made["t"][:] = t
    for r, wind in enumerate(winds):
        made["v0"][r] = wind.speed(t)  # as run_frame: each run's Wind.speed at the grid's times
    np.divide(thrust_n, 1e3, out=made["thrust_kN"])
    made["solve_s"][:] = solve_s
    made.update(zip(("run", "seed"), np.empty((2, runs, n), dtype=np.int64)))
    made["run"][:] = np.array([d.run for d in draws], dtype=np.int64)[:, None]
    made["seed"][:] = np.array([d.seed for d in draws], dtype=np.int64)[:, None]
    return {name: block.reshape(runs * n) for name, block in made.items()}


def _repeated_column(values: list, rows: np.ndarray):
    """The column ``[values[i] for i in rows]`` as pandas makes it of those values (text: pandas' text dtype).

    Text that pandas keeps in Arrow is gathered in Arrow, without a Python object per row.
    """
    dtype = pd.Series(values).dtype
    if isinstance(dtype, pd.StringDtype) and dtype.storage == "pyarrow" and all(isinstance(v, str) for v in values):
        import pyarrow as pa

        return pd.array(pa.array(values, type=pa.large_string()).take(pa.array(rows)), dtype=dtype)
    return np.asarray(values, dtype=object)[rows]
