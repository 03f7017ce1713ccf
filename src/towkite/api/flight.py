"""Fly a trained network in the closed loop on the host: :func:`fly`, a campaign of one shard, as the pipeline flies it.

The runs are those of a host network campaign (:func:`towkite.campaign.simulate_shard`, its runs in lockstep,
:mod:`towkite.sim.lockstep`): the same draw set, run indices and settings give the rows of the pipeline's campaign
table, ``solve_s`` aside.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd
import yaml

from towkite.api.controller import Controller, load_controller
from towkite.campaign import simulate_shard
from towkite.pinning import unpinned
from towkite.sim.closed_loop import LoopTiming

#: The config sections a flight reads (the plant, the EKF, the draws and their seed).
CONFIG_SECTIONS = ("seed", "kite", "sim", "ekf", "draws")
#: The Table II run length [s], the default duration.
PAPER_DURATION_S = 70.0
#: The paper's measurement noise, a standard deviation [rad].
PAPER_NOISE_STD = 0.01


def _read_config(config: str | Path | Mapping[str, Any]) -> tuple[dict[str, Any], str]:
    """The config as a dict, and how to name it in an error."""
    if isinstance(config, Mapping):
        return dict(config), "the config"
    path = Path(config)
    try:
        loaded = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise FileNotFoundError(f"{path}: cannot read the config ({err}); give a pipeline config such as "
                                "config/config.yaml or config/smoke.yaml") from None
    if not isinstance(loaded, dict):
        raise ValueError(f"{path}: not a pipeline config (a YAML mapping); use config/config.yaml as the model")
    return loaded, str(path)


def _check_number(name: str, value: Any, low: float = 0.0) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < low:
        raise ValueError(f"fly: {name} must be a finite number >= {low:g}, got {value!r}")
    return float(value)


def fly(controller: Controller | str | Path, *, config: str | Path | Mapping[str, Any], draw_set: str,
        runs: int = 1, t_c: float | None = None, noise_std: float = PAPER_NOISE_STD,
        duration: float = PAPER_DURATION_S, eta: float = 0.0, campaign: str = "fly") -> pd.DataFrame:
    """Fly ``runs`` closed-loop runs of a network on the host: plant, measurement noise, EKF, network.

    Parameters
    ----------
    controller : Controller or path
        The network (:func:`towkite.api.load_controller`), or a model directory / weights.json to load.
    config : path or mapping
        A pipeline config (``config/config.yaml``, ``config/smoke.yaml``): its ``seed``, ``kite``, ``sim``, ``ekf``
        and ``draws`` sections are used (``nmpc.t_c`` too when ``t_c`` is not given).
    draw_set : str
        The draw set: with the seed and the run index it fixes each run's parameters, initial state and noise
        (``"test"`` gives Table II's runs).
    runs : int
        Runs 0 … runs − 1 of the draw set.
    t_c : float, optional
        Controller sampling time [s], a multiple of ``sim.t_e`` (default: the config's ``nmpc.t_c``).
    noise_std : float
        Standard deviation of the angle measurements [rad].
    duration : float
        Run length [s], a multiple of ``sim.t_e``.
    eta : float
        The height backoff η [m] written in the ``eta`` column. A network flies what it learnt: η is the one its
        training data flew, not a setting of the flight.
    campaign : str
        The ``campaign`` column.

    Returns
    -------
    pandas.DataFrame
        One row per plant step of every run, the columns of a campaign table (the data contract, docs/design.md),
        ordered by run and time; ``solve_s`` [s] is each run's share of the network's evaluation. ``attrs["spec"]``
        is the campaign entry it flew, ``attrs["network_sha256"]`` the SHA-256 of the weights, and
        ``attrs["unpinned"]`` what in this process does not run the pinned processor paths
        (:func:`towkite.pinning.unpinned`): when it is empty the rows are the pipeline's bits on any x86-64
        processor; otherwise they may differ from them in the last bits. To pin, start Python with
        :func:`towkite.pinning.pinned_environment` set (the Snakefile does this for every job).

    Raises
    ------
    ValueError
        Naming the argument or the config section that is out of range or missing.
    """
    if not isinstance(controller, Controller):
        controller = load_controller(controller)
    cfg, source = _read_config(config)
    missing = [key for key in CONFIG_SECTIONS if key not in cfg]
    if missing:
        raise ValueError(f"{source} has no {', '.join(missing)}; fly needs the sections {', '.join(CONFIG_SECTIONS)} "
                         "of a pipeline config (config/config.yaml)")
    if t_c is None:
        try:
            t_c = cfg["nmpc"]["t_c"]
        except (KeyError, TypeError):
            raise ValueError(f"{source} has no nmpc.t_c; pass t_c= (the controller's sampling time [s])") from None
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ValueError(f"fly: runs must be an integer >= 1, got {runs!r}")
    if not isinstance(draw_set, str) or not draw_set:
        raise ValueError(f"fly: draw_set must be a non-empty name, such as 'test', got {draw_set!r}")
    t_c, duration = _check_number("t_c", t_c), _check_number("duration", duration)
    noise_std, eta = _check_number("noise_std", noise_std), _check_number("eta", eta)
    try:
        LoopTiming.from_seconds(float(cfg["sim"]["t_e"]), duration, t_c)
    except ValueError as err:
        raise ValueError(f"fly: {err}") from None
    spec = {"controller": "nn", "model": controller.name, "eta": eta, "t_c": t_c, "noise_std": noise_std,
            "runs": runs, "duration": duration, "draw_set": draw_set, "shards": 1, "role": "test", "source": "host"}
    flight = {key: cfg[key] for key in CONFIG_SECTIONS}
    flight["campaigns"] = {campaign: spec}
    frame = simulate_shard(flight, campaign, 0, weights=controller.weights)
    frame.attrs.update(spec=spec, network_sha256=controller.sha256, unpinned=unpinned())
    return frame
