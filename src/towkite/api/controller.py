"""A trained network as a controller object: :func:`load_controller` reads a model directory or its weights.json."""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from towkite.integrity import check_sums
from towkite.policy.controller import NetworkController
from towkite.policy.network import feature_columns, feature_set_name, validate_weights
from towkite.sim.control import ControlOutcome

#: The file of a model directory that :func:`load_controller` reads.
WEIGHTS_FILE = "weights.json"
#: The ONNX graph beside it (rule ``onnx``), if it was made.
ONNX_FILE = "model.onnx"


@dataclass(frozen=True)
class Controller:
    """A trained network, ready to evaluate and to fly (:func:`towkite.api.fly`).

    Attributes
    ----------
    name : str
        The model's name: its directory, ``results/models/<name>/``.
    weights_path : pathlib.Path
        The weights.json it was read from.
    weights : dict
        Its content (``towkite-mlp-1``, :mod:`towkite.policy.network`), as read.
    sha256 : str
        SHA-256 of the weights.json bytes, the hash a campaign table records for its network.
    features : str
        Feature set: ``"x3"`` = [θ̂, φ̂, wrap(ψ̂)] or ``"x3u"`` = the same plus u_prev.
    network : NetworkController
        The closed loop's evaluation of the weights (:class:`towkite.policy.controller.NetworkController`).

    Notes
    -----
    Calling it gives u [-] for estimates: ``controller([θ̂, φ̂, ψ̂, Ê0, v̂0], u_prev)`` (angles in rad; ψ̂ is wrapped
    into [-π, π) as the controller wraps it; only the first three entries are read), or a stack of them, shape
    (R, 5), with u_prev of shape (R,).
    """

    name: str
    weights_path: Path
    weights: dict[str, Any] = field(repr=False, compare=False)
    sha256: str
    features: str
    network: NetworkController = field(repr=False, compare=False)

    @property
    def columns(self) -> tuple[str, ...]:
        """The network's input columns (campaign-table names), in input order."""
        return feature_columns(self.features)

    @property
    def u_max(self) -> float:
        """The bound of the output, |u| ≤ u_max [-]."""
        return float(self.weights["u_max"])

    @property
    def onnx_path(self) -> Path | None:
        """``model.onnx`` beside the weights (rule ``onnx``), or None if it has not been made."""
        path = self.weights_path.with_name(ONNX_FILE)
        return path if path.is_file() else None

    def control(self, x_hat: np.ndarray, u_prev: float) -> ControlOutcome:
        """One controller call (the protocol of :class:`towkite.sim.control.Controller`).

        Parameters
        ----------
        x_hat : numpy.ndarray, shape (5,)
            Estimate [θ̂, φ̂, ψ̂ [rad], Ê0 [-], v̂0 [m/s]].
        u_prev : float
            Input applied last [-] (read by ``x3u`` networks only).

        Returns
        -------
        ControlOutcome
            u [-], status ``"ok"`` and the wall time [s].
        """
        return self.network.control(np.asarray(x_hat, dtype=float), float(u_prev))

    def __call__(self, x_hat: Any, u_prev: Any = 0.0) -> float | np.ndarray:
        """u [-] for one estimate (shape (3,) to (5,)) or a stack of them (shape (R, 3) to (R, 5)).

        Parameters
        ----------
        x_hat : array_like
            [θ̂, φ̂, ψ̂ [rad] (, Ê0, v̂0)] per estimate.
        u_prev : float or array_like, shape (R,)
            Input applied last [-]; a scalar is used for every estimate of a stack.

        Returns
        -------
        float or numpy.ndarray, shape (R,)
            ``clip(N(x̂), -u_max, u_max)``, the closed loop's input to the bit.
        """
        x = np.asarray(x_hat, dtype=float)
        if x.ndim == 1 and 3 <= x.shape[0] <= 5:
            return self.network.control(x, float(u_prev)).u
        if x.ndim == 2 and 3 <= x.shape[1] <= 5:
            u0 = np.broadcast_to(np.asarray(u_prev, dtype=float), (len(x),))
            return self.network.control_bank(x, np.array(u0))
        raise ValueError(f"{self.name}: estimates must have shape (3,) to (5,), or (R, 3) to (R, 5) for a stack "
                         f"([theta_hat, phi_hat, psi_hat, E0_hat, v0_hat]), got {x.shape}")


def _weights_file(path: Path) -> Path:
    """The weights.json that ``path`` (a model directory or the file itself) names; errors say how to make it."""
    if path.is_dir():
        weights = path / WEIGHTS_FILE
        if not weights.is_file():
            raise FileNotFoundError(f"{path} has no {WEIGHTS_FILE}; train it: snakemake --cores 2 "
                                    f"results/models/{path.name}/{WEIGHTS_FILE}")
        return weights
    if path.is_file():
        return path
    raise FileNotFoundError(f"{path} does not exist; give a model directory results/models/<model>/ or its "
                            f"{WEIGHTS_FILE} (a model is trained by snakemake --cores 2 "
                            f"results/models/<model>/{WEIGHTS_FILE})")


def load_controller(path: str | Path, features: str | None = None) -> Controller:
    """A trained network from its model directory or its weights.json.

    Parameters
    ----------
    path : str or pathlib.Path
        ``results/models/<model>/`` or ``results/models/<model>/weights.json``.
    features : str, optional
        The feature set the caller expects (``"x3"`` or ``"x3u"``); a network on another one is refused.

    Returns
    -------
    Controller
        The network, named after its directory.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist, or a directory has no weights.json (the message gives the command that trains it).
    ValueError
        If the file is not a ``towkite-mlp-1`` weights file, its feature set is not ``features``, or its SHA-256 is
        not the one the ``SHA256SUMS`` beside it lists (:class:`towkite.integrity.ChecksumError`).
    """
    weights_path = _weights_file(Path(path))
    # against the SHA256SUMS rule train writes beside it, when there is one (a hand-made file has none)
    check_sums(weights_path, f"retrain it: snakemake --cores 1 --force {weights_path}")
    data = weights_path.read_bytes()
    try:
        weights = validate_weights(json.loads(data.decode("utf-8")), weights_path)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{weights_path}: not a weights.json ({err}); retrain it: snakemake --cores 1 --force "
                         f"{weights_path}") from None
    got = feature_set_name(weights["features"])
    if features is not None and feature_columns(features) and got != features:
        model = weights_path.parent.name
        raise ValueError(f"{weights_path} is a network on the feature set {got!r} ({', '.join(weights['features'])}), "
                         f"not {features!r}; load it with features={got!r}, or train one on {features!r} "
                         f"(config models.{model}.features: {features})")
    return Controller(name=weights_path.parent.name, weights_path=weights_path, weights=copy.deepcopy(weights),
                      sha256=hashlib.sha256(data).hexdigest(), features=got, network=NetworkController(weights))
