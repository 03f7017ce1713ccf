"""C code that evaluates an SX function on several argument sets at once, with the same operations in each lane.

:func:`lane_source` turns the instruction list of a CasADi SX function into a C function over GCC vector types
(``vector_size``): every arithmetic instruction becomes one operation on a vector of ``lanes`` doubles, which the
compiler maps to SIMD instructions (two doubles per SSE2 instruction on any x86-64). ``sin``, ``cos``, ``tan`` and
``sqrt`` are called once per lane on the lane's value, unless the caller provides their lane versions. The vector
type and those functions come from :func:`lane_preamble`, or from a header of the caller's that defines the same
(:mod:`towkite.nmpc.tree_ip`'s ``csrc/tip_math.h``, with its own sin and cos; ``tests/test_lanes.py`` checks that its
type and clone attribute are :data:`LANE_TYPE`'s and :data:`CLONES`). Each lane then computes exactly what CasADi's
own C code
computes for its arguments: the same IEEE operations on the same operands, in the same order for each value, so the
same numbers to the bit (the library is compiled without ``-ffast-math`` and with ``-ffp-contract=off``, so no
operation is fused or reordered). :mod:`towkite.nmpc.tree_ip` uses it to evaluate a stage of the four scenario
chains in one call.

The emitted function is ``static void <name>(const double *const *arg, double *const *res)`` (or external, see
:func:`lane_source`'s ``storage``) with
``arg[lane * n_in + i]`` the ``i``-th input of lane ``lane`` and ``res[lane * n_out + j]`` its ``j``-th output; every
input and output must be dense and present (no NULL pointers, unlike CasADi's calling convention).
"""

from __future__ import annotations

import casadi as ca

#: The C vector type of the emitted functions, one double per lane (defined by :func:`lane_preamble`, or by the
#: caller's header).
LANE_TYPE = "tip_lanes"

#: The emitted functions are compiled twice, for AVX (four doubles per instruction) and for the x86-64 baseline
#: (SSE2, two), and the loader picks the one the processor runs (GCC's ``target_clones``, an ifunc). AVX's adds,
#: multiplies, divides and square roots are the same IEEE operations as SSE2's, and with ``-ffp-contract=off`` none
#: is fused, so both give the same numbers to the bit.
CLONES = '__attribute__((target_clones("avx", "default")))'

_BINARY = {ca.OP_ADD: "+", ca.OP_SUB: "-", ca.OP_MUL: "*", ca.OP_DIV: "/"}
_LIBM = {ca.OP_SIN: "sin", ca.OP_COS: "cos", ca.OP_TAN: "tan", ca.OP_SQRT: "sqrt"}


def lane_preamble(lanes: int, provided: tuple[str, ...] = ()) -> str:
    """C definitions the functions of :func:`lane_source` need: the vector type and the per-lane libm calls.

    The lane version of each function named in ``provided`` (of ``sin``, ``cos``, ``tan``, ``sqrt``) is left to the
    caller, who defines ``tip_lanes_<name>`` before the lane functions (:mod:`towkite.nmpc.tree_ip` its own sin and
    cos, ``csrc/tip_math.h``).
    """
    if lanes < 1:
        raise ValueError(f"lanes must be >= 1, got {lanes}")
    unknown = set(provided) - set(_LIBM.values())
    if unknown:
        raise ValueError(f"lane_preamble: provided names {sorted(unknown)}, which are not among "
                         f"{sorted(_LIBM.values())}")
    parts = ["#include <math.h>",
             f"typedef double {LANE_TYPE} __attribute__((vector_size({lanes} * sizeof(double))));",
             f"#define TIP_LANES_CLONES {CLONES}"]
    for fn in _LIBM.values():
        if fn in provided:
            continue
        each = ", ".join(f"{fn}(x[{lane}])" for lane in range(lanes))
        parts.append(f"static inline {LANE_TYPE} {LANE_TYPE}_{fn}({LANE_TYPE} x) {{ return ({LANE_TYPE}){{{each}}}; }}")
    return "\n".join(parts) + "\n"


def _constant(value: float) -> str:
    """A C literal of exactly ``value`` (hexadecimal floating point: no decimal rounding)."""
    if value != value or value in (float("inf"), float("-inf")):
        raise ValueError(f"lane_source: the constant {value} has no C literal here")
    return float(value).hex()


def lane_source(fn: ca.Function, name: str, lanes: int, storage: str = "static") -> str:
    """The C function ``name`` that evaluates the SX function ``fn`` on ``lanes`` argument sets at once.

    Parameters
    ----------
    fn : casadi.Function
        An SX function with dense inputs and outputs.
    name : str
        Name of the emitted C function.
    lanes : int
        Argument sets per call (the vector width of :func:`lane_preamble`, which must be emitted before it).
    storage : str
        Storage class of the emitted function: ``"static"``, or ``""`` for a function of external linkage that a
        header declares (:mod:`towkite.nmpc.tree_ip`'s stage functions, in a unit of their own).

    Returns
    -------
    str
        The C source of the function.

    Raises
    ------
    ValueError
        If ``fn`` is not an SX function, has a sparse input or output, or uses an operation this emitter does not
        translate (the message names it).
    """
    if not fn.is_a("SXFunction"):
        raise ValueError(f"lane_source: {fn.name()} is not an SX function")
    for kind, count, sparsity in (("input", fn.n_in(), fn.sparsity_in), ("output", fn.n_out(), fn.sparsity_out)):
        for i in range(count):
            if not sparsity(i).is_dense():
                raise ValueError(f"lane_source: {kind} {i} of {fn.name()} is sparse; densify it")
    n_in, n_out = fn.n_in(), fn.n_out()
    op_names = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}
    body: list[str] = []
    used: set[int] = set()
    for k in range(fn.n_instructions()):
        op = fn.instruction_id(k)
        args = fn.instruction_input(k)
        out = fn.instruction_output(k)
        if op == ca.OP_OUTPUT:
            j, nz = out
            body.extend(f"  res[{lane * n_out + j}][{nz}] = a{args[0]}[{lane}];" for lane in range(lanes))
            continue
        target = f"a{out[0]}"
        used.add(out[0])
        if op == ca.OP_INPUT:
            i, nz = args
            each = ", ".join(f"arg[{lane * n_in + i}][{nz}]" for lane in range(lanes))
            expr = f"({LANE_TYPE}){{{each}}}"
        elif op == ca.OP_CONST:
            c = _constant(fn.instruction_constant(k))
            expr = f"({LANE_TYPE}){{{', '.join([c] * lanes)}}}"
        elif op in _BINARY:
            expr = f"a{args[0]} {_BINARY[op]} a{args[1]}"
        elif op == ca.OP_NEG:
            expr = f"-a{args[0]}"
        elif op == ca.OP_SQ:
            expr = f"a{args[0]} * a{args[0]}"
        elif op == ca.OP_TWICE:  # CasADi's (2.*x)
            expr = f"({LANE_TYPE}){{{', '.join(['2.0'] * lanes)}}} * a{args[0]}"
        elif op == ca.OP_INV:  # CasADi's (1./x)
            expr = f"({LANE_TYPE}){{{', '.join(['1.0'] * lanes)}}} / a{args[0]}"
        elif op in _LIBM:
            expr = f"{LANE_TYPE}_{_LIBM[op]}(a{args[0]})"
        elif op == ca.OP_ASSIGN:
            expr = f"a{args[0]}"
        else:
            raise ValueError(f"lane_source: {fn.name()} uses {op_names.get(op, op)}, which has no lane translation; "
                             "add it to towkite.nmpc.lanes")
        body.append(f"  {target} = {expr};")
    declared = ", ".join(f"a{i}" for i in sorted(used))
    if storage not in ("static", ""):
        raise ValueError(f"lane_source: storage {storage!r}; use 'static' or '' (external linkage)")
    qualifiers = " ".join(q for q in (CLONES, storage) if q)
    head = [f"{qualifiers} void {name}(const double *const *arg, double *const *res) {{"]
    if declared:
        head.append(f"  {LANE_TYPE} {declared};")
    return "\n".join(head + body + ["}"]) + "\n"
