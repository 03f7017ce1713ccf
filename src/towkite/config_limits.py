"""Checks of values that pass the schema one by one but not together, made while the DAG is built.

Each of them would otherwise fail late or badly: a p_sat curve of 10^13 points (a MemoryError in the fit), a
figure or agreement run beyond its campaign's runs (a ValueError naming the run, minutes into the pipeline), a
controller period that is not a whole number of plant steps, NMPC options that contradict each other (found by the
first NMPC job). Every message names the key, the value, the bound
and the fix.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from towkite.campaign import CampaignSpec, draw_boxes
from towkite.configuration import ConfigError
from towkite.nmpc.settings import NMPCSettings
from towkite.sim.closed_loop import whole_steps
from towkite.sim.draws import DrawBoxes
from towkite.verify.psat import MAX_CURVE_POINTS, curve_points, curve_too_long

__all__ = ["check_limits", "run_indices"]


def run_indices(campaigns: Mapping[str, Mapping[str, Any]], name: str) -> int:
    """How many run indices campaign ``name``'s table can hold: its ``runs``, or for a campaign that selects its
    runs from another (``select``) that one's ``runs`` (the selected indices are a subset of them)."""
    spec = campaigns[name]
    source = campaigns.get(spec.get("select", ""), spec)
    return int(source["runs"])


def _timing(config: Mapping[str, Any]) -> list[str]:
    t_e = float(config["sim"]["t_e"])
    problems = []
    keyed = [("nmpc.t_c", config["nmpc"]["t_c"])]
    for name, spec in config["campaigns"].items():
        keyed += [(f"campaigns.{name}.t_c", spec["t_c"]), (f"campaigns.{name}.duration", spec["duration"])]
    for key, seconds in keyed:
        if whole_steps(float(seconds), t_e) is None:
            lower = max(1, int(float(seconds) / t_e)) * t_e
            problems.append(f"{key} = {seconds!r} s is not a whole number (>= 1) of plant steps sim.t_e = {t_e!r} s "
                            f"({float(seconds) / t_e:.6g} steps); set a multiple of sim.t_e, e.g. {lower:.6g}")
    return problems


def _curve(config: Mapping[str, Any]) -> list[str]:
    curve = config["verification"]["curve"]
    lo, hi, step = float(curve["eta_min"]), float(curve["eta_max"]), float(curve["step"])
    points = curve_points(lo, hi, step)
    return [curve_too_long(lo, hi, step, points)] if points > MAX_CURVE_POINTS else []


def _runs(config: Mapping[str, Any]) -> list[str]:
    campaigns = config["campaigns"]
    problems = []

    def need(key: str, run: int, campaign: str, via: str) -> None:
        if campaign not in campaigns:
            return  # a dangling name: check_references names it
        count = run_indices(campaigns, campaign)
        if run >= count:
            problems.append(f"{key} = {run!r} is not a run of campaign {campaign} ({via}), whose run indices are "
                            f"0 to {count - 1}; set {key} < {count} or raise campaigns.{campaign}.runs")

    report = config["report"]
    for which, campaign in report["figure_campaigns"].items():
        need("report.figure_run", report["figure_run"], campaign, f"report.figure_campaigns.{which}")
    agreement = config["firmware"]["agreement"]
    for i, run in enumerate(agreement["runs"]):
        need(f"firmware.agreement.runs[{i}]", run, agreement["campaign"], "firmware.agreement.campaign")
    return problems


def _firmware(config: Mapping[str, Any]) -> list[str]:
    fw = config["firmware"]
    problems = []
    proof = fw["equality"]
    if proof["uart_runs"] > proof["runs"]:
        problems.append(f"firmware.equality.uart_runs = {proof['uart_runs']} must be <= firmware.equality.runs = "
                        f"{proof['runs']} (the UART image flies some of the proof's runs); lower it")
    if fw["reply_poll_s"] >= fw["timeout_s"]:
        problems.append(f"firmware.reply_poll_s = {fw['reply_poll_s']!r} s must be < firmware.timeout_s = "
                        f"{fw['timeout_s']!r} s (the poll is part of a request's deadline); lower the poll or raise "
                        "the timeout")
    return problems


def _settings(config: Mapping[str, Any]) -> list[str]:
    """The checks of the settings objects the jobs build (NMPCSettings, DrawBoxes), made now rather than in a job."""
    problems = []
    for name, cfg in config["campaigns"].items():
        if cfg.get("box") is not None:
            try:
                draw_boxes(CampaignSpec.from_config(name, cfg), config["draws"])
            except ValueError as err:
                problems.append(str(err))
    for build in (NMPCSettings.from_config, lambda cfg: DrawBoxes.from_config(cfg["draws"])):
        try:
            build(config)
        except ValueError as err:
            problems.append(str(err))
    return problems


def check_limits(config: Mapping[str, Any]) -> None:
    """Refuse values whose combination the pipeline cannot run, each naming its key.

    Parameters
    ----------
    config : mapping
        A config that passed :func:`towkite.configuration.validate_config`.

    Raises
    ------
    ConfigError
        Listing every problem: a ``t_c`` (``nmpc.t_c``, every campaign's) or a campaign ``duration`` that is not a
        whole number of steps ``sim.t_e``; a p_sat curve (``verification.curve``) of more than
        :data:`~towkite.verify.psat.MAX_CURVE_POINTS` points; a ``report.figure_run`` or a
        ``firmware.agreement.runs`` entry that is not a run index of its campaign; ``firmware.reply_poll_s`` not
        below ``firmware.timeout_s``; ``firmware.equality.uart_runs`` above its ``runs``; a training campaign's
        ``box`` outside ``draws``; what :class:`~towkite.nmpc.settings.NMPCSettings` and
        :class:`~towkite.sim.draws.DrawBoxes` refuse (an option of its own in ``nmpc_solver.fatrop.extra``, a draw
        interval with low > high).
    """
    problems = _timing(config) + _curve(config) + _runs(config) + _firmware(config) + _settings(config)
    if problems:
        lines = "\n".join(f"  - {p}" for p in problems)
        raise ConfigError(f"the config's values do not fit together:\n{lines}")
