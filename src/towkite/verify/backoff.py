"""The backoff η from labelled η-sweep runs (the paper's rule), and reading it back inside a job."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from towkite.verify.checks import TOL as _TOL
from towkite.verify.checks import positive as _positive

#: The rule that writes ``psat.json`` (named in error messages).
PSAT_RULE = "fit_psat"
#: The largest backoff a campaign may fly [m] (the schema's bound on a campaign's ``eta``).
ETA_MAX_M = 100.0


def round_up_to_grid(eta_sat: float, grid: float) -> float:
    """The smallest multiple of ``grid`` strictly above ``eta_sat`` [m] (4.7 → 5.0, 5.0 → 5.5, 0 → 0.5)."""
    grid = _positive("verification.eta_grid_m", grid)
    if not math.isfinite(eta_sat) or eta_sat < 0:
        raise ValueError(f"eta_sat = {eta_sat!r} must be a finite number >= 0 [m]")
    k = math.floor(eta_sat / grid + _TOL)
    return round((k + 1) * grid, 12)


@dataclass(frozen=True)
class Backoff:
    """η_sat and the backoff η of an η-sweep.

    Attributes
    ----------
    eta_sat : float
        Largest η among the violating runs [m]; 0 if no run violated.
    eta : float
        Backoff: smallest grid value strictly above ``eta_sat`` [m].
    n_runs, n_violated, n_satisfied : int
        Run counts.
    no_violation : bool
        True if no run violated (η_sat = 0 by convention).
    messages : tuple of str
        Human-readable notes (no-violation convention, extrapolation warnings).
    """

    eta_sat: float
    eta: float
    n_runs: int
    n_violated: int
    n_satisfied: int
    no_violation: bool
    messages: tuple[str, ...]


def compute_backoff(labels: pd.DataFrame, grid: float) -> Backoff:
    """η_sat (no false positives) and the backoff η from labelled runs.

    Parameters
    ----------
    labels : DataFrame
        Output of :func:`label_runs` (columns ``eta`` [m] and ``gamma``).
    grid : float
        Rounding grid of the backoff [m].

    Returns
    -------
    Backoff

    Raises
    ------
    ValueError
        No runs, or no run satisfied the requirement (the sweep range is too small or the controller
        cannot keep the kite up at any swept η).
    """
    if len(labels) == 0:
        raise ValueError("no labelled runs; the η-sweep campaign is empty")
    eta = labels["eta"].to_numpy(dtype=float)
    sat = labels["gamma"].to_numpy() > 0
    n, n_sat = int(eta.size), int(sat.sum())
    msgs: list[str] = []
    if n_sat == 0:
        raise ValueError(
            f"no run of the η-sweep satisfied h >= h_min ({n} runs, η in [{eta.min():g}, {eta.max():g}] m): "
            "the sweep range is too small or the controller is infeasible; widen the sweep's η range or fix "
            "the controller before fitting p_sat"
        )
    if n_sat == n:
        eta_sat = 0.0
        msgs.append(
            f"no run violated (all {n} satisfied): η_sat = 0 by convention and the backoff is one "
            f"grid step, η = {round_up_to_grid(0.0, grid):g} m"
        )
    else:
        eta_sat = float(eta[~sat].max())
        above = int(np.sum(sat & (eta > eta_sat)))
        if above == 0:
            msgs.append(
                f"the violating run with the largest η ({eta_sat:g} m) is also the largest η swept with a "
                "verdict: no satisfied run lies above η_sat, so the backoff is an extrapolation; widen the sweep"
            )
        else:
            msgs.append(f"{above} satisfied run(s) above η_sat = {eta_sat:g} m, none violated")
    return Backoff(
        eta_sat=eta_sat, eta=round_up_to_grid(eta_sat, grid), n_runs=n, n_violated=n - n_sat,
        n_satisfied=n_sat, no_violation=(n_sat == n), messages=tuple(msgs),
    )


def read_backoff(psat_json_path: str | os.PathLike) -> float:
    """The backoff η [m] to use downstream, read from ``psat.json`` inside a job.

    Parameters
    ----------
    psat_json_path : path
        The ``psat.json`` written by rule ``fit_psat``.

    Returns
    -------
    float
        ``eta`` of the file (the override if one was configured, else the computed backoff), ≥ 0 [m].

    Raises
    ------
    FileNotFoundError
        The file is missing.
    ValueError
        The file is not valid JSON or lacks a finite, non-negative ``eta``.
    """
    path = Path(psat_json_path)
    hint = f"it is written by rule '{PSAT_RULE}' (snakemake {path})"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"backoff file {path} does not exist; {hint}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"backoff file {path} is not valid JSON ({exc}); delete it and rerun; {hint}") from None
    from towkite.integrity import check_json

    data = check_json(data, path, f"delete it and rerun; {hint}")  # its "sha256" (towkite.integrity)
    eta = data.get("eta") if isinstance(data, dict) else None
    if isinstance(eta, bool) or not isinstance(eta, (int, float)) or not math.isfinite(eta) or eta < 0:
        raise ValueError(f"backoff file {path} has no finite 'eta' >= 0 (got {eta!r}); {hint}")
    if eta > ETA_MAX_M:
        raise ValueError(f"backoff file {path}: eta = {eta!r} m is above the largest backoff a campaign may fly "
                         f"({ETA_MAX_M:g} m); {hint}")
    # the file's own record: eta is the computed backoff, or the configured override
    source = data.get("eta_source")
    recorded = {"computed": data.get("eta_computed"), "override": data.get("eta_override")}.get(source)
    if (not isinstance(recorded, (int, float)) or isinstance(recorded, bool) or not math.isfinite(recorded)
            or abs(float(recorded) - eta) > _TOL):
        raise ValueError(f"backoff file {path}: eta = {eta!r} m does not match its own record (eta_source = "
                         f"{source!r}, eta_computed = {data.get('eta_computed')!r}, eta_override = "
                         f"{data.get('eta_override')!r}): the file was edited or damaged; delete it and rerun; {hint}")
    return float(eta)
