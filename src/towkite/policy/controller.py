"""The trained network as a closed-loop controller: a plain numpy forward pass from ``weights.json``.

``weights.json`` (format ``towkite-mlp-1``) is also the input of the firmware C generator; its layout is a
contract, checked by :func:`validate_weights`::

    {"format": "towkite-mlp-1", "features": ["theta_hat", "phi_hat", "psi_hat"(, "u_prev")],
     "wrap_psi": true, "activation": "tanh", "input_mean": [..], "input_std": [..],
     "output_mean": float, "output_std": float, "u_max": 10.0,
     "layers": [{"W": [[..]] (out x in, row-major), "b": [..]}, ...]}   # the last layer is linear

Forward: ``z = (x - input_mean) / input_std``; hidden ``z = tanh(W z + b)``; output ``o = W z + b``;
``u = clip(o * output_std + output_mean, -u_max, u_max)``. With ``wrap_psi``, ψ̂ is wrapped into [-π, π)
first. This module imports numpy only (no torch), so the closed loop is not slowed by torch.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from towkite.sim.control import ControlOutcome

#: Value of the ``format`` key of weights.json.
WEIGHTS_FORMAT = "towkite-mlp-1"

#: Allowed feature lists (DESIGN §1 "NN input"); kept in step with ``towkite.policy.dataset.FEATURE_SETS``.
_FEATURE_LISTS = (
    ["theta_hat", "phi_hat", "psi_hat"],
    ["theta_hat", "phi_hat", "psi_hat", "u_prev"],
)

_TWO_PI = 2.0 * math.pi


def _retrain_hint(path: str | Path) -> str:
    name = Path(path).parent.name or "<name>"
    return f"retrain with `snakemake --cores 1 --force results/models/{name}/weights.json`"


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
    if weights["features"] not in _FEATURE_LISTS:
        raise bad(f"features {weights['features']!r} is none of {_FEATURE_LISTS}")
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


class NetworkController:
    """Controller (protocol of ``towkite.sim.control``) evaluating the exported network.

    Parameters
    ----------
    weights : dict or str or pathlib.Path
        A decoded weights.json or its path.

    Notes
    -----
    :meth:`control` uses a per-call path with preallocated buffers and the biases folded into augmented
    weight matrices (the input and output scalings folded into the first and last layer). It agrees with
    the literal contract of :meth:`forward` to rounding (about 1e-14).
    """

    def __init__(self, weights: dict | str | Path) -> None:
        if isinstance(weights, (str, Path)):
            weights = load_weights(weights)
        else:
            validate_weights(weights, "<weights dict>")
        self.features: tuple[str, ...] = tuple(weights["features"])
        self.n_in = len(self.features)
        self.wrap_psi = bool(weights["wrap_psi"])
        self.u_max = float(weights["u_max"])
        self._mean = np.asarray(weights["input_mean"], dtype=np.float64)
        self._std = np.asarray(weights["input_std"], dtype=np.float64)
        self._out_mean = float(weights["output_mean"])
        self._out_std = float(weights["output_std"])
        self._w = [np.ascontiguousarray(layer["W"], dtype=np.float64) for layer in weights["layers"]]
        self._b = [np.asarray(layer["b"], dtype=np.float64) for layer in weights["layers"]]
        self._build_fast_path()

    # -- per-call path -------------------------------------------------------------------------
    def _build_fast_path(self) -> None:
        """Augmented matrices ``[W | b]`` acting on ``[z; 1]`` with the scalings folded in."""
        ws = [w.copy() for w in self._w]
        bs = [b.copy() for b in self._b]
        # z = (x - mean) / std  =>  W z + b = (W / std) x + (b - (W / std) mean)
        ws[0] = ws[0] / self._std
        bs[0] = bs[0] - ws[0] @ self._mean
        ws[-1] = ws[-1] * self._out_std
        bs[-1] = bs[-1] * self._out_std + self._out_mean
        self._aug = [np.ascontiguousarray(np.hstack([w, b[:, None]])) for w, b in zip(ws, bs)]
        # buffers [activations; 1]: the trailing 1 multiplies the bias column and is never overwritten
        self._x_buf = np.ones(self.n_in + 1)
        bufs = [np.ones(w.shape[0] + 1) for w in ws[:-1]]
        self._hidden = [(a, buf, buf[:-1]) for a, buf in zip(self._aug[:-1], bufs)]
        self._last_row = np.ascontiguousarray(self._aug[-1][0])
        self._with_u_prev = self.n_in == 4

    def control(self, x_hat: np.ndarray, u_prev: float) -> ControlOutcome:
        """Input for the estimate ``x_hat = [θ̂, φ̂, ψ̂, Ê0, v̂0]`` (shape (5,)) and the input applied last.

        Returns
        -------
        ControlOutcome
            ``u = clip(N(x̂), -u_max, u_max)``, status ``"ok"``, and the wall time [s].
        """
        t0 = time.perf_counter()
        x = self._x_buf
        x[0] = x_hat[0]
        x[1] = x_hat[1]
        psi = float(x_hat[2])
        x[2] = (psi + math.pi) % _TWO_PI - math.pi if self.wrap_psi else psi
        if self._with_u_prev:
            x[3] = u_prev
        z = x
        for a, buf, head in self._hidden:
            np.dot(a, z, out=head)
            np.tanh(head, out=head)
            z = buf
        u = float(np.dot(self._last_row, z))
        if not math.isfinite(u):
            raise ValueError(f"network output is {u} for the estimate {list(map(float, x_hat))} and u_prev = {u_prev}; "
                             "a non-finite estimate or a corrupt weights.json")
        u_max = self.u_max
        u = u_max if u > u_max else (-u_max if u < -u_max else u)
        return ControlOutcome(u, "ok", time.perf_counter() - t0)

    # -- batched path --------------------------------------------------------------------------
    def forward(self, features: np.ndarray, clip: bool = True) -> np.ndarray:
        """Network input → output for a batch, the literal weights.json contract.

        Parameters
        ----------
        features : numpy.ndarray, shape (n, n_in) or (n_in,)
            Rows in the order of :attr:`features`; ψ̂ is wrapped if ``wrap_psi`` (idempotent).
        clip : bool
            Clip to ±u_max (the controller's output); ``False`` gives the raw network output.

        Returns
        -------
        numpy.ndarray, shape (n,), or float for a single row of shape (n_in,)
            u [-].
        """
        x = np.array(features, dtype=np.float64, copy=True)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        if x.ndim != 2 or x.shape[1] != self.n_in:
            raise ValueError(f"features must have shape (n, {self.n_in}) for {list(self.features)}, got {x.shape}")
        if self.wrap_psi:
            x[:, 2] = (x[:, 2] + np.pi) % _TWO_PI - np.pi
        z = (x - self._mean) / self._std
        for w, b in zip(self._w[:-1], self._b[:-1]):
            z = np.tanh(z @ w.T + b)
        out = (z @ self._w[-1].T + self._b[-1])[:, 0] * self._out_std + self._out_mean
        if clip:
            out = np.clip(out, -self.u_max, self.u_max)
        return float(out[0]) if single else out

    def features_of(self, x_hat: np.ndarray, u_prev: float) -> np.ndarray:
        """Network input (shape (n_in,)) for an estimate (shape (5,)) and the input applied last."""
        x = [x_hat[0], x_hat[1], x_hat[2], u_prev][: self.n_in]
        return np.asarray(x, dtype=np.float64)
