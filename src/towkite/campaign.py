"""Campaigns: a named set of closed-loop runs (controller, η, t_c, noise, runs, duration, draw set).

A shard of a campaign is a contiguous block of its runs; the runs themselves depend only on the draw set
and the run index (``towkite.sim.draws``), never on the sharding.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from towkite.model import KiteModel, KiteParameters
from towkite.sim.closed_loop import HostFeedback, LoopTiming, initial_estimate, simulate_run
from towkite.sim.control import LabelledController
from towkite.sim.draws import DrawBoxes, draw_run
from towkite.sim.ekf import KiteEKF

LOG = logging.getLogger(__name__)
CONTROLLERS = ("rnmpc", "nn", "nnq")
SOURCES = ("host", "hil")
ROLES = ("train", "test", "sweep", "guarantee", "validation", "certificate")
BACKOFF = "backoff"
#: Controllers that may label the estimates a network campaign visits (``label:``).
LABELLERS = ("rnmpc",)
#: Columns a labelled campaign adds after the data contract's: the labeller's input, status and wall time at
#: every controller row (NaN, "" and 0 elsewhere).
LABEL_COLUMNS = ("u_label", "label_status", "label_solve_s")


@dataclass(frozen=True)
class CampaignSpec:
    """One campaign of the config (section ``campaigns.<name>``).

    Attributes
    ----------
    name : str
        Campaign name.
    controller : str
        ``rnmpc`` (multi-stage NMPC) or ``nn`` (trained network, host).
    eta : float or str or dict
        Backoff η [m]: a number, ``"backoff"`` (the verified η, read from ``psat.json`` inside the job),
        or ``{"uniform": [lo, hi]}`` drawn per run.
    t_c : float
        Controller sampling time [s].
    noise_std : float
        Measurement noise standard deviation [rad].
    runs : int
        Number of runs.
    duration : float
        Run length [s].
    draw_set : str
        Name of the draw set.
    shards : int
        Number of shards (Snakemake jobs).
    model : str or None
        Network name for ``nn``/``nnq`` campaigns (a key of the config's ``models``).
    role : str
        ``train``, ``test`` (a Table II column), ``sweep``, ``guarantee`` (a plain bound), ``validation`` (a network
        step on the validation draws) or ``certificate``.
    source : str
        ``host`` (EKF and controller in Python) or ``hil`` (firmware under QEMU).
    label : str or None
        ``rnmpc``: the network flies and the robust NMPC labels every estimate it visits (the columns
        :data:`LABEL_COLUMNS`; data aggregation for training). Host network campaigns only.
    """

    name: str
    controller: str
    eta: Any
    t_c: float
    noise_std: float
    runs: int
    duration: float
    draw_set: str
    shards: int
    role: str
    source: str
    model: str | None = None
    label: str | None = None

    @classmethod
    def from_config(cls, name: str, cfg: dict) -> "CampaignSpec":
        spec = cls(name=name, **cfg)
        spec.check()
        return spec

    def check(self) -> None:
        """Raise ``ValueError`` naming the key of an inconsistent setting."""
        key = f"campaigns.{self.name}"
        if self.controller not in CONTROLLERS:
            raise ValueError(f"{key}.controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if self.controller in ("nn", "nnq") and not self.model:
            raise ValueError(f"{key}.model is required for a network campaign (a key of `models`)")
        if self.source not in SOURCES:
            raise ValueError(f"{key}.source must be one of {SOURCES}, got {self.source!r}")
        if self.role not in ROLES:
            raise ValueError(f"{key}.role must be one of {ROLES}, got {self.role!r}")
        if self.controller == "nnq" and self.source != "hil":
            raise ValueError(f"{key}: the fixed-point network (nnq) runs only on the firmware; set source: hil")
        if self.controller == "rnmpc" and self.source != "host":
            raise ValueError(f"{key}: the NMPC runs on the host only; set source: host")
        if self.label is not None and (self.label not in LABELLERS or self.controller != "nn"
                                       or self.source != "host"):
            raise ValueError(f"{key}.label = {self.label!r}: only a host network campaign (controller: nn, "
                             f"source: host) can be labelled, by one of {LABELLERS}; remove the key otherwise")
        if not 1 <= self.shards <= self.runs:
            raise ValueError(f"{key}.shards must be in [1, runs={self.runs}], got {self.shards}")
        if isinstance(self.eta, dict):
            lo, hi = self.eta.get("uniform", (None, None))
            if lo is None or not 0 <= lo <= hi:
                raise ValueError(f"{key}.eta as a draw must be {{uniform: [lo, hi]}} with 0 <= lo <= hi, "
                                 f"got {self.eta}")
        elif isinstance(self.eta, str):
            if self.eta != BACKOFF:
                raise ValueError(f"{key}.eta must be a number >= 0, 'backoff' or {{uniform: [lo, hi]}}, "
                                 f"got {self.eta!r}")
        elif not (np.isfinite(self.eta) and self.eta >= 0):
            raise ValueError(f"{key}.eta must be >= 0 m, got {self.eta!r}")

    def shard_runs(self, shard: int) -> range:
        """Run indices of ``shard`` (contiguous blocks of near-equal size)."""
        if not 0 <= shard < self.shards:
            raise ValueError(f"shard {shard} out of range for campaign {self.name} with {self.shards} shards")
        return range(shard * self.runs // self.shards, (shard + 1) * self.runs // self.shards)

    def eta_flown(self, backoff: float | None) -> float | None:
        """The η every run of the campaign flies [m], or None when it is drawn per run."""
        if isinstance(self.eta, dict):
            return None
        return self.run_eta(0.0, backoff)

    def run_eta(self, eta_unit: float, backoff: float | None) -> float:
        """η of a run [m] from the run's U[0, 1) draw or the verified backoff."""
        if isinstance(self.eta, dict):
            lo, hi = self.eta["uniform"]
            return float(lo + (hi - lo) * eta_unit)
        if self.eta == BACKOFF:
            if backoff is None:
                raise ValueError(f"campaign {self.name} uses the verified backoff but no psat.json was given")
            return float(backoff)
        return float(self.eta)


def kite_model(config: dict) -> KiteModel:
    """The kite model of the config section ``kite``."""
    return KiteModel(KiteParameters(**config["kite"]))


def _make_nmpc(spec: CampaignSpec, config: dict, model: KiteModel):
    from towkite.nmpc.controller import MultiStageNMPC
    from towkite.nmpc.problem import NMPCSettings

    settings = NMPCSettings.from_config({**config["nmpc"], "t_c": spec.t_c})
    # the campaign's η when it has one; a drawn or verified η is set before each run (_simulate_runs)
    eta = 0.0 if isinstance(spec.eta, (str, dict)) else float(spec.eta)
    return MultiStageNMPC(model, settings, eta=eta)


def _make_controller(spec: CampaignSpec, config: dict, model: KiteModel, weights: str | Path | None):
    if spec.controller == "rnmpc":
        return _make_nmpc(spec, config, model)
    from towkite.policy.controller import NetworkController

    if weights is None:
        raise ValueError(f"campaign {spec.name} needs the weights.json of model {spec.model}")
    network = NetworkController(weights)
    if spec.label == "rnmpc":
        return LabelledController(network, _make_nmpc(spec, config, model))
    return network


def simulate_shard(
    config: dict,
    campaign: str,
    shard: int,
    weights: str | Path | None = None,
    backoff: float | None = None,
    elf: str | Path | None = None,
) -> pd.DataFrame:
    """Simulate the runs of one shard of ``campaign`` and return their rows (the data contract, docs/design.md).

    Parameters
    ----------
    config : dict
        The validated configuration.
    campaign : str
        Campaign name (a key of ``config["campaigns"]``).
    shard : int
        Shard index.
    weights : path, optional
        ``weights.json`` of the network for host ``nn`` campaigns.
    backoff : float, optional
        Verified backoff η [m] for campaigns with ``eta: backoff``.
    elf : path, optional
        Firmware image for ``source: hil`` campaigns (the EKF and the network run on it under QEMU).
    """
    if campaign not in config["campaigns"]:
        raise ValueError(f"unknown campaign {campaign!r}; the config defines {sorted(config['campaigns'])}")
    spec = CampaignSpec.from_config(campaign, config["campaigns"][campaign])
    if spec.source == "hil":
        if elf is None:
            raise ValueError(f"campaign {campaign} runs on the firmware but no firmware image was given")
        from towkite.embedded.session import HilSettings

        with HilSettings.from_config(config["firmware"]).session(elf) as session:
            return _simulate_runs(config, spec, shard, lambda draw, x0_hat: session.feedback(x0_hat), backoff)
    model = kite_model(config)
    ekf_cfg = config["ekf"]
    t_e = config["sim"]["t_e"]
    controller = _make_controller(spec, config, model, weights)

    def host_feedback(draw, x0_hat):
        return HostFeedback(KiteEKF(model, t_e, ekf_cfg["Q"], ekf_cfg["R"], ekf_cfg["P0"], x0_hat), controller)

    return _simulate_runs(config, spec, shard, host_feedback, backoff, controller)


def _simulate_runs(config: dict, spec: CampaignSpec, shard: int, make_feedback, backoff,
                   controller=None) -> pd.DataFrame:
    model = kite_model(config)
    boxes = DrawBoxes.from_config(config["draws"])
    timing = LoopTiming.from_seconds(config["sim"]["t_e"], spec.duration, spec.t_c)
    ekf_cfg = config["ekf"]
    label = spec.controller if spec.controller == "rnmpc" else f"{spec.controller}:{spec.model}"
    frames = []
    for run in spec.shard_runs(shard):
        draw = draw_run(config["seed"], spec.draw_set, run, boxes)
        eta = spec.run_eta(draw.eta_unit, backoff)
        if hasattr(controller, "reset"):
            controller.reset()
        if hasattr(controller, "eta"):
            controller.eta = eta
        x0_hat = initial_estimate(draw, ekf_cfg["P0"], ekf_cfg["E0_init"], ekf_cfg["v0_init"])
        frame = simulate_run(
            model, draw, make_feedback(draw, x0_hat), timing, spec.noise_std, config["sim"]["plant_substeps"],
            {"campaign": spec.name, "eta": eta, "controller": label},
        )
        if isinstance(controller, LabelledController):
            frame = _with_labels(frame, controller.take_labels(), spec.name, run)
        frames.append(frame)
    retries = getattr(controller, "cold_retries", 0)
    if retries:
        LOG.info("%s shard %d: %d warm-started solves failed and were retried from the cold guess", spec.name, shard,
                 retries)
    return pd.concat(frames, ignore_index=True)


def _with_labels(frame: pd.DataFrame, labels: list, campaign: str, run: int) -> pd.DataFrame:
    """``frame`` with the :data:`LABEL_COLUMNS` filled at its controller rows from ``labels`` (one per call)."""
    ctrl = frame["ctrl"].to_numpy(dtype=bool)
    if len(labels) != int(ctrl.sum()):
        raise RuntimeError(f"campaign {campaign} run {run}: {len(labels)} labels for {int(ctrl.sum())} controller "
                           "calls; the labelled controller was called outside the closed loop")
    u_label = np.full(len(frame), np.nan)
    status = np.full(len(frame), "", dtype=object)
    solve_s = np.zeros(len(frame))
    u_label[ctrl] = [lab.u for lab in labels]
    status[ctrl] = [lab.status for lab in labels]
    solve_s[ctrl] = [lab.solve_s for lab in labels]
    return frame.assign(u_label=u_label, label_status=status, label_solve_s=solve_s)


def check_campaigns(campaigns: dict[str, CampaignSpec], t_e: float) -> None:
    """Checks across campaigns, run while the DAG is built.

    Every campaign's ``t_c`` and ``duration`` must be multiples of ``t_e``, and the Table II test campaigns
    must be paired: one draw set, one run count and one duration for all of them.
    """
    for name, spec in campaigns.items():
        try:
            LoopTiming.from_seconds(t_e, spec.duration, spec.t_c)
        except ValueError as err:
            raise ValueError(f"campaigns.{name}: {err}") from None
    tests = {name: (spec.draw_set, spec.runs, spec.duration) for name, spec in campaigns.items() if spec.role == "test"}
    if len(set(tests.values())) > 1:
        listing = ", ".join(f"{n}: draw_set={d}, runs={r}, duration={T}" for n, (d, r, T) in sorted(tests.items()))
        raise ValueError(
            "the Table II test campaigns (role: test) must share draw_set, runs and duration so that every column "
            f"sees the same draws; got {listing}"
        )
