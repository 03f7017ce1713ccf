"""Statistical verification of the height backoff η (paper §IV-B, §VI-C; DESIGN §1, §2 stage 6).

From an η-sweep campaign (one run per η drawn from U[0, 10]) this module

1. labels every run with the requirement γ_h = +1 iff h ≥ h_min for all t in [0, window_s), else −1,
   and its robustness min_t (h − h_min) [m] (:func:`label_runs`);
2. estimates p_sat(η) = P(γ_h = +1 | η) with an SVM with Platt-scaled probability output and a
   Gaussian-process classifier (:func:`fit_psat_curves`);
3. computes η_sat, the smallest η such that every run with η > η_sat satisfied (no false positives,
   i.e. the largest η among the violating runs), and the backoff η = the smallest grid value strictly
   above η_sat (:func:`compute_backoff`; with no violating run η_sat = 0 and η = one grid step);
4. writes ``psat.json`` and ``psat.png`` atomically (:func:`fit_psat_from_files`), and reads the chosen
   η back inside downstream jobs (:func:`read_backoff`).

The confidence bound for deployed controllers lives in :mod:`towkite.verify.guarantee`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from towkite.artifacts import write_text_atomic

logger = logging.getLogger(__name__)

#: Float tolerance on times [s] and grid multiples [m].
_TOL = 1e-9

#: Defaults of the ``verification:`` config section (see :func:`verification_settings`).
VERIFICATION_DEFAULTS: dict[str, Any] = {
    "sweep_campaign": "eta_sweep",
    "window_s": 70.0,
    "eta_grid_m": 0.5,
    "eta_override": None,
    "curve": {"eta_min": 0.0, "eta_max": 10.0, "step": 0.05},
    "random_state": 0,
    "guarantee_campaigns": ["guarantee_nn_eta", "test_rnmpc_eta"],
    "confidence": 0.95,
    "runs_needed": [
        {"epsilon": 0.01, "delta": 0.05},
        {"epsilon": 0.005, "delta": 0.05},
        {"epsilon": 0.001, "delta": 0.05},
        {"epsilon": 0.01, "delta": 0.01},
    ],
}

#: The rule that writes ``psat.json`` (named in error messages).
PSAT_RULE = "fit_psat"
PSAT_JSON = "results/verification/psat.json"


# --------------------------------------------------------------------------------------------- config
def _positive(key: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{key} = {value!r} is not a number; set a positive number") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{key} = {value!r} must be a finite number > 0")
    return v


def _probability(key: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{key} = {value!r} is not a number; set a value in (0, 1)") from None
    if not 0.0 < v < 1.0:
        raise ValueError(f"{key} = {value!r} must lie strictly between 0 and 1")
    return v


def verification_settings(config: Mapping[str, Any]) -> dict[str, Any]:
    """The ``verification:`` section of a pipeline config, with defaults filled in and checked.

    Parameters
    ----------
    config : mapping
        The whole pipeline config (``verification`` may be missing: all defaults are used).

    Returns
    -------
    dict
        Keys of :data:`VERIFICATION_DEFAULTS`: ``window_s`` [s] > 0, ``eta_grid_m`` [m] > 0,
        ``eta_override`` (None or a number ≥ 0 [m]), ``curve`` (``eta_min`` < ``eta_max`` [m],
        ``step`` > 0 [m]), ``random_state`` (int ≥ 0), ``confidence`` in (0, 1), ``runs_needed``
        (list of ``{epsilon, delta}`` in (0, 1)), ``sweep_campaign`` (str) and
        ``guarantee_campaigns`` (list of str).

    Raises
    ------
    ValueError
        Naming the offending key, its value and the allowed range.
    """
    raw = dict(config.get("verification") or {})
    unknown = sorted(set(raw) - set(VERIFICATION_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown key(s) in verification: {unknown}; allowed: {sorted(VERIFICATION_DEFAULTS)}")
    s: dict[str, Any] = {k: raw.get(k, v) for k, v in VERIFICATION_DEFAULTS.items()}
    s["curve"] = {**VERIFICATION_DEFAULTS["curve"], **dict(s["curve"] or {})}

    if not isinstance(s["sweep_campaign"], str) or not s["sweep_campaign"]:
        raise ValueError(f"verification.sweep_campaign = {s['sweep_campaign']!r} must be a campaign name")
    s["window_s"] = _positive("verification.window_s", s["window_s"])
    s["eta_grid_m"] = _positive("verification.eta_grid_m", s["eta_grid_m"])
    if s["eta_override"] is not None:
        ov = s["eta_override"]
        if isinstance(ov, bool) or not isinstance(ov, (int, float)) or not math.isfinite(ov) or ov < 0:
            raise ValueError(f"verification.eta_override = {ov!r} must be null or a number >= 0 [m]")
        s["eta_override"] = float(ov)
    c = s["curve"]
    c["step"] = _positive("verification.curve.step", c["step"])
    lo, hi = float(c["eta_min"]), float(c["eta_max"])
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"verification.curve: eta_min = {lo!r} must be < eta_max = {hi!r}")
    c["eta_min"], c["eta_max"] = lo, hi
    rs = s["random_state"]
    if isinstance(rs, bool) or not isinstance(rs, int) or rs < 0:
        raise ValueError(f"verification.random_state = {rs!r} must be an integer >= 0")
    s["confidence"] = _probability("verification.confidence", s["confidence"])
    camps = s["guarantee_campaigns"]
    if not isinstance(camps, (list, tuple)) or not all(isinstance(x, str) and x for x in camps):
        raise ValueError(f"verification.guarantee_campaigns = {camps!r} must be a list of campaign names")
    if len(set(camps)) != len(camps):
        raise ValueError(f"verification.guarantee_campaigns = {camps!r} lists a campaign twice")
    s["guarantee_campaigns"] = list(camps)
    pairs = []
    for i, p in enumerate(s["runs_needed"] or []):
        if not isinstance(p, Mapping) or set(p) != {"epsilon", "delta"}:
            raise ValueError(f"verification.runs_needed[{i}] = {p!r} must be a mapping {{epsilon, delta}}")
        pairs.append({
            "epsilon": _probability(f"verification.runs_needed[{i}].epsilon", p["epsilon"]),
            "delta": _probability(f"verification.runs_needed[{i}].delta", p["delta"]),
        })
    s["runs_needed"] = pairs
    return s


# --------------------------------------------------------------------------------------------- labels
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
    h_min: float = 100.0,
    window_s: float | None = 30.0,
    t_e: float | None = None,
    n_steps: int | None = None,
    campaign: str | None = None,
) -> pd.DataFrame:
    """Label each run with the height requirement γ_h (paper eq. (16)) over a time window.

    Parameters
    ----------
    df : DataFrame
        Trajectory rows (DESIGN §3) with at least ``run``, ``t`` [s], ``height_m`` [m] and ``eta`` [m]
        (η constant within a run).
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
        raise ValueError(f"campaign table lacks column(s) {missing}; need {list(_LABEL_COLUMNS)} (DESIGN §3)")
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
            raise ValueError(f"{where}run {run}: column 'eta' is not one finite value per run (got {np.unique(eta)[:5]})")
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
                f"{where}run {run}: {ks.size} rows for {need} steps of {t_e} s in the window (missing or duplicate times)"
            )
        h = g["height_m"].to_numpy(dtype=float)[sel]
        if not np.all(np.isfinite(h)):
            raise ValueError(f"{where}run {run}: non-finite height_m in the window; cannot label the run")
        rob = float(np.min(h - h_min))
        rows.append({"run": run, "eta": float(eta[0]), "gamma": 1 if rob >= 0.0 else -1,
                     "robustness": rob, "n_rows": int(need)})
    return pd.DataFrame(rows, columns=["run", "eta", "gamma", "robustness", "n_rows"])


# -------------------------------------------------------------------------------------------- backoff
def round_up_to_grid(eta_sat: float, grid: float = 0.5) -> float:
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
        True if no run violated (η_sat = 0 by convention, DESIGN §1).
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


def compute_backoff(labels: pd.DataFrame, grid: float = 0.5) -> Backoff:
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
            f"no run violated (all {n} satisfied): η_sat = 0 by convention (DESIGN §1) and the backoff is one "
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


# ------------------------------------------------------------------------------------------ p_sat fit
def eta_curve_grid(eta_min: float = 0.0, eta_max: float = 10.0, step: float = 0.05) -> np.ndarray:
    """Evaluation grid of p_sat [m], from ``eta_min`` to ``eta_max`` inclusive in steps of ``step``."""
    step = _positive("verification.curve.step", step)
    n = math.floor((eta_max - eta_min) / step + _TOL)
    return np.round(eta_min + step * np.arange(n + 1), 10)


def _curve_record(grid: np.ndarray, p: np.ndarray | None, reason: str | None, model: str,
                  notes: Sequence[str] = ()) -> dict[str, Any]:
    if p is None:
        return {"model": model, "eta": None, "p_sat": None, "reason": reason, "monotone": None,
                "max_decrease": None, "notes": list(notes)}
    p = np.clip(np.asarray(p, dtype=float), 0.0, 1.0)
    drops = -np.diff(p)
    max_dec = float(max(0.0, drops.max())) if drops.size else 0.0
    return {"model": model, "eta": [float(x) for x in grid], "p_sat": [float(x) for x in p], "reason": None,
            "monotone": bool(max_dec <= 1e-6), "max_decrease": max_dec, "notes": list(notes)}


def _fit_one(kind: str, x: np.ndarray, y: np.ndarray, grid: np.ndarray, random_state: int) -> dict[str, Any]:
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.gaussian_process import GaussianProcessClassifier
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel
    from sklearn.model_selection import StratifiedKFold
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC
    from threadpoolctl import threadpool_limits

    notes: list[str] = []
    if kind == "svm":
        # RBF kernel on standardized η (length scale ~ one std of the swept η): smooth, not forced monotone.
        # Platt scaling: a sigmoid fitted to out-of-fold SVM decision values (seeded stratified k-fold),
        # then the SVM refitted on all runs. This is what SVC(probability=True) did (deprecated in
        # scikit-learn 1.9; its replacement is exactly this CalibratedClassifierCV with ensemble=False).
        n_min = int(min(np.sum(y == c) for c in np.unique(y)))
        folds = min(5, n_min)
        if folds < 2:
            raise ValueError(f"only {n_min} run of the minority class; Platt scaling needs >= 2 for its CV")
        if folds < 5:
            notes.append(f"only {n_min} run(s) of the minority class: Platt scaling used {folds}-fold CV "
                         "and is unreliable")
        cv = StratifiedKFold(n_splits=folds, shuffle=True, random_state=random_state)
        clf = CalibratedClassifierCV(SVC(kernel="rbf", C=1.0, gamma="scale"), method="sigmoid", cv=cv,
                                     ensemble=False)
        model = (f"SVC(rbf, C=1, gamma='scale') on standardized eta + Platt sigmoid from {folds}-fold "
                 f"out-of-fold decision values (seed {random_state})")
    else:
        # Length-scale lower bound 0.3 std (~0.9 m for U[0, 10]) keeps the latent function from
        # chasing single runs; the optimizer (one seeded restart) picks the rest.
        kernel = ConstantKernel(1.0, (1e-2, 1e3)) * RBF(length_scale=1.0, length_scale_bounds=(0.3, 30.0))
        clf = GaussianProcessClassifier(kernel=kernel, n_restarts_optimizer=1, random_state=random_state)
        model = f"GaussianProcessClassifier(C*RBF, Laplace) on standardized eta (seed {random_state})"
    pipe = make_pipeline(StandardScaler(), clf)
    # Tiny dense problems: BLAS threads only oversubscribe the cores the simulator jobs are using
    # (measured: a 150-run GP fit took 9 s with default threads on a loaded 2-core box, 0.15 s with one).
    with threadpool_limits(limits=1), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pipe.fit(x.reshape(-1, 1), y)
        proba = pipe.predict_proba(grid.reshape(-1, 1))
    notes += sorted({f"{w.category.__name__}: {str(w.message).splitlines()[0]}" for w in caught})
    if kind == "gp":
        notes.append(f"fitted kernel: {pipe[-1].kernel_}")
    col = list(pipe.classes_).index(1)
    return _curve_record(grid, proba[:, col], None, model, notes)


def fit_psat_curves(
    eta: np.ndarray, gamma: np.ndarray, grid: np.ndarray, random_state: int = 0
) -> dict[str, dict[str, Any]]:
    """p_sat(η) = P(γ_h = +1 | η) by an SVM (Platt) and a GP classifier, evaluated on ``grid``.

    Parameters
    ----------
    eta : ndarray, shape (n,)
        Backoff of each run [m].
    gamma : ndarray, shape (n,)
        Label of each run, +1 or −1.
    grid : ndarray, shape (m,)
        η values to evaluate at [m].
    random_state : int
        Seed of the SVM's Platt-scaling CV folds and of the GP optimizer restart.

    Returns
    -------
    dict
        ``{"svm": rec, "gp": rec}``; each ``rec`` has ``eta`` (the grid) and ``p_sat`` (in [0, 1]) or
        both None with a ``reason`` when the model cannot be fitted (one class only, a failed fit),
        plus ``monotone``, ``max_decrease`` (largest drop of p_sat between neighbouring grid points; the
        curves are not forced monotone, this reports how far they are from it) and fit ``notes``.
    """
    eta = np.asarray(eta, dtype=float)
    gamma = np.asarray(gamma).astype(int)
    if eta.shape != gamma.shape or eta.ndim != 1:
        raise ValueError(f"eta and gamma must be 1-D of equal length (got {eta.shape}, {gamma.shape})")
    if not set(np.unique(gamma)) <= {-1, 1}:
        raise ValueError(f"gamma must be +1/-1 (got {np.unique(gamma)})")
    grid = np.asarray(grid, dtype=float)
    out: dict[str, dict[str, Any]] = {}
    classes = np.unique(gamma)
    for kind in ("svm", "gp"):
        if classes.size < 2:
            which = "satisfied" if classes[0] == 1 else "violated"
            out[kind] = _curve_record(grid, None, f"only one class: every run {which}; a classifier "
                                      "needs both satisfied and violated runs", kind)
            continue
        if np.ptp(eta) <= 0:
            out[kind] = _curve_record(grid, None, "all runs share one η; cannot fit p_sat(η)", kind)
            continue
        try:
            rec = _fit_one(kind, eta, gamma, grid, random_state)
        except Exception as exc:  # noqa: BLE001 - recorded, the backoff itself does not need the curve
            logger.warning("p_sat fit %s failed: %s", kind, exc)
            rec = _curve_record(grid, None, f"fit failed: {type(exc).__name__}: {exc}", kind)
        out[kind] = rec
    return out


# ----------------------------------------------------------------------------------------- artifacts
def _json_text(obj: Any) -> str:
    """Strict JSON (``allow_nan=False``: NaN or inf is a bug, not an artifact)."""
    return json.dumps(obj, indent=2, allow_nan=False) + "\n"


def build_psat_report(
    labels: pd.DataFrame,
    settings: Mapping[str, Any],
    h_min: float = 100.0,
    campaign: str | None = None,
) -> dict[str, Any]:
    """Everything ``psat.json`` holds, from labelled runs and :func:`verification_settings` output.

    Returns
    -------
    dict
        ``eta_sat``, ``eta`` (the η used downstream: ``eta_override`` if set, else ``eta_computed``),
        ``eta_computed``, ``eta_override``, ``eta_source``, ``no_violation``, ``messages``, ``n_runs``,
        ``n_violated``, ``n_satisfied``, ``window_s``, ``h_min_m``, ``eta_grid_m``, ``campaign``,
        ``sweep_eta_range``, ``svm``, ``gp`` (see :func:`fit_psat_curves`) and ``labels``
        (records ``run, eta, gamma, robustness``).
    """
    b = compute_backoff(labels, settings["eta_grid_m"])
    c = settings["curve"]
    grid = eta_curve_grid(c["eta_min"], c["eta_max"], c["step"])
    curves = fit_psat_curves(labels["eta"].to_numpy(), labels["gamma"].to_numpy(), grid,
                             settings["random_state"])
    msgs = list(b.messages)
    override = settings.get("eta_override")
    if override is not None:
        eta_used, source = float(override), "override"
        msgs.append(f"η pinned by verification.eta_override = {override:g} m (computed: {b.eta:g} m)")
        if override <= b.eta_sat and not b.no_violation:
            msgs.append(f"warning: the override {override:g} m is not above η_sat = {b.eta_sat:g} m")
    else:
        eta_used, source = b.eta, "computed"
    lo, hi = float(labels["eta"].min()), float(labels["eta"].max())
    if eta_used > hi:
        msgs.append(f"warning: η = {eta_used:g} m lies above the largest swept η ({hi:g} m)")
    for kind in ("svm", "gp"):
        if curves[kind]["p_sat"] is None:
            msgs.append(f"{kind} curve not fitted: {curves[kind]['reason']}")
    d = asdict(b)
    return {
        "campaign": campaign,
        "eta_sat": b.eta_sat,
        "eta": eta_used,
        "eta_computed": b.eta,
        "eta_override": override,
        "eta_source": source,
        "no_violation": b.no_violation,
        "messages": msgs,
        "n_runs": d["n_runs"],
        "n_violated": d["n_violated"],
        "n_satisfied": d["n_satisfied"],
        "window_s": float(settings["window_s"]),
        "h_min_m": float(h_min),
        "eta_grid_m": float(settings["eta_grid_m"]),
        "sweep_eta_range": [lo, hi],
        "svm": curves["svm"],
        "gp": curves["gp"],
        "labels": [
            {"run": int(r.run) if isinstance(r.run, (int, np.integer)) else str(r.run), "eta": float(r.eta),
             "gamma": int(r.gamma), "robustness": float(r.robustness)}
            for r in labels.itertuples(index=False)
        ],
    }


def plot_psat(report: Mapping[str, Any], path: str | os.PathLike) -> None:
    """Both p_sat curves over the labelled runs, η_sat and η marked; robustness below.

    The one rendering of the η-sweep: ``psat.png``, which rule ``figures`` copies to
    ``results/figures/eta_sweep.png`` for the report. Written atomically by :func:`towkite.plotting.save_png`
    (no PNG metadata, so the bytes depend only on ``report``).
    """
    from towkite.plotting import plt, save_png

    lab = pd.DataFrame(report["labels"])
    fig, (ax, axr) = plt.subplots(2, 1, figsize=(6.4, 5.6), sharex=True, layout="constrained",
                                  height_ratios=[3, 2])
    sat = lab["gamma"] > 0
    ax.scatter(lab.loc[sat, "eta"], np.ones(int(sat.sum())), marker="|", s=120, color="tab:green",
               label=r"runs, $\gamma_h=+1$")
    ax.scatter(lab.loc[~sat, "eta"], np.zeros(int((~sat).sum())), marker="|", s=120, color="tab:red",
               label=r"runs, $\gamma_h=-1$")
    for kind, style, name in (("svm", "-", "SVM (Platt)"), ("gp", "--", "GP classifier")):
        rec = report[kind]
        if rec["p_sat"] is not None:
            ax.plot(rec["eta"], rec["p_sat"], style, lw=1.8, label=name)
    for axis, lbl in ((ax, True), (axr, False)):
        axis.axvline(report["eta_sat"], color="k", ls=":", lw=1.2,
                     label=rf"$\eta_\mathrm{{sat}}$ = {report['eta_sat']:.2f} m" if lbl else None)
        axis.axvline(report["eta"], color="tab:purple", ls="-.", lw=1.2,
                     label=rf"$\eta$ = {report['eta']:.2f} m ({report['eta_source']})" if lbl else None)
    ax.set_ylim(-0.08, 1.08)
    ax.set_ylabel(r"$p_\mathrm{sat}(\eta)$")
    title = f"{report['n_runs']} runs, {report['n_violated']} violated, window {report['window_s']:g} s"
    if report["no_violation"]:
        title += " (no violation: η_sat = 0 by convention)"
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="center right")
    axr.scatter(lab["eta"], lab["robustness"], s=12, c=np.where(sat, "tab:green", "tab:red"))
    axr.axhline(0.0, color="0.4", lw=0.8)
    axr.set_xlabel(r"backoff $\eta$ [m]")
    axr.set_ylabel(r"$\min_t\,(h - h_\mathrm{min})$ [m]")
    save_png(fig, path)


def read_campaign(path: str | os.PathLike, columns: Sequence[str]) -> pd.DataFrame:
    """Read the listed columns of a campaign Parquet that exist (missing optional ones are skipped)."""
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"campaign table {path} does not exist; build it with snakemake {path}")
    names = set(pq.read_schema(path).names)
    return pd.read_parquet(path, columns=[c for c in columns if c in names])


def fit_psat_from_files(
    campaign_path: str | os.PathLike,
    json_path: str | os.PathLike,
    png_path: str | os.PathLike,
    settings: Mapping[str, Any],
    h_min: float = 100.0,
    t_e: float | None = None,
    n_steps: int | None = None,
) -> dict[str, Any]:
    """Stage 6: label the η-sweep, fit p_sat, choose η, write ``psat.json`` and ``psat.png``.

    Parameters
    ----------
    campaign_path : path
        Merged η-sweep table (``results/campaigns/<sweep>.parquet``).
    json_path, png_path : path
        Outputs.
    settings : mapping
        Output of :func:`verification_settings` (``window_s``, ``eta_grid_m``, ``eta_override``,
        ``curve``, ``random_state`` are used).
    h_min : float
        Minimal height [m].
    t_e : float, optional
        Row step [s] (inferred if None).
    n_steps : int, optional
        Steps per run of the sweep campaign (its configured ``duration / t_e``); a truncated run is an
        error naming the campaign and the run (see :func:`label_runs`).

    Returns
    -------
    dict
        The report written to ``json_path``.
    """
    df = read_campaign(campaign_path, ["campaign", "run", "t", "height_m", "eta"])
    campaign = str(df["campaign"].iloc[0]) if "campaign" in df.columns and len(df) else Path(campaign_path).stem
    labels = label_runs(df, h_min=h_min, window_s=settings["window_s"], t_e=t_e, n_steps=n_steps, campaign=campaign)
    report = build_psat_report(labels, settings, h_min=h_min, campaign=campaign)
    for m in report["messages"]:
        logger.info("%s", m)
    logger.info("eta_sat = %g m, eta = %g m (%s), %d runs, %d violated", report["eta_sat"], report["eta"],
                report["eta_source"], report["n_runs"], report["n_violated"])
    plot_psat(report, png_path)
    write_text_atomic(_json_text(report), json_path)
    return report


def read_backoff(psat_json_path: str | os.PathLike = PSAT_JSON) -> float:
    """The backoff η [m] to use downstream, read from ``psat.json`` inside a job.

    Parameters
    ----------
    psat_json_path : path
        ``results/verification/psat.json``, written by rule ``fit_psat``.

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
    hint = f"it is written by rule '{PSAT_RULE}' (snakemake {PSAT_JSON})"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"backoff file {path} does not exist; {hint}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"backoff file {path} is not valid JSON ({exc}); delete it and rerun; {hint}") from None
    eta = data.get("eta") if isinstance(data, dict) else None
    if isinstance(eta, bool) or not isinstance(eta, (int, float)) or not math.isfinite(eta) or eta < 0:
        raise ValueError(f"backoff file {path} has no finite 'eta' >= 0 (got {eta!r}); {hint}")
    return float(eta)
