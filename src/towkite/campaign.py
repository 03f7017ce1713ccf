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
from towkite.sim.draws import DrawBoxes, RunDraw, draw_run
from towkite.sim.ekf import KiteEKF
from towkite.sim.lockstep import simulate_runs_lockstep

LOG = logging.getLogger(__name__)
CONTROLLERS = ("rnmpc", "nn", "nnq")
SOURCES = ("host", "hil", "native")
#: The draws a training campaign may narrow to a box of its own (``box``): the initial state.
BOX_KEYS = ("theta0", "phi0", "psi0")
ROLES = ("train", "test", "sweep", "guarantee", "validation", "certificate", "pairing")
BACKOFF = "backoff"
#: Controllers that may label the estimates a network campaign visits (``label:``).
LABELLERS = ("rnmpc",)
#: Columns a labelled campaign adds after the data contract's: the labeller's input, status and wall time at
#: every controller row (NaN, "" and 0 elsewhere).
LABEL_COLUMNS = ("u_label", "label_status", "label_solve_s")
#: Columns of a campaign table that :func:`worst_runs` ranks its runs by.
SELECTION_COLUMNS = ("run", "eta", "height_m")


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
        step on the validation draws), ``certificate`` or ``pairing`` (the robust NMPC on a certificate's first
        draws, the reference of its thrust claim).
    source : str
        ``host`` (EKF and controller in Python), ``hil`` (the firmware image under QEMU) or ``native`` (the
        firmware's C, EKF and network, compiled for the host, in a closed loop in C: the rows the image gives under
        QEMU, at a fraction of the time; :mod:`towkite.embedded.native`).
    label : str or None
        ``rnmpc``: the network flies and the robust NMPC labels every estimate it visits (the columns
        :data:`LABEL_COLUMNS`; data aggregation for training). Host network campaigns only.
    select : str or None
        Name of another campaign: this one flies the ``runs`` runs of it with the largest dips
        d = η − min_t (h − h_min) (:func:`worst_runs`), with their run indices, so their draws. It must share the
        draw set, η, t_c, noise and duration (:func:`check_campaigns`); the aggregation steps label where the
        network they retrain came closest to the limit.
    box : dict or None
        A training campaign's own initial-state box (:data:`BOX_KEYS` → ``[lo, hi]`` [rad]), inside the config's
        ``draws``: its runs start where a network's losses start (:func:`draw_boxes`). Training campaigns only; the
        validation, test and certificate campaigns fly the config's box.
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
    select: str | None = None
    box: dict | None = None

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
        if self.controller == "nnq" and self.source not in ("hil", "native"):
            raise ValueError(f"{key}: the fixed-point network (nnq) runs only in the firmware's C; set source: hil "
                             "or native")
        if self.source == "native" and self.role not in ("validation", "certificate"):
            raise ValueError(f"{key}: a native campaign is a validation or a certificate (role: validation or "
                             f"certificate), got role {self.role!r}; Table II's columns fly on the host or under QEMU")
        if self.role == "pairing" and self.controller != "rnmpc":
            raise ValueError(f"{key}: a pairing campaign is the robust NMPC flying a certificate's first draws "
                             f"(controller: rnmpc), got controller {self.controller!r}")
        if self.controller == "rnmpc" and self.source != "host":
            raise ValueError(f"{key}: the NMPC runs on the host only; set source: host")
        if self.label is not None and (self.label not in LABELLERS or self.controller != "nn"
                                       or self.source != "host"):
            raise ValueError(f"{key}.label = {self.label!r}: only a host network campaign (controller: nn, "
                             f"source: host) can be labelled, by one of {LABELLERS}; remove the key otherwise")
        if self.box is not None:
            if self.role != "train":
                raise ValueError(f"{key}.box: only a training campaign (role: train) draws from a box of its own; the "
                                 f"{self.role} campaigns fly the config's draws")
            unknown = sorted(set(self.box) - set(BOX_KEYS))
            if unknown or not self.box:
                raise ValueError(f"{key}.box has keys {unknown or 'none'}; give intervals of {', '.join(BOX_KEYS)}")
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
        """Positions of ``shard``'s runs among the campaign's (contiguous blocks of near-equal size).

        The positions are the run indices unless the campaign selects its runs from another (``select``).
        """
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
    from towkite.nmpc.settings import NMPCSettings

    # a shard's config holds the flying solver's options only (towkite.sim.dependencies)
    settings = NMPCSettings.from_config(config, require_all=False, t_c=spec.t_c)
    # the campaign's η when it has one; a drawn or verified η is set before each run (_simulate_runs)
    eta = 0.0 if isinstance(spec.eta, (str, dict)) else float(spec.eta)
    return MultiStageNMPC(model, settings, eta=eta)


def _make_controller(spec: CampaignSpec, config: dict, model: KiteModel, weights: str | Path | dict | None):
    if spec.controller == "rnmpc":
        return _make_nmpc(spec, config, model)
    from towkite.policy.controller import NetworkController

    if weights is None:
        raise ValueError(f"campaign {spec.name} needs the weights.json of model {spec.model}")
    network = NetworkController(weights)
    if spec.label == "rnmpc":
        return LabelledController(network, _make_nmpc(spec, config, model))
    return network


def worst_runs(table: pd.DataFrame, count: int, h_min: float) -> list[int]:
    """The run indices of the ``count`` runs of a campaign table with the largest dips, in ascending order.

    Parameters
    ----------
    table : DataFrame
        A merged campaign table, or its :data:`SELECTION_COLUMNS` (``run``, ``eta`` [m], ``height_m`` [m]).
    count : int
        Runs to return, 1 ≤ count ≤ the table's runs.
    h_min : float
        Height limit [m].

    Returns
    -------
    list of int
        The runs ranked by the dip d = η − (min_t h − h_min) [m], largest first, ties broken by the smaller run
        index; the first ``count`` of them, sorted.
    """
    per_run = table.groupby("run", sort=True).agg(eta=("eta", "first"), h=("height_m", "min"))
    if not 1 <= count <= len(per_run):
        raise ValueError(f"cannot select {count} runs from a table of {len(per_run)}; set the selecting campaign's "
                         f"runs to at most {len(per_run)}")
    dips = per_run["eta"].to_numpy(float) - (per_run["h"].to_numpy(float) - h_min)
    if not np.isfinite(dips).all():
        raise ValueError("non-finite height or η in the table the runs are selected from; rebuild it")
    order = np.lexsort((per_run.index.to_numpy(), -dips))
    return sorted(int(r) for r in per_run.index.to_numpy()[order[:count]])


def simulate_shard(
    config: dict,
    campaign: str,
    shard: int,
    weights: str | Path | dict | None = None,
    backoff: float | None = None,
    elf: str | Path | None = None,
    runs: list[int] | None = None,
    native: tuple[str | Path, str | Path] | None = None,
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
    weights : path or dict, optional
        ``weights.json`` of the network for host ``nn`` campaigns: its path, or the decoded object.
    backoff : float, optional
        Verified backoff η [m] for campaigns with ``eta: backoff``.
    elf : path, optional
        Firmware image for ``source: hil`` campaigns (the EKF and the network run on it under QEMU), built for the
        link of config ``firmware.campaign_link`` (``uart`` when the key is absent).
    runs : list of int, optional
        The campaign's run indices when it selects them (``select``, :func:`worst_runs`); 0 … runs − 1 otherwise.
    native : (path, path), optional
        For ``source: native`` campaigns: the firmware's source directory and the network's generated C (rule
        codegen's ``gen/``), compiled here into the host library the loop runs on (float, or Q15 for ``nnq``).
    """
    if campaign not in config["campaigns"]:
        raise ValueError(f"unknown campaign {campaign!r}; the config defines {sorted(config['campaigns'])}")
    spec = CampaignSpec.from_config(campaign, config["campaigns"][campaign])
    if (runs is None) != (spec.select is None) or (runs is not None and len(runs) != spec.runs):
        raise ValueError(f"campaign {campaign}: select = {spec.select!r} needs its {spec.runs} selected run indices, "
                         f"got {None if runs is None else len(runs)}")
    if spec.source == "hil":
        if elf is None:
            raise ValueError(f"campaign {campaign} runs on the firmware but no firmware image was given")
        from towkite.embedded.session import HilSettings

        link = config["firmware"].get("campaign_link", "uart")
        with HilSettings.from_config(config["firmware"]).session(elf, link=link) as session:
            return _simulate_runs(config, spec, shard, lambda draw, x0_hat: session.feedback(x0_hat), backoff,
                                  runs=runs)
    if spec.source == "native":
        if native is None:
            raise ValueError(f"campaign {campaign} flies the firmware's C natively but no firmware sources and "
                             "generated C were given (native=(firmware_src, gen_dir))")
        return _simulate_natively(config, campaign, shard, native, backoff, runs)
    model = kite_model(config)
    ekf_cfg = config["ekf"]
    t_e = config["sim"]["t_e"]
    controller = _make_controller(spec, config, model, weights)

    from towkite.policy.controller import NetworkController

    if isinstance(controller, NetworkController):  # a labelled network campaign is a LabelledController
        return _simulate_runs_lockstep(config, spec, shard, model, controller, backoff, runs)

    def host_feedback(draw, x0_hat):
        return HostFeedback(KiteEKF(model, t_e, ekf_cfg["Q"], ekf_cfg["R"], ekf_cfg["P0"], x0_hat), controller)

    return _simulate_runs(config, spec, shard, host_feedback, backoff, controller, runs)


def simulate_shard_with(config: dict, campaign: str, shard: int, make_feedback, backoff: float | None = None,
                        runs: list[int] | None = None) -> pd.DataFrame:
    """The runs of one shard of ``campaign`` flown with the output feedback ``make_feedback(draw, x0_hat)`` gives each
    (an :class:`towkite.sim.control.OutputFeedback`), with the campaign's draws, noise, plant and time grid: the rows
    :func:`simulate_shard` gives when that feedback is the campaign's own. For flying a campaign's draws with
    another implementation of its controller (:class:`towkite.embedded.native.NativeFeedback` for a HIL campaign)."""
    if campaign not in config["campaigns"]:
        raise ValueError(f"unknown campaign {campaign!r}; the config defines {sorted(config['campaigns'])}")
    spec = CampaignSpec.from_config(campaign, config["campaigns"][campaign])
    return _simulate_runs(config, spec, shard, make_feedback, backoff, runs=runs)


def simulate_shard_natively(config: dict, campaign: str, shard: int, firmware_library: str | Path,
                            backoff: float | None = None, runs: list[int] | None = None) -> pd.DataFrame:
    """The runs of one shard of a HIL ``campaign`` with the firmware's computation on the host, loop in C
    (:class:`towkite.embedded.native.NativeLoop` on ``firmware_library``, the host build of the campaign's network,
    float or Q15, :func:`towkite.embedded.native.build_native_library`): the rows the image gives under QEMU but
    ``solve_s``."""
    if campaign not in config["campaigns"]:
        raise ValueError(f"unknown campaign {campaign!r}; the config defines {sorted(config['campaigns'])}")
    spec = CampaignSpec.from_config(campaign, config["campaigns"][campaign])
    from towkite.embedded.native import NativeLoop

    loop = NativeLoop(firmware_library, kite_model(config), config["sim"]["t_e"], config["sim"]["plant_substeps"])
    shard_draws = _shard_draws(config, spec, shard, backoff, runs)
    label = _controller_label(spec)
    return loop.fly_frame([d for d, _, _ in shard_draws], np.stack([x for _, _, x in shard_draws]),
                          LoopTiming.from_seconds(config["sim"]["t_e"], spec.duration, spec.t_c), spec.noise_std,
                          [{"campaign": spec.name, "eta": eta, "controller": label} for _, eta, _ in shard_draws])


def _simulate_natively(config: dict, campaign: str, shard: int, native: tuple[str | Path, str | Path], backoff,
                       runs: list[int] | None) -> pd.DataFrame:
    """A native campaign's shard: its network's host library from the compiled-library cache (built there once per
    network and build, :func:`towkite.embedded.native.cached_native_library`), then flown."""
    from towkite.embedded.native import cached_native_library

    fixed = config["campaigns"][campaign]["controller"] == "nnq"
    library = cached_native_library(native[0], native[1], fixed=fixed)
    return simulate_shard_natively(config, campaign, shard, library, backoff, runs)


def draw_boxes(spec: CampaignSpec, draws: dict) -> DrawBoxes:
    """The boxes ``spec``'s runs are drawn from: the config's ``draws``, its initial state narrowed to ``spec.box``.

    Raises
    ------
    ValueError
        If a box interval is not [lo, hi] with lo <= hi inside the config's (the message names the key).
    """
    if spec.box is None:
        return DrawBoxes.from_config(draws)
    for key, interval in spec.box.items():
        lo, hi = (float(v) for v in interval)
        outer = [float(v) for v in draws[key]]
        if not outer[0] <= lo <= hi <= outer[1]:
            raise ValueError(f"campaigns.{spec.name}.box.{key} = {[lo, hi]} must be [low, high] with low <= high "
                             f"inside draws.{key} = {outer}")
    return DrawBoxes.from_config({**draws, **spec.box})


def _shard_draws(config: dict, spec: CampaignSpec, shard: int, backoff,
                 runs: list[int] | None) -> list[tuple[RunDraw, float, np.ndarray]]:
    """Each run of the shard: its draw, its η [m] and its initial estimate, in run order."""
    boxes = draw_boxes(spec, config["draws"])
    ekf_cfg = config["ekf"]
    out = []
    for position in spec.shard_runs(shard):
        run = position if runs is None else int(runs[position])
        draw = draw_run(config["seed"], spec.draw_set, run, boxes)
        x0_hat = initial_estimate(draw, ekf_cfg["P0"], ekf_cfg["E0_init"], ekf_cfg["v0_init"])
        out.append((draw, spec.run_eta(draw.eta_unit, backoff), x0_hat))
    return out


def _controller_label(spec: CampaignSpec) -> str:
    return spec.controller if spec.controller == "rnmpc" else f"{spec.controller}:{spec.model}"


def _simulate_runs_lockstep(config: dict, spec: CampaignSpec, shard: int, model: KiteModel, network, backoff,
                            runs: list[int] | None) -> pd.DataFrame:
    """A host network campaign's shard with its runs in lockstep (:mod:`towkite.sim.lockstep`): the same rows."""
    shard_draws = _shard_draws(config, spec, shard, backoff, runs)
    label = _controller_label(spec)
    frames = simulate_runs_lockstep(
        model, [d for d, _, _ in shard_draws], np.stack([x for _, _, x in shard_draws]), network,
        config["ekf"], LoopTiming.from_seconds(config["sim"]["t_e"], spec.duration, spec.t_c), spec.noise_std,
        config["sim"]["plant_substeps"], [{"campaign": spec.name, "eta": eta, "controller": label}
                                          for _, eta, _ in shard_draws],
    )
    return pd.concat(frames, ignore_index=True)


def _simulate_runs(config: dict, spec: CampaignSpec, shard: int, make_feedback, backoff,
                   controller=None, runs: list[int] | None = None) -> pd.DataFrame:
    model = kite_model(config)
    timing = LoopTiming.from_seconds(config["sim"]["t_e"], spec.duration, spec.t_c)
    label = _controller_label(spec)
    frames = []
    for draw, eta, x0_hat in _shard_draws(config, spec, shard, backoff, runs):
        run = draw.run
        if hasattr(controller, "reset"):
            controller.reset()
        if hasattr(controller, "eta"):
            controller.eta = eta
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

    Every campaign's ``t_c`` and ``duration`` must be multiples of ``t_e``; a campaign that selects its runs
    from another must fly that campaign's draws at its conditions; the Table II test campaigns must be paired:
    one draw set, one run count and one duration for all of them.
    """
    for name, spec in campaigns.items():
        try:
            LoopTiming.from_seconds(t_e, spec.duration, spec.t_c)
        except ValueError as err:
            raise ValueError(f"campaigns.{name}: {err}") from None
        if spec.select is not None:
            _check_selection(name, spec, campaigns)
    tests = {name: (spec.draw_set, spec.runs, spec.duration) for name, spec in campaigns.items() if spec.role == "test"}
    if len(set(tests.values())) > 1:
        listing = ", ".join(f"{n}: draw_set={d}, runs={r}, duration={T}" for n, (d, r, T) in sorted(tests.items()))
        raise ValueError(
            "the Table II test campaigns (role: test) must share draw_set, runs and duration so that every column "
            f"sees the same draws; got {listing}"
        )


def _check_selection(name: str, spec: CampaignSpec, campaigns: dict[str, CampaignSpec]) -> None:
    key = f"campaigns.{name}.select"
    source = campaigns.get(spec.select)
    if source is None or spec.select == name:
        raise ValueError(f"{key} = {spec.select!r} must name another campaign; the config defines {sorted(campaigns)}")
    if source.select is not None:
        raise ValueError(f"{key}: campaign {spec.select} selects its own runs; select from a campaign that flies "
                         "all of its draws")
    fields = ("draw_set", "eta", "t_c", "noise_std", "duration", "box")
    differ = [f"{f} ({getattr(spec, f)!r} against {getattr(source, f)!r})" for f in fields
              if getattr(spec, f) != getattr(source, f)]
    if differ:
        raise ValueError(f"{key}: a selected run re-flies a run of {spec.select}, so {name} must share its "
                         f"{', '.join(differ)}")
    if spec.runs > source.runs:
        raise ValueError(f"{key}: {name} selects {spec.runs} runs but {spec.select} has {source.runs}; lower "
                         f"campaigns.{name}.runs")
