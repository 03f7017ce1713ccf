"""Q15 quantisation of the folded network, as the fixed-point firmware evaluates it, and its bit-exact model.

:func:`quantize_network` turns the float network of ``weights.json`` (its layers with the scalings folded in,
:func:`towkite.policy.network.folded_layers`) into int16 weights with per-layer binary exponents, Q16 biases
and a Q15 tanh table; :func:`mlp_forward_q` evaluates them with the firmware's integer arithmetic (for tests).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from towkite.policy.network import folded_layers

#: Input of the fixed-point network: at most Q20 in int32 (|z| < 2048); a feature whose first-layer weights
#: are all small gets fewer fraction bits (see :func:`quantize_network`).
Q_IN_FRAC = 20
#: Pre-activations enter the tanh table in Q16.
Q_PRE_FRAC = 16
#: Tanh table: entries per unit of the argument and the table's range [0, TANH_Q_RANGE).
TANH_Q_PER_UNIT = 64
TANH_Q_RANGE = 8


def quantize_network(weights: dict[str, Any]) -> dict[str, Any]:
    """Q15 quantization of the folded network, as the fixed-point firmware evaluates it.

    The first layer's weights are quantized column by column: column i gets the fraction bits c_i its own
    largest weight allows, and feature i enters in Q``in_frac[i]`` with
    ``in_frac[i] + c_i = a_frac[0] + w_frac[0]``, so every product lands on the layer's one
    accumulator scale. A feature with a wide raw range but small folded weights (u_prev: ±10, std 4) then
    keeps 15 significant weight bits instead of those left over by θ̂'s large ones.

    Returns
    -------
    dict
        ``W`` (list of int16 arrays), ``w_frac`` (per-layer fraction bits of W; for the first layer those of
        its largest column), ``b_q16`` (int32 biases in Q16), ``a_frac`` (fraction bits of each layer's
        input: Q20 for the first, Q15 after a tanh), ``in_frac`` (fraction bits of each feature, ≤ 20),
        ``tanh_table`` (Q15, :data:`TANH_Q_PER_UNIT` entries per unit over [0, :data:`TANH_Q_RANGE`]).
    """

    def w_frac(m: float) -> int:
        return 15 - max(0, math.ceil(math.log2(m + 1e-12)) if m > 0 else 0)

    Ws, fracs, bs, a_fracs = [], [], [], []
    a_frac = Q_IN_FRAC
    in_frac: list[int] = []
    for W, b in folded_layers(weights):
        m = float(np.max(np.abs(W)))
        frac = w_frac(m)
        if a_frac + frac < Q_PRE_FRAC or a_frac + frac > 62 - 16:
            raise ValueError(f"weights of magnitude {m:g} do not fit the Q15 format")
        if not in_frac:
            col_frac = np.array([w_frac(float(c)) for c in np.max(np.abs(W), axis=0)])
            in_frac = [int(a_frac + frac - c) for c in col_frac]
            Wq = np.clip(np.round(W * 2.0 ** col_frac[None, :]), -32768, 32767).astype(np.int16)
        else:
            Wq = np.clip(np.round(W * 2.0**frac), -32768, 32767).astype(np.int16)
        bq = np.round(b * 2.0**Q_PRE_FRAC)
        if np.any(np.abs(bq) >= 2**31):
            raise ValueError(f"a bias of {np.max(np.abs(b)):g} does not fit Q16 in int32")
        Ws.append(Wq)
        fracs.append(frac)
        bs.append(bq.astype(np.int64))
        a_fracs.append(a_frac)
        a_frac = 15
    n = TANH_Q_PER_UNIT * TANH_Q_RANGE
    table = np.round(np.tanh(np.arange(n + 2) / TANH_Q_PER_UNIT) * 32767.0).astype(np.int64)
    return {"W": Ws, "w_frac": fracs, "b_q16": bs, "a_frac": a_fracs, "in_frac": in_frac, "tanh_table": table}


def mlp_forward_q(weights: dict[str, Any], features: np.ndarray) -> np.ndarray:
    """Bit-exact integer model of the fixed-point firmware network (for tests), feature rows → u."""
    q = quantize_network(weights)
    feats = np.atleast_2d(np.asarray(features, dtype=float))
    # The firmware folds the input mean and std into layer 0; it converts raw feature i to Q(in_frac[i]),
    # truncating, and saturates at ±(2^31 − 1).
    scale = 2.0 ** np.asarray(q["in_frac"], dtype=float)
    a = np.clip(np.trunc(feats.astype(np.float32).astype(float) * scale), -(2**31 - 1), 2**31 - 1).astype(np.int64)
    n_layers = len(q["W"])
    for li in range(n_layers):
        W = q["W"][li].astype(np.int64)
        shift = q["a_frac"][li] + q["w_frac"][li]
        acc = a @ W.T + (q["b_q16"][li] << (shift - Q_PRE_FRAC))
        if li == n_layers - 1:
            out = (acc[:, 0].astype(np.float64) * 2.0 ** -shift)
            break
        s = acc >> (shift - Q_PRE_FRAC)
        a = _tanh_q_table(s, q["tanh_table"])
    return np.clip(out, -float(weights["u_max"]), float(weights["u_max"]))


def _tanh_q_table(s: np.ndarray, table: np.ndarray) -> np.ndarray:
    """The firmware's Q15 tanh of Q16 pre-activations ``s``: the table, linearly interpolated, odd, saturated."""
    sign = np.where(s < 0, -1, 1)
    m = np.abs(s)
    lim = (TANH_Q_PER_UNIT * TANH_Q_RANGE) << (Q_PRE_FRAC - int(math.log2(TANH_Q_PER_UNIT)))
    sh = Q_PRE_FRAC - int(math.log2(TANH_Q_PER_UNIT))
    m = np.minimum(m, lim)
    i = m >> sh
    f = m & ((1 << sh) - 1)
    i = np.minimum(i, TANH_Q_PER_UNIT * TANH_Q_RANGE)
    t = table[i] + (((table[i + 1] - table[i]) * f) >> sh)
    return sign * t
