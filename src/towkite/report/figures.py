"""Figures of the report, redrawn from the campaign tables, and the copies that put every figure in one folder.

Every figure uses matplotlib's Agg backend and ``layout="constrained"``, and is saved as a PNG whose
bytes depend only on the data (no ``Software``/date metadata), so the report is reproducible byte for byte.

* :func:`fig_trajectory` — the paper's Fig. 2: the kite's path with the backoff η, RNMPC and network, one run;
* :func:`fig_timeseries` — the paper's Fig. 3: thrust, input and wind over time for one parameter setting.

The η-sweep figure has one rendering, :func:`towkite.verify.psat.plot_psat` (``psat.png``, saved with
:func:`save_png`); :func:`make_figures` copies it, and every network's ``loss.png``, beside the two above.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from towkite.artifacts import read_parquet_checked, replace_atomic  # noqa: E402
from towkite.plotting import save_png  # noqa: E402

#: Columns the trajectory figures read from a campaign table (the campaign table of docs/design.md).
TRAJECTORY_COLUMNS = ["run", "t", "theta", "phi", "u", "v0", "thrust_kN", "height_m", "eta", "controller"]

_STYLE = {
    "rnmpc": {"color": "tab:blue", "lw": 1.4, "label": "robust NMPC"},
    "nn": {"color": "tab:orange", "lw": 1.1, "ls": "--", "label": "network"},
}


def select_run(frame: pd.DataFrame, run: int, name: str) -> pd.DataFrame:
    """Rows of run ``run`` of a campaign table, ordered by time; ``ValueError`` naming the campaign if absent."""
    missing = [c for c in TRAJECTORY_COLUMNS if c not in frame.columns]
    if missing:
        raise ValueError(f"campaign {name!r}: table lacks columns {missing} (docs/design.md)")
    sel = frame[frame["run"] == run].sort_values("t")
    if sel.empty:
        runs = sorted(frame["run"].unique().tolist())
        raise ValueError(f"campaign {name!r} has no run {run} (runs: {runs[:10]}{'…' if len(runs) > 10 else ''})")
    return sel


def _eta_of(*frames: pd.DataFrame) -> float:
    return float(frames[0]["eta"].iloc[0])


def fig_trajectory(rnmpc: pd.DataFrame, nn: pd.DataFrame, path: str | os.PathLike, *, h_min: float,
                   title: str | None = None) -> Path:
    """The paper's Fig. 2: (a) θ over φ, (b) height over φ with h_min and h_min + η, RNMPC and network.

    Parameters
    ----------
    rnmpc, nn : pandas.DataFrame
        One run each (:func:`select_run`), columns :data:`TRAJECTORY_COLUMNS`; angles in rad, height in m.
    path : path-like
        Output PNG.
    h_min : float
        Minimum height [m].
    """
    eta = _eta_of(rnmpc, nn)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(8.0, 3.4), layout="constrained")
    for key, df in (("rnmpc", rnmpc), ("nn", nn)):
        st = _STYLE[key]
        ax1.plot(np.degrees(df["phi"]), np.degrees(df["theta"]), color=st["color"], lw=st["lw"],
                 ls=st.get("ls", "-"), label=st["label"])
        ax2.plot(np.degrees(df["phi"]), df["height_m"], color=st["color"], lw=st["lw"], ls=st.get("ls", "-"),
                 label=st["label"])
    ax1.set_xlabel("φ [deg]")
    ax1.set_ylabel("θ [deg]")
    ax1.set_title("(a) path in the wind window")
    ax2.axhline(h_min, color="k", lw=1.0, label=f"h_min = {h_min:g} m")
    ax2.axhline(h_min + eta, color="tab:red", lw=1.0, ls=":", label=f"h_min + η (η = {eta:g} m)")
    ax2.set_xlabel("φ [deg]")
    ax2.set_ylabel("height h [m]")
    ax2.set_title("(b) height")
    ax2.legend(fontsize=7, loc="best")
    ax1.legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title, fontsize=9)
    return save_png(fig, path)


def fig_timeseries(rnmpc: pd.DataFrame, nn: pd.DataFrame, path: str | os.PathLike, *,
                   title: str | None = None) -> Path:
    """The paper's Fig. 3: thrust T_F [kN], input ũ and wind speed v0 [m/s] over time, RNMPC and network."""
    fig, axes = plt.subplots(3, 1, figsize=(8.0, 5.6), sharex=True, layout="constrained")
    for key, df in (("rnmpc", rnmpc), ("nn", nn)):
        st = _STYLE[key]
        kw = {"color": st["color"], "lw": st["lw"], "ls": st.get("ls", "-"), "label": st["label"]}
        axes[0].plot(df["t"], df["thrust_kN"], **kw)
        axes[1].step(df["t"], df["u"], where="post", **kw)
        axes[2].plot(df["t"], df["v0"], **kw)
    axes[0].set_ylabel("T_F [kN]")
    axes[1].set_ylabel("ũ [-]")
    axes[2].set_ylabel("v0 [m/s]")
    axes[2].set_xlabel("t [s]")
    axes[0].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title, fontsize=9)
    return save_png(fig, path)


def make_figures(inputs: Mapping[str, str], outputs: Mapping[str, str], copies: Mapping[str, str],
                 campaigns: Mapping[str, str], run: int, h_min: float) -> None:
    """Rule ``figures``: Fig. 2 and Fig. 3 from one run of two campaigns, and copies of finished PNGs.

    Parameters
    ----------
    inputs, outputs : mapping
        Named paths. When ``outputs`` has ``fig_trajectory`` and ``fig_timeseries``, ``inputs`` has the
        campaign tables ``camp_rnmpc`` and ``camp_nn``.
    copies : mapping
        Output name → input name of a figure copied byte for byte (the η-sweep's psat.png, each loss.png).
    campaigns : mapping
        ``rnmpc`` and ``nn``: the names of the two campaigns (for error messages).
    run : int
        The run drawn.
    h_min : float
        Minimum height [m].
    """
    if "fig_trajectory" in outputs or "fig_timeseries" in outputs:
        rn = select_run(read_parquet_checked(inputs["camp_rnmpc"], columns=TRAJECTORY_COLUMNS), run, campaigns["rnmpc"])
        nn = select_run(read_parquet_checked(inputs["camp_nn"], columns=TRAJECTORY_COLUMNS), run, campaigns["nn"])
        fig_trajectory(rn, nn, outputs["fig_trajectory"], h_min=h_min)
        fig_timeseries(rn, nn, outputs["fig_timeseries"])
    for out_name, in_name in copies.items():
        src = inputs[in_name]
        replace_atomic(outputs[out_name], lambda tmp, src=src: shutil.copyfile(src, tmp))
