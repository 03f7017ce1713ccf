"""An animated GIF of one Table II run: the robust NMPC and the network side by side.

Each column is one controller on the same draws: above, the kite's path in the wind window (θ over φ, the
coordinates of Fig. 2), the whole run in light grey and the flown part in colour up to the kite; below, its height
over time with h_min and h_min + η. Frames step through the run at :data:`FRAME_STEP_S` of flight each, fewer
(every k-th) when the run would give more than :data:`MAX_FRAMES`. matplotlib's Agg backend and the Pillow writer
render it; a GIF carries no timestamp, so the bytes depend only on the data (and the library versions).
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402

__all__ = ["FRAME_STEP_S", "MAX_FRAMES", "FPS", "DPI", "frame_rows", "kite_animation"]

#: Flight time between two frames [s] (a 70 s run: 140 frames, 14 s at :data:`FPS`).
FRAME_STEP_S = 0.5
#: Most frames of one GIF: a longer run is subsampled further (size and render time stay bounded).
MAX_FRAMES = 150
#: Frames per second of the GIF.
FPS = 10
#: Resolution [dots per inch] of the 7.2 × 4.6 inch figure.
DPI = 80

_COLUMNS = {"rnmpc": ("robust NMPC", "tab:blue"), "nn": ("network", "tab:orange")}


def frame_rows(n_rows: int, t_e: float) -> np.ndarray:
    """Row indices drawn as frames: every :data:`FRAME_STEP_S` of a run of ``n_rows`` steps of ``t_e`` [s], at most
    :data:`MAX_FRAMES` of them, always ending at the last row."""
    if n_rows < 1 or not t_e > 0:
        raise ValueError(f"an animation needs at least one row and t_e > 0, got {n_rows} rows and t_e = {t_e!r}")
    stride = max(1, round(FRAME_STEP_S / t_e), math.ceil(n_rows / MAX_FRAMES))
    rows = np.arange(0, n_rows, stride)
    return rows if rows[-1] == n_rows - 1 else np.append(rows, n_rows - 1)


def _t_e(frame: pd.DataFrame) -> float:
    t = frame["t"].to_numpy(dtype=float)
    return float(np.median(np.diff(t))) if t.size > 1 else 1.0


def _freeze_background(fig: plt.Figure, axes: np.ndarray, moving: list) -> None:
    """Draw everything but ``moving`` once and put it behind them as a picture: the layout, axes, ticks, labels,
    legends and grey paths of every frame are then one image, and a frame draws only the moving artists (a full
    draw of the four axes per frame would take most of the render time)."""
    fig.canvas.draw()  # the constrained layout and the axis limits, once
    fig.set_layout_engine("none")
    for ax in axes:
        ax.set_xlim(ax.get_xlim())
        ax.set_ylim(ax.get_ylim())
    for artist in moving:
        artist.set_visible(False)
    fig.canvas.draw()
    background = np.asarray(fig.canvas.buffer_rgba()).copy()
    for ax in axes:
        ax.set_axis_off()
        for child in ax.get_children():
            child.set_visible(False)
    for artist in moving:
        artist.set_visible(True)
    fig.figimage(background, 0, 0, origin="upper", zorder=-1)


def kite_animation(rnmpc: pd.DataFrame, nn: pd.DataFrame, path: str | os.PathLike, *, h_min: float,
                   title: str | None = None) -> Path:
    """Render the GIF of one run of each controller (the same draws).

    Parameters
    ----------
    rnmpc, nn : pandas.DataFrame
        One run each, in time order (:func:`towkite.report.figures.select_run`): ``t`` [s], ``theta``, ``phi``
        [rad], ``height_m`` [m], ``eta`` [m].
    path : path-like
        Output GIF, written atomically.
    h_min : float
        Minimum height [m].
    title : str, optional
        Figure title (the time of the frame is appended).

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    runs = {"rnmpc": rnmpc, "nn": nn}
    for key, df in runs.items():
        if df.empty:
            raise ValueError(f"the {key} run of the animation has no rows; check report.figure_run")
    n = min(len(rnmpc), len(nn))
    rows = frame_rows(n, _t_e(rnmpc))
    fig, axes = plt.subplots(2, 2, figsize=(7.2, 4.6), dpi=DPI, sharex="row", sharey="row", layout="constrained")
    artists = []
    for col, (key, df) in enumerate(runs.items()):
        label, color = _COLUMNS[key]
        phi, theta = np.degrees(df["phi"].to_numpy()[:n]), np.degrees(df["theta"].to_numpy()[:n])
        t, h = df["t"].to_numpy()[:n], df["height_m"].to_numpy()[:n]
        eta = float(df["eta"].iloc[0])
        top, bottom = axes[0, col], axes[1, col]
        top.plot(phi, theta, color="0.85", lw=0.8)
        bottom.plot(t, h, color="0.85", lw=0.8)
        bottom.axhline(h_min, color="k", lw=0.9, label=f"h_min = {h_min:g} m")
        bottom.axhline(h_min + eta, color="tab:red", lw=0.9, ls=":", label=f"h_min + η (η = {eta:g} m)")
        path_line, = top.plot([], [], color=color, lw=1.3)
        kite, = top.plot([], [], "o", color=color, ms=5)
        height_line, = bottom.plot([], [], color=color, lw=1.3)
        top.set_title(label, fontsize=9)
        top.set_xlabel("φ [deg]", fontsize=8)
        bottom.set_xlabel("t [s]", fontsize=8)
        if col == 0:
            top.set_ylabel("θ [deg]", fontsize=8)
            bottom.set_ylabel("height h [m]", fontsize=8)
            bottom.legend(fontsize=6, loc="lower right")
        for ax in (top, bottom):
            ax.tick_params(labelsize=7)
        artists.append((phi, theta, t, h, path_line, kite, height_line))
    heading = fig.suptitle(f"{title + ' — ' if title else ''}t = {0.0:5.1f} s", fontsize=9)
    moving = [a for *_, path_line, kite, height_line in artists for a in (path_line, kite, height_line)]
    _freeze_background(fig, axes.ravel(), [heading, *moving])

    def draw(i: int) -> list:
        k = int(rows[i])
        for phi, theta, t, h, path_line, kite, height_line in artists:
            path_line.set_data(phi[:k + 1], theta[:k + 1])
            kite.set_data([phi[k]], [theta[k]])
            height_line.set_data(t[:k + 1], h[:k + 1])
        t_now = artists[0][2][k]
        heading.set_text(f"{title + ' — ' if title else ''}t = {t_now:5.1f} s")
        return []

    anim = FuncAnimation(fig, draw, frames=len(rows), blit=False, repeat=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        # Pillow picks the format from the suffix: render to a .gif beside the output, then rename it onto it
        with tempfile.TemporaryDirectory(prefix=f".{path.name}.", dir=path.parent) as tmp:
            gif = Path(tmp) / "kite.gif"
            anim.save(gif, writer=PillowWriter(fps=FPS), dpi=DPI)
            os.replace(gif, path)
    finally:
        plt.close(fig)
    return path
