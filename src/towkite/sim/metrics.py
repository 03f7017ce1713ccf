"""Closed-loop metrics of a campaign table: Table II's thrust and height-violation figures."""

from __future__ import annotations

import numpy as np
import pandas as pd


def campaign_metrics(frame: pd.DataFrame, h_min: float) -> dict[str, float | int]:
    """Table II metrics of one campaign.

    Parameters
    ----------
    frame : pandas.DataFrame
        All rows of all runs (columns ``run``, ``thrust_kN`` [kN], ``height_m`` [m]).
    h_min : float
        Minimum height [m].

    Returns
    -------
    dict
        ``thrust_avg_kN`` [kN], ``violation_avg_m`` [m], ``violation_max_m`` [m], ``runs``.
    """
    missing = [c for c in ("run", "thrust_kN", "height_m") if c not in frame.columns]
    if missing:
        raise ValueError(f"campaign table lacks columns {missing}; see the data contract in docs/design.md")
    if len(frame) == 0:
        raise ValueError("campaign table has no rows")
    thrust = frame["thrust_kN"].to_numpy(dtype=np.float64)
    height = frame["height_m"].to_numpy(dtype=np.float64)
    if not (np.isfinite(thrust).all() and np.isfinite(height).all()):
        raise ValueError("non-finite thrust_kN or height_m in the campaign table")
    violation = np.maximum(0.0, h_min - height)
    return {
        "thrust_avg_kN": float(thrust.mean()),
        "violation_avg_m": float(violation.mean()),
        "violation_max_m": float(violation.max()),
        "runs": int(frame["run"].nunique()),
    }
