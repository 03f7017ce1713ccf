"""The one definition of the network: ``weights.json``, its inputs, its forward pass and its folded layers.

``weights.json`` (format ``towkite-mlp-1``) is written by the training, read by the closed-loop controller and
by the firmware C generator; its layout is a contract, checked by :func:`validate_weights`::

    {"format": "towkite-mlp-1", "features": ["theta_hat", "phi_hat", "psi_hat"(, "u_prev")],
     "wrap_psi": true, "activation": "tanh", "input_mean": [..], "input_std": [..],
     "output_mean": float, "output_std": float, "u_max": float,
     "layers": [{"W": [[..]] (out x in, row-major), "b": [..]}, ...]}   # the last layer is linear

Inputs (:data:`FEATURE_SETS`): ``x3`` = [θ̂, φ̂, wrap(ψ̂)], the paper's, and ``x3u`` = the same plus the input
applied last, u_prev. With ``wrap_psi``, ψ̂ [rad] is wrapped into [-π, π) by :func:`towkite.model.wrap_angle`,
as the NMPC wraps it before every solve.

Forward pass (:func:`forward`): ``z = (x - input_mean) / input_std``; hidden ``z = tanh(W z + b)``; output
``o = W z + b``; ``u = clip(o * output_std + output_mean, -u_max, u_max)``. :func:`folded_layers` gives the same
map with the input scaling folded into the first layer and the output scaling into the last one, the form the
per-call controller and the generated C evaluate.

This module imports numpy only (no torch), so the closed loop is not slowed by torch.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from towkite.model import wrap_angle

#: Value of the ``format`` key of weights.json.
WEIGHTS_FORMAT = "towkite-mlp-1"

#: Input columns of each feature set, in network-input order (campaign-table column names).
FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "x3": ("theta_hat", "phi_hat", "psi_hat"),
    "x3u": ("theta_hat", "phi_hat", "psi_hat", "u_prev"),
}

#: Position of ψ̂ in every feature set.
PSI_INDEX = 2


def feature_columns(features: str) -> tuple[str, ...]:
    """Column names of the feature set ``features`` (``"x3"`` or ``"x3u"``)."""
    try:
        return FEATURE_SETS[features]
    except KeyError:
        raise ValueError(f"unknown feature set {features!r}; use one of {sorted(FEATURE_SETS)}") from None


def feature_set_name(columns: Sequence[str]) -> str:
    """Inverse of :func:`feature_columns`: the name of a feature-column list."""
    for name, cols in FEATURE_SETS.items():
        if tuple(columns) == cols:
            return name
    raise ValueError(f"feature columns {list(columns)!r} match no feature set of {FEATURE_SETS}")


# -- the weights.json contract ------------------------------------------------------------------------
def make_weights(features: Sequence[str], wrap_psi: bool, input_mean: Any, input_std: Any, output_mean: float,
                 output_std: float, u_max: float, layers: Sequence[tuple[Any, Any]]) -> dict[str, Any]:
    """A ``towkite-mlp-1`` weights object (JSON-ready, validated) from its parts.

    Parameters
    ----------
    features : sequence of str
        Input columns, one of :data:`FEATURE_SETS`.
    wrap_psi : bool
        Wrap ψ̂ into [-π, π) before the network.
    input_mean, input_std : array_like, shape (n_in,)
        Input standardisation (units of the features).
    output_mean, output_std : float
        Output standardisation [-].
    u_max : float
        Bound of the clipped output [-].
    layers : sequence of (W, b)
        ``W`` (out x in) and ``b`` (out,) of every layer, the last one linear with one output.

    Returns
    -------
    dict
        The object :func:`validate_weights` accepts, keys in the order of the contract.
    """
    weights = {
        "format": WEIGHTS_FORMAT,
        "features": list(features),
        "wrap_psi": bool(wrap_psi),
        "activation": "tanh",
        "input_mean": np.asarray(input_mean, dtype=np.float64).tolist(),
        "input_std": np.asarray(input_std, dtype=np.float64).tolist(),
        "output_mean": float(output_mean),
        "output_std": float(output_std),
        "u_max": float(u_max),
        "layers": [{"W": np.asarray(W, dtype=np.float64).tolist(), "b": np.asarray(b, dtype=np.float64).tolist()}
                   for W, b in layers],
    }
    return validate_weights(weights, "<weights of make_weights>")


def _retrain_hint(source: str | Path) -> str:
    """How to rebuild the weights ``source``: a file path, or a ``<...>`` label of weights built in memory."""
    if str(source).startswith("<"):
        return "build them with towkite.policy.network.make_weights"
    return f"retrain with `snakemake --cores 1 --force {source}`"


def validate_weights(weights: Any, source: str | Path = "<weights>") -> dict:
    """Check a decoded weights.json against the ``towkite-mlp-1`` contract.

    Parameters
    ----------
    weights : object
        The decoded JSON.
    source : str or pathlib.Path
        Where it came from, named in the error message.

    Returns
    -------
    dict
        ``weights`` itself.

    Raises
    ------
    ValueError
        Naming ``source`` and the first violated rule.
    """

    def bad(msg: str) -> ValueError:
        return ValueError(f"{source}: not a {WEIGHTS_FORMAT} weights file ({msg}); {_retrain_hint(source)}")

    if not isinstance(weights, dict):
        raise bad(f"top level is {type(weights).__name__}, not an object")
    if weights.get("format") != WEIGHTS_FORMAT:
        raise bad(f"format is {weights.get('format')!r}")
    for key in ("features", "wrap_psi", "activation", "input_mean", "input_std", "output_mean",
                "output_std", "u_max", "layers"):
        if key not in weights:
            raise bad(f"missing key {key!r}")
    allowed = [list(cols) for cols in FEATURE_SETS.values()]
    if weights["features"] not in allowed:
        raise bad(f"features {weights['features']!r} is none of {allowed}")
    if weights["activation"] != "tanh":
        raise bad(f"activation {weights['activation']!r} is not 'tanh'")
    if not isinstance(weights["wrap_psi"], bool):
        raise bad(f"wrap_psi {weights['wrap_psi']!r} is not a boolean")
    n_in = len(weights["features"])
    try:
        mean = np.asarray(weights["input_mean"], dtype=np.float64)
        std = np.asarray(weights["input_std"], dtype=np.float64)
        scalars = np.array([weights["output_mean"], weights["output_std"], weights["u_max"]], dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise bad(f"scalings are not numbers: {err}") from None
    if mean.shape != (n_in,) or std.shape != (n_in,):
        raise bad(f"input_mean/input_std shapes {mean.shape}/{std.shape}, expected ({n_in},)")
    if not (np.isfinite(mean).all() and np.isfinite(std).all() and np.isfinite(scalars).all()):
        raise bad("non-finite scaling")
    if not (std > 0).all() or not scalars[1] > 0 or not scalars[2] > 0:
        raise bad("input_std, output_std and u_max must be positive")
    layers = weights["layers"]
    if not isinstance(layers, list) or len(layers) < 2:
        raise bad("layers must be a list of at least one hidden and one output layer")
    width_in = n_in
    for i, layer in enumerate(layers):
        if not isinstance(layer, dict) or "W" not in layer or "b" not in layer:
            raise bad(f"layer {i} is not an object with 'W' and 'b'")
        try:
            w = np.asarray(layer["W"], dtype=np.float64)
            b = np.asarray(layer["b"], dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise bad(f"layer {i} is not numeric: {err}") from None
        if w.ndim != 2 or w.shape[1] != width_in or b.shape != (w.shape[0],):
            raise bad(f"layer {i}: W {w.shape}, b {b.shape} do not follow an input of width {width_in}")
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise bad(f"layer {i} has non-finite values")
        width_in = w.shape[0]
    if width_in != 1:
        raise bad(f"output layer has {width_in} outputs, expected 1")
    return weights


def load_weights(path: str | Path) -> dict:
    """Read and validate a ``weights.json`` (see :func:`validate_weights`).

    Raises
    ------
    ValueError
        If the file is missing, not JSON (e.g. truncated), or breaks the contract; the message names it.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ValueError(f"{path}: cannot read network weights ({err}); {_retrain_hint(path)}") from None
    try:
        weights = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err}); {_retrain_hint(path)}") from None
    return validate_weights(weights, path)


def random_weights(n_hidden_layers: int = 6, width: int = 10, with_u_prev: bool = False,
                   seed: int = 0) -> dict[str, Any]:
    """A ``towkite-mlp-1`` network with random (Xavier-like) weights and u_max = 10, for tests and benchmarks."""
    rng = np.random.default_rng(seed)
    feats = FEATURE_SETS["x3u" if with_u_prev else "x3"]
    dims = [len(feats)] + [width] * n_hidden_layers + [1]
    layers = []
    for a, b in zip(dims[:-1], dims[1:]):
        layers.append((rng.normal(size=(b, a)) * math.sqrt(2.0 / (a + b)) * 1.5, rng.normal(size=b) * 0.3))
    mean = [0.9, 0.0, 0.0, 0.0][: len(feats)]
    std = [0.2, 0.4, 1.8, 4.0][: len(feats)]
    return make_weights(feats, True, mean, std, 0.3, 4.0, 10.0, layers)


# -- inputs ---------------------------------------------------------------------------------------------
def feature_vector(features: Sequence[str], wrap_psi: bool, x_hat: np.ndarray, u_prev: float,
                   out: np.ndarray | None = None) -> np.ndarray:
    """Network input for one estimate: [θ̂, φ̂, ψ̂ (wrapped if ``wrap_psi``)(, u_prev)].

    Parameters
    ----------
    features : sequence of str
        Input columns, one of :data:`FEATURE_SETS`.
    wrap_psi : bool
        Wrap ψ̂ into [-π, π).
    x_hat : numpy.ndarray, shape (>= 3,)
        Estimate [θ̂, φ̂, ψ̂, ...] [rad].
    u_prev : float
        Input applied last [-] (used by ``x3u`` only).
    out : numpy.ndarray, shape (>= n_in,), optional
        Buffer to write the input into (its first n_in entries); a new array if omitted.

    Returns
    -------
    numpy.ndarray
        ``out`` (or the new array of shape (n_in,)).
    """
    n_in = len(features)
    if out is None:
        out = np.empty(n_in)
    out[0] = x_hat[0]
    out[1] = x_hat[1]
    out[PSI_INDEX] = wrap_angle(x_hat[PSI_INDEX]) if wrap_psi else x_hat[PSI_INDEX]
    if n_in == 4:
        out[3] = u_prev
    return out


def wrapped_rows(features: np.ndarray, wrap_psi: bool) -> np.ndarray:
    """A float64 copy of raw input rows (n, n_in) with the ψ̂ column wrapped into [-π, π) if ``wrap_psi``."""
    x = np.array(features, dtype=np.float64, copy=True)
    if wrap_psi:
        x[:, PSI_INDEX] = wrap_angle(x[:, PSI_INDEX])
    return x


# -- evaluation -----------------------------------------------------------------------------------------
def forward(weights: dict[str, Any], features: np.ndarray, clip: bool) -> np.ndarray:
    """The float64 forward pass of the contract on network inputs (ψ̂ as given: see :func:`wrapped_rows`).

    Parameters
    ----------
    weights : dict
        A validated weights object.
    features : numpy.ndarray, shape (n, n_in)
        Network inputs in the order of ``weights["features"]``.
    clip : bool
        Clip to ±u_max (the controller's output); ``False`` gives the raw network output.

    Returns
    -------
    numpy.ndarray, shape (n,)
        u [-].
    """
    x = np.atleast_2d(np.asarray(features, dtype=np.float64))
    z = (x - np.asarray(weights["input_mean"], dtype=np.float64)) / np.asarray(weights["input_std"], dtype=np.float64)
    layers = weights["layers"]
    for i, layer in enumerate(layers):
        z = z @ np.asarray(layer["W"], dtype=np.float64).T + np.asarray(layer["b"], dtype=np.float64)
        if i < len(layers) - 1:
            z = np.tanh(z)
    out = z[:, 0] * float(weights["output_std"]) + float(weights["output_mean"])
    if clip:
        out = np.clip(out, -float(weights["u_max"]), float(weights["u_max"]))
    return out


def folded_layers(weights: dict[str, Any]) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(W, b)`` of every layer with the input scaling folded into the first and the output scaling into the last.

    ``(x − μ)/σ`` into the first layer: ``W z + b = (W / σ) x + (b − (W / σ) μ)``; the output's ``o σ_u + μ_u``
    into the last: ``W σ_u``, ``b σ_u + μ_u``. The folded network maps raw inputs to the unclipped u [-].
    """
    mean = np.asarray(weights["input_mean"], dtype=np.float64)
    std = np.asarray(weights["input_std"], dtype=np.float64)
    out = []
    layers = weights["layers"]
    for i, layer in enumerate(layers):
        W = np.asarray(layer["W"], dtype=np.float64)
        b = np.asarray(layer["b"], dtype=np.float64)
        if i == 0:
            W, b = W / std, b - (W / std) @ mean
        if i == len(layers) - 1:
            W, b = W * float(weights["output_std"]), b * float(weights["output_std"]) + float(weights["output_mean"])
        out.append((W, b))
    return out
