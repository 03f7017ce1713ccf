"""The trained network as a closed-loop controller: a numpy evaluation of ``weights.json``.

The network, its inputs and its ``weights.json`` contract are defined in :mod:`towkite.policy.network`; this
module evaluates them once per controller call. It imports numpy only (no torch), so the closed loop is not
slowed by torch.
"""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path

import numpy as np

from towkite.policy.network import (
    feature_vector,
    folded_layers,
    forward,
    load_weights,
    validate_weights,
    wrapped_rows,
)
from towkite.sim.control import ControlOutcome, SolveStatus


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
        self._weights = copy.deepcopy(weights)
        self.features: tuple[str, ...] = tuple(weights["features"])
        self.n_in = len(self.features)
        self.wrap_psi = bool(weights["wrap_psi"])
        self.u_max = float(weights["u_max"])
        self._build_fast_path()

    # -- per-call path -------------------------------------------------------------------------
    def _build_fast_path(self) -> None:
        """Augmented matrices ``[W | b]`` of the folded layers, acting on ``[z; 1]``, and their buffers."""
        layers = folded_layers(self._weights)
        self._aug = [np.ascontiguousarray(np.hstack([w, b[:, None]])) for w, b in layers]
        # buffers [activations; 1]: the trailing 1 multiplies the bias column and is never overwritten
        self._x_buf = np.ones(self.n_in + 1)
        bufs = [np.ones(w.shape[0] + 1) for w, _ in layers[:-1]]
        self._hidden = [(a, buf, buf[:-1]) for a, buf in zip(self._aug[:-1], bufs)]
        self._last_row = np.ascontiguousarray(self._aug[-1][0])

    def control(self, x_hat: np.ndarray, u_prev: float) -> ControlOutcome:
        """Input for the estimate ``x_hat = [θ̂, φ̂, ψ̂, Ê0, v̂0]`` (shape (5,)) and the input applied last.

        Returns
        -------
        ControlOutcome
            ``u = clip(N(x̂), -u_max, u_max)``, status ``"ok"``, and the wall time [s].
        """
        t0 = time.perf_counter()
        z = feature_vector(self.features, self.wrap_psi, x_hat, u_prev, self._x_buf)
        for a, buf, head in self._hidden:
            np.dot(a, z, out=head)
            np.tanh(head, out=head)
            z = buf
        u = float(np.dot(self._last_row, z))
        if not math.isfinite(u):
            raise ValueError(f"network output is {u} for the estimate {list(map(float, x_hat))} and u_prev = "
                             f"{u_prev}; a non-finite estimate or a corrupt weights.json")
        u_max = self.u_max
        u = u_max if u > u_max else (-u_max if u < -u_max else u)
        return ControlOutcome(u, SolveStatus.OK, time.perf_counter() - t0)

    def control_bank(self, x_hat: np.ndarray, u_prev: np.ndarray, runs=None) -> np.ndarray:
        """The inputs :meth:`control` returns, for several runs at once and each run's to the bit.

        Parameters
        ----------
        x_hat : numpy.ndarray, shape (R, 5)
            Estimates [θ̂, φ̂, ψ̂, Ê0, v̂0].
        u_prev : numpy.ndarray, shape (R,)
            Inputs applied last [-].
        runs : sequence of int, optional
            The runs' indices, which an error message names (default 0 … R − 1).

        Returns
        -------
        numpy.ndarray, shape (R,)
            u = clip(N(x̂), -u_max, u_max) per run [-].

        Raises
        ------
        ValueError
            If the shapes do not match, or the output of a run is not finite (the message names the run).

        Notes
        -----
        Each layer is numpy's ``matmul`` of the layer's matrix with a stack of vectors, which makes the
        matrix-vector BLAS call of :meth:`control` once per run; a single matrix-matrix product over the runs would
        round differently. ``tests/test_lockstep.py`` compares the two paths bit for bit.
        """
        x_hat = np.asarray(x_hat, dtype=float)
        u_prev = np.asarray(u_prev, dtype=float)
        if x_hat.ndim != 2 or x_hat.shape[1] < 3 or u_prev.shape != (len(x_hat),):
            raise ValueError(f"control_bank takes estimates of shape (R, 5) and u_prev of shape (R,), got "
                             f"{x_hat.shape} and {u_prev.shape}; for one run use control()")
        n = len(x_hat)
        z = np.ones((n, self.n_in + 1))  # [features; 1], as control's buffer
        z[:, :-1] = wrapped_rows(np.column_stack([x_hat[:, :3], u_prev])[:, :self.n_in], self.wrap_psi)
        for a, _, _ in self._hidden:
            head = np.tanh(np.matmul(a, z[:, :, None])[:, :, 0])
            z = np.ones((n, head.shape[1] + 1))
            z[:, :-1] = head
        u = np.matmul(z[:, None, :], self._last_row[:, None])[:, 0, 0]
        bad = np.flatnonzero(~np.isfinite(u))
        if len(bad):
            r = int(bad[0])
            run = r if runs is None else int(runs[r])
            raise ValueError(f"network output is {u[r]} for the estimate {list(map(float, x_hat[r]))} and u_prev = "
                             f"{float(u_prev[r])} (run {run}); a non-finite estimate or a corrupt weights.json")
        return np.minimum(np.maximum(u, -self.u_max), self.u_max)

    # -- batched path --------------------------------------------------------------------------
    def forward(self, features: np.ndarray, clip: bool = True) -> np.ndarray:
        """Network input → output for a batch, the literal weights.json contract.

        Parameters
        ----------
        features : numpy.ndarray, shape (n, n_in) or (n_in,)
            Raw inputs in the order of :attr:`features`; ψ̂ is wrapped into [-π, π) if ``wrap_psi``.
        clip : bool
            Clip to ±u_max (the controller's output); ``False`` gives the raw network output.

        Returns
        -------
        numpy.ndarray, shape (n,), or float for a single row of shape (n_in,)
            u [-].
        """
        x = np.asarray(features, dtype=np.float64)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        if x.ndim != 2 or x.shape[1] != self.n_in:
            raise ValueError(f"features must have shape (n, {self.n_in}) for {list(self.features)}, got {x.shape}")
        out = forward(self._weights, wrapped_rows(x, self.wrap_psi), clip)
        return float(out[0]) if single else out

    def features_of(self, x_hat: np.ndarray, u_prev: float) -> np.ndarray:
        """Network input (shape (n_in,), ψ̂ wrapped if ``wrap_psi``) for an estimate (shape (5,)) and u_prev."""
        return feature_vector(self.features, self.wrap_psi, x_hat, u_prev)
