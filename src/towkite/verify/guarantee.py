"""A confidence bound for what is deployed (beyond the paper).

The paper checks 60 runs and reports that none violated. Here each run of a campaign is one Bernoulli
trial — γ_h = +1 iff h ≥ h_min over the *whole* run — and we report the exact one-sided
Clopper–Pearson lower confidence bound on p = P(γ_h = +1):

    P(p ≥ p_lower) ≥ 1 − δ,   p_lower = Beta⁻¹(δ; k, n − k + 1)   (k ≥ 1),   p_lower = 0   (k = 0),

which for k = n is p_lower = δ^(1/n). The runs needed to claim p ≥ 1 − ε at confidence 1 − δ when
none may fail follow from (1 − ε)^N ≤ δ: N = ⌈ln(1/δ) / ln(1/(1 − ε))⌉.
"""

from __future__ import annotations

import logging
import math
import os
from typing import Any, Mapping, Sequence

import pandas as pd
from scipy import stats

from towkite.artifacts import write_text_atomic
from towkite.integrity import sealed_json_text
from towkite.verify.figure_eight import FigureEightRule, figure_eight_summary
from towkite.verify.labels import infer_step, label_runs, read_campaign

logger = logging.getLogger(__name__)


def _check_prob(name: str, value: float) -> float:
    v = float(value)
    if not 0.0 < v < 1.0:
        raise ValueError(f"{name} = {value!r} must lie strictly between 0 and 1")
    return v


def clopper_pearson_lower(k: int, n: int, confidence: float) -> float:
    """Exact one-sided lower confidence bound on a success probability.

    Parameters
    ----------
    k : int
        Successes (satisfied runs), 0 ≤ k ≤ n.
    n : int
        Trials (runs), n ≥ 1.
    confidence : float
        1 − δ, in (0, 1).

    Returns
    -------
    float
        p_lower with P(p ≥ p_lower) ≥ confidence: 0 for k = 0, δ^(1/n) for k = n, else
        ``scipy.stats.beta.ppf(δ, k, n − k + 1)``.
    """
    if isinstance(k, bool) or isinstance(n, bool) or int(k) != k or int(n) != n:
        raise ValueError(f"k = {k!r} and n = {n!r} must be integers")
    k, n = int(k), int(n)
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"need n >= 1 and 0 <= k <= n (got k = {k}, n = {n})")
    delta = 1.0 - _check_prob("confidence", confidence)
    if k == 0:
        return 0.0
    if k == n:
        return float(delta ** (1.0 / n))
    return float(stats.beta.ppf(delta, k, n - k + 1))


def runs_needed(epsilon: float, delta: float) -> int:
    """Runs N, none failing, to claim P(γ_h = +1) ≥ 1 − ε at confidence 1 − δ.

    Parameters
    ----------
    epsilon : float
        Tolerated violation probability, in (0, 1).
    delta : float
        1 − confidence, in (0, 1).

    Returns
    -------
    int
        N = ⌈ln(1/δ) / ln(1/(1 − ε))⌉ (299 for ε = 0.01, δ = 0.05).
    """
    epsilon = _check_prob("epsilon", epsilon)
    delta = _check_prob("delta", delta)
    x = math.log(1.0 / delta) / -math.log1p(-epsilon)
    n = math.ceil(x - 1e-12 * max(1.0, x))  # an exact integer ratio must not round up by float noise
    return max(1, n)


def _settings_of(df: pd.DataFrame, col: str) -> Any:
    if col not in df.columns:
        return None
    vals = pd.unique(df[col].dropna())
    if len(vals) != 1:
        return [v.item() if hasattr(v, "item") else v for v in vals[:10]]
    v = vals[0]
    return v.item() if hasattr(v, "item") else v


def campaign_guarantee(
    df: pd.DataFrame,
    h_min: float,
    confidence: float,
    t_e: float | None = None,
    expected_runs: int | None = None,
    *,
    n_steps: int,
    campaign: str | None = None,
    figure_eight: FigureEightRule | None = None,
) -> dict[str, Any]:
    """Clopper–Pearson bound for one campaign, γ_h over the whole of each run.

    Parameters
    ----------
    df : DataFrame
        Trajectory rows (``run``, ``t`` [s], ``height_m`` [m], ``eta`` [m]; optional settings columns).
    h_min : float
        Minimal height [m].
    confidence : float
        1 − δ.
    t_e : float, optional
        Row step [s] (inferred if None).
    expected_runs : int, optional
        The campaign's configured run count; a table with a different count is an error (a lost run
        would bias the bound).
    n_steps : int
        Steps every run must have: the campaign's configured ``duration / t_e`` (never inferred from the
        rows: a truncated run would otherwise count as a whole, satisfied one).
    campaign : str, optional
        Campaign name, for error messages.
    figure_eight : FigureEightRule, optional
        When given, ``figure_eight`` holds the runs that lost the figure-eight (``df`` then needs ``psi`` [rad]).

    Returns
    -------
    dict
        ``runs``, ``satisfied``, ``violated``, ``confidence``, ``p_sat_lower``, ``p_hat``,
        ``violation_prob_upper`` (= 1 − p_sat_lower), ``min_robustness_m``, ``duration_s`` and the run
        settings ``controller``, ``eta``, ``t_c``, ``noise_std`` when present; ``figure_eight``
        (:func:`towkite.verify.figure_eight.figure_eight_summary`) with a rule.
    """
    labels = label_runs(df, h_min=h_min, window_s=None, t_e=t_e, n_steps=n_steps, campaign=campaign)
    n = int(len(labels))
    if expected_runs is not None and n != int(expected_runs):
        raise ValueError(f"campaign {campaign or '?'!r} has {n} runs but its config says runs = {expected_runs}; "
                         "rebuild the campaign")
    k = int((labels["gamma"] > 0).sum())
    lower = clopper_pearson_lower(k, n, confidence)
    step = t_e if t_e is not None else infer_step(df)
    out = {
        "runs": n,
        "satisfied": k,
        "violated": n - k,
        "confidence": float(confidence),
        "p_sat_lower": lower,
        "p_hat": k / n,
        "violation_prob_upper": 1.0 - lower,
        "min_robustness_m": float(labels["robustness"].min()),
        "duration_s": float(labels["n_rows"].max() * step),
    }
    for col in ("controller", "eta", "t_c", "noise_std"):
        out[col] = _settings_of(df, col)
    if figure_eight is not None:
        out["figure_eight"] = figure_eight_summary(df, figure_eight)
    return out


def build_guarantee(
    tables: Mapping[str, pd.DataFrame],
    h_min: float,
    confidence: float,
    pairs: Sequence[Mapping[str, float]],
    t_e: float | None = None,
    expected_runs: Mapping[str, int] | None = None,
    expected_steps: Mapping[str, int] | None = None,
    figure_eight: FigureEightRule | None = None,
) -> dict[str, Any]:
    """``guarantee.json`` content for several campaigns plus the runs-needed table.

    Parameters
    ----------
    tables : mapping of str to DataFrame
        Campaign name → trajectory rows.
    pairs : sequence of ``{epsilon, delta}``
        (ε, δ) pairs for the runs-needed table.
    expected_runs : mapping of str to int, optional
        Configured run counts per campaign.
    expected_steps : mapping of str to int
        Configured steps per run (``duration / t_e``) of every campaign; a campaign missing from it is an
        error (its run length would otherwise be inferred from its own, possibly truncated, rows).
    figure_eight : FigureEightRule, optional
        Count each campaign's runs that lost the figure-eight (:func:`campaign_guarantee`).
    """
    if not tables:
        raise ValueError("no campaigns to evaluate; list them in verification.guarantee_campaigns")
    expected_runs = dict(expected_runs or {})
    expected_steps = dict(expected_steps or {})
    missing = [name for name in tables if name not in expected_steps]
    if missing:
        raise ValueError(f"campaign(s) {missing}: no expected steps per run (duration / t_e from the config); "
                         "the whole-run guarantee needs them")
    camps = {}
    for name, df in tables.items():
        camps[name] = campaign_guarantee(df, h_min, confidence, t_e, expected_runs.get(name),
                                         n_steps=expected_steps[name], campaign=name, figure_eight=figure_eight)
        c = camps[name]
        logger.info("%s: %d/%d satisfied, p_sat >= %.5f at %.0f%% confidence", name, c["satisfied"], c["runs"],
                    c["p_sat_lower"], 100 * confidence)
    table = [{"epsilon": float(p["epsilon"]), "delta": float(p["delta"]), "confidence": 1.0 - float(p["delta"]),
              "runs": runs_needed(p["epsilon"], p["delta"])} for p in pairs]
    return {
        "method": "exact one-sided Clopper-Pearson lower bound on P(gamma_h=+1); gamma_h=+1 iff "
                  "height_m >= h_min for every row of the run; runs_needed: N = ceil(ln(1/delta)/ln(1/(1-eps))) "
                  "with no failure allowed",
        "h_min_m": float(h_min),
        "confidence": float(confidence),
        "delta": 1.0 - float(confidence),
        "campaigns": camps,
        "runs_needed": table,
    }


def guarantee_from_files(
    campaign_paths: Mapping[str, str | os.PathLike],
    json_path: str | os.PathLike,
    h_min: float,
    confidence: float,
    pairs: Sequence[Mapping[str, float]],
    t_e: float | None = None,
    expected_runs: Mapping[str, int] | None = None,
    expected_steps: Mapping[str, int] | None = None,
    extra: Mapping[str, Any] | None = None,
    figure_eight: FigureEightRule | None = None,
) -> dict[str, Any]:
    """Read the campaign Parquets, build the guarantee report and write ``json_path`` atomically.

    ``expected_steps`` (campaign → ``duration / t_e``) is required for every campaign (see
    :func:`build_guarantee`); ``extra`` holds further sections (the certificates) written with it.
    """
    cols = ["run", "t", "height_m", "eta", "controller", "t_c", "noise_std", *(["psi"] if figure_eight else [])]
    tables = {name: read_campaign(p, cols) for name, p in campaign_paths.items()}
    report = {**build_guarantee(tables, h_min, confidence, pairs, t_e, expected_runs, expected_steps, figure_eight),
              **(extra or {})}
    write_text_atomic(sealed_json_text(report, indent=2), json_path)  # with its checksum (towkite.integrity)
    return report
