"""Training pairs for the network approximation from the controller-step rows of a campaign.

Paper §III and §VI-B: every pair of a state estimate and the robust NMPC's applied input is a training
point. The inputs are a feature set of :mod:`towkite.policy.network` (``x3`` = [θ̂, φ̂, wrap(ψ̂)], the paper's;
``x3u`` = the same plus ``u_prev``, on which the optimum depends through the move penalty w_u), ψ̂ wrapped into
[-π, π) because the NMPC solves with the wrapped ψ̂ (the bounds on ψ in docs/design.md).
Rows whose solve failed (status other than ``ok`` / ``acceptable``) are excluded and counted; the applied
input there is a fallback, not the optimum. A labelled campaign (the network flew, the NMPC labelled every
estimate it visited: columns ``u_label`` and ``label_status``) contributes its labels, not the applied input.
The train/validation split is by run, so no trajectory contributes to both.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import pandas as pd

from towkite.policy.network import feature_columns, wrapped_rows
from towkite.sim.control import OK_STATUSES

#: ψ̂ of the pairs is wrapped into [-π, π); the networks trained on them say so in weights.json (``wrap_psi``).
WRAP_PSI = True


#: The Parquet columns the dataset needs besides the features.
_REQUIRED = ("run", "ctrl", "status", "u")


def feature_matrix(frame: pd.DataFrame, features: str) -> np.ndarray:
    """Network inputs of the rows of ``frame``.

    Parameters
    ----------
    frame : pandas.DataFrame
        Rows with the columns of the feature set (``theta_hat``, ``phi_hat``, ``psi_hat`` [rad],
        and ``u_prev`` [-] for ``"x3u"``).
    features : str
        ``"x3"`` or ``"x3u"``.

    Returns
    -------
    numpy.ndarray, shape (n, n_in), float64
        The features, ψ̂ wrapped into [-π, π).
    """
    cols = feature_columns(features)
    missing = [c for c in cols if c not in frame.columns]
    if missing:
        raise ValueError(f"campaign table lacks feature columns {missing} needed by {features!r}")
    return wrapped_rows(frame.loc[:, list(cols)].to_numpy(dtype=np.float64), WRAP_PSI)


@dataclass(frozen=True)
class Pairs:
    """Training pairs from a campaign.

    Attributes
    ----------
    x : numpy.ndarray, shape (n, n_in)
        Features (see :func:`feature_matrix`).
    u : numpy.ndarray, shape (n,)
        Applied NMPC input [-] (target).
    group : numpy.ndarray, shape (n,)
        Run key of each pair (``"<campaign>/<run>"``), for the split by run.
    features : str
        Feature-set name.
    n_excluded_failed : int
        Controller rows dropped because their solve failed.
    """

    x: np.ndarray
    u: np.ndarray
    group: np.ndarray
    features: str
    n_excluded_failed: int

    @property
    def columns(self) -> tuple[str, ...]:
        """Feature column names."""
        return feature_columns(self.features)

    def subset(self, mask: np.ndarray) -> "Pairs":
        """The pairs where ``mask`` (shape (n,), bool) is true."""
        return Pairs(self.x[mask], self.u[mask], self.group[mask], self.features, self.n_excluded_failed)


def build_pairs(frame: pd.DataFrame, features: str) -> Pairs:
    """Training pairs from the controller-step rows of a campaign table (the data contract in docs/design.md).

    Parameters
    ----------
    frame : pandas.DataFrame
        Campaign rows with at least ``run``, ``ctrl``, ``status``, ``u`` and the feature columns.
    features : str
        ``"x3"`` or ``"x3u"``.

    Returns
    -------
    Pairs
        The pairs of the ``ctrl`` rows whose status is ``ok`` or ``acceptable``, with the number of
        ``ctrl`` rows dropped for any other status. In a labelled table (a ``u_label`` column) the target is
        ``u_label`` and the status ``label_status``.
    """
    feature_columns(features)
    missing = [c for c in _REQUIRED if c not in frame.columns]
    if missing:
        raise ValueError(f"campaign table lacks columns {missing}; see the data contract in docs/design.md")
    ctrl = frame[frame["ctrl"].astype(bool)]
    target, status = ("u_label", "label_status") if "u_label" in ctrl.columns else ("u", "status")
    good = ctrl[status].isin(OK_STATUSES).to_numpy()
    n_failed = int((~good).sum())
    rows = ctrl[good]
    if len(rows) == 0:
        raise ValueError(
            f"no usable controller rows: {len(ctrl)} ctrl rows, {n_failed} with a failed solve"
        )
    x = feature_matrix(rows, features)
    u = rows[target].to_numpy(dtype=np.float64, copy=True)
    if not (np.isfinite(x).all() and np.isfinite(u).all()):
        raise ValueError("non-finite feature or target values among the usable controller rows")
    campaign = rows["campaign"].astype(str) if "campaign" in rows.columns else pd.Series("", index=rows.index)
    group = (campaign + "/" + rows["run"].astype(str)).to_numpy()
    return Pairs(x, u, group, features, n_failed)


def pool_pairs(parts: list[Pairs]) -> Pairs:
    """The pairs of several campaigns as one set (their run keys name the campaign, so runs stay apart)."""
    if not parts:
        raise ValueError("no campaigns to train on; name at least one in models.<name>.campaign")
    features = {p.features for p in parts}
    if len(features) != 1:
        raise ValueError(f"pairs of different feature sets {sorted(features)} cannot be pooled")
    if len(parts) == 1:
        return parts[0]
    groups = np.concatenate([p.group for p in parts])
    return Pairs(np.vstack([p.x for p in parts]), np.concatenate([p.u for p in parts]), groups, parts[0].features,
                 sum(p.n_excluded_failed for p in parts))


def split_by_run(group: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded train/validation split of whole runs, each run's side fixed by its key alone.

    A run goes to validation iff a uniform number drawn from its key and ``seed`` (SHA-256) is below
    ``val_fraction``, so a run keeps its side in every pool it is part of: a network trained on a pool and one
    fine-tuned from it on a larger pool (data aggregation) are never validated on each other's training runs.
    If that leaves a side empty, the run with the smallest (largest) number is moved to it.

    Parameters
    ----------
    group : numpy.ndarray, shape (n,)
        Run key of each pair.
    val_fraction : float
        Expected fraction of the runs for validation, in (0, 1); at least one run goes to each side.
    seed : int
        Seed of the draw.

    Returns
    -------
    train, val : numpy.ndarray, shape (n,), bool
        Complementary masks; no run appears in both.
    """
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction!r}")
    runs = np.unique(group)
    if len(runs) < 2:
        raise ValueError(f"a split by run needs at least 2 runs, got {len(runs)}; simulate more runs")
    draw = np.array([int.from_bytes(hashlib.sha256(f"{seed}:{run}".encode()).digest()[:8], "big") / 2.0**64
                     for run in runs])
    val_runs = set(runs[draw < val_fraction])
    if not val_runs:
        val_runs = {runs[np.argmin(draw)]}
    elif len(val_runs) == len(runs):
        val_runs.discard(runs[np.argmax(draw)])
    val = np.isin(group, list(val_runs))
    return ~val, val


# -- config helpers for the workflow (rule ``train`` in workflow/rules/learn.smk) --------------------
def model_spec(config: dict, model: str) -> dict:
    """``config["models"][model]``, with an error naming the unknown model and the known ones."""
    models = config.get("models") or {}
    if model not in models:
        raise ValueError(f"model {model!r} is not in config['models'] (known: {sorted(models)})")
    return models[model]


def training_campaigns(config: dict, model: str) -> list[str]:
    """Names of the campaigns ``model`` is trained on (``models.<model>.campaign``: one name or a list)."""
    named = model_spec(config, model)["campaign"]
    campaigns = [named] if isinstance(named, str) else list(named)
    for campaign in campaigns:
        if campaign not in (config.get("campaigns") or {}):
            raise ValueError(f"model {model!r} trains on campaign {campaign!r}, which is not in config['campaigns']")
    return campaigns


def training_settings(config: dict, model: str) -> dict:
    """``config["train"]`` merged with the per-model overrides (every key of the model but ``campaign`` and
    ``init``)."""
    overrides = {k: v for k, v in model_spec(config, model).items() if k not in ("campaign", "init")}
    return {**(config.get("train") or {}), **overrides}


def initial_model(config: dict, model: str) -> str | None:
    """The model ``model`` starts from (``models.<model>.init``), or None for seeded weights."""
    return model_spec(config, model).get("init")
