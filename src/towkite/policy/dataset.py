"""Training pairs for the network approximation from the controller-step rows of a campaign.

Paper §III and §VI-B: every pair of a state estimate and the robust NMPC's applied input is a training
point. DESIGN §1 ("NN input") adds the option of feeding the input applied last as well:

* ``"x3"``  — ``[theta_hat, phi_hat, wrap(psi_hat)]`` (the paper's input);
* ``"x3u"`` — the same plus ``u_prev`` (the optimum depends on it through the move penalty w_u).

ψ̂ is wrapped into [-π, π) because the NMPC solves with the wrapped ψ̂ (DESIGN §1, bounds on ψ).
Rows whose solve failed (status other than ``ok`` / ``acceptable``) are excluded and counted; the applied
input there is a fallback, not the optimum. The train/validation split is by run, so no trajectory
contributes to both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from towkite.model import wrap_angle

#: Input columns of each feature set, in network-input order.
FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "x3": ("theta_hat", "phi_hat", "psi_hat"),
    "x3u": ("theta_hat", "phi_hat", "psi_hat", "u_prev"),
}

#: Solver statuses whose applied input is a (possibly approximate) optimum.
OK_STATUSES: tuple[str, ...] = ("ok", "acceptable")

#: The Parquet columns the dataset needs besides the features.
_REQUIRED = ("run", "ctrl", "status", "u")


def feature_columns(features: str) -> tuple[str, ...]:
    """Column names of the feature set ``features`` (``"x3"`` or ``"x3u"``)."""
    try:
        return FEATURE_SETS[features]
    except KeyError:
        raise ValueError(
            f"unknown feature set {features!r}; use one of {sorted(FEATURE_SETS)}"
        ) from None


def feature_set_name(columns: list[str] | tuple[str, ...]) -> str:
    """Inverse of :func:`feature_columns`: the name of a feature-column list."""
    for name, cols in FEATURE_SETS.items():
        if tuple(columns) == cols:
            return name
    raise ValueError(f"feature columns {list(columns)!r} match no feature set of {FEATURE_SETS}")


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
    x = frame.loc[:, list(cols)].to_numpy(dtype=np.float64, copy=True)
    x[:, 2] = wrap_angle(x[:, 2])
    return x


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
    """Training pairs from the controller-step rows of a campaign table (DESIGN §3).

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
        ``ctrl`` rows dropped for any other status.
    """
    feature_columns(features)
    missing = [c for c in _REQUIRED if c not in frame.columns]
    if missing:
        raise ValueError(f"campaign table lacks columns {missing}; see DESIGN §3 for the data contract")
    ctrl = frame[frame["ctrl"].astype(bool)]
    good = ctrl["status"].isin(OK_STATUSES).to_numpy()
    n_failed = int((~good).sum())
    rows = ctrl[good]
    if len(rows) == 0:
        raise ValueError(
            f"no usable controller rows: {len(ctrl)} ctrl rows, {n_failed} with a failed solve"
        )
    x = feature_matrix(rows, features)
    u = rows["u"].to_numpy(dtype=np.float64, copy=True)
    if not (np.isfinite(x).all() and np.isfinite(u).all()):
        raise ValueError("non-finite feature or target values among the usable controller rows")
    campaign = rows["campaign"].astype(str) if "campaign" in rows.columns else pd.Series("", index=rows.index)
    group = (campaign + "/" + rows["run"].astype(str)).to_numpy()
    return Pairs(x, u, group, features, n_failed)


def split_by_run(group: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded train/validation split of whole runs.

    Parameters
    ----------
    group : numpy.ndarray, shape (n,)
        Run key of each pair.
    val_fraction : float
        Fraction of the runs for validation, in (0, 1); at least one run goes to each side.
    seed : int
        Seed of the permutation of the runs.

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
    n_val = int(np.clip(round(val_fraction * len(runs)), 1, len(runs) - 1))
    rng = np.random.default_rng(seed)
    val_runs = rng.permutation(runs)[:n_val]
    val = np.isin(group, val_runs)
    return ~val, val


# -- config helpers for the workflow (rule ``train`` in workflow/rules/learn.smk) --------------------
def model_spec(config: dict, model: str) -> dict:
    """``config["models"][model]``, with an error naming the unknown model and the known ones."""
    models = config.get("models") or {}
    if model not in models:
        raise ValueError(f"model {model!r} is not in config['models'] (known: {sorted(models)})")
    return models[model]


def training_campaign_path(config: dict, model: str) -> str:
    """``results/campaigns/<campaign>.parquet`` of the campaign ``model`` is trained on."""
    campaign = model_spec(config, model)["campaign"]
    if campaign not in (config.get("campaigns") or {}):
        raise ValueError(f"model {model!r} trains on campaign {campaign!r}, which is not in config['campaigns']")
    return f"results/campaigns/{campaign}.parquet"


def training_settings(config: dict, model: str) -> dict:
    """``config["train"]`` merged with the per-model overrides (every key of the model but ``campaign``)."""
    overrides = {k: v for k, v in model_spec(config, model).items() if k != "campaign"}
    return {**(config.get("train") or {}), **overrides}
