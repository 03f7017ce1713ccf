"""C code generation for the firmware: the EKF from the one CasADi model, the network from ``weights.json``.

Everything the chip runs that depends on the model or on trained numbers is generated here into a
directory of its own (``results/firmware/<model>/``), never into ``firmware/``:

``ekf_model.c`` / ``ekf_model.h``
    CasADi-generated single-precision code of ``ekf_fF`` (transition and exact Jacobian, for tests; the
    linker drops it from the firmware), ``ekf_pred`` (x, P, u) -> (Δx, F P Fᵀ + Q) and ``ekf_upd``
    (P, y − x[:2]) -> (Δx, Joseph-form P⁺). P is stored as its packed lower triangle (15 floats), so it is
    symmetric by construction. ``ekf_pred`` and ``ekf_upd`` are MX functions: the ODE with its analytic
    Jacobian is generated once (``ekf_stage``) and called at the four RK4 stages with the sensitivity
    propagated through them, and the matrix products exploit H = [I 0] and F = [F₁; 0 I] in small loops.
    That is about 3.5 kB of Thumb-2 code where the fully unrolled SX expressions took 9 kB, for about
    25 % more instructions (see :func:`_ekf_pred_mx`).
``ekf_params.h``
    Sizes of the generated functions' work arrays, P0 and t_e.
``nn_config.h``
    Sizes, feature layout and u_max of the network (macros).
``nn_weights.h``
    The float network: ``const float`` weights with the input scaling folded into the first layer and
    the output scaling into the last one, u_max and the feature layout.
``nn_tanh_table.h``
    Q30 cubic pieces of tanh for the float network (integer evaluation, no float library calls).
``nn_weights_q.h``
    The fixed-point network: Q15 int16 weights with per-layer binary exponents, a Q15 tanh table.

The generated C uses ``float`` and the ``*f`` maths functions only; :func:`check_single_precision`
rejects any double-precision maths call left in generated code.

Numerics of the float32 EKF: the firmware (``firmware/src/ekf.c``) keeps x̂ as a two-float sum hi + lo and adds
the generated functions' increments Δx with an error-free two-sum; the innovation is (y − hi) − lo. Stored as
plain floats, the rounding of large angles (the kite loops: |φ̂|, |ψ̂| ≈ 20 rad, ulp 2e-6) drove v0_hat up to
2e-4 m/s from the float64 EKF over 70 s; with the two-float state it stays near 2e-5, the floor of the
float32 measurements (float32 arithmetic in P and in Δx adds < 2e-6). Cost: about 3.7k instructions, 200 B.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any, Sequence

import casadi as ca
import numpy as np

from towkite.artifacts import write_text_atomic
from towkite.sim.ekf import N_AUG, ekf_transition_jacobian
from towkite.model import KiteModel
from towkite.policy.network import WEIGHTS_FORMAT, load_weights, validate_weights

FEATURE_NAMES = ("theta_hat", "phi_hat", "psi_hat", "u_prev")
#: Packed lower triangle, column by column: index of P[i, j] (i >= j).
TRI_INDEX = [(i, j) for j in range(N_AUG) for i in range(j, N_AUG)]
N_TRI = len(TRI_INDEX)

#: Input of the fixed-point network: at most Q20 in int32 (|z| < 2048); a feature whose first-layer weights
#: are all small gets fewer fraction bits (see :func:`quantize_network`).
Q_IN_FRAC = 20
#: Pre-activations enter the tanh table in Q16.
Q_PRE_FRAC = 16
#: Tanh table: entries per unit of the argument and the table's range [0, TANH_Q_RANGE).
TANH_Q_PER_UNIT = 64
TANH_Q_RANGE = 8

_DOUBLE_MATH = ("sin", "cos", "tan", "sqrt", "fabs", "exp", "log", "pow", "atan2", "atan", "asin",
                "acos", "sinh", "cosh", "tanh", "floor", "ceil", "fmin", "fmax", "copysign", "erf")


# ----------------------------------------------------------------------------------------------- EKF

def pack_tri(P: np.ndarray) -> np.ndarray:
    """Pack the lower triangle of a symmetric 5 × 5 matrix column by column, shape (15,)."""
    P = np.asarray(P, dtype=float)
    if P.shape != (N_AUG, N_AUG):
        raise ValueError(f"pack_tri needs a {N_AUG}x{N_AUG} matrix, got shape {P.shape}")
    return np.array([P[i, j] for i, j in TRI_INDEX])


def unpack_tri(p: Sequence[float] | np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_tri`: the symmetric 5 × 5 matrix of a packed lower triangle."""
    p = np.asarray(p, dtype=float).ravel()
    if p.shape != (N_TRI,):
        raise ValueError(f"unpack_tri needs {N_TRI} entries, got {p.shape}")
    P = np.zeros((N_AUG, N_AUG))
    for v, (i, j) in zip(p, TRI_INDEX):
        P[i, j] = P[j, i] = v
    return P


def _sym_from_tri(p: ca.SX) -> ca.SX:
    P = ca.SX.zeros(N_AUG, N_AUG)
    for n, (i, j) in enumerate(TRI_INDEX):
        P[i, j] = p[n]
        P[j, i] = p[n]
    return P


def _tri_of(P: ca.SX) -> ca.SX:
    return ca.vertcat(*[P[i, j] for i, j in TRI_INDEX])


def ekf_functions(model: KiteModel, t_e: float, Q: Sequence[float], R: Sequence[float]) -> list[ca.Function]:
    """The EKF of :class:`towkite.sim.ekf.KiteEKF` as straight-line CasADi functions for code generation.

    Parameters
    ----------
    model : KiteModel
        The one kite model.
    t_e : float
        Filter step [s].
    Q : sequence of float, length 5
        Diagonal of the per-step process-noise covariance.
    R : sequence of float, length 2
        Diagonal of the measurement-noise covariance [rad²].

    Returns
    -------
    list of casadi.Function
        ``ekf_fF(xa[5], u) -> (xa_next[5], F[25], column-major dense)``,
        ``ekf_pred(x[5], p[15], u) -> (Δx[3], p[15])`` with x⁺[:3] = x[:3] + Δx and P⁺ = F P Fᵀ + Q, and
        ``ekf_upd(p[15], e[2]) -> (Δx[5], p[15])`` with the innovation e = y − x[:2], x⁺ = x + Δx and the
        Joseph form P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ. ``p`` is the packed lower triangle
        (:data:`TRI_INDEX`). The state comes out as increments so that the firmware can add them to its
        two-float state (module docstring).
    """
    Q = np.asarray(Q, dtype=float)
    R = np.asarray(R, dtype=float)
    if Q.shape != (N_AUG,) or R.shape != (2,) or np.any(Q <= 0) or np.any(R <= 0):
        raise ValueError(f"EKF Q needs 5 and R 2 positive entries, got Q={Q.tolist()}, R={R.tolist()}")
    fF = ekf_transition_jacobian(model, t_e)
    xa = ca.SX.sym("xa", N_AUG)
    u = ca.SX.sym("u")
    xn, F = fF(xa, u)
    f_fF = ca.Function("ekf_fF", [xa, u], [ca.cse(ca.densify(xn)), ca.cse(ca.densify(ca.vec(F)))],
                       ["xa", "u"], ["xa_next", "F"])

    f_pred = _ekf_pred_mx(model, t_e, Q)

    f_up = _ekf_upd_mx(R)
    return [f_fF, f_pred, f_up]


def _ekf_stage(model: KiteModel) -> ca.Function:
    """One RK4 stage with its sensitivity: ``ekf_stage(xa[5], u, S[15]) -> (f[3], A S_aug [15])``.

    ``f`` is the kite ODE at ``xa``, ``A = ∂f/∂xa`` (3 × 5, analytic) and ``S_aug = [S; 0 I₂]`` with ``S`` the
    3 × 5 top block of a sensitivity ∂x/∂xa₀ (column-major); E0 and v0 are constant, so the bottom block of
    the sensitivity stays ``[0 I₂]``.
    """
    xa = ca.SX.sym("xa", N_AUG)
    u = ca.SX.sym("u")
    S = ca.SX.sym("S", 3, N_AUG)
    f = model.ode(xa[:3], u, xa[3], xa[4])
    A = ca.jacobian(f, xa)
    S_aug = ca.vertcat(S, ca.horzcat(ca.DM.zeros(2, 3), ca.DM.eye(2)))
    out = ca.cse(ca.vertcat(f, ca.vec(ca.mtimes(A, S_aug))))
    return ca.Function("ekf_stage", [xa, u, ca.vec(S)], [out[:3], out[3:]], ["xa", "u", "S"], ["f", "dS"])


def _ekf_pred_mx(model: KiteModel, t_e: float, Q: np.ndarray) -> ca.Function:
    """``ekf_pred(x[5], p[15], u) -> (Δx[3], p⁺[15])``, P⁺ = F P Fᵀ + Q, as a compact MX function.

    ``Δx`` is the RK4 increment of the angles, x⁺[:3] = x[:3] + Δx (E0 and v0 do not move); the firmware adds it
    to its two-float state (see the module docstring), so the function returns the increment, not x⁺.

    The RK4 step over ``t_e`` (one step, the tableau of :meth:`KiteModel.rk4_step` as used by
    :func:`towkite.sim.ekf.ekf_transition`) is propagated together with its sensitivity (the variational
    equations through the same stages), which is exactly the analytic Jacobian F = ∂f_d/∂xa of the discrete
    map. The ODE and its Jacobian are generated once (:func:`_ekf_stage`) and called at the four stages, and
    F P Fᵀ uses the block structure F = [F₁; 0 I₂]: G = F₁ P, P⁺₁₁ = G F₁ᵀ, P⁺₁₂ = G[:, 3:5], P⁺₂₂ = P₂₂.
    Generated code is about a third of the straight-line SX version's (which differentiated the unrolled
    RK4 and expanded the products entry by entry).
    """
    from towkite.sim.ekf import EKF_RK4_SUBSTEPS

    if EKF_RK4_SUBSTEPS != 1:
        raise NotImplementedError("the compact EKF prediction assumes one RK4 step per t_e")
    stage = _ekf_stage(model)
    x = ca.MX.sym("x", N_AUG)
    p = ca.MX.sym("p", N_TRI)
    u = ca.MX.sym("u")
    h = float(t_e)
    S0 = ca.vec(ca.DM(np.hstack([np.eye(3), np.zeros((3, 2))])))
    x3, th = x[:3], x[3:]
    k1, d1 = stage(x, u, S0)
    k2, d2 = stage(ca.vertcat(x3 + h / 2 * k1, th), u, S0 + h / 2 * d1)
    k3, d3 = stage(ca.vertcat(x3 + h / 2 * k2, th), u, S0 + h / 2 * d2)
    k4, d4 = stage(ca.vertcat(x3 + h * k3, th), u, S0 + h * d3)
    dx = h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    F1 = ca.reshape(S0 + h / 6 * (d1 + 2 * d2 + 2 * d3 + d4), 3, N_AUG)
    full = [TRI_INDEX.index((max(i, j), min(i, j))) for j in range(N_AUG) for i in range(N_AUG)]
    P = ca.reshape(p[full], N_AUG, N_AUG)
    G = ca.mtimes(F1, P)
    P11 = ca.mtimes(G, F1.T)
    Pn = ca.blockcat([[P11, G[:, 3:]], [G[:, 3:].T, P[3:, 3:]]]) + ca.diag(ca.DM(Q))
    pn = ca.vec(Pn)[[i + N_AUG * j for i, j in TRI_INDEX]]
    return ca.Function("ekf_pred", [x, p, u], [dx, pn], ["x", "p", "u"], ["dx", "p_next"])


def _ekf_upd_mx(R: np.ndarray) -> ca.Function:
    """``ekf_upd(p[15], e[2]) -> (Δx[5], p⁺[15])``: the Joseph-form update as a compact MX function.

    ``e = y − x[:2]`` is the innovation [rad], which the firmware forms from its two-float state (see the module
    docstring), and x⁺ = x + Δx. With H = [I₂ 0]: S = P[:2, :2] + R, K = P[:, :2] S⁻¹ (2 × 2 inverse in closed
    form), Δx = K e, and P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ evaluated, for any K exactly, as
    M − (M Hᵀ − K R) Kᵀ with M = (I − K H) P = P − K P[:2, :].
    """
    p = ca.MX.sym("p", N_TRI)
    e = ca.MX.sym("e", 2)
    full = [TRI_INDEX.index((max(i, j), min(i, j))) for j in range(N_AUG) for i in range(N_AUG)]
    P = ca.reshape(p[full], N_AUG, N_AUG)
    s00, s01, s11 = P[0, 0] + float(R[0]), P[1, 0], P[1, 1] + float(R[1])
    det = s00 * s11 - s01 * s01
    S_inv = ca.vertcat(ca.horzcat(s11, -s01), ca.horzcat(-s01, s00)) / det
    PHt = P[:, :2]
    K = ca.mtimes(PHt, S_inv)
    dx = ca.mtimes(K, e)
    M = P - ca.mtimes(K, PHt.T)
    C = M[:, :2] - ca.mtimes(K, ca.diag(ca.DM(R)))
    P_up = M - ca.mtimes(C, K.T)
    pn = ca.vec(P_up)[[i + N_AUG * j for i, j in TRI_INDEX]]
    return ca.Function("ekf_upd", [p, e], [dx, pn], ["p", "e"], ["dx", "p_next"])


def to_single_precision(code: str) -> str:
    """Rewrite double-precision maths calls of CasADi-generated C into their ``float`` versions."""
    pattern = re.compile(r"(?<![\w.])(" + "|".join(_DOUBLE_MATH) + r")\s*\(")
    return pattern.sub(lambda m: m.group(1) + "f(", code)


def check_single_precision(code: str, name: str = "generated code") -> None:
    """Raise ``ValueError`` if ``code`` calls a double-precision maths function or declares a double."""
    pattern = re.compile(r"(?<![\w.])(" + "|".join(_DOUBLE_MATH) + r")\s*\(")
    hits = sorted(set(pattern.findall(code)))
    if hits:
        raise ValueError(f"{name} still calls double-precision maths: {hits}")
    if re.search(r"\bdouble\b", code):
        raise ValueError(f"{name} declares a double")


def generate_ekf(out_dir: Path | str, model: KiteModel, t_e: float, Q: Sequence[float],
                 R: Sequence[float], P0: Sequence[float]) -> list[Path]:
    """Write ``ekf_model.c``, ``ekf_model.h`` and ``ekf_params.h`` into ``out_dir``.

    Parameters
    ----------
    out_dir : path
        Directory of the generated sources (created).
    model, t_e, Q, R
        As in :func:`ekf_functions`.
    P0 : sequence of float, length 5
        Diagonal of the initial estimate covariance.

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    P0 = np.asarray(P0, dtype=float)
    if P0.shape != (N_AUG,) or np.any(P0 <= 0):
        raise ValueError(f"EKF P0 needs 5 positive entries, got {P0.tolist()}")
    funcs = ekf_functions(model, t_e, Q, R)
    cg = ca.CodeGenerator("ekf_model.c", {"casadi_real": "float", "casadi_int": "int", "with_header": True,
                                          "with_export": False, "verbose": False})
    for f in funcs:
        cg.add(f)
    tmp = out_dir / "_casadi"
    tmp.mkdir(exist_ok=True)
    cg.generate(str(tmp) + "/")
    written = []
    for name in ("ekf_model.c", "ekf_model.h"):
        code = to_single_precision((tmp / name).read_text())
        check_single_precision(code, name)
        write_text_atomic(code, out_dir / name)
        (tmp / name).unlink()
        written.append(out_dir / name)
    tmp.rmdir()

    lines = [
        "/* Generated by towkite.embedded.codegen.generate_ekf: do not edit. */",
        "#ifndef EKF_PARAMS_H", "#define EKF_PARAMS_H", "",
        f"#define EKF_N_AUG {N_AUG}", f"#define EKF_N_TRI {N_TRI}",
        f"#define EKF_T_E {_c_float(t_e)}",
    ]
    for f in funcs:
        up = f.name().upper()
        lines += [f"#define {up}_SZ_ARG {f.sz_arg()}", f"#define {up}_SZ_RES {f.sz_res()}",
                  f"#define {up}_SZ_IW {max(f.sz_iw(), 1)}", f"#define {up}_SZ_W {max(f.sz_w(), 1)}"]
    lines += ["", "/* Packed lower triangle of P0 (column by column). */",
              f"#define EKF_P0_TRI {{{', '.join(_c_float(v) for v in pack_tri(np.diag(P0)))}}}",
              "", "#endif", ""]
    write_text_atomic("\n".join(lines), out_dir / "ekf_params.h")
    written.append(out_dir / "ekf_params.h")
    return written


# ------------------------------------------------------------------------------------------- network

def random_weights(n_hidden_layers: int = 6, width: int = 10, with_u_prev: bool = False,
                   seed: int = 0) -> dict[str, Any]:
    """A ``towkite-mlp-1`` network with random (Xavier-like) weights, for tests and benchmarks."""
    rng = np.random.default_rng(seed)
    feats = list(FEATURE_NAMES[:4] if with_u_prev else FEATURE_NAMES[:3])
    dims = [len(feats)] + [width] * n_hidden_layers + [1]
    layers = []
    for a, b in zip(dims[:-1], dims[1:]):
        layers.append({"W": (rng.normal(size=(b, a)) * math.sqrt(2.0 / (a + b)) * 1.5).tolist(),
                       "b": (rng.normal(size=b) * 0.3).tolist()})
    mean = [0.9, 0.0, 0.0, 0.0][: len(feats)]
    std = [0.2, 0.4, 1.8, 4.0][: len(feats)]
    return {"format": WEIGHTS_FORMAT, "features": feats, "wrap_psi": True, "activation": "tanh",
            "input_mean": mean, "input_std": std, "output_mean": 0.3, "output_std": 4.0, "u_max": 10.0,
            "layers": layers}


def network_features(weights: dict[str, Any], x_hat: np.ndarray, u_prev: np.ndarray | float) -> np.ndarray:
    """Network input rows from estimates ``x_hat`` (…, ≥3) and ``u_prev`` (…), ψ̂ wrapped if asked."""
    x_hat = np.atleast_2d(np.asarray(x_hat, dtype=float))
    feats = x_hat[:, :3].copy()
    if weights.get("wrap_psi", True):
        feats[:, 2] = (feats[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
    if len(weights["features"]) == 4:
        feats = np.column_stack([feats, np.broadcast_to(np.asarray(u_prev, dtype=float), (feats.shape[0],))])
    return feats


def mlp_forward(weights: dict[str, Any], features: np.ndarray) -> np.ndarray:
    """Float64 reference of the network on feature rows (N, n_in) → u (N,), clipped to ±u_max."""
    z = (np.atleast_2d(np.asarray(features, dtype=float)) - np.asarray(weights["input_mean"])) / np.asarray(
        weights["input_std"])
    layers = weights["layers"]
    for i, layer in enumerate(layers):
        z = z @ np.asarray(layer["W"], dtype=float).T + np.asarray(layer["b"], dtype=float)
        if i < len(layers) - 1:
            z = np.tanh(z)
    out = z[:, 0] * float(weights["output_std"]) + float(weights["output_mean"])
    return np.clip(out, -float(weights["u_max"]), float(weights["u_max"]))


def folded_layers(weights: dict[str, Any]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Layers with the input scaling folded into the first and the output scaling into the last."""
    mean = np.asarray(weights["input_mean"], dtype=float)
    std = np.asarray(weights["input_std"], dtype=float)
    out = []
    layers = weights["layers"]
    for i, layer in enumerate(layers):
        W = np.asarray(layer["W"], dtype=float)
        b = np.asarray(layer["b"], dtype=float)
        if i == 0:
            W, b = W / std, b - (W / std) @ mean
        if i == len(layers) - 1:
            W, b = W * float(weights["output_std"]), b * float(weights["output_std"]) + float(weights["output_mean"])
        out.append((W, b))
    return out


def _c_float(v: float) -> str:
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"cannot write a non-finite constant {v!r}")
    s = repr(float(np.float32(v)))
    if "e" not in s and "." not in s:
        s += ".0"
    return s + "f"


def _c_array(ctype: str, name: str, values: Sequence, fmt=str) -> str:
    vals = [fmt(v) for v in values]
    rows = [", ".join(vals[i:i + 8]) for i in range(0, len(vals), 8)]
    return f"static const {ctype} {name}[{len(vals)}] = {{\n    " + ",\n    ".join(rows) + "\n};"


def write_network_config(weights: dict[str, Any], path: Path | str) -> Path:
    """Write ``nn_config.h``: the network's sizes, feature layout and u_max as macros (no arrays)."""
    validate_weights(weights)
    dims = [len(weights["features"])] + [len(layer["b"]) for layer in weights["layers"]]
    lines = [
        f"/* Generated by towkite.embedded.codegen from a {WEIGHTS_FORMAT} network: do not edit. */",
        "#ifndef NN_CONFIG_H", "#define NN_CONFIG_H", "",
        f"#define NN_N_IN {dims[0]}",
        f"#define NN_N_LAYERS {len(weights['layers'])}",
        f"#define NN_MAX_WIDTH {max(dims)}",
        f"#define NN_USE_U_PREV {1 if dims[0] == 4 else 0}",
        f"#define NN_WRAP_PSI {1 if weights.get('wrap_psi', True) else 0}",
        f"#define NN_U_MAX {_c_float(weights['u_max'])}",
        f"#define NN_DIMS {{{', '.join(str(d) for d in dims)}}}",
        "", "#endif", "",
    ]
    path = Path(path)
    write_text_atomic("\n".join(lines), path)
    return path


def _network_common(weights: dict[str, Any], guard: str) -> list[str]:
    return [
        f"/* Generated by towkite.embedded.codegen from a {WEIGHTS_FORMAT} network: do not edit. */",
        f"#ifndef {guard}", f"#define {guard}", "", "#include <stdint.h>", '#include "nn_config.h"', "",
        "static const uint8_t nn_dims[NN_N_LAYERS + 1] = NN_DIMS;",
    ]


#: Float network's tanh: cubic pieces on [0, TANH_F_RANGE) with TANH_F_PIECES_PER_UNIT pieces per unit,
#: coefficients in Q30, evaluated in integer arithmetic (error about 3e-7).
TANH_F_PIECES_PER_UNIT = 8
TANH_F_RANGE = 8


def tanh_pieces() -> np.ndarray:
    """Q30 coefficients (c0, c1, c2, c3) of tanh(a + f h) ≈ Σ c_i fⁱ, f ∈ [0, 1), per piece (n, 4)."""
    h = 1.0 / TANH_F_PIECES_PER_UNIT
    nodes = np.cos((2 * np.arange(4) + 1) / 8 * np.pi) * 0.5 + 0.5  # Chebyshev nodes on [0, 1]
    rows = []
    for s in range(TANH_F_PIECES_PER_UNIT * TANH_F_RANGE):
        c = np.polyfit(nodes, np.tanh(s * h + nodes * h), 3)[::-1]
        rows.append(np.round(c * 2.0**30))
    return np.array(rows, dtype=np.int64)


def tanh_pieces_eval(x: np.ndarray) -> np.ndarray:
    """Float64 model of the firmware's piecewise-cubic tanh (for tests)."""
    C = tanh_pieces().astype(float) / 2.0**30
    ax = np.minimum(np.abs(np.asarray(x, dtype=float)), TANH_F_RANGE - 1e-9)
    t = ax * TANH_F_PIECES_PER_UNIT
    i = np.floor(t).astype(int)
    f = t - i
    c = C[i]
    return np.sign(x) * (c[:, 0] + f * (c[:, 1] + f * (c[:, 2] + f * c[:, 3])))


def write_tanh_header(path: Path | str) -> Path:
    """Write ``nn_tanh_table.h``: the Q30 cubic pieces of the float network's tanh."""
    C = tanh_pieces()
    lines = ["/* Generated by towkite.embedded.codegen.write_tanh_header: do not edit. */",
             "#ifndef NN_TANH_TABLE_H", "#define NN_TANH_TABLE_H", "", "#include <stdint.h>", "",
             f"#define TANH_PIECES_LOG2 {int(math.log2(TANH_F_PIECES_PER_UNIT))}",
             f"#define TANH_N_PIECES {len(C)}",
             "/* c0, c1, c2, c3 of each piece, Q30. */",
             _c_array("int32_t", "tanh_pieces", C.ravel().tolist()),
             f"#define TANH_AT_RANGE_BITS 0x{np.float32(np.tanh(TANH_F_RANGE)).view(np.uint32):08x}u",
             "", "#endif", ""]
    path = Path(path)
    write_text_atomic("\n".join(lines), path)
    return path


def write_network_header(weights: dict[str, Any], path: Path | str) -> Path:
    """Write the float network header ``nn_weights.h`` (scalings folded into the first/last layer)."""
    validate_weights(weights)
    lines = _network_common(weights, "NN_WEIGHTS_H")
    W_all, b_all = [], []
    for W, b in folded_layers(weights):
        W_all += W.ravel().tolist()
        b_all += b.tolist()
    lines += ["/* Row-major W (out x in) of every layer, one after the other. */",
              _c_array("float", "nn_W", W_all, _c_float),
              _c_array("float", "nn_b", b_all, _c_float), "", "#endif", ""]
    path = Path(path)
    write_text_atomic("\n".join(lines), path)
    return path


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


def _q_layer_macros(q: dict[str, Any]) -> list[str]:
    """Lines of the ``NNQ_LAYERS`` macro of :func:`write_network_q_header`."""
    out, w_off, b_off, n = [], 0, 0, len(q["W"])
    for li, W in enumerate(q["W"]):
        n_out, n_in = W.shape
        down = q["a_frac"][li] + q["w_frac"][li] - Q_PRE_FRAC
        if li < n - 1:
            out.append(f"    NNQ_HIDDEN({n_in}, {n_out}, {w_off}, {b_off}, {down}) \\")
        else:
            out.append(f"    NNQ_OUTPUT({n_in}, {w_off}, {b_off}, {down})")
        w_off += W.size
        b_off += n_out
    return out


def write_network_q_header(weights: dict[str, Any], path: Path | str) -> Path:
    """Write the fixed-point network header ``nn_weights_q.h`` (see :func:`quantize_network`)."""
    validate_weights(weights)
    q = quantize_network(weights)
    lines = _network_common(weights, "NN_WEIGHTS_Q_H")
    lines += ["/* Fraction bits of each feature's int32 input (at most 20; see towkite.embedded.codegen.quantize_network). */",
              _c_array("uint8_t", "nnq_in_frac", q["in_frac"]),
              f"#define NNQ_PRE_FRAC {Q_PRE_FRAC}",
              f"#define NNQ_TANH_PER_UNIT_LOG2 {int(math.log2(TANH_Q_PER_UNIT))}",
              f"#define NNQ_TANH_N {TANH_Q_PER_UNIT * TANH_Q_RANGE}",
              _c_array("int16_t", "nnq_W", np.concatenate([W.ravel() for W in q["W"]]).tolist()),
              _c_array("int32_t", "nnq_b", np.concatenate(q["b_q16"]).tolist()),
              "/* Scale of the last layer's accumulator: 2^-(a_frac + w_frac). */",
              f"#define NNQ_OUT_SCALE {_c_float(2.0 ** -(q['a_frac'][-1] + q['w_frac'][-1]))}",
              "/* The layers with compile-time sizes and shifts (offsets into nnq_W and nnq_b), so the firmware's",
              " * loops unroll and its 64-bit shifts are by constants: NNQ_HIDDEN(n_in, n_out, w_off, b_off, down)",
              " * for each hidden layer, NNQ_OUTPUT(n_in, w_off, b_off, down) for the linear output. */",
              "#define NNQ_LAYERS \\", *_q_layer_macros(q), "",
              _c_array("int16_t", "nnq_tanh", q["tanh_table"].tolist()), "", "#endif", ""]
    path = Path(path)
    write_text_atomic("\n".join(lines), path)
    return path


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


def generate(weights_path: Path | str, out_dir: Path | str, model: KiteModel, t_e: float,
             Q: Sequence[float], R: Sequence[float], P0: Sequence[float]) -> list[Path]:
    """Generate every firmware header and source of one network into ``out_dir``."""
    weights = load_weights(weights_path)
    out_dir = Path(out_dir)
    files = generate_ekf(out_dir, model, t_e, Q, R, P0)
    files.append(write_network_config(weights, out_dir / "nn_config.h"))
    files.append(write_network_header(weights, out_dir / "nn_weights.h"))
    files.append(write_tanh_header(out_dir / "nn_tanh_table.h"))
    files.append(write_network_q_header(weights, out_dir / "nn_weights_q.h"))
    return files
