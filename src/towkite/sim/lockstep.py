"""Closed loops of several runs in lockstep: one plant, EKF and network evaluation per step for all of them.

A host network campaign's run spends almost all of its time in per-call overhead (Python, argument handling,
BLAS dispatch) around a few microseconds of arithmetic. Stepping the runs of a shard together pays that overhead
once per step instead of once per run. Each run's numbers stay those of :func:`towkite.sim.closed_loop.simulate_run`
with :class:`towkite.sim.closed_loop.HostFeedback` to the bit: every evaluation is the single run's operation
repeated per run (:class:`~towkite.sim.plant.KitePlantBank`, :class:`~towkite.sim.ekf.KiteEKFBank`,
:meth:`towkite.policy.controller.NetworkController.control_bank`), and ``tests/test_lockstep.py`` compares whole
runs column by column. The one exception is ``solve_s``, a wall time: a run's entry at a controller call is the
bank's evaluation time divided by its runs, that run's share.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import pandas as pd

from towkite.model import KiteModel
from towkite.sim.closed_loop import LoopTiming, run_frame
from towkite.sim.draws import RunDraw
from towkite.sim.ekf import KiteEKFBank
from towkite.sim.plant import KitePlantBank, measure, true_thrust_and_height

#: Runs stepped together at most; a shard with more is flown in banks of this size. Memory grows with it (about
#: 0.15 MB of records per run of 70 s), the per-step overhead shrinks with it; beyond a few hundred runs the
#: arithmetic dominates. The numbers do not depend on it.
BANK_RUNS = 256


def simulate_runs_lockstep(
    model: KiteModel,
    draws: Sequence[RunDraw],
    x0_hats: np.ndarray,
    network,
    ekf_settings: dict,
    timing: LoopTiming,
    noise_std: float,
    plant_substeps: int,
    metas: Sequence[dict],
) -> list[pd.DataFrame]:
    """Simulate runs of a host network campaign together; each run's rows as :func:`simulate_run` gives them.

    Parameters
    ----------
    model : KiteModel
        The kite model.
    draws : sequence of RunDraw
        The runs' draws.
    x0_hats : numpy.ndarray, shape (len(draws), 5)
        The runs' initial estimates (:func:`towkite.sim.closed_loop.initial_estimate`).
    network : NetworkController
        The controller (its :meth:`~towkite.policy.controller.NetworkController.control_bank`).
    ekf_settings : dict
        The config section ``ekf`` (``Q``, ``R``, ``P0``).
    timing : LoopTiming
        Time grid.
    noise_std : float
        Standard deviation of the angle measurement noise [rad].
    plant_substeps : int
        RK4 substeps per plant step.
    metas : sequence of dict
        Each run's constant columns: ``campaign``, ``eta`` [m], ``controller``.

    Returns
    -------
    list of pandas.DataFrame
        One table per run, in the order of ``draws``.

    Raises
    ------
    ValueError
        If the arguments do not give one draw, estimate and setting per run, ``noise_std`` is negative, or a
        measurement or network output turns non-finite (the message names the campaign and the run).
    FloatingPointError
        If a run's true state turns non-finite (the message names the campaign and the run).
    """
    if not noise_std >= 0:
        raise ValueError(f"noise_std must be >= 0 rad, got {noise_std!r}")
    if not len(draws) == len(x0_hats) == len(metas):
        raise ValueError(f"{len(draws)} draws, {len(x0_hats)} initial estimates and {len(metas)} run settings: "
                         "one of each per run")
    frames = []
    for start in range(0, len(draws), BANK_RUNS):
        bank = slice(start, start + BANK_RUNS)
        frames += _simulate_bank(model, draws[bank], np.asarray(x0_hats)[bank], network, ekf_settings, timing,
                                 noise_std, plant_substeps, metas[bank])
    return frames


def _simulate_bank(model, draws, x0_hats, network, ekf_settings, timing, noise_std, plant_substeps,
                   metas) -> list[pd.DataFrame]:
    try:
        return _fly_bank(model, draws, x0_hats, network, ekf_settings, timing, noise_std, plant_substeps, metas)
    except (ValueError, FloatingPointError) as err:
        raise type(err)(f"campaign {metas[0].get('campaign')!r}, runs in lockstep: {err}") from err


def _fly_bank(model, draws, x0_hats, network, ekf_settings, timing, noise_std, plant_substeps,
              metas) -> list[pd.DataFrame]:
    runs, n = len(draws), timing.n_steps
    run_ids = [d.run for d in draws]
    plant = KitePlantBank(model, timing.t_e, plant_substeps, [d.E0 for d in draws], [d.wind for d in draws], run_ids)
    ekf = KiteEKFBank(model, timing.t_e, ekf_settings["Q"], ekf_settings["R"], ekf_settings["P0"], x0_hats, run_ids)
    noise = np.stack([noise_std * d.measurement_noise(n) for d in draws])  # (runs, n, 2)
    state = np.empty((runs, n, 3))
    est = np.empty((runs, n, 5))
    ys = np.empty((runs, n, 2))
    u = np.empty((runs, n))
    u_prev = np.empty((runs, n))
    solve_s = np.zeros((runs, n))
    ctrl = np.arange(n) % timing.control_every == 0
    x = np.stack([d.x0 for d in draws]).astype(float)
    u_applied = np.zeros(runs)
    u_prev_at_call = np.zeros(runs)
    for k in range(n):
        y = measure(x, noise[:, k])
        if k > 0:
            ekf.predict(u_applied)
        ekf.update(y)
        if ctrl[k]:
            u_prev_at_call = u_applied.copy()
            t0 = time.perf_counter()
            u_applied = network.control_bank(ekf.x, u_prev_at_call, run_ids)
            solve_s[:, k] = (time.perf_counter() - t0) / runs
        state[:, k], est[:, k], ys[:, k] = x, ekf.x, y
        u[:, k], u_prev[:, k] = u_applied, u_prev_at_call
        x = plant.step(x, u_applied, k)
    status = np.where(ctrl, "ok", "").tolist()
    # true thrust and height of all runs in one mapped evaluation, each run's v0 as KitePlant.thrust_and_height forms it
    v0 = np.stack([np.asarray(d.wind.speed(np.arange(n) * timing.t_e), dtype=float) for d in draws])
    E0 = np.repeat([d.E0 for d in draws], n)
    thrust_n, height = true_thrust_and_height(model, state.reshape(-1, 3), u.ravel(), E0, v0.ravel())
    thrust_n, height = thrust_n.reshape(runs, n), height.reshape(runs, n)
    return [
        run_frame(draw, timing, noise_std, meta, state[r], est[r], ys[r], u[r], u_prev[r], ctrl, solve_s[r],
                  list(status), thrust_n[r], height[r])
        for r, (draw, meta) in enumerate(zip(draws, metas))
    ]
