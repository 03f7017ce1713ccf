"""Compiled exact derivatives of the multi-stage NLP, assembled from tiny per-stage SX blocks.

The NLP of :mod:`towkite.nmpc` is stage-wise: stage k's constraints and cost depend only on
``z_k = [X_k, U_k]`` (24 values) and, linearly through the gap-closing constraint, on ``X_{k+1}``.
So every derivative the interior-point solver needs is a block-diagonal (Hessian) or block-banded
(Jacobian) assembly of per-stage blocks:

* ``stage0``: constraints of stage 0 (gap, initial condition, non-anticipativity, path; 39 rows),
* ``stage``: the generic stage k = 1 … N−1 (gap, path; 20 rows), mapped over the horizon,
* ``terminal``: the thrust term at X_N.

Each block has an SX function for its values, its Jacobian nonzeros, its cost gradient and its
stage-Lagrangian gradient and Hessian nonzeros (each small). MX functions ``nlp``, ``nlp_f``,
``nlp_g``, ``nlp_grad_f``, ``nlp_jac_g`` and ``nlp_hess_l`` map them over the horizon and scatter
their nonzeros into the global sparse matrices (one gather of nonzeros plus a sparsity cast each).
These six functions are code-generated into one small C file (the mapped stage functions become
loops), compiled once into a shared library and cached in a user folder keyed on the SHA-256 of
the C source, so any change of the formulation compiles a new library and an unchanged one is
reused by every process. ``nlpsol`` is then given ``external("nlp", lib)``: CasADi's
``External::factory`` loads the derivative functions from the same library by their canonical
names (``nlp_jac_g(x, p) -> (g, jac_g_x)``, ``nlp_hess_l(x, p, lam_f, lam_g) -> (grad_gamma_x,
hess_gamma_x_x)``, …) instead of differentiating the NLP itself.

Cache folder: ``$TOWKITE_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/towkite`` or
``~/.cache/towkite``; one sub-folder per source hash holding ``nlp.c`` and ``nlp.so``. The library
is written to a temporary name and renamed atomically, so concurrent jobs never load a partial file.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

#: Functions of the generated library (and the names nlpsol's factory asks for).
NLP_FUNCTIONS = ("nlp", "nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")

#: Compiler flags: -O2 keeps the compile of the N = 80 library to a few seconds.
CFLAGS = ("-O2", "-fPIC", "-shared", "-fno-math-errno")

#: Number of libraries compiled by this process (tests check that a second construction reuses the cache).
COMPILE_COUNT = 0


def cache_dir() -> Path:
    """Root of the compiled-library cache (``$TOWKITE_CACHE_DIR``, else the user cache folder)."""
    env = os.environ.get("TOWKITE_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "towkite"


def compiler() -> str | None:
    """The C compiler used (``$CC``, else gcc, else cc), or None if none is installed."""
    for cand in (os.environ.get("CC"), "gcc", "cc"):
        if cand and shutil.which(cand):
            return cand
    return None


@dataclass
class CompiledNLP:
    """A compiled NLP library.

    Attributes
    ----------
    path : pathlib.Path
        The shared library.
    key : str
        SHA-256 of the generated C source (the cache key).
    compiled : bool
        Whether this call compiled it (False: loaded from the cache).
    codegen_s, compile_s : float
        Wall time of code generation and of the compiler [s] (0 when loaded from the cache).
    source_bytes : int
        Size of the generated C source.
    """

    path: Path
    key: str
    compiled: bool
    codegen_s: float
    compile_s: float
    source_bytes: int

    def function(self, name: str = "nlp") -> ca.Function:
        """Load one function of the library."""
        return ca.external(name, str(self.path))


def _nz_triplets(sp: ca.Sparsity) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the nonzeros of ``sp`` in CasADi's (column-major) order."""
    row, col = sp.get_triplet()
    return np.asarray(row, dtype=np.int64), np.asarray(col, dtype=np.int64)


def _scatter(n_row: int, n_col: int, blocks: list[tuple[ca.Sparsity, int, int, int]],
             n_source: int) -> tuple[ca.Sparsity, np.ndarray]:
    """Global sparsity of a block assembly and, per global nonzero, its index into the source vector.

    ``blocks`` lists (local sparsity, row offset, column offset, offset of its nonzeros in the source).
    """
    rows, cols, src = [], [], []
    for sp, r0, c0, s0 in blocks:
        r, c = _nz_triplets(sp)
        rows.append(r + r0)
        cols.append(c + c0)
        src.append(s0 + np.arange(sp.nnz()))
    rows_a, cols_a, src_a = np.concatenate(rows), np.concatenate(cols), np.concatenate(src)
    order = np.lexsort((rows_a, cols_a))
    rows_a, cols_a, src_a = rows_a[order], cols_a[order], src_a[order]
    if len(rows_a) > 1:
        dup = (np.diff(rows_a) == 0) & (np.diff(cols_a) == 0)
        if np.any(dup):
            raise ValueError("overlapping blocks in a derivative assembly")
    if src_a.size and src_a.max() >= n_source:
        raise ValueError("block nonzeros exceed the source vector")
    sp = ca.Sparsity.triplet(n_row, n_col, rows_a.tolist(), cols_a.tolist())
    check_r, check_c = _nz_triplets(sp)
    if not (np.array_equal(check_r, rows_a) and np.array_equal(check_c, cols_a)):
        raise AssertionError("nonzero order of the assembled sparsity differs from the scatter")
    return sp, src_a


def _assemble(sp: ca.Sparsity, src: np.ndarray, source: ca.MX) -> ca.MX:
    """Sparse MX matrix of sparsity ``sp`` whose nonzeros are ``source[src]``."""
    return ca.sparsity_cast(source[src.tolist()], sp)


def build_nlp_functions(stages, n_horizon: int, n_xs: int, n_us: int, n_scen: int, n_x: int,
                        n_param: int) -> dict[str, ca.Function]:
    """The six NLP functions (MX over mapped SX stage blocks) of the stacked multi-stage OCP.

    ``stages`` is :class:`towkite.nmpc.StageFunctions`. The constraint order, the cost and the
    decision vector are exactly those of :func:`towkite.nmpc.build_nlp`.
    """
    N = n_horizon
    if N < 2:
        raise ValueError(f"the compiled NLP needs horizon >= 2, got {N!r}")
    nz = n_xs + n_us
    # ---- per-stage SX blocks
    z = ca.SX.sym("z", nz)
    xn = ca.SX.sym("xn", n_xs)
    eta = ca.SX.sym("eta")
    p = ca.SX.sym("p", n_param)
    lam_f = ca.SX.sym("lam_f")
    X, U = z[:n_xs], z[n_xs:]
    dyn = stages.dynamics(X, U)
    zx = ca.vertcat(z, xn)

    def blocks(name: str, g: ca.SX, f: ca.SX, par: ca.SX) -> tuple[dict[str, ca.Function], ca.Sparsity, ca.Sparsity]:
        """Constraint, cost and Lagrangian functions of one stage (separate: each call computes only its own)."""
        lam = ca.SX.sym("lam", g.shape[0])
        jac = ca.jacobian(g, zx)
        lag = lam_f * f + ca.dot(lam, g)
        hess, grad_z = ca.hessian(lag, z)
        grad_lag = ca.vertcat(grad_z, ca.jacobian(lag, xn).T)
        funs = {
            "con": ca.Function(f"{name}_con", [z, xn, par], [g, ca.vertcat(*jac.nonzeros())],
                               ["z", "xn", "par"], ["g", "jac_nz"]),
            "cost": ca.Function(f"{name}_cost", [z], [f, ca.gradient(f, z)], ["z"], ["f", "grad_f"]),
            "lag": ca.Function(f"{name}_lag", [z, xn, par, lam_f, lam], [grad_lag, ca.vertcat(*hess.nonzeros())],
                               ["z", "xn", "par", "lam_f", "lam"], ["grad_lag", "hess_nz"]),
        }
        return funs, jac.sparsity(), hess.sparsity()

    # stage 0: gap, initial condition (with u_prev), non-anticipativity, path
    x0 = ca.vertcat(ca.repmat(p[:n_x], n_scen, 1), ca.repmat(p[n_x], n_scen, 1))
    g0 = ca.vertcat(xn - dyn, X - x0, U[1:n_scen] - U[0], stages.path(X, U, p[n_param - 1]))
    f0 = stages.running_cost(X, U)
    fun0, jsp0, hsp0 = blocks("tk_stage0", g0, f0, p)
    # generic stage k = 1 .. N-1
    gk = ca.vertcat(xn - dyn, stages.path(X, U, eta))
    fk = stages.running_cost(X, U) + stages.thrust_cost(X)
    funk, jspk, hspk = blocks("tk_stage", gk, fk, eta)
    # terminal thrust term at X_N
    XN = ca.SX.sym("XN", n_xs)
    fN = stages.thrust_cost(XN)
    hN, gN = ca.hessian(lam_f * fN, XN)
    funN = {
        "cost": ca.Function("tk_terminal_cost", [XN], [fN, ca.gradient(fN, XN)], ["X"], ["f", "grad_f"]),
        "lag": ca.Function("tk_terminal_lag", [XN, lam_f], [gN, ca.vertcat(*hN.nonzeros())], ["X", "lam_f"],
                           ["grad_lag", "hess_nz"]),
    }
    hspN = hN.sparsity()

    n_g0, n_gk = g0.shape[0], gk.shape[0]
    n_w = N * nz + n_xs
    n_g = n_g0 + (N - 1) * n_gk
    # ---- global scatter patterns
    nnz_j0, nnz_jk = jsp0.nnz(), jspk.nnz()
    jac_blocks = [(jsp0, 0, 0, 0)]
    jac_blocks += [(jspk, n_g0 + (k - 1) * n_gk, k * nz, nnz_j0 + (k - 1) * nnz_jk) for k in range(1, N)]
    jac_sp, jac_src = _scatter(n_g, n_w, jac_blocks, nnz_j0 + (N - 1) * nnz_jk)
    nnz_h0, nnz_hk = hsp0.nnz(), hspk.nnz()
    hess_blocks = [(hsp0, 0, 0, 0)]
    hess_blocks += [(hspk, k * nz, k * nz, nnz_h0 + (k - 1) * nnz_hk) for k in range(1, N)]
    hess_blocks.append((hspN, N * nz, N * nz, nnz_h0 + (N - 1) * nnz_hk))
    hess_sp, hess_src = _scatter(n_w, n_w, hess_blocks, nnz_h0 + (N - 1) * nnz_hk + hspN.nnz())
    if not hess_sp.is_symmetric():
        raise AssertionError("assembled Hessian sparsity is not symmetric")

    # ---- MX assembly
    w = ca.MX.sym("x", n_w)
    pm = ca.MX.sym("p", n_param)
    lf = ca.MX.sym("lam_f")
    lg = ca.MX.sym("lam_g", n_g)
    Zfull = ca.reshape(ca.vertcat(w, ca.MX.zeros(n_us)), nz, N + 1)
    Z0, Zk = Zfull[:, 0], Zfull[:, 1:N]
    Xn = Zfull[:n_xs, 1:N + 1]
    X1, Xk1, X_N = Xn[:, 0], Xn[:, 1:N], Xn[:, N - 1]
    etam = pm[n_param - 1]
    lam0, lamk = lg[:n_g0], ca.reshape(lg[n_g0:], n_gk, N - 1)
    con0 = fun0["con"](Z0, X1, pm)
    conk = funk["con"].map(N - 1, "serial")(Zk, Xk1, etam)
    cost0 = fun0["cost"](Z0)
    costk = funk["cost"].map(N - 1, "serial")(Zk)
    costN = funN["cost"](X_N)
    lag0 = fun0["lag"](Z0, X1, pm, lf, lam0)
    lagk = funk["lag"].map(N - 1, "serial")(Zk, Xk1, etam, lf, lamk)
    lagN = funN["lag"](X_N, lf)

    f = cost0[0] + ca.sum2(costk[0]) + costN[0]
    g = ca.vertcat(con0[0], ca.vec(conk[0]))
    grad_f = ca.vertcat(cost0[1], ca.vec(costk[1]), costN[1])
    jac = _assemble(jac_sp, jac_src, ca.vertcat(con0[1], ca.vec(conk[1])))
    # gradient of the Lagrangian: stage k contributes to z_k (first nz) and to X_{k+1} (last n_xs)
    G = ca.horzcat(lag0[0], lagk[0])  # (nz + n_xs) x N
    Gz = ca.horzcat(G[:nz, :], ca.MX.zeros(nz, 1))
    Gx = ca.vertcat(ca.horzcat(ca.MX.zeros(n_xs, 1), G[nz:, :]), ca.MX.zeros(n_us, N + 1))
    grad_lag = ca.vec(Gz + Gx)[:n_w] + ca.vertcat(ca.MX.zeros(N * nz), lagN[0])
    hess_src_vec = ca.vertcat(lag0[1], ca.vec(lagk[1]), lagN[1])
    hess = _assemble(hess_sp, hess_src, hess_src_vec)

    return {
        "nlp": ca.Function("nlp", [w, pm], [f, g], ["x", "p"], ["f", "g"]),
        "nlp_f": ca.Function("nlp_f", [w, pm], [f], ["x", "p"], ["f"]),
        "nlp_g": ca.Function("nlp_g", [w, pm], [g], ["x", "p"], ["g"]),
        "nlp_grad_f": ca.Function("nlp_grad_f", [w, pm], [grad_f], ["x", "p"], ["grad_f_x"]),
        "nlp_jac_g": ca.Function("nlp_jac_g", [w, pm], [g, jac], ["x", "p"], ["g", "jac_g_x"]),
        "nlp_hess_l": ca.Function("nlp_hess_l", [w, pm, lf, lg], [grad_lag, hess],
                                  ["x", "p", "lam_f", "lam_g"], ["grad_gamma_x", "hess_gamma_x_x"]),
    }


def generate_source(functions: dict[str, ca.Function]) -> str:
    """C source of the NLP library (deterministic for a given formulation)."""
    gen = ca.CodeGenerator("towkite_nlp.c", {"with_header": False, "verbose": False})
    for name in NLP_FUNCTIONS:
        gen.add(functions[name])
    return gen.dump()


def compile_library(source: str, root: Path | None = None) -> CompiledNLP:
    """Compile ``source`` into ``<root>/<sha256>/nlp.so``, or reuse the cached library.

    Raises
    ------
    RuntimeError
        If no C compiler is installed or the compiler fails (with its message).
    """
    global COMPILE_COUNT
    key = hashlib.sha256(source.encode()).hexdigest()
    folder = (root or cache_dir()) / key
    lib = folder / "nlp.so"
    if lib.is_file():
        return CompiledNLP(lib, key, False, 0.0, 0.0, len(source))
    cc = compiler()
    if cc is None:
        raise RuntimeError("no C compiler (gcc/cc, or $CC) found to build the NMPC's NLP library")
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp_c = tempfile.mkstemp(suffix=".c", prefix=".nlp-", dir=folder)
    with os.fdopen(fd, "w") as fh:
        fh.write(source)
    tmp_so = tmp_c[:-2] + ".so"
    start = time.perf_counter()
    try:
        proc = subprocess.run([cc, *CFLAGS, tmp_c, "-o", tmp_so, "-lm"], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the NLP library failed ({cc}): {proc.stderr[-2000:]}")
        os.replace(tmp_c, folder / "nlp.c")
        os.replace(tmp_so, lib)  # atomic: a concurrent loader sees no partial library
    finally:
        for leftover in (tmp_c, tmp_so):
            if os.path.exists(leftover):
                os.remove(leftover)
    COMPILE_COUNT += 1
    return CompiledNLP(lib, key, True, 0.0, time.perf_counter() - start, len(source))


def compiled_nlp(stages, n_horizon: int, n_xs: int, n_us: int, n_scen: int, n_x: int, n_param: int,
                 root: Path | None = None) -> tuple[CompiledNLP, dict[str, ca.Function]]:
    """Build, code-generate and compile (or load from the cache) the NLP library of a formulation."""
    start = time.perf_counter()
    funcs = build_nlp_functions(stages, n_horizon, n_xs, n_us, n_scen, n_x, n_param)
    source = generate_source(funcs)
    codegen_s = time.perf_counter() - start
    lib = compile_library(source, root)
    lib.codegen_s = codegen_s
    return lib, funcs
