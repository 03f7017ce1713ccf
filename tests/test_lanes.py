"""The lane code generator (towkite.nmpc.lanes): each lane of the emitted C computes what the SX function
computes, to the bit, and an operation it cannot translate is refused by name."""

from __future__ import annotations

import ctypes

import casadi as ca
import numpy as np
import pytest

from towkite.compiled import compile_library
from towkite.nmpc.lanes import CLONES, LANE_TYPE, lane_preamble, lane_source
from towkite.nmpc.tree_ip import CFLAGS, CSRC

LANES = 4


def _every_operation() -> ca.Function:
    """An SX function with every operation the emitter translates, and shared subexpressions."""
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2)
    a = ca.sin(x[0]) * y[0] + ca.cos(x[0]) / x[1]
    b = ca.tan(x[2]) - ca.sqrt(x[1] * x[1] + 0.1) + 2 * a
    outs = [ca.vertcat(a, b, -b, (a - y[1]) ** 2, 1 / x[1], 0.1 + 0 * x[0]), ca.jacobian(b, x)]
    return ca.Function("every_op", [x, y], [ca.densify(o) for o in outs], {"cse": True})


def _compiled_lanes(fn: ca.Function, root) -> ctypes.CDLL:
    wrapper = """
__attribute__((visibility("default"))) void run(const double *const *arg, double *const *res) { lanes_fn(arg, res); }
"""
    source = "#include <math.h>\n" + lane_preamble(LANES) + lane_source(fn, "lanes_fn", LANES) + wrapper
    lib = ctypes.CDLL(str(compile_library(source, CFLAGS, root).path))
    lib.run.restype = None
    return lib


def test_each_lane_equals_casadi_to_the_bit(tmp_path):
    """Four argument sets, one of them with the extremes of the operations' ranges: every output of every lane is
    CasADi's own evaluation (its virtual machine, the same IEEE operations), bit for bit."""
    fn = _every_operation()
    lib = _compiled_lanes(fn, tmp_path)
    rng = np.random.default_rng(3)
    inputs = [[rng.uniform(0.1, 1.4, 3), rng.uniform(-2.0, 2.0, 2)] for _ in range(LANES)]
    inputs[3] = [np.array([1e-300, 1e-8, 1.5707]), np.array([-1e300, 3.0])]
    arg_bufs = [np.ascontiguousarray(v, dtype=float) for lane in inputs for v in lane]
    res_bufs = [np.full(fn.nnz_out(j), np.nan) for _ in range(LANES) for j in range(fn.n_out())]
    ptr = ctypes.POINTER(ctypes.c_double)
    arg = (ptr * len(arg_bufs))(*(b.ctypes.data_as(ptr) for b in arg_bufs))
    res = (ptr * len(res_bufs))(*(b.ctypes.data_as(ptr) for b in res_bufs))
    lib.run(arg, res)
    for lane, (x, y) in enumerate(inputs):
        expected = [np.asarray(o, dtype=float).ravel(order="F") for o in fn(x, y)]
        for j, want in enumerate(expected):
            got = res_bufs[lane * fn.n_out() + j]
            assert np.array_equal(got.view(np.int64), want.view(np.int64)), (lane, j, got, want)


def test_an_operation_without_translation_is_refused_by_name():
    x = ca.SX.sym("x")
    with pytest.raises(ValueError, match="OP_EXP.*towkite.nmpc.lanes"):
        lane_source(ca.Function("f", [x], [ca.exp(x)]), "f_lanes", LANES)


def test_a_sparse_output_is_refused():
    x = ca.SX.sym("x", 2)
    with pytest.raises(ValueError, match="output 0 of f is sparse"):
        lane_source(ca.Function("f", [x], [ca.diag(x)]), "f_lanes", LANES)


def test_the_preamble_leaves_provided_functions_to_the_caller_and_refuses_unknown_names():
    full, provided = lane_preamble(LANES), lane_preamble(LANES, provided=("sin", "cos"))
    assert "tip_lanes_sin(" in full and "tip_lanes_cos(" in full
    assert "tip_lanes_sin(" not in provided and "tip_lanes_cos(" not in provided and "tip_lanes_tan(" in provided
    with pytest.raises(ValueError, match=r"provided names \['exp'\]"):
        lane_preamble(LANES, provided=("exp",))


def test_the_solver_library_defines_the_lane_type_and_clones_the_emitter_uses():
    """tree_ip's own header defines the vector type and the clone attribute instead of :func:`lane_preamble`: the same
    type name over one double per scenario chain, and the same ``target_clones`` as the emitted functions carry."""
    header = (CSRC / "tip_math.h").read_text()
    assert f"typedef double {LANE_TYPE} __attribute__((vector_size(TIP_NS * sizeof(double))));" in header
    assert f"#define TIP_LANES_CLONES {CLONES}" in header
    assert f"{CLONES} void f(" in lane_source(_every_operation(), "f", LANES, storage="")
    with pytest.raises(ValueError, match="storage 'extern'"):
        lane_source(_every_operation(), "f", LANES, storage="extern")
