"""C code generation of the EKF from the one CasADi model (single precision).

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

The generated C uses ``float`` and the ``*f`` maths functions only; :func:`check_single_precision`
rejects any double-precision maths call left in generated code.

Numerics of the float32 EKF: the firmware (``firmware/src/ekf.c``) keeps x̂ as a two-float sum hi + lo and adds
the generated functions' increments Δx with an error-free two-sum; the innovation is (y − hi) − lo. Stored as
plain floats, the rounding of large angles (the kite loops: |φ̂|, |ψ̂| ≈ 20 rad, ulp 2e-6) drove v0_hat up to
2e-4 m/s from the float64 EKF over 70 s; with the two-float state it stays near 2e-5, the floor of the
float32 measurements (float32 arithmetic in P and in Δx adds < 2e-6). Cost: about 3.7k instructions, 200 B.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import casadi as ca
import numpy as np

from towkite.artifacts import write_text_atomic
from towkite.embedded.c_text import c_float
from towkite.model import KiteModel
from towkite.sim.ekf import EKF_RK4_SUBSTEPS, N_AUG, ekf_transition_jacobian

#: Packed lower triangle, column by column: index of P[i, j] (i >= j).
TRI_INDEX = [(i, j) for j in range(N_AUG) for i in range(j, N_AUG)]
N_TRI = len(TRI_INDEX)

#: C maths functions whose double-precision calls :func:`to_single_precision` rewrites to their ``*f`` versions.
_DOUBLE_MATH = ("sin", "cos", "tan", "sqrt", "fabs", "exp", "log", "pow", "atan2", "atan", "asin",
                "acos", "sinh", "cosh", "tanh", "floor", "ceil", "fmin", "fmax", "copysign", "erf")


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
        "/* Generated by towkite.embedded.ekf_codegen.generate_ekf: do not edit. */",
        "#ifndef EKF_PARAMS_H", "#define EKF_PARAMS_H", "",
        f"#define EKF_N_AUG {N_AUG}", f"#define EKF_N_TRI {N_TRI}",
        f"#define EKF_T_E {c_float(t_e)}",
    ]
    for f in funcs:
        up = f.name().upper()
        lines += [f"#define {up}_SZ_ARG {f.sz_arg()}", f"#define {up}_SZ_RES {f.sz_res()}",
                  f"#define {up}_SZ_IW {max(f.sz_iw(), 1)}", f"#define {up}_SZ_W {max(f.sz_w(), 1)}"]
    lines += ["", "/* Packed lower triangle of P0 (column by column). */",
              f"#define EKF_P0_TRI {{{', '.join(c_float(v) for v in pack_tri(np.diag(P0)))}}}",
              "", "#endif", ""]
    write_text_atomic("\n".join(lines), out_dir / "ekf_params.h")
    written.append(out_dir / "ekf_params.h")
    return written
