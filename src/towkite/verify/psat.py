"""p_sat(η) from an η-sweep (paper §IV-B, §VI-C) and the ``psat.json``/``psat.png`` artifacts.

From an η-sweep campaign (one run per η drawn from U[lo, hi]) :func:`fit_psat_from_files` labels every run
(:mod:`towkite.verify.labels`), estimates p_sat(η) = P(γ_h = +1 | η) with an SVM with Platt-scaled probability
output and a Gaussian-process classifier (:func:`fit_psat_curves`), takes the backoff from the paper's rule
(:mod:`towkite.verify.backoff`), and writes ``psat.json`` and ``psat.png`` atomically. The confidence bounds for
deployed controllers live in :mod:`towkite.verify.guarantee`.
"""

from __future__ import annotations

import logging
import math
import os
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from towkite.artifacts import write_text_atomic
from towkite.integrity import sealed_json_text
from towkite.verify.backoff import compute_backoff
from towkite.verify.certified import certified_backoff, run_dips, tail_dependence
from towkite.verify.checks import TOL as _TOL
from towkite.verify.checks import positive as _positive
from towkite.verify.labels import label_runs, read_campaign

logger = logging.getLogger(__name__)


#: Most points of the p_sat curve (``verification.curve``): a finer grid only costs memory and fit time.
MAX_CURVE_POINTS = 1_000_000
#: Largest ``verification.random_state`` (the schema's bound): scikit-learn's seeds are 32-bit.
RANDOM_STATE_MAX = 2**32 - 1


def curve_points(eta_min: float, eta_max: float, step: float) -> int:
    """How many points :func:`eta_curve_grid` has for these settings (before refusing more than the maximum)."""
    step = _positive("verification.curve.step", step)
    return math.floor((eta_max - eta_min) / step + _TOL) + 1


def eta_curve_grid(eta_min: float, eta_max: float, step: float) -> np.ndarray:
    """Evaluation grid of p_sat [m], from ``eta_min`` to ``eta_max`` inclusive in steps of ``step``.

    Raises
    ------
    ValueError
        More than :data:`MAX_CURVE_POINTS` points, naming ``verification.curve.step``.
    """
    n = curve_points(eta_min, eta_max, step)
    if n > MAX_CURVE_POINTS:
        raise ValueError(curve_too_long(eta_min, eta_max, step, n))
    return np.round(eta_min + step * np.arange(n), 10)


def curve_too_long(eta_min: float, eta_max: float, step: float, points: int) -> str:
    """The message refusing a curve of ``points`` > :data:`MAX_CURVE_POINTS` points."""
    finest = (eta_max - eta_min) / (MAX_CURVE_POINTS - 1)
    quantum = 10.0 ** (math.floor(math.log10(finest)) - 2)  # rounded up to three digits: the suggestion fits
    finest = math.ceil(finest / quantum) * quantum
    return (f"verification.curve.step = {step!r} gives {points} points from eta_min = {eta_min!r} to eta_max = "
            f"{eta_max!r} m, more than {MAX_CURVE_POINTS}; set verification.curve.step >= {finest:.3g} m")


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
    # (config/README.md#verification-random_state).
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
    eta: np.ndarray, gamma: np.ndarray, grid: np.ndarray, random_state: int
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
    """Strict JSON (``allow_nan=False``: NaN or inf is a bug, not an artifact), with its checksum
    (:func:`towkite.integrity.sealed_json_text`)."""
    return sealed_json_text(obj, indent=2)


def build_psat_report(
    labels: pd.DataFrame,
    settings: Mapping[str, Any],
    h_min: float,
    campaign: str | None = None,
    dip_runs: pd.DataFrame | None = None,
) -> dict[str, Any]:
    """Everything ``psat.json`` holds, from labelled runs and :func:`verification_settings` output.

    Parameters
    ----------
    labels : pandas.DataFrame
        The sweep's labelled runs (:func:`towkite.verify.labels.label_runs`).
    settings : mapping
        The p_sat settings (``towkite.verify.settings.VerificationSettings.psat_params``): ``rule``
        (``certified`` or ``paper``: which η is ``eta_computed``), ``certified`` (``margin_m``,
        ``tail_quantile``), ``confidence`` and the sweep's keys.
    h_min : float
        Minimal height [m].
    campaign : str, optional
        The sweep's name.
    dip_runs : pandas.DataFrame, optional
        Whole-run labels of the dip campaigns (columns ``campaign``, ``run``, ``eta``, ``robustness``); required
        for the certified rule.

    Returns
    -------
    dict
        ``rule``, ``eta_paper`` and ``eta_certified`` (both rules' η), ``certified`` (the certified rule's
        record, :mod:`towkite.verify.certified`), ``eta_sat`` (the paper's η_sat), ``eta`` (the η used
        downstream: ``eta_override`` if set, else ``eta_computed``, the selected rule's η),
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
    rule = settings["rule"]
    certified = _certified_record(dip_runs, settings) if dip_runs is not None else None
    if rule == "certified":
        if certified is None:
            raise ValueError("verification.rule = 'certified' needs the dip campaigns' runs "
                             "(verification.certified.dip_campaigns)")
        computed = certified["eta"]
    elif rule == "paper":
        computed = b.eta
    else:
        raise ValueError(f"verification.rule = {rule!r} must be 'certified' or 'paper'")
    msgs.append(f"the paper's rule gives η = {b.eta:g} m" + (
        f", the certified rule η = {certified['eta']:g} m" if certified else "") + f"; verification.rule = {rule}")
    override = settings.get("eta_override")
    if override is not None:
        eta_used, source = float(override), "override"
        msgs.append(f"η pinned by verification.eta_override = {override:g} m (computed: {computed:g} m)")
        if override <= b.eta_sat and not b.no_violation:
            msgs.append(f"warning: the override {override:g} m is not above η_sat = {b.eta_sat:g} m")
    else:
        eta_used, source = computed, "computed"
    lo, hi = float(labels["eta"].min()), float(labels["eta"].max())
    if eta_used > hi:
        msgs.append(f"warning: η = {eta_used:g} m lies above the largest swept η ({hi:g} m)")
    for kind in ("svm", "gp"):
        if curves[kind]["p_sat"] is None:
            msgs.append(f"{kind} curve not fitted: {curves[kind]['reason']}")
    d = asdict(b)
    return {
        "campaign": campaign,
        "rule": rule,
        "eta_paper": b.eta,
        "eta_certified": certified["eta"] if certified else None,
        "certified": certified,
        "eta_sat": b.eta_sat,
        "eta": eta_used,
        "eta_computed": computed,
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


def _certified_record(dip_runs: pd.DataFrame, settings: Mapping[str, Any]) -> dict[str, Any]:
    """The certified rule's η, its scenario statement, the tail check and the dips themselves."""
    cfg = settings["certified"]
    dips = run_dips(dip_runs["eta"].to_numpy(), dip_runs["robustness"].to_numpy())
    eta = dip_runs["eta"].to_numpy(dtype=float)
    rule = certified_backoff(dips, float(cfg["margin_m"]), float(settings["eta_grid_m"]),
                             float(settings["confidence"]))
    tail = tail_dependence(dips, eta, float(cfg["tail_quantile"]))
    return {
        **rule.as_dict(),
        "statement": (f"P(an RNMPC run dips more than {rule.largest_dip_m:.2f} m) <= {rule.epsilon:.4f} at "
                      f"{100 * rule.confidence:g}% confidence ({rule.n_dips} independent runs); η adds the "
                      f"network's margin {rule.margin_m:g} m and rounds up to the grid"),
        "tail_check": asdict(tail),
        "tail_verdict": tail.verdict(),
        "dip_campaigns": sorted(map(str, pd.unique(dip_runs["campaign"]))),
        "dips": [{"campaign": str(c), "run": int(r), "eta": float(e), "dip_m": float(d)}
                 for c, r, e, d in zip(dip_runs["campaign"], dip_runs["run"], eta, dips)],
    }


def plot_psat(report: Mapping[str, Any], path: str | os.PathLike) -> None:
    """Both p_sat curves over the labelled runs, η_sat and η marked; robustness below.

    The one rendering of the η-sweep: ``psat.png``, which rule ``figures`` copies to
    the report's η-sweep figure. Written atomically by :func:`towkite.plotting.save_png`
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


def fit_psat_from_files(
    campaign_path: str | os.PathLike,
    json_path: str | os.PathLike,
    png_path: str | os.PathLike,
    settings: Mapping[str, Any],
    h_min: float,
    t_e: float | None = None,
    n_steps: int | None = None,
    dip_tables: Mapping[str, tuple[str | os.PathLike, int]] | None = None,
) -> dict[str, Any]:
    """Stage 6: label the η-sweep, fit p_sat, choose η, write ``psat.json`` and ``psat.png``.

    Parameters
    ----------
    campaign_path : path
        Merged η-sweep table (one campaign table, the data contract in docs/design.md).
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
    dip_tables : mapping, optional
        The certified rule's dip campaigns: name → (table path, steps per run); their runs are labelled over the
        whole run.

    Returns
    -------
    dict
        The report written to ``json_path``.
    """
    df = read_campaign(campaign_path, ["campaign", "run", "t", "height_m", "eta"])
    campaign = str(df["campaign"].iloc[0]) if "campaign" in df.columns and len(df) else Path(campaign_path).stem
    labels = label_runs(df, h_min=h_min, window_s=settings["window_s"], t_e=t_e, n_steps=n_steps, campaign=campaign)
    dip_runs = None
    if dip_tables:
        parts = []
        for name, (path, steps) in dip_tables.items():
            rows = read_campaign(path, ["run", "t", "height_m", "eta"])
            parts.append(label_runs(rows, h_min=h_min, window_s=None, t_e=t_e, n_steps=steps,
                                    campaign=name).assign(campaign=name))
        dip_runs = pd.concat(parts, ignore_index=True)
    report = build_psat_report(labels, settings, h_min=h_min, campaign=campaign, dip_runs=dip_runs)
    for m in report["messages"]:
        logger.info("%s", m)
    logger.info("eta_sat = %g m, eta = %g m (%s), %d runs, %d violated", report["eta_sat"], report["eta"],
                report["eta_source"], report["n_runs"], report["n_violated"])
    plot_psat(report, png_path)
    write_text_atomic(_json_text(report), json_path)
    return report
