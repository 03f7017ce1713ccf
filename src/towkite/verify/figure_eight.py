"""A lost figure-eight, read from the heading angle ψ: the kite that never turns, and the kite that loops.

Flying its figure-eight, the kite swings its heading ψ back and forth through a wide arc: over the first seconds of a
run ψ spans several radians and returns. Two ways of losing it show in ψ alone:

- **no figure-eight**: ψ spans less than ``min_span_rad`` over ``[0, window_s)``, the kite never turns through the
  figure (the mode in which a network's runs sink at 20–40 s);
- **looping**: ψ winds more than ``max_winding_rad`` away from its start within the window, the kite flies loops
  instead of the figure's alternating turns.

ψ is the plant's state, continuous (never wrapped), so its span and its winding are differences of its values. The
rule is config ``verification.figure_eight`` (config/README.md#verification-figure_eight), fixed before any campaign
was measured against it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

__all__ = ["FigureEightRule", "figure_eight_summary", "psi_excursions"]


@dataclass(frozen=True)
class FigureEightRule:
    """When a run has lost its figure-eight.

    Attributes
    ----------
    window_s : float
        The window ``[0, window_s)`` [s] over which ψ is read.
    min_span_rad : float
        A run whose ψ spans (max − min) less than this [rad] in the window never flew the figure.
    max_winding_rad : float
        A run whose ψ moves more than this [rad] from its first value in the window loops.
    """

    window_s: float
    min_span_rad: float
    max_winding_rad: float

    def __post_init__(self) -> None:
        for name in ("window_s", "min_span_rad", "max_winding_rad"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"verification.figure_eight.{name} = {value!r} must be a finite number >= 0")
        if self.window_s <= 0:
            raise ValueError(f"verification.figure_eight.window_s = {self.window_s!r} must be > 0 [s]")

    @classmethod
    def from_config(cls, section: Mapping[str, Any]) -> FigureEightRule:
        """The rule of config ``verification.figure_eight``."""
        return cls(float(section["window_s"]), float(section["min_span_rad"]), float(section["max_winding_rad"]))

    def lost(self, excursions: pd.DataFrame) -> tuple[pd.Series, pd.Series]:
        """Which runs never flew the figure and which looped, from :func:`psi_excursions`'s rows (booleans by run)."""
        return excursions["span_rad"] < self.min_span_rad, excursions["winding_rad"] > self.max_winding_rad

    def as_config(self) -> dict[str, float]:
        """The rule as config ``verification.figure_eight`` holds it (:meth:`from_config` reads it back)."""
        return {"window_s": self.window_s, "min_span_rad": self.min_span_rad, "max_winding_rad": self.max_winding_rad}


def psi_excursions(df: pd.DataFrame, window_s: float) -> pd.DataFrame:
    """ψ's span and winding per run over ``[0, window_s)``.

    Parameters
    ----------
    df : DataFrame
        Trajectory rows with ``run``, ``t`` [s] and ``psi`` [rad] (unwrapped, as the plant integrates it).
    window_s : float
        The window [s].

    Returns
    -------
    DataFrame
        Indexed by run, sorted: ``span_rad`` (max ψ − min ψ) and ``winding_rad`` (max |ψ(t) − ψ(first row)|) over the
        window's rows.

    Raises
    ------
    ValueError
        A missing column, or a run without a row in the window.
    """
    missing = [c for c in ("run", "t", "psi") if c not in df.columns]
    if missing:
        raise ValueError(f"the figure-eight check needs the columns {missing} of a campaign table")
    rows = df.loc[df["t"] < window_s, ["run", "t", "psi"]].sort_values(["run", "t"], kind="stable")
    empty = sorted(int(r) for r in set(df["run"].unique()) - set(rows["run"].unique()))
    if empty:
        raise ValueError(f"runs {empty[:10]} have no row in the figure-eight window [0, {window_s}) s")
    psi = rows.groupby("run", sort=True)["psi"]
    first = psi.transform("first")
    return pd.DataFrame({"span_rad": psi.max() - psi.min(),
                         "winding_rad": (rows["psi"] - first).abs().groupby(rows["run"], sort=True).max()})


def figure_eight_summary(df: pd.DataFrame, rule: FigureEightRule, listed: int = 20) -> dict[str, Any]:
    """The runs of a campaign that lost their figure-eight under ``rule``.

    Returns
    -------
    dict
        ``lost`` (runs that lost it, either way), ``no_figure`` (span below ``min_span_rad``), ``looping`` (winding
        above ``max_winding_rad``), ``runs``, ``lost_runs`` (the first ``listed`` such run indices),
        ``min_span_rad`` and ``max_winding_rad`` over the campaign's runs [rad].
    """
    exc = psi_excursions(df, rule.window_s)
    no_figure, looping = rule.lost(exc)
    lost = no_figure | looping
    return {"lost": int(lost.sum()), "no_figure": int(no_figure.sum()), "looping": int(looping.sum()),
            "runs": int(len(exc)), "lost_runs": [int(r) for r in exc.index[lost.to_numpy()][:listed]],
            "min_span_rad": float(np.min(exc["span_rad"])), "max_winding_rad": float(np.max(exc["winding_rad"]))}
