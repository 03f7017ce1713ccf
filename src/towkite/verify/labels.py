"""Labels of closed-loop runs: γ_h = +1 iff h ≥ h_min throughout a window, and the run's robustness."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from towkite.verify.checks import TOL as _TOL
from towkite.verify.checks import positive as _positive

_LABEL_COLUMNS = ("run", "t", "height_m", "eta")


def infer_step(df: pd.DataFrame) -> float:
    """Plant step t_e [s] from the time column: the median positive step within runs."""
    d = df.sort_values(["run", "t"]).groupby("run")["t"].diff().to_numpy()
    d = d[np.isfinite(d) & (d > 0)]
    if d.size == 0:
        raise ValueError("cannot infer the step t_e from column 't' (every run has one row); pass t_e")
    return float(np.median(d))


def label_runs(
    df: pd.DataFrame,
    h_min: float,
    window_s: float | None,
    t_e: float | None = None,
    n_steps: int | None = None,
    campaign: str | None = None,
) -> pd.DataFrame:
    """Label each run with the height requirement γ_h (paper eq. (16)) over a time window.

    Parameters
    ----------
    df : DataFrame
        Trajectory rows (the data contract in docs/design.md) with at least ``run``, ``t`` [s],
        ``height_m`` [m] and ``eta`` [m] (η constant within a run).
    h_min : float
        Minimal height [m].
    window_s : float or None
        The requirement holds on t ∈ [0, window_s) [s]; ``None`` means over the whole run.
    t_e : float, optional
        Row step [s]; inferred from ``t`` if not given. Times are compared as integer steps
        ``round(t / t_e)``, never by float remainder.
    n_steps : int, optional
        Steps every run must have: the campaign's ``duration / t_e`` from the config. When given, a run
        with fewer (a truncated run) or more steps is an error naming the campaign and the run. Required
        when ``window_s`` is None: a run's length must never be inferred from its own rows, or a
        truncated run would count as a whole one.
    campaign : str, optional
        Campaign name, for error messages.

    Returns
    -------
    DataFrame
        One row per run, sorted by run: ``run``, ``eta`` [m], ``gamma`` (+1 satisfied / −1 violated),
        ``robustness`` = min over the window of (height_m − h_min) [m] (≥ 0 iff satisfied),
        ``n_rows`` (rows in the window).

    Raises
    ------
    ValueError
        Missing columns, an empty table, a non-constant η in a run, non-finite heights, a run that does
        not start at t = 0 or has missing/duplicate steps, or ``window_s`` longer than a run (the message
        names ``verification.window_s``), a run whose length is not ``n_steps``, or ``window_s=None``
        without ``n_steps``.
    """
    missing = [c for c in _LABEL_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"campaign table lacks column(s) {missing}; need {list(_LABEL_COLUMNS)} "
                         "(the data contract in docs/design.md)")
    if len(df) == 0:
        raise ValueError("campaign table has no rows; nothing to label")
    if window_s is not None:
        window_s = _positive("verification.window_s", window_s)
    t_e = infer_step(df) if t_e is None else _positive("t_e", t_e)
    where = f"campaign {campaign!r}, " if campaign else ""
    if n_steps is not None:
        if isinstance(n_steps, bool) or int(n_steps) != n_steps or int(n_steps) < 1:
            raise ValueError(f"{where}n_steps = {n_steps!r} must be a positive integer (duration / t_e)")
        n_steps = int(n_steps)
    elif window_s is None:
        raise ValueError(f"{where}labelling whole runs (window_s=None) needs n_steps, the configured duration / t_e "
                         "of the campaign; it is never inferred from the rows, so a truncated run cannot pass as whole")

    d = df.loc[:, list(_LABEL_COLUMNS)].copy()
    d["k"] = np.rint(d["t"].to_numpy(dtype=float) / t_e).astype(np.int64)
    if window_s is not None:
        k_end = math.ceil(window_s / t_e - _TOL)  # steps k = 0 .. k_end-1 have t < window_s
    rows = []
    for run, g in d.groupby("run", sort=True):
        eta = g["eta"].to_numpy(dtype=float)
        if not np.all(np.isfinite(eta)) or np.ptp(eta) > _TOL:
            raise ValueError(f"{where}run {run}: column 'eta' is not one finite value per run "
                             f"(got {np.unique(eta)[:5]})")
        k = g["k"].to_numpy()
        if k.min() != 0:
            raise ValueError(f"{where}run {run} starts at t = {g['t'].min()} s, not at t = 0")
        if n_steps is not None:
            if k.size != n_steps or k.max() != n_steps - 1 or np.unique(k).size != n_steps:
                raise ValueError(
                    f"{where}run {run}: {k.size} rows up to t = {g['t'].max():g} s, but the config's duration gives "
                    f"{n_steps} steps of {t_e:g} s (t in [0, {n_steps * t_e:g}) s): the run is truncated or has "
                    "missing/duplicate/extra steps; rebuild the campaign"
                )
            run_steps = n_steps
        else:
            run_steps = int(k.max()) + 1  # windowed labels only: the window is checked against the rows
        if window_s is None:
            sel = np.ones(k.size, dtype=bool)
            need = run_steps
        else:
            if k_end > run_steps:
                raise ValueError(
                    f"verification.window_s = {window_s} s is longer than {where}run {run}, which covers "
                    f"t in [0, {run_steps * t_e:g}) s; lower verification.window_s or lengthen the sweep campaign"
                )
            sel = k < k_end
            need = k_end
        ks = k[sel]
        if ks.size != need or np.unique(ks).size != need:
            raise ValueError(
                f"{where}run {run}: {ks.size} rows for {need} steps of {t_e} s in the window "
                "(missing or duplicate times)"
            )
        h = g["height_m"].to_numpy(dtype=float)[sel]
        if not np.all(np.isfinite(h)):
            raise ValueError(f"{where}run {run}: non-finite height_m in the window; cannot label the run")
        rob = float(np.min(h - h_min))
        rows.append({"run": run, "eta": float(eta[0]), "gamma": 1 if rob >= 0.0 else -1,
                     "robustness": rob, "n_rows": int(need)})
    return pd.DataFrame(rows, columns=["run", "eta", "gamma", "robustness", "n_rows"])


def read_campaign(path: str | os.PathLike, columns: Sequence[str]) -> pd.DataFrame:
    """Read the listed columns of a campaign Parquet that exist (missing optional ones are skipped), its checksums
    verified (:func:`towkite.artifacts.read_parquet_checked`)."""
    import pyarrow.parquet as pq

    from towkite.artifacts import read_parquet_checked

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"campaign table {path} does not exist; build it with snakemake {path}")
    names = set(pq.read_schema(path).names)
    return read_parquet_checked(path, "merge", [c for c in columns if c in names])
