"""Random draws of one run, from (seed, draw set, run index) only.

The draws never depend on the shard, the controller or the campaign, so a campaign gives identical runs
in one shard or in ten, and every campaign on the same draw set sees the same wind, glide ratio, initial
state and measurement noise (paired comparisons).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from towkite.sim.plant import Wind

#: Largest seed of the config (``seed``, ``train.seed`` and the models' ``seed``; the schema's bound): a signed
#: 64-bit integer, which numpy's SeedSequence, torch's manual_seed and the tables' integer columns all take
#: (torch refuses 2**64 with "Overflow when unpacking long long").
SEED_MAX = 2**63 - 1


@dataclass(frozen=True)
class DrawBoxes:
    """Intervals that the run parameters are drawn from, uniformly (config section ``draws``).

    Attributes
    ----------
    E0, v_m, v_A, v_f, v_off : tuple of float
        Glide ratio [-], mean wind [m/s], amplitude [m/s], frequency [1/s], phase [rad] (Table I).
    theta0, phi0, psi0 : tuple of float
        Initial-state box [rad]; it must keep the kite above h_min.
    """

    E0: tuple[float, float]
    v_m: tuple[float, float]
    v_A: tuple[float, float]
    v_f: tuple[float, float]
    v_off: tuple[float, float]
    theta0: tuple[float, float]
    phi0: tuple[float, float]
    psi0: tuple[float, float]

    @classmethod
    def from_config(cls, cfg: dict) -> "DrawBoxes":
        boxes = {k: (float(v[0]), float(v[1])) for k, v in cfg.items()}
        for key, (lo, hi) in boxes.items():
            if not lo <= hi:
                raise ValueError(f"draws.{key} must be [low, high] with low <= high, got {[lo, hi]}")
        return cls(**boxes)


@dataclass(frozen=True)
class RunDraw:
    """Everything random about one run.

    Attributes
    ----------
    run : int
        Run index within the draw set.
    seed : int
        Integer seed that identifies the run's stream (recorded in the data).
    E0 : float
        True glide ratio [-].
    wind : Wind
        True wind.
    x0 : numpy.ndarray, shape (3,)
        True initial state [rad].
    ekf_x0_noise : numpy.ndarray, shape (3,)
        Standard-normal draws for the initial estimate error of θ, φ, ψ (scaled by sqrt(P0)).
    eta_unit : float
        A U[0, 1) draw for campaigns whose η is drawn per run.
    """

    run: int
    seed: int
    E0: float
    wind: Wind
    x0: np.ndarray
    ekf_x0_noise: np.ndarray
    eta_unit: float
    _noise_seed: np.random.SeedSequence

    def measurement_noise(self, n_steps: int) -> np.ndarray:
        """Standard-normal measurement noise for ``n_steps`` steps, shape (n_steps, 2).

        Scale by ``noise_std``: runs of different noise levels share the same normal draws, and a shorter
        run sees a prefix of a longer one's noise.
        """
        return np.random.default_rng(self._noise_seed).standard_normal((n_steps, 2))


def draw_set_key(name: str) -> int:
    """Stable 32-bit key of a draw-set name."""
    return zlib.crc32(name.encode("utf-8"))


def draw_run(seed: int, draw_set: str, run: int, boxes: DrawBoxes) -> RunDraw:
    """The draws of run ``run`` of ``draw_set`` under the root ``seed``."""
    if run < 0:
        raise ValueError(f"run index must be >= 0, got {run}")
    if not 0 <= int(seed) <= SEED_MAX:
        raise ValueError(f"seed = {seed!r} must be in [0, {SEED_MAX}] (a signed 64-bit integer)")
    root = np.random.SeedSequence([int(seed), draw_set_key(draw_set), int(run)])
    params_seq, init_seq, noise_seq, eta_seq = root.spawn(4)
    rng = np.random.default_rng(params_seq)

    def uniform(box: tuple[float, float]) -> float:
        return float(rng.uniform(box[0], box[1]))

    E0 = uniform(boxes.E0)
    wind = Wind(v_m=uniform(boxes.v_m), v_A=uniform(boxes.v_A), v_f=uniform(boxes.v_f), v_off=uniform(boxes.v_off))
    x0 = np.array([uniform(boxes.theta0), uniform(boxes.phi0), uniform(boxes.psi0)])
    return RunDraw(
        run=run,
        seed=int(root.generate_state(1)[0]),
        E0=E0,
        wind=wind,
        x0=x0,
        ekf_x0_noise=np.random.default_rng(init_seq).standard_normal(3),
        eta_unit=float(np.random.default_rng(eta_seq).uniform()),
        _noise_seed=noise_seq,
    )
