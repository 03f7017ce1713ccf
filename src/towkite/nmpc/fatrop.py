"""fatrop on the multi-stage NLP: its compiled per-stage library, the scenario-series layout and the solver calls.

The NLP of :mod:`towkite.nmpc.problem` is stage-wise: stage k's constraints and cost depend only on
``z_k = [X_k, U_k]`` (24 values) and, linearly through the gap-closing constraint, on ``X_{k+1}``.
So every derivative the interior-point solver needs is a block-diagonal (Hessian) or block-banded
(Jacobian) assembly of per-stage blocks, one per (stage, scenario) plus the thrust term at X_N.

Each block has an SX function for its values, its Jacobian nonzeros, its cost gradient and its
stage-Lagrangian gradient and Hessian nonzeros (each small). MX functions ``nlp``, ``nlp_f``,
``nlp_g``, ``nlp_grad_f``, ``nlp_jac_g``, ``nlp_grad`` and ``nlp_hess_l`` map them over the horizon and scatter
their nonzeros into the global sparse matrices (one gather of nonzeros plus a sparsity cast each).
These functions are code-generated into one small C file (the mapped stage functions become
loops) and compiled once per formulation into the cache of :mod:`towkite.compiled`. ``nlpsol`` is then
given ``external("nlp", lib)``: CasADi's ``External::factory`` loads the derivative functions from the same
library by their canonical names (``nlp_jac_g(x, p) -> (g, jac_g_x)``, ``nlp_hess_l(x, p, lam_f, lam_g) ->
(grad_gamma_x, hess_gamma_x_x)``, …) instead of differentiating the NLP itself.

With ``layout: series`` fatrop solves the same NLP with the four scenarios one after another
(:class:`SeriesLayout`); :class:`SeriesSolver` keeps the stacked convention of the guesses and solutions.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from towkite.compiled import CompiledLibrary, generated_library
from towkite.model import N_X, KiteModel
from towkite.nmpc.problem import N_PARAM, N_SCEN, NUS, NXS, MultiStageNLP, NMPCProblem, OCPLayout, require_own_bounds
from towkite.nmpc.settings import FatropOptions

#: Functions of the generated library (and the names nlpsol's factory asks for).
NLP_FUNCTIONS = ("nlp", "nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_grad", "nlp_hess_l")

#: Compiler flags of the NLP library (-O2: a short compile; on the flags:
#: docs/measurements.md#2026-12-14-fatrop-time-per-solve-and-tuning).
CFLAGS = ("-O2", "-fPIC", "-shared", "-fno-math-errno")


def _nz_triplets(sp: ca.Sparsity) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the nonzeros of ``sp`` in CasADi's (column-major) order."""
    row, col = sp.get_triplet()
    return np.asarray(row, dtype=np.int64), np.asarray(col, dtype=np.int64)


def _scatter(n_row: int, n_col: int, rows: np.ndarray, cols: np.ndarray) -> tuple[ca.Sparsity, np.ndarray]:
    """Sparsity of the nonzeros at (``rows``, ``cols``) and the permutation to CasADi's nonzero order.

    Returns ``(sp, order)``: global nonzero ``i`` of ``sp`` is source entry ``order[i]``.
    """
    order = np.lexsort((rows, cols))
    r, c = rows[order], cols[order]
    if len(r) > 1 and np.any((np.diff(r) == 0) & (np.diff(c) == 0)):
        raise ValueError("overlapping entries in a derivative assembly")
    sp = ca.Sparsity.triplet(n_row, n_col, r.tolist(), c.tolist())
    check_r, check_c = _nz_triplets(sp)
    if not (np.array_equal(check_r, r) and np.array_equal(check_c, c)):
        raise AssertionError("nonzero order of the assembled sparsity differs from the scatter")
    return sp, order


def _block_entries(sp: ca.Sparsity, row_map: np.ndarray, col_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global (rows, cols) of the nonzeros of a block of sparsity ``sp``, one block per column of the maps.

    ``row_map`` (n_local_rows x n_blocks) and ``col_map`` (n_local_cols x n_blocks) give the global index of
    each local row / column; the entries come block by block, each in the block's nonzero order.
    """
    r, c = _nz_triplets(sp)
    return row_map[r, :].T.ravel(), col_map[c, :].T.ravel()


def _dense_scatter(n: int, targets: np.ndarray) -> np.ndarray:
    """Gather index that builds a dense length-``n`` vector from a source whose entry i goes to ``targets[i]``.

    Entries of the result that no source entry targets read the extra zero appended at index ``len(targets)``.
    """
    idx = np.full(n, len(targets), dtype=np.int64)
    if len(np.unique(targets)) != len(targets):
        raise ValueError("two source entries target the same element")
    idx[targets] = np.arange(len(targets))
    return idx


def _gather(source: ca.MX, index: np.ndarray) -> ca.MX:
    return source[index.ravel().tolist()]


@dataclass
class SeriesLayout:
    """Index bookkeeping of the scenario-series OCP (``nmpc_solver.fatrop.layout: series``).

    The four scenarios run one after another as one OCP of 4 (N + 1) stages; chain ``s`` stage ``k`` is global
    stage ``j = s (N + 1) + k`` with state ``[x (3), u_prev, carry]`` and input ``[u, σ]`` (no input at k = N).
    ``carry`` holds the first input of scenario 1 (``carry_1 = u^1_0``, then ``carry_{k+1} = carry_k``) and takes
    it to the stage 0 of the later chains, where ``u^s_0 − carry = 0`` is the non-anticipativity constraint; the
    last stage of a chain jumps to ``[x̂, u_prev, carry]``, the first state of the next chain, by its dynamics.
    Stage 0 of chain 1 has no carry yet and the stages k ≥ 1 of chain 4 need none (4 states there).

    Constraint rows of a stage (the order fatrop's manual structure needs): the gap-closing rows of the next
    stage first (x_next − F, u_prev_next − u, carry), then the stage's own rows (initial condition of chain 1
    or non-anticipativity, then the soft-height row).

    Besides its own sizes it maps the stacked decision vector of :class:`towkite.nmpc.problem.OCPLayout` onto this
    one (``from_stacked``: a gather; every carry reads u^1_0) and back (``to_stacked``), so the rest of the
    controller keeps the stacked convention.
    """

    horizon: int

    def __post_init__(self) -> None:
        N = self.horizon
        K = N_SCEN * (N + 1)
        nx = np.full(K, N_X + 2, dtype=np.int64)
        nx[0] = N_X + 1
        nx[(N_SCEN - 1) * (N + 1) + 1:] = N_X + 1
        nu = np.where(np.arange(K) % (N + 1) == N, 0, 2)
        off = np.r_[0, np.cumsum(nx + nu)]
        self.K, self.nx, self.nu, self.x_off, self.u_off = K, nx, nu, off[:-1], off[:-1] + nx
        self.n_w = int(off[-1])
        # stacked index of each series variable (carries read U_0[0] = u^1_0)
        stacked = OCPLayout(N)
        src = np.empty(self.n_w, dtype=np.int64)
        for s in range(N_SCEN):
            for k in range(N + 1):
                j = s * (N + 1) + k
                xo = self.x_off[j]
                idx = stacked.scenario_index(k, s)
                src[xo:xo + N_X + 1] = idx[:N_X + 1]
                if nx[j] > N_X + 1:
                    src[xo + N_X + 1] = NXS  # U_0[0]
                if nu[j]:
                    src[self.u_off[j]:self.u_off[j] + 2] = idx[N_X + 1:]
        self.src = src
        n_stacked = stacked.n_w
        dst = np.full(n_stacked, -1, dtype=np.int64)
        is_carry = np.zeros(self.n_w, dtype=bool)
        for j in range(K):
            if nx[j] > N_X + 1:
                is_carry[self.x_off[j] + N_X + 1] = True
        dst[src[~is_carry]] = np.flatnonzero(~is_carry)
        if np.any(dst < 0):
            raise AssertionError("series layout misses a stacked variable")
        self.dst, self.is_carry = dst, is_carry

    def stage(self, s: int, k: int) -> int:
        return s * (self.horizon + 1) + k

    def from_stacked(self, w: np.ndarray) -> np.ndarray:
        return np.asarray(w, dtype=float)[self.src]

    def to_stacked(self, z: np.ndarray) -> np.ndarray:
        return np.asarray(z, dtype=float)[self.dst]

    def bounds(self, lbw: np.ndarray, ubw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Variable bounds from the stacked ones (carries unbounded)."""
        lo, hi = lbw[self.src].copy(), ubw[self.src].copy()
        lo[self.is_carry], hi[self.is_carry] = -np.inf, np.inf
        return lo, hi


def _block_functions(model: KiteModel, ocp: NMPCProblem) -> dict:
    """SX functions of one (stage, scenario) block and of the terminal block, and their sparsities."""
    weight = 1.0 / N_SCEN
    F = model.rk4_step(ocp.t_c, ocp.rk4_substeps, name="nmpc_rk4")
    h_min = model.params.h_min
    v = ca.SX.sym("v", N_X + 3)
    vn = ca.SX.sym("vn", N_X + 1)
    par = ca.SX.sym("par", 4)  # E0, v0, eta, c_thr
    lam_f = ca.SX.sym("lam_f")
    lam = ca.SX.sym("lam", N_X + 2)
    x, u_prev, u, slack = v[:N_X], v[N_X], v[N_X + 1], v[N_X + 2]
    E0, v0, eta, c_thr = par[0], par[1], par[2], par[3]
    x_next = F(x, u, E0, v0)
    g_b = ca.vertcat(vn[:N_X] - x_next, vn[N_X] - u, h_min + eta - model.height(x_next) - slack)
    f_b = (weight * (ocp.w_u * (u - u_prev) ** 2 + ocp.w_s * slack**2)
           - c_thr * weight * ocp.w_F * model.thrust(x, u_prev, E0, v0))
    vv = ca.vertcat(v, vn)
    jac_b = ca.jacobian(g_b, vv)
    lag_b = lam_f * f_b + ca.dot(lam, g_b)
    hess_b, grad_v = ca.hessian(lag_b, v)
    grad_lag_b = ca.vertcat(grad_v, ca.jacobian(lag_b, vn).T)
    cse = {"cse": True}
    vt = ca.SX.sym("vt", N_X + 1)
    part = ca.SX.sym("part", 2)
    f_t = -weight * ocp.w_F * model.thrust(vt[:N_X], vt[N_X], part[0], part[1])
    hess_t, grad_t = ca.hessian(lam_f * f_t, vt)
    return {
        "con": ca.Function("tk_block_con", [v, vn, par], [g_b, ca.vertcat(*jac_b.nonzeros())],
                           ["v", "vn", "par"], ["g", "jac_nz"], cse),
        "cost": ca.Function("tk_block_cost", [v, par], [f_b, ca.gradient(f_b, v)], ["v", "par"], ["f", "grad_f"], cse),
        "lag": ca.Function("tk_block_lag", [v, vn, par, lam_f, lam], [grad_lag_b, ca.vertcat(*hess_b.nonzeros())],
                           ["v", "vn", "par", "lam_f", "lam"], ["grad_lag", "hess_nz"], cse),
        "cost_t": ca.Function("tk_term_cost", [vt, part], [f_t, ca.gradient(f_t, vt)], ["v", "par"],
                              ["f", "grad_f"], cse),
        "lag_t": ca.Function("tk_term_lag", [vt, part, lam_f], [grad_t, ca.vertcat(*hess_t.nonzeros())],
                             ["v", "par", "lam_f"], ["grad_lag", "hess_nz"], cse),
        "jac_sp": jac_b.sparsity(), "hess_sp": hess_b.sparsity(), "hess_t_sp": hess_t.sparsity(),
    }


@dataclass
class _Maps:
    """Where the blocks and the linear rows of a layout sit in the NLP (see :func:`_assemble`)."""

    n_w: int
    n_g: int
    v_idx: np.ndarray  # (6, n_b) global index of [x, u_prev, u, slack] of block b
    vn_idx: np.ndarray  # (4, n_b) global index of [x_next, u_prev_next]
    g_idx: np.ndarray  # (5, n_b) global rows of the block's constraints (the last one: soft height)
    vt_idx: np.ndarray  # (4, N_SCEN) terminal blocks [x_N, u_prev_N]
    ks: np.ndarray  # stage of block b
    ss: np.ndarray  # scenario of block b
    lin_target: np.ndarray  # global row of each linear row i: g_i = A_i w − P_i p
    a_rows: np.ndarray
    a_cols: np.ndarray
    a_vals: np.ndarray
    p_rows: np.ndarray
    p_cols: np.ndarray
    p_vals: np.ndarray


def _stacked_maps(N: int) -> _Maps:
    nz = NXS + NUS
    n_w = N * nz + NXS
    n_g0 = 2 * NXS + (N_SCEN - 1) + N_SCEN
    n_gk = NXS + N_SCEN
    ks = np.repeat(np.arange(N), N_SCEN)
    ss = np.tile(np.arange(N_SCEN), N)
    off, off_n = ks * nz, (ks + 1) * nz
    # X_k = [x^1 .. x^4 (3 each), u_prev^1..4], U_k = [u^1..4, slack^1..4]
    v_idx = np.vstack([off + 3 * ss, off + 3 * ss + 1, off + 3 * ss + 2, off + N_SCEN * N_X + ss,
                       off + NXS + ss, off + NXS + N_SCEN + ss])
    vn_idx = np.vstack([off_n + 3 * ss, off_n + 3 * ss + 1, off_n + 3 * ss + 2, off_n + N_SCEN * N_X + ss])
    row0 = np.where(ks == 0, 0, n_g0 + (ks - 1) * n_gk)
    path_off = np.where(ks == 0, 2 * NXS + N_SCEN - 1, NXS)
    g_idx = np.vstack([row0 + 3 * ss, row0 + 3 * ss + 1, row0 + 3 * ss + 2, row0 + N_SCEN * N_X + ss,
                       row0 + path_off + ss])
    vt_idx = np.vstack([N * nz + 3 * np.arange(N_SCEN) + i for i in range(N_X)]
                       + [N * nz + N_SCEN * N_X + np.arange(N_SCEN)])
    # linear rows of stage 0: X_0 − x0(p) (rows NXS..2NXS−1), then U_0[s] − U_0[0]
    n_na = N_SCEN - 1
    lin_target = np.r_[NXS + np.arange(NXS), 2 * NXS + np.arange(n_na)]
    a_rows = np.r_[np.arange(NXS), np.repeat(NXS + np.arange(n_na), 2)]
    a_cols = np.r_[np.arange(NXS), np.ravel([[NXS + s, NXS] for s in range(1, N_SCEN)])]
    a_vals = np.r_[np.ones(NXS), np.tile([1.0, -1.0], n_na)]
    p_rows = np.arange(NXS)
    p_cols = np.r_[np.tile(np.arange(N_X), N_SCEN), np.full(N_SCEN, N_X)]
    return _Maps(n_w, n_g0 + (N - 1) * n_gk, v_idx, vn_idx, g_idx, vt_idx, ks, ss, lin_target,
                 a_rows, a_cols, a_vals, p_rows, p_cols, np.ones(NXS))


def series_structure(N: int) -> tuple[SeriesLayout, _Maps, dict]:
    """Layout, block maps and fatrop's manual structure (``N``, ``nx``, ``nu``, ``ng``) of the series OCP of
    horizon ``N``."""
    lay = SeriesLayout(N)
    K, nx, nu = lay.K, lay.nx, lay.nu
    # rows per stage: gap rows of stage j + 1 (nx[j + 1], none at the very last stage), then own rows
    ng = np.zeros(K, dtype=np.int64)
    for s in range(N_SCEN):
        for k in range(N):
            ng[lay.stage(s, k)] = 1 + (N_X + 1 if (s == 0 and k == 0) else (1 if k == 0 else 0))
    n_gap = np.r_[nx[1:], 0]
    row_off = np.r_[0, np.cumsum(n_gap + ng)]
    lin_target, a_r, a_c, a_v, p_r, p_c = [], [], [], [], [], []

    def lin(target, cols, vals, pcols=()):
        i = len(lin_target)
        lin_target.append(target)
        a_r.extend([i] * len(cols))
        a_c.extend(cols)
        a_v.extend(vals)
        p_r.extend([i] * len(pcols))
        p_c.extend(pcols)

    blocks = {"v": [], "vn": [], "g": [], "k": [], "s": []}
    vt = []
    for s in range(N_SCEN):
        for k in range(N + 1):
            j = lay.stage(s, k)
            xo, uo, r0 = lay.x_off[j], lay.u_off[j], row_off[j]
            carry = xo + N_X + 1 if nx[j] > N_X + 1 else None
            if k < N:
                xn = lay.x_off[j + 1]
                blocks["v"].append([xo, xo + 1, xo + 2, xo + N_X, uo, uo + 1])
                blocks["vn"].append([xn, xn + 1, xn + 2, xn + N_X])
                blocks["g"].append([r0, r0 + 1, r0 + 2, r0 + N_X, r0 + n_gap[j] + ng[j] - 1])
                blocks["k"].append(k)
                blocks["s"].append(s)
                if nx[j + 1] > N_X + 1:  # carry gap row: carry_{k+1} − (u^1_0 | carry_k)
                    lin(r0 + N_X + 1, [xn + N_X + 1, uo if (s == 0 and k == 0) else carry], [1.0, -1.0])
                if s == 0 and k == 0:  # initial condition [x, u_prev] − [x̂, u_prev]
                    for i in range(N_X + 1):
                        lin(r0 + n_gap[j] + i, [xo + i], [1.0], [i])
                elif k == 0:  # non-anticipativity u^s_0 − carry
                    lin(r0 + n_gap[j], [uo, carry], [1.0, -1.0])
            else:
                vt.append([xo, xo + 1, xo + 2, xo + N_X])
                if s < N_SCEN - 1:  # jump to the next chain: [x̂, u_prev, carry]
                    xn = lay.x_off[j + 1]
                    for i in range(N_X + 1):
                        lin(r0 + i, [xn + i], [1.0], [i])
                    lin(r0 + N_X + 1, [xn + N_X + 1, carry], [1.0, -1.0])
    maps = _Maps(
        lay.n_w, int(row_off[-1]), np.array(blocks["v"]).T, np.array(blocks["vn"]).T, np.array(blocks["g"]).T,
        np.array(vt).T, np.array(blocks["k"]), np.array(blocks["s"]), np.array(lin_target),
        np.array(a_r), np.array(a_c), np.array(a_v, dtype=float), np.array(p_r), np.array(p_c),
        np.ones(len(p_r)))
    structure = {"N": K - 1, "nx": nx.tolist(), "nu": nu.tolist(), "ng": ng.tolist()}
    return lay, maps, structure


def series_constraint_bounds(N: int) -> tuple[np.ndarray, np.ndarray]:
    """Constraint bounds of the series OCP of horizon ``N``: equalities, the soft-height rows ≤ 0."""
    _, maps, _ = series_structure(N)
    lbg, ubg = np.zeros(maps.n_g), np.zeros(maps.n_g)
    lbg[maps.g_idx[-1]] = -np.inf
    return lbg, ubg


def _assemble(blk: dict, maps: _Maps, ocp: NMPCProblem) -> dict[str, ca.Function]:
    """The NLP functions of a layout from the mapped blocks and the linear rows."""
    scen = ocp.scenarios
    n_w, n_g = maps.n_w, maps.n_g
    v_idx, vn_idx, g_idx, vt_idx = maps.v_idx, maps.vn_idx, maps.g_idx, maps.vt_idx
    n_b = v_idx.shape[1]
    E0s = np.array([scen[s][0] for s in maps.ss])
    v0s = np.array([scen[s][1] for s in maps.ss])
    c_thr = (maps.ks > 0).astype(float)
    n_lin = len(maps.lin_target)
    A = ca.DM(ca.Sparsity.triplet(n_lin, n_w, maps.a_rows.tolist(), maps.a_cols.tolist()), 0.0)
    for r, c, val in zip(maps.a_rows, maps.a_cols, maps.a_vals):
        A[int(r), int(c)] = float(val)
    P = ca.DM(ca.Sparsity.triplet(n_lin, N_PARAM, maps.p_rows.tolist(), maps.p_cols.tolist()), 0.0)
    for r, c, val in zip(maps.p_rows, maps.p_cols, maps.p_vals):
        P[int(r), int(c)] = float(val)

    jr, jc = _block_entries(blk["jac_sp"], g_idx, np.vstack([v_idx, vn_idx]))
    jac_sp, jac_order = _scatter(n_g, n_w, np.r_[jr, maps.lin_target[maps.a_rows]], np.r_[jc, maps.a_cols])
    hr, hc = _block_entries(blk["hess_sp"], v_idx, v_idx)
    tr, tc = _block_entries(blk["hess_t_sp"], vt_idx, vt_idx)
    hess_sp, hess_order = _scatter(n_w, n_w, np.r_[hr, tr], np.r_[hc, tc])
    if not hess_sp.is_symmetric():
        raise AssertionError("assembled Hessian sparsity is not symmetric")
    g_gather = _dense_scatter(n_g, np.r_[g_idx.T.ravel(), maps.lin_target])
    gv_gather = _dense_scatter(n_w, np.r_[v_idx.T.ravel(), vt_idx.T.ravel()])
    gn_gather = _dense_scatter(n_w, vn_idx.T.ravel())

    w = ca.MX.sym("x", n_w)
    pm = ca.MX.sym("p", N_PARAM)
    lf = ca.MX.sym("lam_f")
    lg = ca.MX.sym("lam_g", n_g)
    V = ca.reshape(_gather(w, v_idx.T), v_idx.shape[0], n_b)
    VN = ca.reshape(_gather(w, vn_idx.T), vn_idx.shape[0], n_b)
    VT = ca.reshape(_gather(w, vt_idx.T), vt_idx.shape[0], N_SCEN)
    PAR = ca.vertcat(ca.DM(np.vstack([E0s, v0s])), ca.repmat(pm[N_PARAM - 1], 1, n_b), ca.DM(c_thr).T)
    PART = ca.DM(np.array(scen, dtype=float).T)
    LAM = ca.reshape(_gather(lg, g_idx.T), g_idx.shape[0], n_b)
    g_lin = ca.mtimes(A, w) - ca.mtimes(P, pm)
    lam_lin = _gather(lg, maps.lin_target)

    con_o = blk["con"].map(n_b, "serial")(V, VN, PAR)
    cost_o = blk["cost"].map(n_b, "serial")(V, PAR)
    costt_o = blk["cost_t"].map(N_SCEN, "serial")(VT, PART)
    lag_o = blk["lag"].map(n_b, "serial")(V, VN, PAR, lf, LAM)
    lagt_o = blk["lag_t"].map(N_SCEN, "serial")(VT, PART, lf)

    zero = ca.MX.zeros(1)
    f = ca.sum2(cost_o[0]) + ca.sum2(costt_o[0])
    g = _gather(ca.vertcat(ca.vec(con_o[0]), g_lin, zero), g_gather)
    grad_f = _gather(ca.vertcat(ca.vec(cost_o[1]), ca.vec(costt_o[1]), zero), gv_gather)
    jac_nz = ca.vertcat(ca.vec(con_o[1]), ca.DM(maps.a_vals))
    jac = ca.sparsity_cast(_gather(jac_nz, jac_order), jac_sp)
    n_v = v_idx.shape[0]
    GL = lag_o[0]  # (n_v + n_vn) x n_b
    grad_v_part = ca.vertcat(ca.vec(GL[:n_v, :]), ca.vec(lagt_o[0]), zero)
    grad_n_part = ca.vertcat(ca.vec(GL[n_v:, :]), zero)
    grad_lag = _gather(grad_v_part, gv_gather) + _gather(grad_n_part, gn_gather) + ca.mtimes(A.T, lam_lin)
    hess = ca.sparsity_cast(_gather(ca.vertcat(ca.vec(lag_o[1]), ca.vec(lagt_o[1])), hess_order), hess_sp)
    # gradient of the Lagrangian in p: −Pᵀ λ of the linear rows, and η in the soft-height rows
    e_eta = ca.DM.zeros(N_PARAM, 1)
    e_eta[N_PARAM - 1] = 1.0
    grad_p = -ca.mtimes(P.T, lam_lin) + e_eta * ca.sum1(_gather(lg, g_idx[-1]))

    return {
        "nlp": ca.Function("nlp", [w, pm], [f, g], ["x", "p"], ["f", "g"]),
        "nlp_f": ca.Function("nlp_f", [w, pm], [f], ["x", "p"], ["f"]),
        "nlp_g": ca.Function("nlp_g", [w, pm], [g], ["x", "p"], ["g"]),
        "nlp_grad_f": ca.Function("nlp_grad_f", [w, pm], [grad_f], ["x", "p"], ["grad_f_x"]),
        "nlp_jac_g": ca.Function("nlp_jac_g", [w, pm], [g, jac], ["x", "p"], ["g", "jac_g_x"]),
        "nlp_grad": ca.Function("nlp_grad", [w, pm, lf, lg], [f, g, lf * grad_f + ca.mtimes(jac.T, lg), grad_p],
                                ["x", "p", "lam_f", "lam_g"], ["f", "g", "grad_gamma_x", "grad_gamma_p"]),
        "nlp_hess_l": ca.Function("nlp_hess_l", [w, pm, lf, lg], [grad_lag, hess],
                                  ["x", "p", "lam_f", "lam_g"], ["grad_gamma_x", "hess_gamma_x_x"]),
    }


def build_nlp_functions(model: KiteModel, ocp: NMPCProblem, layout: str) -> dict[str, ca.Function]:
    """The NLP functions of ``ocp`` (MX over mapped SX scenario blocks, :data:`NLP_FUNCTIONS`) in ``layout``.

    ``stacked``: the decision vector, the constraint order and the cost are exactly those of
    :func:`towkite.nmpc.problem.build_nlp` (a test checks values and derivatives against it). ``series``: the
    scenario-series OCP of :class:`SeriesLayout` (the same NLP up to the carried u^1_0 and the order of
    variables and constraints; a test checks its cost against the stacked one and that both give the same
    solution). The four scenarios are decoupled within a stage, so the blocks are per (stage, scenario):
    local variables ``v = [x (3), u_prev, u, slack]``, next-stage variables ``vn = [x_next (3), u_prev_next]``,
    block constraints ``[x_next − F(x, u; d), u_prev_next − u, h_min + η − h(F(x, u; d)) − slack]`` and block
    cost ``ω (w_u (u − u_prev)² + w_s slack²) + c_thr (−ω w_F T_F(x, u_prev; d))`` with c_thr = 0 at stage 0
    (the thrust sum runs over stages 1 … N, the terminal term is a block of its own). The initial
    condition, non-anticipativity (and in series the carry and the jumps between chains) are linear rows
    ``A w − P p``, assembled directly.
    """
    maps = series_structure(ocp.horizon)[1] if layout == "series" else _stacked_maps(ocp.horizon)
    return _assemble(_block_functions(model, ocp), maps, ocp)


def generate_source(functions: dict[str, ca.Function]) -> str:
    """C source of the NLP library (deterministic for a given formulation)."""
    gen = ca.CodeGenerator("towkite_nlp.c", {"with_header": False, "verbose": False})
    for name in NLP_FUNCTIONS:
        gen.add(functions[name])
    return gen.dump()




def compiled_library(model: KiteModel, ocp: NMPCProblem, layout: str, root: Path | None = None) -> CompiledLibrary:
    """Build, code-generate and compile (or load from the cache under ``root``) the NLP library of ``ocp`` in
    ``layout``."""
    return generated_library(lambda: generate_source(build_nlp_functions(model, ocp, layout)), CFLAGS, root)


def expanded_solver(problem: MultiStageNLP, options: FatropOptions, name: str) -> ca.Function:
    """fatrop on ``problem``'s NLP expanded to SX, derivatives by CasADi's AD (no compiler needed)."""
    opts = {"expand": True, "print_time": False, "structure_detection": "auto", "equality": problem.equality,
            "fatrop": options.solver_options()}
    return ca.nlpsol(name, "fatrop", problem.nlp, opts)


def stacked_solver(problem: MultiStageNLP, options: FatropOptions, lib: CompiledLibrary, name: str) -> ca.Function:
    """fatrop on the compiled library ``lib`` of the stacked layout (an ``nlpsol``)."""
    opts = {"print_time": False, "structure_detection": "auto", "equality": problem.equality, "calc_lam_p": False,
            "fatrop": options.solver_options()}
    return ca.nlpsol(name, "fatrop", lib.function("nlp"), opts)


class SeriesSolver:
    """fatrop on the compiled library ``lib`` of the scenario-series OCP, called like the stacked ``nlpsol``.

    ``x0``, ``lbx``, ``ubx`` and the returned ``x`` are stacked decision vectors (:class:`OCPLayout`); they are
    mapped onto the series vector by one gather each (every carry starts at u^1_0 of the guess). ``lbg`` and
    ``ubg`` must be the stacked problem's own constraint bounds (the series OCP has its own rows, with the same
    meaning); anything else raises.
    """

    def __init__(self, problem: MultiStageNLP, options: FatropOptions, lib: CompiledLibrary, name: str) -> None:
        self.layout, _, structure = series_structure(problem.layout.horizon)
        self._lbg, self._ubg = series_constraint_bounds(problem.layout.horizon)
        self.problem = problem
        opts = {"print_time": False, "structure_detection": "manual", **structure, "calc_lam_p": False,
                "fatrop": options.solver_options()}
        self.solver = ca.nlpsol(name, "fatrop", lib.function("nlp"), opts)

    def __call__(self, *, x0, p, lbx, ubx, lbg, ubg) -> dict:
        lay = self.layout
        require_own_bounds(self.problem, "the series layout", lbg=lbg, ubg=ubg)
        lo, hi = lay.bounds(np.asarray(lbx, dtype=float).ravel(), np.asarray(ubx, dtype=float).ravel())
        res = self.solver(x0=lay.from_stacked(np.asarray(x0, dtype=float).ravel()), p=p, lbx=lo, ubx=hi,
                          lbg=self._lbg, ubg=self._ubg)
        return {"x": lay.to_stacked(np.asarray(res["x"]).ravel()), "f": res["f"]}

    def stats(self) -> dict:
        return self.solver.stats()
