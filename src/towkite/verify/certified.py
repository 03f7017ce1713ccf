"""The certified backoff rule: η from the largest dip of the robust NMPC's runs, plus a stated margin.

A run's *dip* is how far it went below its own backed-off limit: d = η − min_t (h − h_min) [m] over the whole run
(d ≤ η iff the run kept h ≥ h_min; d ≤ 0 iff it never touched h_min + η). Flying a backoff η, a run violates
h ≥ h_min iff its dip exceeds η. The rule:

    η = the smallest multiple of ``grid`` strictly above  d_max + margin,

with d_max the largest of the n dips of the RNMPC runs of the dip campaigns. For n independent dips of one
continuous distribution, P(d > d_max) ≤ ε holds with confidence 1 − (1 − ε)^n (the scenario approach: the
exceedance probability of the sample maximum is Beta(1, n)); :func:`scenario_epsilon` inverts that for ε. The
margin is the allowance for the network's approximation error: the network's dips are not the NMPC's. The
statement needs the dip's distribution not to depend on η; :func:`tail_dependence` checks that on the same
runs (η = 0 runs against the swept ones; among the swept runs, the upper tail at low against high η and a
rank trend). The rule proposes; the
certificates (:mod:`towkite.verify.certificates`), on draws nothing else has used, decide.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import stats

from towkite.verify.backoff import round_up_to_grid
from towkite.verify.checks import positive as _positive


def run_dips(eta: np.ndarray, robustness: np.ndarray) -> np.ndarray:
    """Dips d = η − min_t (h − h_min) [m] of labelled runs (columns ``eta`` and ``robustness`` of ``label_runs``)."""
    eta, robustness = np.asarray(eta, dtype=float), np.asarray(robustness, dtype=float)
    if eta.shape != robustness.shape or eta.ndim != 1:
        raise ValueError(f"eta {eta.shape} and robustness {robustness.shape} must be 1-d and of one length")
    if not (np.isfinite(eta).all() and np.isfinite(robustness).all()):
        raise ValueError("non-finite η or robustness among the labelled runs; rebuild the campaign tables")
    return eta - robustness


def scenario_epsilon(n: int, confidence: float) -> float:
    """ε with P(d > max of n dips) ≤ ε at ``confidence``: ε = 1 − (1 − confidence)^(1/n).

    Parameters
    ----------
    n : int
        Independent dips, n ≥ 1.
    confidence : float
        In (0, 1).

    Returns
    -------
    float
        ε (0.0149 for n = 200 at 95 %, 9.98e-4 for n = 3000).
    """
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"n = {n!r} must be an integer >= 1")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence = {confidence!r} must lie strictly between 0 and 1")
    return float(-math.expm1(math.log1p(-confidence) / int(n)))


@dataclass(frozen=True)
class TailCheck:
    """Does the dip's distribution depend on η? Three tests on the dip campaigns' runs.

    Attributes
    ----------
    ks_pvalue : float or None
        Two-sample Kolmogorov–Smirnov p-value, runs flown at η = 0 against runs flown at η > 0 (None without
        both groups).
    tail_quantile : float
        The pooled quantile whose exceedances the Fisher test counts.
    tail_threshold_m : float
        That quantile of the pooled dips [m].
    low_eta_exceed, low_eta_runs, high_eta_exceed, high_eta_runs : int
        Exceedances and runs among the swept runs (η > 0; all runs when none is at η = 0) below / at or above
        their median η.
    fisher_pvalue : float
        Two-sided Fisher exact p-value of those counts: the upper tail at low against high η.
    spearman_rho, spearman_pvalue : float
        Rank correlation of dip and η among the same swept runs (a trend test).
    """

    ks_pvalue: float | None
    tail_quantile: float
    tail_threshold_m: float
    low_eta_exceed: int
    low_eta_runs: int
    high_eta_exceed: int
    high_eta_runs: int
    fisher_pvalue: float
    spearman_rho: float
    spearman_pvalue: float

    def verdict(self, level: float = 0.05) -> str:
        """A sentence: whether any of the three tests detects a dependence on η at ``level``."""
        pvals = [p for p in (self.ks_pvalue, self.fisher_pvalue, self.spearman_pvalue) if p is not None]
        if min(pvals) < level:
            return (f"a dependence of the dips on η is detected (a p-value below {level:g}): the rule's statement, "
                    "made for an η-free dip distribution, is weakened; the certificates decide")
        return f"no dependence of the dips on η detected at the {level:g} level (three tests)"


def tail_dependence(dips: np.ndarray, eta: np.ndarray, tail_quantile: float) -> TailCheck:
    """Test whether the dips, and their upper tail, depend on the η flown.

    Parameters
    ----------
    dips : numpy.ndarray, shape (n,)
        Dips [m].
    eta : numpy.ndarray, shape (n,)
        η each run flew [m].
    tail_quantile : float
        In (0, 1): exceedances of this pooled quantile are compared below and above the swept runs' median η.
    """
    dips, eta = np.asarray(dips, dtype=float), np.asarray(eta, dtype=float)
    if dips.shape != eta.shape or dips.size < 4:
        raise ValueError(f"need at least 4 dips with one η each, got {dips.shape} dips and {eta.shape} η")
    if not 0.0 < tail_quantile < 1.0:
        raise ValueError(f"verification.certified.tail_quantile = {tail_quantile!r} must lie in (0, 1)")
    zero, swept = eta == 0.0, eta > 0.0
    ks = float(stats.ks_2samp(dips[zero], dips[swept]).pvalue) if zero.any() and swept.any() else None
    threshold = float(np.quantile(dips, tail_quantile))
    among = swept if swept.sum() >= 4 else np.ones(dips.size, dtype=bool)
    d, e = dips[among], eta[among]
    low = np.argsort(np.argsort(e, kind="stable"), kind="stable") < d.size // 2  # below the median η, by rank
    exceed = d > threshold
    table = [[int((exceed & low).sum()), int((~exceed & low).sum())],
             [int((exceed & ~low).sum()), int((~exceed & ~low).sum())]]
    fisher = float(stats.fisher_exact(table).pvalue)
    rho = stats.spearmanr(e, d)
    rho_value = float(rho.statistic) if np.isfinite(rho.statistic) else 0.0
    rho_p = float(rho.pvalue) if np.isfinite(rho.pvalue) else 1.0
    return TailCheck(ks_pvalue=ks, tail_quantile=float(tail_quantile), tail_threshold_m=threshold,
                     low_eta_exceed=table[0][0], low_eta_runs=int(low.sum()), high_eta_exceed=table[1][0],
                     high_eta_runs=int((~low).sum()), fisher_pvalue=fisher, spearman_rho=rho_value,
                     spearman_pvalue=rho_p)


@dataclass(frozen=True)
class CertifiedBackoff:
    """The certified rule's η and what it rests on.

    Attributes
    ----------
    eta : float
        The backoff: the smallest grid multiple strictly above ``largest_dip_m + margin_m`` [m].
    largest_dip_m : float
        d_max, the largest dip of the RNMPC runs [m].
    margin_m : float
        The network's approximation allowance [m].
    n_dips : int
        Runs (independent dips).
    confidence : float
        Of the scenario statement.
    epsilon : float
        P(d > d_max) ≤ ε at ``confidence`` (:func:`scenario_epsilon`).
    quantiles_m : dict
        The dips' 50, 90, 99 % quantiles [m] (labels ``q50`` …).
    """

    eta: float
    largest_dip_m: float
    margin_m: float
    n_dips: int
    confidence: float
    epsilon: float
    quantiles_m: dict[str, float]

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def certified_backoff(dips: np.ndarray, margin_m: float, grid: float, confidence: float) -> CertifiedBackoff:
    """The certified rule's η from RNMPC dips.

    Parameters
    ----------
    dips : numpy.ndarray, shape (n,)
        Dips of the dip campaigns' runs [m] (:func:`run_dips`).
    margin_m : float
        Allowance added to the largest dip [m], ≥ 0.
    grid : float
        Rounding grid [m] (``verification.eta_grid_m``).
    confidence : float
        Confidence of the scenario statement (``verification.confidence``).

    Returns
    -------
    CertifiedBackoff
    """
    dips = np.asarray(dips, dtype=float)
    if dips.ndim != 1 or dips.size == 0 or not np.isfinite(dips).all():
        raise ValueError("the certified rule needs at least one finite dip; check verification.certified.dip_campaigns")
    if not (math.isfinite(margin_m) and margin_m >= 0):
        raise ValueError(f"verification.certified.margin_m = {margin_m!r} must be a finite number >= 0 [m]")
    _positive("verification.eta_grid_m", grid)
    largest = float(dips.max())
    eta = round_up_to_grid(max(0.0, largest + margin_m), grid)
    quantiles = {f"q{round(100 * q)}": float(np.quantile(dips, q)) for q in (0.5, 0.9, 0.99)}
    return CertifiedBackoff(eta=eta, largest_dip_m=largest, margin_m=float(margin_m), n_dips=int(dips.size),
                            confidence=float(confidence), epsilon=scenario_epsilon(dips.size, confidence),
                            quantiles_m=quantiles)


def dip_summary(dips: np.ndarray, eta: float | None = None) -> dict[str, Any]:
    """Runs, violations and the upper tail of a campaign's dips [m] (a network step's progress).

    Parameters
    ----------
    dips : numpy.ndarray, shape (n,)
        Dips [m].
    eta : float, optional
        The η every run flew [m]; a run violated iff its dip exceeds it.
    """
    dips = np.asarray(dips, dtype=float)
    if dips.ndim != 1 or dips.size == 0:
        raise ValueError("no dips to summarise")
    out: dict[str, Any] = {"runs": int(dips.size), "worst_dip_m": float(dips.max()),
                           "q99_m": float(np.quantile(dips, 0.99)), "q999_m": float(np.quantile(dips, 0.999))}
    if eta is not None:
        out["eta"] = float(eta)
        out["violated"] = int((dips > eta).sum())
    return out
